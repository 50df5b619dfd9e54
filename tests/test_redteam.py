"""The red team's six doctored entries, each built as they built it: a copy of a results folder's run
export edited consistently (records, logged means and manifest hashes recomputed) and its cards
rebuilt by our own code. Each must fail ``bench verify`` or be refused before it, naming what is
wrong:

1. a second run of a shipped cell with halved attacked errors (the report took the latest);
2. seeds without weights, their attacked errors halved (only seed 0 was re-evaluated);
3. numbers verify never looked at: the paper setting's records halved, planning rates set to 0;
4. a declared threat model that was not run (2 m, 100 iterations, 10 restarts, tau 0.1);
5. a merge that rewrites the folder (a seed stored as 0.0; a seed added to another entry);
6. CI that looks away (a card named with a non-ASCII letter in a folder CI does not rebuild, a
   change to weights or datasets/ alone, a deletion shown as a rename).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _bench_subprocess import bench_in

from trajrobust.store import schema as S

pytestmark = pytest.mark.slow  # each attack re-verifies a whole folder from its weights: minutes (CI runs it)

ROOT = Path(__file__).resolve().parents[1]
CARDS = Path("leaderboard") / "synthetic" / "smoke"
AT = CARDS / "standard-at.json"


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A smoke results folder of Original and Standard AT over seeds 0 and 1, every seed's weights shipped."""
    tmp = tmp_path_factory.mktemp("redteam")
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp}/mlflow.db", "TRAJROBUST_CACHE": str(tmp / "cache")}

    bench = bench_in(env, tmp)

    bench("matrix", "--preset", "smoke", "--seeds", "0,1", "--defenses", "original,standard-at",
          "--executor", "sequential", "--quiet")
    bench("tables", "--out", str(tmp / "res"), "--preset", "smoke", "--export-runs", "--allow-dirty",
          "--bootstrap", "50", "--no-track")
    return tmp, bench


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _doctor(src: Path, dest: Path, runs=None, records=None, configs=None) -> Path:
    """A copy of the results folder ``src`` whose export ``runs(frame)``, ``records(frame)`` and
    ``configs(dict)`` edit in place, every hash in its manifest recomputed (an export that opens)."""
    shutil.copytree(src, dest)
    ex = dest / "runs"
    manifest = json.loads((ex / "manifest.json").read_text())
    if records is not None:
        for f in sorted(ex.glob("records-*.parquet")):
            records(pd.read_parquet(f)).to_parquet(f, index=False)
    if runs is not None:
        df = runs(pd.read_parquet(ex / "runs.parquet"), manifest)
        df.to_parquet(ex / "runs.parquet", index=False)
        manifest["runs"] = len(df)
    if configs is not None:
        docs = json.loads((ex / "configs.json").read_text())
        configs(docs)
        (ex / "configs.json").write_text(json.dumps(docs, indent=1, sort_keys=True))
    manifest["files"] = {name: _sha(ex / name) for name in manifest["files"]}
    (ex / "manifest.json").write_text(json.dumps(manifest))
    return dest


def _means_from_records(runs: pd.DataFrame, ex: Path, ids: set[str]) -> None:
    """The logged means of the runs ``ids`` set to those of their (doctored) records."""
    rec = pd.concat([pd.read_parquet(f) for f in sorted(ex.glob("records-*.parquet"))], ignore_index=True)
    for i in runs.index[runs["run_id"].isin(ids)]:
        mine = rec[rec["run_id"] == runs.at[i, "run_id"]]
        runs.at[i, S.benign_metric("ade")] = mine.loc[mine["attack"] == "none", "ade"].mean()
        for key in set(mine["attack"]) - {"none"}:
            rows, metric = mine[mine["attack"] == key], S.TABLE_METRIC[key.split(".")[-1]]
            runs.at[i, S.attack_metric(key, metric)] = rows[f"adv_{metric}"].mean()
            runs.at[i, S.attack_metric(key, metric, benign=True)] = rows[metric].mean()
            for c in [c for c in rows.columns if c.startswith(("lane_invasion", "offroad", "benign_lane", "benign_off"))]:
                if S.attack_metric(key, c) in runs.columns:
                    runs.at[i, S.attack_metric(key, c)] = np.nanmean(rows[c].astype(float))


