"""Certified bounds in the reports (docs/CERTIFIED.md, "Where the numbers appear"), on a smoke store
with one `bench run` and one `bench certify` of Original: the certified table, the card's block and
the leaderboard's and site's column; the export rebuilt byte for byte, merged, and a report without
certify runs as without them; two certify runs of one model an error naming both; `bench verify`
passing the untouched card with its bounds certified again, and failing, naming it, a bound
doctored on the card, a doctored record, missing records and missing weights."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pandas as pd
import pytest
from _bench_subprocess import smoke_args
from export_helpers import rehash

from trajrobust.report import writers as RW
from trajrobust.store.source import ExportSource

CARD = Path("leaderboard") / "synthetic" / "smoke" / "original.json"
COLUMN = "Certified ADE bound, l2 r = 0.5 m (m)"


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """(folder, store URI, the results folder written from it, the certify run's certify.json)."""
    from trajrobust.cli import main

    tmp = tmp_path_factory.mktemp("certified")
    uri, common = smoke_args(tmp)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TRAJROBUST_CACHE", str(tmp / "cache"))  # where the tables find the weights they ship
        assert main(["run", *common, "--test-attack", "all"]) == 0  # a robust error: the card has its seed
        # N = 128 bounds r = 0.5 m at sigma 0.5 m but not r = 1 m: a finite bound and an infinite one
        assert main(["certify", *common, "--samples", "128", "--scenarios", "5", "--radii", "0.1,0.5,1",
                     "--out", str(tmp / "cert")]) == 0
        RW.write_all(tmp / "res", tracking_uri=uri, preset="smoke", bootstrap=20, allow_dirty=True, export_runs=True,
                     ship_weights=[0])
    return tmp, uri, tmp / "res", json.loads((tmp / "cert" / "certify.json").read_text())


def _copy(store, name: str, change=None) -> Path:
    """A copy of the results folder whose card ``change`` edits."""
    tmp, _, res, _ = store
    dest = tmp / name
    shutil.copytree(res, dest)
    if change is not None:
        card = json.loads((dest / CARD).read_text())
        change(card)
        (dest / CARD).write_text(json.dumps(card))
    return dest


def _failed(checks) -> list[str]:
    return [c.number for c in checks if not c.ok]


def test_a_certify_run_gives_the_table_the_card_block_and_the_site_column(store):
    from trajrobust.report.site import load_cards, render_site

    _, _, res, doc = store
    card = json.loads((res / CARD).read_text())
    block = card["certified"]
    assert block["seeds"] == [0] and block["train_attacks"] == ["none"] and block["samples"] == 128
    assert (block["sigma_m"], block["alpha"], block["scenarios"]) == (0.5, 0.001, 5)
    for r in ("0.1", "0.5"):  # the run's own numbers, mean over its scenarios
        assert block["radii"][r]["ade_upper"] == pytest.approx(doc["radii"][r]["ade_upper"], abs=1e-6)
        assert block["radii"][r]["per_seed"] == {"0": block["radii"][r]["ade_upper"]}
        assert block["radii"][r]["certified_within"] == pytest.approx(doc["radii"][r]["certified_within"])
    assert block["radii"]["1"]["ade_upper"] is None and block["radii"]["1"]["bounded_share"] < 1  # no finite bound
    assert block["benign_ade_base"]["mean"] == pytest.approx(doc["benign_ade_base"], abs=1e-6)
    # the table: the bound per radius, inf where it is not finite, the empirical attack beside it
    table = (res / "table_certified.md").read_text()
    row = next(ln for ln in table.splitlines() if ln.startswith("| Original |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[2] == f"{doc['radii']['0.1']['ade_upper']:.2f}" and cells[6] == "inf"
    assert cells[-1] == f"{card['metrics']['ade_attack']['mean']:.2f}"  # Table 2's ADE attack cell
    assert "sqrt(T) = 4.47 m" in table and "| Standard AT | — |" in table  # Table 2's rows, uncertified ones too
    csv = pd.read_csv(res / "table_certified.csv")
    mine = csv[(csv["defense"] == "original") & (csv["metric"] == "ade_upper")].set_index("test_attack")["mean"]
    assert float(mine["r0.5"]) == pytest.approx(block["radii"]["0.5"]["ade_upper"]) and float(mine["r1"]) == math.inf
    assert (res / "fig_certified.png").read_bytes()[:4] == b"\x89PNG"
    # the leaderboard's column (which radius, in its header) and the site's
    board = (res / "leaderboard.md").read_text()
    header = next(ln for ln in board.splitlines() if ln.startswith("| Rank |")).split(" | ")
    line = next(ln for ln in board.splitlines() if "| Original |" in ln).split(" | ")
    assert line[header.index(COLUMN)] == f"{block['radii']['0.5']['ade_upper']:.2f}"
    page = render_site(load_cards(res, check=False))
    assert COLUMN in page and f'"certified": {block["radii"]["0.5"]["ade_upper"]}' in page


def test_a_report_without_certify_runs_is_as_without_them(store, tmp_path):
    """Its certify run left out: no certified table or figure, null blocks, an export without certify
    files (every other file the same bytes) that rebuilds byte for byte."""
    from trajrobust.report.compare import compare_exact

    _, uri, res, _ = store
    run_id = json.loads((res / "runs" / "certified.json").read_text())[0]["run_id"]
    plain = tmp_path / "plain"
    RW.write_all(plain, tracking_uri=uri, preset="smoke", bootstrap=20, allow_dirty=True, export_runs=True,
                 exclude_runs=[run_id])
    assert json.loads((plain / CARD).read_text())["certified"] is None
    assert not any((plain / n).exists() for n in ("table_certified.md", "table_certified.csv", "fig_certified.png"))
    manifest = json.loads((plain / "runs" / "manifest.json").read_text())
    assert "certify_records" not in manifest and "certified.json" not in manifest["files"]
    assert sorted(p.name for p in (res / "runs").iterdir() if not p.name.startswith("certif")) == \
        sorted(p.name for p in (plain / "runs").iterdir())
    same = [p.name for p in (plain / "runs").iterdir() if p.name != "manifest.json"]
    assert all((plain / "runs" / n).read_bytes() == (res / "runs" / n).read_bytes() for n in same)
    RW.write_all(tmp_path / "again", source=ExportSource(plain / "runs"), preset="smoke", bootstrap=20,
                 allow_dirty=True)
    assert compare_exact(plain, tmp_path / "again") == []


def test_the_export_rebuilds_byte_for_byte_and_merges(store, tmp_path):
    from trajrobust.report.compare import compare_exact
    from trajrobust.report.load import load_report_data
    from trajrobust.store.merged import MergedSource

    _, _, res, _ = store
    again = tmp_path / "again"
    RW.write_all(again, source=ExportSource(res / "runs"), preset="smoke", bootstrap=20, allow_dirty=True,
                 export_runs=True)
    assert compare_exact(res, again) == []
    for name in ("certified.json", "certify-records-0.parquet"):  # exported again from the export: the same
        assert (again / "runs" / name).read_bytes() == (res / "runs" / name).read_bytes()
    shutil.copytree(res / "runs", tmp_path / "same")  # a submission holding the folder's runs again
    data = load_report_data(None, ["synthetic"], "smoke", source=MergedSource([res / "runs", tmp_path / "same"]))
    assert len(data.certified) == 1
    assert data.source.certify_records(data.certified[0]["run_id"]).equals(
        ExportSource(res / "runs").certify_records(data.certified[0]["run_id"]))


def test_two_certify_runs_of_one_model_are_an_error_naming_both(store):
    from trajrobust.report.load import DuplicateCellError, load_report_data

    _, _, res, _ = store

    class Twice(ExportSource):
        def certified(self, datasets, preset):
            docs = super().certified(datasets, preset)
            return docs + [{**docs[0], "run_id": "f" * 32}]

    first = ExportSource(res / "runs").certified(None, "smoke")[0]["run_id"]
    with pytest.raises(DuplicateCellError, match=f"{first}.*{'f' * 32}|{'f' * 32}.*{first}") as err:
        load_report_data(None, ["synthetic"], "smoke", source=Twice(res / "runs"))
    assert "certify runs" in str(err.value) and "--exclude-run" in str(err.value)
    data = load_report_data(None, ["synthetic"], "smoke", source=Twice(res / "runs"), exclude_runs=["f" * 32])
    assert [d["run_id"] for d in data.certified] == [first]


def test_verify_passes_the_untouched_card_with_its_bounds_certified_again(store, capsys):
    from trajrobust.cli import main

    tmp, _, res, _ = store
    assert main(["verify", str(res / CARD), "--quiet", "--all-rows", "--cache-dir", str(tmp / "cache")]) == 0
    out = capsys.readouterr().out
    assert "PASS" in out and "FAIL" not in out
    for row in ("seed 0, none: certified: its summary per radius and benign ADEs = its 15 records'",
                "the card's certified bounds (every radius, per seed, settings, runs) = the report's",
                "seed 0, none: certified: its logged evaluation budget is the configuration's",
                "seed 0, none: certified: r 0.1 m: its records are the configuration's 5 scenarios",
                "seed 0, none: certified: r 0.5 m: ade_upper, 5 scenarios",
                "seed 0, none: certified: r 1 m: ade_upper, 5 scenarios",  # infinite on both sides: equal
                "seed 0, none: certified: r 0.5 m: lateral_lower, ", "seed 0, none: certified: r 0.1 m: base_ade, "):
        assert row in out, row


def test_a_bound_doctored_on_the_card_fails_naming_it(store):
    from trajrobust import verify as V
    from trajrobust.report.cards import read_card

    def lower(card):
        card["certified"]["radii"]["0.1"]["ade_upper"] -= 0.5
        card["certified"]["radii"]["0.1"]["per_seed"]["0"] -= 0.5

    dest = _copy(store, "doctored_card", lower)
    entry = read_card(dest / CARD)
    for checks in (V.check_card_numbers(entry, dest / "runs"), V.check_certified(entry, dest / "runs")):
        assert sorted(f.split(" = ")[0] for f in _failed(checks)) == ["certified.radii.0.1.ade_upper",
                                                                      "certified.radii.0.1.per_seed.0"]


def test_a_doctored_record_fails_naming_its_scenario(store):
    from trajrobust import verify as V
    from trajrobust.report.cards import read_card

    tmp = store[0]
    dest = _copy(store, "doctored_record")
    path = dest / "runs" / "certify-records-0.parquet"
    rec = pd.read_parquet(path)
    row = rec.index[rec["radius_m"] == 0.1][2]
    sid = str(rec.loc[row, "scenario_id"])
    rec.loc[row, "ade_upper"] -= 1.0  # still above 2 m: its certified_within flag is still the bound's
    rec.to_parquet(path, index=False)
    rehash(dest / "runs")
    entry = read_card(dest / CARD)
    failed = _failed(V.check_certified(entry, dest / "runs"))
    # the run's logged mean is not its records', and so neither is the card's
    assert failed == ["seed 0, none: certified: radii.0.1.ade_upper = its records'",
                      "certified.radii.0.1.ade_upper = the report's, from the certify records",
                      "certified.radii.0.1.per_seed.0 = the report's, from the certify records"], failed
    checks = V.reevaluate_certified(entry, V.Layout.of(dest / CARD), seeds=None, sample=8, cache_dir=tmp / "cache",
                                    device="cpu", progress=False)
    failed = _failed(checks)
    assert failed == [f"seed 0, none: certified: r 0.1 m: ade_upper, 5 scenarios (mean; worst {sid})"], failed


def test_missing_certify_records_or_weights_fail_naming_them(store):
    from trajrobust import verify as V
    from trajrobust.report.cards import read_card

    tmp = store[0]
    dest = _copy(store, "no_records")
    rehash(dest / "runs", drop=("certify-records-0.parquet",))
    failed = _failed(V.check_certified(read_card(dest / CARD), dest / "runs"))
    assert len(failed) == 1 and "its per-scenario records in the export ('certify_records'" in failed[0], failed
    dest = _copy(store, "no_weights")
    shutil.rmtree(dest / "weights")
    checks = V.reevaluate_certified(read_card(dest / CARD), V.Layout.of(dest / CARD), seeds=None, sample=8,
                                    cache_dir=tmp / "cache", device="cpu", progress=False)
    assert [c.number for c in checks if not c.ok] == [
        "seed 0, none: certified: weights "
        f"{json.loads((dest / CARD).read_text())['card']['models'][0]['model_key']}.safetensors "
        "(a certified model ships its weights)"]


def test_the_committed_models_pass_the_soundness_check_their_folder_records():
    """results/*/soundness_check.json: bench certify --check-scenarios on the committed seed-0 models.
    No attacked smoothed output left its certified box beyond what the confidence level allows, and
    the bounds checked are the committed ones (the same keyed noise gives the same bound)."""
    import json
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "results"
    files = sorted(root.glob("*/soundness_check.json"))
    assert files, "no committed soundness check"
    for path in files:
        doc = json.loads(path.read_text())
        committed = {f"{c['defense']}-{c['train_attack']}-s{c['seed']}": c["doc"]["radii"]["0.5"]["ade_upper"]
                     for c in json.loads((path.parent / "runs" / "certified.json").read_text())}
        assert set(doc["models"]) == set(committed), f"{path}: not every certified model was checked"
        for cell, m in doc["models"].items():
            assert m["certified_ade_upper_r0.5_m"] == pytest.approx(committed[cell], abs=1e-3), f"{path}: {cell}"
            assert {c["radius_m"] for c in m["checks"]} >= {0.1, 0.25, 0.5, 1.0}
            for c in m["checks"]:
                assert c["scenarios"] > 0
                assert c["confident_violations"] <= c["allowed"], f"{path}: {cell} r={c['radius_m']}"
                assert c["metric_violations"] <= c["allowed"], f"{path}: {cell} r={c['radius_m']}"
