"""Test helpers importable from any test module (``tests/`` is on pytest's pythonpath)."""

from __future__ import annotations

import torch
from torch import nn

from pcr_tta.geometry import apply_transform, random_transform
from pcr_tta.models.reference import ReferenceConfig, ReferenceModel
from pcr_tta.types import RegistrationPair


def surface_pair(seed: int = 0, n: int = 200, max_angle_deg: float = 30.0, noise: float = 0.002) -> RegistrationPair:
    """A bumpy 0.4 m surface patch and a rigidly moved, partially overlapping, noisy copy (metres)."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n + n // 4, 2, generator=g) * 0.4
    a, b = (torch.rand(2, generator=g) * 15 + 5).tolist()
    z = 0.04 * torch.sin(xy[:, 0] * a) * torch.cos(xy[:, 1] * b)
    pts = torch.cat([xy, z[:, None]], dim=1)
    T = random_transform(g, max_angle_deg=max_angle_deg, max_translation=0.2, dtype=torch.float64)
    target = apply_transform(T.float(), pts[n // 4 :]) + noise * torch.randn(n, 3, generator=g)
    return RegistrationPair(pts[:n].contiguous(), target.contiguous(), T, {"name": f"surface-{seed}"})


def seeded(build, seed: int = 0):
    """``build()`` with deterministic parameter initialisation, without touching the caller's global RNG state."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return build()


def tiny_model(**overrides) -> ReferenceModel:
    cfg = dict(feature_dim=8, hidden=16, k=8, max_points=200, max_correspondences=128, consistency_k=8)
    cfg.update(overrides)
    return seeded(lambda: ReferenceModel(ReferenceConfig(**cfg)))


def tiny_wrapper(max_points: int = 120):
    """A seeded TTAWrapper around :func:`tiny_model` with two cheap tasks: equal across builds (heads included)."""
    from pcr_tta import TTAWrapper

    return seeded(
        lambda: TTAWrapper(tiny_model(max_points=max_points), aux_tasks=["reconstruction", "correspondence"],
                           steps=1, lr=1e-3)
    )


class CoordEncoder(nn.Module):
    """Encoder whose features are the (scaled) coordinates, so NN matching is perfect on an identity pair."""

    def __init__(self) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))

    def forward(self, x):
        return x * self.scale


def snapshot(module: nn.Module) -> dict[str, torch.Tensor]:
    """Cloned copy of ``module.state_dict()``."""
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def assert_bit_identical(module: nn.Module, snap: dict[str, torch.Tensor]) -> None:
    """Every parameter and buffer of ``module`` equals the snapshot exactly."""
    state = module.state_dict()
    assert state.keys() == snap.keys()
    for k, v in state.items():
        assert torch.equal(v, snap[k]), f"{k} changed"
