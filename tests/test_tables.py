"""`bench tables` and the leaderboard on a store of hand-made cells with known numbers.

The cells are real `RunResult`s logged with `log_run`, built from per-scenario records whose
summaries come from `trajrobust.evaluate`, so every number the tables show can be recomputed here
from the records. Some cells are left out on purpose: they must show as missing, never filled in.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import _tracking_fixture  # noqa: F401  (registers the tiny-tracking dataset)
from trajrobust.evaluate import summarise_attack, summarise_benign
from trajrobust.runkey import RunSpec
from trajrobust.runner import RunConfig, RunResult
from trajrobust.report import leaderboard as L, stats as RS
from trajrobust import store
from trajrobust.store import schema as S
from trajrobust.report import data as RD, load as RL, paper as RP, tables as T, writers as RW  # noqa: F401

ROOT = Path(__file__).resolve().parents[1]
DS = "tiny-tracking"
N = 12  # attacked scenarios per cell
ATT = ("ade", "lateral", "longitudinal")
METRICS = ("ade", "fde", "lateral", "longitudinal", "min_ade", "min_fde", "miss")
# (defense, train attack, seed) cells in the store; left out on purpose: data-aug entirely,
# mixup-ssat/longitudinal at seed 1, unsup-ssat/lateral and /longitudinal.
CELLS = ([(d, "none", s) for s in (0, 1) for d in ("original", "train-smoothing", "test-smoothing", "heuristic-aug",
                                                   "ssat-benign")]
         + [(d, ta, s) for s in (0, 1) for d in ("standard-at", "ssat") for ta in ATT]
         + [("mixup-ssat", ta, s) for s in (0, 1) for ta in ATT if (ta, s) != ("longitudinal", 1)]
         + [("unsup-ssat", "ade", s) for s in (0, 1)])
LEVEL = {"original": 5.0, "train-smoothing": 4.6, "test-smoothing": 4.2, "heuristic-aug": 4.4, "ssat-benign": 5.1,
         "standard-at": 3.6, "ssat": 3.0, "mixup-ssat": 3.3, "unsup-ssat": 3.2}


def records_for(defense: str, ta: str, seed: int) -> pd.DataFrame:
    """Per-scenario records: adversarial values = level + per-attack offset + scenario noise."""
    rng = np.random.default_rng([seed, sum(map(ord, defense + ta))])
    base = LEVEL[defense] + {"none": 0.0, "ade": 0.1, "lateral": -0.2, "longitudinal": 0.3}[ta] + 0.05 * seed
    rows = []
    for i in range(N + 4):  # the benign split is larger than the attacked subset
        r = {"scenario_id": f"s{i:02d}", "index": i, "group": "curve" if i % 2 else "straight", "attack": "none"}
        r.update({m: 1.0 + 0.01 * i + 0.1 * base for m in METRICS})
        r.update({"cv_ade": 3.0, "cv_fde": 6.0})
        rows.append(r)
    offs = {"ade": 0.0, "lateral": -3.0, "longitudinal": -1.0}
    for a in ATT:
        noise = np.random.default_rng([seed, 7]).normal(0, 0.3, N)  # same scenarios' difficulty for everyone
        for i in range(N):
            r = {"scenario_id": f"s{i:02d}", "index": i, "group": "curve" if i % 2 else "straight", "attack": a}
            r.update({m: rows[i][m] for m in METRICS})
            adv = base + offs[a] + noise[i] + 0.05 * rng.normal()
            r.update({f"adv_{m}": adv for m in METRICS})
            r.update({"attack_metric_benign": r["ade"], "attack_metric_adv": adv, "success": bool(i % 3),
                      "theta": 1.0, "limited": False, "effective_deviation_m": 0.5, "max_deviation_m": 1.0,
                      "iterations": 5, "objective": adv, "benign_objective": 0.0})
            rows.append(r)
    return pd.DataFrame(rows)


def fake_result(defense: str, ta: str, seed: int, preset: str = "smoke") -> RunResult:
    rec = records_for(defense, ta, seed)
    attacks = {a: summarise_attack(rec[rec["attack"] == a], a, 1.5) for a in ATT}
    spec = RunSpec(dataset=DS, dataset_cache_keys={}, preset={"name": preset}, seed=seed, model_code_version="t",
                   defense=defense, defense_config={}, train_attack=ta, train_budget=None, limits={})
    cfg = RunConfig(dataset=DS, preset=preset, seed=seed, defense=defense, train_attack=ta)
    exports = {}
    for a in ATT:
        hist = np.cumsum(np.ones((N, 20, 2)), axis=1)
        exports[a] = {"scenario_id": np.array([f"s{i:02d}" for i in range(N)]), "hist": hist,
                      "adv_hist": hist + 0.3, "fut": hist[:, :10] + 20, "pred_benign": hist[:, :10] + 20.5,
                      "pred_adv": hist[:, :10] + 20.5 + np.arange(N)[:, None, None] * 0.1, "theta": np.ones(N),
                      "dt": np.array(0.1)}
    return RunResult(config=cfg, model_key=f"m-{preset}-{defense}-{ta}-{seed}",
                     result_key=f"r-{preset}-{defense}-{ta}-{seed}", train_attack=ta,
                     benign=summarise_benign(rec[rec["attack"] == "none"]), attacks=attacks, records=rec,
                     num_parameters=1000, wall_seconds=2.5, train_seconds=1.0, limits={}, exports=exports, spec=spec)


@pytest.fixture(scope="module")
def fake_store(tmp_path_factory):
    uri = _tracking_fixture.fresh_store(tmp_path_factory.mktemp("store"))
    for cell in CELLS:
        store.log_run(fake_result(*cell), tracking_uri=uri, epoch_log=[{"stage": "benign", "epoch": 0, "loss": 1.0}])
    # one cell of another preset: the tables must not mix it in, and must ask which preset to report
    store.log_run(fake_result("original", "none", 0, preset="quick"), tracking_uri=uri)
    return uri


def adv_mean(defense: str, ta: str, seed: int, attack: str, col: str | None = None) -> float:
    rec = records_for(defense, ta, seed)
    col = col or f"adv_{attack}"
    return float(rec[rec["attack"] == attack][col].mean())


def read_csv(path: Path) -> pd.DataFrame:
    return pd.read_csv(path, keep_default_na=False, dtype=str)


@pytest.fixture(scope="module")
def out(fake_store, tmp_path_factory):
    d = tmp_path_factory.mktemp("tables")
    RW.write_all(d, tracking_uri=fake_store, preset="smoke", bootstrap=200, allow_dirty=True, allow_mixed=True)
    return d


def test_paper_tables_copy_matches_the_spec():
    shared = ROOT.parent / "shared" / "spec" / "paper_tables.csv"
    if not shared.exists():
        pytest.skip(f"{shared} is not there (no shared/ beside the repository)")
    assert RP.paper_tables_path().read_bytes() == shared.read_bytes()


def test_every_file_is_written(out):
    for n in range(1, 6):
        for ext in ("md", "tex", "csv"):
            assert (out / f"table{n}.{ext}").stat().st_size > 0
    for name in ("fig2.png", "fig3.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for name in ("fig2.csv", "fig3.csv", "leaderboard.md", "leaderboard.html", "paper_reference.md", "meta.json"):
        assert (out / name).stat().st_size > 0


def test_table2_means_over_train_attacks_then_seeds(out):
    t2 = read_csv(out / "table2.csv")
    row = lambda d, a: t2[(t2["defense"] == d) & (t2["test_attack"] == a)].iloc[0]  # noqa: E731
    # a defense without train attack: mean and sample std over the two seeds
    per = [adv_mean("test-smoothing", "none", s, "lateral") for s in (0, 1)]
    r = row("test-smoothing", "lateral")
    assert float(r["mean"]) == pytest.approx(np.mean(per), abs=1e-6)
    assert float(r["std"]) == pytest.approx(np.std(per, ddof=1), abs=1e-6)
    assert r["n_seeds"] == "2"
    # SSAT: per seed the mean over the three train attacks, then over seeds
    per = [np.mean([adv_mean("ssat", ta, s, "longitudinal") for ta in ATT]) for s in (0, 1)]
    assert float(row("ssat", "longitudinal")["mean"]) == pytest.approx(np.mean(per), abs=1e-6)
    assert row("ssat", "ade")["train_attack"] == "mean"
    # Benign column: ADE on the whole test split
    rec = records_for("original", "none", 0)
    b0 = rec[rec["attack"] == "none"]["ade"].mean()
    rec = records_for("original", "none", 1)
    b1 = rec[rec["attack"] == "none"]["ade"].mean()
    assert float(row("original", "none")["mean"]) == pytest.approx((b0 + b1) / 2, abs=1e-6)
    # Mixup-SSAT lacks one train attack at seed 1: that seed's cell is missing, not a partial mean
    per0 = np.mean([adv_mean("mixup-ssat", ta, 0, "ade") for ta in ATT])
    r = row("mixup-ssat", "ade")
    assert r["n_seeds"] == "1" and float(r["mean"]) == pytest.approx(per0, abs=1e-6) and r["std"] == ""
    # Data-driven Aug. is not in the store: every cell missing, shown as such
    for a in ATT + ("none",):
        r = row("data-aug", a)
        assert r["mean"] == "" and r["n_seeds"] == "0"
    md = (out / "table2.md").read_text()
    assert re.search(r"\| Data-driven Aug\. \| — \| — \| — \| — \|", md)
    assert "Unsup-SSAT" not in md  # Table 2 has the eight defense rows only


def test_table1_benign_and_attack_on_the_same_scenarios(out):
    t1 = read_csv(out / "table1.csv")
    r = t1[(t1["test_attack"] == "lateral") & (t1["kind"] == "benign")].iloc[0]
    exp = np.mean([adv_mean("original", "none", s, "lateral", col="lateral") for s in (0, 1)])
    assert float(r["mean"]) == pytest.approx(exp, abs=1e-6)
    r = t1[(t1["test_attack"] == "lateral") & (t1["kind"] == "attack")].iloc[0]
    assert float(r["mean"]) == pytest.approx(np.mean([adv_mean("original", "none", s, "lateral") for s in (0, 1)]),
                                             abs=1e-6)
    md = (out / "table1.md").read_text()
    # a row per predictor in the store, named by it: LaneGCN only here (no paper numbers)
    assert " / " in md and "| LaneGCN |" in md and "Trajectron" not in md
    assert set(t1["model"]) == {"lanegcn"}


def test_at_tables_use_each_defenses_own_benign_model(out):
    t3 = read_csv(out / "table3.csv")
    def get(t, d, kind):
        return float(t[(t["defense"] == d) & (t["test_attack"] == "ade") & (t["kind"] == kind)].iloc[0]["mean"])

    orig = np.mean([adv_mean("original", "none", s, "ade") for s in (0, 1)])
    aae = np.mean([adv_mean("ssat-benign", "none", s, "ade") for s in (0, 1)])
    assert get(t3, "standard-at", "without_at") == pytest.approx(orig, abs=1e-6)
    assert get(t3, "ssat", "without_at") == pytest.approx(aae, abs=1e-6)
    assert get(t3, "unsup-ssat", "without_at") == pytest.approx(aae, abs=1e-6)
    assert get(t3, "ssat", "with_at") == pytest.approx(np.mean([adv_mean("ssat", "ade", s, "ade") for s in (0, 1)]),
                                                       abs=1e-6)
    t4 = read_csv(out / "table4.csv")
    r = t4[(t4["defense"] == "unsup-ssat") & (t4["kind"] == "with_at")]
    assert (r["mean"] == "").all()  # Unsup-SSAT was not trained under the lateral attack
    assert "→ —" in (out / "table4.md").read_text()


def test_csvs_are_deterministic_and_free_of_provenance(fake_store, out, tmp_path):
    RW.write_all(tmp_path, tracking_uri=fake_store, preset="smoke", bootstrap=200, allow_dirty=True, allow_mixed=True)
    meta = json.loads((out / "meta.json").read_text())
    for name in [f"table{n}.csv" for n in range(1, 6)] + ["fig2.csv", "fig3.csv"]:
        text = (out / name).read_text()
        assert (tmp_path / name).read_text() == text, name
        for c in meta["commits"]:
            assert c[:7] not in text
        assert meta["generated_at"][:10] not in text
    assert meta["preset"] == "smoke" and meta["seeds"] == {DS: [0, 1]} and meta["runs"] == len(CELLS)
    assert meta["cells_wall_seconds"] == pytest.approx(2.5 * len(CELLS))
    assert meta["versions"]["torch_version"] and "generated_at" in meta
    for n in range(1, 6):
        assert (out / f"table{n}.md").read_text().splitlines()[-1].startswith("_Provenance: ")


def test_paper_reference_is_separate_and_labelled(out):
    ref = (out / "paper_reference.md").read_text()
    assert "reference only" in ref and "not results of this benchmark" in ref
    assert "5.17" in ref and "3.51" in ref  # Original ADE attack; SSAT Argoverse 1
    for n in range(1, 6):
        assert "5.17" not in (out / f"table{n}.csv").read_text()


def test_figures_csvs_hold_the_numbers_drawn(out):
    f3 = read_csv(out / "fig3.csv")
    assert len(f3) == 3 * 3 * 3  # train attacks x test attacks x methods
    r = f3[(f3["defense"] == "standard-at") & (f3["train_attack"] == "lateral") & (f3["test_attack"] == "ade")].iloc[0]
    assert float(r["mean"]) == pytest.approx(np.mean([adv_mean("standard-at", "lateral", s, "ade") for s in (0, 1)]),
                                             abs=1e-6)
    f2 = read_csv(out / "fig2.csv")
    assert set(f2["attack"]) == set(ATT)
    assert set(f2["series"]) == {"hist", "adv_hist", "fut", "pred_benign", "pred_adv"}
    # one scenario per attack: the typical (median-shift) one of the logged handful
    logged = set(f2[f2["attack"] == "ade"]["scenario_id"])
    assert len(logged) == 1 and logged <= {f"s{i:02d}" for i in range(N)}


def test_leaderboard_ranks_by_robust_error_with_paired_cis(fake_store, out):
    data = RL.load_report_data(fake_store, preset="smoke")
    entries = L.build_entries(data, bootstrap=300)
    assert [e["defense"] for e in entries if e["rank"]] == sorted(
        [e["defense"] for e in entries if e["rank"]], key=lambda d: next(e["robust_error"]["mean"] for e in entries
                                                                          if e["defense"] == d))
    by = {e["defense"]: e for e in entries}
    assert "ssat-benign" not in by and by["data-aug"]["rank"] is None if "data-aug" in by else True
    # robust error = mean over the three attacks of the Table 2 cells, per seed then over seeds
    per = [np.mean([np.mean([adv_mean("ssat", ta, s, a) for ta in ATT]) for a in ATT]) for s in (0, 1)]
    assert by["ssat"]["robust_error"]["mean"] == pytest.approx(np.mean(per), abs=1e-5)
    orig = [np.mean([adv_mean("original", "none", s, a) for a in ATT]) for s in (0, 1)]
    mit = [100 * (1 - p / o) for p, o in zip(per, orig)]
    assert by["ssat"]["mitigation_pct"]["mean"] == pytest.approx(np.mean(mit), abs=1e-4)
    for d in ("ssat", "standard-at", "original"):
        lo, hi = by[d]["robust_error"]["ci95"]
        assert lo < by[d]["robust_error"]["mean"] < hi
    # pairing: every defense here shares the scenario noise, so the mitigation interval stays
    # narrow (it also covers the two seeds' difference, drawn with replacement)
    lo, hi = by["ssat"]["mitigation_pct"]["ci95"]
    assert hi - lo < 10.0 and lo > 0
    # added error: attacked minus benign on the same scenarios, averaged as robust error is
    def added(d, ta, s, a):
        return adv_mean(d, ta, s, a) - adv_mean(d, ta, s, a, col=S.TABLE_METRIC[a])

    per_added = [np.mean([np.mean([added("ssat", ta, s, a) for ta in ATT]) for a in ATT]) for s in (0, 1)]
    assert by["ssat"]["added_error"]["mean"] == pytest.approx(np.mean(per_added), abs=1e-5)
    for d in ("ssat", "original"):
        a = by[d]["added_error"]
        assert a["mean"] is not None and a["ci95"][0] < a["mean"] < a["ci95"][1]
        assert by[d]["rank_added_error"] in range(1, len(entries) + 1)
        assert by[d]["benign_ade_attacked_subset"]["mean"] is not None
    # mitigation on the added error: 1 - added / Original's added, per seed, with its own interval
    orig_added = [np.mean([added("original", "none", s, a) for a in ATT]) for s in (0, 1)]
    mit_added = [100 * (1 - p / o) for p, o in zip(per_added, orig_added)]
    ma = by["ssat"]["mitigation_added_pct"]
    assert ma["mean"] == pytest.approx(np.mean(mit_added), abs=1e-4) and ma["ci95"][0] < ma["mean"] < ma["ci95"][1]
    assert ma["mean"] != pytest.approx(by["ssat"]["mitigation_pct"]["mean"], abs=1e-3)  # two measures, not one
    assert by["ssat"]["reported"] is None  # the paper has no tiny-tracking dataset
    # a card's seeds are the entry's own: Mixup-SSAT lacks a train attack at seed 1 (issue: an entry
    # with fewer seeds joined a board listing the store's)
    assert by["original"]["seeds"] == [0, 1] and by["mixup-ssat"]["seeds"] == [0]
    from trajrobust.report.cards import OPTIMIZER_FIELDS

    assert set(by["ssat"]["card"]["threat_model"]["optimizer_settings"]) == set(OPTIMIZER_FIELDS)
    assert by["ssat"]["bootstrap"]["scenarios_per_seed"] == {"0": N, "1": N}
    for e in entries:
        j = json.loads((out / "leaderboard" / DS / "smoke" / f"{e['defense']}.json").read_text())
        assert j["defense"] == e["defense"] and j["preset"] == "smoke"
    # the one leaderboard page: the site of these cards (issue 27), with no external resource
    html = (out / "leaderboard.html").read_text()
    assert '<script type="application/json" id="cards">' in html and not re.search(r"(src|href)=", html)
    shown = json.loads(re.search(r'id="cards">(.*?)</script>', html, re.S).group(1))
    assert sorted(e["card"]["defense"] for g in shown for e in g["entries"]) == sorted(e["defense"] for e in entries)


def test_reported_values_are_the_papers_for_the_same_dataset():
    paper = RP.load_paper_tables()
    from trajrobust.store.facts import registry_facts

    rep = L._reported(paper, "argoverse1", registry_facts("ssat"))
    assert rep["ade_attack"] == 3.51 and rep["lateral_attack"] == 0.61 and rep["benign_ade"] == 1.75
    assert rep["robust_error"] == pytest.approx((3.51 + 0.61 + 1.76) / 3, abs=1e-6)
    assert rep["mitigation_pct"] == pytest.approx(100 * (1 - (3.51 + 0.61 + 1.76) / (5.17 + 1.66 + 3.78)), abs=1e-4)
    assert L._reported(paper, "synthetic", registry_facts("ssat")) is None
    assert L._reported(paper, "argoverse1", {**registry_facts("ssat"), "paper_order": None}) is None  # not a paper row


def test_cli_leaderboard_prints_the_ranking(fake_store, capsys):
    from trajrobust.cli import main

    assert main(["leaderboard", "--tracking-uri", fake_store, "--preset", "smoke", "--bootstrap", "50"]) == 0
    text = capsys.readouterr().out
    assert "| 1 |" in text and "SSAT" in text and "Mitigation" in text


def test_several_presets_need_a_choice(fake_store, tmp_path):
    with pytest.raises(ValueError, match="several presets"):
        RL.load_report_data(fake_store)
    data = RL.load_report_data(fake_store, preset="quick")
    assert list(data.cells["defense"]) == ["original"] and set(data.cells["preset"]) == {"quick"}
    with pytest.raises(ValueError, match="no finished runs of preset 'paper'"):
        RL.load_report_data(fake_store, preset="paper")
    with pytest.raises(FileNotFoundError, match="no MLflow store"):
        RL.load_report_data(f"sqlite:///{tmp_path}/absent.db")


def test_figure2_shows_the_median_shift_scenario():
    from trajrobust.report.figures import pick_scenario

    base = np.zeros((3, 5, 2))
    shifted = base.copy()
    shifted[0] += 3.0
    shifted[1] += 1.0
    shifted[2] += 2.0
    arrays = {"scenario_id": np.array(["a", "b", "c"]), "pred_benign": base, "pred_adv": shifted}
    assert pick_scenario(arrays) == 2


def test_leaderboard_interval_covers_seed_variance():
    """Seeds, then scenarios: two seeds whose scenario resamples are constant but differ (1 and 3)
    give an interval that spans them; without the seed draw it would collapse to their mean."""
    per_seed = {0: np.full(400, 1.0), 1: np.full(400, 3.0)}
    draws = RS.seed_draws(2, 400, 0)
    samples = RS.over_seeds(per_seed, [0, 1], draws)
    lo, hi = RS.ci95(samples)
    assert lo == pytest.approx(1.0) and hi == pytest.approx(3.0)
    assert np.allclose(RS.over_seeds(per_seed, [0, 1]), 2.0)
    assert np.allclose(RS.over_seeds({0: np.arange(5.0)}, [0], RS.seed_draws(1, 5, 0)), np.arange(5.0))


def test_claims_are_paired_differences_with_verdicts(fake_store, out):
    from trajrobust.report import claims as C

    data = RL.load_report_data(fake_store, preset="smoke")
    built = C.build_claims(data, resamples=200)
    rows = {r["claim"]: r for r in built if r["measure"] != "added error"}
    r = rows["Standard AT trained on ade < Original under the ade attack"]
    want = np.mean([adv_mean("standard-at", "ade", s, "ade") - adv_mean("original", "none", s, "ade") for s in (0, 1)])
    assert r["mean"] == pytest.approx(want, abs=1e-6) and r["n_seeds"] == 2 and r["measure"] == "attacked metric"
    # the same claim on the added error: each side's attacked minus its own benign value
    added = {r["claim"]: r for r in built if r["measure"] == "added error"}
    a = added["Standard AT trained on ade < Original under the ade attack"]
    want_added = np.mean([(adv_mean("standard-at", "ade", s, "ade") - adv_mean("standard-at", "ade", s, "ade", col="ade"))
                          - (adv_mean("original", "none", s, "ade") - adv_mean("original", "none", s, "ade", col="ade"))
                          for s in (0, 1)])
    assert a["mean"] == pytest.approx(want_added, abs=1e-6) and a["verdict"] == C.verdict(a["ci95"])
    assert "Original < Mixup-SSAT on benign ADE" not in added  # a benign claim has one measure
    assert r["verdict"] == C.verdict(r["ci95"])
    assert C.verdict([-2.0, -0.1]) == "reproduced" and C.verdict([0.1, 2.0]) == "contradicted"
    assert C.verdict([-0.1, 0.1]) == "inconclusive" and C.verdict(None) == "not in the store"
    # a defense the store lacks is reported as such, never filled in
    missing = [x for x in rows.values() if x["n_seeds"] == 0]
    assert all(x["verdict"] == "not in the store" and x["mean"] is None for x in missing)
    md = (out / "claims.md").read_text()
    assert "Standard AT trained on ade < Original" in md and (out / "claims.csv").exists()


@pytest.mark.slow
def test_tables_refuse_a_non_empty_folder_that_is_not_an_earlier_output(fake_store, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="not empty and not an earlier bench tables output .* --force"):
        RW.write_all(mine, tracking_uri=fake_store, preset="smoke", bootstrap=20, allow_dirty=True, allow_mixed=True)
    RW.write_all(mine, tracking_uri=fake_store, preset="smoke", bootstrap=20, allow_dirty=True, allow_mixed=True,
                force=True)
    assert (mine / "notes.txt").read_text() == "keep me" and (mine / "meta.json").exists()
    # an earlier output is rewritten without --force
    RW.write_all(mine, tracking_uri=fake_store, preset="smoke", bootstrap=20, allow_dirty=True, allow_mixed=True)


def test_table2_puts_the_papers_numbers_beside_ours_for_a_dataset_it_reports(monkeypatch):
    """ApolloScape is in the paper's Table 2: its numbers appear in labelled reference columns, never in
    our CSV; a dataset the paper does not report (tiny-tracking, the synthetic world) gets none."""
    from trajrobust.store.facts import Facts

    class Data:
        datasets = ["apolloscape"]
        facts = Facts({})  # every defense's facts from the installed classes

        def defenses(self, ds):
            return []

        def seeds(self, ds):
            return []

    monkeypatch.setattr(T, "cell", lambda data, ds, d, metric, **kw: RD.Stat.of([1.0, 1.5]))
    t = T.table2(Data())
    assert t.header[5:7] == ["Mitigation, attacked (%)", "Mitigation, added (%)"]
    assert t.header[7:] == ["Paper, ADE attack", "Paper, Lat. attack", "Paper, Lon. attack", "Paper, Benign"]
    ssat = next(r for r in t.rows if r[0] == "SSAT")
    assert ssat[7:] == ["2.90", "0.41", "1.26", "1.87"]  # the paper's ApolloScape SSAT row, as printed
    assert ssat[1] == "1.25 ± 0.35" and "not a result of this code" in t.note
    assert next(r for r in t.rows if r[0] == "Original")[5:7] == ["(reference)", "(reference)"]
    # the CSV holds our numbers only (the mitigations are missing here: no seeds)
    assert {float(r["mean"]) for r in t.csv_rows if not r["metric"].startswith("mitigation")} == {1.25}
    assert "multicolumn{10}" in t.tex_header
    Data.datasets = [DS]
    t = T.table2(Data())
    assert len(t.header) == 7 and "Paper" not in t.note and "multicolumn{6}" in t.tex_header


def test_a_rewrite_removes_what_it_no_longer_writes_and_keeps_the_rest(fake_store, tmp_path):
    """Case 15: rerunning with a narrower --where into the same folder left a stale card at rank 1."""
    folder = tmp_path / "t"
    RW.write_all(folder, tracking_uri=fake_store, preset="smoke", bootstrap=20, allow_dirty=True, allow_mixed=True)
    cards = lambda: sorted(p.stem for p in (folder / "leaderboard").rglob("*.json"))  # noqa: E731
    assert "unsup-ssat" in cards()
    (folder / "README.md").write_text("the folder's own notes")
    narrower = {"defense": "original"}  # one defense left: every other card is stale
    RW.write_all(folder, tracking_uri=fake_store, preset="smoke", bootstrap=20, allow_dirty=True, allow_mixed=True,
                where=narrower)
    assert cards() == ["original"]
    assert (folder / "README.md").read_text() == "the folder's own notes"
    assert not [p for p in tmp_path.iterdir() if p.name != "t"]  # no staging folder left beside it


@pytest.mark.slow
def test_a_failure_part_way_leaves_the_previous_output_untouched(fake_store, tmp_path, monkeypatch):
    """Case 15: an error after the first files (an export with a '../' defense) left the tables and
    7 of 9 cards written, with no meta.json."""
    from trajrobust.report import claims

    folder = tmp_path / "t"
    RW.write_all(folder, tracking_uri=fake_store, preset="smoke", bootstrap=20, allow_dirty=True, allow_mixed=True)
    before = {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}

    def broken(*a, **k):
        raise ValueError("defense '../x': not one path component")

    monkeypatch.setattr(claims, "build_claims", broken)  # runs after the tables, figures and cards
    with pytest.raises(ValueError, match="not one path component"):
        RW.write_all(folder, tracking_uri=fake_store, preset="smoke", bootstrap=30, allow_dirty=True, allow_mixed=True)
    assert {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()} == before
    assert not [p for p in tmp_path.iterdir() if p.name != "t"]
