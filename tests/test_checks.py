"""Specification of input validation messages."""

import numpy as np
import pytest
import torch

from pcr_tta._checks import as_points_tensor, check_points, check_transform


class TestCheckPoints:
    def test_hint_for_transposed(self):
        with pytest.raises(ValueError, match="3xN"):
            check_points(torch.zeros(3, 50))

    def test_messages(self):
        with pytest.raises(TypeError, match="torch.Tensor"):
            check_points([[0, 0, 0]])
        with pytest.raises(ValueError, match="empty"):
            check_points(torch.zeros(0, 3))
        with pytest.raises(ValueError, match="1 of 4 rows"):
            check_points(torch.tensor([[0.0, 0, 0]] * 3 + [[float("nan"), 0, 0]]))


class TestCheckTransform:
    def test_messages(self):
        with pytest.raises(ValueError, match=r"\(4, 4\)"):
            check_transform(torch.eye(3))
        bad = torch.eye(4)
        bad[3, 0] = 1.0
        with pytest.raises(ValueError, match="last row"):
            check_transform(bad)


class TestAsPointsTensor:
    def test_numpy_edge(self):
        out = as_points_tensor(np.zeros((5, 3), dtype=np.float64))
        assert out.dtype == torch.float32 and out.shape == (5, 3)
        with pytest.raises(TypeError, match="numeric"):
            as_points_tensor(np.array([["a", "b", "c"]] * 3))
