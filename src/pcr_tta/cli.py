"""The ``pcr-tta`` command line: ``eval`` (benchmark methods on pairs), ``register`` (two files), ``demo``.

See ``docs/cli.md``. Transforms printed or written are ``T_target_source`` (4x4, ``y = R x + t``): they map the
source cloud into the target's frame.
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
from pathlib import Path
from typing import Any, Sequence

from tqdm.auto import tqdm

from .evaluation import PairScore, score_method, summarize, format_table
from .metrics import PRESETS, RecallThresholds
from .methods import available_methods, build_method, is_classical

__all__ = ["main", "build_parser", "CSV_FIELDS", "read_scores", "recall_curves"]

#: Columns of ``scores.csv`` (one row per method label and pair). RE in degrees, TE in metres, seconds wall time.
CSV_FIELDS = (
    "method", "pair", "scene", "rotation_error", "translation_error", "success", "seconds",
    "tta_accepted", "tta_loss_first", "tta_loss_last", "tta_fallback",
)
CSV_NAME, JSON_NAME, PNG_NAME, TABLE_NAME = "scores.csv", "scores.json", "recall_curves.png", "summary.txt"


# ------------------------------------------------------------------------------------------------ data


def _load_data(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Any:
    """A map-style dataset of pairs from a synthetic domain name or a directory."""
    from .data.synthetic import DOMAINS

    if args.data in DOMAINS:
        from .data.synthetic import SyntheticPairs

        return SyntheticPairs(args.data, args.pairs if args.pairs is not None else 10, seed=args.seed)
    root = Path(args.data)
    if not root.exists():
        parser.error(f"--data {args.data!r} is neither a synthetic domain ({', '.join(sorted(DOMAINS))}) "
                     "nor an existing directory")
    if not root.is_dir():
        parser.error(f"--data {args.data!r} is a file; give a directory or a synthetic domain name")
    fmt = args.format
    try:
        if fmt == "auto":
            fmt = _detect_format(root)
        if fmt == "folder":
            from .data.folder import FolderPairs

            return FolderPairs(root)
        if fmt == "3dmatch":
            from .data.threedmatch import ThreeDMatchPairs

            return ThreeDMatchPairs(root)
        from .data.kitti import KITTIPairs

        return KITTIPairs(root)
    except (FileNotFoundError, ValueError) as exc:
        parser.error(f"cannot read --data {args.data!r} as {fmt!r}: {exc}")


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


# ------------------------------------------------------------------------------------------------ CSV I/O


def _parse_bool(text: str) -> bool | None:
    return {"True": True, "False": False, "true": True, "false": False}.get(text)


def _parse_float(text: str) -> float:
    return float(text) if text not in ("", None) else math.nan


def read_scores(path: str | os.PathLike[str], thresholds: RecallThresholds | None = None) -> list[PairScore]:
    """Read ``scores.csv`` back into :class:`PairScore` objects.

    ``success`` is recomputed from RE/TE when ``thresholds`` is given (so a CSV is reusable under another preset).

    Raises:
        ValueError: the CSV lacks the required columns or holds an unparsable row (file and line named).
    """
    path = Path(path)
    scores = []
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        missing = {"method", "pair", "rotation_error", "translation_error", "seconds"} - set(reader.fieldnames or [])
        if missing:
            raise ValueError(f"{path}: not a pcr-tta scores CSV (missing columns {sorted(missing)})")
        for line, row in enumerate(reader, start=2):
            try:
                re, te = float(row["rotation_error"]), float(row["translation_error"])
                success = _parse_bool(row.get("success", "")) or False
                if thresholds is not None:
                    success = re < thresholds.rotation_deg and te < thresholds.translation_m
                extras: dict[str, Any] = {}
                if row.get("tta_accepted", "") != "":
                    extras = {
                        "tta_accepted": _parse_bool(row["tta_accepted"]),
                        "tta_loss_first": _parse_float(row.get("tta_loss_first", "")),
                        "tta_loss_last": _parse_float(row.get("tta_loss_last", "")),
                        "tta_fallback": row.get("tta_fallback", ""),
                    }
                scores.append(PairScore(method=row["method"], pair=row["pair"], scene=row.get("scene", ""),
                                        rotation_error=re, translation_error=te, success=success,
                                        seconds=float(row["seconds"]), extras=extras))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{path}:{line}: bad row ({exc})") from exc
    return scores


def _append_row(path: Path, score: PairScore) -> None:
    new = not path.exists() or path.stat().st_size == 0
    with path.open("a", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_FIELDS, extrasaction="ignore")
        if new:
            writer.writeheader()
        writer.writerow(score.as_row())
        fh.flush()


# ------------------------------------------------------------------------------------------------ workers

_WORKER: dict[str, Any] = {}


def _worker_init(method: str, options: dict[str, Any], dataset: Any, thresholds: RecallThresholds) -> None:
    import torch

    # Several processes share the cores; intra-op threads would oversubscribe them.
    torch.set_num_threads(1)
    _WORKER.update(method=build_method(method, **options), dataset=dataset, thresholds=thresholds)


def _worker_score(job: tuple[str, int]) -> PairScore:
    label, index = job
    pair = _WORKER["dataset"][index]
    return score_method(label, _WORKER["method"], [pair], _WORKER["thresholds"], progress=False)[0]


def _run_setting(label: str, method: str, options: dict[str, Any], dataset: Any, indices: Sequence[int],
                 thresholds: RecallThresholds, done: dict[str, PairScore], csv_path: Path, workers: int,
                 progress: bool) -> list[PairScore]:
    """Score ``method`` on ``dataset[indices]``, skipping pairs already in ``done``; rows go to the CSV at once."""
    results: dict[int, PairScore] = {}
    todo: list[int] = []
    names: dict[int, str] = {}
    for i in indices:
        name = _index_name(dataset, i)
        names[i] = name
        if name is not None and name in done:
            results[i] = done[name]
        else:
            todo.append(i)
    bar = tqdm(total=len(indices), initial=len(indices) - len(todo), desc=label, disable=not progress,
               dynamic_ncols=True)
    try:
        if workers > 1 and len(todo) > 1 and is_classical(method):
            ctx = multiprocessing.get_context("spawn")  # fork after Open3D/torch thread pools start can deadlock
            with ctx.Pool(workers, initializer=_worker_init, initargs=(method, options, dataset, thresholds)) as pool:
                for i, score in zip(todo, pool.imap(_worker_score, [(label, i) for i in todo])):
                    results[i] = _keep(score, done, csv_path)
                    bar.update(1)
        else:
            fn = build_method(method, **options) if todo else None
            for i in todo:
                pair = dataset[i]
                if pair.name in done:  # name only known after loading (directories)
                    results[i] = done[pair.name]
                else:
                    results[i] = _keep(score_method(label, fn, [pair], thresholds, progress=False)[0], done, csv_path)
                bar.update(1)
    finally:
        bar.close()
    return [results[i] for i in indices]


def _keep(score: PairScore, done: dict[str, PairScore], csv_path: Path) -> PairScore:
    done[score.pair] = score
    _append_row(csv_path, score)
    return score


def _index_name(dataset: Any, index: int) -> str | None:
    """The pair name of item ``index`` if it is known without generating/reading the pair."""
    from .data.synthetic import SyntheticPairs

    if isinstance(dataset, SyntheticPairs):
        return f"{dataset.config.name}-{dataset.pair_seed(index)}"
    return None


# ------------------------------------------------------------------------------------------------ outputs


def recall_curves(scores_by_label: dict[str, Sequence[PairScore]], thresholds: RecallThresholds,
                  path: str | os.PathLike[str]) -> None:
    """Write the recall-vs-threshold figure: left, recall vs RE threshold (TE held at the preset threshold);
    right, recall vs TE threshold (RE held at the preset threshold). One line per method/TTA setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax_r, ax_t) = plt.subplots(1, 2, figsize=(10, 4))
    re_grid = np.linspace(0.0, thresholds.rotation_deg, 101)
    te_grid = np.linspace(0.0, thresholds.translation_m, 101)
    for label, scores in scores_by_label.items():
        re = np.array([s.rotation_error for s in scores])
        te = np.array([s.translation_error for s in scores])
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
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _finite(value: Any) -> Any:
    return None if isinstance(value, float) and not math.isfinite(value) else value


