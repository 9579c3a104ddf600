"""The warnings of the absolute stage (:mod:`workers.stages.absolute`), each a function of the
names of the job's points and images and of the numbers that the library computed.

Kept apart from the stage so that its steps read as load / call / save and so that the
wording of every message the job shows about its control is in one place.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.photogrammetry.control import DatumAssessment


def _angle(rad: float) -> str:
    deg = float(np.degrees(rad))
    return f"{deg:.2f} deg" if deg >= 1.0 else f"{1000 * deg:.0f} mdeg"


def weak_directions(assessment: DatumAssessment, lead: str, whose: str) -> list[str]:
    """One warning per weak datum direction of a control assessment (its sigma, the shift
    it allows at the edge, the control that would fix it)."""
    out = []
    for w in assessment.weak:
        size = _angle(w.sigma) if w.kind == "rotation" else f"{1e6 * w.sigma:.0f} ppm"
        out.append(
            f"{lead}: {w.name} has a standard deviation of {size} (moves {whose} edge by "
            f"{w.effect_m:.2f} m); control that would fix it: {w.advice}"
        )
    return out


def excluded_from_datum(label: str, x: dict[str, Any]) -> str:
    """A point of the block's datum (``label``) that the robust similarity excluded, with its
    record ``x`` (``excluded_control``)."""
    return (
        f"{label} excluded from the datum: its given coordinates are "
        f"{x['loo_residual_m']:.2f} m from where the others put it (expected within about "
        f"{x['sigma_m']:.2f} m from its stated sigma and the model's precision; test "
        f"statistic {x['statistic']:.1f}, p = {x['p_value']:.1e})"
    )


def excluded_from_part(x: dict[str, Any], part: str) -> str:
    """A control point excluded from the placing of a separate model (``part``)."""
    return (
        f"control point '{x['point']}' excluded from the placing of {part}: its "
        f"given coordinates are {x['loo_residual_m']:.2f} m from where the others put it"
    )


def part_label(names: list[str]) -> str:
    return f"a separate model of {len(names)} images ({', '.join(names)})"


def part_left_out(part: str, why: str) -> str:
    return f"{part} was left out: {why}"


def part_joined(part: str, used: list[str], rms_m: float) -> str:
    return (
        f"{part} joined to the block through control points {', '.join(used)} "
        f"(similarity residuals {rms_m:.3f} m RMS)"
    )


def not_in_two_images(label: str, n: int) -> str:
    return (
        f"{label} is measured in {n} oriented image(s): outside the block or not measured; left out"
    )


def dropped_measurement(point: str, image: str, residual_px: float, agreeing: list[str]) -> str:
    """A ray of a point outside the consensus of its ``agreeing`` rays (their images)."""
    return (
        f"measurement of '{point}' in image '{image}' dropped: {residual_px:.1f} px "
        f"from the intersection of its {len(agreeing)} agreeing rays "
        f"(images {', '.join(repr(i) for i in agreeing)}); "
        "a measurement of another target?"
    )


def same_spot(point_a: str, point_b: str, image: str, distance_px: float) -> str:
    return (
        f"points '{point_a}' and '{point_b}' are measured at the same spot of image "
        f"'{image}' ({distance_px:.1f} px apart): one of them is probably mislabelled"
    )
