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
    assert config["package-dir"]["pcr_tta.adapters"] == "adapters"
    assert found == listed, f"unlisted: {sorted(found - listed)}, stale: {sorted(listed - found)}"


def test_console_script_entry_point_exists():
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    module, func = config["pcr-tta"].split(":")
    import importlib

    assert callable(getattr(importlib.import_module(module), func))


def test_shipped_weights_are_package_data():
    import fnmatch

    globs = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["pcr_tta"]
    pkg = REPO / "src" / "pcr_tta"
    for path in (pkg / "weights").glob("*"):
        rel = path.relative_to(pkg).as_posix()
        assert any(fnmatch.fnmatch(rel, g) for g in globs), f"{rel} would be left out of the wheel"
