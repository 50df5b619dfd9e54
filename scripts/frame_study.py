#!/usr/bin/env python3
"""Where does the predictor's fragility come from? The part that goes through the frame of reference.

LaneGCN (``bench/model/lanegcn.py``) normalises every input into the target's frame: origin =
last observed position, rotation to the heading of the displacement over the last 5 frames
(``frame_from_history``), computed differentiably from the (perturbed) history. This script
attacks the ``original`` model of a preset (trained into the cache by the runner when missing) on
the runner's evaluation subset (``attack_subset``) with the preset's evaluation budget and
``run_attack``, for each objective (ade, lateral, longitudinal), under these variants:

- ``default``: the frame from the perturbed history (the deployed model);
- ``held``: the frame (origin and rotation) from the benign history, detached: the attack still
  perturbs every input, but cannot move the frame;
- ``held-origin`` / ``held-rotation``: one of the two held, the other from the perturbed history;
- ``1f-noretrain``: the 5-frame model evaluated with LaneGCN's own rule (heading of the last
  single displacement, ``ctrs[19] - ctrs[18]`` in uber-research/LaneGCN ``data.py``), no
  retraining: a model evaluated under a normalisation it was not trained with;
- ``1f``: a model trained with the 1-frame rule (same preset, seed, data and initial weights;
  trained under ``--set model.frame_frames=2`` (part of the model key; formerly its own cache folder, since the rule was not part of
  the run key) and evaluated with it; ``1f-held``: that model with its frame held.

Per variant and objective: the attack's own metric benign and attacked (mean over the subset),
the mean effective deviation (mean per-frame |delta|), and the gain per metre of deviation
(attacked - benign metric) / effective deviation (ratio of the means). The benign accuracy
(top-mode ADE/FDE, min-ADE over the whole test split) of each frame rule is printed too.

    OMP_NUM_THREADS=1 python scripts/frame_study.py --preset quick --scenarios 80 --seed 0
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import trajrobust  # noqa: F401  (first: it holds the CPU kernels to AVX2 before numpy and torch load)
import numpy as np
import torch

VARIANTS = ("default", "held", "held-origin", "held-rotation", "1f-noretrain", "1f", "1f-held")
ATTACKS = ("ade", "lateral", "longitudinal")
#: the variant whose gain (attacked - benign) each variant's is divided by: the same model with its
#: frame moving (the default model for the 5-frame variants and for the 1-frame model)
REFERENCE = {"1f-held": "1f"}
ONE_FRAME = 2  # frames spanned by LaneGCN's heading: the last single displacement


class FramePredictor:
    """``predictor(batch, hist)`` of a LaneGCN model with the frame rule and the held parts chosen.

    ``frames``: frames of the heading rule (None: the model's own); ``hold_origin`` /
    ``hold_rotation``: take that part of the frame from the benign ``batch.hist`` (detached)
    instead of the perturbed ``hist``."""

    def __init__(self, model, defense, frames: int | None = None, hold_origin: bool = False,
                 hold_rotation: bool = False):
        self.model, self.defense = model, defense
        self.frames = model.frame_frames if frames is None else int(frames)
        self.hold_origin, self.hold_rotation = hold_origin, hold_rotation

    def __call__(self, batch, hist=None):
        from trajrobust.model.lanegcn import frame_from_history

        hist = self.defense.preprocess(batch.hist if hist is None else hist)
        o_p, u_p = frame_from_history(hist, batch.heading, self.frames)
        if self.hold_origin or self.hold_rotation:
            with torch.no_grad():
                o_b, u_b = frame_from_history(self.defense.preprocess(batch.hist), batch.heading, self.frames)
            frame = (o_b.detach() if self.hold_origin else o_p, u_b.detach() if self.hold_rotation else u_p)
        else:
            frame = (o_p, u_p)
        feat, fr = self.model.features(batch, hist, frame=frame)
        return self.model.decode(feat, fr)

    def eval(self):
        self.model.eval()
        return self

    def train(self, mode: bool = True):
        self.model.train(mode)
        return self

    @property
    def training(self) -> bool:
        return self.model.training


def make_runner(args, cache: Path, overrides: list[str] | None = None):
    from trajrobust.runner import RunConfig, Runner

    cfg = RunConfig(dataset="synthetic", defense="original", test_attacks=[], preset=args.preset,
                    seed=args.seed, cache_dir=cache, progress=False, threads=1, overrides=list(overrides or []))
    return Runner(cfg)


def one_frame_runner(args, cache: Path):
    """A runner whose models use the 1-frame rule (``model.frame_frames`` is part of the model key)."""
    return make_runner(args, cache, [f"model.frame_frames={ONE_FRAME}"])


def trained_model(runner, frames: int):
    """The runner's trained ``original`` model (trained if missing); its frame rule is ``frames``."""
    model = runner.model("original", "none")
    assert model.frame_frames == frames, (model.frame_frames, frames)
    return model


def benign_accuracy(predictor, runner) -> dict[str, float]:
    from trajrobust.evaluate import evaluate_benign

    p = runner.preset
    rec = evaluate_benign(predictor, runner.split("test"), batch_size=p.eval_batch_size,
                          num_scales=p.model.num_scales, device=runner.device, progress=False)
    return {k: float(rec[k].mean()) for k in ("ade", "fde", "min_ade")}


def attack_row(predictor, runner, attack: str, budget, seed: int, replays: dict | None = None) -> dict[str, float]:
    """One attack on the evaluation subset, as ``trajrobust.evaluate.evaluate_attack`` runs it
    (same subset, batches, ``run_attack`` and ``measure_perturbation``); ``replays``: other
    predictors (name -> predictor) whose attacked metric on the same perturbations is reported too,
    ``replay_<name>`` (e.g. this attack's perturbations with the frame held)."""
    from trajrobust.api import ScenarioSet
    from trajrobust.attacks.pgd import run_attack
    from trajrobust.evaluate import attack_subset, measure_perturbation, truth_of
    from trajrobust.registry import ATTACKS
    from trajrobust.train import batches

    p, test = runner.preset, runner.split("test")
    att = ATTACKS.get(attack)()
    usable = np.array([i for i, s in enumerate(test.scenarios) if s.has_future])
    idx = usable[attack_subset([test.scenarios[i].scenario_id for i in usable], budget, seed)]
    sub = ScenarioSet(**{**test.__dict__, "scenarios": [test.scenarios[i] for i in idx]})
    replays = replays or {}
    ben, adv, dev, succ, rep = [], [], [], [], {k: [] for k in replays}
    t0 = time.time()
    for _, b in batches(sub, p.eval_batch_size, p.model.num_scales, device=runner.device):
        truth = truth_of(b)
        res = run_attack(predictor, b, att, budget, test.limits, seed=seed, truth=truth)
        _, _, measured = measure_perturbation(predictor, b, att, res.adv_hist, truth, 0.5, p.planning)
        ben += [m["attack_metric_benign"] for m in measured]
        adv += [m["attack_metric_adv"] for m in measured]
        dev += [m["effective_deviation_m"] for m in measured]
        succ += [m["success"] for m in measured]
        with torch.no_grad():
            for k, q in replays.items():
                q.eval()
                rep[k] += att.metric(q(b, res.adv_hist).top().double(), truth).tolist()
    ben_m, adv_m, dev_m = float(np.mean(ben)), float(np.mean(adv)), float(np.mean(dev))
    out = {"scenarios": len(ben), "benign": ben_m, "attacked": adv_m, "deviation_m": dev_m,
           "gain_per_m": (adv_m - ben_m) / dev_m if dev_m > 0 else float("nan"),
           "success": float(np.mean(succ)), "seconds": time.time() - t0}
    out.update({f"replay_{k}": float(np.mean(v)) for k, v in rep.items()})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--scenarios", type=int, default=80, help="attack subset size (the preset's: 80 at quick)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated subset of {', '.join(VARIANTS)}")
    ap.add_argument("--attacks", default=",".join(ATTACKS))
    ap.add_argument("--cache-dir", default=os.environ.get("TRAJROBUST_CACHE", ".trajrobust_cache"))
    ap.add_argument("--json", help="also write the rows here")
    ap.add_argument("--train-only", action="store_true", help="train (or load) the models the variants need, then stop")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    variants = [v for v in args.variants.split(",") if v]
    attacks = [a for a in args.attacks.split(",") if a]
    bad = sorted(set(variants) - set(VARIANTS))
    if bad:
        ap.error(f"unknown variants {bad}; valid: {', '.join(VARIANTS)}")
    cache = Path(args.cache_dir)

    runner = make_runner(args, cache)
    defense = runner.defense("original")
    budget = replace(runner.preset.eval_attack, subset=args.scenarios)
    need5 = any(not v.startswith("1f") or v == "1f-noretrain" for v in variants)
    need1 = any(v in ("1f", "1f-held") for v in variants)
    m5 = trained_model(runner, 5) if need5 else None
    if need1:
        runner1 = one_frame_runner(args, cache)
        m1 = trained_model(runner1, ONE_FRAME)
    if args.train_only:
        return 0

    def predictor(v):
        if v == "default":
            return FramePredictor(m5, defense), runner
        if v == "held":
            return FramePredictor(m5, defense, hold_origin=True, hold_rotation=True), runner
        if v == "held-origin":
            return FramePredictor(m5, defense, hold_origin=True), runner
        if v == "held-rotation":
            return FramePredictor(m5, defense, hold_rotation=True), runner
        if v == "1f-noretrain":
            return FramePredictor(m5, defense, frames=ONE_FRAME), runner
        if v == "1f":
            return FramePredictor(m1, defense), runner1
        if v == "1f-held":
            return FramePredictor(m1, defense, hold_origin=True, hold_rotation=True), runner1
        raise ValueError(v)

    rows, benign = [], {}
    for v in variants:
        pred, r = predictor(v)
        rule = "1f" if v.startswith("1f") else "5f"
        model_name = "1f-trained" if v in ("1f", "1f-held") else "5f-trained"
        bkey = f"{model_name} / {rule} rule"
        if bkey not in benign:
            benign[bkey] = benign_accuracy(pred, r)
        replays = {}
        if v in ("default", "1f"):  # the same perturbations, with the frame held (no new attack)
            model = pred.model
            replays = {"held": FramePredictor(model, defense, hold_origin=True, hold_rotation=True),
                       "held-origin": FramePredictor(model, defense, hold_origin=True),
                       "held-rotation": FramePredictor(model, defense, hold_rotation=True)}
        for a in attacks:
            row = {"variant": v, "attack": a, **attack_row(pred, r, a, budget, args.seed, replays)}
            rows.append(row)
            print(f"[frame_study] {v:14s} {a:12s} benign {row['benign']:+.3f} attacked {row['attacked']:+.3f} "
                  f"dev {row['deviation_m']:.3f} m gain/m {row['gain_per_m']:.2f} ({row['seconds']:.0f} s)",
                  file=sys.stderr, flush=True)

    print(f"Preset `{args.preset}`, seed {args.seed}, `original` LaneGCN, {rows[0]['scenarios'] if rows else 0} "
          f"attacked test scenarios, budget {budget.iterations} iterations x {budget.restarts} restarts, "
          f"eps {budget.eps_m} m. Metrics: the attack's own (ADE; lateral, + = right; longitudinal, "
          f"+ = ahead), mean over the subset, m; gain per m = (attacked - benign) / effective deviation; "
          f"reference gain: `default`'s, `1f`'s for `1f-held`.\n")
    print("| variant | attack | benign metric | attacked metric | eff. deviation (m) | gain per m | "
          "gain / reference gain | success |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    ref_rows = {(r["variant"], r["attack"]): r for r in rows}
    for r in rows:
        b = ref_rows.get((REFERENCE.get(r["variant"], "default"), r["attack"]))
        rel = f"{(r['attacked'] - r['benign']) / (b['attacked'] - b['benign']):.2f}" if b else "-"
        print(f"| {r['variant']} | {r['attack']} | {r['benign']:+.3f} | {r['attacked']:+.3f} | "
              f"{r['deviation_m']:.3f} | {r['gain_per_m']:.2f} | {rel} | {r['success']:.2f} |")
    print("\nThe same perturbations (each model's own attack above), replayed with the frame held: the part of "
          "the attack's gain that goes through the frame = 1 - (replayed gain / gain).\n")
    print("| model | attack | gain (attacked - benign) | gain, frame held | gain, origin held | gain, rotation held | "
          "share through the frame |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for r in rows:
        if "replay_held" not in r:
            continue
        g = r["attacked"] - r["benign"]
        gh, go, gr = (r[f"replay_{k}"] - r["benign"] for k in ("held", "held-origin", "held-rotation"))
        print(f"| {r['variant']} | {r['attack']} | {g:+.3f} | {gh:+.3f} | {go:+.3f} | {gr:+.3f} | {1 - gh / g:.2f} |")
    print("\nBenign accuracy, whole test split (top-mode ADE / FDE, min-ADE over the modes, m):\n")
    print("| model / frame rule at test | ADE | FDE | min-ADE |")
    print("|---|---:|---:|---:|")
    for k, m in benign.items():
        print(f"| {k} | {m['ade']:.3f} | {m['fde']:.3f} | {m['min_ade']:.3f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "benign": benign}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
