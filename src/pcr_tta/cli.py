"""The ``pcr-tta`` command line: ``eval`` (benchmark methods on pairs), ``register`` (two files), ``multiway``
(a sequence of fragments and its pose graph), ``demo``.

See ``docs/cli.md``. Transforms printed or written are ``T_target_source`` (4x4, ``y = R x + t``): they map the
source cloud into the target's frame.

Every failure ends with one line on stderr (``pcr-tta <command>: error: ...``) and a non-zero exit status, never a
traceback (set ``PCR_TTA_TRACEBACK=1`` to see one). Every file written goes through
:func:`pcr_tta._atomic.atomic_write`, so a kill leaves the previous complete file.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import multiprocessing
import os
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from tqdm.auto import tqdm

from ._atomic import atomic_write
from .evaluation import PairScore, format_table, score_method, summarize
from .methods import available_methods, build_method, is_classical
from .zoo import SHIPPED_MODELS, model_card
from .metrics import PRESETS, RecallThresholds
from .runtime import tune_malloc

__all__ = ["main", "build_parser", "CSV_FIELDS", "read_scores", "recall_curves", "infer_preset"]

#: Columns of ``scores.csv`` (one row per method label and pair). RE in degrees, TE in metres, seconds wall time;
#: ``preset`` is the preset the pair was scored under, ``error`` the reason a pair failed (empty when scored).
CSV_FIELDS = (
    "method", "pair", "scene", "rotation_error", "translation_error", "success", "seconds",
    "tta_accepted", "tta_loss_first", "tta_loss_last", "tta_fallback", "preset", "error",
)
CSV_NAME, JSON_NAME, PNG_NAME, TABLE_NAME = "scores.csv", "scores.json", "recall_curves.png", "summary.txt"
#: The options each method label was computed with, written before the first row so a resume can compare.
RUN_NAME = "run.json"
_REQUIRED = ("method", "pair", "rotation_error", "translation_error", "seconds")


class CLIError(Exception):
    """A user-facing failure: printed as one line, exit status 2."""


# ------------------------------------------------------------------------------------------------ presets

_OUTDOOR_WORDS = ("kitti", "lidar", "outdoor", "velodyne", "nuscenes")
_INDOOR_WORDS = ("3dmatch", "3dlomatch", "indoor", "rgbd", "redkitchen", "scannet", "object", "bunny")


def infer_preset(meta: Mapping[str, Any]) -> tuple[str | None, str]:
    """The preset a pair's own metadata asks for, and why: ``meta["preset"]`` if it names one, else a keyword
    (``kitti``, ``lidar``, ``outdoor``... / ``3dmatch``, ``indoor``, ``rgbd``, ``object``...) in ``dataset``,
    ``benchmark``, ``domain`` or ``name``; ``(None, reason)`` when nothing says.
    """
    explicit = meta.get("preset")
    if isinstance(explicit, str) and explicit in PRESETS:
        return explicit, "meta 'preset'"
    for key in ("benchmark", "dataset", "domain", "name"):
        text = str(meta.get(key) or "").lower()
        if any(w in text for w in _OUTDOOR_WORDS):
            return "outdoor", f"{key} {meta.get(key)!r}"
        if any(w in text for w in _INDOOR_WORDS):
            return "indoor", f"{key} {meta.get(key)!r}"
    return None, "no preset in the pair's metadata"


def _source_of(meta: Mapping[str, Any]) -> str:
    return str(meta.get("dataset") or meta.get("domain") or meta.get("benchmark") or "?")


def _thresholds(args: argparse.Namespace) -> dict[str, RecallThresholds]:
    """Per preset success thresholds, with ``--re-max`` / ``--te-max`` overriding both presets."""
    out = {}
    for name, t in PRESETS.items():
        out[name] = RecallThresholds(
            rotation_deg=t.rotation_deg if args.re_max is None else args.re_max,
            translation_m=t.translation_m if args.te_max is None else args.te_max,
        )
    return out


# ------------------------------------------------------------------------------------------------ data


def _load_data(args: argparse.Namespace) -> Any:
    """A map-style dataset of pairs from a synthetic domain name or a directory."""
    from .data.synthetic import DOMAINS

    if args.data in DOMAINS:
        from .data.synthetic import SyntheticPairs

        try:
            return SyntheticPairs(args.data, args.pairs if args.pairs is not None else 10, seed=args.seed)
        except ValueError as exc:
            raise CLIError(f"synthetic --data {args.data!r}: {exc}") from None
    root = Path(args.data)
    if not root.exists():
        raise CLIError(f"--data {args.data!r} is neither a synthetic domain ({', '.join(sorted(DOMAINS))}) "
                       "nor an existing directory")
    if not root.is_dir():
        raise CLIError(f"--data {args.data!r} is a file; give a directory or a synthetic domain name")
    fmt = args.format
    voxel: dict[str, Any] = {"voxel_size": None} if args.no_voxelize else {}
    try:
        if fmt == "auto":
            fmt = _detect_format(root)
        if fmt == "folder":
            from .data.folder import FolderPairs

            return FolderPairs(root)
        if fmt == "3dmatch":
            from .data.threedmatch import ThreeDMatchPairs

            return ThreeDMatchPairs(root, **voxel)
        from .data.kitti import KITTI_TEST_SEQUENCES, KITTIPairs

        if not (root / "poses").is_dir() and (root / "dataset" / "poses").is_dir():
            root = root / "dataset"  # the official download unpacks into dataset/{poses,sequences}
        present = [q for q in KITTI_TEST_SEQUENCES if (root / "sequences" / f"{q:02d}").is_dir()]
        if not present:
            raise FileNotFoundError(f"{root / 'sequences'} holds none of the KITTI test sequences "
                                    f"{', '.join(f'{q:02d}' for q in KITTI_TEST_SEQUENCES)}")
        if len(present) < len(KITTI_TEST_SEQUENCES):
            print(f"KITTI: scoring test sequence(s) {', '.join(f'{q:02d}' for q in present)} "
                  "(the others are absent)", file=sys.stderr)
        return KITTIPairs(root, sequences=present, **voxel)
    except (OSError, ValueError) as exc:
        raise CLIError(f"cannot read --data {args.data!r} as {fmt!r}: {exc}") from None


def _detect_format(root: Path) -> str:
    """Cheap layout sniffing: pair folders, else 3DMatch (``gt.log`` files), else KITTI (``poses/``)."""
    from .data.folder import find_pair_folders

    try:
        find_pair_folders(root)
        return "folder"
    except FileNotFoundError:
        pass
    if (root / "poses").is_dir() or (root / "dataset" / "poses").is_dir():
        return "kitti"
    if any(root.glob("*/gt.log")) or any(root.glob("*/*/gt.log")):
        return "3dmatch"
    raise FileNotFoundError(
        "no pair folders (source.*/target.*), no KITTI poses/ folder and no 3DMatch */gt.log found; "
        "pass --format folder|3dmatch|kitti"
    )


def _index_name(dataset: Any, index: int) -> str:
    """The pair name of item ``index`` without generating or reading the pair (``#<index>`` if unknown)."""
    from .data.synthetic import SyntheticPairs

    if isinstance(dataset, SyntheticPairs):
        return f"{dataset.config.name}-{dataset.pair_seed(index)}"
    if hasattr(dataset, "pair_name"):
        return str(dataset.pair_name(index))
    return f"#{index}"


# ------------------------------------------------------------------------------------------------ CSV I/O


def _parse_bool(text: str | None) -> bool | None:
    return {"True": True, "False": False, "true": True, "false": False}.get(text or "")


def _parse_float(text: str | None) -> float:
    return float(text) if text not in ("", None) else math.nan


def _row_to_score(row: dict[str, str], thresholds: RecallThresholds | Mapping[str, RecallThresholds] | None
                  ) -> PairScore:
    if not row.get("method") or not row.get("pair"):
        raise ValueError("empty method or pair name")
    re, te = float(row["rotation_error"]), float(row["translation_error"])
    seconds = _parse_float(row["seconds"])
    error = row.get("error") or ""
    if not error and not (math.isfinite(re) and math.isfinite(te)):
        raise ValueError("non-finite RE/TE in a row without an error")
    success = _parse_bool(row.get("success")) or False
    preset = row.get("preset") or ""
    if isinstance(thresholds, Mapping):
        thresholds = thresholds.get(preset or "indoor")
    if thresholds is not None:
        success = not error and re < thresholds.rotation_deg and te < thresholds.translation_m
    extras: dict[str, Any] = {}
    if row.get("tta_accepted") or "":
        extras = {
            "tta_accepted": _parse_bool(row["tta_accepted"]),
            "tta_loss_first": _parse_float(row.get("tta_loss_first")),
            "tta_loss_last": _parse_float(row.get("tta_loss_last")),
            "tta_fallback": row.get("tta_fallback") or "",
        }
    if preset:
        extras["preset"] = preset
    return PairScore(method=row["method"], pair=row["pair"], scene=row.get("scene") or "", rotation_error=re,
                     translation_error=te, success=success, seconds=seconds, extras=extras, error=error)


def _parse_scores(path: Path, thresholds: RecallThresholds | Mapping[str, RecallThresholds] | None
                  ) -> tuple[list[PairScore], list[str]]:
    """Rows of ``path`` and one message per line that could not be used (torn, NUL bytes, garbage...).

    A row counts only if it ends with a line break: a crash while appending (older versions, other tools) can
    leave a last line cut at a field boundary that would otherwise parse as a plausible, wrong row.

    Raises:
        ValueError: the header is not a pcr-tta scores header (the file is someone else's: never overwrite it).
    """
    raw = path.read_bytes()
    text = raw.decode("utf-8", errors="replace")
    lines = text.splitlines(keepends=True)
    if not lines or not text.strip("\x00 \t\r\n"):
        return [], ([f"{path}: empty file (no header), treated as no rows"] if raw else [])
    header_line = lines[0]
    header = next(csv.reader([header_line.rstrip("\r\n")]), [])
    missing = [c for c in _REQUIRED if c not in header]
    if missing:
        if len(lines) == 1 and not header_line.endswith(("\n", "\r")):
            return [], [f"{path}:1: torn header line, treated as no rows"]
        raise ValueError(f"{path}: not a pcr-tta scores CSV (missing columns {missing})")
    scores, problems = [], []
    for number, line in enumerate(lines[1:], start=2):
        body = line.rstrip("\r\n")
        if "\x00" in line:
            problems.append(f"{path}:{number}: line holds NUL bytes (crash padding)")
            continue
        if not body.strip():
            continue
        if not line.endswith(("\n", "\r")):
            problems.append(f"{path}:{number}: torn last line (no line break: the write was cut)")
            continue
        if "\ufffd" in body:
            problems.append(f"{path}:{number}: line is not UTF-8 text")
            continue
        try:
            fields = next(csv.reader([body]))
            if len(fields) != len(header):
                raise ValueError(f"{len(fields)} fields, the header has {len(header)}")
            scores.append(_row_to_score(dict(zip(header, fields)), thresholds))
        except (ValueError, csv.Error) as exc:
            problems.append(f"{path}:{number}: bad row ({exc})")
    return scores, problems


def read_scores(path: str | os.PathLike[str], thresholds: RecallThresholds | None = None, *,
                on_error: str = "raise") -> list[PairScore]:
    """Read ``scores.csv`` back into :class:`PairScore` objects.

    ``success`` is recomputed from RE/TE when ``thresholds`` is given (so a CSV is reusable under another preset);
    failed rows (non-empty ``error``) are never successful.

    Args:
        path: the CSV.
        thresholds: success thresholds to recompute ``success`` with, or ``None`` to keep the stored column.
        on_error: ``"raise"``: an unusable line (torn, NUL-padded, garbage) raises; ``"skip"``: such lines are
            left out (``pcr-tta eval`` does this on resume and recomputes those pairs).

    Raises:
        ValueError: the CSV lacks the required columns, or (``on_error="raise"``) holds an unusable line
            (file and line named).
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    scores, problems = _parse_scores(Path(path), thresholds)
    if problems and on_error == "raise":
        raise ValueError(problems[0])
    return scores


#: Every character ``str.splitlines`` breaks on, mapped to a space.
_LINE_BREAKS = {ord(c): " " for c in "\n\r\v\f\x1c\x1d\x1e\x85\u2028\u2029"}


def _write_csv(path: Path, scores: Iterable[PairScore]) -> None:
    """Rewrite the whole CSV atomically: a kill mid-write leaves the previous complete file, never a torn row."""
    with atomic_write(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()
        for score in scores:
            # One physical line per row: resume treats every line on its own (a torn row must stay detectable).
            writer.writerow({k: v.translate(_LINE_BREAKS) if isinstance(v, str) else v
                             for k, v in score.as_row().items()})


class _Table:
    """Every row of ``scores.csv`` in order (this run's and earlier runs'), rewritten after each new row."""

    def __init__(self, path: Path, rows: Iterable[PairScore]) -> None:
        self.path = path
        self.rows: dict[tuple[str, str], PairScore] = {(s.method, s.pair): s for s in rows}

    def add(self, score: PairScore) -> PairScore:
        self.rows[(score.method, score.pair)] = score
        _write_csv(self.path, self.rows.values())
        return score

    def drop_label(self, label: str) -> int:
        keys = [k for k in self.rows if k[0] == label]
        for k in keys:
            del self.rows[k]
        return len(keys)

    def done(self, label: str) -> dict[str, PairScore]:
        """Reusable rows of ``label`` (failed ones are retried)."""
        return {p: s for (m, p), s in self.rows.items() if m == label and not s.error}


# ------------------------------------------------------------------------------------------------ settings


@dataclass
class _Setting:
    """One column of the comparison: a label (``NAME`` or ``NAME+tta``), the method and its build options."""

    label: str
    method: str
    tta: bool
    options: dict[str, Any]
    record: dict[str, Any]


def _sha256(path: str) -> str:
    from .zoo import file_sha256

    return file_sha256(path)


def _labels(methods: Sequence[str], tta: str) -> list[tuple[str, str, bool]]:
    out = []
    for m in methods:
        if m not in available_methods():
            raise CLIError(f"unknown method {m!r}; available methods: {', '.join(available_methods())}")
        if is_classical(m):
            if tta == "on":
                raise CLIError(f"method {m!r} is classical and has nothing to adapt; drop --tta (register, "
                               "multiway) or use --tta off (eval)")
            out.append((m, m, False))
            continue
        if tta in ("off", "both"):
            out.append((m, m, False))
        if tta in ("on", "both"):
            out.append((f"{m}+tta", m, True))
    return out


def _method_options(method: str, tta: bool, args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any]]:
    """Builder keywords for ``method`` (without ``preset``) and the record that identifies its results."""
    options: dict[str, Any] = {"tta": tta, "seed": args.seed}
    record: dict[str, Any] = {"method": method, "tta": tta, "seed": args.seed, "preset": args.preset,
                              "no_voxelize": bool(getattr(args, "no_voxelize", False))}
    if is_classical(method):
        options["voxel_size"] = args.voxel_size
        record["voxel_size"] = args.voxel_size
        if getattr(args, "ransac_distance_mult", None) is not None:
            options["ransac_distance_mult"] = args.ransac_distance_mult
        record["ransac_distance_mult"] = getattr(args, "ransac_distance_mult", None)
        if getattr(args, "no_voxelize", False):
            options["voxelize"] = False
        if method.startswith("fpfh-ransac"):
            if getattr(args, "max_iterations", None) is not None:
                options["max_iterations"] = args.max_iterations
            if getattr(args, "ransac_confidence", None) is not None:
                options["confidence"] = args.ransac_confidence
            record["max_iterations"] = getattr(args, "max_iterations", None)
            record["ransac_confidence"] = getattr(args, "ransac_confidence", None)
    else:
        options["checkpoint"] = args.checkpoint
        spec = getattr(args, "rotation_search", None)
        if spec is not None:
            from .rotation_search import RotationSearch

            try:
                RotationSearch.parse(spec)
            except ValueError as exc:
                raise CLIError(f"--rotation-search: {exc}") from None
            if method in ("reference", "dgr", "dhvr"):
                raise CLIError(f"--rotation-search works with the shipped models and 'trained', not {method!r}")
            options["rotation_search"] = spec
            record["rotation_search"] = spec  # only when set: run.json files written before it still match
        fcgf = getattr(args, "fcgf_checkpoint", None)
        if fcgf is not None:
            if method != "dhvr":
                raise CLIError(f"--fcgf-checkpoint is for method 'dhvr' only, not {method!r}")
            options["fcgf_checkpoint"] = fcgf
            record["fcgf_checkpoint"] = {"path": str(Path(fcgf).resolve()), "sha256": _sha256(fcgf)}
        if args.model_voxel_size is not None:
            if method in SHIPPED_MODELS:
                trained_at = model_card(method).get("recipe", {}).get("model", {}).get("voxel_size")
                raise CLIError(
                    f"--model-voxel-size does not apply to the shipped model {method!r}: it was trained at "
                    f"{trained_at if trained_at is not None else 'its own'} m voxels and keeps them (its kernels "
                    "learned that scale). Give the clouds in metres instead, or train your own model and use "
                    "--method trained")
            options["voxel_size"] = args.model_voxel_size
        record["model_voxel_size"] = args.model_voxel_size
        # torch's reductions are not bit-identical across thread counts: the count is part of the result.
        record["threads"] = args.threads
        record["checkpoint"] = None if args.checkpoint is None else {
            "path": str(Path(args.checkpoint).resolve()), "sha256": _sha256(args.checkpoint)}
        from .zoo import available as shipped

        if method in shipped():  # results belong to these weights: a reinstall with new ones is another setting
            record["weights_sha256"] = model_card(method)["sha256"]
    return options, record


def _data_identity(args: argparse.Namespace) -> str:
    from .data.synthetic import DOMAINS

    if args.data in DOMAINS:
        return f"synthetic:{args.data}"
    return str(Path(args.data).resolve())


def _build(setting: _Setting, preset: str) -> Any:
    try:
        return build_method(setting.method, preset=preset, **setting.options)
    except (OSError, ValueError) as exc:
        raise CLIError(f"cannot build method {setting.method!r}: {exc}") from None


class _Runner:
    """Scores one setting pair by pair; a pair that cannot be read or registered becomes a failed row."""

    def __init__(self, setting: _Setting, dataset: Any, thresholds: dict[str, RecallThresholds],
                 preset: str) -> None:
        self.setting, self.dataset, self.thresholds, self.preset = setting, dataset, thresholds, preset
        self.methods: dict[str, Any] = {}

    def method(self, preset: str) -> Any:
        # The preset only sets classical voxel sizes; one learned model serves every preset.
        key = preset if is_classical(self.setting.method) else "learned"
        if key not in self.methods:
            self.methods[key] = _build(self.setting, preset)
        return self.methods[key]

    def score(self, index: int) -> tuple[PairScore, tuple[str, str | None, str] | None]:
        """The pair's row, and ``(source, preset the metadata asks for, why)`` when known."""
        label = self.setting.label
        name = _index_name(self.dataset, index)
        try:
            pair = self.dataset[index]
        except Exception as exc:  # noqa: BLE001 - any unreadable pair is recorded, not fatal
            return PairScore.failure(label, name, f"cannot read pair: {type(exc).__name__}: {exc}"), None
        wanted, why = infer_preset(pair.meta)
        preset = (wanted or "indoor") if self.preset == "auto" else self.preset
        scene = str(pair.meta.get("scene", pair.meta.get("domain", "")))
        try:
            score = score_method(label, self.method(preset), [pair], self.thresholds[preset], progress=False)[0]
        except CLIError:
            raise
        except Exception as exc:  # noqa: BLE001 - a method failing on one pair must not end the evaluation
            score = PairScore.failure(label, pair.name, f"{type(exc).__name__}: {exc}", scene=scene)
        score.extras["preset"] = preset
        return score, (_source_of(pair.meta), wanted, why)


_WORKER: dict[str, Any] = {}


def _worker_init(setting: _Setting, dataset: Any, thresholds: dict[str, RecallThresholds], preset: str) -> None:
    import torch

    # Several processes share the cores; intra-op threads would oversubscribe them.
    torch.set_num_threads(1)
    tune_malloc()  # a spawned worker starts with glibc's defaults
    _WORKER["runner"] = _Runner(setting, dataset, thresholds, preset)


def _worker_score(index: int) -> tuple[PairScore, tuple[str, str | None, str] | None]:
    return _WORKER["runner"].score(index)


def _run_setting(setting: _Setting, dataset: Any, indices: Sequence[int], thresholds: dict[str, RecallThresholds],
                 preset: str, table: _Table, workers: int, progress: bool,
                 sources: dict[str, dict[str, Any]]) -> list[PairScore]:
    """Score ``setting`` on ``dataset[indices]``, reusing pairs already in ``table``; each row is saved at once."""
    done = table.done(setting.label)
    results: dict[int, PairScore] = {}
    todo: list[int] = []
    for i in indices:
        name = _index_name(dataset, i)
        if name in done:
            results[i] = done[name]
        else:
            todo.append(i)
    runner = _Runner(setting, dataset, thresholds, preset)
    if todo:
        runner.method("indoor" if preset == "auto" else preset)  # a bad checkpoint fails here, before any pair

    def keep(i: int, outcome: tuple[PairScore, Any]) -> None:
        score, source = outcome
        results[i] = table.add(score)
        if source is not None:
            entry = sources.setdefault(source[0], {"pairs": set(), "wanted": source[1], "why": source[2],
                                                   "used": set()})
            entry["pairs"].add(score.pair)
            entry["used"].add(score.extras.get("preset", ""))

    bar = tqdm(total=len(indices), initial=len(indices) - len(todo), desc=setting.label, disable=not progress,
               dynamic_ncols=True)
    try:
        if workers > 1 and len(todo) > 1 and is_classical(setting.method):
            ctx = multiprocessing.get_context("spawn")  # fork after Open3D/torch thread pools start can deadlock
            with ctx.Pool(workers, initializer=_worker_init,
                          initargs=(setting, dataset, thresholds, preset)) as pool:
                for i, outcome in zip(todo, pool.imap(_worker_score, todo)):
                    keep(i, outcome)
                    bar.update(1)
        else:
            for i in todo:
                keep(i, runner.score(i))
                bar.update(1)
    finally:
        bar.close()
    return [results[i] for i in indices]


def _load_record(path: Path) -> dict[str, Any]:
    if not path.exists():
        return {}
    try:
        doc = json.loads(path.read_bytes().decode("utf-8"))
        settings = doc["settings"]
        if not isinstance(settings, dict):
            raise TypeError("'settings' is not an object")
        return settings
    except (ValueError, KeyError, TypeError) as exc:
        raise CLIError(f"{path} is unreadable ({exc}); it records the options of the rows in {CSV_NAME}: "
                       "use a new --out, or --recompute") from None


def _changes(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [f"{k}={old.get(k)!r} -> {new.get(k)!r}" for k in keys if old.get(k) != new.get(k)]


def _reconcile(settings: list[_Setting], table: _Table, record: dict[str, Any], recompute: bool) -> None:
    """Refuse (or, with ``--recompute``, drop) rows of a label computed with other options than this run's."""
    for s in settings:
        old = record.get(s.label)
        has_rows = any(m == s.label for m, _ in table.rows)
        if not has_rows or old == s.record:
            continue
        problem = ("no record of the options they were computed with" if old is None
                   else "other options: " + ", ".join(_changes(old, s.record)))
        if not recompute:
            raise CLIError(f"{table.path} already holds {s.label!r} rows computed with {problem}; use a new --out, "
                           "or pass --recompute to replace those rows")
        dropped = table.drop_label(s.label)
        print(f"{s.label}: --recompute: dropped {dropped} row(s) computed with {problem}", file=sys.stderr)


def _write_record(path: Path, record: dict[str, Any]) -> None:
    from . import __version__

    with atomic_write(path, "w") as fh:
        fh.write(json.dumps({"pcr_tta_version": __version__, "settings": record}, indent=1, sort_keys=True) + "\n")


# ------------------------------------------------------------------------------------------------ outputs


def recall_curves(scores_by_label: dict[str, Sequence[PairScore]], thresholds: RecallThresholds,
                  path: str | os.PathLike[str]) -> None:
    """Write the recall-vs-threshold figure (PNG, atomically): left, recall vs RE threshold (TE held at the preset
    threshold); right, recall vs TE threshold (RE held at the preset threshold). One line per method/TTA setting;
    failed pairs count as misses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax_r, ax_t) = plt.subplots(1, 2, figsize=(10, 4))
    re_grid = np.linspace(0.0, thresholds.rotation_deg, 101)
    te_grid = np.linspace(0.0, thresholds.translation_m, 101)
    for label, scores in scores_by_label.items():
        re = np.array([s.rotation_error for s in scores], dtype=float)
        te = np.array([s.translation_error for s in scores], dtype=float)
        n = max(len(scores), 1)
        ax_r.plot(re_grid, [100 * np.sum((re < g) & (te < thresholds.translation_m)) / n for g in re_grid], label=label)
        ax_t.plot(100 * te_grid, [100 * np.sum((te < g) & (re < thresholds.rotation_deg)) / n for g in te_grid],
                  label=label)
    ax_r.set(xlabel="RE threshold (deg)", ylabel="registration recall (%)", ylim=(0, 101),
             title=f"TE < {100 * thresholds.translation_m:g} cm")
    ax_t.set(xlabel="TE threshold (cm)", ylabel="registration recall (%)", ylim=(0, 101),
             title=f"RE < {thresholds.rotation_deg:g} deg")
    for ax in (ax_r, ax_t):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    try:
        with atomic_write(path) as fh:
            fig.savefig(fh, format="png", dpi=120)
    finally:
        plt.close(fig)


def _finite(value: Any) -> Any:
    return None if isinstance(value, float) and not math.isfinite(value) else value


def _write_json(path: Path, args: argparse.Namespace, summaries: list[Any], scores: dict[str, list[PairScore]],
                record: dict[str, Any] | None = None) -> None:
    doc = {
        "config": {k: v for k, v in vars(args).items() if k != "func"},
        "settings": record or {},
        "units": {"rotation_error": "deg", "translation_error": "m", "seconds": "s"},
        "summaries": [{f: _finite(getattr(s, f)) for f in s.__dataclass_fields__} for s in summaries],
        "pairs": [{k: _finite(v) for k, v in s.as_row().items()} for rows in scores.values() for s in rows],
    }
    text = json.dumps(doc, indent=1, default=str) + "\n"
    with atomic_write(path, "w") as fh:
        fh.write(text)


def _write_text(path: Path, text: str) -> None:
    with atomic_write(path, "w") as fh:
        fh.write(text)


# ------------------------------------------------------------------------------------------------ commands


def _positive(args: argparse.Namespace, name: str, *, integer: bool = False, upper: float | None = None) -> None:
    value = getattr(args, name, None)
    if value is None:
        return
    flag = "--" + name.replace("_", "-")
    if not (math.isfinite(value) and value > 0):
        raise CLIError(f"{flag} must be a positive {'integer' if integer else 'number'}, got {value}")
    if upper is not None and value > upper:
        raise CLIError(f"{flag} must be at most {upper:g}, got {value}")


def _methods_arg(values: Sequence[str]) -> list[str]:
    methods = [m.strip() for group in values for m in group.split(",") if m.strip()]
    if not methods:
        raise CLIError(f"--method names no method; choose from {', '.join(available_methods())}")
    return list(dict.fromkeys(methods))


def _prepare_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {str(out)!r} is a file, not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CLIError(f"cannot create --out {str(out)!r}: {exc.strerror or exc}") from None
    if not os.access(out, os.W_OK):
        raise CLIError(f"--out {str(out)!r} is not writable")


def _check_checkpoint(path: str | None, flag: str = "--checkpoint") -> None:
    if path is None:
        return
    if not Path(path).exists():
        raise CLIError(f"{flag} {path!r} does not exist")
    if not Path(path).is_file():
        raise CLIError(f"{flag} {path!r} is not a file")


def _set_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def _cmd_eval(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.pairs is not None and args.pairs < 1:
        raise CLIError("--pairs must be >= 1")
    if args.workers < 1:
        raise CLIError("--workers must be >= 1")
    if args.threads < 1:
        raise CLIError("--threads must be >= 1")
    if args.max_iterations is not None and args.max_iterations < 1:
        raise CLIError("--max-iterations must be >= 1")
    for name in ("re_max", "te_max", "ransac_distance_mult", "model_voxel_size"):
        _positive(args, name)
    _positive(args, "ransac_confidence", upper=1.0)
    if args.seed < 0:
        raise CLIError(f"--seed must be >= 0, got {args.seed}")
    _check_checkpoint(args.checkpoint)
    _check_checkpoint(getattr(args, "fcgf_checkpoint", None), "--fcgf-checkpoint")
    labels = _labels(_methods_arg(args.method), args.tta)
    if args.model_voxel_size is not None and all(is_classical(m) for _, m, _ in labels):
        raise CLIError("--model-voxel-size applies to learned methods only (classical ones use --voxel-size)")
    settings = []
    for label, method, tta in labels:
        options, record = _method_options(method, tta, args)
        record["data"] = _data_identity(args)
        settings.append(_Setting(label, method, tta, options, record))
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {str(out)!r} is a file, not a directory")
    dataset = _load_data(args)
    n = len(dataset) if args.pairs is None else min(args.pairs, len(dataset))
    if n == 0:
        raise CLIError(f"--data {args.data!r} holds no pairs")
    names = [_index_name(dataset, i) for i in range(n)]
    if len(set(names)) != len(names):
        dup = next(x for x in names if names.count(x) > 1)
        raise CLIError(f"two pairs of --data share the name {dup!r}; results are keyed by pair name")
    _prepare_out(out)
    thresholds = _thresholds(args)
    csv_path = out / CSV_NAME
    previous: list[PairScore] = []
    if csv_path.exists():
        try:
            previous, problems = _parse_scores(csv_path, thresholds)
        except ValueError as exc:
            raise CLIError(f"{exc}; refusing to overwrite it (use another --out)") from None
        for problem in problems:
            print(f"warning: {problem}; the line is dropped and its pair recomputed", file=sys.stderr)
    table = _Table(csv_path, previous)
    record = _load_record(out / RUN_NAME)
    _reconcile(settings, table, record, args.recompute)
    record.update({s.label: s.record for s in settings})
    # CSV first, record second: a crash in between leaves rows without a record (refused on resume), never
    # rows of the old options under the new record.
    if table.rows or csv_path.exists():
        _write_csv(csv_path, table.rows.values())  # torn lines and --recompute'd rows are gone from here on
    _write_record(out / RUN_NAME, record)
    if any(not is_classical(s.method) for s in settings):
        _set_threads(args.threads)
    scores: dict[str, list[PairScore]] = {}
    sources: dict[str, dict[str, Any]] = {}
    for s in settings:
        reused = len([p for p in table.done(s.label) if p in set(names)])
        retried = sum(1 for (m, p), r in table.rows.items() if m == s.label and r.error and p in set(names))
        if reused or retried:
            print(f"{s.label}: {reused} pair(s) already in {csv_path}, reusing them"
                  + (f"; retrying {retried} failed pair(s)" if retried else ""), file=sys.stderr)
        scores[s.label] = _run_setting(s, dataset, range(n), thresholds, args.preset, table, args.workers,
                                       not args.no_progress, sources)
    _report_presets(args.preset, sources)
    summaries = [summarize(rows) for rows in scores.values()]
    table_text = format_table(summaries)
    print(table_text)
    _write_text(out / TABLE_NAME, table_text + "\n")
    _write_json(out / JSON_NAME, args, summaries, scores, {s.label: s.record for s in settings})
    figure_preset = args.preset if args.preset != "auto" else _majority_preset(scores)
    recall_curves(scores, thresholds[figure_preset], out / PNG_NAME)
    failed = [(label, r) for label, rows in scores.items() for r in rows if r.error]
    for label, r in failed[:5]:
        print(f"failed: {label} on {r.pair}: {r.error}", file=sys.stderr)
    if failed:
        print(f"{len(failed)} pair score(s) failed (column 'error' of {csv_path}); they count as unsuccessful",
              file=sys.stderr)
    print(f"wrote {csv_path}, {out / JSON_NAME}, {out / TABLE_NAME}, {out / PNG_NAME}")
    total = sum(len(rows) for rows in scores.values())
    if failed and len(failed) == total:
        print(f"pcr-tta eval: error: every pair failed ({total} score(s)); see the 'error' column of {csv_path}",
              file=sys.stderr)
        return 1
    return 0


def _majority_preset(scores: dict[str, list[PairScore]]) -> str:
    counts: dict[str, int] = {}
    for rows in scores.values():
        for r in rows:
            p = r.extras.get("preset") or "indoor"
            counts[p] = counts.get(p, 0) + 1
    return max(sorted(counts), key=lambda p: counts[p]) if counts else "indoor"


def _report_presets(preset: str, sources: dict[str, dict[str, Any]]) -> None:
    """Say which preset each data source was scored under, and warn where it contradicts the source's metadata."""
    if not sources:
        return
    if preset == "auto":
        if len(sources) > 1 or any(e["wanted"] is None for e in sources.values()):
            for name, e in sorted(sources.items()):
                used = "/".join(sorted(e["used"]))
                print(f"preset {used} for {name} ({len(e['pairs'])} pair(s); {e['why']}"
                      + (", defaulting to indoor" if e["wanted"] is None else "") + ")", file=sys.stderr)
        return
    for name, e in sorted(sources.items()):
        if e["wanted"] is not None and e["wanted"] != preset:
            print(f"warning: --preset {preset} applied to {name} ({len(e['pairs'])} pair(s)) although its "
                  f"{e['why']} suggests {e['wanted']!r}; use --preset auto for per-source presets", file=sys.stderr)


def _one_method(args: argparse.Namespace) -> tuple[str, str, bool, Any]:
    """The single method of ``register`` / ``multiway``: ``--method``, else the shipped model of ``--preset`` (else
    FPFH + RANSAC + ICP), checked and built. Returns ``(label, method, tta, fn)``."""
    if args.method is None:
        from .zoo import available as shipped

        args.method = f"pointdsc-{args.preset}"
        if args.method not in shipped():
            print(f"note: no shipped {args.method} model in this version; using fpfh-ransac-icp", file=sys.stderr)
            args.method = "fpfh-ransac-icp"
    label, method, tta = _labels([args.method], "on" if args.tta else "off")[0]
    _check_checkpoint(args.checkpoint)
    _check_checkpoint(getattr(args, "fcgf_checkpoint", None), "--fcgf-checkpoint")
    args.no_voxelize = False
    options, _ = _method_options(method, tta, args)
    if not is_classical(method):
        _set_threads(args.threads)
    fn = _build(_Setting(label, method, tta, options, {}), args.preset)
    wrapper = getattr(fn, "wrapper", None)
    if tta and wrapper is not None and wrapper.config.steps == 0:
        print(f"note: {method} takes no adaptation steps (its TTA is off: no trained auxiliary heads), so --tta "
              "changes nothing", file=sys.stderr)
        label = method
    return label, method, tta, fn


def _preset_of_files(files: Sequence[str | Path]) -> str:
    """``outdoor`` when every file is a KITTI velodyne ``.bin`` (LiDAR), else ``indoor``; said on stderr when
    outdoor, so a user who meant otherwise sees why."""
    if files and all(Path(f).suffix.lower() == ".bin" for f in files):
        print("note: .bin files are KITTI velodyne (LiDAR) scans: using --preset outdoor; pass --preset indoor to "
              "override", file=sys.stderr)
        return "outdoor"
    return "indoor"


def _cmd_register(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from .io import read_points
    from .types import RegistrationPair

    for p in (args.source, args.target):
        if Path(p).is_dir():
            raise CLIError(f"{p!r} is a folder, not a point cloud file (.npy/.npz/.ply/.pcd/.bin)")
        if not Path(p).is_file():
            raise CLIError(f"{p!r}: no such file")
    if args.preset is None:
        args.preset = _preset_of_files([args.source, args.target])
    if args.threads < 1:
        raise CLIError("--threads must be >= 1")
    _positive(args, "model_voxel_size")
    if args.png:
        folder = Path(args.png).parent
        if not folder.is_dir():
            raise CLIError(f"--png {args.png!r}: folder {str(folder)!r} does not exist")
    try:
        source, target = read_points(args.source), read_points(args.target)
    except (OSError, ValueError) as exc:
        raise CLIError(str(exc)) from None
    label, method, tta, fn = _one_method(args)
    try:
        result = fn(RegistrationPair(source, target, None, {"name": f"{Path(args.source).name}->"
                                                                    f"{Path(args.target).name}"}))
    except ValueError as exc:
        raise CLIError(f"{label} failed: {exc}") from None
    T = result.transform.detach().double().cpu()
    print(f"T_target_source ({label}): maps {args.source} into {args.target}'s frame (y = R x + t, metres)")
    for row in T.tolist():
        print(" ".join(f"{v: .8f}" for v in row))
    if args.png:
        _register_png(source, target, T, args.png, label)
        print(f"wrote {args.png}")
    return 0


def _register_png(source: Any, target: Any, T: Any, path: str, label: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from .geometry import apply_transform

    moved = apply_transform(T, source.double()).float()
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    for ax, src, title in ((axes[0], source, "before"), (axes[1], moved, f"after ({label})")):
        for pts, colour, name in ((target, "tab:blue", "target"), (src, "tab:orange", "source")):
            step = max(1, pts.shape[0] // 20000)  # scatter of >20k points is slow and unreadable
            p = pts[::step].numpy() if isinstance(pts, torch.Tensor) else pts[::step]
            ax.scatter(p[:, 0], p[:, 1], s=1, c=colour, label=name, alpha=0.6)
        ax.set(title=title, xlabel="x (m)", ylabel="y (m)", aspect="equal")
        ax.legend(markerscale=8)
    fig.tight_layout()
    try:
        with atomic_write(path) as fh:
            fig.savefig(fh, format="png", dpi=120)
    finally:
        plt.close(fig)


def _natural_key(path: Path) -> list[Any]:
    # frag_2 before frag_10, as a person numbering fragments means it.
    import re

    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", path.name)]


def _cloud_files(items: Sequence[str]) -> list[Path]:
    """The fragment files of ``pcr-tta multiway``: one folder (its point cloud files in natural name order) or
    the files themselves, in trajectory order."""
    from .io import POINT_EXTENSIONS

    if len(items) == 1 and Path(items[0]).is_dir():
        folder = Path(items[0])
        files = sorted((f for f in folder.iterdir() if f.is_file() and f.suffix.lower() in POINT_EXTENSIONS),
                       key=_natural_key)
        if len(files) < 2:
            raise CLIError(f"folder {items[0]!r} holds {len(files)} point cloud file(s) "
                           f"({', '.join(POINT_EXTENSIONS)}); multiway registration needs at least 2")
        return files
    for item in items:
        if Path(item).is_dir():
            raise CLIError(f"{item!r} is a folder; give one folder, or a list of files")
        if not Path(item).is_file():
            raise CLIError(f"{item!r}: no such file")
    if len(items) < 2:
        raise CLIError("multiway registration needs at least 2 fragments; give a folder or two or more files")
    return [Path(item) for item in items]


def _matrix(T: Any) -> list[list[float]]:
    return [[float(v) for v in row] for row in T.tolist()]


def _cmd_multiway(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    import time

    import torch

    from .data.synthetic import DOMAINS, PairGenerationError
    from .metrics import rotation_error, translation_error
    from .methods import method_voxel_size
    from .multiway import absolute_trajectory_error, multiway_register, synthetic_trajectory

    if args.threads < 1:
        raise CLIError("--threads must be >= 1")
    if args.seed < 0:
        raise CLIError(f"--seed must be >= 0, got {args.seed}")
    if args.max_iterations is not None and args.max_iterations < 1:
        raise CLIError("--max-iterations must be >= 1")
    if args.max_loop_gap is not None and args.max_loop_gap < 2:
        raise CLIError(f"--max-loop-gap must be >= 2 (1 is the odometry), got {args.max_loop_gap}")
    if not (math.isfinite(args.min_overlap) and 0.0 <= args.min_overlap <= 1.0):
        raise CLIError(f"--min-overlap must lie in [0, 1], got {args.min_overlap}")
    for name in ("model_voxel_size", "graph_voxel_size"):
        _positive(args, name)
    if args.out:
        out = Path(args.out)
        if out.is_dir():
            raise CLIError(f"--out {args.out!r} is a folder; give a JSON file name")
        if not out.parent.is_dir():
            raise CLIError(f"--out {args.out!r}: folder {str(out.parent)!r} does not exist")
    if (args.synthetic is None) == (not args.clouds):
        raise CLIError("give either --synthetic FRAGMENTS or a folder / list of point cloud files"
                       + (", not both" if args.clouds else ""))
    trajectory = None
    started = time.perf_counter()
    if args.synthetic is not None:
        if args.synthetic < 2:
            raise CLIError(f"--synthetic must be >= 2 fragments, got {args.synthetic}")
        if args.domain not in DOMAINS:
            raise CLIError(f"unknown --domain {args.domain!r}; known domains: {', '.join(sorted(DOMAINS))}")
        if args.preset is None:
            args.preset = "outdoor" if DOMAINS[args.domain].scene == "outdoor" else "indoor"
        try:
            trajectory = synthetic_trajectory(args.domain, args.synthetic, args.seed)
        except (ValueError, PairGenerationError) as exc:
            raise CLIError(f"--synthetic {args.synthetic} --domain {args.domain}: {exc}") from None
        fragments = trajectory.fragments
        names = [f"{args.domain}-{args.seed}:{k}" for k in range(len(fragments))]
        prefix = f"{args.domain}-{args.seed}"
        origin = f"synthetic {args.domain}, seed {args.seed}, generated in {time.perf_counter() - started:.2f} s"
    else:
        from .io import read_points

        files = _cloud_files(args.clouds)
        try:
            fragments = [read_points(f) for f in files]
        except (OSError, ValueError) as exc:
            raise CLIError(str(exc)) from None
        names = [str(f) for f in files]
        prefix = "fragments"
        origin = f"{len(files)} files" + (f" from {args.clouds[0]}" if len(args.clouds) == 1 else "")
        if args.preset is None:
            args.preset = _preset_of_files(files)
    label, method, tta, fn = _one_method(args)
    voxel = args.graph_voxel_size if args.graph_voxel_size is not None else method_voxel_size(args.preset)
    n = len(fragments)
    print(f"multiway: {n} fragments ({origin}); method {label}; edges {args.edges}; pose graph voxel {voxel:g} m")
    try:
        result = multiway_register(fragments, fn, edges=args.edges, voxel_size=voxel, min_overlap=args.min_overlap,
                                   max_loop_gap=args.max_loop_gap, name=prefix, progress=not args.no_progress)
    except RuntimeError as exc:
        raise CLIError(f"{label}: {exc}") from None

    gt = None if trajectory is None else torch.linalg.inv(trajectory.T_world_fragment[0]) @ trajectory.T_world_fragment
    header = f"{'edge':<8}{'kind':<10}{'status':<10}{'overlap':>8}"
    if gt is not None:
        header += f"{'true':>7}{'RE (deg)':>10}{'TE (cm)':>9}"
    print(header + f"{'weight':>8}{'s':>7}")
    edge_docs = []
    for e in result.edges:
        doc: dict[str, Any] = {"source": e.source, "target": e.target, "kind": e.kind, "status": e.status,
                               "overlap": _finite(e.overlap), "confidence": _finite(e.confidence),
                               "seconds": e.seconds, "error": e.error,
                               "T_target_source": None if e.T_target_source is None else _matrix(e.T_target_source)}
        line = f"{f'{e.source}-{e.target}':<8}{e.kind:<10}{e.status:<10}{e.overlap:>8.2f}"
        if gt is not None:
            assert trajectory is not None
            true = float(trajectory.overlap[e.source, e.target])
            doc["true_overlap"] = true
            line += f"{true:>7.2f}"
            if e.T_target_source is not None:
                T_gt = torch.linalg.inv(gt[e.target]) @ gt[e.source]
                re = float(rotation_error(e.T_target_source, T_gt))
                te = float(translation_error(e.T_target_source, T_gt))
                doc.update(rotation_error=re, translation_error=te)
                line += f"{re:>10.2f}{100 * te:>9.1f}"
            else:
                line += f"{'-':>10}{'-':>9}"
        weight = "-" if math.isnan(e.confidence) else f"{e.confidence:.2f}"
        print(line + f"{weight:>8}{e.seconds:>7.2f}" + (f"  {e.error}" if e.error else ""))
        edge_docs.append(doc)
    counts = {s: sum(1 for e in result.edges if e.kind == "loop" and e.status == s)
              for s in ("kept", "pruned", "rejected", "failed")}
    print(f"loop closures: {counts['kept']} kept, {counts['pruned']} pruned by the optimisation, "
          f"{counts['rejected']} rejected (estimated overlap < {args.min_overlap:g}), {counts['failed']} failed")
    doc_ate: dict[str, Any] = {}
    if gt is not None:
        for key, poses in (("odometry", result.T_world_fragment_odometry), ("optimised", result.T_world_fragment)):
            ate = absolute_trajectory_error(poses, gt)
            doc_ate[key] = {"translation_rmse": ate.translation_rmse, "rotation_mean_deg": ate.rotation_mean_deg,
                            "translation_errors": ate.translation_errors.tolist(),
                            "rotation_errors_deg": ate.rotation_errors.tolist()}
        print(f"ATE (aligned by fragment 0, over {n} fragments): odometry only RMSE "
              f"{100 * doc_ate['odometry']['translation_rmse']:.1f} cm, mean RE "
              f"{doc_ate['odometry']['rotation_mean_deg']:.2f} deg; optimised RMSE "
              f"{100 * doc_ate['optimised']['translation_rmse']:.1f} cm, mean RE "
              f"{doc_ate['optimised']['rotation_mean_deg']:.2f} deg")
    else:
        print("T_world_fragment (optimised; maps each fragment into fragment 0's frame, y = R x + t, metres):")
        for name, T in zip(names, result.T_world_fragment):
            print(name)
            for row in T.tolist():
                print(" ".join(f"{v: .8f}" for v in row))
    registration = sum(e.seconds for e in result.edges)
    print(f"time: {registration:.1f} s registering {len(result.edges)} pairs, {result.optimization_seconds:.2f} s "
          f"optimising, {result.seconds:.1f} s in all")
    if args.out:
        from . import __version__

        doc = {
            "pcr_tta_version": __version__,
            "convention": "T_world_fragment maps fragment points into the world frame, which is fragment 0's "
                          "(y = R x + t, metres); an edge's T_target_source maps its source fragment into its "
                          "target fragment's frame",
            "config": {k: v for k, v in vars(args).items() if k != "func"},
            "fragments": names,
            "method": label,
            "pose_graph_voxel_size": voxel,
            "T_world_fragment": [_matrix(T) for T in result.T_world_fragment],
            "T_world_fragment_odometry": [_matrix(T) for T in result.T_world_fragment_odometry],
            "T_world_fragment_gt": None if gt is None else [_matrix(T) for T in gt],
            "edges": edge_docs,
            "ate": doc_ate or None,
            "units": {"rotation_error": "deg", "translation_error": "m", "translation_rmse": "m",
                      "rotation_mean_deg": "deg", "seconds": "s"},
            "seconds": {"total": result.seconds, "optimization": result.optimization_seconds},
        }
        _write_text(Path(args.out), json.dumps(doc, indent=1, default=str) + "\n")
        print(f"wrote {args.out}")
    return 0


def _cmd_demo(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    print("The demo lives in examples/demo.py; from a source checkout run:\n\n    make demo\n\n"
          "or try the CLI directly:\n\n    pcr-tta eval --method fpfh-ransac --data object --pairs 5 "
          "--voxel-size 0.005 --out runs/demo")
    return 0


def _add_method_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", help="weights of learned methods: a MetaAuxTrainer checkpoint (reference), an "
                                        "official DGR checkpoint (dgr) or DHVR Lightning checkpoint (dhvr)")
    p.add_argument("--fcgf-checkpoint", help="dhvr only: the official FCGF file DHVR runs with (its own checkpoint "
                                             "holds only the refiner)")
    p.add_argument("--voxel-size", type=float,
                   help="CLASSICAL methods only: voxel edge in metres (default: the preset's, 5 cm indoor / 30 cm "
                        "outdoor); every radius and distance scales with it. Learned methods ignore it")
    p.add_argument("--model-voxel-size", type=float,
                   help="LEARNED methods only: override the model's own preprocessing voxel (metres); by default "
                        "the one stored in --checkpoint (it was trained with it)")
    p.add_argument("--rotation-search", metavar="SPEC",
                   help="LEARNED methods only: register the source under several candidate rotations and keep the "
                        "best-supported estimate, for clouds whose relative rotation is larger than the model's "
                        "training range (the shipped models: about 20-40 deg). 'yaw:K' (K headings about z, the "
                        "vertical of a LiDAR frame); 'yaw:K:y' about y (the vertical of a level camera frame, whose z "
                        "is the optical axis); 'yaw:K:a,b,c' about a measured up vector; 'group:T|O|I' (12/24/60 "
                        "rotations, any orientation); each candidate costs one registration")
    p.add_argument("--threads", type=int, default=1,
                   help="torch intra-op threads for learned methods (default 1: on a shared machine more threads "
                        "were 5-10x slower; raise it on an idle many-core machine)")
    p.add_argument("--seed", type=int, default=0,
                   help="method seed (per-pair RANSAC/FGR seeds, TTA generator); for eval also the synthetic seed")


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of ``pcr-tta`` (subcommands ``eval``, ``register``, ``multiway``, ``demo``, ``train``)."""
    from .data.synthetic import DOMAINS
    from .multiway import EDGE_RULES

    parser = argparse.ArgumentParser(prog="pcr-tta", description="Point cloud registration with test-time "
                                     "adaptation: evaluation and registration tools.")
    sub = parser.add_subparsers(dest="command", required=True)
    methods = ", ".join(available_methods())

    ev = sub.add_parser("eval", help="score methods on pairs (synthetic domain or a directory)",
                        description="Score registration methods; writes scores.csv/json, summary.txt, run.json and "
                        "recall_curves.png to --out. Resumable: pairs already in scores.csv are reused when the "
                        "method options match those recorded in run.json.")
    ev.add_argument("--method", action="append", required=True,
                    help=f"method name (repeat or comma-separate for several): {methods}")
    ev.add_argument("--data", required=True,
                    help=f"a synthetic domain ({', '.join(sorted(DOMAINS))}) or a directory of pairs")
    ev.add_argument("--format", choices=("auto", "folder", "3dmatch", "kitti"), default="auto",
                    help="layout of a --data directory (default: auto-detect)")
    ev.add_argument("--pairs", type=int, help="number of pairs (synthetic: how many to generate, default 10; "
                    "directory: the first N)")
    ev.add_argument("--tta", choices=("off", "on", "both"), default="off", help="test-time adaptation setting")
    ev.add_argument("--preset", choices=["auto", *sorted(PRESETS)], default="auto",
                    help="success thresholds and classical voxel sizes: indoor (RE<15 deg, TE<30 cm, 5 cm voxel), "
                         "outdoor (RE<5 deg, TE<60 cm, 30 cm voxel), or auto (default): per pair from its "
                         "metadata (meta.json 'preset', else the dataset/benchmark name; indoor when unknown)")
    ev.add_argument("--re-max", type=float, help="success threshold on the rotation error, degrees "
                    "(overrides the preset's)")
    ev.add_argument("--te-max", type=float, help="success threshold on the translation error, metres "
                    "(overrides the preset's)")
    _add_method_options(ev)
    ev.add_argument("--no-voxelize", action="store_true",
                    help="no voxel grid anywhere: 3DMatch/KITTI readers load raw scans and classical methods skip "
                         "their downsampling (radii still scale with --voxel-size)")
    ev.add_argument("--max-iterations", type=int,
                    help="override the RANSAC iteration cap of fpfh-ransac* methods (default 1M, 4M for -4m)")
    ev.add_argument("--ransac-confidence", type=float, help="RANSAC early-stop confidence in (0, 1] (default 0.999)")
    ev.add_argument("--ransac-distance-mult", type=float,
                    help="RANSAC/FGR inlier distance in voxels (default 1.5 indoor, 1.0 outdoor)")
    ev.add_argument("--out", required=True, help="output directory")
    ev.add_argument("--recompute", action="store_true",
                    help="replace rows in --out computed with other method options instead of refusing")
    ev.add_argument("--workers", type=int, default=1, help="processes over pairs (classical methods)")
    ev.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    ev.set_defaults(func=_cmd_eval)

    rg = sub.add_parser("register", help="register two point cloud files and print T_target_source")
    rg.add_argument("source", help="source cloud file (.npy/.npz/.ply/.pcd/.bin)")
    rg.add_argument("target", help="target cloud file")
    rg.add_argument("--method", default=None,
                    help=f"method name: {methods} (default: the shipped model of --preset, pointdsc-indoor or "
                         "pointdsc-outdoor, or fpfh-ransac-icp where that model is not shipped)")
    rg.add_argument("--tta", action="store_true", help="adapt to the pair (learned methods)")
    rg.add_argument("--preset", choices=sorted(PRESETS), default=None,
                    help="the default model (pointdsc-indoor / pointdsc-outdoor) and the classical voxel size and "
                         "distances (indoor 5 cm, outdoor 30 cm); default: outdoor for two .bin (KITTI velodyne) "
                         "files, else indoor")
    _add_method_options(rg)
    rg.add_argument("--png", help="write a before/after top-view scatter (x-y plane) to this PNG")
    rg.set_defaults(func=_cmd_register)

    mw = sub.add_parser("multiway", help="register a sequence of fragments and optimise their pose graph",
                        description="Multiway registration (the scene-reconstruction experiment): register "
                        "consecutive fragments (odometry) and other pairs (loop closures) with --method, then "
                        "optimise the Open3D pose graph, which prunes inconsistent loop closures. With --synthetic "
                        "the ground truth is known and per-edge RE/TE and the trajectory's ATE are printed.")
    mw.add_argument("clouds", nargs="*",
                    help="a folder of point cloud files (.npy/.npz/.ply/.pcd/.bin, natural name order) or the "
                         "files in trajectory order")
    mw.add_argument("--synthetic", type=int, metavar="FRAGMENTS",
                    help="register a synthetic trajectory of this many fragments (pcr_tta.multiway."
                         "synthetic_trajectory, of --domain and --seed) instead of files")
    mw.add_argument("--domain", default="indoor-varied",
                    help=f"synthetic domain of --synthetic (default indoor-varied): {', '.join(sorted(DOMAINS))}")
    mw.add_argument("--method", default=None,
                    help=f"method name: {methods} (default: the shipped model of --preset, pointdsc-indoor or "
                         "pointdsc-outdoor, or fpfh-ransac-icp where that model is not shipped)")
    mw.add_argument("--tta", action="store_true", help="adapt to each pair (learned methods)")
    mw.add_argument("--preset", choices=sorted(PRESETS), default=None,
                    help="classical voxel size and distances, and the pose graph's voxel (indoor 5 cm, outdoor "
                         "30 cm); default: outdoor for an outdoor --domain, else indoor")
    _add_method_options(mw)
    mw.add_argument("--max-iterations", type=int,
                    help="override the RANSAC iteration cap of fpfh-ransac* methods (default 1M, 4M for -4m)")
    mw.add_argument("--edges", choices=EDGE_RULES, default="consecutive+loops",
                    help="consecutive pairs only, or also every other pair as a loop-closure candidate (default)")
    mw.add_argument("--max-loop-gap", type=int,
                    help="loop-closure candidates only between fragments at most this far apart in the sequence")
    mw.add_argument("--min-overlap", type=float, default=0.3,
                    help="a loop closure joins the pose graph when its estimated overlap is at least this "
                         "(default 0.3)")
    mw.add_argument("--graph-voxel-size", type=float,
                    help="voxel of the pose graph's information matrices, metres (default: the preset's voxel); "
                         "the correspondence distance is 1.5 voxels")
    mw.add_argument("--out", help="write poses (optimised, odometry-only, ground truth), edges and errors to this "
                                  "JSON file")
    mw.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    mw.set_defaults(func=_cmd_multiway)

    dm = sub.add_parser("demo", help="how to run the demo")
    dm.set_defaults(func=_cmd_demo)
    from .train_cli import add_train_parser

    add_train_parser(sub)
    return parser


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``pcr-tta`` console script. Returns the exit status.

    Usage errors exit with status 2 (argparse's usage line, or one ``error:`` line); an unexpected failure prints
    one line and exits with 1 (``PCR_TTA_TRACEBACK=1`` re-raises it); Ctrl-C exits with 130.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    prog = f"{parser.prog} {args.command}"
    tune_malloc()  # reuse large freed blocks instead of page-faulting fresh ones (pcr_tta.runtime)
    try:
        if getattr(args, "voxel_size", None) is not None and not (math.isfinite(args.voxel_size)
                                                                  and args.voxel_size > 0):
            raise CLIError("--voxel-size must be positive (metres)")
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            return int(args.func(parser, args) or 0)
    except CLIError as exc:
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        raise SystemExit(2) from None
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; scored rows are kept, rerun the same command to resume", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the last line of defence: one line, never a traceback
        if os.environ.get("PCR_TTA_TRACEBACK"):
            raise
        print(f"{prog}: error: {type(exc).__name__}: {_one_line(exc)} (set PCR_TTA_TRACEBACK=1 for the traceback)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
