"""scripts/tune_predictor.py's tables: a configuration is chosen by its mean over seeds, never by one
lucky seed."""

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "tune_predictor.py"


def _script():
    spec = importlib.util.spec_from_file_location("tune_predictor", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(name, seed, ade, overrides=()):
    return {"name": name, "model": "lanegcn", "seed": seed, "overrides": list(overrides), "val_ade": ade,
            "val_fde": 2 * ade, "val_min_ade": ade / 2, "val_cv_ade": 3.0, "ade_over_cv": ade / 3.0, "n_val": 10,
            "seconds": 1.0}


def test_the_lowest_mean_over_seeds_is_marked_not_the_lowest_seed():
    t = _script()
    rows = [_row("base", 0, 2.0), _row("base", 1, 2.6), _row("base", 2, 2.6),  # best single seed, worse mean
            _row("steady", 0, 2.3, ["model.top1_weight=1.0"]), _row("steady", 1, 2.3, ["model.top1_weight=1.0"]),
            _row("steady", 2, 2.3, ["model.top1_weight=1.0"]),
            _row("lucky", 0, 1.0)]  # one seed only: not compared with three-seed means
    text = t.render_seeds(rows, "t")
    line = {ln.split(" |")[0].lstrip("| "): ln for ln in text.splitlines() if ln.startswith("| ") and "---" not in ln}
    assert "**(lowest)**" in line["steady **(lowest)**"]
    assert "2.000 / 2.600 / 2.600" in line["base"] and "2.400 ± 0.346" in line["base"] and "0.800" in line["base"]
    assert "`model.top1_weight=1.0`" in line["steady **(lowest)**"] and "nan" in line["lucky"]
    assert sum("(lowest)" in ln for ln in text.splitlines()) == 1
