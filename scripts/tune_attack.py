"""Choose the projected optimiser's settings on the validation split, per dataset.

Trains (or loads) the preset's ``original`` model and attacks the validation subset with the
default setting's optimiser (projected, joined feasibility, the preset's ``over_limits`` rule) for
every combination of ``--smooth`` (smoothing length in seconds: ``smooth_frames = smooth_s / dt``,
so a setting follows the dataset's time step) and ``--step`` (first step in metres), and prints
the attacked metric per objective, Zhang's optimiser beside them as the paper setting's reference.

    python scripts/tune_attack.py --dataset apolloscape --root ../shared/data/apolloscape --preset quick
"""

from __future__ import annotations

import argparse
from dataclasses import replace

from trajrobust.attacks.strength import strength_row
from trajrobust.predictor import DefendedPredictor
from trajrobust.settings import setting_budget

from threat_sweep import add_run_args, runner_of  # noqa: E402 (a sibling script: scripts/ is on sys.path)

ATTACKS = ("ade", "lateral", "longitudinal")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_run_args(ap)
    ap.add_argument("--smooth", default="0,0.025,0.0625,0.125,0.25,0.5", help="smoothing lengths, seconds")
    ap.add_argument("--step", default="0.25,0.5,1.0", help="first step sizes, metres")
    args = ap.parse_args(argv)
    runner = runner_of(args)
    model = runner.model("original", "none")
    predictor = DefendedPredictor(model, runner.defense("original"))
    val = runner.split("val")
    ev = dict(seed=args.seed, batch_size=runner.preset.eval_batch_size, num_scales=runner.preset.model.num_scales,
              device=runner.device)
    base = runner.preset.eval_attack
    print(f"{args.dataset} {args.preset} val, dt {val.dt_s} s, limits: {val.limits.source}; "
          f"over_limits={base.over_limits}, {base.iterations} x {base.restarts}")
    print("| optimiser | smooth (s) | smooth (frames) | step (m) | " + " | ".join(ATTACKS) + " | n |")
    print("|---|---|---|---|" + "---|" * (len(ATTACKS) + 1))
    paper = setting_budget(base, "paper")
    rows = [strength_row(predictor, val, a, paper, **ev) for a in ATTACKS]
    print("| zhang (paper setting) | — | — | — | " + " | ".join(f"{r['metric_benign']:+.2f} -> {r['metric_adv']:+.2f}"
                                                            for r in rows) + f" | {rows[0]['scenarios']} |")
    for s in [float(x) for x in args.smooth.split(",")]:
        for step in [float(x) for x in args.step.split(",")]:
            b = replace(base, smooth_frames=s / val.dt_s, step_m=step)
            rows = [strength_row(predictor, val, a, b, **ev) for a in ATTACKS]
            print(f"| projected | {s:g} | {s / val.dt_s:g} | {step:g} | " + " | ".join(
                f"{r['metric_benign']:+.2f} -> {r['metric_adv']:+.2f}" for r in rows) + f" | {rows[0]['scenarios']} |",
                flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
