"""A SIGKILL in the middle of MetaAuxTrainer.save_checkpoint never destroys the previous checkpoint.

The child process (this file run as a script) saves a ~130 MB checkpoint over and over to the same path; the test
kills it with SIGKILL while a save is in progress and loads what is left at the path.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from torch import nn

from helpers import seeded, tiny_model
from pcr_tta import MetaAuxTrainer, TTAWrapper
from pcr_tta.auxiliary import AuxiliaryTask

REPO = Path(__file__).resolve().parents[1]


class BigTask(AuxiliaryTask):
    """A task with a 64 MB head: wrapper state + EMA make each checkpoint ~130 MB, so a save takes a while."""

    name = "big"

    def __init__(self) -> None:
        super().__init__()
        self.head = nn.Parameter(torch.zeros(16_000_000))

    def loss(self, model, source, target, ctx=None):
        return model.encode(source).mean() + self.head[:1].sum()


def big_trainer() -> MetaAuxTrainer:
    w = seeded(lambda: TTAWrapper(tiny_model(), aux_tasks=[BigTask()], steps=1, lr=1e-3))
    return MetaAuxTrainer(w, inner_steps=1)


def _child(path: str) -> None:
    tr = big_trainer()
    k = 0
    while True:
        k += 1
        tr.step = 1000 + k
        print("saving", flush=True)
        tr.save_checkpoint(path)


@pytest.mark.slow
def test_sigkill_during_save_keeps_the_previous_checkpoint(tmp_path):
    path = tmp_path / "ckpt.pt"
    good = big_trainer()
    good.step = 1
    good.save_checkpoint(path)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO / "tests")}
    child = subprocess.Popen(
        [sys.executable, str(Path(__file__)), str(path)], stdout=subprocess.PIPE, env=env, text=True
    )
    try:
        assert child.stdout.readline().strip() == "saving"  # the first save has just begun
        time.sleep(0.05)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    resumed = big_trainer()
    resumed.load_checkpoint(path)  # a torn file raises here
    assert resumed.step == 1 or resumed.step > 1000  # the previous good one, or a later complete save
    # The kill did land mid-save: the interrupted save's temporary file is left behind (never a torn ckpt.pt).
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "ckpt.pt"]
    assert any(name.endswith(".tmp") for name in leftovers), leftovers

if __name__ == "__main__":
    _child(sys.argv[1])
