"""Where does test-time adaptation pay? Every condition of docs/results.md, run and rendered by this one script.

    python experiments/results.py list                         # the conditions and their methods
    python experiments/results.py run                          # every condition, 300 test pairs each (hours)
    python experiments/results.py run multiway-indoor --trajectories 10   # pose graphs, with / without TTA
    python experiments/results.py run indoor indoor-noisy --pairs 300 --threads 1
    python experiments/results.py render                       # docs/results.md + plots from the records

``run`` scores each condition's methods pair by pair (the methods of one pair run back to back, so seconds are
compared under the same load) and writes per-pair records to ``docs/results/records/<condition>.json`` after
every few pairs; an interrupted run resumes where it stopped (records of other weights or settings are refused:
``--fresh`` starts over, keeping only the FPFH + RANSAC / FGR records of the same pairs, which do not depend on
the model). ``render`` writes ``docs/results.md`` from the records alone: per condition,
registration recall (RR) with a 95 % percentile bootstrap interval over pairs (10 000 resamples), the *paired*
difference of every method to the plain model on the same pairs, median RE / TE over successful pairs, median
seconds per pair, how often the TTA guard rejected the adapted weights; a headline table; per-condition bars with
intervals and recall-vs-threshold curves (``docs/results/*.png``). Conditions not yet run are listed with their
command, never silently dropped.

Test pairs come from seed 2 (training used seed 0, validation seed 1: other scenes). Cross-domain conditions feed a
model the other domain's scans rescaled to its own scale (outdoor streets / 6 for the 5 cm indoor model, indoor
rooms x 6 for the 30 cm outdoor model), because both models are trained at a fixed voxel size: the scenes and the
sensor change, the scale does not; the estimated translation is scaled back before it is scored with the test
domain's thresholds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import statistics
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tqdm.auto import tqdm

from _provenance import commit
from train_seeds import ABLATIONS, CONTINUES, OVERLAPS, WIDTHS, get_training_recipe

from pcr_tta._atomic import atomic_write
from pcr_tta.data.folder import FolderPairs
from pcr_tta.data.synthetic import PairGenerationError, SyntheticPairs, get_domain, shift
from pcr_tta.evaluation import bootstrap_interval
from pcr_tta.methods import build_method
from pcr_tta.metrics import PRESETS, rotation_error, translation_error
from pcr_tta.recipes import STAGES, get_recipe
from pcr_tta.types import RegistrationPair, RegistrationResult
from pcr_tta.zoo import model_card, pretrained

ROOT = Path(__file__).resolve().parents[1]
RECORDS = ROOT / "docs" / "results" / "records"
FIGURES = ROOT / "docs" / "results"
PAGE = ROOT / "docs" / "results.md"
SHARED = ROOT.parent / "shared" / "data" / "pairs"
TEST_SEED = 2
#: Fresh test pairs for confirmation runs (training 0, validation 1, test 2, the demo's shifted pairs 3).
CONFIRM_SEED = 4
SAVE_EVERY = 5


@dataclass(frozen=True)
class Condition:
    """One test condition: a shipped model, the pairs it is tested on, the methods compared on them.

    ``domain`` is a synthetic domain name (or ``"real:<folder>"`` for the pairs of ``../shared/data/pairs``);
    ``knobs`` shift it (:func:`pcr_tta.data.synthetic.shift`); ``scale`` multiplies both clouds before the model
    sees them (cross-domain conditions); ``thresholds`` is the test domain's recall preset. Methods: ``plain``,
    ``tta``, ``tta[key=value,...]`` (test-time settings of :func:`pcr_tta.pretrained`, e.g. ``steps=10``; ``adapt=GROUP``;
    ``tasks=a+b``: only these auxiliary tasks, see :func:`keep_tasks`; ``lambda=uniform``: fixed equal task weights),
    ``plain[norm=frozen]``, ``plain[threads=2]`` (the same model with another torch thread count: only the floats'
    rounding changes), ``plain[rotation_search=yaw:12]`` (:class:`pcr_tta.RotationSearch`: the source registered
    under 12 yaws, the best-supported estimate kept), ``random`` (a control: TTA's update with its direction randomised, see
    :func:`randomised_update`), and the classical ``fpfh-ransac`` / ``fgr`` (run on the unscaled clouds with the test
    domain's preset).
    """

    name: str
    title: str
    model: str
    domain: str
    thresholds: str
    methods: tuple[str, ...]
    knobs: dict[str, Any] = field(default_factory=dict)
    scale: float = 1.0
    question: str = ""
    #: An ablation (or a control) re-tests pairs of another condition (``indoor``'s, or ``dhvr-outdoor-outliers60``'s
    #: for the controls) with test-time variants;
    #: it is left out of the TTA-against-plain counts so no pair counts twice.
    ablation: bool = False
    #: A retrained model (``experiments/train_seeds.py``): its folder of exported weights, relative to the
    #: repository, and the training seed and stage it is. Such conditions re-test ``indoor``'s pairs too; they are
    #: rendered in their own section (training seeds and components), not in the headline.
    weights: str | None = None
    training_seed: int | None = None
    stage: str | None = None
    #: The shipped models a retrained condition stands beside (a key of :data:`SEED_FAMILIES`).
    family: str | None = None
    #: Another condition on the same pairs with another model: the page compares the two models' plain recall
    #: pair by pair (e.g. what auxiliary training cost the outdoor model without TTA).
    versus: str | None = None
    #: Another condition on the same pairs with the same model (e.g. the unturned pairs of a rotation condition): the
    #: page compares each method both ran, pair by pair, and says whether plain reproduced the other's records.
    same_pairs: str | None = None
    #: The test pairs' SyntheticPairs seed: :data:`TEST_SEED`, or :data:`CONFIRM_SEED` for a confirmation run on
    #: pairs no earlier condition saw (a variant that looked better on ``indoor``'s pairs, tested afresh).
    seed: int = TEST_SEED
    #: A correction of the declaration found after the run (dated), printed after the question: the declaration
    #: itself stays as it was written before the run.
    correction: str = ""

    @property
    def directory(self) -> Path | None:
        return ROOT / self.weights if self.weights else None

    @property
    def recipe(self) -> str | None:
        """The recipe a retrained condition's model comes from (``<recipe>-s<seed>-<stage>``); None if shipped."""
        return self.model.rsplit("-s", 1)[0] if self.training_seed is not None else None

    def domain_config(self):
        base = get_domain(self.domain)
        return shift(base, **self.knobs) if self.knobs else base

    @property
    def real(self) -> bool:
        return self.domain.startswith("real:")


INDOOR, OUTDOOR = "pointdsc-indoor", "pointdsc-outdoor"
#: The outdoor model after joint and meta-auxiliary training (recipe ``pointdsc-outdoor-aux``, started from
#: ``pointdsc-outdoor``): trained auxiliary heads, so TTA on. Its conditions re-test the outdoor conditions' pairs.
OUTDOOR_AUX = "pointdsc-outdoor-aux"
#: The DHVR head trained on pointdsc-indoor's encoder (recipe ``dhvr-indoor``): TTA on, its conditions re-test the
#: indoor conditions' pairs.
DHVR = "dhvr-indoor"
#: ``pointdsc-indoor`` with a wider FCGF (recipe ``pointdsc-indoor-mid``, 3.5 M encoder parameters, training seed 1;
#: shipped 2026-12-24 after the encoder-width experiment): TTA on, its conditions re-test the indoor conditions' pairs.
MID = "pointdsc-indoor-mid"
#: The DGR head trained on pointdsc-outdoor-aux's encoder (recipe ``dgr-outdoor``): TTA on, its conditions re-test
#: the auxiliary-trained outdoor model's pairs.
DGR_OUTDOOR = "dgr-outdoor"
#: dgr-outdoor after joint and meta-auxiliary training with FCGF's descriptor loss kept (recipe ``dgr-outdoor-aux``):
#: the paper's full method on DGR. Its conditions re-test dgr-outdoor's pairs.
DGR_OUTDOOR_AUX = "dgr-outdoor-aux"
#: The DHVR head trained on pointdsc-outdoor-aux's encoder (recipe ``dhvr-outdoor``, shipped 2026-12-24): TTA on,
#: its conditions re-test the auxiliary-trained outdoor model's pairs.
DHVR_OUTDOOR = "dhvr-outdoor"
#: The shipped outdoor PointDSC model fine-tuned on sources in any heading (recipe ``pointdsc-outdoor-yaw``; its
#: indoor counterpart failed the shipping rule, docs/rotation.md).
OUTDOOR_YAW = "pointdsc-outdoor-yaw"
_CLASSICAL = ("fpfh-ransac", "fgr")
#: Where experiments/train_seeds.py exports the retrained stages (not committed: rerun it to make them).
SEED_WEIGHTS = "runs/seeds/weights"
#: Family -> the conditions that test training seed 0 (the shipped models), by stage (all on the same pairs), the
#: train_seeds.py commands that make the other seeds, and how the page names its recipes. Seed 0's indoor
#: intermediate stages and outdoor joint stage were not kept.
SEED_FAMILIES: dict[str, dict[str, Any]] = {
    "indoor": {"shipped": {"meta": "indoor"}, "recipes": "the indoor recipe was",
               "train": ("python experiments/train_seeds.py --seeds 1 2",),
               "what": "The shipped indoor recipe (`pointdsc-indoor`; seed 0's intermediate stages were not kept)"},
    "outdoor": {"shipped": {"primary": "outdoor", "meta": "outdoor-aux"}, "recipes": "the outdoor recipes were",
                "train": ("python experiments/train_seeds.py --recipe pointdsc-outdoor --seeds 1 2",
                          "python experiments/train_seeds.py --recipe pointdsc-outdoor-aux --seeds 1 2"),
                "what": "The shipped outdoor recipes (`pointdsc-outdoor` for the primary stage, "
                        "`pointdsc-outdoor-aux` for joint and meta; seed 0's primary run was 500 steps extended to "
                        "1000 with a fresh Adam, the retrained seeds run the 1000 steps with one)"},
    "dgr": {"shipped": {"primary": "dgr-outdoor", "meta": "dgr-outdoor-aux"}, "recipes": "the DGR recipes were",
            "title": "DGR (outdoor)",
            "train": ("python experiments/train_seeds.py --recipe dgr-outdoor --seeds 1 2",
                      "python experiments/train_seeds.py --recipe dgr-outdoor-aux --seeds 0 1 2"),
            "what": "The shipped DGR recipes (`dgr-outdoor`, whose shipped model is its primary stage: a DGR inlier "
                    "network trained on the shipped `pointdsc-outdoor-aux`'s frozen encoder, so only the head's "
                    "training varies between the primary stages' seeds; `dgr-outdoor-aux` for joint and meta, with "
                    "FCGF's descriptor loss back on; GlobalRegistration + ICP as the shipped cards set; seed 0's "
                    "joint stage, which the shipped model does not keep, comes from running the shipped run again "
                    "from the shipped `dgr-outdoor` with seed 0)"},
}
#: The encoder's width (issue 8's "say which size you chose and why"): ``pointdsc-indoor``'s primary stage with
#: FCGF's widths changed (experiments/train_seeds.py :data:`~train_seeds.WIDTHS`), against the recipe's widths'
#: primary stages of the same training seeds (the seeds section's indoor conditions), on ``indoor``'s pairs. Key ->
#: label and, per training seed, the condition that tests it.
#: Training seeds per width variant: seed 2 of the official widths was added after seed 1 beat the recipe's widths
#: (declared before its run, as seed 1 was). The mid width (seeds 1 and 2, declared together before either ran) is
#: the widest that fits the weights budget beside the shipped models.
WIDTH_SEEDS = {"half": (1,), "mid": (1, 2), "fcgf": (1, 2)}
WIDTH_ROWS: dict[str, tuple[str, dict[int, str]]] = {
    "half": ("half the recipe's", {s: f"indoor-width-half-seed{s}" for s in WIDTH_SEEDS["half"]}),
    "recipe": ("the recipe's (shipped)", {s: f"indoor-seed{s}-primary" for s in (1, 2)}),
    "mid": ("mid-size (fits the weights budget)", {s: f"indoor-width-mid-seed{s}" for s in WIDTH_SEEDS["mid"]}),
    "fcgf": ("FCGF's official", {s: f"indoor-width-fcgf-seed{s}" for s in WIDTH_SEEDS["fcgf"]}),
}
#: The training-time task ablation (issue 11's "tasks" row, retrained rather than switched off at test time):
#: ``dgr-outdoor-aux``'s joint and meta stages run again from ``dgr-outdoor`` with fewer auxiliary tasks, and a
#: control with none (experiments/train_seeds.py :data:`~train_seeds.ABLATIONS`). Key -> label and, per training
#: seed, the condition that tests it; ``primary`` (no auxiliary training) and ``all`` (the three tasks, the shipped
#: recipe) are the seeds section's DGR conditions, on the same pairs.
TASK_SEEDS = (0, 1, 2)
TASK_ROWS: dict[str, tuple[str, dict[int, str]]] = {
    "primary": ("none, and no further training (`dgr-outdoor`: the start of every row below)",
                {0: "dgr-outdoor", **{s: f"dgr-outdoor-seed{s}" for s in TASK_SEEDS[1:]}}),
    "none": ("none: `L_pri` alone on the same schedule (the control)",
             {s: f"dgr-tasks-none-seed{s}" for s in TASK_SEEDS}),
    "rec": ("reconstruction", {s: f"dgr-tasks-rec-seed{s}" for s in TASK_SEEDS}),
    "rec-cc": ("reconstruction + correspondence", {s: f"dgr-tasks-rec-cc-seed{s}" for s in TASK_SEEDS}),
    "all": ("reconstruction + correspondence + BYOL (the shipped recipe, `dgr-outdoor-aux`)",
            {0: DGR_OUTDOOR_AUX, **{s: f"dgr-outdoor-seed{s}-meta" for s in TASK_SEEDS[1:]}}),
}
_STAGE_QUESTION = {
    "primary": "Encoder + head after primary training only (no auxiliary training): the components' baseline.",
    "joint": "After joint training (L_pri + L_aux), before meta-auxiliary training: the paper's \"joint\" rows.",
    "meta": "After meta-auxiliary training, as the shipped model (seed 0): does TTA's effect hold across seeds?",
}

#: ``indoor-varied`` at low overlap: the training's scenes and view changes, the overlap held in 10-30 %.
LOW_OVERLAP: dict[str, Any] = {"overlap_range": (0.1, 0.3)}
#: Training seeds of the low-overlap recipe (``pointdsc-indoor-lo``); seed 0 first, 1 and 2 after its result.
LOW_OVERLAP_SEEDS = (0, 1, 2)
#: The conditions, in the order of the page. The indoor model, the DGR and DHVR models and ``pointdsc-outdoor-aux``
#: carry TTA; ``pointdsc-outdoor`` (primary training only, no trained auxiliary heads) has no TTA rows.
CONDITIONS: dict[str, Condition] = {c.name: c for c in [
    Condition("indoor", "In-domain, indoor (RGB-D rooms, 30-90 % overlap)", INDOOR, "indoor-varied", "indoor",
              ("plain", "tta", "plain[norm=frozen]", *_CLASSICAL),
              question="Does TTA help where the model was trained? Which norm policy? Against classical methods."),
    Condition("outdoor", "In-domain, outdoor (64-ring LiDAR streets)", OUTDOOR, "outdoor-varied", "outdoor",
              ("plain", "plain[norm=frozen]", *_CLASSICAL),
              question="The outdoor model against classical methods (no TTA: no auxiliary heads)."),
    Condition("indoor-noisy", "Sensor shift, indoor: depth noise 4.5 mm + 5 % outliers", INDOOR, "indoor-varied",
              "indoor", ("plain", "tta"), knobs={"noise_std": 0.0045, "outlier_ratio": 0.05},
              question="Does TTA recover accuracy lost to a noisier sensor?"),
    Condition("indoor-sparse", "Sensor shift, indoor: a 4x coarser depth image (80 x 60)", INDOOR, "indoor-varied",
              "indoor", ("plain", "tta"), knobs={"image_width": 80, "image_height": 60},
              question="Lower density than training."),
    Condition("indoor-lomatch", "Low overlap, indoor (10-30 %, the 3DLoMatch analogue)", INDOOR, "indoor-lomatch",
              "indoor", ("plain", "tta"), question="Does TTA help at low overlap (the paper's largest gain)?",
              correction="(2026-12-24, after the run) These pairs change more than the overlap. Their views are "
                         "turned 30-110 degrees apart (training: 5-45, with a 30-degree augmentation); their scenes "
                         "are the original ones (no door or window openings, sofas, beds or clutter) without the "
                         "training's dropout and depth quantisation; and their measured overlap is not held in range "
                         "(0-36 % in a look at 30 pairs, `experiments/overlap_diagnostics.py`). `indoor-lowoverlap` "
                         "drops only the overlap."),
    Condition("indoor-to-outdoor", "Cross-domain: the indoor model on LiDAR streets (scaled 1/6)", INDOOR,
              "outdoor-varied", "outdoor", ("plain", "tta"), scale=1 / 6,
              question="Scenes and sensor the indoor model never saw (the paper's 3DMatch -> KITTI)."),
    Condition("outdoor-lidar32", "Sensor shift, outdoor: 32-ring LiDAR, 3 cm noise", OUTDOOR, "outdoor-lidar32",
              "outdoor", ("plain",), question="How far the outdoor model carries to a sparser LiDAR."),
    Condition("outdoor-lomatch", "Low overlap, outdoor (10-35 %, 20-40 m apart)", OUTDOOR, "outdoor-lomatch",
              "outdoor", ("plain",), question="The outdoor model at low overlap."),
    Condition("outdoor-far", "Baseline shift, outdoor: scans 10-15 m apart (KITTI's benchmark pairs)", OUTDOOR,
              "outdoor-varied", "outdoor", ("plain", "fpfh-ransac"), knobs={"view_translation_m": (10.0, 15.0)},
              question="KITTI's registration benchmark (FCGF's, DGR's and PointDSC's protocol) pairs scans at least "
                       "10 m apart; the training pairs and `outdoor`'s are 2-12 m apart. Declared before the run: "
                       "the model holds at these baselines if its plain recall lies inside or above `outdoor`'s "
                       "interval [97.3, 99.7]."),
    Condition("outdoor-aux-far", "Baseline shift, outdoor, TTA: scans 10-15 m apart, the auxiliary-trained model",
              OUTDOOR_AUX, "outdoor-varied", "outdoor", ("plain", "tta"), knobs={"view_translation_m": (10.0, 15.0)},
              versus="outdoor-far",
              question="`outdoor-far`'s pairs with the model that has trained auxiliary heads: does TTA help at the "
                       "benchmark's baselines?"),
    Condition("outdoor-to-indoor", "Cross-domain: the outdoor model on RGB-D rooms (scaled x6)", OUTDOOR,
              "indoor-varied", "indoor", ("plain",), scale=6.0,
              question="The outdoor model on scenes and a sensor it never saw."),
    Condition("outdoor-aux", "In-domain, outdoor, TTA: the outdoor model after auxiliary training", OUTDOOR_AUX,
              "outdoor-varied", "outdoor", ("plain", "tta"), versus="outdoor",
              question="`outdoor`'s pairs again, with the model that has trained auxiliary heads: does TTA help "
                       "outdoors, and did joint + meta-auxiliary training cost plain recall?"),
    Condition("outdoor-aux-to-indoor", "Cross-domain, TTA: the auxiliary-trained outdoor model on RGB-D rooms "
              "(scaled x6)", OUTDOOR_AUX, "indoor-varied", "indoor", ("plain", "tta"), scale=6.0,
              versus="outdoor-to-indoor",
              question="`outdoor-to-indoor`'s pairs: the largest shift the outdoor model sees, where plain "
                       "recall leaves the most room."),
    Condition("outdoor-aux-lidar32", "Sensor shift, outdoor, TTA: the auxiliary-trained model on 32-ring LiDAR",
              OUTDOOR_AUX, "outdoor-lidar32", "outdoor", ("plain", "tta"), versus="outdoor-lidar32",
              question="`outdoor-lidar32`'s pairs: a sparser, noisier sensor than training."),
    Condition("outdoor-aux-lomatch", "Low overlap, outdoor, TTA: the auxiliary-trained model at 10-35 % overlap",
              OUTDOOR_AUX, "outdoor-lomatch", "outdoor", ("plain", "tta"), versus="outdoor-lomatch",
              question="`outdoor-lomatch`'s pairs: the low-overlap condition, outdoors, with TTA."),
    Condition("outdoor-aux-range", "Sensor shift, outdoor, TTA: a 15 m range limit (training: 80 m)", OUTDOOR_AUX,
              "outdoor-varied", "outdoor", ("plain", "tta"), knobs={"max_range": 15.0},
              question="A short-range sensor: only the street near the scanner is left, so less of each cloud "
                       "overlaps and far structure is gone (severity chosen on validation pairs, "
                       "experiments/shift_severity.py)."),
    Condition("outdoor-aux-outliers", "Sensor shift, outdoor, TTA: 25 % outliers", OUTDOOR_AUX, "outdoor-varied",
              "outdoor", ("plain", "tta"), knobs={"outlier_ratio": 0.25},
              question="A quarter of each cloud replaced by uniform outliers in its bounding box (training: none; "
                       "severity chosen on validation pairs, experiments/shift_severity.py)."),
    Condition("dhvr-indoor", "In-domain, indoor, second backbone: a DHVR head on the indoor encoder", DHVR,
              "indoor-varied", "indoor", ("plain", "tta", "plain[norm=batch]"), versus="indoor",
              question="`indoor`'s pairs with the shipped DHVR model (pointdsc-indoor's FCGF, a trained Hough-voting "
                       "refiner; norm=frozen and max_bins=4096, both chosen on the validation split): does TTA help a second "
                       "backbone, whose "
                       "correspondence task carries no gradient (DHVR's logits are vote counts, so TTA leaves it out), "
                       "and how does DHVR compare with PointDSC pair by pair?"),
    Condition("dhvr-indoor-lomatch", "Low overlap, indoor, second backbone: DHVR at 10-30 % overlap", DHVR,
              "indoor-lomatch", "indoor", ("plain", "tta"), versus="indoor-lomatch",
              question="`indoor-lomatch`'s pairs with the DHVR model: the paper's largest TTA gain was at low overlap "
                       "with DGR, a backbone other than PointDSC."),
    Condition("indoor-mid", "In-domain, indoor, a wider encoder: the mid-width PointDSC model", MID,
              "indoor-varied", "indoor", ("plain", "tta"), versus="indoor",
              question="`indoor`'s pairs with `pointdsc-indoor-mid` (FCGF (24, 48, 96, 128) / (48, 48, 48, 96), 3.5 M "
                       "encoder parameters against 1.3 M, the same recipe's three stages, training seed 1): does the "
                       "wider encoder register more pairs than `pointdsc-indoor` pair by pair, and does TTA help it? "
                       "Declared before the run: it becomes the default indoor model (the README, `pcr-tta register`) "
                       "only if its plain recall is better than `pointdsc-indoor`'s (paired interval above 0)."),
    Condition("indoor-mid-lomatch", "Low overlap, indoor, a wider encoder: the mid-width model at 10-30 % overlap",
              MID, "indoor-lomatch", "indoor", ("plain", "tta"), versus="indoor-lomatch",
              question="`indoor-lomatch`'s pairs with `pointdsc-indoor-mid`: low overlap is where the paper's TTA "
                       "gains were largest; does a wider encoder leave TTA more to do, or less?"),
    Condition("indoor-lowoverlap", "Low overlap, indoor, the training's viewpoints (10-30 % overlap)", INDOOR,
              "indoor-varied", "indoor", ("plain", "tta", "fpfh-ransac"), knobs=LOW_OVERLAP,
              question="`indoor`'s scenes and view changes (5-45 degrees, 0.1-1 m between views) with the overlap held "
                       "in 10-30 %. `indoor-lomatch` also turns the views 30-110 degrees apart, beyond the training's "
                       "5-45 and its 30-degree augmentation, and every method fails there (2-4 %; in a look at 30 of its "
                       "pairs, 2026-12-24, the model 1 and FPFH + RANSAC 0); here only the overlap drops (a look at 20 "
                       "pairs: the model 6, FPFH + RANSAC 0). Does TTA help at low overlap where the model registers some pairs? "
                       "Declared before the run: TTA helps here only if its paired interval lies above 0."),
    Condition("indoor-mid-lowoverlap", "Low overlap, indoor, a wider encoder: the mid-width model at 10-30 % overlap",
              MID, "indoor-varied", "indoor", ("plain", "tta"), knobs=LOW_OVERLAP,
              versus="indoor-lowoverlap",
              question="`indoor-lowoverlap`'s pairs with `pointdsc-indoor-mid`: does the wider encoder register more "
                       "low-overlap pairs than `pointdsc-indoor`, and does TTA help it there?"),
    Condition("dgr-outdoor", "In-domain, outdoor, third backbone: a DGR head on the outdoor encoder", DGR_OUTDOOR,
              "outdoor-varied", "outdoor", ("plain", "tta"), versus="outdoor-aux",
              question="`outdoor`'s pairs with the shipped DGR model (pointdsc-outdoor-aux's FCGF and auxiliary heads, "
                       "a trained DGR inlier network, upstream's GlobalRegistration + ICP refinements): the paper's "
                       "DGR rows, on the backbone that leaves TTA the most room in-domain; how does DGR compare with "
                       "PointDSC pair by pair?"),
    Condition("dgr-outdoor-to-indoor", "Cross-domain, third backbone: the outdoor DGR model on RGB-D rooms (scaled "
              "x6)", DGR_OUTDOOR, "indoor-varied", "indoor", ("plain", "tta"), scale=6.0,
              versus="outdoor-aux-to-indoor",
              question="`outdoor-to-indoor`'s pairs with DGR: the paper's generalisation setting with its main "
                       "backbone, where plain recall leaves room."),
    Condition("dgr-outdoor-lomatch", "Low overlap, outdoor, third backbone: DGR at 10-35 % overlap", DGR_OUTDOOR,
              "outdoor-lomatch", "outdoor", ("plain", "tta"), versus="outdoor-aux-lomatch",
              question="`outdoor-lomatch`'s pairs with DGR (the paper's largest gain: DGR at low overlap)."),
    Condition("dgr-outdoor-aux", "In-domain, outdoor, third backbone after meta-auxiliary training: dgr-outdoor + "
              "joint and meta stages", DGR_OUTDOOR_AUX, "outdoor-varied", "outdoor", ("plain", "tta"),
              versus="dgr-outdoor",
              question="`dgr-outdoor`'s pairs with the meta-trained DGR model (its joint and meta stages keep FCGF's "
                       "descriptor loss): the paper's full method on its main backbone; what did auxiliary and "
                       "meta-auxiliary training do, pair by pair?"),
    Condition("dgr-outdoor-aux-to-indoor", "Cross-domain, third backbone after meta-auxiliary training: on RGB-D "
              "rooms (scaled x6)", DGR_OUTDOOR_AUX, "indoor-varied", "indoor", ("plain", "tta"), scale=6.0,
              versus="dgr-outdoor-to-indoor",
              question="`outdoor-to-indoor`'s pairs with the meta-trained DGR model: does meta-auxiliary training "
                       "make TTA pay where the primary-stage DGR model leaves room?"),
    Condition("dgr-outdoor-aux-range", "Sensor shift, third backbone after meta-auxiliary training: a 15 m range "
              "limit", DGR_OUTDOOR_AUX, "outdoor-varied", "outdoor", ("plain", "tta"), knobs={"max_range": 15.0},
              versus="outdoor-aux-range",
              question="`outdoor-aux-range`'s pairs with the meta-trained DGR model, which loses the most to this "
                       "shift on validation pairs: does TTA win some of it back?"),
    Condition("dgr-outdoor-aux-outliers", "Sensor shift, third backbone after meta-auxiliary training: 25 % "
              "outliers", DGR_OUTDOOR_AUX, "outdoor-varied", "outdoor", ("plain", "tta"),
              knobs={"outlier_ratio": 0.25}, versus="outdoor-aux-outliers",
              question="`outdoor-aux-outliers`'s pairs with the meta-trained DGR model."),
    Condition("dhvr-outdoor", "In-domain, outdoor, second backbone: a DHVR head on the outdoor encoder", DHVR_OUTDOOR,
              "outdoor-varied", "outdoor", ("plain", "tta"), versus="outdoor-aux",
              question="`outdoor`'s pairs with the shipped outdoor DHVR model (pointdsc-outdoor-aux's FCGF and "
                       "auxiliary heads, a trained Hough-voting refiner, max_bins=4096 chosen on the validation "
                       "split): DHVR against PointDSC pair by pair, and TTA on a backbone whose correspondence task "
                       "carries no gradient."),
    Condition("dhvr-outdoor-to-indoor", "Cross-domain, second backbone: the outdoor DHVR model on RGB-D rooms "
              "(scaled x6)", DHVR_OUTDOOR, "indoor-varied", "indoor", ("plain", "tta"), scale=6.0,
              versus="outdoor-aux-to-indoor",
              question="`outdoor-to-indoor`'s pairs with the outdoor DHVR model: where the outdoor PointDSC and DGR "
                       "models leave the most room, does DHVR, and does TTA move it?"),
    Condition("dhvr-outdoor-range", "Sensor shift, second backbone outdoors: a 15 m range limit", DHVR_OUTDOOR,
              "outdoor-varied", "outdoor", ("plain", "tta"), knobs={"max_range": 15.0}, versus="outdoor-aux-range",
              question="`outdoor-aux-range`'s pairs with the outdoor DHVR model (the severity was chosen on "
                       "validation pairs for the PointDSC and DGR models, not for this one)."),
    Condition("dhvr-outdoor-outliers", "Sensor shift, second backbone outdoors: 25 % outliers", DHVR_OUTDOOR,
              "outdoor-varied", "outdoor", ("plain", "tta"), knobs={"outlier_ratio": 0.25},
              versus="outdoor-aux-outliers",
              question="`outdoor-aux-outliers`' pairs with the outdoor DHVR model: Hough voting over triplets that "
                       "pass rigidity checks is built to tolerate outliers (severity chosen on validation pairs for "
                       "the PointDSC and DGR models, not for this one)."),
    Condition("dhvr-outdoor-range12", "Sensor shift, second backbone outdoors: a 12 m range limit", DHVR_OUTDOOR,
              "outdoor-varied", "outdoor", ("plain", "tta"), knobs={"max_range": 12.0},
              question="The 15 m limit leaves DHVR little room, so a harder one, chosen on validation pairs for this "
                       "model (`experiments/shift_severity.py dhvr-outdoor max_range=12 max_range=10 max_range=8`: "
                       "19, 14 and 17 of 30; the mildest of the three that leaves room)."),
    Condition("dhvr-outdoor-outliers60", "Sensor shift, second backbone outdoors: 60 % outliers", DHVR_OUTDOOR,
              "outdoor-varied", "outdoor", ("plain", "tta"), knobs={"outlier_ratio": 0.6},
              question="25 % outliers leave DHVR no room, so a harder shift, chosen on validation pairs for this "
                       "model (`experiments/shift_severity.py dhvr-outdoor outlier_ratio=0.4 outlier_ratio=0.5 "
                       "outlier_ratio=0.6`: 29, 28 and 15 of 30)."),
    Condition("dhvr-outdoor-range12-confirm", "Confirmation, second backbone outdoors: a 12 m range limit on fresh "
              "pairs", DHVR_OUTDOOR, "outdoor-varied", "outdoor", ("plain", "tta"), knobs={"max_range": 12.0},
              seed=CONFIRM_SEED,
              question="`dhvr-outdoor-range12` gave TTA +1.0 points [+0.0, +2.3] (3 pairs gained, 0 lost), the "
                       "closest of 28 conditions to an effect, which the best of 28 can reach by chance. Tested here "
                       "on 600 pairs of another seed, decided before the run: TTA counts as helping under this shift "
                       "only if its paired interval against plain excludes 0 here too."),
    Condition("dhvr-outdoor-outliers60-confirm", "Confirmation, second backbone outdoors: 60 % outliers on fresh "
              "pairs", DHVR_OUTDOOR, "outdoor-varied", "outdoor", ("plain", "tta"), knobs={"outlier_ratio": 0.6},
              seed=CONFIRM_SEED,
              question="`dhvr-outdoor-outliers60` gave TTA the largest difference of 28 conditions, +2.0 points "
                       "[-1.7, +5.7] (19 gained, 13 lost). Tested here on 600 pairs of another seed, with the same "
                       "rule as `dhvr-outdoor-range12-confirm`."),
    Condition("dhvr-outdoor-outliers60-control", "Control, second backbone outdoors: TTA against a random update "
              "of the same size, 60 % outliers", DHVR_OUTDOOR, "outdoor-varied", "outdoor", ("plain", "tta", "random"),
              knobs={"outlier_ratio": 0.6}, ablation=True,
              question="Under 60 % outliers TTA moved many pairs both ways and netted nothing on fresh pairs (19 / 13 "
                       "on `dhvr-outdoor-outliers60`'s pairs, 29 / 34 on 600 fresh ones). Is that adaptation, or "
                       "does any change of the encoder's weights re-roll DHVR's vote near its edge? `random` takes "
                       "TTA's own update for the pair and replaces each tensor's direction by a random one of the "
                       "same norm. The pairs are `dhvr-outdoor-outliers60`'s (so plain and TTA must reproduce its "
                       "records). Reading decided before the run: TTA's update carries signal beyond its size only if "
                       "its paired interval against `random` lies above 0; `random` moving about as many pairs as "
                       "TTA (gained + lost within a factor of 1.5) and netting about 0 supports the re-roll reading."),
    Condition("dhvr-outdoor-outliers60-control-fresh", "Control on fresh pairs, second backbone outdoors: TTA against "
              "a random update of the same size, 60 % outliers", DHVR_OUTDOOR, "outdoor-varied", "outdoor",
              ("plain", "tta", "random"), knobs={"outlier_ratio": 0.6}, ablation=True, seed=CONFIRM_SEED,
              question="`dhvr-outdoor-outliers60-control` on the first 300 pairs of the confirmation seed (those of "
                       "`dhvr-outdoor-outliers60-confirm`), with the same reading."),
    Condition("dhvr-indoor-control", "Control, second backbone indoors: TTA against a random update of the same size "
              "and against rounding, in domain", DHVR, "indoor-varied", "indoor",
              ("plain", "tta", "random", "plain[threads=2]"), ablation=True,
              question="`dhvr-indoor`'s pairs, where TTA moved 13 pairs (4 gained, 9 lost; −1.7 points [−4.0, +0.7]). "
                       "Both controls of the outdoor 60 %-outlier conditions on one model in its own domain, with the "
                       "same readings decided before the run: TTA's update carries signal beyond its size only if its "
                       "paired interval against `random` lies above 0; `random`, or two threads instead of one, moving "
                       "about as many pairs as TTA (within a factor of 1.5) supports the reading that TTA's churn is "
                       "numerical sensitivity. Plain and TTA must reproduce `dhvr-indoor`'s records."),
    Condition("dhvr-outdoor-outliers60-threads", "Control, second backbone outdoors: plain inference on two torch "
              "threads against one, 60 % outliers", DHVR_OUTDOOR, "outdoor-varied", "outdoor",
              ("plain", "plain[threads=2]"), knobs={"outlier_ratio": 0.6}, ablation=True,
              question="TTA's update is tiny: about 2e-6 of the adapted parameters' norm (measured on 4 of these "
                       "pairs), a few float32 rounding steps per weight. The smallest perturbation there is: the same "
                       "weights, with torch's reductions split over two threads instead of one, which changes only "
                       "the rounding (encoder features differ by about 3e-7). On `dhvr-outdoor-outliers60`'s pairs. Reading decided "
                       "before the run: if rounding alone moves about as many pairs as TTA (gained + lost within a "
                       "factor of 1.5 of its 32), TTA's churn here is numerical sensitivity of the vote, not "
                       "adaptation."),
    Condition("indoor-search", "Rotation search on pairs that need none, indoor", INDOOR, "indoor-varied", "indoor",
              ("plain", "plain[rotation_search=yaw:12]"), ablation=True, same_pairs="indoor",
              question="`indoor`'s pairs as they come (relative yaw 10-60 deg between the views): does searching 12 "
                       "yaws cost recall where plain inference needs no help? The search can also turn a pair's "
                       "rotation closer to 0 than it came. Plain must reproduce `indoor`'s records."),
    Condition("indoor-yaw", "Unknown heading, indoor: the source turned by a uniform random yaw, with and without "
              "rotation search", INDOOR, "indoor-varied", "indoor",
              ("plain", "plain[rotation_search=yaw:12]"), knobs={"max_rotation_deg": 180.0, "rotation_axis": "up"},
              ablation=True, same_pairs="indoor-search",
              question="`indoor`'s pairs with the source turned about the vertical by an angle uniform in [0, 180] "
                       "deg, either sense (a gravity-aligned scan in an unknown heading). The encoder was trained with "
                       "30 deg of rotation augmentation, so plain inference should fail most pairs turned far. "
                       "Rotation search registers the source under 12 yaws (30 deg apart: on 32 validation pairs, "
                       "turned by ±15 deg, plain recall stayed at 28 / 32, and fell to 26 at ±22.5) and keeps the "
                       "estimate with the most supporting correspondences. Reading decided before the run: the search "
                       "recovers the rotation range if its recall here lies within noise of `indoor-search`'s on the "
                       "unturned pairs (inside its 95 % interval). FPFH is rotation-invariant, so FPFH + RANSAC is not "
                       "rerun here: `indoor` has it on the unturned pairs.",
              correction="(2026-12-24, after the run) The indoor clouds are in the camera's frame (x right, y down, "
                         "z forward), where `rotation_axis=\"up\"` (now named `\"z\"`, the same draws) is the "
                         "*optical axis*: the source here was rolled about the optical axis, not turned about the "
                         "vertical, and `yaw:12` searched rolls. The numbers stand for that rotation. Outdoors the "
                         "LiDAR's z is the vertical. [indoor-vertical](#indoor-vertical) turns the indoor source about "
                         "the vertical. Its premise that FPFH is rotation-invariant does not hold for FPFH as run here "
                         "(Open3D's unoriented normals): see [outdoor-yaw-fpfh](#outdoor-yaw-fpfh)."),
    Condition("indoor-vertical", "Unknown heading, indoor, about the vertical: the source turned about the world's up "
              "axis, with and without a rotation search about the camera's y axis", INDOOR, "indoor-varied", "indoor",
              ("plain", "plain[rotation_search=yaw:12:y]"),
              knobs={"max_rotation_deg": 180.0, "rotation_axis": "vertical"}, ablation=True, same_pairs="indoor-search",
              question="`indoor`'s pairs with the source turned about the world's vertical (in the camera's frame) by "
                       "an angle uniform in [0, 180] deg, either sense: a handheld RGB-D scan in an unknown heading, "
                       "as `indoor-yaw` meant to be (see its correction). The search rings 12 rotations, 30 deg apart, "
                       "about the camera's y axis, which is the vertical only for a level camera: the synthetic "
                       "cameras look 5-35 deg down, so a y-ring candidate can be up to 18 deg (5 deg pitch) to 71 deg "
                       "(35 deg) from the true turn (computed for 12 candidates), beyond the model's range for the "
                       "steeper views. Reading decided before the run: the y-ring recovers headings if its recall "
                       "lies inside `indoor-search`'s `yaw:12` interval on the unturned pairs; expected below it, by "
                       "the pairs whose camera looks steeply down. Plain should fail about as often as in "
                       "`indoor-yaw`."),
    Condition("outdoor-search", "Rotation search on pairs that need none, outdoor", OUTDOOR, "outdoor-varied",
              "outdoor", ("plain", "plain[rotation_search=yaw:8]"), ablation=True, same_pairs="outdoor",
              question="`outdoor`'s pairs as they come: does searching 8 yaws cost recall where plain inference needs "
                       "no help? Plain must reproduce `outdoor`'s records."),
    Condition("outdoor-yaw", "Unknown heading, outdoor: the source turned by a uniform random yaw, with and without "
              "rotation search", OUTDOOR, "outdoor-varied", "outdoor",
              ("plain", "plain[rotation_search=yaw:8]"), knobs={"max_rotation_deg": 180.0, "rotation_axis": "up"},
              ablation=True, same_pairs="outdoor-search",
              question="`outdoor`'s pairs with the source turned about the vertical by an angle uniform in [0, 180] "
                       "deg, either sense (a LiDAR sweep in an unknown heading, as at a loop closure). Trained with "
                       "15 deg of rotation augmentation; on 32 validation pairs plain recall stayed at 32 / 32 turned "
                       "by ±22.5 deg and fell to 30 at ±30, so the search uses 8 yaws, 45 deg apart. Reading decided "
                       "before the run, as indoors: against `outdoor-search`'s interval.",
              correction="(2026-12-24, after the run) Not rerunning FPFH + RANSAC here assumed FPFH rotation-invariant; "
                         "with Open3D's unoriented normals it is not: [outdoor-yaw-fpfh](#outdoor-yaw-fpfh) runs it "
                         "on these pairs."),
    Condition("outdoor-anyheading", "A model for any heading, outdoor: pointdsc-outdoor fine-tuned on sources turned "
              "about the vertical, on the turned pairs", OUTDOOR_YAW, "outdoor-varied", "outdoor", ("plain",),
              knobs={"max_rotation_deg": 180.0, "rotation_axis": "up"}, ablation=True, versus="outdoor-yaw",
              question="`outdoor-yaw`'s pairs (the source turned by a uniform random heading), registered by "
                       "`pointdsc-outdoor-yaw`: the shipped outdoor model given 600 more primary steps on training "
                       "sources turned the same way (recipe `pointdsc-outdoor-yaw`), plain inference, one "
                       "registration per pair. Reading decided before the run: the fine-tune learned headings if its "
                       "recall here lies inside `outdoor-yaw`'s `yaw:8` search interval (the search's 8 "
                       "registrations per pair against its one)."),
    Condition("outdoor-anyheading-unturned", "A model for any heading, outdoor: the same model on the pairs as they "
              "come", OUTDOOR_YAW, "outdoor-varied", "outdoor", ("plain",), ablation=True, versus="outdoor",
              question="`outdoor`'s pairs, unturned, registered by `pointdsc-outdoor-yaw`: what learning headings "
                       "cost on the pairs the shipped model was trained for. Reading decided before the run: it costs "
                       "recall if the paired difference against plain `pointdsc-outdoor` excludes 0 below."),
    Condition("outdoor-yaw-fpfh", "FPFH + RANSAC in an unknown heading: Open3D's unoriented normals against normals "
              "oriented towards the centroid", OUTDOOR, "outdoor-varied", "outdoor",
              ("plain", "fpfh-ransac", "fpfh-ransac[normal_orientation=centroid]"),
              knobs={"max_rotation_deg": 180.0, "rotation_axis": "up"}, ablation=True, same_pairs="outdoor",
              question="`outdoor-yaw`'s pairs. `outdoor-yaw` did not rerun FPFH + RANSAC, declaring FPFH rotation-"
                       "invariant; but Open3D leaves each normal's sign to its eigen-solver, a turned cloud gets about "
                       "a third of its normals flipped (`tests/test_baselines.py`), and `pointdsc-outdoor-yaw`'s "
                       "evaluation on turned pairs measured RANSAC at 54.5 % (docs/pretrained.md) against 86.5 % on "
                       "unturned ones. Readings decided before the run: unoriented normals cost RANSAC recall here if "
                       "`fpfh-ransac`'s paired difference against `outdoor`'s `fpfh-ransac` on the unturned pairs "
                       "excludes 0 below; normals oriented towards each cloud's centroid restore it if that variant's "
                       "recall lies inside `outdoor`'s `fpfh-ransac` interval."),
    Condition("outdoor-fpfh-centroid", "FPFH + RANSAC with normals oriented towards the centroid, on the pairs as they "
              "come", OUTDOOR, "outdoor-varied", "outdoor", ("plain", "fpfh-ransac[normal_orientation=centroid]"),
              ablation=True, same_pairs="outdoor",
              question="`outdoor`'s pairs unturned: does orienting the normals cost RANSAC anything where the two "
                       "clouds' signs already agree? Reading decided before the run: it costs recall if the paired "
                       "difference against `outdoor`'s `fpfh-ransac` excludes 0 below."),
    Condition("indoor-fpfh-centroid", "FPFH + RANSAC with normals oriented towards the centroid, indoors, on the pairs "
              "as they come", INDOOR, "indoor-varied", "indoor", ("plain", "fpfh-ransac[normal_orientation=centroid]"),
              ablation=True, same_pairs="indoor",
              question="`indoor`'s pairs: outdoors, orienting the normals cost RANSAC nothing on unturned pairs (+2.3 "
                       "[-1.7, +6.3], `outdoor-fpfh-centroid`) and restored it on turned ones; is it a stronger "
                       "baseline indoors, where issue 8's recall bar (the model at least RANSAC's recall) is closest? "
                       "Readings decided before the run: orienting changes RANSAC's recall if the paired difference "
                       "against `indoor`'s `fpfh-ransac` excludes 0; the bar holds against the oriented variant if "
                       "its paired difference to plain `pointdsc-indoor` here is not above 0."),
    Condition("dhvr-outdoor-outliers60-threads-fresh", "Control on fresh pairs, second backbone outdoors: plain "
              "inference on two torch threads against one, 60 % outliers", DHVR_OUTDOOR, "outdoor-varied", "outdoor",
              ("plain", "plain[threads=2]"), knobs={"outlier_ratio": 0.6}, ablation=True, seed=CONFIRM_SEED,
              question="`dhvr-outdoor-outliers60-threads` on the first 300 pairs of the confirmation seed, with the "
                       "same reading against TTA's churn on those pairs in `dhvr-outdoor-outliers60-control-fresh`."),
    Condition("indoor-steps", "Ablation, indoor: adaptation steps and step size", INDOOR, "indoor-varied", "indoor",
              ("plain", "tta[steps=1]", "tta", "tta[steps=10]", "tta[lr=2.5e-4]", "tta[optimizer=adam,lr=1e-4]"),
              question="Steps (0, 1, 5, 10) and α (2.5e-5, 2.5e-4; Adam 1e-4).", ablation=True),
    Condition("indoor-ablation", "Ablation, indoor: which tasks and which parameters adapt", INDOOR, "indoor-varied",
              "indoor", ("plain", "tta", "tta[tasks=reconstruction]", "tta[tasks=byol]", "tta[tasks=correspondence]",
                         "tta[lambda=uniform]", "tta[adapt=norm]", "tta[adapt=all]"),
              question="Test-time task subsets (the model was trained with all three), uniform instead of the learned "
                       "λ, and parameter groups (norm affine only; the whole encoder, as the paper).", ablation=True),
    Condition("indoor-beyond", "Beyond the paper, indoor: a TENT-style objective", INDOOR, "indoor-varied",
              "indoor", ("plain", "tta", "tta[tasks=entropy,adapt=norm]",
                         "tta[tasks=entropy,adapt=norm,optimizer=adam,lr=1e-3]",
                         "tta[tasks=entropy,optimizer=adam,lr=1e-3]", "tta[accept=inlier_ratio]",
                         "tta[accept=loss_decreased]"),
              question="The entropy of the rejector's inlier confidences on the pair's own correspondences, "
                       "minimised over the norm affine parameters (TENT) or the default groups, at the paper's α "
                       "and at TENT's Adam 1e-3; and Point-TTA with an acceptance rule (keep the adapted weights "
                       "only if the inlier ratio rose / the auxiliary loss fell).", ablation=True),
    Condition("dgr-outdoor-aux-outliers-steps", "Ablation, outdoor shift: larger adaptation steps on DGR at 25 % "
              "outliers", DGR_OUTDOOR_AUX, "outdoor-varied", "outdoor",
              ("plain", "tta", "tta[lr=2.5e-4]", "tta[optimizer=adam,lr=1e-4]"), knobs={"outlier_ratio": 0.25},
              question="`dgr-outdoor-aux-outliers`'s pairs, the synthetic shift that leaves the meta-trained DGR "
                       "model the most room in domain: the paper's five SGD steps at 2.5e-5 barely move the weights; "
                       "do ten times the step, or Adam at 1e-4 (the indoor candidate that failed confirmation), "
                       "pay here?", ablation=True),
    Condition("dgr-outdoor-aux-outliers-tent", "Ablation, outdoor shift: a TENT-style objective on DGR at 25 % "
              "outliers", DGR_OUTDOOR_AUX, "outdoor-varied", "outdoor",
              ("plain", "tta", "tta[tasks=entropy,adapt=norm,optimizer=adam,lr=1e-3]"),
              knobs={"outlier_ratio": 0.25},
              question="`dgr-outdoor-aux-outliers`'s pairs with TENT's recipe (entropy of the inlier network's "
                       "confidences, norm affine parameters, Adam 1e-3) instead of the auxiliary tasks.",
              ablation=True),
    Condition("indoor-adam-confirm", "Confirmation, indoor: Adam at lr 1e-4 on fresh pairs", INDOOR,
              "indoor-varied", "indoor", ("plain", "tta", "tta[optimizer=adam,lr=1e-4]"), seed=CONFIRM_SEED,
              question="Of the ~20 test-time variants tried on `indoor`'s pairs, 5 Adam steps at lr 1e-4 looked best "
                       "(`indoor-steps`: +2.7 points over plain [+0.7, +5.0] on 300 pairs), which one of 20 "
                       "comparisons can do by chance. Tested here on 300 pairs of another seed, decided before the "
                       "run: it replaces the default only if its paired interval against plain excludes 0 here too."),
    Condition("indoor-tent-confirm", "Confirmation, indoor: the TENT-style objective on fresh pairs", INDOOR,
              "indoor-varied", "indoor", ("plain", "tta", "tta[tasks=entropy,adapt=norm,optimizer=adam,lr=1e-3]"),
              seed=CONFIRM_SEED,
              question="In `indoor-beyond` (300 pairs) the entropy of the inlier confidences, minimised over the norm "
                       "affine parameters by 5 Adam steps at lr 1e-3, gave +2.3 points over plain [+0.7, +4.3] (8 "
                       "pairs gained, 1 lost) at half the default's cost: the best of about 20 test-time "
                       "variants tried on these pairs, which one of 20 comparisons can be by chance. Tested here on "
                       "300 pairs of another seed, decided before the run: it replaces the default only if its "
                       "paired interval against plain excludes 0 here too."),
    Condition("indoor-early-exit", "Beyond the paper, indoor: early exit when the model is already confident",
              INDOOR, "indoor-varied", "indoor", ("plain", "tta", "tta[early_exit=0.054]"),
              question="Skip adaptation when the unadapted inlier ratio is at least τ = 0.054, chosen on the "
                       "validation split by `python experiments/early_exit_threshold.py` (the smallest τ whose "
                       "exiting validation pairs register ≥ 95 % of the time without TTA; 21 of 100 exit). The same "
                       "recall at a lower cost? Exits count in the guard column.", ablation=True),
    *[Condition(f"indoor-seed{seed}" + ("" if stage == "meta" else f"-{stage}"),
                f"Training seed {seed}, {stage} stage: the indoor recipe retrained", f"{INDOOR}-s{seed}-{stage}",
                "indoor-varied", "indoor", ("plain",) if stage == "primary" else ("plain", "tta"),
                question=_STAGE_QUESTION[stage], ablation=True, weights=SEED_WEIGHTS, training_seed=seed, stage=stage,
                family="indoor")
      for seed in (1, 2) for stage in ("meta", "joint", "primary")],
    *[Condition(f"outdoor-seed{seed}" + ("" if stage == "meta" else f"-{stage}"),
                f"Training seed {seed}, {stage} stage: the outdoor recipes retrained",
                f"{OUTDOOR if stage == 'primary' else OUTDOOR_AUX}-s{seed}-{stage}",
                "outdoor-varied", "outdoor", ("plain",) if stage == "primary" else ("plain", "tta"),
                question=_STAGE_QUESTION[stage].replace("as the shipped model (seed 0)",
                                                        "as the shipped pointdsc-outdoor-aux (seed 0)"),
                ablation=True, weights=SEED_WEIGHTS, training_seed=seed, stage=stage, family="outdoor")
      for seed in (1, 2) for stage in ("meta", "joint", "primary")],
    *[Condition(f"dgr-outdoor-seed{seed}" + ("" if stage == "primary" else f"-{stage}"),
                f"Training seed {seed}, {stage} stage: the DGR recipes retrained",
                f"{DGR_OUTDOOR if stage == 'primary' else DGR_OUTDOOR_AUX}-s{seed}-{stage}", "outdoor-varied",
                "outdoor", ("plain", "tta"),
                question=("`dgr-outdoor`'s pairs with the DGR head trained again with another seed (the shipped "
                          "model's stage, its test-time settings): do DGR's rows and TTA's effect hold across seeds?"
                          if stage == "primary" else _STAGE_QUESTION[stage].replace(
                              "as the shipped model (seed 0)", "as the shipped dgr-outdoor-aux (seed 0)")),
                ablation=True, weights=SEED_WEIGHTS, training_seed=seed, stage=stage, family="dgr")
      for seed in (1, 2) for stage in ("primary", "joint", "meta")],
    # Seed 0's joint stage, which the shipped dgr-outdoor-aux (its meta stage) does not keep: the shipped run again.
    Condition("dgr-outdoor-seed0-joint", "Training seed 0, joint stage: the shipped dgr-outdoor-aux's run again",
              f"{DGR_OUTDOOR_AUX}-s0-joint", "outdoor-varied", "outdoor", ("plain", "tta"),
              question=_STAGE_QUESTION["joint"], ablation=True, weights=SEED_WEIGHTS, training_seed=0, stage="joint",
              family="dgr"),
    *[Condition(f"dgr-tasks-{key}-seed{seed}",
                f"Training-time tasks, seed {seed}: dgr-outdoor-aux trained with {TASK_ROWS[key][0].split(':')[0]}",
                f"dgr-outdoor-aux-{key}-s{seed}-meta", "outdoor-varied", "outdoor",
                ("plain",) if key == "none" else ("plain", "tta"),
                question=("Which auxiliary tasks make joint and meta-auxiliary training pay, and does training "
                          "without any (the same `L_pri` steps) pay as much? TTA with the tasks the model was "
                          "trained with." if key != "none" else
                          "The control: the same joint and meta schedule with `L_aux` at weight 0 and no inner "
                          "steps. Its plain recall against the auxiliary-trained rows says what the tasks add."),
                ablation=True, weights=SEED_WEIGHTS, training_seed=seed, stage="meta", family="dgr-tasks")
      for seed in TASK_SEEDS for key in ("none", "rec", "rec-cc")],
    *[Condition(f"indoor-width-{key}-seed{seed}",
                f"Encoder width, seed {seed}: pointdsc-indoor's primary stage with {WIDTH_ROWS[key][0]} FCGF widths",
                f"{INDOOR}-{key}-s{seed}-primary", "indoor-varied", "indoor", ("plain",),
                question=("Does the encoder's size limit accuracy? The recipe's primary stage (the same pairs, steps, "
                          "head and seed) with FCGF's widths " + " / ".join(map(str, WIDTHS[f"{INDOOR}-{key}"]))
                          + ", against the recipe's widths' primary stage of the same seed (`indoor-seed"
                          f"{seed}-primary`). Declared before the runs: a width is \"better\" or \"worse\" only "
                          "if the paired interval excludes 0." + (
                              " The mid width ships (all three stages, as `pointdsc-indoor-mid`) only if it is "
                              "\"better\" over both its seeds." if key == "mid" else "")),
                ablation=True, weights=SEED_WEIGHTS, training_seed=seed, stage="primary", family="indoor-width")
      for key in WIDTH_SEEDS for seed in WIDTH_SEEDS[key]],
    Condition("real-3dmatch", "Real scans: 3DMatch (redkitchen)", INDOOR, "real:3dmatch_redkitchen", "indoor",
              ("plain", "tta", *_CLASSICAL), question="Reality check."),
    Condition("real-3dmatch-dhvr", "Real scans, second backbone: 3DMatch (redkitchen), the DHVR model", DHVR,
              "real:3dmatch_redkitchen", "indoor", ("plain", "tta"), versus="real-3dmatch", question="Reality check."),
    Condition("real-3dmatch-mid", "Real scans, a wider encoder: 3DMatch (redkitchen), the mid-width model", MID,
              "real:3dmatch_redkitchen", "indoor", ("plain", "tta"), versus="real-3dmatch", question="Reality check."),
    Condition("real-kitti", "Real scans: KITTI (sequence 00)", OUTDOOR, "real:kitti_seq00", "outdoor",
              ("plain", *_CLASSICAL), question="Reality check."),
    Condition("real-kitti-aux", "Real scans, TTA: KITTI (sequence 00), the auxiliary-trained outdoor model",
              OUTDOOR_AUX, "real:kitti_seq00", "outdoor", ("plain", "tta"), versus="real-kitti",
              question="Reality check."),
    Condition("real-kitti-dgr", "Real scans, third backbone: KITTI (sequence 00), the outdoor DGR model",
              DGR_OUTDOOR, "real:kitti_seq00", "outdoor", ("plain", "tta"), versus="real-kitti-aux",
              question="Reality check."),
    Condition("real-kitti-dhvr", "Real scans, second backbone: KITTI (sequence 00), the outdoor DHVR model",
              DHVR_OUTDOOR, "real:kitti_seq00", "outdoor", ("plain", "tta"), versus="real-kitti-aux",
              question="Reality check."),
    # After the conditions they are compared with (the page's versus lines read those conditions' records).
    *[Condition(name, f"Low-overlap training, {stage} stage: pointdsc-indoor trained further at 10-90 % overlap, on "
                      f"{versus}'s pairs", f"{INDOOR}-lo-s0-{stage}", domain, "indoor", methods, knobs=knobs,
                versus=versus, ablation=True, weights=SEED_WEIGHTS, training_seed=0, stage=stage, family="indoor-lo",
                question=(f"`{versus}`'s pairs with `pointdsc-indoor` trained further through the three stages on "
                          "`indoor-varied` with the overlap drawn from 10-90 % instead of 30-90 % "
                          "(`python experiments/train_seeds.py --recipe pointdsc-indoor-lo --seeds 0`; nothing else "
                          "changed). Declared before the runs: the low-overlap training helps at low overlap only if "
                          "its plain recall on `indoor-lowoverlap`'s pairs is above `pointdsc-indoor`'s (paired "
                          "interval above 0), and costs at 30-90 % overlap only if its plain recall on `indoor`'s "
                          "pairs is below (interval below 0); TTA helps it only where TTA's paired interval lies "
                          "above 0. One training seed: the rows describe this run, not the recipe."
                          + (" The primary stage (the 300-step fine-tune alone): what the joint and meta stages add."
                             if stage == "primary" else "")))
      for name, versus, domain, knobs, stage, methods in (
          ("indoor-lo-lowoverlap", "indoor-lowoverlap", "indoor-varied", LOW_OVERLAP, "meta", ("plain", "tta")),
          ("indoor-lo-lowoverlap-primary", "indoor-lowoverlap", "indoor-varied", LOW_OVERLAP, "primary", ("plain",)),
          ("indoor-lo", "indoor", "indoor-varied", {}, "meta", ("plain", "tta")),
          ("indoor-lo-lomatch", "indoor-lomatch", "indoor-lomatch", {}, "meta", ("plain",)),
          ("indoor-lo-real-3dmatch", "real-3dmatch", "real:3dmatch_redkitchen", {}, "meta", ("plain", "tta")))],
    *[Condition(f"indoor-lo-lowoverlap-seed{seed}",
                f"Low-overlap training, seed {seed}: pointdsc-indoor trained further at 10-90 % overlap, on "
                "indoor-lowoverlap's pairs", f"{INDOOR}-lo-s{seed}-meta", "indoor-varied", "indoor", ("plain",),
                knobs=LOW_OVERLAP, versus="indoor-lowoverlap", ablation=True, weights=SEED_WEIGHTS,
                training_seed=seed, stage="meta", family="indoor-lo",
                question=("`indoor-lo-lowoverlap` with the low-overlap recipe trained again with another training "
                          f"seed (`python experiments/train_seeds.py --recipe pointdsc-indoor-lo --seeds {seed}`; "
                          "every seed starts from the shipped `pointdsc-indoor`, so the seed changes the fine-tune's "
                          "augmentation and draws only). Declared 2026-12-24, after seed 0's result (+4.7 [+1.3, +8.3] "
                          "over `pointdsc-indoor`) and before these runs: the recipe helps at low overlap only if its "
                          "plain recall, averaged per pair over training seeds 0, 1 and 2, is above "
                          "`pointdsc-indoor`'s (paired interval above 0)."))
      for seed in LOW_OVERLAP_SEEDS[1:]],
]}


@dataclass(frozen=True)
class MultiwayCondition:
    """Multiway registration (the paper's scene-reconstruction experiment): ``trajectories`` synthetic fragment
    sequences (:func:`pcr_tta.multiway.synthetic_trajectory`, seeds ``TEST_SEED * 1000 + k``), every pair
    registered by each method, Open3D pose-graph optimisation, absolute trajectory error against ground truth."""

    name: str
    title: str
    model: str
    domain: str
    thresholds: str
    methods: tuple[str, ...]
    trajectories: int = 10
    fragments: int = 6
    voxel_size: float = 0.05
    question: str = ""
    knobs: dict[str, Any] = field(default_factory=dict)
    scale: float = 1.0
    real: bool = False

    @property
    def directory(self) -> Path | None:
        return None  # the shipped model


MULTIWAY: dict[str, MultiwayCondition] = {c.name: c for c in [
    MultiwayCondition("multiway-indoor", "Multiway registration, indoor (6 fragments per room, all pairs)", INDOOR,
                      "indoor-varied", "indoor", ("plain", "tta", "fpfh-ransac"),
                      question="Does TTA make pose graphs better (absolute trajectory error after optimisation)?"),
]}


# ------------------------------------------------------------------------------------------------ methods
def parse_method(spec: str) -> tuple[str, dict[str, Any]]:
    """``"tta[steps=10,lr=1e-4]"`` -> ``("tta", {"steps": 10, "lr": 1e-4})`` (values parsed as JSON, else text)."""
    kind, _, body = spec.partition("[")
    options: dict[str, Any] = {}
    for item in filter(None, body.rstrip("]").split(",")):
        key, _, value = item.partition("=")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return kind, options


def _scaled(pair: RegistrationPair, scale: float) -> RegistrationPair:
    return RegistrationPair(pair.source * scale, pair.target * scale, None, dict(pair.meta))


def keep_tasks(wrapper, names: list[str]) -> None:
    """Adapt with only these auxiliary tasks at test time. Tasks the model has keep their learned weights λ (not
    renormalised, so each kept task's step is what it contributes in the full objective; a test-time ablation: the
    model was trained with all three). A parameter-free task it lacks (``entropy``, the TENT-style objective) is
    added with weight 1."""
    from pcr_tta.auxiliary import LossBalancer, available_tasks, build_task

    unknown = sorted(set(names) - set(wrapper.aux_tasks) - set(available_tasks()))
    if unknown:
        raise SystemExit(f"unknown task(s) {unknown}; the model has {list(wrapper.aux_tasks)}, registered: "
                         f"{available_tasks()}")
    lam = dict(zip(wrapper.balancer.names, wrapper.balancer.weights().tolist()))
    for name in list(wrapper.aux_tasks):
        if name not in names:
            del wrapper.aux_tasks[name]
    for name in names:
        if name not in wrapper.aux_tasks:
            task = build_task(name)
            if any(True for _ in task.parameters()):
                raise SystemExit(f"task {name!r} has a head the model never trained; only parameter-free tasks "
                                 "can be added at test time")
            wrapper.aux_tasks[name] = task
    wrapper.balancer = LossBalancer(list(wrapper.aux_tasks), {n: lam.get(n, 1.0) for n in wrapper.aux_tasks})


def randomised_update(live: dict[str, torch.Tensor], adapted: dict[str, torch.Tensor],
                      generator: torch.Generator) -> dict[str, torch.Tensor]:
    """``live + r`` per tensor, where ``r`` is Gaussian noise rescaled to the norm of that tensor's update
    ``adapted - live``: an update of TTA's size, per tensor, in a random direction (the ``random`` control).

    A tensor TTA did not move stays as it is. Fresh tensors; ``live`` and ``adapted`` are read, not modified.
    """
    out = {}
    for name, phi in adapted.items():
        theta = live[name].detach()
        size = (phi - theta).norm()
        noise = torch.randn(theta.shape, generator=generator, dtype=theta.dtype, device=theta.device)
        scale = size / noise.norm() if float(size) > 0 and float(noise.norm()) > 0 else torch.zeros(())
        out[name] = theta + noise * scale
    return out


def build(condition: Condition, spec: str) -> Callable[[RegistrationPair], RegistrationResult]:
    """A callable ``pair (no ground truth) -> result`` whose transform is in the pair's own units."""
    kind, options = parse_method(spec)
    if kind in _CLASSICAL:
        return build_method(kind, preset=condition.thresholds, seed=0, **options)
    if kind not in ("plain", "tta", "random"):
        raise SystemExit(f"unknown method {spec!r} in condition {condition.name!r}")
    options = dict(options)
    adapt, tasks, lam = options.pop("adapt", None), options.pop("tasks", None), options.pop("lambda", None)
    threads = options.pop("threads", None)
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise SystemExit(f"{spec!r}: threads must be a positive integer")
    wrapper = pretrained(condition.model, directory=condition.directory, **options)
    if kind in ("tta", "random") and wrapper.config.steps == 0:
        raise SystemExit(f"{spec!r}: {condition.model} has TTA off")
    if tasks is not None:
        keep_tasks(wrapper, tasks.split("+"))
    if lam is not None:
        if lam != "uniform":
            raise SystemExit(f"{spec!r}: lambda must be 'uniform' (the learned weights are the default)")
        from pcr_tta.auxiliary import LossBalancer

        names = list(wrapper.aux_tasks)
        wrapper.balancer = LossBalancer(names, {n: 1.0 / len(names) for n in names})
    if adapt is not None or tasks is not None:
        wrapper.adapt_names = wrapper._resolve(adapt or list(wrapper.recipe.tta.adapt))
    scale = condition.scale

    def call(p: RegistrationPair) -> RegistrationResult:
        if kind == "random":
            return _random_control(wrapper, p)
        return wrapper(p) if kind == "tta" else wrapper.register(p)

    def run(pair: RegistrationPair) -> RegistrationResult:
        p = _scaled(pair, scale) if scale != 1.0 else pair
        if threads is None:
            result = call(p)
        else:  # only the floats' summation order changes (torch's reductions split by thread)
            before = torch.get_num_threads()
            torch.set_num_threads(threads)
            try:
                result = call(p)
            finally:
                torch.set_num_threads(before)
        if scale != 1.0:
            T = result.transform.clone()
            T[:3, 3] /= scale
            result = dataclasses.replace(result, transform=T)
        return result

    run.wrapper = wrapper  # type: ignore[attr-defined]
    return run


def _random_control(wrapper, pair: RegistrationPair) -> RegistrationResult:
    """Adapt as TTA does, then register with :func:`randomised_update` of that adaptation instead. The noise is
    seeded by the pair's name, so a resumed run draws what a fresh one would. Where TTA's guard would veto the
    adaptation before registering (non-finite or diverging loss) the plain result is returned, as TTA does."""
    import zlib

    adaptation = wrapper.adapt(pair)
    diag = adaptation.diagnostics
    if wrapper._pre_registration_veto(diag) is not None:
        diag.accepted = False
        result = wrapper.register(pair)
    else:
        g = torch.Generator().manual_seed(zlib.crc32(str(pair.meta.get("name", "")).encode()))
        params = randomised_update(dict(wrapper.named_parameters()), adaptation.params, g)
        result = wrapper.register(pair, params=params)
    result.extras["tta"] = diag
    return result


# ------------------------------------------------------------------------------------------------ running
def _pairs(condition: Condition, n: int):
    """``(index, pair)`` for the condition's first ``n`` test pairs (generated lazily; failed seeds skipped)."""
    if condition.real:
        folder = SHARED / condition.domain.split(":", 1)[1]
        if not folder.is_dir():
            return
        real = FolderPairs(folder)
        for i in range(min(n, len(real))):
            yield i, real[i]
        return
    pool = SyntheticPairs(condition.domain_config(), 2 * n + 16, seed=condition.seed)
    found = 0
    for i in range(len(pool)):
        if found == n:
            return
        try:
            pair = pool[i]
        except PairGenerationError:
            continue
        found += 1
        yield i, pair


def _score(fn, pair: RegistrationPair, thr) -> dict[str, Any]:
    tick = time.perf_counter()
    fallback = solver = ""
    try:
        result = fn(pair.without_ground_truth())
        # Which solver gave the transform, for models that say (DGR: its safeguard RANSAC or not; DHVR: "hough").
        solver = result.extras.get("solver", "")
        T = result.transform.detach().double().cpu()
        re = float(rotation_error(T, pair.T_target_source.double()))
        te = float(translation_error(T, pair.T_target_source.double()))
        diag = result.extras.get("tta")
        if diag is not None and not diag.accepted:
            fallback = diag.fallback_reason or "rejected"
        error = ""
    except Exception as exc:  # noqa: BLE001 - a failed registration is a failed pair, recorded with its reason
        re = te = math.nan
        error = f"{type(exc).__name__}: {exc}"[:200]
    record = {"re": re, "te": te, "success": bool(re < thr.rotation_deg and te < thr.translation_m),
              "seconds": time.perf_counter() - tick, "fallback": fallback, "error": error}
    if isinstance(solver, str) and solver:
        record["solver"] = solver
    return record


def _identity(condition: Condition, pairs: int) -> dict[str, Any]:
    if condition.directory is not None and not (condition.directory / f"{condition.model}.json").is_file():
        raise SystemExit(f"{condition.name}: no exported weights {condition.model} in {condition.directory}; train "
                         f"and export them with `{_train_command(condition)}`")
    card = model_card(condition.model, condition.directory)
    return {"condition": condition.name, "model": condition.model, "sha256": card["sha256"],
            "test_time": (card.get("test_time") or {}).get("settings", {}), "domain": condition.domain,
            "knobs": condition.knobs, "scale": condition.scale, "thresholds": condition.thresholds,
            "seed": condition.seed, "methods": list(condition.methods), "pairs_requested": pairs}


def _reproduces(condition: Condition) -> list[dict[str, Any]]:
    """For seed 0 of a shipped recipe trained again: what experiments/train_seeds.py found comparing the run's
    exports with the shipped weights (``reproduces`` in the cards of its other stages), kept with the records."""
    if condition.training_seed != 0 or condition.directory is None:
        return []
    found = []
    for stage in STAGES:
        card = condition.directory / f"{condition.recipe}-s0-{stage}.json"
        same = json.loads(card.read_text()).get("reproduces") if card.is_file() else None
        if same:
            found.append({**same, "stage": stage})
    return found


#: What a classical method's records depend on: the pairs and the thresholds, not the model.
_PAIR_KEYS = ("domain", "knobs", "thresholds", "seed")


def _carry_classical(old: dict[str, Any], state: dict[str, Any]) -> dict[str, Any]:
    """``state`` (a fresh start) with ``old``'s FPFH + RANSAC / FGR records kept where they score the same pairs.

    The classical methods never see the model (they run on the unscaled clouds with the test domain's preset), so
    a condition rerun for new weights need not pay for them again. Their seconds then come from the older run: the
    carried methods and that run are recorded in ``state["carried"]`` and the page says so."""
    if any(old.get(k) != state.get(k) for k in _PAIR_KEYS):
        return state
    kept = [m for m in state["methods"] if m in _CLASSICAL and old.get("records", {}).get(m)]
    if not kept:
        return state
    state = {**state, "records": {**state["records"], **{m: old["records"][m] for m in kept}}}
    state["carried"] = {"methods": kept, "run": (old.get("runs") or [{}])[-1],
                        "seconds": sum(r["seconds"] for m in kept for r in old["records"][m])}
    return state


def run_condition(condition: Condition, pairs: int, *, fresh: bool = False, progress: bool = True) -> Path:
    RECORDS.mkdir(parents=True, exist_ok=True)
    path = RECORDS / f"{condition.name}.json"
    ident = _identity(condition, pairs)
    state: dict[str, Any] = {**ident, "records": {m: [] for m in condition.methods}, "seconds": 0.0, "runs": []}
    if path.exists() and not fresh:
        old = json.loads(path.read_text())
        same = {k: old.get(k) for k in ident if k != "pairs_requested"} == {k: v for k, v in ident.items()
                                                                          if k != "pairs_requested"}
        if not same:
            raise SystemExit(f"{path} holds records of other weights or settings; rerun with --fresh")
        state = {**old, "pairs_requested": max(pairs, old.get("pairs_requested", 0))}
    if fresh and path.exists():
        state = _carry_classical(json.loads(path.read_text()), state)
    reproduces = _reproduces(condition)
    if reproduces:
        state["reproduces"] = reproduces
    done = {m: {r["index"] for r in state["records"][m]} for m in condition.methods}
    methods = {m: build(condition, m) for m in condition.methods}
    thr = PRESETS[condition.thresholds]
    run_info = {"command": "python experiments/results.py " + " ".join(sys.argv[1:]), "commit": commit(),
                "date": time.strftime("%Y-%m-%d"), "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                "torch": torch.__version__, "threads": torch.get_num_threads()}
    t0, since_save, before = time.perf_counter(), 0, float(state.get("seconds", 0.0))

    def save() -> None:
        state["seconds"] = before + time.perf_counter() - t0
        with atomic_write(path, "w") as fh:
            fh.write(json.dumps(state, indent=0, default=float) + "\n")

    state["runs"] = state.get("runs", []) + [run_info]
    bar = tqdm(_pairs(condition, pairs), total=pairs, desc=condition.name, disable=not progress, dynamic_ncols=True)
    for index, pair in bar:
        todo = [m for m in methods if index not in done[m]]
        if not todo:
            continue
        for m in todo:
            rec = _score(methods[m], pair, thr)
            rec.update(index=index, pair=pair.name, overlap=pair.meta.get("overlap"))
            state["records"][m].append(rec)
        since_save += 1
        if since_save >= SAVE_EVERY:
            save()
            since_save = 0
        ok = {m: np.mean([r["success"] for r in state["records"][m]]) for m in condition.methods[:2]}
        bar.set_postfix({m: f"{100 * v:.1f}" for m, v in ok.items()})
    save()
    return path


def run_multiway(condition: MultiwayCondition, trajectories: int, *, fresh: bool = False,
                 progress: bool = True) -> Path:
    from pcr_tta.multiway import absolute_trajectory_error, multiway_register, synthetic_trajectory

    RECORDS.mkdir(parents=True, exist_ok=True)
    path = RECORDS / f"{condition.name}.json"
    card = model_card(condition.model)
    ident = {"condition": condition.name, "model": condition.model, "sha256": card["sha256"],
             "test_time": (card.get("test_time") or {}).get("settings", {}), "domain": condition.domain,
             "fragments": condition.fragments, "voxel_size": condition.voxel_size, "methods": list(condition.methods)}
    state: dict[str, Any] = {**ident, "trajectories": [], "seconds": 0.0, "runs": []}
    if path.exists() and not fresh:
        old = json.loads(path.read_text())
        if {k: old.get(k) for k in ident} != ident:
            raise SystemExit(f"{path} holds records of other weights or settings; rerun with --fresh")
        state = old
    state["requested"] = max(trajectories, state.get("requested", 0))
    state["runs"] = state.get("runs", []) + [{"command": "python experiments/results.py " + " ".join(sys.argv[1:]),
                                              "commit": commit(), "date": time.strftime("%Y-%m-%d"),
                                              "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                                              "torch": torch.__version__, "threads": torch.get_num_threads()}]
    done = {t["seed"] for t in state["trajectories"]}
    methods = {m: build(condition, m) for m in condition.methods}  # type: ignore[arg-type]
    t0, before = time.perf_counter(), float(state.get("seconds", 0.0))
    for k in tqdm(range(trajectories), desc=condition.name, disable=not progress, dynamic_ncols=True):
        seed = TEST_SEED * 1000 + k
        if seed in done:
            continue
        traj = synthetic_trajectory(condition.domain, fragments=condition.fragments, seed=seed)
        row: dict[str, Any] = {"seed": seed, "methods": {}}
        for m, fn in methods.items():
            try:
                res = multiway_register(traj.fragments, fn, voxel_size=condition.voxel_size, name=f"traj{seed}")
                opt = absolute_trajectory_error(res.T_world_fragment, traj.T_world_fragment)
                odo = absolute_trajectory_error(res.T_world_fragment_odometry, traj.T_world_fragment)
                edges = []
                for e in res.edges:
                    if e.T_target_source is None:
                        re = te = math.nan
                    else:
                        gt = traj.T_target_source(e.source, e.target).double()
                        re = float(rotation_error(e.T_target_source.double(), gt))
                        te = float(translation_error(e.T_target_source.double(), gt))
                    edges.append({"edge": [e.source, e.target], "kind": e.kind, "status": e.status, "re": re,
                                  "te": te})
                row["methods"][m] = {"ate_m": opt.translation_rmse, "rot_deg": opt.rotation_mean_deg,
                                     "ate_odometry_m": odo.translation_rmse, "rot_odometry_deg": odo.rotation_mean_deg,
                                     "kept": len(res.loop_closures), "pruned": len(res.pruned),
                                     "seconds": res.seconds, "edges": edges, "error": ""}
            except Exception as exc:  # noqa: BLE001 - recorded, the trajectory counts as failed for this method
                row["methods"][m] = {"ate_m": math.nan, "error": f"{type(exc).__name__}: {exc}"[:200]}
        state["trajectories"].append(row)
        state["seconds"] = before + time.perf_counter() - t0
        with atomic_write(path, "w") as fh:
            fh.write(json.dumps(state, indent=0, default=float) + "\n")
    return path


def render_multiway(condition: MultiwayCondition, state: dict) -> list[str]:
    rows = [t for t in state["trajectories"] if all(m in t["methods"] for m in condition.methods)]
    last = (state.get("runs") or [{}])[-1]
    thr = PRESETS[condition.thresholds]
    out = [f"## {condition.name}", "", f"**{condition.title}.** {condition.question}", "",
           f"{len(rows)} trajectories of {condition.fragments} fragments of `{condition.domain}` (seeds "
           f"{TEST_SEED * 1000}…), every pair registered, Open3D pose-graph optimisation (loop closures may be "
           f"pruned), pose-graph voxel {condition.voxel_size:g} m; ATE: RMSE of the fragment positions after aligning "
           "the first pose, and the mean rotation error ([multiway.md](multiway.md)). "
           f"`{last.get('command', '?')}` at commit `{last.get('commit', '?')}` on {last.get('date', '?')}; "
           f"{state.get('seconds', 0):.0f} s in all.", "",
           "| method | trajectories | ATE optimised cm, mean [95 %] | − plain cm [paired 95 %] | ATE odometry only cm | "
           "rotation ° (opt / odo) | loop closures kept / pruned | edges registered (RE / TE thresholds) | "
           "s/trajectory | failed |", "|---|---|---|---|---|---|---|---|---|---|"]
    base = None
    for m in condition.methods:
        recs = [t["methods"][m] for t in rows]
        good = [r for r in recs if not r.get("error")]
        ate = np.array([r["ate_m"] for r in good])
        if not len(ate):
            out.append(f"| {m} | 0 | — | — | — | — | — | — | — | {len(recs)} |")
            continue
        lo, hi = bootstrap_interval(ate)
        diff = "—"
        if base is None:
            base = {t["seed"]: t["methods"][m] for t in rows}
        elif m != condition.methods[0]:
            pairs = [(t["methods"][m]["ate_m"], base[t["seed"]]["ate_m"]) for t in rows
                     if not t["methods"][m].get("error") and not base[t["seed"]].get("error")]
            a, b = np.array(pairs).T
            dlo, dhi = bootstrap_interval(a, b, seed=1)
            diff = f"{100 * (a.mean() - b.mean()):+.1f} [{100 * dlo:+.1f}, {100 * dhi:+.1f}]"
        edges = [e for r in good for e in r["edges"]]
        ok = sum(e["re"] < thr.rotation_deg and e["te"] < thr.translation_m for e in edges)
        out.append(f"| {m} | {len(good)} | {100 * ate.mean():.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | {diff} | "
                   f"{100 * np.mean([r['ate_odometry_m'] for r in good]):.1f} | "
                   f"{np.mean([r['rot_deg'] for r in good]):.2f} / {np.mean([r['rot_odometry_deg'] for r in good]):.2f} | "
                   f"{sum(r['kept'] for r in good)} / {sum(r['pruned'] for r in good)} | "
                   f"{ok} of {len(edges)} | {np.median([r['seconds'] for r in good]):.1f} | {len(recs) - len(good)} |")
    if len(rows) < state.get("requested", 0):
        out += ["", f"Partial: {len(rows)} of {state['requested']} trajectories done; "
                    f"`python experiments/results.py run {condition.name}` resumes."]
    return out + [""]


# ------------------------------------------------------------------------------------------------ rendering
def _summary(records: list[dict], base: list[dict] | None) -> dict[str, Any]:
    ok = np.array([r["success"] for r in records], dtype=float)
    lo, hi = bootstrap_interval(ok)
    out = {"pairs": len(records), "rr": ok.mean(), "ci": (lo, hi)}
    if base is not None:
        b = np.array([r["success"] for r in base], dtype=float)
        out["diff"] = ok.mean() - b.mean()
        out["diff_ci"] = bootstrap_interval(ok, b, seed=1)
        out["wins"] = int(((ok == 1) & (b == 0)).sum())
        out["losses"] = int(((ok == 0) & (b == 1)).sum())
    good = [r for r in records if r["success"]]
    out["re"] = statistics.median(r["re"] for r in good) if good else math.nan
    out["te"] = statistics.median(r["te"] for r in good) if good else math.nan
    out["seconds"] = statistics.median(r["seconds"] for r in records) if records else math.nan
    out["seconds_mean"] = statistics.fmean(r["seconds"] for r in records) if records else math.nan
    out["fallback"] = sum(bool(r["fallback"]) for r in records)
    out["errors"] = sum(bool(r.get("error")) for r in records)
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _interval(ci) -> str:
    return f"[{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}]"


def _verdict(ci) -> str:
    """A paired interval ``(lo, hi)`` read as ``"helps"`` (above 0), ``"hurts"`` (below) or ``"no measurable effect"``."""
    lo, hi = ci
    return "helps" if lo > 0 else "hurts" if hi < 0 else "no measurable effect"


def _better(ci) -> str:
    """A paired interval of one model against another: ``"better"``, ``"worse"`` or ``"no measurable difference"``."""
    return "better" if ci[0] > 0 else "worse" if ci[1] < 0 else "no measurable difference"


_WHY = {"helps": "interval above 0", "hurts": "interval below 0", "no measurable effect": "interval contains 0"}


def _reading(d: dict) -> str:
    v = _verdict(d["diff_ci"])
    return f"{v} ({_WHY[v]})"


def _no_tta(cond: Condition) -> str:
    """The headline's reading for a condition without a ``tta`` method: the model's TTA is off, or not run here."""
    steps = ((model_card(cond.model, cond.directory).get("recipe") or {}).get("tta") or {}).get("steps")
    return "TTA off" if steps == 0 else "TTA not run here"


def findings(summaries: dict[str, dict[str, dict]], records: dict[str, dict[str, list[dict]]]) -> list[str]:
    """The headline in sentences, computed from the same summaries as the tables (nothing typed in by hand).

    ``summaries[condition][method]`` are :func:`_summary` outputs against ``plain``; ``records`` the per-pair
    records they came from (variants are compared with the default ``tta`` on the same pairs here)."""
    tta = {c: s["tta"] for c, s in summaries.items()
           if "tta" in s and "plain" in s and not CONDITIONS[c].real and not CONDITIONS[c].ablation}
    real = {c: s["tta"] for c, s in summaries.items() if "tta" in s and "plain" in s and CONDITIONS[c].real}
    if not tta:
        return []
    verdict: dict[str, list[str]] = {"helps": [], "hurts": [], "no measurable effect": []}
    for c, t in tta.items():
        verdict[_verdict(t["diff_ci"])].append(c)
    lines = ["### What the tables say", "",
             "Generated from the records, like every number on this page. The default is `tta` (Point-TTA as "
             "shipped); a condition counts as \"helps\" or \"hurts\" only when the paired 95 % interval of "
             "TTA − plain excludes 0.", ""]
    lines.append(f"- **TTA against plain**, {len(tta)} synthetic condition(s) (ablations and controls, which "
                 "re-test other conditions' pairs, apart): "
                 + ", ".join(f"{k} in {len(v)}" + (f" ({', '.join(v)})" if v else "") for k, v in verdict.items())
                 + ".")
    best = max(tta, key=lambda c: tta[c]["diff"])
    worst = min(tta, key=lambda c: tta[c]["diff"])
    lines.append(f"- Largest paired difference {100 * tta[best]['diff']:+.1f} points {_interval(tta[best]['diff_ci'])} "
                 f"({best}), smallest {100 * tta[worst]['diff']:+.1f} {_interval(tta[worst]['diff_ci'])} ({worst}); "
                 f"pairs gained / lost over all conditions: {sum(t['wins'] for t in tta.values())} / "
                 f"{sum(t['losses'] for t in tta.values())} of {sum(t['pairs'] for t in tta.values())}.")
    ratios = sorted(t["seconds"] / summaries[c]["plain"]["seconds"] for c, t in tta.items()
                    if summaries[c]["plain"]["seconds"] > 0)
    if ratios:
        lines.append(f"- Cost: TTA's median seconds per pair are {statistics.median(ratios):.1f}x plain's "
                     f"({ratios[0]:.1f}x to {ratios[-1]:.1f}x across conditions).")
    for c, t in real.items():
        lines.append(f"- Real pairs ({c}, a reality check too small to tell): plain {_pct(summaries[c]['plain']['rr'])} %, "
                     f"TTA {_pct(t['rr'])} %, {t['wins']} gained / {t['losses']} lost of {t['pairs']}.")
    lines.append(f"- Guard (divergence / non-finite checks of the default): kept the unadapted weights on "
                 f"{sum(t['fallback'] for t in tta.values())} of {sum(t['pairs'] for t in tta.values())} pairs.")
    variants = [(c, m) for c, s in summaries.items() for m in s if m.startswith("tta[") and "tta" in s]
    if variants:
        scored = []
        for c, m in variants:
            d = _summary(records[c][m], records[c]["tta"])
            scored.append((d, c, m))
        better = [(c, m) for d, c, m in scored if _verdict(d["diff_ci"]) == "helps"]
        worse = [(c, m) for d, c, m in scored if _verdict(d["diff_ci"]) == "hurts"]
        lines += [f"- **Test-time variants against the default** `tta` on the same pairs: "
                  + (f"{len(better)} beat it beyond noise (" + ", ".join(f"`{m}` in {c}" for c, m in better) + ")"
                     if better else "none beats it beyond noise")
                  + (f"; {len(worse)} are worse beyond noise (" + ", ".join(f"`{m}` in {c}" for c, m in worse) + ")"
                     if worse else "; none is worse beyond noise") + ".", "",
                  "| condition | variant | pairs | RR % | − tta [paired 95 %] | gained / lost vs tta | "
                  "s/pair variant / tta, median (mean) | guard |", "|---|---|---|---|---|---|---|---|"]
        for d, c, m in scored:
            lines.append(f"| [{c}](#{c}) | `{m}` | {d['pairs']} | {_pct(d['rr'])} | {100 * d['diff']:+.1f} "
                         f"{_interval(d['diff_ci'])} | {d['wins']} / {d['losses']} | {d['seconds']:.2f} ({d['seconds_mean']:.2f}) / "
                         f"{summaries[c]['tta']['seconds']:.2f} ({summaries[c]['tta']['seconds_mean']:.2f}) | "
                         f"{d['fallback']} |")
    controls = [c for c, s in summaries.items() if "random" in s and "tta" in s]
    if controls:
        def control(c: str) -> str:
            t, r = summaries[c]["tta"], summaries[c]["random"]
            d = _summary(records[c]["tta"], records[c]["random"])
            return (f"[{c}](#{c}): TTA gains / loses {t['wins']} / {t['losses']} of {t['pairs']} pairs against plain, "
                    f"a random update of the same size {r['wins']} / {r['losses']}; TTA − random "
                    f"{100 * d['diff']:+.1f} {_interval(d['diff_ci'])}")

        lines += ["", "- **Controls for TTA's churn** (TTA's update against a random one of its size, same pairs): "
                  + "; ".join(control(c) for c in controls)
                  + ". The rounding controls (`plain[threads=2]`) are in their sections."]
    lines += _rotation_findings(summaries)
    return lines + [""]


def _rotation_findings(summaries: dict[str, dict[str, dict]]) -> list[str]:
    """One bullet: per turned condition, plain and rotation-search recall against the same pairs unturned."""
    rows = []
    for c, s in summaries.items():
        cond = CONDITIONS[c]
        other = summaries.get(cond.same_pairs or "")
        search = next((m for m in s if "rotation_search" in m), None)
        theirs = next((m for m in (other or {}) if "rotation_search" in m), None)
        if other is None or search is None or theirs is None or cond.knobs == CONDITIONS[cond.same_pairs].knobs:
            continue
        p, q, ps, qs = s["plain"], s[search], other["plain"], other[theirs]
        cost = q["seconds"] / p["seconds"] if p["seconds"] > 0 else math.nan
        spec = f"`{search}`" + (f" (`{parse_method(theirs)[1]['rotation_search']}` unturned)"
                                if theirs != search else "")
        rows.append(f"[{c}](#{c}) ({cond.model}, {p['pairs']} pairs, turned about {_turn_axis(cond)}): plain "
                    f"{_pct(p['rr'])} % turned against {_pct(ps['rr'])} % unturned; {spec} {_pct(q['rr'])} % "
                    f"{_interval_pct(q['ci'])} turned, {_pct(qs['rr'])} % {_interval_pct(qs['ci'])} unturned, at "
                    f"{cost:.1f}x plain's median seconds")
    if not rows:
        return []
    return ["", "- **Unknown heading** (the source turned by a uniform random angle about one axis; "
            "[`RotationSearch`](rotation.md) registers it under K rotations and keeps the best-supported estimate): "
            + "; ".join(rows) + "."]


def _turn_axis(cond: Condition) -> str:
    """The axis a turned condition rotates its source about, in words (``rotation_axis`` in the camera's or the
    LiDAR's frame)."""
    axis = cond.knobs.get("rotation_axis", "random")
    if axis == "vertical":
        return "the vertical"
    if axis in ("z", "up"):
        return "the vertical (LiDAR z)" if get_domain(cond.domain).sensor == "lidar" else "the optical axis (camera z)"
    return "random axes"


def _interval_pct(ci) -> str:
    return f"[{_pct(ci[0])}, {_pct(ci[1])}]"


def _train_command(condition: Condition) -> str:
    """The train_seeds.py commands that make a retrained condition's weights: the runs its recipe continues
    (``train_seeds.CONTINUES``) first."""
    chain = [condition.recipe]
    while chain[0] in CONTINUES and condition.training_seed != 0:  # seed 0 continues the shipped model
        chain.insert(0, CONTINUES[chain[0]])
    return " && ".join(f"python experiments/train_seeds.py{'' if r == INDOOR else f' --recipe {r}'} "
                       f"--seeds {condition.training_seed}" for r in chain)


def _by_index(records: list[dict]) -> dict[int, bool]:
    return {r["index"]: bool(r["success"]) for r in records}


def seeds_section(records: dict[str, dict[str, list[dict]]], states: dict[str, dict] | None = None) -> list[str]:
    """Training seeds and components: per family (:data:`SEED_FAMILIES`), the shipped models (seed 0) and the
    retrained seeds' stages, on the pairs of the family's shipped condition.

    Each row of a table compares TTA with plain on the pairs that row's condition finished. The across-seeds
    line and the components table use the pairs all their rows finished; there, outcomes are first averaged per
    pair over seeds (each pair is scored once per seed), so the paired interval still resamples pairs."""
    parts = [_seed_family(records, family, states) for family in SEED_FAMILIES]
    parts = [p for p in parts if p]
    if not parts:
        return []
    lines = ["## Training seeds and components", "",
             "Shipped recipes trained again with other training seeds (weight initialisation, augmentation and the "
             "trainers' draws change; the training data does not), every stage exported and tested on the same "
             "pairs as the shipped model's condition. Seed 0 is the shipped model. Stages: *primary* = encoder + "
             "head only (no auxiliary training), *joint* = after L_pri + L_aux, *meta* = after meta-auxiliary "
             "training.", ""]
    for part in parts:
        lines += part
    return lines


def _seed_family(records: dict[str, dict[str, list[dict]]], family: str,
                 states: dict[str, dict] | None = None) -> list[str]:
    spec = SEED_FAMILIES[family]
    retrained = [c for c in CONDITIONS.values() if c.family == family and c.name in records]
    if not retrained or not any(name in records for name in spec["shipped"].values()):
        return []
    # outcome[(seed, stage, method)] = {pair index: success}
    outcome: dict[tuple[int, str, str], dict[int, bool]] = {}
    conds: dict[tuple[int, str], str] = {}
    for stage, name in spec["shipped"].items():
        if name in records:
            conds[(0, stage)] = name
            outcome.update({(0, stage, m): _by_index(records[name][m]) for m in ("plain", "tta")
                            if m in records[name]})
    for c in retrained:
        conds[(c.training_seed, c.stage)] = c.name
        for m in c.methods:
            outcome[(c.training_seed, c.stage, m)] = _by_index(records[c.name][m])

    def on(keys: list[tuple[int, str, str]]) -> list[int]:
        return sorted(set.intersection(*(set(outcome[k]) for k in keys)))

    def vec(seed: int, stage: str, method: str, pairs: list[int]) -> np.ndarray:
        return np.array([outcome[(seed, stage, method)][i] for i in pairs], dtype=float)

    seeds = sorted({k[0] for k in outcome})
    examples = " ".join(sorted(c.name for c in retrained if c.training_seed == retrained[0].training_seed))
    lines = [f"### {spec.get('title', family.capitalize())}", "",
             f"{spec['what']}, retrained by {', then '.join(f'`{c}`' for c in spec['train'])} and tested on "
             f"`{next(iter(spec['shipped'].values()))}`'s pairs "
             f"(`python experiments/results.py run {examples} ...`).", "",
             "| training seed | stage | pairs | plain RR % [95 %] | TTA RR % | TTA − plain [paired 95 %] | "
             "gained / lost | condition |", "|---|---|---|---|---|---|---|---|"]
    for (seed, stage), name in sorted(conds.items(), key=lambda kv: (kv[0][0], STAGES.index(kv[0][1]))):
        has_tta = (seed, stage, "tta") in outcome
        pairs = on([(seed, stage, "plain")] + ([(seed, stage, "tta")] if has_tta else []))
        if not pairs:
            continue
        p = vec(seed, stage, "plain", pairs)
        lo, hi = bootstrap_interval(p)
        cells = ["—", "—", "—"]
        if has_tta:
            t = vec(seed, stage, "tta", pairs)
            cells = [_pct(t.mean()),
                     f"{100 * (t.mean() - p.mean()):+.1f} {_interval(bootstrap_interval(t, p, seed=1))}",
                     f"{int(((t == 1) & (p == 0)).sum())} / {int(((t == 0) & (p == 1)).sum())}"]
        shipped = seed == 0 and name in spec["shipped"].values()
        lines.append(f"| {seed}{' (shipped)' if shipped else ''} | {stage} | {len(pairs)} | "
                     f"{_pct(p.mean())} [{_pct(lo)}, {_pct(hi)}] | "
                     + " | ".join(cells) + f" | [{name}](#{name}) |")
    for c in (c for c in retrained if c.training_seed == 0):  # the shipped run again: does it reproduce?
        for same in (states or {}).get(c.name, {}).get("reproduces", []):
            lines += ["", f"- **Seed 0 trained again** (`{_train_command(c)}`, for its {c.stage} stage): its "
                      f"{same['stage']} export equals the shipped `{same['model']}` in {same['equal']} of "
                      f"{same['tensors']} tensors, bit for bit" + (", so that run is the shipped one" if
                                                                 same["equal"] == same["tensors"] else "") + "."]
    for stage in spec["shipped"]:  # across seeds, at each stage a shipped model is
        ran = [s for s in seeds if (s, stage, "plain") in outcome]
        paired = all((s, stage, "tta") in outcome for s in ran)
        common = on([(s, stage, m) for s in ran for m in (("plain", "tta") if paired else ("plain",))]) if ran else []
        if len(ran) < 2 or not common:
            continue
        plain = [vec(s, stage, "plain", common) for s in ran]
        pm = np.mean(plain, axis=0)  # per pair, averaged over the seeds
        spread = 100 * (max(p.mean() for p in plain) - min(p.mean() for p in plain))
        line = (f"- **Across {len(ran)} training seeds** ({', '.join(map(str, ran))}; the {stage}-trained models, "
                f"the {len(common)} pairs all of them finished): plain RR {100 * pm.mean():.1f} % on average (seeds "
                f"{', '.join(_pct(p.mean()) for p in plain)})")
        if paired:
            tta = [vec(s, stage, "tta", common) for s in ran]
            tm = np.mean(tta, axis=0)
            ci = bootstrap_interval(tm, pm, seed=1)
            diffs = ", ".join(f"{100 * (t.mean() - p.mean()):+.1f}" for t, p in zip(tta, plain))
            line += (f", TTA − plain per seed {diffs} points; averaged over the seeds "
                     f"{100 * (tm.mean() - pm.mean()):+.1f} {_interval(ci)} ({_verdict(ci)}). The spread of plain RR "
                     f"between seeds, {spread:.1f} points, is the training randomness that one seed's interval does not "
                     "cover.")
        else:
            line += (f"; the spread between seeds, {spread:.1f} points, is the training randomness that one seed's "
                     "interval does not cover.")
        lines += ["", line]
    rows = [("primary (no auxiliary training)", "primary", "plain"), ("joint, no TTA", "joint", "plain"),
            ("joint + TTA", "joint", "tta"), ("meta-auxiliary, no TTA", "meta", "plain"),
            ("meta-auxiliary + TTA", "meta", "tta")]
    full = [s for s in seeds if all((s, st, m) in outcome for _, st, m in rows)]
    common = on([(s, st, m) for s in full for _, st, m in rows]) if full else []
    if full and common:
        base = np.mean([vec(s, "primary", "plain", common) for s in full], axis=0)
        lines += ["", f"**Components** (the paper's ablation), averaged over training seed(s) "
                  f"{', '.join(map(str, full))} (those with every stage), per pair, then over the {len(common)} pairs "
                  "all of them finished:", "",
                  "| component | RR % | − primary [paired 95 %] | reading |", "|---|---|---|---|"]
        for label, stage, method in rows:
            v = np.mean([vec(s, stage, method, common) for s in full], axis=0)
            if stage == "primary":
                lines.append(f"| {label} | {_pct(v.mean())} | — | — |")
                continue
            ci = bootstrap_interval(v, base, seed=1)
            lines.append(f"| {label} | {_pct(v.mean())} | {100 * (v.mean() - base.mean()):+.1f} {_interval(ci)} | "
                         f"{_verdict(ci)} |")
    return lines + [""]


def tasks_section(records: dict[str, dict[str, list[dict]]]) -> list[str]:
    """The training-time task ablation (:data:`TASK_ROWS`): per task set, plain recall over the training seeds it has,
    its paired differences to no auxiliary training and to all three tasks (the same seeds, outcomes averaged per
    pair over them, as the seeds section does), and TTA against plain."""
    def runs(key: str) -> dict[int, dict[str, dict[int, bool]]]:
        return {s: {m: _by_index(records[n][m]) for m in ("plain", "tta") if m in records[n]}
                for s, n in TASK_ROWS[key][1].items() if n in records}

    done = {key: runs(key) for key in TASK_ROWS}
    if not any(done[k] for k in ("none", "rec", "rec-cc")):
        return []
    commands = [f"python experiments/train_seeds.py --recipe {r} --seeds {' '.join(map(str, TASK_SEEDS))}"
                for r in ABLATIONS]
    base = get_recipe(DGR_OUTDOOR_AUX)  # the schedule every ablation recipe keeps (train_seeds.ABLATIONS)
    mantissa, exponent = f"{base.joint.lr:.0e}".split("e")
    lines = ["## Training-time task ablation", "",
             f"`{base.name}`'s joint and meta-auxiliary stages ({base.joint.steps} × {base.joint.batch_size} joint "
             f"steps at lr {mantissa}e{int(exponent)}, {base.meta.steps} × {base.meta.batch_size} meta steps, "
             "FCGF's descriptor loss on) run again from `dgr-outdoor` with fewer auxiliary tasks, and once with none: "
             "the control keeps every `L_pri` step of the schedule, with `L_aux` at weight 0 and no inner steps. "
             "Seed 0 starts from the shipped `dgr-outdoor`, seeds 1 and 2 from that seed's retrained `dgr-outdoor` "
             "run (as the seeds section's DGR rows); a reduced task set starts its loss balancer afresh "
             "(c = 1: equal λ over the kept tasks), as the three tasks do in effect (`dgr-outdoor`'s primary stage "
             "trains the head alone, so its c is still the initial 1). Trained by "
             + ", ".join(f"`{c}`" for c in commands) + "; the meta stage is tested on `dgr-outdoor`'s 300 pairs "
             "(`python experiments/results.py run dgr-tasks-rec-seed0 ...`), TTA with the tasks it was trained with. "
             "Each row averages its seeds' outcomes per pair; its differences compare the same seeds and pairs.", "",
             "| auxiliary tasks in training | seeds | pairs | plain RR % (per seed) | − no aux. training "
             "[paired 95 %] | − all three tasks [paired 95 %] | TTA − plain [paired 95 %] |",
             "|---|---|---|---|---|---|---|"]
    for key, (label, _) in TASK_ROWS.items():
        mine = done[key]
        seeds = sorted(mine)
        if not seeds:
            lines.append(f"| {label} | — | — | not run yet | — | — | — |")
            continue
        others = [k for k in ("primary", "all") if k != key and all(s in done[k] for s in seeds)]
        keys = [(key, s, m) for s in seeds for m in mine[s]] + [(k, s, "plain") for k in others for s in seeds]
        pairs = sorted(set.intersection(*(set(done[k][s][m]) for k, s, m in keys)))
        if not pairs:
            continue

        def avg(k: str, m: str = "plain") -> np.ndarray:
            return np.mean([[done[k][s][m][i] for i in pairs] for s in seeds], axis=0).astype(float)

        plain = avg(key)
        cells = []
        for k in ("primary", "all"):
            if k == key:
                cells.append("—")
            elif k in others:
                ref = avg(k)
                ci = bootstrap_interval(plain, ref, seed=1)
                cells.append(f"{100 * (plain.mean() - ref.mean()):+.1f} {_interval(ci)} ({_verdict(ci)})")
            else:
                cells.append("seeds missing")
        if all("tta" in mine[s] for s in seeds) and key != "primary":
            t = avg(key, "tta")
            ci = bootstrap_interval(t, plain, seed=1)
            cells.append(f"{100 * (t.mean() - plain.mean()):+.1f} {_interval(ci)}")
        else:
            cells.append("—")
        per_seed = ", ".join(_pct(np.mean([mine[s]["plain"][i] for i in pairs])) for s in seeds)
        lines.append(f"| {label} | {', '.join(map(str, seeds))} | {len(pairs)} | {_pct(plain.mean())} ({per_seed}) | "
                     + " | ".join(cells) + " |")
    return lines + [""]


def overlap_section(records: dict[str, dict[str, list[dict]]]) -> list[str]:
    """Low-overlap training (family ``indoor-lo``): per condition, the retrained model's plain recall against the
    shipped model's on the same pairs (its ``versus``), and TTA against plain where it ran; where several training
    seeds tested the same pairs at the same stage, a row with their outcomes averaged per pair over the seeds (on the
    pairs all of them finished), as the seeds section does."""
    conds = [c for c in CONDITIONS.values() if c.family == "indoor-lo" and c.name in records
             and c.versus in records]
    if not conds:
        return []
    lines = ["## Low-overlap training", "",
             f"`{INDOOR}` trained further through the three stages with the overlap of its training pairs drawn from "
             "10-90 % instead of 30-90 % (" + ", ".join(f"{k}: {v}" for k, v in OVERLAPS.items()) + "; "
             "`python experiments/train_seeds.py --recipe " + " ".join(OVERLAPS) + " --seeds "
             + " ".join(str(x) for x in sorted({c.training_seed for c in conds})) + "`; every seed starts "
             "from the shipped weights), against the shipped model on the same pairs, plain inference; TTA against "
             "plain where it ran. The rules were declared with the conditions, before their runs.", "",
             "| pairs | stage | training seed | pairs tested | shipped plain RR % | retrained plain RR % | "
             "− shipped [paired 95 %] | gained / lost | TTA − plain [paired 95 %] | condition |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    groups: dict[tuple[str, str], list[Condition]] = {}
    for c in conds:
        groups.setdefault((c.versus, c.stage), []).append(c)
    for (versus, stage), group in groups.items():
        other = _by_index(records[versus]["plain"])
        for c in group:
            d = _versus_summary(c, records[c.name], records)
            if d is None:
                continue
            tta = "—"
            if "tta" in records[c.name]:
                t = _summary(records[c.name]["tta"], records[c.name]["plain"])
                tta = f"{100 * t['diff']:+.1f} {_interval(t['diff_ci'])}"
            lines.append(f"| [{versus}](#{versus}) | {stage} | {c.training_seed} | {d['pairs']} | "
                         f"{_pct(d['rr'] - d['diff'])} | {_pct(d['rr'])} | {100 * d['diff']:+.1f} "
                         f"{_interval(d['diff_ci'])} ({_better(d['diff_ci'])}) | {d['wins']} / {d['losses']} | {tta} | "
                         f"[{c.name}](#{c.name}) |")
        if len(group) > 1:
            outcome = {c.training_seed: _by_index(records[c.name]["plain"]) for c in group}
            pairs = sorted(set(other).intersection(*(set(o) for o in outcome.values())))
            if pairs:
                a = np.mean([[o[i] for i in pairs] for o in outcome.values()], axis=0).astype(float)
                b = np.array([other[i] for i in pairs], dtype=float)
                ci = bootstrap_interval(a, b, seed=1)
                lines.append(f"| [{versus}](#{versus}) | {stage} | {', '.join(map(str, sorted(outcome)))}, averaged "
                             f"per pair | {len(pairs)} | {_pct(b.mean())} | {_pct(a.mean())} | "
                             f"{100 * (a.mean() - b.mean()):+.1f} {_interval(ci)} ({_better(ci)}) | — | — | — |")
    return lines + [""]


def widths_section(records: dict[str, dict[str, list[dict]]]) -> list[str]:
    """The encoder's width (:data:`WIDTH_ROWS`): per width, its encoder's parameters, plain recall per training
    seed, and the paired difference to the recipe's widths of the same seeds (outcomes averaged per pair over the
    seeds both have, as the seeds section does)."""
    done = {key: {s: _by_index(records[n]["plain"]) for s, n in row.items() if n in records}
            for key, (_, row) in WIDTH_ROWS.items()}
    if not any(done[key] for key in WIDTH_SEEDS):
        return []
    from pcr_tta.training import build_wrapper

    def recipe_of(key: str):
        return get_recipe(INDOOR) if key == "recipe" else get_training_recipe(f"{INDOOR}-{key}")

    base = get_recipe(INDOOR)
    lines = ["## Encoder width", "",
             f"`{INDOOR}`'s primary stage ({base.primary.steps} × {base.primary.batch_size} steps, encoder + head, "
             "FCGF's descriptor loss on) trained again with other FCGF widths and nothing else changed, against the "
             "recipe's widths trained with the same seeds (the seeds section's indoor *primary* rows), on `indoor`'s "
             "pairs, plain inference. Trained by " + ", ".join(
                 f"`python experiments/train_seeds.py --recipe {r} --seeds "
                 f"{' '.join(map(str, WIDTH_SEEDS[r.removeprefix(INDOOR + '-')]))}`" for r in WIDTHS) + ". Widths: encoder at strides 1, 2, 4, 8 / decoder at the same strides.", "",
             "| FCGF widths | encoder / decoder | encoder parameters | seeds | pairs | plain RR % (per seed) | "
             "− the recipe's widths, same seeds [paired 95 %] | s/pair (median) |", "|---|---|---|---|---|---|---|---|"]
    for key, (label, row) in WIDTH_ROWS.items():
        mine = done[key]
        r = recipe_of(key)
        params = sum(p.numel() for p in build_wrapper(r).model.encoder.parameters())
        widths = f"{tuple(r.model.fcgf_channels)} / {tuple(r.model.fcgf_tr_channels)}"
        if not mine:
            lines.append(f"| {label} | {widths} | {params / 1e6:.2f} M | — | — | not run yet | — | — |")
            continue
        seeds = sorted(mine)
        pairs = sorted(set.intersection(*(set(mine[s]) for s in seeds)))
        plain = np.mean([[mine[s][i] for i in pairs] for s in seeds], axis=0).astype(float)
        cell = "—"
        if key != "recipe":
            ref_seeds = [s for s in seeds if s in done["recipe"]]
            common = sorted(set(pairs).intersection(*(set(done["recipe"][s]) for s in ref_seeds))) if ref_seeds else []
            if common:
                a = np.mean([[mine[s][i] for i in common] for s in ref_seeds], axis=0).astype(float)
                b = np.mean([[done["recipe"][s][i] for i in common] for s in ref_seeds], axis=0).astype(float)
                ci = bootstrap_interval(a, b, seed=1)
                reading = _better(ci)
                cell = f"{100 * (a.mean() - b.mean()):+.1f} {_interval(ci)} ({reading})"
            else:
                cell = "seeds missing"
        per_seed = ", ".join(_pct(np.mean([mine[s][i] for i in pairs])) for s in seeds)
        secs = statistics.median(x["seconds"] for s in seeds for x in records[row[s]]["plain"])
        lines.append(f"| {label} | {widths} | {params / 1e6:.2f} M | {', '.join(map(str, seeds))} | {len(pairs)} | "
                     f"{_pct(plain.mean())} ({per_seed}) | {cell} | {secs:.2f} |")
    return lines + ["", "Seconds per pair come from runs on a shared, noisy machine; the encoder's own time at "
                        "20 k points is measured side by side in docs/training.md.", ""]


def _common(state: dict) -> tuple[list[str], dict[str, list[dict]]]:
    """The methods' records restricted to the pairs every method finished (a run may stop between methods)."""
    methods = state["methods"]
    idx = set.intersection(*({r["index"] for r in state["records"][m]} for m in methods))
    return methods, {m: sorted((r for r in state["records"][m] if r["index"] in idx), key=lambda r: r["index"])
                     for m in methods}


def _plot_curves(name: str, thr, records: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8.5, 3.2))
    for m, rec in records.items():
        re = np.array([r["re"] if math.isfinite(r["re"]) else 180.0 for r in rec])
        te = np.array([r["te"] if math.isfinite(r["te"]) else 1e9 for r in rec])
        g_re = np.linspace(0, 3 * thr.rotation_deg, 301)
        g_te = np.linspace(0, 3 * thr.translation_m, 301)
        axes[0].plot(g_re, [((re < g) & (te < thr.translation_m)).mean() for g in g_re], label=m)
        axes[1].plot(100 * g_te, [((te < g) & (re < thr.rotation_deg)).mean() for g in g_te], label=m)
    axes[0].axvline(thr.rotation_deg, color="grey", ls=":", lw=1)
    axes[1].axvline(100 * thr.translation_m, color="grey", ls=":", lw=1)
    axes[0].set_xlabel(f"RE threshold (deg), TE < {100 * thr.translation_m:g} cm")
    axes[1].set_xlabel(f"TE threshold (cm), RE < {thr.rotation_deg:g} deg")
    axes[0].set_ylabel("registration recall")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    fig.suptitle(name, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _plot_bars(rows: list[tuple[str, dict[str, dict]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = ("plain", "tta", "fpfh-ransac")
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(rows)), 3.4))
    width = 0.27
    for k, m in enumerate(shown):
        xs, ys, err = [], [], []
        for i, (_, summ) in enumerate(rows):
            if m in summ:
                s = summ[m]
                xs.append(i + (k - 1) * width)
                ys.append(100 * s["rr"])
                err.append([100 * (s["rr"] - s["ci"][0]), 100 * (s["ci"][1] - s["rr"])])
        if xs:
            ax.bar(xs, ys, width, yerr=np.array(err).T, capsize=2, label=m)
    ax.set_xticks(range(len(rows)))
    ax.set_xticklabels([name for name, _ in rows], rotation=25, ha="right", fontsize=8)
    ax.set_ylabel("registration recall (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8, ncol=len(shown), loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _versus_summary(cond: Condition, recs: dict[str, list[dict]],
                    all_recs: dict[str, dict[str, list[dict]]]) -> dict[str, Any] | None:
    """:func:`_summary` of ``cond``'s plain records against ``cond.versus``'s on the pairs both finished (paired);
    None without a versus condition or common pairs."""
    if cond.versus is None or cond.versus not in all_recs:
        return None
    other = {r["index"]: r for r in all_recs[cond.versus]["plain"]}
    mine = [r for r in recs["plain"] if r["index"] in other]
    return _summary(mine, [other[r["index"]] for r in mine]) if mine else None


def _versus_line(cond: Condition, recs: dict[str, list[dict]], all_recs: dict[str, dict[str, list[dict]]]) -> str:
    """``cond``'s plain model against the plain model of ``cond.versus`` on the pairs both finished (paired)."""
    d = _versus_summary(cond, recs, all_recs)
    if d is None:
        return ""
    return (f"Plain `{cond.model}` against plain `{CONDITIONS[cond.versus].model}` ([{cond.versus}](#{cond.versus})) "
            f"on the same {d['pairs']} pairs: {_pct(d['rr'])} vs {_pct(d['rr'] - d['diff'])} %, "
            f"{100 * d['diff']:+.1f} {_interval(d['diff_ci'])} (paired), {d['wins']} gained / {d['losses']} lost.")


def _same_pairs_line(cond: Condition, recs: dict[str, list[dict]], all_recs: dict[str, dict[str, list[dict]]]) -> str:
    """Each method ``cond`` shares with ``cond.same_pairs`` (same model, same pairs by index), compared pair by pair;
    whether plain reproduced the other's records (same-knob conditions); a rotation search's reading."""
    other_name = cond.same_pairs
    if other_name is None or other_name not in all_recs:
        return ""
    other_cond, other = CONDITIONS[other_name], all_recs[other_name]
    parts = []
    for m in recs:
        # The same method, else for a variant the other condition lacks: its search (a rotation search of another
        # spec) or its base method (``fpfh-ransac`` for ``fpfh-ransac[normal_orientation=centroid]``).
        base = parse_method(m)[0]
        theirs_m = m if m in other else next((o for o in other if "rotation_search" in m and "rotation_search" in o),
                                             base if base in other else None)
        if theirs_m is None:
            continue
        theirs = {r["index"]: r for r in other[theirs_m]}
        mine = [r for r in recs[m] if r["index"] in theirs]
        if not mine:
            continue
        base = [theirs[r["index"]] for r in mine]
        d = _summary(mine, base)
        text = (f"`{m}` here against `{theirs_m}` on [{other_name}](#{other_name})'s pairs: {_pct(d['rr'])} vs "
                f"{_pct(d['rr'] - d['diff'])} %, {100 * d['diff']:+.1f} {_interval(d['diff_ci'])} (paired), "
                f"{d['wins']} gained / {d['losses']} lost")
        if m == "plain" and cond.knobs == other_cond.knobs:
            outcome = sum(a["success"] == b["success"] for a, b in zip(mine, base))
            bits = sum(a["re"] == b["re"] and a["te"] == b["te"] for a, b in zip(mine, base))
            dre = max(abs(a["re"] - b["re"]) for a, b in zip(mine, base))
            dte = max(abs(a["te"] - b["te"]) for a, b in zip(mine, base))
            text += (f"; the same outcome on {outcome} of {len(mine)} pairs, the same RE and TE to the last bit on "
                     f"{bits}, the others within {dre:.2g} deg and {1000 * dte:.2g} mm (float rounding of inference "
                     "changes made after those records; runs list their commits)")
        elif "rotation_search" in m and cond.knobs != other_cond.knobs:
            lo, hi = _summary(other[theirs_m], None)["ci"]
            where = "inside" if lo <= d["rr"] <= hi else ("below" if d["rr"] < lo else "above")
            text += (f"; the reading fixed before the run: the search recovers the rotation range if its recall here "
                     f"lies inside {other_name}'s 95 % interval [{_pct(lo)}, {_pct(hi)}]: it lies {where}")
        parts.append(text + ".")
    return " ".join(parts)


def _control_line(recs: dict[str, list[dict]]) -> str:
    """For a condition with the ``random`` control: TTA against it (paired), and how many pairs each moves."""
    if not all(m in recs for m in ("plain", "tta", "random")):
        return ""
    # ``recs`` come from _common: every method's records on the same pairs, in the same order.
    plain, tta, rnd = ([r["success"] for r in recs[m]] for m in ("plain", "tta", "random"))
    n = len(plain)
    d = _summary(recs["tta"], recs["random"])
    moved = {m: {i for i in range(n) if v[i] != plain[i]} for m, v in (("tta", tta), ("random", rnd))}
    return (f"TTA against `random` on the same {n} pairs: {100 * d['diff']:+.1f} {_interval(d['diff_ci'])} "
            f"(paired; {_reading(d)}), {d['wins']} pairs TTA registers and `random` does not, {d['losses']} the other "
            f"way. " + _moved_sentence("TTA", moved["tta"], "`random`", moved["random"], n))


def _moved_sentence(a: str, moved_a: set, b: str, moved_b: set, n: int) -> str:
    """How many of ``n`` pairs two perturbations each move away from plain's outcome, and how many both move,
    next to the overlap two independent choices of that many pairs would have on average."""
    return (f"Pairs whose outcome differs from plain: {a} {len(moved_a)}, {b} {len(moved_b)}, both "
            f"{len(moved_a & moved_b)} (independent choices would share {len(moved_a) * len(moved_b) / n:.1f} on "
            f"average).")


def _threads_line(cond: Condition, recs: dict[str, list[dict]], all_recs: dict[str, dict[str, list[dict]]]) -> str:
    """For a ``plain[threads=N]`` condition: the pairs rounding moves against those TTA moves on the same pairs
    (its own ``tta`` records, else those of another condition of the same model, pairs and seed)."""
    spec = next((m for m in recs if m.startswith("plain[threads=")), None)
    key = (cond.model, cond.domain, cond.knobs, cond.scale, cond.seed)
    candidates = ([(cond.name, recs)] if "tta" in recs else []) + [
        (n, all_recs[n]) for n, o in CONDITIONS.items()
        if n != cond.name and "tta" in all_recs.get(n, {}) and (o.model, o.domain, o.knobs, o.scale, o.seed) == key]
    if spec is None or not candidates:
        return ""
    other, other_recs = candidates[0]
    plain = {r["index"]: r["success"] for r in recs["plain"]}
    rounded = {r["index"]: r["success"] for r in recs[spec]}
    tta = {r["index"]: r["success"] for r in other_recs["tta"]}
    idx = sorted(set(plain) & set(rounded) & set(tta))
    moved_r = {i for i in idx if rounded[i] != plain[i]}
    moved_t = {i for i in idx if tta[i] != plain[i]}
    where = "" if other == cond.name else f" ([{other}](#{other}))"
    return (f"`{spec}` against TTA on the same {len(idx)} pairs{where}: "
            + _moved_sentence(f"`{spec}`", moved_r, "TTA", moved_t, len(idx)))


def _condition_section(name: str, cond: Condition, state: dict, methods: list[str], summ: dict[str, dict],
                       recs: dict[str, list[dict]], versus: str = "") -> list[str]:
    """One condition's section: its command, per-method table, per-pair table (real) or curves (synthetic)."""
    runs = state.get("runs", [])
    first, last = (runs[0], runs[-1]) if runs else ({}, {})
    sec = [f"## {name}", "", f"**{cond.title}.** {cond.question}", "",
           *([f"**Correction.** {cond.correction}", ""] if cond.correction else []),
           f"Model `{cond.model}` (sha256 `{state['sha256'][:12]}`, test-time settings {state['test_time']}); "
           f"pairs: " + (f"the real pairs of `../shared/data/pairs/{cond.domain.split(':', 1)[1]}`"
                         if cond.real else
                         f"`{cond.domain}`" + (f" shifted by {cond.knobs}" if cond.knobs else "")
                         + f", seed {cond.seed}") + (f"; clouds scaled by {cond.scale:g} for the model"
                                                    if cond.scale != 1 else "") + ".", "",
           f"`{last.get('command', '?')}` at commit `{last.get('commit', '?')}` on {last.get('date', '?')} "
           f"({last.get('machine', '?')}, torch {last.get('torch', '?')}, {last.get('threads', '?')} thread(s))"
           + (f"; first run `{first.get('command')}` at `{first.get('commit')}`" if len(runs) > 1 else "")
           + f"; {state.get('seconds', 0):.0f} s in all." + _carried_note(state), "",
           "| method | pairs | RR % | 95 % | − plain [paired 95 %] | gained / lost | RE med ° | TE med cm | "
           "s/pair | guard | errors |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in methods:
        s = summ[m]
        diff = (f"{100 * s['diff']:+.1f} {_interval(s['diff_ci'])}", f"{s['wins']} / {s['losses']}") \
            if "diff" in s else ("—", "—")
        sec.append(f"| {m} | {s['pairs']} | {_pct(s['rr'])} | [{_pct(s['ci'][0])}, {_pct(s['ci'][1])}] | "
                   f"{diff[0]} | {diff[1]} | {s['re']:.2f} | {100 * s['te']:.1f} | {s['seconds']:.2f} | "
                   f"{s['fallback'] if m.startswith(('tta', 'random')) else '—'} | {s['errors']} |")
    solvers = {m: Counter(r["solver"] for r in recs[m] if r.get("solver")) for m in methods}
    if any(solvers.values()):
        sec += ["", "Solver per pair (the model's `extras['solver']`): " + "; ".join(
            f"{m}: " + ", ".join(f"`{k}` {v}" for k, v in sorted(c.items())) for m, c in solvers.items() if c) + "."]
    if versus:
        sec += ["", versus]
    if cond.real:
        sec += ["", "| pair | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
        for i, rec in enumerate(recs[methods[0]]):
            cells = [f"{'ok' if recs[m][i]['success'] else 'fail'} {recs[m][i]['re']:.2f}° "
                     f"{100 * recs[m][i]['te']:.1f} cm" for m in methods]
            sec.append(f"| {rec['pair'].split('/')[-1]} | " + " | ".join(cells) + " |")
    elif cond.training_seed is None:  # retrained models are compared in the seeds section's table instead
        FIGURES.mkdir(parents=True, exist_ok=True)
        _plot_curves(f"{name}: {cond.title}", PRESETS[cond.thresholds], recs, FIGURES / f"{name}.png")
        sec += ["", f"![recall against threshold, {name}](results/{name}.png)"]
    if not cond.real and len(recs[methods[0]]) < state["pairs_requested"]:
        sec += ["", f"Partial: {len(recs[methods[0]])} of {state['pairs_requested']} requested pairs done; "
                    f"`python experiments/results.py run {name} --pairs {state['pairs_requested']}` resumes."]
    return sec + [""]


def _carried_note(state: dict) -> str:
    carried = state.get("carried")
    if not carried:
        return ""
    run = carried.get("run", {})
    return (f" The {' / '.join(carried['methods'])} records (which do not depend on the model) were kept from the run "
            f"`{run.get('command', '?')}` at `{run.get('commit', '?')}` on {run.get('date', '?')} "
            f"({carried['seconds']:.0f} s), so their seconds are from that run's load.")


def _seed_limit(states: dict[str, dict]) -> str:
    done = {f: sorted({c.training_seed for n, c in CONDITIONS.items() if c.family == f and n in states})
            for f in SEED_FAMILIES}
    if not any(done.values()):
        return ("every row depends on **one training run per model** (training seed 0; a second and third seed "
                "were not trained here, each costs hours of CPU), so the intervals cover the test pairs, not training "
                "randomness.")
    said = [f"{SEED_FAMILIES[f]['recipes']} " + (f"trained again with seed(s) {', '.join(map(str, s))}" if s else "not")
            for f, s in done.items()]
    return ("every headline row depends on **one training run per model** (training seed 0), so its interval covers "
            "the test pairs, not training randomness; " + ", ".join(said)
            + " (see [training seeds and components](#training-seeds-and-components)).")


def render() -> str:
    states = {}
    for name in CONDITIONS:
        path = RECORDS / f"{name}.json"
        if path.exists():
            states[name] = json.loads(path.read_text())
    out = ["# Results", "",
           "Generated by `python experiments/results.py render` from the per-pair records in "
           "[`docs/results/records/`](results/records/), which `python experiments/results.py run` writes; do not "
           "edit by hand. Each section gives the command, commit, date, machine and seconds of its run. "
           "RR: registration recall with the test domain's thresholds (indoor RE < 15° and TE < 30 cm, outdoor "
           "RE < 5° and TE < 60 cm); [lo, hi]: 95 % percentile bootstrap interval over pairs (10 000 resamples); "
           "\"− plain\": the paired difference to the plain model on the same pairs, with its paired interval, and "
           "the pairs it gains / loses; RE / TE: medians over successful pairs; s/pair: median wall seconds per pair "
           "(one torch thread, two processes side by side on a 2-core machine: noisy, compare within a table); "
           "guard: pairs where the TTA acceptance rule kept the unadapted weights. Synthetic test pairs use seed "
           f"{TEST_SEED} (confirmation runs: seed {CONFIRM_SEED}); training used seed 0 and validation seed 1, so the "
           "scenes differ.", "",
           "The shipped models are `pointdsc-indoor` (FCGF + PointDSC, joint + 40 meta-auxiliary steps, TTA: 5 SGD "
           "steps at α = 2.5e-5 on the three auxiliary tasks, `norm=\"batch\"`), `pointdsc-outdoor` (primary "
           "training only; no auxiliary heads, so no TTA rows) and `pointdsc-outdoor-aux` (`pointdsc-outdoor` after "
           "joint and meta-auxiliary training, TTA as indoor); see [training.md](training.md) and "
           "[pretrained.md](pretrained.md). The investigation that fixed the norm policy and the earlier, toy-model "
           "results are in [results-earlier.md](results-earlier.md).", "",
           "Limits, stated once: " + _seed_limit(states) + " The task and parameter-group ablations of the indoor "
           "tables are *test-time* ablations of the model trained with all three tasks, not retrainings"
           + ("; the [training-time task ablation](#training-time-task-ablation) retrains DGR's joint and meta "
              "stages with fewer tasks" if any(n.startswith("dgr-tasks-") for n in states) else "")
           + ". Cross-domain conditions rescale the clouds to the "
           "model's scale (see the script's docstring). Seconds are comparable within a table only.", ""]
    # Headline.
    head = ["## Headline", "",
            "| condition | model | pairs | plain RR % [95 %] | TTA RR % | TTA − plain [paired 95 %] | reading | "
            "FPFH+RANSAC RR % | s/pair plain / TTA |", "|---|---|---|---|---|---|---|---|---|"]
    bars: list[tuple[str, dict[str, dict]]] = []
    sections: list[str] = []
    missing = []
    all_summ: dict[str, dict[str, dict]] = {}
    all_recs: dict[str, dict[str, list[dict]]] = {}
    for name, cond in CONDITIONS.items():
        if name not in states:
            missing.append(cond)
            continue
        state = states[name]
        methods, recs = _common(state)
        if not recs[methods[0]]:
            missing.append(cond)
            continue
        base = recs["plain"] if "plain" in recs else None
        summ = {m: _summary(recs[m], None if m == "plain" else base) for m in methods}
        all_summ[name], all_recs[name] = summ, recs
        p = summ["plain"]
        if cond.training_seed is not None:  # in the seeds section, not the headline
            sections += _condition_section(name, cond, state, methods, summ, recs, _versus_line(cond, recs, all_recs))
            continue
        bars.append((name, summ))
        t = summ.get("tta")
        r = summ.get("fpfh-ransac")
        tta_rr = _pct(t["rr"]) if t else "—"
        tta_diff = f"{100 * t['diff']:+.1f} {_interval(t['diff_ci'])}" if t else "—"
        tta_s = f"{t['seconds']:.2f}" if t else "—"
        head.append(f"| [{name}](#{name}) | {cond.model} | {p['pairs']} | {_pct(p['rr'])} [{_pct(p['ci'][0])}, "
                    f"{_pct(p['ci'][1])}] | {tta_rr} | {tta_diff} | {_reading(t) if t else _no_tta(cond)} | "
                    f"{_pct(r['rr']) if r else '—'} | {p['seconds']:.2f} / {tta_s} |")
        versus = " ".join(filter(None, [_versus_line(cond, recs, all_recs), _control_line(recs),
                                        _threads_line(cond, recs, all_recs), _same_pairs_line(cond, recs, all_recs)]))
        sections += _condition_section(name, cond, state, methods, summ, recs, versus)
    short = [f"{n} ({all_summ[n][CONDITIONS[n].methods[0]]['pairs']})" for n in all_summ
             if not CONDITIONS[n].real and all_summ[n][CONDITIONS[n].methods[0]]["pairs"] < 300]
    if short:
        head += ["", "Conditions with fewer than the 300 pairs the protocol asks for (the CPU time of the run that "
                 "made this page; `run NAME --pairs 300` resumes them): " + ", ".join(short) + "."]
    out += head + [""] + findings(all_summ, all_recs)
    if bars:
        FIGURES.mkdir(parents=True, exist_ok=True)
        _plot_bars([b for b in bars if not CONDITIONS[b[0]].real], FIGURES / "recall.png")
        out += ["![registration recall per condition, 95 % intervals](results/recall.png)", ""]
    out += seeds_section(all_recs, states)
    out += tasks_section(all_recs)
    out += widths_section(all_recs)
    out += overlap_section(all_recs)
    out += sections
    for name, mcond in MULTIWAY.items():
        path = RECORDS / f"{name}.json"
        state = json.loads(path.read_text()) if path.exists() else None
        if state and state["trajectories"]:
            out += render_multiway(mcond, state)
        else:
            missing.append(mcond)
    if missing:
        out += ["## Not run yet", "", "These conditions are defined in `experiments/results.py` but have no records "
                "on this page's run:", ""]
        for c in missing:
            train = f"`{_train_command(c)}`, then " if getattr(c, "training_seed", None) is not None else ""
            out.append(f"- `{c.name}` ({c.title}): {train}`python experiments/results.py run {c.name}`")
        out.append("")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list", help="the conditions")
    r = sub.add_parser("run", help="run conditions (all by default), resuming from their records")
    r.add_argument("conditions", nargs="*", default=None)
    r.add_argument("--pairs", type=int, default=300, help="test pairs per synthetic condition")
    r.add_argument("--trajectories", type=int, default=10, help="trajectories per multiway condition")
    r.add_argument("--threads", type=int, default=1)
    r.add_argument("--fresh", action="store_true", help="discard existing records of these conditions "
                   "(the model-independent FPFH + RANSAC / FGR records of the same pairs are kept)")
    r.add_argument("--no-progress", action="store_true")
    r.add_argument("--no-render", action="store_true")
    sub.add_parser("render", help="write docs/results.md from the records")
    args = ap.parse_args(argv)
    if args.cmd == "list":
        for c in [*CONDITIONS.values(), *MULTIWAY.values()]:
            print(f"{c.name:20s} {c.model:17s} {c.domain:24s} x{c.scale:<6.3g} {', '.join(c.methods)}")
        return 0
    if args.cmd == "run":
        commit()  # read now: every condition of this process runs this commit's code
        torch.set_num_threads(args.threads)
        names = args.conditions or [*CONDITIONS, *MULTIWAY]
        unknown = sorted(set(names) - set(CONDITIONS) - set(MULTIWAY))
        if unknown:
            raise SystemExit(f"unknown condition(s) {unknown}; known: {', '.join([*CONDITIONS, *MULTIWAY])}")
        for n in names:
            if n in MULTIWAY:
                run_multiway(MULTIWAY[n], args.trajectories, fresh=args.fresh, progress=not args.no_progress)
            else:
                run_condition(CONDITIONS[n], args.pairs, fresh=args.fresh, progress=not args.no_progress)
        if args.no_render:
            return 0
    PAGE.write_text(render())
    print(f"wrote {PAGE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
