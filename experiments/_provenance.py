"""Provenance of an experiment run: the commit of the code the running process imported."""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@functools.cache
def commit() -> str:
    """Short ``HEAD`` of the repository, ``+dirty`` when tracked files differ from it.

    Read once per process, at the first call (call it when the run starts): the modules a long run imported stay
    those of that commit, so a commit made while it runs must not be credited with its records.
    """
    out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT)
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                           text=True, cwd=ROOT).stdout.strip()
    return (out.stdout.strip() or "unknown") + ("+dirty" if dirty else "")
