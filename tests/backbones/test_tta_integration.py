"""Test-time adaptation and meta-auxiliary training on the native backbones (PointDSC, DGR, DHVR).

Each backbone is built with a tiny FCGF encoder (``FCGFConfig.tiny``, 2 cm voxels to suit the 0.4 m patches of
``surface_pair``) and a tiny head, then run through the paths a user takes: the supervised primary loss, the
:class:`~pcr_tta.TTAWrapper` (adaptation must never touch the wrapped module) and
:meth:`~pcr_tta.trainer.MetaAuxTrainer.meta_step`.

Second-order meta-training: all three backbones support ``first_order=False`` (the encoder, PointDSC, DGR's inlier
network and DHVR's refiner are built from twice-differentiable ops), so every class tests the second-order step;
``first_order=True`` is tested as well because it is the cheap option users pick on large clouds.
"""

from __future__ import annotations

import math

import pytest
import torch
from helpers import assert_bit_identical, snapshot, surface_pair

from pcr_tta import TTAWrapper
from pcr_tta.backbones import (
    DGRConfig,
    DGRInlierNet,
    DGRModel,
    DGRSparseInlierNet,
    DHVRConfig,
    DHVRModel,
    DHVRSparseRefiner,
    FCGFConfig,
    FCGFEncoder,
    HoughRefiner,
    PointDSC,
    PointDSCModel,
)
from pcr_tta.trainer import MetaAuxTrainer

VOXEL = 0.02  # metres; surface_pair's 0.4 m patch keeps ~200 of its points at this size
ALL_TASKS = ("reconstruction", "byol", "correspondence")
LR = 1e-2  # large enough that two SGD steps move float32 parameters visibly


def _encoder() -> FCGFEncoder:
    torch.manual_seed(0)  # parameter initialisation only; library code never seeds globally
    return FCGFEncoder(FCGFConfig.tiny(voxel_size=VOXEL))


def pointdsc_model() -> PointDSCModel:
    enc = _encoder()
    head = PointDSC(num_layers=1, num_channels=8, k=8, inlier_threshold=2 * VOXEL, sigma_d=2 * VOXEL,
                    nms_radius=2 * VOXEL, generator=torch.Generator().manual_seed(0))
    return PointDSCModel(enc, head, voxel_size=VOXEL, max_correspondences=128)


def dgr_model() -> DGRModel:
    enc = _encoder()
    # min_weight_sum=0: a 200-point pair can never reach DGR's 200-weight guard, and RANSAC would hide the net.
    cfg = DGRConfig(min_weight_sum=0, min_weight_ratio=0, max_correspondences=128)
    return DGRModel(enc, DGRInlierNet(channels=8, num_layers=1, k=6), voxel_size=VOXEL, config=cfg)


def dhvr_model() -> DHVRModel:
    enc = _encoder()
    # Coarse bins and an unbounded target distance: an untrained encoder's votes land far from the ground truth,
    # and DHVR would otherwise skip the bin target (zero loss, zero gradient).
    cfg = DHVRConfig(num_trial=500, max_correspondences=128, r_binsize=0.05, t_binsize=0.05,
                     max_target_bin_distance=1e6)
    return DHVRModel(enc, HoughRefiner(channels=8, num_layers=1, k=6, max_bins=256), voxel_size=VOXEL, config=cfg)






def _changed(wrapper: TTAWrapper, params: dict[str, torch.Tensor], prefix: str) -> list[str]:
    live = dict(wrapper.named_parameters())
    return [n for n, p in params.items() if n.startswith(prefix) and not torch.equal(p, live[n].detach())]


