"""Loading official registration checkpoints safely (shared by the PointDSC, DGR and DHVR adapters).

The official checkpoints come in three layouts (see ``specs/upstream-backbones.md``, implication 10):

* a bare ``state_dict`` (PointDSC ``model_best.pkl``) — loads with ``torch.load(weights_only=True)``;
* a dict that also pickles an ``easydict.EasyDict`` ``config`` (DGR, FCGF) — ``weights_only=True`` refuses it;
* a Lightning checkpoint whose keys carry a ``model.`` prefix (DHVR) — see :func:`strip_prefix`.

:func:`load_checkpoint` never runs arbitrary pickled code unless asked to twice: ``trusted=True`` first unpickles
with an allow-list (torch's own tensor-rebuild functions plus plain stand-ins for ``EasyDict`` /
``argparse.Namespace`` configs and numpy scalars), which turns such configs into plain ``dict`` objects without
importing ``easydict``. Only a file that needs something beyond that list falls back to full unpickling, with a
warning naming the global that forced it.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import types
import warnings
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

__all__ = ["CheckpointError", "load_checkpoint", "strip_prefix", "sha256sum"]

PathLike = str | os.PathLike


class CheckpointError(ValueError):
    """A checkpoint file is corrupt, has the wrong digest, or pickles objects that need ``trusted=True``."""


def sha256sum(path: PathLike, *, chunk_size: int = 1 << 20) -> str:
    """Hex SHA-256 digest of the file at ``path`` (read in ``chunk_size``-byte chunks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk_size), b""):
            digest.update(block)
    return digest.hexdigest()


def strip_prefix(state_dict: Mapping[str, Any], prefix: str, *, drop_others: bool = False) -> dict[str, Any]:
    """Remove ``prefix`` from the keys that start with it (e.g. DHVR's Lightning ``"model."``).

    Args:
        state_dict: mapping of parameter names to tensors.
        prefix: the leading string to remove (matched literally, e.g. ``"model."``).
        drop_others: drop keys that lack the prefix instead of keeping them unchanged.

    Returns:
        A new ``dict`` (the input order is kept).

    Raises:
        ValueError: stripping would map two keys onto the same name.
    """
    if not isinstance(prefix, str) or not prefix:
        raise ValueError(f"prefix must be a non-empty string, got {prefix!r}")
    out: dict[str, Any] = {}
    for key, value in state_dict.items():
        if key.startswith(prefix):
            new = key[len(prefix) :]
        elif drop_others:
            continue
        else:
            new = key
        if new in out:
            raise ValueError(f"stripping {prefix!r} maps two keys onto {new!r}")
        out[new] = value
    return out


def load_checkpoint(
    path: PathLike,
    *,
    sha256: str | None = None,
    trusted: bool | str = False,
    map_location: Any = "cpu",
) -> dict[str, Any]:
    """Load a checkpoint dict, verifying its digest and refusing arbitrary pickled code by default.

    Args:
        path: the checkpoint file (``.pth``, ``.pkl``, ``.ckpt``).
        sha256: expected hex SHA-256 of the file; checked before anything is unpickled.
        trusted: ``"configs"`` allows only configs pickled as ``EasyDict`` / ``argparse.Namespace`` (rebuilt as plain
            ``dict`` by a restricted unpickler that runs none of their code; anything else is still refused).
            ``True`` allows those configs (returned as plain ``dict``) and,
            if even that is not enough, full unpickling. Only pass it for files whose origin you trust.
        map_location: forwarded to :func:`torch.load` (default ``"cpu"``).

    Returns:
        The checkpoint as a ``dict`` (a bare ``state_dict`` comes back as the ``OrderedDict`` it was saved as).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        CheckpointError: digest mismatch, corrupt/truncated file, a top level that is not a dict, or pickled
            objects beyond plain tensors and containers while ``trusted=False``.
    """
    if trusted not in (False, True, "configs"):
        raise ValueError(f"trusted must be False, True or 'configs', got {trusted!r}")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if sha256 is not None:
        expected = sha256.strip().lower()
        actual = sha256sum(path)
        if actual != expected:
            raise CheckpointError(
                f"sha256 mismatch for {path}: expected {expected}, got {actual} "
                "(the download is incomplete or is a different file)"
            )
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        if not _needs_globals(err):
            raise CheckpointError(f"cannot read checkpoint {path}: the file is corrupt or not a torch file ({_reason(err)})") from err
        if trusted is False:
            raise CheckpointError(
                f"checkpoint {path} pickles objects other than tensors and plain containers "
                f"(torch.load(weights_only=True) refused: {_reason(err)}). DGR and FCGF checkpoints store an "
                "EasyDict 'config' like this. If you trust this file, pass trusted=True; it is loaded with an "
                "allow-list that turns such configs into plain dicts."
            ) from err
        obj = _load_trusted(path, map_location, full_fallback=trusted is True)
    except Exception as err:  # torch raises RuntimeError/EOFError/IndexError/... on damaged files
        raise CheckpointError(f"cannot read checkpoint {path}: the file is corrupt or truncated ({_reason(err)})") from err
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"checkpoint {path} holds a {type(obj).__name__}, expected a dict / state_dict")
    return obj if isinstance(obj, dict) else dict(obj)


