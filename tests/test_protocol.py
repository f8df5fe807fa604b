"""Specification of the RegistrationModel contract and its defaults."""

import pytest
import torch
from torch import nn

from helpers import surface_pair, tiny_model
from pcr_tta.geometry import InsufficientPointsError, apply_transform
from pcr_tta.protocol import RegistrationModel, inlier_labels
from pcr_tta.types import RegistrationResult


class Identity(RegistrationModel):
    """Descriptors = coordinates, rejector = a learnable bias: the smallest protocol implementation."""

    feature_dim = 3

    def __init__(self):
        super().__init__()
        self.encoder = nn.Identity()
        self.bias = nn.Parameter(torch.zeros(()))

    def encode(self, points):
        return self.encoder(points)

    def reject(self, src_pts, tgt_pts, corr):
        return torch.zeros(corr.shape[0]) + self.bias


def random_transform_like(max_angle_deg: float) -> torch.Tensor:
    from pcr_tta.geometry import random_transform

    return random_transform(torch.Generator().manual_seed(0), max_angle_deg=max_angle_deg, max_translation=0.2)


class TestDefaults:
    def test_abstract_stages_name_the_class(self):
        m = RegistrationModel()
        with pytest.raises(NotImplementedError, match="RegistrationModel must implement encode"):
            m.encode(torch.zeros(4, 3))
        with pytest.raises(NotImplementedError, match="reject"):
            m.reject(torch.zeros(4, 3), torch.zeros(4, 3), torch.zeros(0, 2, dtype=torch.long))

    def test_forward_composes_stages(self):
        pair = surface_pair(1, max_angle_deg=0.0)
        pair.target = pair.source.clone() + torch.tensor([0.1, 0.0, 0.0])  # pure translation, coordinates as features
        res = Identity()(pair.source, pair.target)
        assert isinstance(res, RegistrationResult)
        assert res.correspondences.dtype == torch.long and res.correspondences.shape[1] == 2
        assert res.inlier_logits.shape == (res.correspondences.shape[0],)
        assert res.transform.shape == (4, 4)

    def test_forward_validates_inputs(self):
        with pytest.raises(ValueError, match="source"):
            Identity()(torch.zeros(3, 5), torch.zeros(10, 3))

    def test_too_few_matches(self):
        m = Identity()
        m.match = lambda a, b: torch.zeros(2, 2, dtype=torch.long)
        with pytest.raises(InsufficientPointsError, match="2 correspondences"):
            m(torch.rand(10, 3), torch.rand(10, 3))

    def test_parameter_groups(self):
        groups = tiny_model().parameter_groups()
        assert groups["shared"] and all(n.startswith("encoder.") for n in groups["shared"])
        assert groups["primary"] and not any(n.startswith("encoder.") for n in groups["primary"])
        assert set(groups["shared"]) | set(groups["primary"]) == {n for n, _ in tiny_model().named_parameters()}


class TestPrimaryLoss:
    def test_lower_at_ground_truth_than_at_wrong_transform(self):
        m = tiny_model()
        pair = surface_pair(2)
        res = m(pair.source, pair.target)
        res.transform = pair.T_target_source.float()
        with torch.no_grad():
            at_gt = float(m.primary_loss(pair.source, pair.target, res, pair.T_target_source))
            res.transform = pair.T_target_source.float() @ random_transform_like(30.0)
            wrong = float(m.primary_loss(pair.source, pair.target, res, pair.T_target_source))
        assert at_gt < wrong

    def test_gradients_reach_encoder_and_rejector(self):
        m = tiny_model()
        pair = surface_pair(3)
        res = m(pair.source, pair.target)
        m.primary_loss(pair.source, pair.target, res, pair.T_target_source).backward()
        assert m.encoder.head[0].weight.grad.abs().sum() > 0
        assert m.rejector.out.weight.grad.abs().sum() > 0

    def test_rejects_bad_ground_truth(self):
        m = tiny_model()
        pair = surface_pair(3)
        res = m(pair.source, pair.target)
        with pytest.raises(ValueError, match="T_target_source"):
            m.primary_loss(pair.source, pair.target, res, torch.eye(3))


class TestInlierLabels:
    def test_threshold_in_metres(self):
        src = torch.zeros(3, 3)
        tgt = torch.tensor([[0.0, 0.0, 0.05], [0.0, 0.0, 0.2], [0.0, 0.0, 0.099]])
        corr = torch.tensor([[0, 0], [1, 1], [2, 2]])
        assert inlier_labels(src, tgt, corr, torch.eye(4, dtype=torch.float64), 0.1).tolist() == [1.0, 0.0, 1.0]

    def test_direction(self):
        pair = surface_pair(4, noise=0.0)
        n = pair.target.shape[0]
        corr = torch.stack([torch.arange(n // 4, n // 4 + 50), torch.arange(0, 50)], 1)
        assert inlier_labels(pair.source, pair.target, corr, pair.T_target_source, 1e-4).all()
        assert apply_transform(pair.T_target_source.float(), pair.source[corr[:, 0]]).shape == (50, 3)