def _write_json(path: Path, args: argparse.Namespace, summaries: list[Any], scores: dict[str, list[PairScore]]) -> None:
    doc = {
        "config": {k: v for k, v in vars(args).items() if k != "func"},
        "units": {"rotation_error": "deg", "translation_error": "m", "seconds": "s"},
        "summaries": [{k: _finite(v) for k, v in vars(s).items()} if hasattr(s, "__dict__") else
                      {f: _finite(getattr(s, f)) for f in s.__dataclass_fields__} for s in summaries],
        "pairs": [{k: _finite(v) for k, v in s.as_row().items()} for rows in scores.values() for s in rows],
    }
    path.write_text(json.dumps(doc, indent=1, default=str) + "\n")


# ------------------------------------------------------------------------------------------------ commands


def _settings(parser: argparse.ArgumentParser, methods: Sequence[str], tta: str) -> list[tuple[str, str, bool]]:
    out = []
    for m in methods:
        if m not in available_methods():
            parser.error(f"unknown method {m!r}; available methods: {', '.join(available_methods())}")
        if is_classical(m):
            if tta == "on":
                parser.error(f"method {m!r} is classical and has nothing to adapt; use --tta off")
            out.append((m, m, False))
            continue
        if tta in ("off", "both"):
            out.append((m, m, False))
        if tta in ("on", "both"):
            out.append((f"{m}+tta", m, True))
    return out


