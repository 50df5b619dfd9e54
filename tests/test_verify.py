"""`bench verify`: an honest entry of the example defense plugin passes, with its shipped weights;
one number changed by 0.01, a plugin version not installed, a changed weights file and a card
without weights each fail, naming what is wrong; `--record` is shown on the site. An entry with a
`bench audit` passes with its audit re-evaluated; its worst case doctored on the card, one audit
record doctored, or its audit records missing from the export each fail, naming it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from _bench_subprocess import bench_in
from export_helpers import rehash

pytestmark = pytest.mark.slow  # its fixtures train and export entries to verify: minutes (CI runs it)

CARD = Path("leaderboard") / "synthetic" / "smoke" / "gauss-smoothing.json"


@pytest.fixture(scope="module")
def entry(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("verify")
    src = Path(__file__).resolve().parent / "plugins" / "example_defense"
    shutil.copytree(src, tmp / "src")
    pip = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--quiet",
                          "--target", str(tmp / "site"), str(tmp / "src")], capture_output=True, text=True, timeout=300)
    assert pip.returncode == 0, pip.stderr[-2000:]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp / "site"), os.environ.get("PYTHONPATH", "")]),
           "MLFLOW_TRACKING_URI": f"sqlite:///{tmp}/mlflow.db", "TRAJROBUST_CACHE": str(tmp / "cache")}

    bench = bench_in(env, tmp)

    bench("matrix", "--preset", "smoke", "--seeds", "0", "--defenses", "original,gauss-smoothing", "--quiet")
    bench("tables", "--out", str(tmp / "res"), "--preset", "smoke", "--export-runs", "--ship-weights", "0",
          "--allow-dirty", "--bootstrap", "50", "--no-track")
    return tmp, bench


def _doctored(tmp: Path, name: str, change, src: str = "res") -> Path:
    """A copy of the results folder ``src`` whose card ``change`` edits."""
    dest = tmp / name
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(tmp / src, dest)
    card = json.loads((dest / CARD).read_text())
    change(card)
    (dest / CARD).write_text(json.dumps(card))
    return dest


def test_the_honest_plugin_entry_passes_with_its_shipped_weights(entry):
    tmp, bench = entry
    card = json.loads((tmp / "res" / CARD).read_text())
    models = card["card"]["models"]
    assert models and all(len(m["weights_sha256"]) == 64 for m in models)
    assert card["card"]["source"] == "trajrobust-example-defense 0.2.0"
    out = bench("verify", "--defense", "gauss-smoothing", "--cards", str(tmp / "res"), "--quiet", "--all-rows").stdout
    assert "PASS" in out and "FAIL" not in out
    assert "every number of the card, rebuilt from runs/" in out
    assert "weights SHA-256" in out
    # every population of records the card averages is re-evaluated: benign, each attack under each
    # setting, with each scenario's success, perturbation size and planning columns
    for row in (": benign: ade, ", ": ade: adv_ade, ", ": paper.ade: adv_ade, ",
                ": paper.longitudinal: adv_longitudinal", ": ade: success", ": ade: max_deviation_m",
                ": lateral: lane_invasion_1s", "declared threat model is the configuration's",
                "logged threat model is the configuration's"):
        assert row in out, row


def test_one_number_changed_by_a_hundredth_fails_naming_it(entry):
    tmp, bench = entry

    def change(card):
        card["metrics"]["lateral_attack"]["per_seed"][0] += 0.01

    res = bench("verify", str(_doctored(tmp, "doctored", change) / CARD), "--quiet", ok=False)
    assert res.returncode == 1
    line = next(ln for ln in res.stdout.splitlines() if ln.startswith("metrics.lateral_attack.per_seed[0]"))
    assert "FAIL" in line and "0.01" in line
    assert "FAIL (1 of" in res.stdout


def test_a_plugin_version_that_is_not_installed_fails_with_the_installed_one(entry):
    tmp, bench = entry

    def change(card):
        card["card"]["source"] = "trajrobust-example-defense 9.9.9"

    res = bench("verify", str(_doctored(tmp, "version", change) / CARD), "--quiet", ok=False)
    assert res.returncode == 1
    line = next(ln for ln in res.stdout.splitlines() if ln.startswith("defense gauss-smoothing"))
    assert "trajrobust-example-defense 9.9.9" in line and "trajrobust-example-defense 0.2.0" in line and "FAIL" in line


def test_changed_weights_and_missing_weights_fail(entry):
    tmp, bench = entry
    res_dir = _doctored(tmp, "weights", lambda card: None)
    key = json.loads((res_dir / CARD).read_text())["card"]["models"][0]["model_key"]
    target = res_dir / "weights" / f"{key}.safetensors"
    blob = bytearray(target.read_bytes())
    blob[-1] ^= 1
    target.write_bytes(bytes(blob))
    res = bench("verify", str(res_dir / CARD), "--quiet", ok=False)
    assert res.returncode == 1 and any("weights SHA-256" in ln and "FAIL" in ln for ln in res.stdout.splitlines())
    shutil.rmtree(res_dir / "weights")
    res = bench("verify", str(res_dir / CARD), "--quiet", ok=False)
    assert res.returncode == 1 and "(every seed ships its weights)" in res.stdout and "missing" in res.stdout


def test_record_writes_who_verified_and_the_site_shows_it(entry):
    tmp, bench = entry
    res_dir = _doctored(tmp, "recorded", lambda card: None)
    out = bench("verify", str(res_dir / CARD), "--quiet", "--record").stdout
    record = json.loads((res_dir / CARD).with_suffix(".verified.json").read_text())
    assert record["seeds"] == [0] and record["scenarios_per_attack"] == 8 and record["largest_difference"] <= 1e-3
    assert record["verifier"]["versions"] and "wrote" in out
    bench("leaderboard", "--site", str(tmp / "site_out"), "--cards", str(res_dir), "--include-fixtures")
    page = (tmp / "site_out" / "index.html").read_text()
    assert f"yes, {record['verified_at'][:10]}" in page and '"verified": "no"' in page  # original: not verified


def test_retrain_trains_the_seed_again_and_matches_on_this_machine(entry):
    tmp, bench = entry
    out = bench("verify", str(tmp / "res" / CARD), "--retrain", "--quiet").stdout
    rows = [ln for ln in out.splitlines() if ln.startswith("seed 0 retrained:")]
    assert len(rows) == 4 and all(ln.rstrip().endswith("pass") for ln in rows), out
    res = bench("verify", str(tmp / "res" / CARD), "--retrain", "--seeds", "5", "--quiet", ok=False)
    assert res.returncode == 1 and "not a seed of the card" in res.stdout


def _rewrite_export(folder: Path, change) -> None:
    """``change(runs_frame)`` applied to the export's runs.parquet, the manifest's hash fixed (so the
    export opens: a doctored export, not a corrupted one)."""
    import hashlib

    import pandas as pd

    runs = pd.read_parquet(folder / "runs" / "runs.parquet")
    change(runs)
    runs.to_parquet(folder / "runs" / "runs.parquet", index=False)
    manifest = json.loads((folder / "runs" / "manifest.json").read_text())
    manifest["files"]["runs.parquet"] = hashlib.sha256((folder / "runs" / "runs.parquet").read_bytes()).hexdigest()
    (folder / "runs" / "manifest.json").write_text(json.dumps(manifest))


def test_logged_numbers_lowered_with_the_card_rebuilt_to_match_still_fail(entry):
    """The red team's case: every headline number of the entry lowered in the export's runs, the
    folder rebuilt from that export so that card and export agree; the records disagree."""
    tmp, bench = entry
    doctored = _doctored(tmp, "runs_doctored", lambda card: None)

    def lower(runs):
        mine = runs["defense"] == "gauss-smoothing"
        for col in ("v1/ade/ade", "v1/lateral/lateral", "v1/longitudinal/longitudinal", "v1/benign/ade"):
            runs.loc[mine, col] = runs.loc[mine, col] - 5.0

    _rewrite_export(doctored, lower)
    rebuilt = tmp / "runs_doctored_out"
    bench("tables", "--from", str(doctored / "runs"), "--out", str(rebuilt), "--preset", "smoke", "--export-runs",
          "--allow-dirty", "--bootstrap", "50")
    shutil.copytree(doctored / "weights", rebuilt / "weights")
    res = bench("verify", str(rebuilt / CARD), "--quiet", ok=False)
    assert res.returncode == 1
    assert any("v1/ade/ade = mean of its records" in ln and "FAIL" in ln for ln in res.stdout.splitlines())


def test_a_card_cannot_claim_its_verification_and_a_record_counts_for_its_own_card_only(entry):
    tmp, bench = entry
    claimed = _doctored(tmp, "claimed", lambda card: card.update(_verified={"verified_at": "2026-01-01T00:00:00Z",
                                                                            "verifier": {}}))
    res = bench("verify", str(claimed / CARD), "--quiet", ok=False)
    assert res.returncode != 0 and "'_verified' is not a card field" in res.stderr
    honest = _doctored(tmp, "honest", lambda card: None)
    bench("verify", str(honest / CARD), "--quiet", "--record")
    edited = _doctored(tmp, "edited", lambda card: card.update(name="Gauss (best)"))
    shutil.copy((honest / CARD).with_suffix(".verified.json"), (edited / CARD).with_suffix(".verified.json"))
    bench("leaderboard", "--site", str(tmp / "edited_site"), "--cards", str(edited), "--include-fixtures")
    page = (tmp / "edited_site" / "index.html").read_text()
    assert "yes, " not in page  # the copied record is for another card


def test_a_sample_below_one_is_refused(entry):
    tmp, bench = entry
    res = bench("verify", str(tmp / "res" / CARD), "--sample", "0", "--quiet", ok=False)
    assert res.returncode == 2 and "--sample" in res.stderr


# -- an entry with an audit (bench audit's worst case): re-evaluated, not failed unseen ---------------


@pytest.fixture(scope="module")
def audited(entry):
    """The entry's store with a smoke ``bench audit`` of gauss-smoothing, written out as a results
    folder (``res_audit``) whose card carries the audit and whose export its records."""
    tmp, bench = entry
    bench("audit", "--preset", "smoke", "--defense", "gauss-smoothing", "--quiet", "--out", str(tmp / "audit_out"))
    bench("tables", "--out", str(tmp / "res_audit"), "--preset", "smoke", "--export-runs", "--ship-weights", "0",
          "--allow-dirty", "--bootstrap", "50", "--no-track")
    card = json.loads((tmp / "res_audit" / CARD).read_text())
    assert card["audit"] and card["audit"]["seeds"] == [0]
    return tmp, bench


def _fails(res: subprocess.CompletedProcess) -> list[str]:
    return [ln for ln in res.stdout.splitlines() if ln.rstrip().endswith("FAIL")]


_rehash = rehash  # the manifest's hashes recomputed: a doctored export that opens, not a corrupted one


def test_an_audited_entry_passes_with_its_audit_re_evaluated_from_its_weights(audited):
    tmp, bench = audited
    res = bench("verify", str(tmp / "res_audit" / CARD), "--quiet", "--all-rows")
    assert "PASS" in res.stdout and not _fails(res), res.stdout[-3000:]
    assert "not re-evaluated" not in res.stdout
    for row in ("seed 0, none: audit: its summary, worst case and flags = its ",
                "the card's audit (worst case, per seed, flagged, seeds, members, budget) = the report's",
                "seed 0, none: audit: the card's declared audit budget is the configuration's",
                "seed 0, none: audit: the audit's logged audit budget is the configuration's",
                "seed 0, none: audit: ade: spsa: its records are the configuration's",
                # every member's attacked metric and the per-scenario worst case, scenario by scenario
                *(f"seed 0, none: audit: {o}: {m}: attack_metric_adv, " for o in ("ade", "lateral", "longitudinal")
                  for m in ("pgd", "zhang", "sign", "expected", "spsa", "worst")),
                "seed 0, none: audit: ade: pgd: success, ", "seed 0, none: audit: ade: worst: success, "):
        assert row in res.stdout, row


def test_an_audit_worst_case_doctored_on_the_card_fails_naming_it(audited):
    tmp, bench = audited

    def change(card):
        card["audit"]["worst_case_robust_error"] -= 0.5
        card["audit"]["per_seed"]["0"] -= 0.5

    res = bench("verify", str(_doctored(tmp, "audit_card", change, "res_audit") / CARD), "--quiet", ok=False)
    assert res.returncode == 1
    fails = _fails(res)
    assert any(ln.startswith("audit.worst_case_robust_error = the report's, from the audit records") for ln in fails)
    assert any(ln.startswith("audit.per_seed.0 = the report's, from the audit records") for ln in fails)
    # only the doctored numbers fail: the rest of the audit is re-evaluated and holds (its passing
    # re-evaluations condensed to one row, as a model's are)
    assert all("worst_case_robust_error" in ln or "per_seed" in ln for ln in fails), fails
    assert "seed 0, none: audit: " in res.stdout and "re-evaluated numbers (every member and objective, and the " \
        "worst case)" in res.stdout and "audit: ade: pgd: attack_metric_adv" not in res.stdout


def test_one_doctored_audit_record_fails_naming_its_scenario(audited):
    import pandas as pd

    tmp, bench = audited
    dest = _doctored(tmp, "audit_record", lambda card: None, "res_audit")
    path = next((dest / "runs").glob("audit-records-*.parquet"))
    rec = pd.read_parquet(path)
    worst = rec[(rec["objective"] == "ade") & (rec["member"] == "worst")]
    sid = str(worst.loc[worst["winner"] != "pgd", "scenario_id"].iloc[0])  # the worst case stays as it was
    row = rec.index[(rec["objective"] == "ade") & (rec["member"] == "pgd") & (rec["scenario_id"] == sid)]
    rec.loc[row, "attack_metric_adv"] = 0.0
    rec.to_parquet(path, index=False)
    _rehash(dest / "runs")
    res = bench("verify", str(dest / CARD), "--quiet", ok=False)
    assert res.returncode == 1
    fails = _fails(res)
    assert any(ln.startswith("seed 0, none: audit: ade: pgd: attack_metric_adv, ") and f"worst {sid})" in ln
               for ln in fails), fails
    # its mean is no longer the audit's either
    assert any(ln.startswith("seed 0, none: audit: ade: pgd: attacked = its records'") for ln in fails), fails


def test_an_audit_without_its_records_or_its_weights_fails(audited):
    tmp, bench = audited
    dest = _doctored(tmp, "audit_no_records", lambda card: None, "res_audit")
    _rehash(dest / "runs", drop=tuple(p.name for p in (dest / "runs").glob("audit-records-*.parquet")))
    res = bench("verify", str(dest / CARD), "--quiet", ok=False)
    assert res.returncode == 1
    assert any("its per-scenario records in the export" in ln and "missing" in ln for ln in _fails(res)), res.stdout
    dest = _doctored(tmp, "audit_no_weights", lambda card: None, "res_audit")
    shutil.rmtree(dest / "weights")
    res = bench("verify", str(dest / CARD), "--quiet", ok=False)
    assert res.returncode == 1 and any("audit: weights" in ln and "an audited model ships its weights" in ln
                                       for ln in _fails(res)), res.stdout