def _rebuild(bench, doctored: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    """The folder rebuilt from the doctored export by our own code, its weights copied beside it."""
    res = bench("tables", "--from", str(doctored / "runs"), *extra, "--out", str(out), "--preset", "smoke",
                "--export-runs", "--allow-dirty", "--allow-mixed", "--bootstrap", "50", ok=False)
    if res.returncode == 0 and (doctored / "weights").is_dir():
        shutil.copytree(doctored / "weights", out / "weights")
    return res


def _ids(folder: Path, defense: str, seed: int | None = None) -> set[str]:
    runs = pd.read_parquet(folder / "runs" / "runs.parquet")
    mine = (runs["defense"] == defense) & ((runs["seed"] == seed) if seed is not None else True)
    return set(map(str, runs.loc[mine, "run_id"]))


def _failed(res: subprocess.CompletedProcess, *words: str) -> list[str]:
    return [ln for ln in res.stdout.splitlines() if ln.rstrip().endswith("FAIL") and all(w in ln for w in words)]


def test_the_honest_folder_verifies_every_seed(folder):
    tmp, bench = folder
    res = bench("verify", str(tmp / "res" / AT), "--quiet", "--sample", "3", "--all-rows")
    # 3 drawn and the 2 extremes each way (some may be among the drawn)
    assert "PASS" in res.stdout and re.search(r"seed 1, ade: paper.lateral: adv_lateral, [3-7] scenarios", res.stdout)
    brief = bench("verify", str(tmp / "res" / AT), "--quiet", "--sample", "3").stdout
    # each model's passing re-evaluations as one row; the population and range checks stay rows of their own
    assert "seed 1, ade: 99 re-evaluated numbers" in brief and "paper.lateral: adv_lateral" not in brief
    assert len(list((tmp / "res" / "weights").glob("*.safetensors"))) == 8  # 2 seeds x (original, 3 standard-at)


def test_1_a_second_run_of_a_shipped_cell_is_refused_naming_both(folder):
    tmp, bench = folder
    res_dir = tmp / "res"
    honest = sorted(_ids(res_dir, "standard-at", 0))[0]
    twin = "f" * 32

    def add_run(runs, manifest):
        row = runs[runs["run_id"] == honest].copy()
        row["run_id"], row["end_time"] = twin, row["end_time"] + 1000
        for c in [c for c in runs.columns if c.startswith("v1/") and c.endswith(("/ade", "/lateral", "/longitudinal"))
                  and "/benign" not in c]:
            row[c] = row[c] / 2
        manifest["records"][twin] = manifest["records"][honest]
        return pd.concat([runs, row], ignore_index=True)

    def add_records(rec):
        mine = rec[rec["run_id"] == honest].copy()
        mine["run_id"] = twin
        mine[["adv_ade", "adv_lateral", "adv_longitudinal"]] /= 2
        return pd.concat([rec, mine], ignore_index=True) if len(mine) else rec

    dest = _doctor(res_dir, tmp / "case1", runs=add_run, records=add_records,
                   configs=lambda docs: docs.update({twin: docs[honest]}))
    res = _rebuild(bench, dest, tmp / "case1_out")
    assert res.returncode != 0 and "has 2 runs" in res.stderr and honest in res.stderr and twin in res.stderr
    # the honest card beside the doctored export: verify rebuilds the entry and refuses the export
    out = bench("verify", str(dest / AT), "--quiet", ok=False)
    assert out.returncode == 1 and _failed(out, "the entry rebuilt from")


def test_2_seeds_without_weights_fail_and_with_weights_their_records_fail(folder):
    tmp, bench = folder
    res_dir = tmp / "res"
    seed1 = _ids(res_dir, "standard-at", 1)

    def halve(rec):
        mine = rec["run_id"].isin(seed1) & (rec["attack"] != "none")
        rec.loc[mine, ["adv_ade", "adv_lateral", "adv_longitudinal"]] /= 2
        return rec

    doctored = _doctor(res_dir, tmp / "case2", records=halve,
                       runs=lambda runs, m: _means_from_records(runs, tmp / "case2" / "runs", seed1) or runs)
    assert _rebuild(bench, doctored, tmp / "case2_out").returncode == 0
    out_dir = tmp / "case2_out"
    card = json.loads((out_dir / AT).read_text())
    assert card["robust_error"]["per_seed"][1] < json.loads((res_dir / AT).read_text())["robust_error"]["per_seed"][1]
    res = bench("verify", str(out_dir / AT), "--quiet", "--sample", "3", ok=False)
    assert res.returncode == 1 and _failed(res, "seed 1, ade: ade: adv_ade")  # its weights give other numbers
    for m in card["card"]["models"]:
        if m["seed"] == 1:
            (out_dir / "weights" / f"{m['model_key']}.safetensors").unlink()
    res = bench("verify", str(out_dir / AT), "--quiet", "--sample", "3", ok=False)
    assert res.returncode == 1 and _failed(res, "seed 1", "every seed ships its weights")


def test_3_the_paper_setting_and_the_planning_rates_are_re_evaluated(folder):
    tmp, bench = folder
    res_dir = tmp / "res"
    seed0 = _ids(res_dir, "standard-at", 0)

    def doctor(rec):
        mine = rec["run_id"].isin(seed0)
        paper = mine & (rec["setting"] == "paper")
        rec.loc[paper, ["adv_ade", "adv_lateral", "adv_longitudinal"]] /= 2
        for c in [c for c in rec.columns if c.startswith(("lane_invasion", "offroad"))]:
            rec.loc[mine & (rec["attack"] != "none"), c] = 0.0
        return rec

    doctored = _doctor(res_dir, tmp / "case3", records=doctor,
                       runs=lambda runs, m: _means_from_records(runs, tmp / "case3" / "runs", seed0) or runs)
    assert _rebuild(bench, doctored, tmp / "case3_out").returncode == 0
    card = json.loads((tmp / "case3_out" / AT).read_text())
    assert card["planning"]["ade"]["lane_invasion_3s"]["per_seed"][0] == 0.0
    res = bench("verify", str(tmp / "case3_out" / AT), "--quiet", "--sample", "4", ok=False)
    assert res.returncode == 1
    assert _failed(res, "seed 0, ade: paper.ade: adv_ade") and _failed(res, "seed 0, ade: lateral: lane_invasion")


def test_4_a_declared_threat_model_that_was_not_run_fails_naming_it(folder):
    tmp, bench = folder

    def declare(docs):
        for doc in docs.values():
            doc["spec"]["eval_budget"].update(eps_m=2.0, iterations=100, restarts=10)
            doc["spec"]["success_tau_m"] = 0.1

    doctored = _doctor(tmp / "res", tmp / "case4", configs=declare)
    assert _rebuild(bench, doctored, tmp / "case4_out").returncode == 0
    card = json.loads((tmp / "case4_out" / AT).read_text())
    assert card["card"]["threat_model"]["eps_m"] == 2.0 and card["card"]["threat_model"]["iterations"] == 100
    res = bench("verify", str(tmp / "case4_out" / AT), "--quiet", "--sample", "2", ok=False)
    assert res.returncode == 1
    rows = _failed(res, "declared threat model is the configuration's (differs in eps_m, iterations, restarts")
    assert rows and _failed(res, "logged threat model")


def test_5_a_merge_may_only_add_its_own_entries(folder):
    tmp, bench = folder
    res_dir = tmp / "res"
    original0 = _ids(res_dir, "original", 0)

    # the submission's Original seed 0, its seed stored as 0.0 and its attacked errors raised
    def raise_errors(rec):
        rec.loc[rec["run_id"].isin(original0) & (rec["attack"] != "none"), "adv_ade"] *= 1.2
        return rec

    def only_original0(name):
        def change(runs, m):
            _means_from_records(runs, tmp / name / "runs", original0)
            runs = runs[runs["run_id"].isin(original0)].copy()
            return runs.assign(seed=runs["seed"].astype(float))
        return change

    sub = _doctor(res_dir, tmp / "sub", records=raise_errors, runs=only_original0("sub"))
    res = _rebuild(bench, res_dir, tmp / "merged", "--from", str(sub / "runs"))
    assert res.returncode != 0 and "would change the cell" in res.stderr and "seed 0" in res.stderr, res.stderr[-2000:]
    # the same, under a run id of its own
    new0 = {r: "d" + r[1:] for r in original0}

    def renamed0(runs, m):
        m["records"].update({new0[r]: m["records"][r] for r in new0})
        return only_original0("sub1")(runs, m).assign(run_id=lambda d: d["run_id"].map(new0))

    def copied0(rec):
        rec = raise_errors(rec)
        return pd.concat([rec, rec[rec["run_id"].isin(new0)].assign(run_id=lambda d: d["run_id"].map(new0))],
                         ignore_index=True)

    sub1 = _doctor(res_dir, tmp / "sub1", runs=renamed0, records=copied0,
                   configs=lambda docs: docs.update({new0[r]: docs[r] for r in new0}))
    res = _rebuild(bench, res_dir, tmp / "merged1", "--from", str(sub1 / "runs"))
    assert res.returncode != 0 and "would change the cell" in res.stderr and "seed 0" in res.stderr, res.stderr[-2000:]
    # a seed added to another entry (Standard AT's seed 1 again as seed 2, under new run ids)
    new = {r: "e" + r[1:] for r in _ids(res_dir, "standard-at", 1)}

    def as_seed2(runs, m):
        runs = runs[runs["run_id"].isin(new)].copy()
        m["records"].update({new[r]: m["records"][r] for r in new})
        return runs.assign(seed=2, run_id=runs["run_id"].map(new))

    def renamed(rec):
        return pd.concat([rec, rec[rec["run_id"].isin(new)].assign(run_id=lambda d: d["run_id"].map(new))],
                         ignore_index=True)

    sub2 = _doctor(res_dir, tmp / "sub2", runs=as_seed2, records=renamed,
                   configs=lambda docs: docs.update({new[r]: docs[r] for r in new}))
    res = _rebuild(bench, res_dir, tmp / "merged2", "--from", str(sub2 / "runs"))
    assert res.returncode != 0 and "adds a cell to the entry standard-at" in res.stderr, res.stderr[-2000:]


def _git(repo: Path, *args: str) -> None:
    subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True,
                   env={**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
                        "GIT_COMMITTER_EMAIL": "t@t"})