# ------------------------------------------------------------------------------------------------ internals
class _ConfigStandIn(dict):
    """Receives an ``EasyDict`` / ``Namespace`` while unpickling; never runs the original class's code."""

    def __setstate__(self, state: Any) -> None:
        # EasyDict mirrors its items in __dict__; Namespace keeps everything there. Either way the items win.
        if isinstance(state, tuple) and len(state) == 2:
            state = {**(state[0] or {}), **(state[1] or {})}
        if isinstance(state, Mapping):
            for key, value in state.items():
                self.setdefault(key, value)


_CONFIG_GLOBALS = {
    ("easydict", "EasyDict"),
    ("argparse", "Namespace"),
}


def _numpy_globals() -> dict[tuple[str, str], Any]:
    # Numpy scalars (e.g. a best_val metric) pickle through these; they construct values, never call user code.
    import numpy as np

    allowed: dict[tuple[str, str], Any] = {("numpy", "dtype"): np.dtype}
    try:
        from numpy._core.multiarray import scalar  # numpy >= 2
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core.multiarray import scalar  # type: ignore[no-redef]
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(mod, "scalar")] = scalar
    for name in dir(np.dtypes) if hasattr(np, "dtypes") else ():
        if name.endswith("DType"):
            allowed[("numpy.dtypes", name)] = getattr(np.dtypes, name)
    return allowed


class _UnknownGlobal(pickle.UnpicklingError):
    pass


def _restricted_pickle_module() -> types.ModuleType:
    from torch import _weights_only_unpickler as wou

    torch_allowed = wou._get_allowed_globals()
    numpy_allowed = _numpy_globals()

    class RestrictedUnpickler(pickle.Unpickler):
        def find_class(self, module: str, name: str) -> Any:
            if (module, name) in _CONFIG_GLOBALS:
                return _ConfigStandIn
            if (module, name) in numpy_allowed:
                return numpy_allowed[(module, name)]
            full = f"{module}.{name}"
            if full in torch_allowed:
                return torch_allowed[full]
            if module.startswith("torch") and name.endswith("Storage"):
                return super().find_class(module, name)
            raise _UnknownGlobal(f"global {full} is not on the allow-list")

    mod = types.ModuleType("pcr_tta_restricted_pickle")
    mod.Unpickler = RestrictedUnpickler  # type: ignore[attr-defined]
    mod.load = lambda f, **kw: RestrictedUnpickler(f, **kw).load()  # type: ignore[attr-defined]
    mod.loads = lambda b, **kw: RestrictedUnpickler(io.BytesIO(b), **kw).load()  # type: ignore[attr-defined]
    mod.UnpicklingError = pickle.UnpicklingError  # type: ignore[attr-defined]
    mod.__name__ = "pcr_tta_restricted_pickle"
    return mod


def _load_trusted(path: Path, map_location: Any, full_fallback: bool = True) -> Any:
    try:
        obj = torch.load(path, map_location=map_location, weights_only=False, pickle_module=_restricted_pickle_module())
    except _UnknownGlobal as err:
        if not full_fallback:
            raise CheckpointError(
                f"checkpoint {path} pickles objects beyond tensors, containers and EasyDict/Namespace configs ({err}); "
                "refused (trusted='configs'). Load it with trusted=True only if you trust its origin."
            ) from err
        warnings.warn(
            f"checkpoint {path} needs full unpickling ({err}); loading it with weights_only=False because "
            "trusted=True was passed",
            stacklevel=3,
        )
        try:
            obj = torch.load(path, map_location=map_location, weights_only=False)
        except Exception as err2:  # the file's own code failed; report it with the path
            raise CheckpointError(f"cannot unpickle checkpoint {path}: {_reason(err2)}") from err2
    except Exception as err:
        raise CheckpointError(f"cannot read checkpoint {path}: the file is corrupt or truncated ({_reason(err)})") from err
    return _plain(obj)


def _plain(obj: Any) -> Any:
    """Replace config stand-ins by plain dicts, recursively through containers."""
    if isinstance(obj, _ConfigStandIn):
        return {k: _plain(v) for k, v in obj.items()}
    if type(obj) is dict:
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, OrderedDict):
        return OrderedDict((k, _plain(v)) for k, v in obj.items())
    if isinstance(obj, list):
        return [_plain(v) for v in obj]
    if isinstance(obj, tuple) and type(obj) is tuple:
        return tuple(_plain(v) for v in obj)
    return obj


def _needs_globals(err: Exception) -> bool:
    # The weights-only unpickler's wording for "valid pickle, but it references a class it may not build".
    text = str(err)
    return any(s in text for s in ("Unsupported global", "add_safe_globals", "Can only build", "Can only create new"))


def _reason(err: Exception) -> str:
    text = str(err)
    marker = "WeightsUnpickler error:"
    if marker in text:
        text = text.split(marker, 1)[1]
    lines = [line.strip() for line in text.strip().splitlines() if line.strip()]
    return f"{type(err).__name__}: {lines[0]}" if lines else type(err).__name__
