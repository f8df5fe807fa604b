"""The wheel's package list covers every package in the tree (a forgotten sub-package would ship broken)."""

from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

REPO = Path(__file__).resolve().parents[1]


def test_every_package_is_listed():
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    found = {".".join(p.parent.relative_to(REPO / "src").parts) for p in (REPO / "src").rglob("__init__.py")}
    found.add("pcr_tta.adapters")
    found.add("pcr_tta.weights")  # data only (no __init__.py), listed so setuptools ships it without a warning
    assert config["package-dir"]["pcr_tta.adapters"] == "adapters"
    assert found == listed, f"unlisted: {sorted(found - listed)}, stale: {sorted(listed - found)}"


def test_console_script_entry_point_exists():
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    module, func = config["pcr-tta"].split(":")
    import importlib

    assert callable(getattr(importlib.import_module(module), func))


def test_shipped_weights_are_package_data():
    import fnmatch

    data = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    globs = data["pcr_tta.weights"]
    folder = REPO / "src" / "pcr_tta" / "weights"
    assert any(folder.glob("*.pt"))
    for path in folder.glob("*"):
        assert any(fnmatch.fnmatch(path.name, g) for g in globs), f"{path.name} would be left out of the wheel"
