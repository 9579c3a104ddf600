"""The seed's LMK 15 no. 263790 A protocol (tests/data/lmk15_263790A.txt) for the tests."""

from __future__ import annotations

from pathlib import Path

from service.formats.protocol_text import read_protocol_text

PROTOCOL = Path(__file__).resolve().parent / "data" / "lmk15_263790A.txt"
CALIBRATION = read_protocol_text(text=PROTOCOL.read_text("utf-8"))

#: "Souřadnice rámových značek": fiducial id -> (x, y) mm.
LMK: dict[str, tuple[float, float]] = {k: (v[0], v[1]) for k, v in CALIBRATION.fiducials_mm.items()}
#: "Hlavní bod autokolimace" (x0, y0) mm.
PPA = (CALIBRATION.principal_point_mm[0], CALIBRATION.principal_point_mm[1])
