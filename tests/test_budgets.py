"""Per-defense training budgets (trajrobust.budgets) and the budget study's rule (docs/BUDGETS.md)."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from trajrobust import budgetstudy as study
from trajrobust.budgetrender import render
from trajrobust.budgets import CHOSEN_BUDGETS, Budget, budget_for
from trajrobust.runkey import run_key
from trajrobust.runner import RunConfig, Runner


def _runner(**kw) -> Runner:
    return Runner(RunConfig(preset="smoke", progress=False, **kw))


def _with_budget(runner: Runner, defense: str, budget: dict) -> Runner:
    runner.preset = replace(runner.preset, defense_budgets={"synthetic": {defense: budget}})
    return runner


def test_budget_sets_only_training_fields():
    with pytest.raises(ValueError, match="train.FIELD=VALUE"):
        Budget(("eval_attack.iterations=1",))
    with pytest.raises(ValueError, match=r"defense_budgets\['synthetic'\]\['ssat'\]"):
        budget_for({"synthetic": {"ssat": {"set": "train.adv_epochs=2"}}}, "synthetic", "ssat")
    assert budget_for({}, "synthetic", "ssat") == Budget()


def test_a_budget_keys_only_its_own_defense():
    plain = _runner()
    keys = {d: run_key(plain.spec(d, "ade"), "model") for d in ("original", "standard-at", "ssat", "ssat-benign")}
    budgeted = _with_budget(_runner(), "standard-at",
                            {"set": ["train.finetune_lr_scale=4", "train_attack.iterations=3"],
                             "options": {"benign_weight": 1.0}})
    spec = budgeted.spec("standard-at", "ade")
    assert spec.preset["train"]["finetune_lr_scale"] == 4.0 and spec.train_budget["iterations"] == 3
    assert spec.defense_config["benign_weight"] == 1.0  # the option is in the spec, so in the card
    assert run_key(spec, "model") != keys["standard-at"]
    for d in ("original", "ssat", "ssat-benign"):  # SSAT's AAE stage and the others keep their keys
        assert run_key(budgeted.spec(d, "ade"), "model") == keys[d]
    assert budgeted.preset_for("standard-at").train.finetune_lr == pytest.approx(4 * budgeted.preset.train.final_lr)
    assert "defense_budgets" not in budgeted.preset.to_json()  # the table is in no key


def test_the_users_set_and_option_win_over_the_budget():
    r = _with_budget(_runner(overrides=["train.finetune_lr_scale=2"], defense="standard-at",
                             defense_options={"benign_weight": 0.5}), "standard-at",
                     {"set": ["train.finetune_lr_scale=4"], "options": {"benign_weight": 1.0}})
    spec = r.spec("standard-at", "ade")
    assert spec.preset["train"]["finetune_lr_scale"] == 2.0 and spec.defense_config["benign_weight"] == 0.5


def _rows(values: dict[str, list[tuple[float, float]]]) -> list[dict]:
    """values: candidate -> per-seed (val_ade, val_robust); 'original' is Original."""
    out = []
    for name, per_seed in values.items():
        for seed, (ade, robust) in enumerate(per_seed):
            out.append({"defense": "original" if name == "original" else "standard-at",
                        "candidate": "-" if name == "original" else name, "seed": seed, "val_ade": ade,
                        "val_robust": robust, "budget": {"set": [] if name == "original" else [name], "options": {}}})
    return out


def _write(folder, rows, guard=()) -> None:
    """The records as the study names them (rows/<defense>__<candidate>__s<seed>.json, guard/...)."""
    (folder / "rows").mkdir(exist_ok=True)
    (folder / "guard").mkdir(exist_ok=True)
    for row in rows:
        (folder / "rows" / study.row_name(row["defense"], row["candidate"], row["seed"])).write_text(json.dumps(row))
    for row in guard:
        name = study.guard_name(row["defense"], row["candidate"], row["train_attack"], row["seed"])
        (folder / "guard" / name).write_text(json.dumps(row))


def test_rule_takes_the_lowest_robust_error_within_the_bound():
    rows = _rows({"original": [(1.0, 10.0), (1.0, 10.0)], "preset": [(1.0, 9.0), (1.02, 9.0)],
                  "rate x4": [(1.1, 8.0), (1.1, 8.0)], "rate x16": [(1.2, 5.0), (1.2, 5.0)]})
    pick = study.choose(study.summarise(rows, [0, 1]), "standard-at")
    assert pick["candidate"] == "rate x4" and pick["admissible"]  # rate x16 is better but over 1.15x


def test_rule_prefers_the_cheaper_within_one_percent_and_flags_none_admissible():
    rows = _rows({"original": [(1.0, 10.0)], "preset": [(1.0, 8.05)], "rate x16": [(1.0, 8.0)]})
    assert study.choose(study.summarise(rows, [0]), "standard-at")["candidate"] == "preset"
    rows = _rows({"original": [(1.0, 10.0)], "preset": [(1.3, 8.0)], "rate x16": [(1.2, 9.0)]})
    pick = study.choose(study.summarise(rows, [0]), "standard-at")
    assert pick["candidate"] == "rate x16" and not pick["admissible"]


def _guard_row(candidate: str, attack: str, seed: int, passed: bool) -> dict:
    return {"defense": "standard-at", "candidate": candidate, "train_attack": attack, "seed": seed, "passed": passed,
            "budget": {"set": [candidate], "options": {}}}


def test_a_candidate_that_fails_the_training_guard_is_not_chosen_and_the_rule_chooses_again(tmp_path):
    """A budget whose model diverges under another train attack (worse than constant velocity on
    validation) cannot be the matrix's: the next candidate by the same rule is taken."""
    rows = _rows({"original": [(1.0, 10.0), (1.0, 10.0)], "preset": [(1.0, 9.0), (1.0, 9.0)],
                  "rate x4": [(1.1, 8.0), (1.1, 8.0)], "rate x16": [(1.12, 8.5), (1.12, 8.5)]})
    summary = study.summarise(rows, [0, 1])
    guard = [_guard_row("rate x4", "longitudinal", 0, False), _guard_row("rate x4", "lateral", 1, True),
             _guard_row("rate x16", "longitudinal", 0, True)]
    failed = study.guard_failures(guard, "standard-at")
    assert failed == {"rate x4": "longitudinal, seed 0"}
    assert study.choose(summary, "standard-at")["candidate"] == "rate x4"
    assert study.choose(summary, "standard-at", failed=failed)["candidate"] == "rate x16"
    everything = {"preset": "x", "rate x4": "x", "rate x16": "x"}
    pick = study.choose(summary, "standard-at", failed=everything)  # all failed: flagged, never silently chosen
    assert not pick["admissible"]
    _write(tmp_path, rows, guard)
    md, _, js = render(tmp_path, [0, 1], ["standard-at"], dataset="synthetic", preset="smoke", command="x")
    assert json.loads(js.read_text())["candidates"] == {"standard-at": "rate x16"}
    text = md.read_text()
    assert "failed the training guard (longitudinal, seed 0)" in text and "standard-at / rate x4: failed" in text
    every = [_guard_row(c, "longitudinal", 0, False) for c in ("preset", "rate x16")]
    _write(tmp_path, [], every)  # now every candidate has failed: flagged in both files, never silently chosen
    md, _, js = render(tmp_path, [0, 1], ["standard-at"], dataset="synthetic", preset="smoke", command="x")
    assert "every candidate failed the training guard" in json.loads(js.read_text())["flagged"]["standard-at"]
    chosen_line = next(line for line in md.read_text().splitlines() if "**chosen**" in line)
    assert "flagged: every candidate failed the training guard" in chosen_line and "failed the training guard (" in chosen_line
    assert "No candidate within the bound" not in md.read_text()
    _write(tmp_path, [], [_guard_row("rate x16", "lateral", 0, True) | {"checked": False}])  # smoke: no check
    assert "The guard checked nothing here" in render(tmp_path, [0, 1], ["standard-at"], dataset="synthetic",
                                                      preset="smoke", command="x")[0].read_text()


