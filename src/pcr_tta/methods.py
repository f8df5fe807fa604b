"""A registry of registration methods under one names API (used by the ``pcr-tta`` CLI).

Every method is built as ``build_method(name, preset=..., checkpoint=..., tta=..., **options)`` and returns a
callable ``pair -> RegistrationResult`` whose ``transform`` is ``T_target_source`` (4x4, ``y = R x + t``, source →
target). The callable never reads ``pair.T_target_source`` (the evaluator hides it anyway).

Registered names: ``fpfh-ransac`` (1M iterations), ``fpfh-ransac-4m`` (4M), ``fgr``, ``fpfh-ransac-icp``,
``reference`` (the library's :class:`~pcr_tta.models.ReferenceModel` inside a :class:`~pcr_tta.TTAWrapper`),
``dgr`` and ``dhvr``, the shipped models (:data:`pcr_tta.zoo.SHIPPED_MODELS`, :func:`pcr_tta.pretrained`) and
``trained`` (a ``final.pt`` written by ``pcr-tta train``, given as ``checkpoint=``).

``dgr`` and ``dhvr`` run an official DGR / DHVR checkpoint (pure PyTorch, no MinkowskiEngine), see
:func:`pcr_tta.adapters._common.official_method`; ``dhvr`` also needs ``fcgf_checkpoint=``.
"""

from __future__ import annotations

import math
import os
import warnings
from typing import Any, Callable

from .metrics import PRESETS
from .types import RegistrationPair, RegistrationResult
from .zoo import SHIPPED_MODELS

__all__ = ["Method", "build_method", "available_methods", "register_method", "method_voxel_size"]

Method = Callable[[RegistrationPair], RegistrationResult]
_Builder = Callable[..., Method]
_REGISTRY: dict[str, _Builder] = {}
_CLASSICAL: set[str] = set()


def register_method(name: str, *, classical: bool = False) -> Callable[[_Builder], _Builder]:
    """Decorator registering ``builder(*, preset, checkpoint, tta, **options) -> Method`` under ``name``.

    Args:
        name: the public method name (lower case, dashes).
        classical: the method has no learned weights and is safe to run in worker processes.

    Raises:
        ValueError: ``name`` is already registered.
    """

    def decorate(builder: _Builder) -> _Builder:
        if name in _REGISTRY:
            raise ValueError(f"method {name!r} is already registered")
        _REGISTRY[name] = builder
        if classical:
            _CLASSICAL.add(name)
        return builder

    return decorate


def available_methods() -> list[str]:
    """Sorted names accepted by :func:`build_method`."""
    return sorted(_REGISTRY)


def is_classical(name: str) -> bool:
    """Whether ``name`` is a classical (weight-free, process-parallel-safe) method."""
    return name in _CLASSICAL


def _check_preset(preset: str) -> None:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")


def method_voxel_size(preset: str, voxel_size: float | None = None) -> float:
    """The classical voxel size for ``preset`` (5 cm indoor, 30 cm outdoor) unless ``voxel_size`` overrides it."""
    from .baselines import BASELINE_PRESETS

    _check_preset(preset)
    return float(voxel_size) if voxel_size is not None else BASELINE_PRESETS[preset].voxel_size


