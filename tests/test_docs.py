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


def _readme_python_blocks() -> list[str]:
    readme = (REPO / "README.md").read_text()
    return [block.split("```", 1)[0] for block in readme.split("```python\n")[1:]]


def test_readme_pretrained_three_lines_run():
    import pytest
    import torch

    from pcr_tta.data.synthetic import make_pair
    from pcr_tta.zoo import available

    if "pointdsc-indoor" not in available():
        pytest.skip("no shipped weights in this checkout")
    code = _readme_python_blocks()[0]
    assert len(code.strip().splitlines()) == 3 and "pretrained(" in code
    pair = make_pair("indoor-rgbd", 0)
    scope = {"src": pair.source, "tgt": pair.target}
    exec(code, scope)
    T = scope["T"]
    assert T.shape == (4, 4) and bool(torch.isfinite(T).all())


def test_readme_three_line_usage_runs(tmp_path):
    # The README's promise, with a small official-layout PointDSC state dict and a tiny FCGF encoder.
    import torch

    from helpers import surface_pair
    from pcr_tta.backbones.fcgf import FCGFConfig, FCGFEncoder
    from pcr_tta.backbones.pointdsc import PointDSC

    torch.manual_seed(0)
    torch.save(PointDSC(num_layers=2, num_channels=16).state_dict(), tmp_path / "model_best.pkl")
    fcgf = FCGFEncoder(FCGFConfig.tiny(voxel_size=0.02))
    pair = surface_pair(0)
    src, tgt = pair.source, pair.target
    code = _readme_python_blocks()[1].replace("model_best.pkl", str(tmp_path / "model_best.pkl"))
    assert len(code.strip().splitlines()) == 3
    scope = {"src": src, "tgt": tgt, "fcgf": fcgf}
    exec(code, scope)
    T = scope["T"]
    assert T.shape == (4, 4) and bool(torch.isfinite(T).all())


def test_custom_md_examples_run_and_the_custom_task_draws_once_per_call():
    """docs/custom.md's two examples, executed in order as written (a user copies them); the rotation task's draw
    is made in prepare, so under resample="call" every adaptation step sees the same objective."""
    import torch

    from pcr_tta.auxiliary.base import _REGISTRY

    text = (REPO / "docs" / "custom.md").read_text()
    blocks = [block.split("```", 1)[0] for block in text.split("```python\n")[1:]]
    assert len(blocks) == 2
    torch.manual_seed(0)
    scope: dict = {}
    try:
        for code in blocks:
            exec(code, scope)
        result = scope["result"]
        assert result.transform.shape == (4, 4) and bool(torch.isfinite(result.transform).all())
        diag = result.extras["tta"]
        assert diag.steps > 0 and len(diag.losses) >= 2  # it adapted
        task = scope["RotationPrediction"](32)
        model = scope["MyModel"]()
        pts = torch.rand(300, 3)
        from pcr_tta import AuxContext

        plan = task.prepare(model, pts, pts, AuxContext(generator=torch.Generator().manual_seed(3)))
        same = task.loss_from_plan(model, plan, AuxContext())
        assert torch.equal(same, task.loss_from_plan(model, plan, AuxContext()))  # a plan is a fixed objective
    finally:
        _REGISTRY.pop("rotation-prediction", None)  # the example registers a task name; leave the registry clean