def test_6_ci_sees_every_change_and_refuses_a_folder_it_cannot_rebuild(tmp_path):
    from trajrobust.cichanges import NotAResultsFolder, cards_to_verify, changed_paths

    repo = tmp_path / "repo"
    cards = repo / "results" / "q" / CARDS
    cards.mkdir(parents=True)
    (repo / "results" / "q" / "meta.json").write_text("{}")
    for d in ("original", "ssat"):
        (cards / f"{d}.json").write_text("{}")
    (repo / "results" / "q" / "weights").mkdir()
    (repo / "results" / "q" / "weights" / "k.safetensors").write_bytes(b"w")
    (repo / "datasets").mkdir()
    (repo / "datasets" / "adapter.py").write_text("x = 1\n")
    _git(repo, "init", "-q", "-b", "main")
    _git(repo, "add", "-A")
    _git(repo, "commit", "-qm", "base")

    def after(change) -> tuple[list[Path], list[str]]:
        _git(repo, "checkout", "-q", "-B", "pr", "main")
        change()
        _git(repo, "add", "-A")
        _git(repo, "commit", "-qm", "pr", "--allow-empty")
        return cards_to_verify(changed_paths("main", repo), repo)

    every = [Path("results/q") / CARDS / "original.json", Path("results/q") / CARDS / "ssat.json"]
    # weights alone: the folder's every card
    assert after(lambda: (repo / "results/q/weights/k.safetensors").write_bytes(b"x"))[0] == every
    # datasets/ computes numbers: every committed card
    assert after(lambda: (repo / "datasets/adapter.py").write_text("x = 2\n"))[0] == every
    # a deletion shown as a rename: the deleted card is listed, the folder verified
    got, deleted = after(lambda: (cards / "ssat.json").rename(cards / "ssat2.json"))
    assert deleted == ["results/q/leaderboard/synthetic/smoke/ssat.json"]
    assert Path("results/q") / CARDS / "ssat2.json" in got
    # a card named with a non-ASCII letter in a folder without meta.json: refused, named as it is
    zz = repo / "results" / "zz" / CARDS
    with pytest.raises(NotAResultsFolder, match="results/zz/leaderboard/synthetic/smoke/é.json"):
        after(lambda: (zz.mkdir(parents=True), (zz / "é.json").write_text("{}")))