def build_method(
    name: str,
    *,
    preset: str = "indoor",
    checkpoint: str | os.PathLike[str] | None = None,
    tta: bool = False,
    **options: Any,
) -> Method:
    """Build a registration callable by name.

    Args:
        name: one of :func:`available_methods`.
        preset: ``"indoor"`` or ``"outdoor"`` (voxel sizes and distances, see :data:`pcr_tta.baselines.BASELINE_PRESETS`).
        checkpoint: weights for learned methods (a :class:`~pcr_tta.MetaAuxTrainer` checkpoint); classical
            methods reject it.
        tta: adapt per pair (learned methods only; classical ones reject ``tta=True``).
        **options: method-specific keywords. Classical methods: ``voxel_size=`` (metres; default the preset's),
            ``seed=`` (per-pair Open3D seeds for RANSAC and FGR are derived from it and the pair name),
            ``max_iterations=``, ``confidence=`` (RANSAC), ``ransac_distance_mult=`` (RANSAC/FGR inlier distance in
            voxels; default the preset's), ``voxelize=False`` (no voxel grid; ``voxel_size`` still scales the
            radii). ``reference``: ``voxel_size=`` overrides the model's own preprocessing voxel (the one it was
            trained with, from the checkpoint), ``seed=``, and :class:`~pcr_tta.TTAWrapper` keywords (``steps=``,
            ``lr=``...).

    Returns:
        A callable ``RegistrationPair -> RegistrationResult``.

    Raises:
        ValueError: unknown name (the message lists the known ones) or preset, or an option the method rejects.
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown method {name!r}; available methods: {', '.join(available_methods())}")
    _check_preset(preset)
    return _REGISTRY[name](preset=preset, checkpoint=checkpoint, tta=tta, **options)


# ------------------------------------------------------------------------------------------------ classical


class _Classical:
    """Picklable callable (so ``multiprocessing`` workers can receive it)."""

    def __init__(self, kind: str, preset: str, voxel_size: float | None, seed: int | None,
                 max_iterations: int, icp: bool, *, confidence: float = 0.999,
                 ransac_distance_mult: float | None = None, voxelize: bool = True,
                 normal_orientation: str = "none") -> None:
        from .baselines import BASELINE_PRESETS, BaselineConfig

        base = BASELINE_PRESETS[preset]
        self.voxel_size = method_voxel_size(preset, voxel_size)
        if ransac_distance_mult is not None and not (isinstance(ransac_distance_mult, (int, float))
                                                     and math.isfinite(ransac_distance_mult)
                                                     and ransac_distance_mult > 0):
            raise ValueError(f"ransac_distance_mult must be a positive number of voxels, got {ransac_distance_mult!r}")
        if isinstance(confidence, bool) or not isinstance(confidence, (int, float)) or not 0.0 < confidence <= 1.0:
            raise ValueError(f"confidence must be in (0, 1], got {confidence!r}")
        self.config = BaselineConfig(
            voxel_size=self.voxel_size,
            normal_radius_mult=base.normal_radius_mult,
            feature_radius_mult=base.feature_radius_mult,
            ransac_distance_mult=base.ransac_distance_mult if ransac_distance_mult is None else ransac_distance_mult,
            icp_distance_mult=base.icp_distance_mult,
            voxelize=bool(voxelize),
            normal_orientation=normal_orientation,
        )
        self.kind, self.seed, self.max_iterations, self.icp = kind, seed, max_iterations, icp
        self.confidence = float(confidence)

    def pair_seed(self, name: str) -> int | None:
        """The Open3D seed used for pair ``name``: a function of (``seed``, ``name``) only, so results do not
        depend on pair order, on what ran earlier in the process, or on how pairs are split over workers."""
        if self.seed is None:
            return None
        return (int(self.seed) * 1_000_003 + _stable_hash(name)) % (2**31 - 1)

    def __call__(self, pair: RegistrationPair) -> RegistrationResult:
        from . import baselines

        return baselines.register_fpfh(
            pair.source, pair.target, kind=self.kind, voxel_size=self.voxel_size, config=self.config,
            seed=self.pair_seed(pair.name), max_iterations=self.max_iterations, confidence=self.confidence,
            icp=self.icp,
        )


def _stable_hash(text: str) -> int:
    import zlib

    return zlib.crc32(text.encode("utf-8"))


def _classical_builder(kind: str, iterations: int, icp: bool) -> _Builder:
    def build(*, preset: str, checkpoint: Any, tta: bool, voxel_size: float | None = None, seed: int | None = 0,
              max_iterations: int | None = None, confidence: float = 0.999,
              ransac_distance_mult: float | None = None, voxelize: bool = True,
              normal_orientation: str = "none") -> Method:
        if checkpoint is not None:
            raise ValueError("classical methods take no checkpoint")
        if tta:
            raise ValueError("classical methods have no parameters to adapt; use tta=False")
        return _Classical(kind, preset, voxel_size, seed, max_iterations or iterations, icp, confidence=confidence,
                          ransac_distance_mult=ransac_distance_mult, voxelize=voxelize,
                          normal_orientation=normal_orientation)

    return build


register_method("fpfh-ransac", classical=True)(_classical_builder("ransac", 1_000_000, False))
register_method("fpfh-ransac-4m", classical=True)(_classical_builder("ransac", 4_000_000, False))
register_method("fgr", classical=True)(_classical_builder("fgr", 0, False))
register_method("fpfh-ransac-icp", classical=True)(_classical_builder("ransac", 1_000_000, True))


# ------------------------------------------------------------------------------------------------ learned


@register_method("reference")
def _build_reference(*, preset: str, checkpoint: str | os.PathLike[str] | None, tta: bool,
                     voxel_size: float | None = None, seed: int | None = 0, **wrapper_options: Any) -> Method:
    import torch

    from .models.reference import ReferenceConfig, ReferenceModel
    from .wrapper import TTAWrapper

    state = None
    if checkpoint is not None:
        path = os.fspath(checkpoint)
        if not os.path.isfile(path):
            raise ValueError(f"checkpoint {path!r} does not exist")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - re-raised with the file name
            raise ValueError(f"cannot read checkpoint {path!r}: {exc}") from exc
        if not isinstance(state, dict) or "wrapper" not in state:
            raise ValueError(f"{path!r} is not a pcr_tta MetaAuxTrainer checkpoint (no 'wrapper' key)")
    # A trainer checkpoint records the model configuration, the tasks and the TTA settings it was trained with.
    saved_config = dict((state or {}).get("model_config") or {})
    if voxel_size is not None:
        saved_config["voxel_size"] = voxel_size
    options = {**dict((state or {}).get("tta") or {}), **wrapper_options}
    if (state or {}).get("aux_tasks"):
        options.setdefault("aux_tasks", list(state["aux_tasks"]))
    model = ReferenceModel(ReferenceConfig(**saved_config))
    wrapper = TTAWrapper(model, seed=0 if seed is None else int(seed), **options)
    if state is None:
        warnings.warn(
            "method 'reference' without --checkpoint: using an UNTRAINED model (random weights); its numbers are "
            "meaningless except as a smoke test",
            RuntimeWarning,
            stacklevel=3,
        )
    else:
        try:
            wrapper.load_state_dict(state["wrapper"])
        except RuntimeError as exc:
            raise ValueError(f"checkpoint {path!r} does not fit the reference model: {exc}") from exc
    wrapper.eval()

    def run(pair: RegistrationPair) -> RegistrationResult:
        return wrapper(pair) if tta else wrapper.register(pair)

    run.wrapper = wrapper  # type: ignore[attr-defined]
    return run


@register_method("dgr")
def _build_dgr(**kwargs: Any) -> Method:
    from .adapters._common import official_method

    return official_method("dgr", **kwargs)


@register_method("dhvr")
def _build_dhvr(**kwargs: Any) -> Method:
    from .adapters._common import official_method

    return official_method("dhvr", **kwargs)


def _wrapper_method(wrapper: Any, tta: bool, options: dict[str, Any], name: str) -> Method:
    from .zoo import with_settings

    with_settings(wrapper, options, f"method {name!r}")

    def run(pair: RegistrationPair) -> RegistrationResult:
        return wrapper(pair) if tta else wrapper.register(pair)

    run.wrapper = wrapper  # type: ignore[attr-defined]
    return run


def _pretrained_builder(model_name: str) -> _Builder:
    def build(*, preset: str, checkpoint: Any, tta: bool, seed: int | None = 0, **options: Any) -> Method:
        from .zoo import pretrained

        if checkpoint is not None:
            raise ValueError(f"method {model_name!r} is a shipped model and takes no checkpoint; for your own "
                             "trained model use method 'trained' with its final.pt")
        # Its own voxel size and thresholds come with the weights; the preset only chooses recall thresholds.
        return _wrapper_method(pretrained(model_name), tta, options, model_name)

    return build


# The shipped models (pcr_tta.pretrained); registered by name so that they are listed even where weights are
# missing, in which case building them says so.
for _name in SHIPPED_MODELS:
    register_method(_name)(_pretrained_builder(_name))


@register_method("trained")
def _build_trained(*, preset: str, checkpoint: str | os.PathLike[str] | None, tta: bool, seed: int | None = 0,
                   **options: Any) -> Method:
    """A model trained with ``pcr-tta train``: ``checkpoint`` is its ``final.pt``."""
    from .training import load_trained

    if checkpoint is None:
        raise ValueError("method 'trained' needs checkpoint= (the final.pt written by `pcr-tta train`)")
    wrapper, _ = load_trained(checkpoint)
    return _wrapper_method(wrapper, tta, options, "trained")
