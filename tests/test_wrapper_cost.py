"""Specification of the wrapper's cost machinery: reuse across steps is exact, draws are per call or per step,
scoped adaptation selects the documented parameters, and the profile accounts for the call."""

from __future__ import annotations

import pytest
import torch
from helpers import seeded, surface_pair, tiny_model

from pcr_tta import TTAWrapper
from pcr_tta.auxiliary import AuxContext, AuxiliaryTask, EncodingCache, cache_level
from pcr_tta.backbones import FCGFConfig, FCGFEncoder, PointDSC, PointDSCModel
from pcr_tta.functional import call_method, inner_loop

VOXEL = 0.02
SCOPES = {
    "all": ("shared", "primary", "auxiliary"),
    "tail": ("encoder_tail", "primary", "auxiliary"),
    "heads": ("primary", "auxiliary"),
    "norm": ("norm", "primary", "auxiliary"),
}


def fcgf_model():
    def make():
        head = PointDSC(num_layers=1, num_channels=8, k=8, inlier_threshold=2 * VOXEL, sigma_d=2 * VOXEL,
                        nms_radius=2 * VOXEL, generator=torch.Generator().manual_seed(0))
        return PointDSCModel(FCGFEncoder(FCGFConfig.tiny(voxel_size=VOXEL)), head, voxel_size=VOXEL,
                             max_correspondences=64)

    return seeded(make)


MODELS = {"reference": lambda: tiny_model(max_points=120), "fcgf-pointdsc": fcgf_model}


@pytest.fixture(scope="module")
def pair():
    return surface_pair(3, n=160)


def build(model_name: str, **kw) -> TTAWrapper:
    kw.setdefault("lr", 1e-2)
    kw.setdefault("steps", 3)
    return seeded(lambda: TTAWrapper(MODELS[model_name](), **kw))


class TestEncoderSplit:
    @pytest.mark.parametrize("model_name", sorted(MODELS))
    @pytest.mark.parametrize("level", ["geometry", "tail"])
    def test_prefix_then_suffix_is_encode_bit_for_bit(self, model_name, level, pair):
        model = MODELS[model_name]().eval()
        pts = model.preprocess(pair.source)
        with torch.no_grad():
            direct = model.encode(pts)
            split = model.encode_suffix(model.encode_prefix(pts, level), level)
        assert torch.equal(direct, split)

    @pytest.mark.parametrize("model_name", sorted(MODELS))
    def test_tail_parameters_are_the_last_layers_of_the_encoder(self, model_name):
        model = MODELS[model_name]()
        tail = model.encoder_tail()
        shared = model.parameter_groups()["shared"]
        assert tail and set(tail) < set(shared)

    def test_a_model_without_split_uses_the_points_as_geometry(self, pair):
        class Plain(type(tiny_model())):
            encoder_split_module = None

        model = seeded(lambda: Plain(tiny_model().config)).eval()
        assert model.encoder_tail() == []
        assert model.encode_prefix(pair.source, "geometry") is pair.source
        with pytest.raises(NotImplementedError):
            model.encode_prefix(pair.source, "tail")


class TestCacheLevel:
    @pytest.mark.parametrize(
        "scope, level", [("all", "geometry"), ("tail", "tail"), ("heads", "features"), ("norm", "geometry")]
    )
    def test_level_follows_the_adapted_scope(self, scope, level):
        w = build("fcgf-pointdsc", adapt=SCOPES[scope])
        assert cache_level(w.model, set(w.adapt_names), "model.") == level

    def test_memo_is_keyed_by_identity_not_value(self, pair):
        model = tiny_model().eval()
        cache = EncodingCache("features")
        pts = model.preprocess(pair.source)
        a = cache.encode(model, pts)
        b = cache.encode(model, pts)
        c = cache.encode(model, pts.clone())
        assert a is b and torch.equal(a, c) and (cache.hits, cache.misses) == (1, 2)


class TestReuseIsExact:
    @pytest.mark.parametrize("model_name", sorted(MODELS))
    @pytest.mark.parametrize("scope", sorted(SCOPES))
    @pytest.mark.parametrize("resample", ["call", "step"])
    def test_same_losses_and_transform_with_and_without_reuse(self, model_name, scope, resample, pair):
        fast = build(model_name, adapt=SCOPES[scope], resample=resample)
        slow = build(model_name, adapt=SCOPES[scope], resample=resample, reuse_encodings=False)
        a, b = fast(pair), slow(pair)
        da, db = a.extras["tta"], b.extras["tta"]
        assert da.cache_level != "none" and db.cache_level == "none"
        assert da.losses == db.losses and len(da.losses) == 3
        assert torch.equal(a.transform, b.transform)

    def test_step_resampling_is_the_per_step_objective(self, pair):
        """``resample="step"`` draws anew before every step: the same as stepping on ``aux_objective`` itself."""
        w = build("reference", resample="step", reuse_encodings=False)
        got = w.adapt(pair)
        src_p, tgt_p = w.model.preprocess(pair.source), w.model.preprocess(pair.target)
        live = dict(w.named_parameters())
        ctx = AuxContext(generator=torch.Generator().manual_seed(w.seed),
                         reference={n: p.detach() for n, p in live.items()}, prefixes=w.module_prefixes())
        state = w.functional_state()
        start = {n: live[n].detach().clone().requires_grad_(True) for n in w.adapt_names}
        with torch.enable_grad(), w.norm_mode():
            ref = inner_loop(lambda p: call_method(w, {**state, **p}, "aux_objective", src_p, tgt_p, ctx), start,
                             w.config)
        assert got.diagnostics.losses == ref.losses
        for n in w.adapt_names:
            assert torch.equal(got.params[n], ref.params[n].detach())

    def test_call_resampling_descends_one_fixed_objective(self, pair):
        """With draws fixed per call and lr = 0 every step sees the same loss; per-step draws differ."""
        fixed = build("reference", lr=0.0).adapt(pair).diagnostics.losses
        fresh = build("reference", lr=0.0, resample="step").adapt(pair).diagnostics.losses
        assert len(set(fixed)) == 1 and len(set(fresh)) == 3
        assert fixed[0] == fresh[0]  # the first draw is the same in both modes


