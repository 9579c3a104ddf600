"""The dependency rules of DESIGN.md, checked mechanically by import-linter."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_hold() -> None:
    exe = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    assert exe, "import-linter is not installed in this environment"
    proc = subprocess.run([exe], cwd=ROOT, capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    found = re.search(r"Contracts: (\d+) kept, (\d+) broken", proc.stdout)
    assert found, proc.stdout
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    # Every contract of pyproject.toml was checked, and none is broken.
    assert int(found[1]) == len(contracts["contracts"]), proc.stdout
    assert int(found[2]) == 0, proc.stdout


def test_photogrammetry_imports_no_heavy_packages() -> None:
    """Importing the core (and the synthetic data built on it) must not pull in pycolmap,
    pyproj, cv2, web or database packages."""
    code = (
        "import sys, importlib, pkgutil, service.photogrammetry, service.synthetic\n"
        "for p in (service.photogrammetry, service.synthetic):\n"
        "    for m in pkgutil.walk_packages(p.__path__, p.__name__ + '.'):\n"
        "        importlib.import_module(m.name)\n"
        "heavy = ('pycolmap', 'pyproj', 'cv2', 'fastapi', 'sqlalchemy')\n"
        "bad = [n for n in heavy if n in sys.modules]\n"
        "print(bad); raise SystemExit(1 if bad else 0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
