"""`bench matrix`: the grid, resumption (finished reused, failed rerun, dead detected by its lock,
live left alone), a real SIGKILL mid-way, and the same numbers from every executor."""

from __future__ import annotations

import math

import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

import _tracking_fixture
from trajrobust import matrix as M
from trajrobust import store
from trajrobust.store import queries as store_queries

TESTS = Path(__file__).resolve().parent
DS = "tiny-tracking"
DEFENSES = ["original", "test-smoothing", "standard-at", "ssat-benign", "ssat"]
TRAIN = ["ade", "lateral"]
GRID = 1 + 1 + 2 + 1 + 2  # original, test-smoothing, standard-at x2, ssat-benign, ssat x2
TIMING = ("seconds", "seconds_per_scenario", "wall_seconds", "train_seconds", "epoch_seconds")


def config(d: Path, uri: str, **kw) -> M.MatrixConfig:
    base = M.MatrixConfig(dataset=DS, defenses=list(DEFENSES), train_attacks=list(TRAIN),
                          test_attacks=["ade", "lateral", "longitudinal"], preset="tiny", seeds=[0],
                          cache_dir=d / "cache", tracking_uri=uri, progress=False)
    return replace(base, **kw)


def cell_runs(uri: str) -> list:
    uri = store.resolve_uri(uri)
    exps = store.experiments(uri)
    if DS not in exps:
        return []
    return [r for r in store_queries._search(uri, [exps[DS]], "tags.`trajrobust.kind` = 'cell'")]


def numbers(uri: str) -> dict[str, dict[str, float]]:
    """result key -> every schema metric except timings (of the FINISHED runs)."""
    out = {}
    for r in cell_runs(uri):
        if r.info.status == "FINISHED":
            out[r.data.tags["trajrobust.result_key"]] = {
                k: v for k, v in r.data.metrics.items() if k.rsplit("/", 1)[-1] not in TIMING}
    return out


# ---------------------------------------------------------------------------------------------
# The grid

def test_grid_expansion_and_dependency_order():
    cells = M.expand_grid(list(M.ALL_DEFENSES), list(M.PAPER_TRAIN_ATTACKS), [0, 1])
    assert len(cells) == 2 * (6 + 4 * 3)  # six defenses without a train attack, four trained under three
    assert M.Cell(0, "original", "none") in cells and M.Cell(1, "ssat", "longitudinal") in cells
    assert not any(c.defense == "test-smoothing" and c.train_attack != "none" for c in cells)
    assert len(set(cells)) == len(cells)
    assert M.level("original") == 0 and M.level("ssat-benign") == 1 and M.level("standard-at") == 1
    assert M.level("ssat") == M.level("mixup-ssat") == M.level("unsup-ssat") == 2
    assert M.closure("unsup-ssat") == ["original", "ssat-benign"]
    assert M.parse_seeds("0-2,5") == [0, 1, 2, 5] and M.parse_seeds("3") == [3]
    with pytest.raises(ValueError, match="not a seed"):
        M.parse_seeds("x")
    for typo in ("0,,1", "0,", ",1"):  # an empty item is a typo: refused, not dropped
        with pytest.raises(ValueError, match="empty item"):
            M.parse_seeds(typo)
    with pytest.raises(ValueError, match="empty defense name in 'original,,ssat'"):
        M.parse_list("original,,ssat", M.ALL_DEFENSES, "defense", list(M.ALL_DEFENSES))
    assert M.parse_list("all", M.ALL_DEFENSES, "defense", list(M.ALL_DEFENSES)) == list(M.ALL_DEFENSES)
    with pytest.raises(ValueError, match="unknown defense 'nope'"):
        M.parse_list("original,nope", M.ALL_DEFENSES, "defense", list(M.ALL_DEFENSES))


# ---------------------------------------------------------------------------------------------
# Sequential run and resumption

@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    torch.set_num_threads(1)
    d = tmp_path_factory.mktemp("seq")
    uri = _tracking_fixture.fresh_store(d)
    t0 = time.time()
    report = M.run_matrix(config(d, uri), echo=lambda s: None)
    return SimpleNamespace(dir=d, uri=uri, report=report, seconds=time.time() - t0, numbers=numbers(uri))


def test_sequential_runs_every_cell_once(seq):
    assert (seq.report.ran, seq.report.reused, seq.report.failed) == (GRID, 0, [])
    runs = cell_runs(seq.uri)
    keys = [r.data.tags["trajrobust.result_key"] for r in runs]
    assert len(runs) == GRID and len(set(keys)) == GRID
    assert all(r.info.status == "FINISHED" for r in runs)
    # the matrix invocation itself is recorded with its wall time and counts
    mruns = store.load_matrix_runs(seq.uri, [DS], "tiny")
    assert mruns[0]["v1/run/cells_ran"] == GRID and mruns[0]["v1/run/wall_seconds"] > 0


