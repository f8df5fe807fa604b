"""``pcr_tta.runtime.tune_malloc``: freed large blocks are reused instead of page-faulting fresh ones."""

import os
import subprocess
import sys
import textwrap

import pytest

from pcr_tta.runtime import MALLOC_ENV, tune_malloc

# Three 16 MB blocks alive at once, touched, then freed: with glibc's defaults the 48 MB free top of the heap exceeds
# the (adaptive) trim threshold and goes back to the system, so the next round faults every page in again. The
# blocks come from the C allocator itself (torch tensors go through the same malloc): with torch tensors the default
# side varied between runs (15k to 62k faults), because torch's own small allocations can pin the top of the heap.
_CHILD = textwrap.dedent(
    """
    import ctypes, resource, sys
    from pcr_tta.runtime import tune_malloc
    applied = tune_malloc() if sys.argv[1] == "tuned" else None
    libc = ctypes.CDLL(None)
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
    libc.free.argtypes = (ctypes.c_void_p,)
    SIZE = 16_000_000
    def one_round():
        blocks = [libc.malloc(SIZE) for _ in range(3)]
        for b in blocks:
            ctypes.memset(b, 1, SIZE)
        for b in blocks:
            libc.free(b)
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
    # Measured: 116,891 faults with the defaults (every page of every round), 0 tuned (the blocks are reused).
    assert tuned * 5 < default, (tuned, default)


@glibc_only
def test_the_users_environment_wins():
    applied, faults = _faults("tuned", MALLOC_TRIM_THRESHOLD_="1")
    assert applied == "False"
    _, tuned = _faults("tuned")
    _, default = _faults("default")
    # Trimming at every free, as the user asked: at least as many faults as glibc's defaults give (117,210 vs
    # 116,891 measured), far more than tuned.
    assert faults > 5 * tuned and faults >= default, (faults, tuned, default)
