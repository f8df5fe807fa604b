"""Cost of training: seconds per optimisation step of each stage of a recipe, and FCGF encode time by width.

    python benchmarks/bench_training_step.py                                  # the smoke recipe, all stages
    python benchmarks/bench_training_step.py --recipe pointdsc-indoor --steps 1 --threads 2
    python benchmarks/bench_training_step.py --recipe pointdsc-indoor --warmup 0 --steps 1 --pairs 1  # "cold"
    python benchmarks/bench_training_step.py --encoder-widths --points 20000  # FCGF sizes on one fragment

Per stage it builds the recipe's wrapper and trainer, takes ``--warmup`` steps and then times ``--steps`` steps
on the recipe's own batches (pair generation excluded: it is cached after the first epoch), and prints seconds per
step and the extrapolated CPU hours of the full stage (seconds x steps x threads / 3600, an estimate). With
``--encoder-widths`` it times one FCGF forward (eval mode) on a synthetic indoor fragment voxelised at 5 cm for
several widths.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from pcr_tta.recipes import STAGES, get_recipe
from pcr_tta.trainer import MetaAuxTrainer
from pcr_tta.training import _Data, _trainer_config, build_wrapper, training_batch


def bench_stages(name: str, steps: int, warmup: int, threads: int, pairs: int | None = None) -> None:
    recipe = get_recipe(name)
    wrapper = build_wrapper(recipe)
    with tempfile.TemporaryDirectory() as tmp:
        data = _Data(recipe.replace(domain={**recipe.to_dict()["domain"], "cache": False}), Path(tmp))
        print(f"recipe {recipe.name}: domain {recipe.domain.name}, backbone {recipe.model.backbone}, "
              f"threads {threads}")
        for stage in STAGES:
            spec = recipe.stage(stage)
            trainer = MetaAuxTrainer(wrapper, config=_trainer_config(recipe, stage))
            fn = {"primary": trainer.primary_step, "joint": trainer.joint_step, "meta": trainer.meta_step}[stage]
            batches = [training_batch(recipe, data.train, stage, s)[:pairs] for s in range(warmup + steps)]
            points = sum(p.source.shape[0] + p.target.shape[0] for p in batches[-1]) / (2 * len(batches[-1]))
            for b in batches[:warmup]:
                fn(b)
            t0 = time.perf_counter()
            for b in batches[warmup:]:
                fn(b)
            sec = (time.perf_counter() - t0) / steps
            hours = sec * spec.batch_size / len(batches[-1]) * spec.steps * threads / 3600
            print(f"  {stage:8s} batch {len(batches[-1])} (~{points:.0f} pts/cloud): {sec:8.2f} s/step -> "
                  f"{spec.steps} steps ~ {hours:6.2f} CPU h (declared {spec.cpu_budget_hours} h)")


def bench_encoders(points: int) -> None:
    from pcr_tta.backbones.fcgf import FCGFConfig, FCGFEncoder
    from pcr_tta.data.synthetic import make_pair, shift
    from pcr_tta.recipes import FCGF_OFFICIAL_WIDTHS, MID_INDOOR_WIDTHS

    cloud = make_pair(shift("indoor-varied", voxel_size=None, image_width=320, image_height=240), 0).source
    cloud = cloud[torch.randperm(cloud.shape[0], generator=torch.Generator().manual_seed(0))[:points]]
    widths = {
        "official (32,64,128,256)/(64,64,64,128)": FCGF_OFFICIAL_WIDTHS,
        "mid (24,48,96,128)/(48,48,48,96)": MID_INDOOR_WIDTHS,
        "recipe (16,32,64,64)/(32,32,32,64)": ((16, 32, 64, 64), (32, 32, 32, 64)),
        "small (8,16,32,32)/(16,16,16,32)": ((8, 16, 32, 32), (16, 16, 16, 32)),
    }
    print(f"FCGF encode, {cloud.shape[0]} points at 5 cm, kernel 7, eval mode, median of 5 after a warm-up:")
    for label, (ch, tr) in widths.items():
        enc = FCGFEncoder(FCGFConfig(voxel_size=0.05, channels=ch, tr_channels=tr)).eval()
        times = []
        with torch.no_grad():
            enc(cloud)
            for _ in range(5):
                t0 = time.perf_counter()
                enc(cloud)
                times.append(time.perf_counter() - t0)
        n = sum(p.numel() for p in enc.parameters())
        print(f"  {label:42s} {sorted(times)[2]:6.3f} s  ({n / 1e6:.2f} M parameters)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", default="smoke")
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--pairs", type=int, default=None, help="use only this many pairs of each batch")
    ap.add_argument("--encoder-widths", action="store_true")
    ap.add_argument("--points", type=int, default=20000)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.encoder_widths:
        bench_encoders(args.points)
    else:
        bench_stages(args.recipe, args.steps, args.warmup, args.threads, args.pairs)


if __name__ == "__main__":
    main()