def _cmd_eval(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.pairs is not None and args.pairs < 1:
        parser.error("--pairs must be >= 1")
    if args.workers < 1:
        parser.error("--workers must be >= 1")
    if args.max_iterations is not None and args.max_iterations < 1:
        parser.error("--max-iterations must be >= 1")
    if args.checkpoint is not None and not Path(args.checkpoint).is_file():
        parser.error(f"--checkpoint {args.checkpoint!r} does not exist")
    methods = [m for group in args.method for m in group.split(",") if m]
    settings = _settings(parser, methods, args.tta)
    dataset = _load_data(parser, args)
    n = len(dataset) if args.pairs is None else min(args.pairs, len(dataset))
    thresholds = PRESETS[args.preset]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / CSV_NAME
    previous = read_scores(csv_path, thresholds) if csv_path.exists() else []
    scores: dict[str, list[PairScore]] = {}
    for label, method, tta in settings:
        done = {s.pair: s for s in previous if s.method == label}
        options: dict[str, Any] = dict(preset=args.preset, tta=tta, seed=args.seed)
        if args.voxel_size is not None:
            options["voxel_size"] = args.voxel_size
        if not is_classical(method):
            options["checkpoint"] = args.checkpoint
        elif args.max_iterations is not None and method != "fgr":
            options["max_iterations"] = args.max_iterations
        skipped = len(done)
        if skipped:
            print(f"{label}: {skipped} pair(s) already in {csv_path}, reusing them", file=sys.stderr)
        scores[label] = _run_setting(label, method, options, dataset, range(n), thresholds, done, csv_path,
                                     args.workers, not args.no_progress)
    summaries = [summarize(rows) for rows in scores.values()]
    table = format_table(summaries)
    print(table)
    (out / TABLE_NAME).write_text(table + "\n")
    _write_json(out / JSON_NAME, args, summaries, scores)
    recall_curves(scores, thresholds, out / PNG_NAME)
    print(f"wrote {csv_path}, {out / JSON_NAME}, {out / PNG_NAME}")
    return 0


def _cmd_register(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from .io import read_points
    from .types import RegistrationPair

    for p in (args.source, args.target):
        if not Path(p).is_file():
            parser.error(f"{p!r}: no such file")
    try:
        source, target = read_points(args.source), read_points(args.target)
    except ValueError as exc:
        parser.error(str(exc))
    methods = _settings(parser, [args.method], "on" if args.tta else "off")
    label, method, tta = methods[0]
    options: dict[str, Any] = dict(preset=args.preset, tta=tta, seed=args.seed)
    if args.voxel_size is not None:
        options["voxel_size"] = args.voxel_size
    if not is_classical(method):
        options["checkpoint"] = args.checkpoint
    try:
        fn = build_method(method, **options)
        result = fn(RegistrationPair(source, target, None, {"name": f"{Path(args.source).name}->"
                                                                    f"{Path(args.target).name}"}))
    except ValueError as exc:
        parser.error(str(exc))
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
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _cmd_demo(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    print("The demo lives in examples/demo.py; from a source checkout run:\n\n    make demo\n\n"
          "or try the CLI directly:\n\n    pcr-tta eval --method fpfh-ransac --data object --pairs 5 "
          "--voxel-size 0.005 --out runs/demo")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of ``pcr-tta`` (subcommands ``eval``, ``register``, ``demo``)."""
    from .data.synthetic import DOMAINS

    parser = argparse.ArgumentParser(prog="pcr-tta", description="Point cloud registration with test-time "
                                     "adaptation: evaluation and registration tools.")
    sub = parser.add_subparsers(dest="command", required=True)
    methods = ", ".join(available_methods())

    ev = sub.add_parser("eval", help="score methods on pairs (synthetic domain or a directory)",
                        description="Score registration methods; writes scores.csv/json, summary.txt and "
                        "recall_curves.png to --out. Resumable: pairs already in scores.csv are reused.")
    ev.add_argument("--method", action="append", required=True,
                    help=f"method name (repeat or comma-separate for several): {methods}")
    ev.add_argument("--checkpoint", help="MetaAuxTrainer checkpoint for learned methods")
    ev.add_argument("--data", required=True,
                    help=f"a synthetic domain ({', '.join(sorted(DOMAINS))}) or a directory of pairs")
    ev.add_argument("--format", choices=("auto", "folder", "3dmatch", "kitti"), default="auto",
                    help="layout of a --data directory (default: auto-detect)")
    ev.add_argument("--pairs", type=int, help="number of pairs (synthetic: how many to generate, default 10; "
                    "directory: the first N)")
    ev.add_argument("--tta", choices=("off", "on", "both"), default="off", help="test-time adaptation setting")
    ev.add_argument("--preset", choices=sorted(PRESETS), default="indoor",
                    help="recall thresholds and classical voxel sizes")
    ev.add_argument("--voxel-size", type=float, help="override the classical voxel size (metres)")
    ev.add_argument("--max-iterations", type=int,
                    help="override the RANSAC iteration cap of fpfh-ransac* methods (default 1M, 4M for -4m)")
    ev.add_argument("--out", required=True, help="output directory")
    ev.add_argument("--workers", type=int, default=1, help="processes over pairs (classical methods)")
    ev.add_argument("--seed", type=int, default=0, help="synthetic dataset seed and method seed")
    ev.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    ev.set_defaults(func=_cmd_eval)

    rg = sub.add_parser("register", help="register two point cloud files and print T_target_source")
    rg.add_argument("source", help="source cloud file (.npy/.npz/.ply/.pcd/.bin)")
    rg.add_argument("target", help="target cloud file")
    rg.add_argument("--method", default="fpfh-ransac-icp", help=f"method name: {methods}")
    rg.add_argument("--checkpoint", help="MetaAuxTrainer checkpoint for learned methods")
    rg.add_argument("--tta", action="store_true", help="adapt to the pair (learned methods)")
    rg.add_argument("--preset", choices=sorted(PRESETS), default="indoor")
    rg.add_argument("--voxel-size", type=float, help="classical voxel size in metres (default: the preset's)")
    rg.add_argument("--seed", type=int, default=0)
    rg.add_argument("--png", help="write a before/after top-view scatter (x-y plane) to this PNG")
    rg.set_defaults(func=_cmd_register)

    dm = sub.add_parser("demo", help="how to run the demo")
    dm.set_defaults(func=_cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``pcr-tta`` console script. Returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "voxel_size", None) is not None and not args.voxel_size > 0:
        parser.error("--voxel-size must be positive (metres)")
    with warnings.catch_warnings():
        warnings.simplefilter("default")
        return int(args.func(parser, args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
