"""``bench matrix``: plan the grid against the store, schedule its tasks, record the matrix run.

Resumption. Before anything runs, every cell is looked up in the store by its result run key
(:func:`trajrobust.runkey.run_key`, scope ``result``): FINISHED -> reused; FAILED -> run again;
RUNNING -> alive or dead by its lock and heartbeat (:func:`trajrobust.store.liveness.run_is_alive`),
dead ones are marked KILLED and run again, live ones are left to their worker. Trained models are
cached by model key and training resumes from its last epoch checkpoint, so a killed matrix
restarted with the same arguments loses nothing and redoes nothing finished.

A dependency missing from the grid and from the model cache is trained first as a training-only
task, so a model is never trained nested inside another cell's training (whose random state would
then differ between executors).
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from tqdm.auto import tqdm

from trajrobust import store
from trajrobust.matrix.config import MatrixConfig, _config_to_json, plugin_modules, run_config
from trajrobust.matrix.executors import _ProcessPool, _Sequential, _Submitit, resolve_executor
from trajrobust.matrix.grid import EXECUTORS, Cell, closure, expand_grid, level
from trajrobust.matrix.worker import Task, _runner
from trajrobust.progress import bar_disabled
from trajrobust.registry import ATTACKS, DATASETS, DEFENSES
from trajrobust.runkey import run_key
from trajrobust.store import schema as S
from trajrobust import cachepaths

# ---------------------------------------------------------------------------------------------
# The planner

@dataclass
class PlannedCell:
    cell: Cell
    result_key: str
    model_key: str
    status: str  # finished | running | dead | failed | missing
    run_id: str | None = None


@dataclass
class MatrixReport:
    cells: list[PlannedCell]
    ran: int = 0
    reused: int = 0
    failed: list[tuple[Cell, str]] = field(default_factory=list)
    busy: int = 0
    trained_dependencies: int = 0
    wall_seconds: float = 0.0
    run_id: str | None = None  # the matrix run in the store

    def summary(self) -> str:
        lines = [f"matrix: {len(self.cells)} cells: ran {self.ran}, reused {self.reused}, failed {len(self.failed)}"
                 + (f", left to other live workers {self.busy}" if self.busy else "")
                 + f" ({self.wall_seconds:.1f}s)"]
        for cell, err in self.failed:
            last = [ln for ln in err.strip().splitlines() if ln.strip()][-1:] or ["?"]
            lines.append(f"  failed {cell.name}: {last[0]}")
        return "\n".join(lines)


def plan(mc: MatrixConfig, uri: str, experiment_id: str) -> tuple[list[PlannedCell], dict[int, Any]]:
    """Keys and store status of every cell; the per-seed planning runners (splits loaded)."""

    threads = _threads(mc)
    runners = {seed: _runner(_config_to_json(run_config(mc, seed, threads))) for seed in mc.seeds}
    planned = []
    for cell in expand_grid(mc.defenses, mc.train_attacks, mc.seeds):
        spec = runners[cell.seed].spec(cell.defense, cell.train_attack)
        rk = run_key(spec, "result", ",".join(mc.test_attacks))
        runs = store.find_cell_runs(uri, experiment_id, rk)
        status = store.cell_status(uri, runs)
        fin = [r for r in runs if r.info.status == "FINISHED"]
        planned.append(PlannedCell(cell, rk, run_key(spec, "model"), status,
                                   store.latest(fin).info.run_id if fin else None))
    return planned, runners


def _threads(mc: MatrixConfig) -> int:
    from trajrobust.overrides import apply_overrides
    from trajrobust.presets import get_preset

    return int(mc.threads or apply_overrides(get_preset(mc.preset), list(mc.overrides)).torch_threads)


def _tasks(mc: MatrixConfig, planned: list[PlannedCell], runners: dict[int, Any], uri: str,
           experiment_id: str) -> list[Task]:
    """The cells to run, plus training-only tasks for dependencies neither in the grid nor cached."""

    todo = [p for p in planned if p.status in ("missing", "failed", "dead")]
    in_grid = {(p.cell.seed, p.cell.defense, p.cell.train_attack) for p in todo}
    used = sorted({d for p in todo for d in [p.cell.defense, *closure(p.cell.defense)]})
    attacks = sorted({*mc.test_attacks, *(p.cell.train_attack for p in todo if p.cell.train_attack != "none")})
    extra = dict(sys_path=[p for p in sys.path if p], plugins=plugin_modules(mc.dataset, used, attacks))
    config = {seed: _config_to_json(runners[seed].cfg) for seed in runners}
    tasks: list[Task] = []
    needed: set[tuple[int, str]] = set()
    for p in todo:
        tasks.append(Task("cell", p.cell.defense, p.cell.train_attack, p.cell.seed, config[p.cell.seed],
                          list(mc.test_attacks), uri, experiment_id, p.result_key, **extra))
        needed.update((p.cell.seed, d) for d in closure(p.cell.defense))
    for seed, dep in sorted(needed):
        if (seed, dep, "none") in in_grid:
            continue
        key = run_key(runners[seed].spec(dep, "none"), "model")
        if not cachepaths.model_weights(runners[seed].cache_dir, key).exists():
            tasks.append(Task("train", dep, "none", seed, config[seed], [], uri, experiment_id, "", **extra))
    # dependencies first; within a level training-only tasks first, then by seed and name
    return sorted(tasks, key=lambda t: (level(t.defense), t.mode != "train", t.seed, t.defense, t.train_attack))


def _provides(t: Task) -> tuple[int, str] | None:
    """The (seed, defense) model other cells start from that this task trains (defenses keyed
    with train attack ``none`` only)."""
    return (t.seed, t.defense) if t.train_attack == "none" else None


def _schedule(tasks: list[Task], executor: Any, done: Callable[[dict[str, Any]], None]) -> None:
    """Run ``tasks`` on ``executor`` as soon as the models they start from are trained.

    A task waits while a task that trains one of its dependencies (same seed) is pending or
    running, so a dependency is never trained nested inside another cell (whose random state
    would then depend on the executor), and independent cells run side by side.
    """
    pending = list(tasks)
    running: dict[Any, Task] = {}
    while pending or running:
        unfinished = {_provides(t) for t in pending} | {_provides(t) for t in running.values()}
        for t in list(pending):
            if len(running) >= executor.capacity:
                break
            if any((t.seed, d) in unfinished for d in closure(t.defense)):
                continue
            pending.remove(t)
            running[executor.submit(t)] = t
        if not running:  # cannot happen with a dependency DAG; guard against a stuck loop
            raise RuntimeError(f"bench matrix: no task can start; waiting: {[x.cell.name for x in pending]}")
        for handle, res in executor.wait_any(list(running)):
            running.pop(handle)
            done(res)


def run_matrix(mc: MatrixConfig, *, echo: Callable[[str], None] = print) -> MatrixReport:
    """Plan, run what is missing, and record the invocation in the store."""

    if mc.executor not in EXECUTORS:
        raise ValueError(f"unknown executor {mc.executor!r}; valid: {', '.join(EXECUTORS)}")
    DATASETS.entry(mc.dataset)
    for d in mc.defenses:
        DEFENSES.entry(d)
    for a in list(mc.train_attacks) + list(mc.test_attacks):
        ATTACKS.entry(a)
    t0 = time.time()
    uri = store.resolve_uri(mc.tracking_uri)
    experiment_id = store.ensure_experiment(uri, mc.dataset)  # once, before any worker starts
    _reap_dead_matrix_runs(uri, experiment_id)
    planned, runners = plan(mc, uri, experiment_id)
    report = MatrixReport(cells=planned)
    report.reused = sum(p.status == "finished" for p in planned)
    report.busy = sum(p.status == "running" for p in planned)
    tasks = _tasks(mc, planned, runners, uri, experiment_id)
    threads = _threads(mc)
    mc = resolve_executor(mc, threads, len(tasks))
    executor: Any
    if mc.executor == "process":
        executor = _ProcessPool(max(1, int(mc.jobs)))
    elif mc.executor == "submitit":
        executor = _Submitit(mc, threads)
        if executor.cluster != "slurm":
            echo(f"submitit: no Slurm here, running the cells as local processes ({executor.cluster} executor)")
    else:
        executor = _Sequential()
    matrix_run, matrix_lock = _start_matrix_run(mc, uri, experiment_id, threads, len(planned))
    report.run_id = matrix_run
    for t in tasks:
        t.parent_run_id = matrix_run
    bar = tqdm(total=len(planned), initial=report.reused + report.busy, desc=f"matrix {mc.dataset}/{mc.preset}",
               unit="cell", disable=bar_disabled(mc.progress), dynamic_ncols=True)

    def done(res: dict[str, Any]) -> None:
        if res.get("mode") == "train":
            if res["status"] == "failed":
                report.failed.append((Cell(**res["cell"]), res.get("error", "")))
            else:
                report.trained_dependencies += 1
            return
        status = res["status"]
        if status == "ran":
            report.ran += 1
        elif status == "reused":
            report.reused += 1
        elif status == "busy":
            report.busy += 1
        else:
            report.failed.append((Cell(**res["cell"]), res.get("error", "")))
        bar.update(1)
        bar.set_postfix_str(f"{res['cell']['defense']}/{res['cell']['train_attack']}", refresh=False)

    ok = False
    try:
        with store.Heartbeat(uri, matrix_run):
            _schedule(tasks, executor, done)
        ok = True
    finally:
        bar.close()
        executor.close()
        report.wall_seconds = time.time() - t0
        _finish_matrix_run(uri, matrix_run, report, ok and not report.failed)
        matrix_lock.release()
    return report


def _start_matrix_run(mc: MatrixConfig, uri: str, experiment_id: str, threads: int, n: int):
    lock = store.FileLock(cachepaths.matrix_lock(mc.cache_dir, os.getpid(), time.time_ns()))
    lock.acquire()
    tags = store.environment_tags(mc.device)
    tags.update({S.tag("kind"): store.KIND_MATRIX, S.tag("lock"): str(lock.path),
                 S.tag("heartbeat"): f"{time.time():.3f}"})
    params = {"dataset": mc.dataset, "preset": store.preset_label(mc.preset, mc.overrides),
              "seeds": ",".join(map(str, mc.seeds)),
              "defenses": ",".join(mc.defenses), "train_attacks": ",".join(mc.train_attacks),
              "test_attacks": ",".join(mc.test_attacks), "executor": mc.executor, "jobs": str(mc.jobs),
              "torch_threads": str(threads), "device": mc.device, "cells": str(n)}
    run_id = store.start_run(uri, experiment_id, run_name=f"matrix {mc.preset} {time.strftime('%Y-%m-%d %H:%M')}",
                             params=params, tags=tags)
    return run_id, lock


def _finish_matrix_run(uri: str, run_id: str, report: MatrixReport, ok: bool) -> None:
    vals = {"wall_seconds": report.wall_seconds, "cells_total": len(report.cells), "cells_ran": report.ran,
            "cells_reused": report.reused, "cells_failed": len(report.failed), "cells_busy": report.busy,
            "dependencies_trained": report.trained_dependencies}
    try:
        store.end_run(uri, run_id, {S.run_metric(k): float(v) for k, v in vals.items()}, ok)
    except Exception as exc:  # never hide the matrix's own outcome behind a store error
        print(f"bench matrix: could not record the matrix run in the store: {exc}", file=sys.stderr)


def _reap_dead_matrix_runs(uri: str, experiment_id: str) -> None:
    """Mark matrix invocations that were killed (lock released, heartbeat stopped) as KILLED."""
    for r in store.running_runs(uri, experiment_id, store.KIND_MATRIX):
        if not store.run_is_alive(r):
            store.mark_dead(uri, r, "matrix process gone (lock released)")
