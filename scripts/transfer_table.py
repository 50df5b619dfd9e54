"""Cross-predictor transfer: attacks found on one predictor's original model replayed on another's.

    python scripts/transfer_table.py --preset quick --seed 0 --out results/quick/table_transfer.md

For each ordered pair of ``--models`` and each of the paper's attacks: the white-box attack on the
source model (its evaluation attack, seeded subset), its perturbed histories replayed on the target
model (``trajrobust.replay``, the same code as ``bench run --replay``), and the target's own
white-box attack, all in the attack's own metric on the same scenarios. Models come from the cache
(trained if missing). The same numbers, one pair at a time, from the command line:

    bench run --model lanegcn --test-attack all --export /tmp/lg
    bench run --model trajectron --test-attack all --replay /tmp/lg
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from trajrobust.evaluate import evaluate_attack, summarise_attack
from trajrobust.io import atomic_write_text
from trajrobust.predictor import DefendedPredictor
from trajrobust.registry import ATTACKS
from trajrobust.replay import replay_attack
from trajrobust.runner import PAPER_ATTACKS, RunConfig, Runner
from trajrobust.store.schema import TABLE_METRIC
from trajrobust.report.data import predictor_label


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--models", default="lanegcn,trajectron")
    ap.add_argument("--cache-dir", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=Path("results/quick/table_transfer.md"))
    args = ap.parse_args()
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    t0 = time.time()
    runners, preds, found = {}, {}, {}
    for m in models:
        r = Runner(RunConfig(preset=args.preset, model=m, seed=args.seed, progress=False,
                             **({"cache_dir": args.cache_dir} if args.cache_dir else {})))
        runners[m] = r
        preds[m] = DefendedPredictor(r.model("original", "none"), r.defense("original"))
        ev = dict(batch_size=r.preset.eval_batch_size, num_scales=r.preset.model.num_scales, device=r.device,
                  progress=False)
        for a in PAPER_ATTACKS:
            out = evaluate_attack(preds[m], r.split("test"), a, r.preset.eval_attack, seed=args.seed,
                                  planning=r.preset.planning, **ev)
            found[m, a] = (out.arrays, summarise_attack(out.records, a, out.seconds))
    rows = []
    for src in models:
        for dst in models:
            if src == dst:
                continue
            r = runners[dst]
            cells = [predictor_label(src), predictor_label(dst)]
            for a in PAPER_ATTACKS:
                metric = TABLE_METRIC[a]
                arrays, own_src = found[src, a]
                rep = replay_attack(preds[dst], r.split("test"), arrays, ATTACKS.get(a)(),
                                    batch_size=r.preset.eval_batch_size, num_scales=r.preset.model.num_scales,
                                    device=r.device, planning=r.preset.planning, source=f"{src}/{a}")
                got = summarise_attack(rep.records, a, rep.seconds)
                own_dst = found[dst, a][1]
                cells.append(f"{got[metric + '_benign']:.2f} → {got[metric + '_adv']:.2f} "
                             f"(white-box {own_dst[metric + '_adv']:.2f}; on {predictor_label(src)} "
                             f"{own_src[metric + '_adv']:.2f})")
            rows.append(cells)
    head = ["Perturbations found on", "Replayed on"] + [f"{a} attack: {TABLE_METRIC[a]} (m)" for a in PAPER_ATTACKS]
    lines = ["# Transfer: attacks found on one predictor, replayed on another", "",
             f"Preset {args.preset}, seed {args.seed}, each predictor's original model; the evaluation attack's seeded "
             "subset of the test split. Each cell: the target's benign → replayed value of the attack's own metric, "
             "beside the target's own white-box attack and the source's (both on the same scenarios). Made by "
             f"`python scripts/transfer_table.py --preset {args.preset} --seed {args.seed}` "
             f"in {time.time() - t0:.0f} s.", "",
             "| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    atomic_write_text(args.out, "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
