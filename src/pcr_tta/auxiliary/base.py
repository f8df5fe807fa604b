"""The auxiliary-task interface and the shared pieces tasks are built from."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, ClassVar, Mapping

import torch
from torch import Tensor, nn

from ..functional import call_method
from ..geometry import pairwise_distances
from .encodings import EncodingCache

if TYPE_CHECKING:
    from ..protocol import RegistrationModel

__all__ = ["AuxiliaryTask", "AuxContext", "register_task", "build_task", "available_tasks"]


@dataclass
class AuxContext:
    """What an auxiliary task may use besides the model and the two clouds (never the ground truth).

    Attributes:
        generator: source of all randomness (augmentations, subsampling, random motions).
        reference: parameters/buffers of the *target network* keyed like the enclosing
            :class:`~pcr_tta.TTAWrapper`'s ``named_parameters()`` — the pre-adaptation copy at test time and in the
            meta-training inner loop, the EMA copy during joint training. ``None`` means "the current parameters,
            detached" (stop-gradient).
        prefixes: ``id(module) -> "dotted.prefix."`` for modules inside the wrapper, so a task can look up the
            reference tensors of any module it holds.
        encodings: per-call memo of encoder work that cannot change across adaptation steps (``None``: encode
            from scratch every time). Tasks encode through :meth:`encode` so they benefit from it.
        constant_tasks: names of tasks whose loss is a constant of the adapted parameters
            (:meth:`AuxiliaryTask.differentiable_for` is ``False``); test-time adaptation leaves them out of the
            objective. Empty in training.
    """

    generator: torch.Generator = field(default_factory=lambda: torch.Generator().manual_seed(0))
    reference: Mapping[str, Tensor] | None = None
    prefixes: Mapping[int, str] = field(default_factory=dict)
    encodings: EncodingCache | None = None
    constant_tasks: frozenset[str] = frozenset()

    def encode(self, model: "RegistrationModel", points: Tensor) -> Tensor:
        """``model.encode(points)`` with the current parameters, through the per-call memo when there is one."""
        if self.encodings is None:
            return model.encode(points)
        return self.encodings.encode(model, points)

    def encode_reference(self, model: "RegistrationModel", points: Tensor) -> Tensor:
        """``model.encode(points)`` with the *reference* parameters (BYOL's target network), without gradients.

        Falls back to the current parameters (detached) when there is no reference.
        """
        with torch.no_grad():
            state = self.reference_state(model)
            if not state:  # stop-gradient of the current parameters; kept out of the memo (it may hold graphs)
                return model.encode(points)
            if self.encodings is None:
                return call_method(model, state, "encode", points)
            return call_method(model, state, "encode_suffix", self.encodings.geometry(model, points), "geometry")

    def reference_state(self, module: nn.Module) -> dict[str, Tensor] | None:
        """The reference tensors of ``module`` (names relative to it), or ``None`` when there is no reference."""
        if self.reference is None:
            return None
        prefix = self.prefixes.get(id(module))
        if prefix is None:
            return None
        return {k[len(prefix) :]: v for k, v in self.reference.items() if k.startswith(prefix)}


class AuxiliaryTask(nn.Module):
    """A self-supervised task that shares the registration model's encoder.

    Subclasses own their heads as child modules (so they are trained, checkpointed and adapted like any other
    parameter) and implement :meth:`loss`. A task receives the two clouds only — never the ground-truth transform.
    Instantiating a subclass that does not implement :meth:`loss` raises ``TypeError``.

    Not an ``abc.ABC``: ``ABCMeta`` cannot be combined with the classes ``higher.monkeypatch`` builds over a
    module's type ("consistent method resolution order"), and user-written ``higher`` meta-learning loops over a
    :class:`~pcr_tta.TTAWrapper` must work.

    Attributes:
        name: registry name, also the key of the task's weight in the loss balancer.
        reads_only_reject: the loss reaches parameters only through ``model.reject`` (matching gives indices), so
            it carries no gradient to a model whose ``differentiable_rejection`` is ``False`` (see
            :meth:`differentiable_for`).
    """

    name: ClassVar[str] = "auxiliary"
    reads_only_reject: ClassVar[bool] = False

    def __new__(cls, *args, **kwargs):
        if getattr(cls, "loss", None) is AuxiliaryTask.loss:
            raise TypeError(
                f"can't instantiate auxiliary task {cls.__name__}: it must implement "
                "loss(self, model, source, target, ctx=None) -> scalar Tensor"
            )
        return super().__new__(cls)

    def loss(
        self, model: "RegistrationModel", source: Tensor, target: Tensor, ctx: AuxContext | None = None
    ) -> Tensor:
        """Scalar loss computed with the model's *current* parameters (adapted ones inside test-time adaptation).

        Args:
            model: the registration model (call ``model.encode`` / ``match`` / ``reject`` on it).
            source: ``(N, 3)`` preprocessed source points, metres.
            target: ``(M, 3)`` preprocessed target points, metres.
            ctx: randomness and the target-network reference; ``None`` gives a fresh seeded context.
        """
        raise NotImplementedError(f"{type(self).__name__} must implement loss(model, source, target, ctx)")

    # Two-phase form used by test-time adaptation: ``prepare`` makes every random draw and computes everything
    # that does not depend on the adapted parameters; ``loss_from_plan`` the rest. ``loss`` is exactly
    # ``loss_from_plan(prepare(...))``, so a plan may be reused across steps ("draws fixed per call") or drawn
    # anew at each step. Tasks that only implement ``loss`` keep working: their plan is the pair itself.
    def differentiable_for(self, model: "RegistrationModel") -> bool:
        """Whether this task's loss can carry a gradient to ``model``'s (or the task's own) parameters.

        ``False`` marks a loss that is piecewise constant in every parameter (it reads only values the model computes
        without a gradient path): test-time adaptation then leaves it out of the objective, which saves its cost
        and changes no gradient (the balancer's weights are fixed there). Training keeps it, since its value still
        trains the balancer. Default: ``True``, unless the task declares :attr:`reads_only_reject` and the model's
        ``differentiable_rejection`` is ``False``.
        """
        return not self.reads_only_reject or bool(getattr(model, "differentiable_rejection", True))

    def prepare(self, model: "RegistrationModel", source: Tensor, target: Tensor, ctx: AuxContext) -> Any:
        """Random draws and parameter-independent tensors of one loss evaluation (default: the two clouds)."""
        return (source, target)

    def loss_from_plan(self, model: "RegistrationModel", plan: Any, ctx: AuxContext) -> Tensor:
        """The loss for a :meth:`prepare` result, with the model's current parameters."""
        source, target = plan
        return self.loss(model, source, target, ctx)

    def forward(self, model: "RegistrationModel", source: Tensor, target: Tensor, ctx: AuxContext | None = None) -> Tensor:
        return self.loss(model, source, target, ctx)


class PerCloudTask(AuxiliaryTask):
    """A task whose loss is the mean of one per-cloud loss over the source and the target (all built-in tasks).

    Subclasses implement ``_cloud_plan(model, points, ctx)`` (the cloud's random draws and parameter-free tensors,
    drawn source first, then target) and ``_cloud_loss(model, plan, ctx)``.
    """

    def _cloud_plan(self, model: "RegistrationModel", points: Tensor, ctx: AuxContext) -> Any:
        raise NotImplementedError(f"{type(self).__name__} must implement _cloud_plan(model, points, ctx)")

    def _cloud_loss(self, model: "RegistrationModel", plan: Any, ctx: AuxContext) -> Tensor:
        raise NotImplementedError(f"{type(self).__name__} must implement _cloud_loss(model, plan, ctx)")

    def prepare(self, model: "RegistrationModel", source: Tensor, target: Tensor, ctx: AuxContext) -> tuple[Any, Any]:
        """``(source plan, target plan)``: each cloud's random draws and parameter-free tensors (``_cloud_plan``)."""
        return self._cloud_plan(model, source, ctx), self._cloud_plan(model, target, ctx)

    def loss_from_plan(self, model: "RegistrationModel", plan: tuple[Any, Any], ctx: AuxContext) -> Tensor:
        """Mean of the two per-cloud losses with the current parameters."""
        return 0.5 * (self._cloud_loss(model, plan[0], ctx) + self._cloud_loss(model, plan[1], ctx))

    def loss(
        self, model: "RegistrationModel", source: Tensor, target: Tensor, ctx: AuxContext | None = None
    ) -> Tensor:
        ctx = ctx or AuxContext()
        return self.loss_from_plan(model, self.prepare(model, source, target, ctx), ctx)


_REGISTRY: dict[str, Callable[..., AuxiliaryTask]] = {}


def register_task(name: str) -> Callable[[type[AuxiliaryTask]], type[AuxiliaryTask]]:
    """Class decorator making a task constructible by name (``build_task(name, feature_dim=…)``)."""

    def deco(cls: type[AuxiliaryTask]) -> type[AuxiliaryTask]:
        if name in _REGISTRY:
            raise ValueError(f"auxiliary task {name!r} is already registered")
        _REGISTRY[name] = cls
        return cls

    return deco


def available_tasks() -> list[str]:
    """Names accepted by :func:`build_task` and ``TTAWrapper(aux_tasks=[...])``."""
    return sorted(_REGISTRY)


def build_task(name: str, *, feature_dim: int | None = None, **options: Any) -> AuxiliaryTask:
    """Instantiate a registered task by name.

    Args:
        name: a name from :func:`available_tasks`.
        feature_dim: the encoder's output channels, passed to tasks whose constructor takes it (ignored by the
            others, e.g. the head-less correspondence task).
        options: the task's own keyword arguments; a name the task does not take is an error (a misspelt
            option must not be dropped silently).
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown auxiliary task {name!r}; available: {available_tasks()}")
    cls = _REGISTRY[name]
    import inspect

    accepted = inspect.signature(cls).parameters
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        valid = sorted(k for k in accepted if k != "feature_dim")
        raise TypeError(f"auxiliary task {name!r} has no option(s) {unknown}; its options are {valid}")
    if "feature_dim" in accepted:
        if feature_dim is None:
            raise ValueError(f"auxiliary task {name!r} needs feature_dim (the encoder's output channels)")
        options["feature_dim"] = feature_dim
    return cls(**options)


def subsample_indices(n: int, max_points: int | None, generator: torch.Generator, device: torch.device) -> Tensor:
    """Random subset of ``range(n)`` of size ``min(n, max_points)`` (all indices, in order, when no cap)."""
    if max_points is None or n <= max_points:
        return torch.arange(n, device=device)
    return torch.randperm(n, generator=generator)[:max_points].to(device)


def point_spacing(points: Tensor, sample: int = 256) -> Tensor:
    """Median nearest-neighbour spacing of a cloud (a detached scalar, metres), from a deterministic subset.

    Augmentation strengths are expressed in multiples of the spacing so tasks work at any scale (objects in
    centimetres, LiDAR scans in tens of metres).
    """
    with torch.no_grad():
        step = max(1, points.shape[0] // sample)
        q = points[::step]
        d = pairwise_distances(q, points)
        d = d.topk(2, dim=1, largest=False).values[:, 1]
        return d.median().clamp_min(1e-9)


def mlp(sizes: list[int], *, norm: bool = True) -> nn.Sequential:
    """Linear layers with LayerNorm + ReLU between them (LayerNorm: batch-size and norm-policy independent)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            if norm:
                layers.append(nn.LayerNorm(sizes[i + 1]))
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)
