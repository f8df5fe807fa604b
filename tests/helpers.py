"""Test helpers importable from any test module (``tests/`` is on pytest's pythonpath)."""

from __future__ import annotations

import torch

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


def tiny_model(**overrides) -> ReferenceModel:
    torch.manual_seed(0)  # parameter initialisation only; library code never seeds globally
    cfg = dict(feature_dim=8, hidden=16, k=8, max_points=200, max_correspondences=128, consistency_k=8)
    cfg.update(overrides)
    return ReferenceModel(ReferenceConfig(**cfg))