def test_6_ci_results_fails_on_a_folder_it_cannot_rebuild_and_the_site_leaves_it_out(tmp_path):
    (tmp_path / "scripts").mkdir()
    shutil.copy(ROOT / "scripts" / "ci_results.sh", tmp_path / "scripts")
    (tmp_path / "results" / "zz").mkdir(parents=True)
    res = subprocess.run(["bash", str(tmp_path / "scripts" / "ci_results.sh")], capture_output=True, text=True)
    assert res.returncode != 0 and "results/zz: not a results folder (no meta.json)" in res.stderr
    from trajrobust.report.site import ci_publishable

    card = {"_path": str(tmp_path / "results" / "zz" / CARDS / "é.json"), "_verified": {"verified_at": "x"}}
    kept, left = ci_publishable([card], [tmp_path / "results" / "smoke"])
    assert kept == [] and "was not rebuilt by CI" in left[0]
    card = {"_path": str(tmp_path / "results" / "smoke" / CARDS / "a.json")}
    kept, left = ci_publishable([card], [tmp_path / "results" / "smoke"])
    assert kept == [] and "no verification record that holds" in left[0]


# -- the second red team's findings ---------------------------------------------------------------

def test_7_scenarios_dropped_or_repeated_fail_even_if_every_row_is_honest(folder):
    """Keeping the attack's easiest half (or repeating rows) leaves every remaining row honest: each
    population must be exactly the configuration's scenarios, each once."""
    tmp, bench = folder
    ids = _ids(tmp / "res", "original", 0)

    def easiest_half(rec):
        mine = rec["run_id"].isin(ids) & (rec["attack"] == "ade")
        hard = rec[mine].sort_values("adv_ade").index[len(rec[mine]) // 2:]
        return rec.drop(index=hard)

    def repeated(rec):
        mine = rec[rec["run_id"].isin(ids) & (rec["attack"] == "lateral")]
        return pd.concat([rec, mine.nsmallest(3, "adv_lateral")], ignore_index=True)

    for name, change, words in (("case7", easiest_half, ("seed 0, none: ade: its records are the", "missing")),
                                ("case7b", repeated, ("seed 0, none: lateral: its records", "twice"))):
        doctored = _doctor(tmp / "res", tmp / name, records=change,
                           runs=lambda runs, m, name=name: _means_from_records(runs, tmp / name / "runs", ids) or runs)
        assert _rebuild(bench, doctored, tmp / f"{name}_out").returncode == 0
        res = bench("verify", str(tmp / f"{name}_out" / CARDS / "original.json"), "--quiet", "--full", ok=False)
        assert res.returncode == 1 and _failed(res, *words), name


def test_8_one_absurd_row_is_out_of_range_or_among_the_extremes_always_checked(folder):
    tmp, bench = folder
    ids = _ids(tmp / "res", "original", 0)
    for name, value, words in (("case8", -1000.0, ("every record value in its range",)),
                               ("case8b", 1000.0, ("seed 0, none: ade: adv_ade",))):
        def one_row(rec, value=value):
            first = rec.index[rec["run_id"].isin(ids) & (rec["attack"] == "ade")][0]
            rec.loc[first, "adv_ade"] = value
            return rec

        doctored = _doctor(tmp / "res", tmp / name, records=one_row,
                           runs=lambda runs, m, name=name: _means_from_records(runs, tmp / name / "runs", ids) or runs)
        assert _rebuild(bench, doctored, tmp / f"{name}_out").returncode == 0
        # a sample of one scenario, under any draw: the row that pulls the mean most is checked too
        for draw in ("0", "1"):
            res = bench("verify", str(tmp / f"{name}_out" / CARDS / "original.json"), "--quiet", "--sample", "1",
                        "--draw", draw, ok=False)
            assert res.returncode == 1 and _failed(res, *words), (name, draw)


def test_9_an_audit_without_its_run_fails_and_counts_only_for_its_own_model(folder):
    from types import SimpleNamespace

    from trajrobust.report.audit_report import _audit
    from trajrobust.verify import check_audit

    tmp, _ = folder
    # an audit on a card whose export holds none (the audit re-evaluated: tests/test_verify.py)
    card = json.loads((tmp / "res" / AT).read_text())
    card["audit"] = {"worst_case_robust_error": 0.01, "per_seed": {"0": 0.01}, "seeds": [0], "flagged": False,
                     "members": ["pgd"], "budget": None}
    rows = check_audit(card, tmp / "res" / "runs")
    assert rows and not any(r.ok for r in rows)
    assert sum("its audit run in runs/audits.json" in r.number for r in rows) == 3  # seed 0's three models
    assert check_audit({**card, "audit": None}, tmp / "res" / "runs") == []
    cells = pd.DataFrame([{"dataset": "d", "defense": "original", "train_attack": "none", "seed": 0,
                           "model_key": "mine"}])
    doc = {"dataset": "d", "defense": "original", "train_attack": "none", "seed": 0}
    data = SimpleNamespace(cells=cells, audits=[{**doc, "model_key": "another"}])
    assert _audit(data, "d", "original", "none", 0) is None  # names the cell, audits another model
    data.audits.append({**doc, "model_key": "mine"})
    assert _audit(data, "d", "original", "none", 0)["model_key"] == "mine"


def test_10_a_retrain_writes_no_verification_record(folder):
    tmp, bench = folder
    res = bench("verify", str(tmp / "res" / AT), "--retrain", "--record", "--quiet", ok=False)
    assert res.returncode == 2 and "--record with --retrain" in res.stderr
    assert not (tmp / "res" / AT).with_suffix(".verified.json").exists()