def test_rerun_reuses_and_a_failed_cell_runs_again(seq, capsys):
    from trajrobust.cli import main

    args = ["matrix", "--dataset", DS, "--preset", "tiny", "--defenses", ",".join(DEFENSES), "--train-attacks",
            ",".join(TRAIN), "--tracking-uri", seq.uri, "--cache-dir", str(seq.dir / "cache"), "--quiet"]
    assert main(args) == 0
    assert f"matrix: {GRID} cells: ran 0, reused {GRID}, failed 0" in capsys.readouterr().out
    victim = next(r for r in cell_runs(seq.uri) if r.data.params.get("defense") == "standard-at")
    store.client(store.resolve_uri(seq.uri)).set_terminated(victim.info.run_id, "FAILED")
    assert main(args) == 0
    assert f"ran 1, reused {GRID - 1}, failed 0" in capsys.readouterr().out
    same = [r for r in cell_runs(seq.uri)
            if r.data.tags["trajrobust.result_key"] == victim.data.tags["trajrobust.result_key"]]
    assert sorted(r.info.status for r in same) == ["FAILED", "FINISHED"]
    rerun = next(r for r in same if r.info.status == "FINISHED")
    for k, v in victim.data.metrics.items():  # the same model (cached, so no training logs) gives the same numbers
        if k.rsplit("/", 1)[-1] not in TIMING and not k.startswith("v1/train."):
            got = rerun.data.metrics[k]
            assert got == v or (math.isnan(got) and math.isnan(v)), k  # a rate nothing measured is NaN


HOLDER = """
import sys, time
from trajrobust.store import FileLock
lock = FileLock(sys.argv[1]); assert lock.acquire()
print("held", flush=True)
time.sleep(120)
"""


def test_a_live_running_cell_is_left_alone_and_a_dead_one_rerun(seq):
    mc = config(seq.dir, seq.uri, defenses=["standard-at"], train_attacks=["longitudinal"])
    uri = store.resolve_uri(seq.uri)
    exp = store.ensure_experiment(uri, DS)
    (cell,), _ = M.plan(mc, uri, exp)
    assert cell.status == "missing"
    lock = store.cell_lock_path(mc.cache_dir, DS, cell.result_key)
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(lock)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        # a run of another worker, alive: its lock is held (its heartbeat is an hour old: no matter)
        run_id = store.start_run(uri, exp, run_name="other worker", params={"result_key": cell.result_key},
                                 tags={"trajrobust.kind": "cell", "trajrobust.result_key": cell.result_key,
                                       "trajrobust.lock": str(lock), "trajrobust.host": os.uname().nodename,
                                       "trajrobust.heartbeat": f"{time.time() - 3600:.3f}"})
        report = M.run_matrix(mc, echo=lambda s: None)
        assert (report.ran, report.reused, report.busy) == (0, 0, 1)
        assert store.client(uri).get_run(run_id).info.status == "RUNNING"
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    report = M.run_matrix(mc, echo=lambda s: None)  # its worker is gone now
    assert (report.ran, report.reused, report.busy) == (1, 0, 0)
    old = store.client(uri).get_run(run_id)
    assert old.info.status == "KILLED" and "trajrobust.dead" in old.data.tags


@pytest.mark.slow
def test_tables_from_a_matrix(seq, tmp_path):
    from trajrobust.cli import main

    out = tmp_path / "out"
    assert main(["tables", "--out", str(out), "--tracking-uri", seq.uri, "--bootstrap", "50", "--allow-dirty"]) == 0
    for n in range(1, 6):
        assert (out / f"table{n}.md").exists() and (out / f"table{n}.csv").exists()
    assert (out / "fig2.png").exists() and (out / "fig3.png").exists() and (out / "leaderboard.html").exists()
    orig = next(r for r in cell_runs(seq.uri) if r.data.params.get("defense") == "original")
    t2 = (out / "table2.csv").read_text().splitlines()
    row = next(ln for ln in t2 if ln.startswith("table2,tiny-tracking,Original,original,none,lateral,"))
    assert float(row.split(",")[9]) == pytest.approx(orig.data.metrics["v1/lateral/lateral"], abs=1e-6)
    # Train-time smoothing was not in this grid: missing, not filled in
    assert "| Train-time Smo. | — | — | — | — |" in (out / "table2.md").read_text()
    f2 = (out / "fig2.csv").read_text()
    assert ",ade,0," in f2 and ",lateral,0," in f2
    import json

    meta = json.loads((out / "meta.json").read_text())
    worked = [m for m in meta["matrix_runs"] if m["ran"]]
    assert worked and meta["wall_seconds"] == pytest.approx(sum(m["wall_seconds"] for m in worked))
    assert meta["wall_seconds"] >= seq.report.wall_seconds - 1e-6  # reruns that only reused add nothing


