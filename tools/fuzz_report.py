"""Run the fuzz suite's strategies with many more examples and print outcome counts per entry point.

    .venv/bin/python tools/fuzz_report.py            # 10x the CI examples
    .venv/bin/python tools/fuzz_report.py --scale 3 --only wrapper --leaks

For each entry point (``ENTRY_POINTS`` of every ``tests/fuzz/test_fuzz_*.py``) the same hypothesis strategies and
runners as the tests are used (derandomized: the counts are reproducible), but nothing fails: every outcome is
counted as ``ok`` (sane result), ``clear`` (an expected error raised by pcr-tta with a message naming the
problem) or ``leak`` (anything else). With ``--leaks`` the distinct leaks are listed, each with the smallest input
that produced it (the shortest ``repr``) as a reproducer; ``--shrink`` lets hypothesis shrink each one to a minimal
input first (slower: a few hundred extra calls per distinct leak).

Columns: ``tried`` inputs run, ``ok`` / ``clear`` / ``leaks`` outcomes, ``kinds`` distinct leak messages (numbers,
paths and quoted values blanked), ``s`` wall seconds. ``--scale 1`` runs exactly the CI example counts, so its total
time estimates the CI cost of the suite once every leak is fixed (today failing tests stop at their first leak).
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
import time
import warnings
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

import torch  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from fuzz._oracle import FUZZ, stable_generation  # noqa: E402

MODULES = ("wrapper", "preprocessing", "trainer", "readers", "checkpoints", "cli")


def signature(detail: str) -> str:
    """Group leaks by their message with numbers, paths and quoted values blanked out."""
    text = re.sub(r"/[^\s:]*", "<path>", detail)
    text = re.sub(r"'[^']*'|\"[^\"]*\"", "<v>", text)
    text = re.sub(r"-?\d+(\.\d+)?(e[-+]?\d+)?", "<n>", text)
    return text[:160]


def run_entry(name: str, strategies, runner, examples: int):
    counts: Counter[str] = Counter()
    leaks: dict[str, tuple[str, str]] = {}

    @settings(FUZZ, max_examples=examples)
    @given(st.tuples(*strategies))
    def body(args):
        outcome = runner(*args)
        counts[outcome.kind] += 1
        if outcome.kind == "leak":
            sig = signature(outcome.detail)
            text = ", ".join(repr(a) for a in args)
            if sig not in leaks or len(text) < len(leaks[sig][0]):
                leaks[sig] = (text, outcome.detail)

    t0 = time.perf_counter()
    body()
    return counts, leaks, time.perf_counter() - t0


def shrink(strategies, runner, sig: str, examples: int) -> str | None:
    """A minimal input (hypothesis-shrunk) whose leak has signature ``sig``, or ``None`` if none is found."""
    from hypothesis import Phase, find
    from hypothesis.errors import NoSuchExample

    def same_leak(args) -> bool:
        outcome = runner(*args)
        return outcome.kind == "leak" and signature(outcome.detail) == sig

    try:
        args = find(st.tuples(*strategies), same_leak,
                    settings=settings(FUZZ, max_examples=examples, phases=(Phase.generate, Phase.shrink)))
    except NoSuchExample:
        return None
    except Exception:  # noqa: BLE001 - e.g. Flaky: Open3D's uninitialised rows differ between two reads of a file
        return None
    return ", ".join(repr(a) for a in args)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scale", type=float, default=10.0, help="examples = scale x the CI test's max_examples")
    parser.add_argument("--only", action="append", choices=MODULES, help="fuzz only these areas (repeatable)")
    parser.add_argument("--leaks", action="store_true", help="list each distinct leak with a reproducer")
    parser.add_argument("--shrink", action="store_true", help="shrink each reproducer to a minimal input")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # corrupt files make Open3D chatty
    rows = []
    all_leaks = []
    with stable_generation():
        for mod_name in args.only or MODULES:
            _run_module(mod_name, args, rows, all_leaks)
    _print(rows, all_leaks, args.leaks)
    return 0


def _run_module(mod_name: str, args: argparse.Namespace, rows: list, all_leaks: list) -> None:
    module = importlib.import_module(f"fuzz.test_fuzz_{mod_name}")
    for name, (strategies, runner, base) in module.ENTRY_POINTS.items():
        examples = max(1, int(base * args.scale))
        counts, leaks, seconds = run_entry(name, strategies, runner, examples)
        total = sum(counts.values())
        rows.append((name, total, counts["ok"], counts["clear"], counts["leak"], len(leaks), seconds))
        for sig, (text, detail) in leaks.items():
            if args.shrink:
                text = shrink(strategies, runner, sig, examples) or text
            all_leaks.append((name, sig, text, detail))
        print(f"  {name}: {total} tried, {counts['leak']} leaks ({seconds:.0f} s)", file=sys.stderr, flush=True)


def _print(rows: list, all_leaks: list, list_leaks: bool) -> None:
    width = max(len(r[0]) for r in rows)
    print(f"{'entry point':<{width}}  {'tried':>6}  {'ok':>6}  {'clear':>6}  {'leaks':>6}  {'kinds':>5}  {'s':>5}")
    for name, total, ok, clear, leak, kinds, seconds in rows:
        print(f"{name:<{width}}  {total:>6}  {ok:>6}  {clear:>6}  {leak:>6}  {kinds:>5}  {seconds:>5.0f}")
    tot = [sum(r[i] for r in rows) for i in range(1, 6)]
    print(f"{'TOTAL':<{width}}  {tot[0]:>6}  {tot[1]:>6}  {tot[2]:>6}  {tot[3]:>6}  {tot[4]:>5}")
    if list_leaks:
        print("\nDistinct leaks (entry point | smallest input | what happened):")
        for name, _sig, text, detail in all_leaks:
            print(f"- {name} | {text} |\n    {detail}")


if __name__ == "__main__":
    sys.exit(main())
