"""Does a meta-auxiliary step of a shipped model stay finite and small? One norm policy against another.

    python experiments/meta_stability.py --model pointdsc-indoor --steps 3 --norms frozen batch

Runs ``--steps`` second-order meta-auxiliary steps (Algorithm 1, the recipe's meta-stage settings: 5 inner SGD
steps at the recipe's inner learning rate, outer Adam) from the shipped weights on the recipe's meta-stage
training batches, once per norm policy, and prints the supervised loss at the adapted parameters L_pri(φ), the
auxiliary loss and the outer gradient norm of every step. Nothing is saved.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

import pcr_tta
from pcr_tta.trainer import MetaAuxTrainer
from pcr_tta.training import _Data, _trainer_config, training_batch


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="pointdsc-indoor")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--norms", nargs="+", default=["frozen", "batch"], choices=["frozen", "batch"])
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    for norm in args.norms:
        wrapper = pcr_tta.pretrained(args.model, norm=norm)
        recipe = wrapper.recipe
        data = _Data(recipe, Path("."))
        trainer = MetaAuxTrainer(wrapper, config=_trainer_config(recipe, "meta"))
        for step in range(args.steps):
            rec = trainer.meta_step(training_batch(recipe, data.train, "meta", step))
            print(f"norm={norm} step {rec['step']}: L_pri(phi) {rec['primary_loss']:.4g}  L_aux {rec['aux_loss']:.4g}  "
                  f"outer |grad| {rec['grad_norm']:.4g}  {rec['seconds']:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
