"""Choose a fine-tuning field on the validation split (never on test).

For each value of a training field (default ``train.finetune_lr_scale``: start rate = the rate the
benign schedule ended at x scale) and defense option set, fine-tune the preset's trained
``original`` model with the defense and measure on the **validation** split: benign ADE (whole
split) and the attacked metric of every test attack (the preset's evaluation budget on its seeded
validation subset), beside ``original``.

    python scripts/finetune_sweep.py --preset quick --defense standard-at --train-attack ade \\
        --values 1,5,25 [--option benign_weight=0.5] [--test-attacks ade]
    python scripts/finetune_sweep.py --defense ssat-benign --train-attack none --test-attacks none \\
        --field train.aae_benign_epochs --values 5,10 --seed 1

The benign ``original`` model does not depend on the fine-tuning fields, so every value reuses it
(trained once, from the cache); each fine-tuned model is cached under its own key.
"""

from __future__ import annotations

import argparse
import json
import time

from trajrobust.evaluate import evaluate_attack, evaluate_benign
from trajrobust.predictor import DefendedPredictor
from trajrobust.runkey import run_key
from trajrobust.runner import RunConfig, Runner, parse_test_attacks


def _measure(runner: Runner, defense: str, train_attack: str, attacks: list[str]) -> dict[str, float]:
    model = runner.model(defense, train_attack)
    pred = DefendedPredictor(model, runner.defense(defense))
    val = runner.split("val")
    ev = dict(batch_size=runner.preset.eval_batch_size, num_scales=runner.preset.model.num_scales,
              device=runner.device, progress=False)
    out = {"val_ade": float(evaluate_benign(pred, val, **ev)["ade"].mean())}
    for a in attacks:
        rec = evaluate_attack(pred, val, a, runner.preset.eval_attack, seed=runner.cfg.seed, **ev).records
        out[f"{a}_attacked"] = float(rec["attack_metric_adv"].mean())
        out[f"{a}_benign_subset"] = float(rec["attack_metric_benign"].mean())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--defense", default="standard-at")
    ap.add_argument("--train-attack", default="ade")
    ap.add_argument("--field", default="train.finetune_lr_scale", help="a train.* field the benign model ignores")
    ap.add_argument("--values", "--scales", dest="values", default="1,5,25")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--test-attacks", default=None, help="default: the train attack")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--json", default=None, help="also write the rows here")
    args = ap.parse_args()
    options = {k: json.loads(v) for k, v in (o.split("=", 1) for o in args.option)}
    attacks = [] if (args.test_attacks or args.train_attack) == "none" else \
        parse_test_attacks(args.test_attacks or args.train_attack)
    base_cfg = RunConfig(preset=args.preset, seed=args.seed, progress=False, **({"cache_dir": args.cache_dir} if args.cache_dir else {}))
    base = Runner(base_cfg)
    original = base.model("original", "none")
    rows = [{"defense": "original", "seed": args.seed, **_measure(base, "original", "none", attacks)}]
    print(json.dumps(rows[-1]), flush=True)
    for value in [json.loads(v) for v in args.values.split(",")]:
        cfg = RunConfig(**{**base_cfg.__dict__, "defense": args.defense, "defense_options": options,
                           "overrides": [f"{args.field}={value}"]})
        runner = Runner(cfg)
        runner._sets = base._sets  # same data
        # the benign model's weights do not depend on the fine-tuning fields: reuse it under this key
        runner._models[run_key(runner.spec("original", "none", {}), "model")] = original
        t0 = time.time()
        row = {"defense": args.defense, "options": options, "seed": args.seed, args.field: value,
               "start_lr": runner.preset.train.finetune_lr, **_measure(runner, args.defense, args.train_attack, attacks),
               "seconds": time.time() - t0}
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
