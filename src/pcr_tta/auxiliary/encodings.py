"""Per-call memo of the encoder work that cannot change across adaptation steps.

One test-time adaptation call runs the encoder on the same handful of clouds (the pair, the augmented views of the
tasks) at every step. How much of a pass can be reused depends only on *which* parameters adapt:

============  =====================================================  ==========================================
level         reused across steps (computed once per cloud)          recomputed every step
============  =====================================================  ==========================================
``features``  the whole encoder output (no encoder parameter adapts)  nothing of the encoder
``tail``      everything before the encoder's tail                   the tail (e.g. FCGF's 1x1 output convs)
``geometry``  parameter-free work: voxelisation and kernel maps,     the whole network
              k-NN graphs and edge inputs
``none``      nothing                                                everything (the pre-cache behaviour)
============  =====================================================  ==========================================

Every level gives the same numbers as recomputing (the model's split contract,
:meth:`~pcr_tta.RegistrationModel.encode_prefix`); only the cost differs. The reused part is computed without
autograd unless ``keep_graph`` is set: second-order meta-training needs gradients through it (the inner gradient of
the tail depends on the trunk's parameters), and then the graph is built once and shared by all steps.
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING, Any, Literal

import torch
from torch import Tensor

if TYPE_CHECKING:
    from ..protocol import RegistrationModel

__all__ = ["EncodingCache", "CacheLevel", "cache_level"]

CacheLevel = Literal["none", "geometry", "tail", "features"]


def cache_level(model: "RegistrationModel", adapted: set[str], prefix: str = "") -> CacheLevel:
    """The deepest reuse that is exact when the parameters ``adapted`` change between steps.

    Args:
        model: the registration model.
        adapted: adapted parameter names, relative to the module that holds ``model`` under ``prefix``.
        prefix: ``model``'s dotted prefix in those names (``"model."`` inside a :class:`~pcr_tta.TTAWrapper`).
    """
    shared = {prefix + n for n in model.parameter_groups()["shared"]}
    moving = shared & adapted
    if not moving:
        return "features"
    tail = {prefix + n for n in model.encoder_tail()}
    if tail and moving <= tail:
        return "tail"
    return "geometry"


class EncodingCache:
    """Memo of encoder prefixes for the clouds of one adaptation call, keyed by tensor identity.

    The cache keeps a reference to every cloud it has seen, so an identity can never be reused by another tensor
    while the cache lives. Create one per call (or per meta-training item) and drop it afterwards.

    Args:
        level: how much to reuse (see the module docstring and :func:`cache_level`).
        keep_graph: build the reused part with autograd (second-order meta-training) instead of without.
    """

    def __init__(self, level: CacheLevel = "geometry", *, keep_graph: bool = False) -> None:
        if level not in ("none", "geometry", "tail", "features"):
            raise ValueError(f"level must be 'none', 'geometry', 'tail' or 'features', got {level!r}")
        self.level = level
        self.keep_graph = keep_graph
        self._online: dict[int, tuple[Tensor, Any]] = {}
        self._geometry: dict[int, tuple[Tensor, Any]] = {}
        self.hits = 0
        self.misses = 0

    def _grad_mode(self) -> contextlib.AbstractContextManager:
        return contextlib.nullcontext() if self.keep_graph else torch.no_grad()

    def _memo(self, table: dict, points: Tensor, make) -> Any:
        hit = table.get(id(points))
        if hit is not None and hit[0] is points:
            self.hits += 1
            return hit[1]
        self.misses += 1
        value = make()
        table[id(points)] = (points, value)
        return value

    def geometry(self, model: "RegistrationModel", points: Tensor) -> Any:
        """The parameter-free prefix of ``points`` (valid for any parameters, e.g. a BYOL target network)."""
        with torch.no_grad():
            return self._memo(self._geometry, points, lambda: model.encode_prefix(points, "geometry"))

    def encode(self, model: "RegistrationModel", points: Tensor) -> Tensor:
        """``model.encode(points)`` with the current (possibly adapted) parameters, reusing what cannot change."""
        if self.level == "none":
            return model.encode(points)
        if self.level == "features":
            with self._grad_mode():
                return self._memo(self._online, points, lambda: model.encode(points))
        if self.level == "tail":
            with self._grad_mode():
                state = self._memo(self._online, points, lambda: model.encode_prefix(points, "tail"))
            return model.encode_suffix(state, "tail")
        return model.encode_suffix(self.geometry(model, points), "geometry")
