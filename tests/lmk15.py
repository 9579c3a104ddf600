"""The seed's LMK 15 no. 263790 A protocol (service/formats/data/lmk15_protocol.txt) for the
tests."""

from __future__ import annotations

from service.formats.protocol_text import lmk15_protocol_text, read_protocol_text

#: The protocol's text, as in the seed.
TEXT = lmk15_protocol_text()
CALIBRATION = read_protocol_text(text=TEXT)

#: "Souřadnice rámových značek": fiducial id -> (x, y) mm.
LMK: dict[str, tuple[float, float]] = {k: (v[0], v[1]) for k, v in CALIBRATION.fiducials_mm.items()}
#: "Hlavní bod autokolimace" (x0, y0) mm.
PPA = (CALIBRATION.principal_point_mm[0], CALIBRATION.principal_point_mm[1])