# ---------------------------------------------------------------------------------------------
# Executors give the same numbers

def same_numbers(a: dict, b: dict) -> bool:
    """Equal metric dicts, a NaN (a rate nothing measured) equal to a NaN."""
    return a.keys() == b.keys() and all(a[k] == b[k] or (math.isnan(a[k]) and math.isnan(b[k])) for k in a)


@pytest.mark.slow
def test_process_executor_gives_the_same_numbers(seq, tmp_path):
    uri = _tracking_fixture.fresh_store(tmp_path)
    t0 = time.time()
    report = M.run_matrix(config(tmp_path, uri, executor="process", jobs=2), echo=lambda s: None)
    seconds = time.time() - t0
    assert (report.ran, report.failed) == (GRID, [])
    got = numbers(uri)
    assert set(got) <= set(seq.numbers) and len(got) == GRID
    for key, metrics in got.items():
        assert same_numbers(metrics, seq.numbers[key]), key
    print(f"tiny grid of {GRID} cells: sequential {seq.seconds:.1f}s, process --jobs 2 {seconds:.1f}s")


@pytest.mark.slow
def test_submitit_local_fallback_runs_the_grid(seq, tmp_path):
    pytest.importorskip("submitit", reason="submitit is not installed (pip install 'trajrobust[cluster]')")
    uri = _tracking_fixture.fresh_store(tmp_path)
    notes = []
    mc = config(tmp_path, uri, executor="submitit", jobs=2, defenses=["original", "test-smoothing"])
    report = M.run_matrix(mc, echo=notes.append)
    assert (report.ran, report.failed) == (2, []), report.failed
    assert any("no Slurm" in n for n in notes)
    for key, metrics in numbers(uri).items():
        assert same_numbers(metrics, seq.numbers[key]), key


# ---------------------------------------------------------------------------------------------
# A real SIGKILL mid-way

RUN_BENCH = ("import sys; sys.path.insert(0, sys.argv.pop(1)); import _tracking_fixture; "
             "from trajrobust.cli import main; sys.exit(main(sys.argv[1:]))")