def test_a_candidate_missing_a_seed_is_not_chosen_and_original_must_be_complete():
    rows = _rows({"original": [(1.0, 10.0), (1.0, 10.0)], "preset": [(1.0, 9.0), (1.0, 9.0)],
                  "rate x4": [(1.0, 1.0)]})
    assert study.choose(study.summarise(rows, [0, 1]), "standard-at")["candidate"] == "preset"
    with pytest.raises(ValueError, match="Original is not measured on every seed"):
        study.summarise(rows, [0, 1, 2])


def test_render_writes_table_picture_and_choice(tmp_path):
    _write(tmp_path, _rows({"original": [(1.0, 10.0)], "preset": [(1.0, 9.0)], "rate x4": [(1.1, 7.0)]}))
    md, png, js = render(tmp_path, [0], ["standard-at"], dataset="synthetic", preset="smoke", command="x")
    assert "**chosen**" in md.read_text() and png.stat().st_size > 10_000
    assert json.loads(js.read_text())["candidates"] == {"standard-at": "rate x4"}
    (tmp_path / "rows" / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="bad.json: not JSON"):
        render(tmp_path, [0], ["standard-at"], dataset="synthetic", preset="smoke", command="x")


def test_a_hand_edited_or_foreign_record_is_an_error_naming_its_file_never_skipped(tmp_path):
    """A record that is not what its file says (another seed, another candidate's budget, another
    study's preset, a missing or mistyped field) would be silently mis-summarised: each is refused."""
    scale = 0.25  # smoke's train.finetune_lr_scale
    rows = _rows({"original": [(1.0, 10.0), (1.0, 10.0)]})
    for seed in (0, 1):
        for cand in study.grid("standard-at")[:2]:
            rows.append({"defense": "standard-at", "candidate": cand.name, "seed": seed, "val_ade": 1.0,
                         "val_robust": 9.0, "budget": cand.budget(scale).to_json(), "preset": "smoke"})
    good = dict(dataset="synthetic", preset="smoke", command="x", scale=scale)
    _write(tmp_path, rows)
    render(tmp_path, [0, 1], ["standard-at"], **good)  # as written: fine
    path = tmp_path / "rows" / study.row_name("standard-at", "rate x4", 1)
    ok = json.loads(path.read_text())
    for edit, says in [({"seed": 0}, "whose file is standard-at__ratex4__s0.json"),
                       ({"budget": {"set": [], "options": {}}}, "is not candidate 'rate x4''s"),
                       ({"preset": "quick"}, "preset 'quick'"), ({"val_robust": "9"}, "'val_robust' is '9'"),
                       ({"candidate": "rate x5"}, "whose file is"), ({"val_ade": None}, "'val_ade' is None")]:
        path.write_text(json.dumps({**ok, **edit}))
        with pytest.raises(ValueError, match=f"{path.name}: .*{says[:20]}".replace("(", r"\(").replace("'", ".")):
            render(tmp_path, [0, 1], ["standard-at"], **good)
    path.write_text(json.dumps({k: v for k, v in ok.items() if k != "val_ade"}))
    with pytest.raises(ValueError, match="no field 'val_ade'"):
        render(tmp_path, [0, 1], ["standard-at"], **good)
    path.write_text(json.dumps(ok))
    guard = _guard_row("rate x4", "lateral", 0, True) | {"budget": study.grid("standard-at")[1].budget(scale).to_json()}
    _write(tmp_path, [], [guard | {"passed": "false"}])
    with pytest.raises(ValueError, match="'passed' is 'false', not bool"):
        render(tmp_path, [0, 1], ["standard-at"], **good)


