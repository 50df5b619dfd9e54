"""MLflow tracking: the metric schema, what one logged run holds, and how a running cell's
liveness is read from its lock and heartbeat."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import _tracking_fixture
from trajrobust.store import schema as S
from trajrobust import store
from trajrobust.store import connection as store_connection


# ---------------------------------------------------------------------------------------------
# Schema

def test_metric_names_are_versioned_and_parse_back():
    assert S.attack_metric("lateral", "lateral") == "v1/lateral/lateral"
    assert S.attack_metric("ade", "ade", benign=True) == "v1/ade/benign_ade"
    assert S.benign_metric("ade") == "v1/benign/ade" == S.benign_metric("ade", "all")
    assert S.benign_metric("miss", "lane change") == "v1/benign.lane change/miss"
    assert S.benign_metric("ade", "left/turn") == "v1/benign.left_turn/ade"  # '/' would add a level
    assert S.train_metric("ssat-ade", "val_ade") == "v1/train.ssat-ade/val_ade"
    assert S.table_value_metric("longitudinal") == "v1/longitudinal/longitudinal"
    assert S.table_benign_metric("ade") == "v1/ade/benign_ade"
    m = S.parse("v1/lateral-left/success_rate")
    assert (m.schema, m.scope, m.name) == ("v1", "lateral-left", "success_rate")
    with pytest.raises(ValueError, match="clashes"):
        S.attack_metric("benign", "ade")
    with pytest.raises(ValueError, match="not a trajrobust metric"):
        S.parse("ade")


def test_step_metrics_skip_labels_and_keep_epochs():
    log = [{"stage": "benign", "epoch": 0, "train_total": 2.0, "val_ade": 3.0},
           {"stage": "benign", "epoch": 1, "train_total": 1.5, "val_ade": 2.5, "note": "x", "flag": True}]
    got = S.step_metrics(log)
    assert ("v1/train.benign/train_total", 1.5, 1) in got and ("v1/train.benign/val_ade", 3.0, 0) in got
    assert len(got) == 4  # strings and booleans are not metrics


def test_export_subset_is_the_same_scenarios_whatever_the_row_order():
    ids = np.array([f"s{i:02d}" for i in range(20)])
    a = {"scenario_id": ids, "hist": np.arange(20.0)[:, None, None] * np.ones((20, 3, 2)), "theta": np.arange(20.0),
         "dt": np.array(0.1)}
    perm = np.random.default_rng(3).permutation(20)
    b = {"scenario_id": ids[perm], "hist": a["hist"][perm], "theta": a["theta"][perm], "dt": a["dt"]}
    sa, sb = store.export_subset(a), store.export_subset(b)
    assert len(sa["scenario_id"]) == S.EXPORT_SCENARIOS
    assert list(sa["scenario_id"]) == list(sb["scenario_id"]) == sorted(sa["scenario_id"])
    np.testing.assert_array_equal(sa["hist"], sb["hist"])
    assert sa["dt"].shape == ()


# ---------------------------------------------------------------------------------------------
# One logged run

@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    torch.set_num_threads(1)
    from trajrobust.runner import RunConfig, Runner

    d = tmp_path_factory.mktemp("tracking")
    uri = _tracking_fixture.fresh_store(d)
    runner = Runner(RunConfig(dataset="tiny-tracking", preset="tiny", cache_dir=d / "cache", progress=False,
                              defense="original", test_attacks=["ade", "lateral"]))
    result = runner.run()
    run_id = store.log_run(result, tracking_uri=uri, epoch_log=runner.epoch_log)
    return SimpleNamespace(uri=uri, result=result, run_id=run_id, epoch_log=list(runner.epoch_log), dir=d)


def test_a_run_holds_params_metrics_and_tags(logged):
    c = store.client(store.resolve_uri(logged.uri))
    run = c.get_run(logged.run_id)
    res = logged.result
    assert run.info.status == "FINISHED"
    assert c.get_experiment(run.info.experiment_id).name == "trajrobust-tiny-tracking"
    p = run.data.params
    assert p["dataset"] == "tiny-tracking" and p["defense"] == "original" and p["train_attack"] == "none"
    assert p["preset"] == "tiny" and p["seed"] == "0" and p["test_attacks"] == "ade,lateral"
    assert p["result_key"] == res.result_key and p["model_key"] == res.model_key
    assert int(p["num_parameters"]) == res.num_parameters > 0
    m = run.data.metrics
    assert m["v1/ade/ade"] == pytest.approx(res.attacks["ade"]["ade_adv"])
    assert m["v1/lateral/lateral"] == pytest.approx(res.attacks["lateral"]["lateral_adv"])
    assert m["v1/lateral/benign_lateral"] == pytest.approx(res.attacks["lateral"]["lateral_benign"])
    assert m["v1/ade/success_rate"] == pytest.approx(res.attacks["ade"]["success_rate"])
    assert m["v1/ade/min_ade"] == pytest.approx(res.attacks["ade"]["min_ade_adv"])
    assert m["v1/ade/miss"] == pytest.approx(res.attacks["ade"]["miss_adv"])
    assert m["v1/ade/seconds"] > 0 and m["v1/ade/scenarios"] == res.attacks["ade"]["scenarios"]
    rec = res.records[res.records["attack"] == "lateral"]
    assert m["v1/lateral/attack_metric"] == pytest.approx(rec["attack_metric_adv"].mean())
    assert m["v1/benign/ade"] == pytest.approx(res.benign["all"]["ade"])
    assert m["v1/benign.curve/ade"] == pytest.approx(res.benign["curve"]["ade"])
    assert m["v1/benign.straight/scenarios"] == res.benign["straight"]["scenarios"]
    assert m["v1/run/wall_seconds"] == pytest.approx(res.wall_seconds)
    assert "v1/fde/ade" not in m  # only the attacks it was tested on
    t = run.data.tags
    assert t["trajrobust.kind"] == "cell" and t["trajrobust.metric_schema"] == "v1"
    assert t["trajrobust.result_key"] == res.result_key
    assert t["trajrobust.torch_version"] == torch.__version__ and t["trajrobust.version"]
    assert t["trajrobust.device"] == "cpu"
    assert t["trajrobust.plugin.dataset.tiny-tracking"] == "built-in"
    assert t["trajrobust.plugin.defense.original"] == "built-in"
    assert t["trajrobust.plugin.attack.lateral"] == "built-in"
    if (Path(store.__file__).resolve().parents[2] / ".git").exists():
        assert len(t["trajrobust.git_commit"]) == 40


def test_epoch_logs_are_step_metrics(logged):
    c = store.client(store.resolve_uri(logged.uri))
    stages = {row["stage"] for row in logged.epoch_log}
    assert stages, "the original model was trained here, so there is an epoch log"
    stage = sorted(stages)[0]
    rows = [r for r in logged.epoch_log if r["stage"] == stage]
    hist = c.get_metric_history(logged.run_id, S.train_metric(stage, "train_total"))
    assert [h.step for h in hist] == [r["epoch"] for r in rows]
    assert [h.value for h in hist] == pytest.approx([r["train_total"] for r in rows])


def test_artifacts_config_records_and_exports(logged, tmp_path):
    c = store.client(store.resolve_uri(logged.uri))
    names = {f.path for f in c.list_artifacts(logged.run_id)}
    assert {"config.json", "records.parquet", "epoch_log.json", "exports"} <= names
    cfg = json.loads(Path(c.download_artifacts(logged.run_id, "config.json", str(tmp_path))).read_text())
    assert cfg["run_config"]["defense"] == "original" and cfg["run_config"]["train_attack"] == "none"
    assert cfg["spec"]["preset"]["name"] == "tiny" and cfg["result_key"] == logged.result.result_key
    rec = store.download_records(logged.uri, logged.run_id)
    orig = logged.result.records
    assert list(rec.columns) == list(orig.columns) and len(rec) == len(orig)
    for col in orig.columns:  # parquet turns a bool column with gaps (benign rows) into None, not NaN
        a = rec[col].astype(object).where(rec[col].notna(), None)
        b = orig[col].astype(object).where(orig[col].notna(), None)
        assert a.tolist() == b.tolist(), col
    assert {"theta", "effective_deviation_m", "iterations", "objective", "success"} <= set(rec.columns)
    ex = store.download_export(logged.uri, logged.run_id, "ade")
    n = min(S.EXPORT_SCENARIOS, len(logged.result.exports["ade"]["scenario_id"]))
    assert ex["hist"].shape == (n, 20, 2) and ex["pred_adv"].shape == (n, 30, 2)
    full = logged.result.exports["ade"]
    k = list(full["scenario_id"]).index(ex["scenario_id"][0])
    np.testing.assert_allclose(ex["adv_hist"][0], full["adv_hist"][k])
    assert store.download_export(logged.uri, logged.run_id, "longitudinal") is None


def test_the_run_that_trained_a_model_holds_its_weights_once(logged, tmp_path):
    from safetensors.torch import load_file

    from trajrobust.runner import RunConfig, Runner

    c = store.client(store.resolve_uri(logged.uri))
    key = logged.result.model_key
    assert [f.path for f in c.list_artifacts(logged.run_id, "models")] == [f"models/{key}"]
    got = Path(c.download_artifacts(logged.run_id, f"models/{key}/model.safetensors", str(tmp_path)))
    cached = logged.dir / "cache" / "models" / key / "model.safetensors"
    assert got.read_bytes() == cached.read_bytes()
    meta = Path(c.download_artifacts(logged.run_id, f"models/{key}/model.json", str(tmp_path)))
    assert set(load_file(str(got))) and json.loads(meta.read_text())["model_key"] == key
    # the same cell again loads the cached model: its run logs no weights
    again = Runner(RunConfig(dataset="tiny-tracking", preset="tiny", cache_dir=logged.dir / "cache", progress=False,
                             defense="original", test_attacks=["ade"])).run()
    assert again.trained_weights == {}
    rid = store.log_run(again, tracking_uri=logged.uri)
    assert c.list_artifacts(rid, "models") == []


def test_logging_is_quiet(tmp_path, capfd):
    """No MLflow/alembic INFO lines, even when the store is created."""
    uri = f"sqlite:///{tmp_path}/quiet.db"
    store.ensure_experiment(uri, "tiny-tracking")
    out = capfd.readouterr()
    assert "INFO" not in out.err + out.out and "alembic" not in out.err


def test_default_store_is_sqlite_in_the_working_directory(monkeypatch, tmp_path):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.chdir(tmp_path)
    assert store.resolve_uri(None) == f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert store.resolve_uri(None) == "http://127.0.0.1:5000"
    assert store.resolve_uri("sqlite:////abs/x.db") == "sqlite:////abs/x.db"


# ---------------------------------------------------------------------------------------------
# Liveness: a lock held by a live process, released by the kernel when it is killed

HOLDER = """
import sys, time
from trajrobust.store import FileLock
lock = FileLock(sys.argv[1]); assert lock.acquire()
print("held", flush=True)
time.sleep(120)
"""


def fake_run(lock: Path | None, host: str, beat: float) -> SimpleNamespace:
    tags = {"trajrobust.host": host, "trajrobust.heartbeat": f"{beat:.3f}"}
    if lock is not None:
        tags["trajrobust.lock"] = str(lock)
    return SimpleNamespace(data=SimpleNamespace(tags=tags), info=SimpleNamespace(start_time=beat * 1000))


def test_a_killed_lock_holder_is_dead_and_a_live_one_alive(tmp_path):
    import socket

    lock = tmp_path / "locks" / "cell.lock"
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(lock)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        old = time.time() - 3600  # an old heartbeat does not make a live lock holder dead
        assert store.lock_is_held(lock)
        assert store.run_is_alive(fake_run(lock, socket.gethostname(), old))
        assert not store.FileLock(lock).acquire(blocking=False)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert not store.lock_is_held(lock)
    # same host, lock free: dead, however fresh its last heartbeat was
    assert not store.run_is_alive(fake_run(lock, socket.gethostname(), time.time()))


def test_other_hosts_are_judged_by_their_heartbeat(tmp_path, monkeypatch):
    monkeypatch.setenv("TRAJROBUST_HEARTBEAT_STALE_S", "60")
    missing = tmp_path / "elsewhere.lock"  # another machine's cache dir, not visible here
    assert store.run_is_alive(fake_run(missing, "other-host", time.time() - 5))
    assert not store.run_is_alive(fake_run(missing, "other-host", time.time() - 120))
    assert not store.run_is_alive(fake_run(None, "other-host", time.time() - 120))


def test_heartbeat_refreshes_the_tag(tmp_path):
    uri = _tracking_fixture.fresh_store(tmp_path)
    exp = store.ensure_experiment(uri, "tiny-tracking")
    run_id = store.start_run(uri, exp, run_name="hb", params={}, tags={"trajrobust.heartbeat": "0"})
    with store.Heartbeat(uri, run_id, interval=0.1):
        time.sleep(0.6)
    beat = float(store.client(store.resolve_uri(uri)).get_run(run_id).data.tags["trajrobust.heartbeat"])
    assert time.time() - beat < 5


def test_model_lock_serialises_two_processes(tmp_path):
    """The per-model-key lock: a second process waits until the first releases it."""
    code = ("import sys, time\nfrom trajrobust.store import model_lock\n"
            "with model_lock(sys.argv[1], 'k'):\n    print(time.time(), flush=True)\n    time.sleep(1.0)\n"
            "    print(time.time(), flush=True)\n")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE, text=True)
             for _ in range(2)]
    spans = []
    for p in procs:
        out, _ = p.communicate(timeout=60)
        spans.append(tuple(float(x) for x in out.split()))
    (a0, a1), (b0, b1) = sorted(spans)
    assert b0 >= a1 - 1e-3  # no overlap


def test_a_split_logged_by_two_workers_at_once_is_retried_not_failed():
    # MLflow's log_inputs looks a dataset up and then inserts it: two workers logging the same split
    # at once make the slower one hit the unique index (seen in a 2-worker smoke matrix)
    calls = []

    def log_inputs():
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("(sqlite3.IntegrityError) UNIQUE constraint failed: datasets.experiment_id, "
                               "datasets.name, datasets.digest")
        return "ok"

    assert store_connection._retry(log_inputs, races=store.INSERT_RACES) == "ok" and len(calls) == 2
    calls.clear()
    with pytest.raises(RuntimeError, match="UNIQUE"):  # elsewhere a unique-index error is a real error
        store_connection._retry(log_inputs)


def test_training_epochs_reach_the_run_while_it_trains_and_once(logged):
    uri = store.resolve_uri(logged.uri)
    c = store.client(uri)
    exp = c.get_run(logged.run_id).info.experiment_id
    run_id = store.start_run(uri, exp, run_name="live", params={}, tags={})
    runner = SimpleNamespace(on_epoch=None)
    rows = [{"stage": "original", "epoch": e, "train_total": 3.0 - e, "val_ade": 2.0 - e / 10} for e in (1, 2)]
    name = S.train_metric("original", "train_total")
    with store.LiveMetrics(uri, run_id, runner) as live:
        runner.on_epoch(rows[0])
        assert [h.value for h in c.get_metric_history(run_id, name)] == [2.0]  # before the run ends
        runner.on_epoch(rows[1])
    assert runner.on_epoch is None and live.logged == 2
    store.finish_run(uri, run_id, logged.result, rows, steps_logged=live.logged)
    hist = c.get_metric_history(run_id, name)
    assert [(h.step, h.value) for h in hist] == [(1, 2.0), (2, 1.0)]  # not logged twice


def _started(uri: str) -> str:
    from trajrobust.store.session import start_run

    return start_run(uri, store.ensure_experiment(uri, "synthetic"), run_name="life", params={}, tags={})


def test_one_lifecycle_ends_every_run_finished_or_failed(tmp_path):
    """Issue 27: ``bench run``, the matrix and the audit end their runs through store.tracked. The
    work's result reaches ``finish``; an error in the work or in ``finish`` leaves the run FAILED
    (never RUNNING) and is raised again."""
    uri = store.resolve_uri(_tracking_fixture.fresh_store(tmp_path))
    c = store.client(uri)
    seen = []
    ok = _started(uri)
    assert store.tracked(uri, ok, lambda: 42, lambda r, logged: seen.append((r, logged))) == 42
    assert seen == [(42, 0)] and c.get_run(ok).info.status == "RUNNING"  # finish decides how it ends
    for where in ("work", "finish"):
        rid = _started(uri)

        def work():
            if where == "work":
                raise RuntimeError("broken work")
            return 1

        def finish(r, logged):
            raise RuntimeError("broken finish")

        with pytest.raises(RuntimeError, match=f"broken {where}"):
            store.tracked(uri, rid, work, finish)
        run = c.get_run(rid)
        assert run.info.status == "FAILED", where
        assert f"broken {where}" in run.data.tags["trajrobust.error"], where


def test_an_audit_run_exists_while_it_works_and_fails_with_it(tmp_path, monkeypatch):
    """The audit's run is created before its work (so the UI shows it running and its duration), and a
    failing audit leaves it FAILED."""
    uri = store.resolve_uri(_tracking_fixture.fresh_store(tmp_path))
    params = {"dataset": "synthetic", "preset": "smoke", "seed": "0", "defense": "original", "train_attack": "none"}
    rid = store.start_audit_run(uri, params)
    c = store.client(uri)
    assert c.get_run(rid).info.status == "RUNNING" and c.get_run(rid).data.tags["trajrobust.kind"] == "audit"

    def work():
        assert c.get_run(rid).info.status == "RUNNING"
        raise ValueError("audit broke")

    with pytest.raises(ValueError, match="audit broke"):
        store.tracked(uri, rid, work, lambda r, _: None)
    assert c.get_run(rid).info.status == "FAILED"