class _BackboneChecks:
    """Checks shared by every backbone; subclasses set ``build`` and the name prefix of their rejector."""

    @pytest.fixture(scope="class")
    @classmethod
    def pair(cls):
        return surface_pair(seed=0, n=200)

    def test_primary_loss_backward_reaches_the_head(self, pair):
        model = self.build().train()
        result = model(pair.source, pair.target)
        loss = model.primary_loss(pair.source, pair.target, result, pair.T_target_source)
        assert loss.ndim == 0 and math.isfinite(float(loss.detach()))
        loss.backward()
        nonzero = [n for n, p in model.named_parameters() if p.grad is not None and bool(p.grad.abs().sum() > 0)]
        assert any(("model." + n).startswith(self.head_prefix) for n in nonzero), nonzero

    def test_tta_adapts_a_copy_and_leaves_the_module_untouched(self, pair):
        wrapper = TTAWrapper(self.build(), aux_tasks=self.tta_tasks, steps=2, lr=LR)
        before = snapshot(wrapper)
        for _ in range(2):
            out = wrapper(pair)
            assert out.extras["tta"].finite and out.extras["tta"].accepted
            assert out.extras["tta"].skipped_tasks == []  # every task here reaches the parameters
            assert out.transform.shape == (4, 4) and bool(torch.isfinite(out.transform).all())
        assert_bit_identical(wrapper, before)
        adapted = wrapper.adapt(pair).params
        assert _changed(wrapper, adapted, "model.encoder."), "the encoder did not adapt"
        assert_bit_identical(wrapper, before)

    def test_steps_zero_equals_plain_register(self, pair):
        wrapper = TTAWrapper(self.build(), aux_tasks=self.tta_tasks, steps=0, lr=LR)
        plain = wrapper.register(pair)
        adapted = wrapper(pair)
        assert torch.equal(adapted.transform, plain.transform)
        assert torch.equal(adapted.correspondences, plain.correspondences)

    @pytest.mark.parametrize("first_order", [False, True], ids=["second-order", "first-order"])
    def test_meta_step_updates_the_model(self, pair, first_order):
        wrapper = TTAWrapper(self.build(), aux_tasks=self.tta_tasks, steps=1, lr=LR)
        before = snapshot(wrapper)
        trainer = MetaAuxTrainer(wrapper, inner_steps=1, inner_lr=LR, outer_lr=1e-3, first_order=first_order)
        log = trainer.meta_step([pair])
        assert math.isfinite(log["primary_loss"]) and math.isfinite(log["aux_loss"])
        assert log["grad_norm"] > 0
        moved = [k for k, v in wrapper.state_dict().items() if v.is_floating_point() and not torch.equal(v, before[k])]
        # The outer (primary) gradient reaches the rejector; the encoder gets none through index-valued matching.
        assert any(k.startswith(self.head_prefix) for k in moved), f"the meta step did not update {self.head_prefix}"
        assert any(k.startswith("aux_tasks.") for k in moved), "the auxiliary branch was not updated"
        encoder_moved = any(k.startswith("model.encoder.") for k in moved)
        assert not encoder_moved, "with descriptor_weight 0 the encoder has no primary gradient"

    def test_descriptor_weight_lets_meta_training_update_the_encoder(self, pair):
        model = self.build()
        model.descriptor_weight = 1.0
        wrapper = TTAWrapper(model, aux_tasks=self.tta_tasks, steps=1, lr=LR)
        before = snapshot(wrapper)
        MetaAuxTrainer(wrapper, inner_steps=1, inner_lr=LR, outer_lr=1e-3).meta_step([pair])
        moved = [k for k, v in wrapper.state_dict().items() if v.is_floating_point() and not torch.equal(v, before[k])]
        assert any(k.startswith("model.encoder.") for k in moved)

    def test_descriptor_loss_prefers_aligned_features(self, pair):
        model = self.build().eval()
        result = model(pair.source, pair.target)
        from pcr_tta.backbones.losses import positive_pairs

        g = torch.Generator().manual_seed(0)
        f_src = torch.nn.functional.normalize(torch.randn(result.source_points.shape[0], 8, generator=g), dim=1)
        f_tgt = torch.nn.functional.normalize(torch.randn(result.target_points.shape[0], 8, generator=g), dim=1)
        result.extras.update(source_features=f_src, target_features=f_tgt)
        random_loss = float(model.descriptor_loss(result, pair.T_target_source))
        # Give each target point the feature of its ground-truth source neighbour: positives now agree exactly.
        pos = positive_pairs(result.source_points, result.target_points, pair.T_target_source, 1.5 * model.voxel_size)
        aligned = f_tgt.clone()
        aligned[pos[:, 1]] = f_src[pos[:, 0]]
        result.extras["target_features"] = aligned
        assert float(model.descriptor_loss(result, pair.T_target_source)) < random_loss

    tta_tasks = ALL_TASKS


class TestPointDSCModelTTA(_BackboneChecks):
    build = staticmethod(pointdsc_model)
    head_prefix = "model.pointdsc."


class TestDGRModelTTA(_BackboneChecks):
    build = staticmethod(dgr_model)
    head_prefix = "model.inlier_net."


