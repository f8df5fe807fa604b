"""``pcr-tta train RECIPE_OR_JSON --out DIR [--resume] [--device cpu|cuda] [--max-seconds S] [--max-steps N]``.

Hooked into :mod:`pcr_tta.cli` with ``add_train_parser(subparsers)`` (it sets ``func``, which ``cli.main``
calls as ``args.func(parser, args)``); the parsed arguments go to :func:`run_train`, which returns the process exit status: 0 when the recipe finished, 3 when the sitting stopped
on its budget (run the same command with ``--resume`` to continue), 2 for bad input (a one-line message on
stderr, no traceback).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

__all__ = ["add_train_parser", "run_train", "EXIT_STOPPED"]

#: Exit status of a sitting that stopped on ``--max-seconds`` / ``--max-steps`` with work left.
EXIT_STOPPED = 3


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text!r}")
    return value


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``train`` sub-command to an ``argparse`` sub-parsers object; returns its parser."""
    from .recipes import RECIPES

    p = subparsers.add_parser(
        "train", help="train a model from a recipe (three resumable stages)",
        description="Train a recipe's model in three stages (primary, joint, meta-auxiliary) into --out. "
        f"Built-in recipes: {', '.join(sorted(RECIPES))}; or pass a recipe JSON file.",
    )
    p.add_argument("recipe", help="built-in recipe name or path to a recipe JSON file")
    p.add_argument("--out", required=True, help="run folder (checkpoint, metrics.csv, loss_curve.png, final.pt)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/checkpoint.pt (without it an existing checkpoint is an error)")
    p.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    p.add_argument("--max-seconds", type=_positive_float, default=None,
                   help="wall-clock budget of this sitting; checkpoint and stop after the step that crosses it")
    p.add_argument("--max-steps", type=_positive_int, default=None, help="stop after this many steps")
    p.add_argument("--threads", type=_positive_int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--print-recipe", action="store_true", help="print the recipe JSON and exit")
    p.set_defaults(func=_dispatch)
    return p


def _dispatch(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    # pcr_tta.cli.main calls ``args.func(parser, args)``.
    return run_train(args)


def run_train(args: argparse.Namespace) -> int:
    """Run the ``train`` command for parsed ``args``; returns the exit status (see the module docstring)."""
    import torch

    from .recipes import get_recipe
    from .training import run_recipe

    try:
        recipe = get_recipe(args.recipe)
    except (TypeError, ValueError) as exc:
        print(f"pcr-tta train: {exc}", file=sys.stderr)
        return 2
    if args.print_recipe:
        print(recipe.to_json())
        return 0
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        result = run_recipe(recipe, args.out, resume=args.resume, device=args.device,
                            max_seconds=args.max_seconds, max_steps=args.max_steps,
                            progress=not args.no_progress)
    except FileExistsError as exc:
        print(f"pcr-tta train: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"pcr-tta train: {exc}", file=sys.stderr)
        return 2
    last = result.validation[-1] if result.validation else None
    rr = f", validation RR {last['recall']:.3f} on {last['pairs']} pairs" if last else ""
    if result.finished:
        print(f"{recipe.name}: finished{rr}; weights in {result.out_dir / 'final.pt'}")
        return 0
    print(f"{recipe.name}: stopped by {result.stopped_by} at {result.stage} step {result.step}{rr}; "
          f"continue with: pcr-tta train {args.recipe} --out {args.out} --resume")
    return EXIT_STOPPED