class TestScopes:
    def test_groups_name_the_documented_parameters(self):
        w = build("fcgf-pointdsc")
        groups = w.parameter_groups()
        assert groups["encoder_tail"] and all(".net.conv1_tr." in n or ".net.final." in n
                                              for n in groups["encoder_tail"])
        norm_types = (torch.nn.modules.batchnorm._NormBase, torch.nn.LayerNorm, torch.nn.GroupNorm)
        expected = {f"{m}.{p}" for m, mod in w.named_modules() if m.startswith("model.") and isinstance(mod, norm_types)
                    for p, _ in mod.named_parameters(recurse=False)}
        assert groups["norm"] and set(groups["norm"]) == expected

    @pytest.mark.parametrize("scope", sorted(SCOPES))
    def test_only_the_scope_moves(self, scope, pair):
        w = build("fcgf-pointdsc", adapt=SCOPES[scope])
        adapted = w.adapt(pair).params
        assert set(adapted) == set(w.adapt_names)
        live = dict(w.named_parameters())
        moved = {n for n in adapted if not torch.equal(adapted[n], live[n])}
        assert moved and moved <= set(w.adapt_names)


class RecordingTask(AuxiliaryTask):
    name = "recording"

    def __init__(self) -> None:
        super().__init__()
        self.sizes: list[int] = []

    def loss(self, model, source, target, ctx=None):
        self.sizes += [source.shape[0], target.shape[0]]
        return model.encode(source).mean() + model.encode(target).mean()


class TestAuxPoints:
    def test_tasks_see_at_most_aux_points_and_registration_all(self, pair):
        task = RecordingTask()
        w = seeded(lambda: TTAWrapper(tiny_model(max_points=150), aux_tasks=[task], steps=2, lr=1e-3,
                                      aux_points=40))
        out = w(pair)
        assert task.sizes and max(task.sizes) == 40
        assert out.source_points.shape[0] == w.model.preprocess(pair.source).shape[0] > 40

    @pytest.mark.parametrize("step", ["joint_step", "meta_step"])
    def test_training_sees_what_adaptation_sees(self, step, pair):
        from pcr_tta import MetaAuxTrainer

        task = RecordingTask()
        w = seeded(lambda: TTAWrapper(tiny_model(max_points=150), aux_tasks=[task], steps=1, lr=1e-3,
                                      aux_points=40))
        getattr(MetaAuxTrainer(w, inner_steps=1), step)([pair])
        assert task.sizes and max(task.sizes) == 40

    @pytest.mark.parametrize("bad", [2, 0, -5, 2.5, True])
    def test_bad_aux_points(self, bad):
        with pytest.raises(ValueError, match="aux_points"):
            TTAWrapper(tiny_model(), aux_points=bad)


class TestProfile:
    def test_phases_account_for_the_call(self, pair):
        w = build("reference", accept="loss_decreased")
        diag = w(pair).extras["tta"]
        for key in ("preprocess", "plans", "loss", "grad", "update", "final_loss", "register", "register_base"):
            assert diag.phases[key] >= 0.0
        assert sum(diag.phases.values()) <= diag.total_seconds * 1.05 + 1e-3
        assert diag.cache_level == "tail"  # the default adapts the encoder tail


class TestMetaTrainingReuse:
    @pytest.mark.parametrize("first_order", [False, True])
    @pytest.mark.parametrize("scope", ["all", "tail", "heads"])
    def test_meta_gradient_is_the_same_with_and_without_reuse(self, scope, first_order, pair):
        """The trainer's inner loop reuses encoder work like test time; the outer gradient must not change
        (second order: the reused part keeps its graph, since the inner gradient depends on it)."""
        from pcr_tta import MetaAuxTrainer

        grads = []
        for reuse in (True, False):
            w = build("reference", adapt=SCOPES[scope], reuse_encodings=reuse)
            trainer = MetaAuxTrainer(w, inner_steps=2, inner_lr=1e-2, first_order=first_order,
                                     outer_optimizer="sgd", outer_lr=1.0, grad_clip=None)
            before = {n: p.detach().clone() for n, p in w.named_parameters()}
            trainer.meta_step([pair])  # plain SGD with lr 1: the update is minus the meta-gradient
            grads.append({n: before[n] - p.detach() for n, p in w.named_parameters()})
        assert any(g.abs().max() > 0 for g in grads[0].values())
        for n in grads[0]:
            torch.testing.assert_close(grads[0][n], grads[1][n], rtol=1e-4, atol=1e-6, msg=n)
