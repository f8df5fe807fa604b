"""The public API inventory (kornia's habit): removing or renaming a public name must be a deliberate change.

Regenerate after an intended change with ``python tests/test_api_surface.py --update`` and mention it in
CHANGELOG.md.
"""

import importlib
import json
import sys
from pathlib import Path

import pytest

SURFACE = Path(__file__).with_name("api_surface.json")
MODULES = [
    "pcr_tta",
    "pcr_tta.adapters",
    "pcr_tta.auxiliary",
    "pcr_tta.backbones",
    "pcr_tta.data",
    "pcr_tta.evaluation",
    "pcr_tta.functional",
    "pcr_tta.geometry",
    "pcr_tta.matching",
    "pcr_tta.metrics",
    "pcr_tta.multiway",
    "pcr_tta.protocol",
    "pcr_tta.recipes",
    "pcr_tta.runtime",
    "pcr_tta.trainer",
    "pcr_tta.training",
    "pcr_tta.types",
    "pcr_tta.wrapper",
    "pcr_tta.zoo",
]


def current_surface() -> dict[str, list[str]]:
    return {m: sorted(importlib.import_module(m).__all__) for m in MODULES}


@pytest.mark.parametrize("module", MODULES)
def test_public_names_match_inventory(module):
    recorded = json.loads(SURFACE.read_text())
    assert module in recorded, f"{module} missing from {SURFACE.name}; run with --update"
    now = current_surface()[module]
    removed = sorted(set(recorded[module]) - set(now))
    added = sorted(set(now) - set(recorded[module]))
    assert not removed and not added, f"{module}: removed {removed}, added {added} (update {SURFACE.name})"


@pytest.mark.parametrize("module", MODULES)
def test_every_public_name_resolves(module):
    mod = importlib.import_module(module)
    for name in mod.__all__:
        assert getattr(mod, name) is not None, f"{module}.{name}"


if __name__ == "__main__" and "--update" in sys.argv:
    SURFACE.write_text(json.dumps(current_surface(), indent=1) + "\n")
    print(f"wrote {SURFACE}")
