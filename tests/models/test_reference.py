"""Specification of the reference model's parts."""

import pytest
import torch

from helpers import surface_pair, tiny_model
from pcr_tta.geometry import apply_transform, random_transform
from pcr_tta.models.reference import ConsistencyRejector, EdgeEncoder, ReferenceConfig, knn_indices


class TestReferenceConfig:
    @pytest.mark.parametrize("kw", [dict(feature_dim=0), dict(radius=0.0), dict(inlier_threshold=-1.0)])
    def test_validation(self, kw):
        with pytest.raises(ValueError):
            ReferenceConfig(**kw)


class TestEdgeEncoder:
    def test_unit_norm_and_translation_invariant(self):
        enc = EdgeEncoder(8, 16, 8, 0.05).eval()
        pts = surface_pair(0).source
        f = enc(pts)
        assert f.shape == (pts.shape[0], 8) and torch.allclose(f.norm(dim=1), torch.ones(pts.shape[0]), atol=1e-5)
        assert torch.allclose(enc(pts + torch.tensor([1.0, -2.0, 0.5])), f, atol=1e-4)

    def test_knn_excludes_self(self):
        pts = torch.rand(30, 3, generator=torch.Generator().manual_seed(0))
        idx = knn_indices(pts, 4, chunk=7)
        assert idx.shape == (30, 4) and not (idx == torch.arange(30)[:, None]).any()


class TestConsistencyRejector:
    def test_consistent_set_scores_higher_after_brief_training(self):
        g = torch.Generator().manual_seed(0)
        src = torch.rand(60, 3, generator=g)
        T = random_transform(g, max_angle_deg=60.0)
        tgt = apply_transform(T, src)
        tgt[30:] = torch.rand(30, 3, generator=g)  # half outliers
        corr = torch.stack([torch.arange(60), torch.arange(60)], 1)
        labels = torch.cat([torch.ones(30), torch.zeros(30)])
        torch.manual_seed(0)
        rej = ConsistencyRejector(hidden=16, consistency_k=8, sigma=0.02)
        opt = torch.optim.Adam(rej.parameters(), lr=1e-2)
        for _ in range(30):
            opt.zero_grad()
            torch.nn.functional.binary_cross_entropy_with_logits(rej(src, tgt, corr), labels).backward()
            opt.step()
        logits = rej(src, tgt, corr)
        assert logits[:30].min() > logits[30:].max()

    def test_preprocess_cap_is_deterministic(self):
        m = tiny_model(max_points=50)
        pts = torch.rand(200, 3, generator=torch.Generator().manual_seed(0))
        assert torch.equal(m.preprocess(pts), m.preprocess(pts)) and m.preprocess(pts).shape == (50, 3)


class TestReferenceProcrustes:
    def test_hypotheses_recover_the_transform_among_70_percent_outliers(self):
        g = torch.Generator().manual_seed(2)
        m = tiny_model(inlier_threshold=0.02)
        src = torch.rand(100, 3, generator=g)
        T = random_transform(g, max_angle_deg=90.0, max_translation=0.5)
        tgt = apply_transform(T, src)
        tgt[30:] = torch.rand(70, 3, generator=g)  # 70 % outliers
        corr = torch.stack([torch.arange(100), torch.arange(100)], 1)
        # A weak rejector: inliers score only slightly higher on average, outliers often outrank them.
        weights = torch.rand(100, generator=g) * 0.7
        weights[:30] += 0.2
        est = m.procrustes(src, tgt, corr, weights)
        assert torch.allclose(est, T, atol=1e-4)
        # a plain weighted fit over the same weights is pulled away by the outliers
        from pcr_tta.geometry import weighted_procrustes

        assert not torch.allclose(weighted_procrustes(src, tgt, weights).transform, T, atol=1e-2)

    def test_final_fit_is_differentiable_in_the_weights(self):
        m = tiny_model()
        pair = surface_pair(5)
        res = m(pair.source, pair.target)
        res.transform.sum().backward()
        assert m.rejector.out.weight.grad is not None
