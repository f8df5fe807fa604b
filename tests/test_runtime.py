"""``pcr_tta.runtime.tune_malloc``: freed large blocks are reused instead of page-faulting fresh ones."""

import os
import subprocess
import sys
import textwrap

import pytest

from pcr_tta.runtime import MALLOC_ENV, tune_malloc

# Three 16 MB tensors alive at once, then freed: with glibc's defaults the 48 MB free top of the heap exceeds the
# (adaptive) trim threshold and goes back to the system, so the next round faults every page in again.
_CHILD = textwrap.dedent(
    """
    import resource, sys, torch
    from pcr_tta.runtime import tune_malloc
    applied = tune_malloc() if sys.argv[1] == "tuned" else None
    def one_round():
        blocks = [torch.ones(4_000_000) for _ in range(3)]
        del blocks
    one_round()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        one_round()
    print(applied, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    """
)

glibc_only = pytest.mark.skipif(not sys.platform.startswith("linux") or os.confstr("CS_GNU_LIBC_VERSION") is None,
                                reason="mallopt settings are glibc's")


def _faults(mode: str, **env: str) -> tuple[str, int]:
    clean = {k: v for k, v in os.environ.items() if k not in MALLOC_ENV}
    out = subprocess.run([sys.executable, "-c", _CHILD, mode], capture_output=True, text=True, check=True,
                         env={**clean, **env}, timeout=120).stdout.split()
    return out[0], int(out[1])


@pytest.mark.parametrize("kwargs", [{"mmap_threshold": 0}, {"trim_threshold": -1}, {"mmap_threshold": 1.5},
                                    {"trim_threshold": True}, {"mmap_threshold": 32 * 2**20 + 1}])
def test_rejects_bad_thresholds(kwargs):
    with pytest.raises(ValueError, match="threshold"):
        tune_malloc(**kwargs)


@glibc_only
def test_repeated_large_allocations_stop_faulting():
    applied, tuned = _faults("tuned")
    _, default = _faults("default")
    assert applied == "True"
    # Measured: ~62k faults with the defaults, ~4k tuned (one block's first touch).
    assert tuned * 5 < default, (tuned, default)


@glibc_only
def test_the_users_environment_wins():
    applied, faults = _faults("tuned", MALLOC_TRIM_THRESHOLD_="1")
    assert applied == "False"
    _, tuned = _faults("tuned")
    assert faults > 5 * tuned  # trimming at every free, as the user asked
