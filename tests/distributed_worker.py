"""One joint step and, from a fresh model, two meta steps on a 4-pair global batch (test_trainer.TestDistributed).

Joint and meta runs start from fresh models because BatchNorm running statistics updated in train mode are not
averaged across ranks (rank 0's are broadcast, as DDP does); parameters and gradients are what must match.

Under torchrun the gloo process group is initialised from the environment; alone it runs single-process.
Rank 0 writes the final parameters to argv[1].

The worker leaves through ``os._exit(0)`` once the group is destroyed: about one torchrun launch in 40 on two cores
(torch 2.13, gloo) aborted in the interpreter's exit-time destructors ("terminate called without an active exception",
SIGABRT) *after* both ranks had finished, saved and destroyed the group, which failed the test for a teardown race
that is not the trainer's.
"""

import os
import sys

import torch
import torch.distributed as dist

from helpers import surface_pair, tiny_wrapper
from pcr_tta import MetaAuxTrainer


def main(out: str) -> None:
    if "RANK" in os.environ:
        dist.init_process_group("gloo")
    torch.set_num_threads(1)
    batch = [surface_pair(i, n=100) for i in range(4)]
    result = {}
    for phase, steps in (("joint", 1), ("meta", 2)):
        w = tiny_wrapper(100)
        tr = MetaAuxTrainer(w, inner_steps=1, inner_lr=1e-3, outer_lr=1e-3, joint_lr=1e-3)
        for _ in range(steps):
            getattr(tr, f"{phase}_step")(batch)
        result.update({f"{phase}/{n}": p.detach().clone() for n, p in w.named_parameters()})
        result[f"{phase}/loss"] = torch.tensor(tr.history[-1]["primary_loss"])
    if tr.rank == 0:
        torch.save(result, out)
    if dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


if __name__ == "__main__":
    main(sys.argv[1])
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
