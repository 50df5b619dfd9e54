"""Draw the lane invasion rule on one invaded and one kept scenario (docs/PLANNING.md's picture).

    python scripts/planning_figure.py --preset quick --defense original --attack longitudinal \\
        --horizon 1 --out docs/img/lane_invasion.png

Attacks the preset's trained model (from the cache, trained if missing) on its seeded test subset
and picks, among the scenarios the rule measures at ``--horizon``, the **invaded** one whose lateral
displacement is the smallest above the threshold (a borderline case) and the **kept** one whose
attacked point moved farthest along the lane (a large move that is not an invasion).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import trajrobust  # noqa: F401  (first: it holds the CPU kernels to AVX2 before numpy and torch load)
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from trajrobust.evaluate import evaluate_attack  # noqa: E402
from trajrobust.planning import horizon_label  # noqa: E402
from trajrobust.predictor import DefendedPredictor  # noqa: E402
from trajrobust.runner import RunConfig, Runner  # noqa: E402


def _nearest_segment(lanes, p: np.ndarray, direction: np.ndarray) -> int:
    start = lanes.ctrs_m - lanes.vecs_m / 2
    rel = p - start
    t = np.clip((rel * lanes.vecs_m).sum(-1) / np.maximum((lanes.vecs_m ** 2).sum(-1), 1e-12), 0, 1)
    d = np.linalg.norm(rel - t[:, None] * lanes.vecs_m, axis=1)
    d[(lanes.vecs_m @ direction) <= 0] = np.inf
    return int(np.argmin(d))


def _panel(ax, scen, arrays: dict, row: int, t: int, rule, title: str) -> None:
    lanes = scen.lanes
    for c, v in zip(lanes.ctrs_m, lanes.vecs_m):
        a, b = c - v / 2, c + v / 2
        ax.plot([a[0], b[0]], [a[1], b[1]], color="0.75", lw=1.0, zorder=1)
    ben, adv = arrays["pred_benign"][row], arrays["pred_adv"][row]
    hist, adv_hist = arrays["hist"][row], arrays["adv_hist"][row]
    prev = hist[-1] if t == 0 else ben[t - 1]
    k = _nearest_segment(lanes, ben[t], ben[t] - prev)
    u = lanes.vecs_m[k] / np.linalg.norm(lanes.vecs_m[k])
    n = np.array([u[1], -u[0]])
    # the band the attacked point must stay in: +-invasion_m across the benign point's lane
    for side in (-1, 1):
        edge = ben[t] + side * rule.invasion_m * n
        ax.plot(*np.stack([edge - 5 * u, edge + 5 * u]).T, color="tab:green", lw=1.0, ls="--", zorder=2)
    ax.plot(*hist.T, color="tab:blue", lw=1.5, label="benign history", zorder=3)
    ax.plot(*adv_hist.T, color="tab:red", lw=1.5, label="adversarial history", zorder=3)
    ax.plot(*np.vstack([hist[-1], ben]).T, color="tab:blue", ls=":", lw=1.5, label="benign prediction", zorder=3)
    ax.plot(*np.vstack([adv_hist[-1], adv]).T, color="tab:red", ls=":", lw=1.5, label="attacked prediction", zorder=3)
    ax.scatter(*ben[t], color="tab:blue", s=30, zorder=4)
    ax.scatter(*adv[t], color="tab:red", s=30, zorder=4)
    lateral, along = float((adv[t] - ben[t]) @ n), float((adv[t] - ben[t]) @ u)
    ax.set_title(f"{title}\n{scen.scenario_id}: across the lane {lateral:+.2f} m, along it {along:+.2f} m", fontsize=9)
    centre = (ben[t] + adv[t]) / 2
    half = max(8.0, 0.6 * float(np.linalg.norm(adv[t] - ben[t])) + 4.0)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--defense", default="original")
    ap.add_argument("--train-attack", default="ade")
    ap.add_argument("--attack", default="longitudinal")
    ap.add_argument("--horizon", type=float, default=1.0, help="seconds (one of the rule's horizons)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache-dir", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=Path("docs/img/lane_invasion.png"))
    args = ap.parse_args()
    cfg = RunConfig(preset=args.preset, defense=args.defense, train_attack=args.train_attack, seed=args.seed,
                    progress=False, **({"cache_dir": args.cache_dir} if args.cache_dir else {}))
    runner = Runner(cfg)
    rule, test = runner.preset.planning, runner.split("test")
    if args.horizon not in rule.horizons_s:
        raise SystemExit(f"--horizon {args.horizon}: the rule measures {', '.join(map(str, rule.horizons_s))} s")
    pred = DefendedPredictor(runner.model(args.defense, args.train_attack), runner.defense(args.defense))
    out = evaluate_attack(pred, test, args.attack, runner.preset.eval_attack, seed=args.seed,
                          batch_size=runner.preset.eval_batch_size, num_scales=runner.preset.model.num_scales,
                          device=runner.device, planning=rule, progress=False)
    rec, arrays = out.records.reset_index(drop=True), out.arrays
    col = f"lane_invasion_{horizon_label(args.horizon)}"
    t = int(round(args.horizon / test.dt_s)) - 1
    move = arrays["pred_adv"][:, t] - arrays["pred_benign"][:, t]
    rows = {sid: i for i, sid in enumerate(arrays["scenario_id"])}
    by_id = {s.scenario_id: s for s in test.scenarios}
    measured = rec[np.isfinite(rec[col].to_numpy(dtype=float))]
    if measured[col].eq(1).sum() == 0 or measured[col].eq(0).sum() == 0:
        raise SystemExit(f"no invaded and kept pair at {args.horizon} s under {args.attack}; try another --attack")
    dist = {sid: float(np.linalg.norm(move[rows[sid]])) for sid in measured["scenario_id"]}
    invaded = min(measured.loc[measured[col] == 1, "scenario_id"], key=lambda s: (dist[s], s))
    kept = max(measured.loc[measured[col] == 0, "scenario_id"], key=lambda s: (dist[s], s))
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2))
    _panel(axes[0], by_id[invaded], arrays, rows[invaded], t, rule, f"invaded at {args.horizon:g} s")
    _panel(axes[1], by_id[kept], arrays, rows[kept], t, rule, f"kept at {args.horizon:g} s")
    axes[0].legend(loc="lower left", fontsize=8)
    rate = float(measured[col].mean())
    fig.suptitle(f"Lane invasion rule ({args.defense}, {args.attack} attack, {args.preset}, seed {args.seed}):\n"
                 f"invaded when the attacked point leaves the dashed band (±{rule.invasion_m:g} m across the benign "
                 f"point's lane); rate {100 * rate:.0f}% of {len(measured)} measured", fontsize=9)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"{args.out}: invaded {invaded}, kept {kept}")


if __name__ == "__main__":
    main()
