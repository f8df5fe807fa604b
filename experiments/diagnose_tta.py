"""What one round of test-time adaptation does to a trained model, pair by pair.

``python experiments/diagnose_tta.py --model pointdsc-indoor --pairs 8``

For each held-out synthetic pair: the auxiliary loss and each task's gradient norm over the adapted parameters (per
parameter group), the size of the update relative to the weights, the supervised loss L_pri before and after the
inner loop (what the meta-auxiliary stage's outer step sees), and the registration errors with and without the
adaptation. Prints one line per pair and the medians; ``--json`` writes the records.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

import pcr_tta
from pcr_tta.auxiliary.base import AuxContext
from pcr_tta.data.synthetic import valid_pairs
from pcr_tta.functional import InnerLoopConfig, call_method, inner_loop
from pcr_tta.metrics import rotation_error, translation_error


def _norm(tensors) -> float:
    sq = [float(t.detach().pow(2).sum()) for t in tensors if t is not None]
    return math.sqrt(sum(sq)) if sq else 0.0


def _group_of(name: str, groups: dict[str, list[str]]) -> str:
    return next((g for g, names in groups.items() if name in names), "other")


def diagnose(wrapper, pair, config: InnerLoopConfig, seed: int = 0) -> dict:
    w = wrapper
    live = dict(w.named_parameters())
    names = list(w.adapt_names)
    groups = w.parameter_groups()
    state = w.functional_state()
    generator = torch.Generator().manual_seed(seed)
    ctx = AuxContext(generator=generator, reference={n: p.detach() for n, p in live.items()},
                     prefixes=w.module_prefixes(), encodings=w.encoding_cache())
    src, tgt, T = pair.source, pair.target, pair.T_target_source
    with torch.no_grad():
        src_p, tgt_p = w.aux_inputs(w.model.preprocess(src), w.model.preprocess(tgt), generator)
    rec: dict = {"pair": pair.name}
    with torch.enable_grad(), w.norm_mode():
        loss_fn = w.aux_loss_fn(src_p, tgt_p, ctx, state)
        start = {n: live[n].detach().clone().requires_grad_(True) for n in names}
        total, per_task = loss_fn(start)
        rec["aux_loss"] = float(total.detach())
        rec["task_loss"] = {k: float(v.detach()) for k, v in per_task.items()}
        weights = dict(zip(w.balancer.names, w.balancer.weights().tolist()))
        rec["task_grad"] = {}
        for k, v in per_task.items():
            grads = torch.autograd.grad(weights[k] * v, [start[n] for n in names], retain_graph=True,
                                        allow_unused=True)
            by_group: dict[str, list] = {}
            for n, g in zip(names, grads):
                by_group.setdefault(_group_of(n, groups), []).append(g)
            rec["task_grad"][k] = {g: _norm(v) for g, v in by_group.items()}
        rec["theta_norm"] = _norm(start.values())
        result = inner_loop(loss_fn, start, config)
        rec["aux_losses"] = result.losses
        rec["step_norm"] = _norm(result.params[n] - start[n] for n in names)
        rec["relative_step"] = rec["step_norm"] / max(rec["theta_norm"], 1e-12)
        params_before = {**state}
        params_after = {**state, **{n: t.detach() for n, t in result.params.items()}}
        with torch.no_grad():
            pri0, res0 = call_method(w, params_before, "primary_objective", src, tgt, T)
            try:
                pri1, res1 = call_method(w, params_after, "primary_objective", src, tgt, T)
            except ValueError as exc:  # the adapted model can fail to register (e.g. NaN hypotheses)
                rec["failure_after"] = str(exc)
                pri1, res1 = torch.tensor(math.nan), res0
    rec["primary_before"], rec["primary_after"] = float(pri0), float(pri1)
    for tag, res in (("before", res0), ("after", res1)):
        rec[f"re_{tag}"] = float(rotation_error(res.transform, T))
        rec[f"te_{tag}"] = float(translation_error(res.transform, T))
        rec[f"inlier_ratio_{tag}"] = float(res.inlier_ratio)
    return rec


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="pointdsc-indoor")
    ap.add_argument("--domain", default=None, help="synthetic domain (default: the model's training domain)")
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--seed", type=int, default=2, help="split seed (2: the evaluation split)")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--optimizer", default=None, choices=["sgd", "adam"])
    ap.add_argument("--norm", default=None, choices=["frozen", "batch"], help="norm policy (default: the model's)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    wrapper = pcr_tta.pretrained(args.model, **({"norm": args.norm} if args.norm else {}))
    card = pcr_tta.zoo.model_card(args.model)
    domain = args.domain or card["recipe"]["domain"]["name"]
    cfg = wrapper.config
    config = InnerLoopConfig(steps=args.steps if args.steps is not None else max(cfg.steps, 5),
                             lr=args.lr if args.lr is not None else cfg.lr,
                             optimizer=args.optimizer or cfg.optimizer, grad_clip=cfg.grad_clip)
    pairs, _ = valid_pairs(domain, args.pairs, seed=args.seed)
    print(f"{args.model} on {domain} (seed {args.seed}), norm {wrapper.norm!r}; inner loop {config}; adapted: {len(wrapper.adapt_names)} "
          f"tensors; balancer {dict(zip(wrapper.balancer.names, wrapper.balancer.weights().tolist()))}")
    records = []
    t0 = time.perf_counter()
    for pair in pairs:
        r = diagnose(wrapper, pair, config)
        records.append(r)
        grads = " ".join(f"{k}:{sum(v.values()):.3g}" for k, v in r["task_grad"].items())
        tasks = " ".join(f"{k}:{v:.3g}" for k, v in r["task_loss"].items())
        print(f"{r['pair']}: aux {r['aux_losses'][0]:.3f}->{r['aux_losses'][-1]:.3f} ({tasks}) |g| {grads} "
              f"rel.step {r['relative_step']:.2e} L_pri {r['primary_before']:.3f}->{r['primary_after']:.3f} "
              f"RE {r['re_before']:.2f}->{r['re_after']:.2f} deg TE {100 * r['te_before']:.1f}->"
              f"{100 * r['te_after']:.1f} cm", flush=True)
    med = lambda key: statistics.median(r[key] for r in records)  # noqa: E731
    print(f"medians: relative step {med('relative_step'):.2e}, L_pri {med('primary_before'):.3f} -> "
          f"{med('primary_after'):.3f}, RE {med('re_before'):.2f} -> {med('re_after'):.2f} deg "
          f"({time.perf_counter() - t0:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps(records, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
