"""Peak resident memory of a block of code, for the benchmarks (Linux ``/proc``).

``ru_maxrss`` is the peak over the whole process lifetime — set by imports, data generation and warm-up calls — so
it cannot attribute a peak to one call. :class:`PeakSampler` samples the resident size from a background thread
every millisecond while the block runs (torch kernels release the GIL, so the sampler keeps running).
"""

from __future__ import annotations

import resource
import threading
import time


def rss_mib() -> float:
    """Current resident set size of this process, MiB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


class PeakSampler:
    """``with PeakSampler() as s: ...`` then ``s.peak`` (MiB) is the largest resident size seen in the block."""

    def __init__(self, interval: float = 1e-3) -> None:
        self.interval, self.peak = interval, 0.0
        self._stop = threading.Event()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, rss_mib())
            time.sleep(self.interval)

    def __enter__(self) -> "PeakSampler":
        self.peak = rss_mib()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, rss_mib())