class TestDHVRModelTTA(_BackboneChecks):
    """DHVR's rejector (Hough voting) has no gradient: its correspondence task contributes a zero gradient."""

    build = staticmethod(dhvr_model)
    head_prefix = "model.refiner."
    tta_tasks = ("reconstruction", "byol")

    @pytest.mark.parametrize("tasks", [["correspondence"], ["correspondence", "entropy"]])
    def test_tasks_that_read_only_pseudo_logits_cannot_adapt_it_and_are_refused_by_name(self, tasks):
        with pytest.raises(ValueError, match="correspondence.*carry no gradient to DHVRModel"):
            TTAWrapper(self.build(), aux_tasks=tasks, steps=2, lr=LR)
        TTAWrapper(self.build(), aux_tasks=tasks, steps=0)  # nothing to adapt, nothing refused

    def test_correspondence_task_is_left_out_and_that_changes_no_gradient(self, pair, monkeypatch):
        """Its loss is a constant of every parameter (matching gives indices, the logits are pseudo logits), so
        leaving it out gives bit-identical adapted parameters, at a fraction of the cost."""
        from pcr_tta.auxiliary import CorrespondenceClassification

        wrapper = TTAWrapper(self.build(), aux_tasks=ALL_TASKS, steps=2, lr=LR)
        assert wrapper.constant_tasks() == ["correspondence"]
        lean = wrapper.adapt(pair)
        assert lean.diagnostics.skipped_tasks == ["correspondence"]
        assert all(set(t) == {"reconstruction", "byol"} for t in lean.diagnostics.task_losses)
        monkeypatch.setattr(CorrespondenceClassification, "differentiable_for", lambda self, model: True)
        full = wrapper.adapt(pair)
        assert full.diagnostics.skipped_tasks == [] and "correspondence" in full.diagnostics.task_losses[0]
        assert lean.params.keys() == full.params.keys()
        assert all(torch.equal(lean.params[n], full.params[n]) for n in lean.params)
        # The reported loss is L_aux without the constant term: the full one minus λ_cc · ℓ_cc.
        lam = dict(zip(wrapper.balancer.names, wrapper.balancer.weights().tolist()))
        cc = full.diagnostics.task_losses[0]["correspondence"]
        assert lean.diagnostics.losses[0] == pytest.approx(full.diagnostics.losses[0] - lam["correspondence"] * cc)

    def test_all_tasks_including_correspondence_still_adapt_the_encoder(self, pair):
        wrapper = TTAWrapper(self.build(), aux_tasks=ALL_TASKS, steps=2, lr=LR)
        before = snapshot(wrapper)
        out = wrapper(pair)
        assert out.extras["tta"].finite
        assert _changed(wrapper, wrapper.adapt(pair).params, "model.encoder.")
        assert_bit_identical(wrapper, before)


# ------------------------------------------------------------------------ faithful heads (official architectures)
def dgr_faithful_model() -> DGRModel:
    """DGR with its own inlier network, ResUNetBN2C(D=6), at tiny widths."""
    enc = _encoder()
    net = DGRSparseInlierNet(channels=(4, 4, 8, 8), tr_channels=(4, 4, 4, 8))
    cfg = DGRConfig(min_weight_sum=0, min_weight_ratio=0, max_correspondences=64)
    return DGRModel(enc, net, voxel_size=VOXEL, config=cfg)


def dhvr_faithful_model() -> DHVRModel:
    """DHVR with its own refiner, SimpleNetBN(D=6), at tiny widths and upstream's settings (fewer triplets)."""
    enc = _encoder()
    refiner = DHVRSparseRefiner(channels=(4, 4, 8), tr_channels=(4, 4, 4))
    cfg = DHVRConfig.upstream(num_trial=500, max_correspondences=128, r_binsize=0.05, t_binsize=0.05,
                              max_target_bin_distance=1e6)
    return DHVRModel(enc, refiner, voxel_size=VOXEL, config=cfg)


class TestDGRSparseInlierNetTTA(_BackboneChecks):
    build = staticmethod(dgr_faithful_model)
    head_prefix = "model.inlier_net."
    # The correspondence task runs the 6-D inlier network several times per step; the two cheaper tasks keep this
    # class fast while still adapting the encoder (the correspondence task is covered with the k-NN head above).
    tta_tasks = ("reconstruction", "byol")


class TestDHVRSparseRefinerTTA(_BackboneChecks):
    build = staticmethod(dhvr_faithful_model)
    head_prefix = "model.refiner."
    tta_tasks = ("reconstruction", "byol")
