"""The docs that are generated from code are current, and the README's set-up promise holds in the Makefile."""

import importlib.util
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_api_reference_is_current():
    spec = importlib.util.spec_from_file_location("gen_api_docs", REPO / "tools" / "gen_api_docs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert (REPO / "docs" / "api.md").read_text() == mod.render(), "run: python tools/gen_api_docs.py"


def test_readme_commands_exist_in_makefile():
    readme = (REPO / "README.md").read_text()
    makefile = (REPO / "Makefile").read_text()
    for target in ("demo", "test"):
        assert f"make {target}" in readme and f"\n{target}:" in makefile
    assert "torch==2.13.0" in makefile
    assert "make test" in (REPO / ".ci" / "run").read_text()