@pytest.mark.slow
def test_sigkill_mid_matrix_then_rerun_completes_without_duplicates(tmp_path):
    uri = _tracking_fixture.fresh_store(tmp_path)
    args = ["matrix", "--dataset", DS, "--preset", "tiny", "--defenses", ",".join(DEFENSES), "--train-attacks",
            ",".join(TRAIN), "--tracking-uri", uri, "--cache-dir", str(tmp_path / "cache"), "--quiet"]
    env = {**os.environ, "TRAJROBUST_HEARTBEAT_S": "1"}
    proc = subprocess.Popen([sys.executable, "-c", RUN_BENCH, str(TESTS), *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.time() + 120
    killed_while = None
    try:
        while time.time() < deadline and proc.poll() is None:
            runs = cell_runs(uri)
            finished = [r for r in runs if r.info.status == "FINISHED"]
            running = [r for r in runs if r.info.status == "RUNNING"]
            if len(finished) >= 2 and running:
                os.killpg(proc.pid, signal.SIGKILL)
                killed_while = running[0].info.run_id
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None and killed_while is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    out = proc.stdout.read().decode()
    assert killed_while is not None, f"the matrix was not caught mid-way (rc {proc.returncode}):\n{out[-2000:]}"
    assert proc.returncode == -signal.SIGKILL
    before = {r.data.tags["trajrobust.result_key"] for r in cell_runs(uri) if r.info.status == "FINISHED"}
    assert 2 <= len(before) < GRID

    # the rerun, as a user would: the same command
    rerun = subprocess.run([sys.executable, "-c", RUN_BENCH, str(TESTS), *args], capture_output=True, text=True,
                           timeout=300)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert f"ran {GRID - len(before)}, reused {len(before)}, failed 0" in rerun.stdout
    runs = cell_runs(uri)
    finished = [r.data.tags["trajrobust.result_key"] for r in runs if r.info.status == "FINISHED"]
    mc = config(tmp_path, uri)
    planned, _ = M.plan(mc, store.resolve_uri(uri), store.ensure_experiment(uri, DS))
    assert sorted(finished) == sorted(p.result_key for p in planned)  # none lost, none twice
    c = store.client(store.resolve_uri(uri))
    dead = c.get_run(killed_while)
    assert dead.info.status == "KILLED" and "trajrobust.dead" in dead.data.tags
    # the killed invocation is recorded as such; the rerun as finished, with its counts
    mruns = store_queries._search(store.resolve_uri(uri), [store.experiments(uri)[DS]], "tags.`trajrobust.kind` = 'matrix'")
    assert sorted(r.info.status for r in mruns) == ["FINISHED", "KILLED"]
    fin = next(r for r in mruns if r.info.status == "FINISHED")
    assert fin.data.metrics["v1/run/cells_reused"] == len(before)
    assert "INFO" not in rerun.stderr  # MLflow stays quiet


def test_the_mlflow_ui_sees_model_training_nested_cells_and_their_source(seq):
    c = store.client(seq.uri)
    exp = c.get_experiment_by_name(store.experiment_name(DS))
    assert exp.tags.get("mlflow.experimentKind") == "custom_model_development"
    matrix_ids = {m["run_id"] for m in store.load_matrix_runs(seq.uri, [DS], "tiny")}
    for r in cell_runs(seq.uri):
        t = r.data.tags
        if r.info.status != "FINISHED":  # a run a test made by hand as another worker's
            continue
        assert t["mlflow.parentRunId"] in matrix_ids  # nested under the bench matrix run that ran it
        assert t["mlflow.source.name"] == "bench"
        assert t.get("mlflow.source.git.commit", "") == t.get("trajrobust.git_commit", "")
        assert r.data.params["defense"] in t["mlflow.note.content"]
        assert r.info.run_name.startswith(f"{r.data.params['defense']}/") and " tiny " in r.info.run_name
        splits = {i.dataset.name: i for i in r.inputs.dataset_inputs}  # the UI's Dataset column
        assert set(splits) == {f"{DS}-train", f"{DS}-val", f"{DS}-test"}
        assert {t.value for i in splits.values() for t in i.tags if t.key == "mlflow.data.context"} == {"train", "val", "test"}


def test_auto_executor_is_one_worker_per_threads_cores_on_a_cpu(monkeypatch):
    from trajrobust.matrix import MatrixConfig, resolve_executor

    monkeypatch.setattr("os.cpu_count", lambda: 4)
    r = resolve_executor(MatrixConfig(), threads=1, n_tasks=10)
    assert (r.executor, r.jobs) == ("process", 4)
    assert (resolve_executor(MatrixConfig(), threads=2, n_tasks=10).jobs) == 2
    assert resolve_executor(MatrixConfig(), threads=4, n_tasks=10).executor == "sequential"
    assert resolve_executor(MatrixConfig(), threads=1, n_tasks=1).executor == "sequential"
    assert resolve_executor(MatrixConfig(device="cuda"), threads=1, n_tasks=10).executor == "sequential"
    assert resolve_executor(MatrixConfig(jobs=3), threads=1, n_tasks=10).jobs == 3
    assert resolve_executor(MatrixConfig(executor="sequential"), threads=1, n_tasks=10).jobs == 1


@pytest.mark.slow
def test_two_smoke_matrices_started_together_on_a_fresh_store_and_cache_run_every_cell_once(tmp_path):
    uri = f"sqlite:///{tmp_path / 'fresh' / 'mlflow.db'}"  # not created yet: both commands race to create it
    args = ["matrix", "--dataset", "synthetic", "--preset", "smoke", "--tracking-uri", uri,
            "--cache-dir", str(tmp_path / "cache"), "--quiet"]
    procs = [subprocess.Popen([sys.executable, "-c", RUN_BENCH, str(TESTS), *args], stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=900)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], "\n---\n".join(o[-3000:] for o in outs)
    exp = store.experiments(store.resolve_uri(uri))["synthetic"]
    runs = store_queries._search(store.resolve_uri(uri), [exp], "tags.`trajrobust.kind` = 'cell'")
    finished = [r.data.tags["trajrobust.result_key"] for r in runs if r.info.status == "FINISHED"]
    mc = M.MatrixConfig(dataset="synthetic", defenses=list(M.ALL_DEFENSES), train_attacks=list(M.PAPER_TRAIN_ATTACKS),
                        test_attacks=["ade", "lateral", "longitudinal"], preset="smoke", seeds=[0],
                        cache_dir=tmp_path / "cache", tracking_uri=uri, progress=False)
    planned, _ = M.plan(mc, store.resolve_uri(uri), exp)
    assert len(planned) == 18 and sorted(finished) == sorted(p.result_key for p in planned)  # every cell, once
    assert not any("Traceback" in o for o in outs)
