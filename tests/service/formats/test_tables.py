"""Points and observations CSV: round trips and errors that name the line and column."""

from __future__ import annotations

import pytest

from service.formats.tables import (
    ImageObservation,
    PointRecord,
    TableError,
    read_observations_csv,
    read_points_csv,
    write_observations_csv,
    write_points_csv,
)


def test_points_round_trip() -> None:
    pts = [
        PointRecord("P1", "control", 460000.125, 5550000.5, 312.25),
        PointRecord("P2", "check", -743000.0, -1043000.0, 250.0, "xy", 0.01, 0.05),
        PointRecord("H3", "control", 1.0, 2.0, 3.0, "z", 0.5, 0.005),
    ]
    assert read_points_csv(text=write_points_csv(pts)) == pts


def test_observations_round_trip_and_defaults() -> None:
    obs = [ImageObservation("img 1.tif", "P1", 100.5, 2000.25, 0.3)]
    assert read_observations_csv(text=write_observations_csv(obs)) == obs
    short = read_observations_csv(text="image,point,col,row\na.tif,P1,1,2\n")
    assert short == [ImageObservation("a.tif", "P1", 1.0, 2.0, 0.5)]


def test_columns_in_any_order_comments_and_bom() -> None:
    text = "\ufeff# survey 2026\nZ,Y,X,role,name\n3,2,1,check,A\n\n"
    assert read_points_csv(text=text) == [PointRecord("A", "check", 1.0, 2.0, 3.0)]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "line 1: empty table"),
        ("name,role,X,Y\nA,control,1,2\n", "line 2, column Z: required for components .xyz."),
        ("name,role,X\nA,control,1\n", "line 1: header must name the columns .* missing Y"),
        ("name,role,X,Y,Z,components\nA,control,,2,3,z\n", "line 2, column X: required"),
        ("name,role,X,Y,Z,sigma\n", "line 1, column sigma: unknown column"),
        ("name,role,X,Y,Z\nA,control,1,2,3\nB,control,1,2x,3\n", "line 3, column Y: not a number"),
        ("name,role,X,Y,Z\nA,control,1,2,nan\n", "line 2, column Z: not a finite number"),
        ("name,role,X,Y,Z\nA,tie,1,2,3\n", "line 2, column role: expected control or check"),
        ("name,role,X,Y,Z\nA,control,1,2,3\nA,check,1,2,3\n", "line 3, column name: .*line 2"),
        ("name,role,X,Y,Z\nA,control,1,2\n", "line 2: 4 fields, the header has 5"),
        (
            "name,role,X,Y,Z,sigma_z_m\nA,control,1,2,3,-1\n",
            "line 2, column sigma_z_m: must be > 0",
        ),
        ("name,role,X,Y,Z,components\nA,control,1,2,3,yz\n", "line 2, column components: expected"),
    ],
)
def test_bad_points_name_line_and_column(text: str, message: str) -> None:
    with pytest.raises(TableError, match="points.csv " + message):
        read_points_csv(text=text)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("image,point,col,row\na,P,1\n", "line 2: 3 fields"),
        ("image,point,col,row\na,P,1,x\n", "line 2, column row: not a number"),
        ("image,point,col,row\na,P,1,2\na,P,3,4\n", "line 3: point 'P' in image 'a' already"),
        ("image,point,col,row\n,P,1,2\n", "line 2, column image: empty"),
        ("image,point,col,row,sigma_px\na,P,1,2,0\n", "line 2, column sigma_px: must be > 0"),
    ],
)
def test_bad_observations_name_line_and_column(text: str, message: str) -> None:
    with pytest.raises(TableError, match="observations.csv " + message):
        read_observations_csv(text=text)