def test_second_phase_takes_the_attack_budgets_that_beat_the_same_rate_on_standard_at():
    rows = _rows({"original": [(1.0, 10.0)], "rate x16": [(1.1, 8.0)], "rate x16, 2 restarts": [(1.1, 7.96)],
                  "rate x16, 10 iterations": [(1.1, 7.0)]})
    summary = study.summarise(rows, [0])
    extra = study.attack_budgets_that_matter(summary)
    assert [c.name for c in extra] == ["rate x16, 10 iterations"]  # 2 restarts is within 1 %
    assert "rate x16, 10 iterations" in [c.name for c in study.grid("ssat", extra)]
    assert "rate x16, 10 iterations" not in [c.name for c in study.grid("ssat")]
    assert study.attack_budgets_that_matter(study.summarise(rows[:2], [0])) == ()  # not all measured yet


def test_the_ssat_familys_choice_does_not_depend_on_which_defenses_are_rendered(tmp_path):
    rows = _rows({"original": [(1.0, 10.0)], "rate x16": [(1.1, 8.0)], "rate x16, 2 restarts": [(1.1, 8.0)],
                  "rate x16, 10 iterations": [(1.1, 7.0)]})
    for name, robust in (("preset", 9.0), ("rate x16, 10 iterations", 6.0)):
        rows.append({"defense": "ssat", "candidate": name, "seed": 0, "val_ade": 1.0, "val_robust": robust,
                     "budget": {"set": [name], "options": {}}})
    _write(tmp_path, rows)
    picks = [json.loads(render(tmp_path, [0], defenses, dataset="synthetic", preset="smoke", command="x")[-1]
                        .read_text())["candidates"]["ssat"] for defenses in (["standard-at", "ssat"], ["ssat"])]
    assert picks == ["rate x16, 10 iterations"] * 2


@pytest.mark.slow
def test_study_script_runs_resumes_and_renders(tmp_path):
    import subprocess
    import sys

    out, cache = tmp_path / "study", tmp_path / "cache"
    cmd = [sys.executable, "scripts/budget_study.py", "--preset", "smoke", "--out", str(out), "--defenses",
           "heuristic-aug", "--seeds", "0", "--val-subset", "4", "--cache-dir", str(cache), "--jobs", "1", "--quiet"]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    rows = sorted(p.name for p in (out / "rows").glob("*.json"))
    assert len(rows) == 1 + len(study.AUGMENTATION_GRID) and (out / "study.png").exists()
    first = {p.name: p.stat().st_mtime_ns for p in (out / "rows").glob("*.json")}
    (out / "rows" / rows[-1]).unlink()  # an interrupted study: only the missing row is measured again
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    again = {p.name: p.stat().st_mtime_ns for p in (out / "rows").glob("*.json")}
    assert set(again) == set(first) and all(again[n] == first[n] for n in first if n != rows[-1])
    assert "heuristic-aug" in json.loads((out / "chosen.json").read_text())["candidates"]


def test_the_presets_record_the_budgets_their_committed_study_chose():
    from pathlib import Path

    from trajrobust.presets import PRESETS

    root = Path(__file__).resolve().parents[1] / "docs" / "budgets"
    for preset, per_dataset in CHOSEN_BUDGETS.items():
        assert PRESETS[preset].defense_budgets == per_dataset
        for dataset, budgets in per_dataset.items():
            chosen = json.loads((root / dataset / "chosen.json").read_text())["defense_budgets"][dataset]
            assert budgets == chosen, f"{preset}/{dataset}: the preset's budgets are not docs/budgets/{dataset}/chosen.json's"
            for defense, budget in budgets.items():
                Budget.parse(budget, f"{preset}/{dataset}/{defense}")


def test_the_card_states_the_budget_its_spec_was_trained_at():
    from dataclasses import asdict

    from trajrobust.report.cards import training_budget

    budgeted = _with_budget(_runner(), "standard-at", {"set": ["train.finetune_lr_scale=4", "train_attack.iterations=3"],
                                                        "options": {"benign_weight": 1.0}})
    got = training_budget(asdict(budgeted.spec("standard-at", "ade")), "standard-at")  # as a run logs it
    assert got["train"]["finetune_lr_scale"] == 4 and got["train_attack"]["iterations"] == 3
    assert got["options"]["benign_weight"] == 1.0
    plain = training_budget(asdict(_runner().spec("original", "none")), "original")
    assert plain["train_attack"] is None and plain["train"]["finetune_lr_scale"] != 4
    assert training_budget({"preset": {}}, "original") is None  # a run that did not log its schedule


def test_every_committed_card_states_the_budget_its_preset_chose():
    """Each committed card of a defense with a chosen budget carries it (the fields it sets, its options)."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "results"
    checked = 0
    for card_path in sorted(root.glob("*/leaderboard/*/*/*.json")):
        if card_path.name.endswith(".verified.json"):
            continue
        entry = json.loads(card_path.read_text())
        chosen = CHOSEN_BUDGETS.get(entry["preset"], {}).get(entry["dataset"], {}).get(entry["defense"])
        budget = entry["card"]["training"].get("budget")
        assert budget is not None, f"{card_path}: the card states no training budget"
        if chosen is None:
            continue
        for item in chosen["set"]:
            name, _, value = item.partition("=")
            section, field = name.split(".", 1)
            assert float(budget[section][field]) == float(value), f"{card_path}: {item} not on the card"
        for k, v in chosen["options"].items():
            assert budget["options"][k] == v, f"{card_path}: option {k}={v} not on the card"
        checked += 1
    assert checked >= 6  # the ApolloScape study's six defenses at least


def test_the_study_script_refuses_bad_input_in_one_line_before_any_work(tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "budget_study.py"
    spec = importlib.util.spec_from_file_location("budget_study_script", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    (tmp_path / "file").write_text("")
    base = ["--preset", "smoke", "--jobs", "1"]
    for args, says in [(["--seeds", "0,,1"], "--seeds: a comma-separated list"), (["--seeds", "0,0"], "names a seed twice"),
                       (["--defenses", "ssatt"], "not 'ssatt'"), (["--out", str(tmp_path / "file")], "is not a folder"),
                       (["--render", "--out", str(tmp_path / "none")], "run the study first")]:
        argv = base + (args if "--out" in args else args + ["--out", str(tmp_path / "study")])
        assert script.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert says in err and "\n" not in err and err.startswith("budget_study: error:"), err
    assert not (tmp_path / "study").exists()  # nothing was started
