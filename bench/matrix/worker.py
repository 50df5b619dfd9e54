"""One matrix task in a worker: a cell trained and evaluated under its ``flock``, or a dependency trained.

A worker takes the cell's lock and looks the cell up once more before it creates a run, so two
workers or two matrices never run one cell twice. A per-model-key ``flock`` around loading and
training makes sure no two workers train the same model at once.
"""

from __future__ import annotations

import importlib
import os
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from typing import Any

from trajrobust import store
from trajrobust.matrix.config import _config_from_json
from trajrobust.matrix.grid import Cell
from trajrobust.runkey import run_key
from trajrobust.store import schema as S


@dataclass
class Task:
    """One unit of work for an executor (JSON-able so any executor can carry it)."""

    mode: str  # "cell" (train or load, evaluate, log) | "train" (a dependency's model only)
    defense: str
    train_attack: str
    seed: int
    config: dict[str, Any]  # RunConfig as JSON
    test_attacks: list[str]
    uri: str
    experiment_id: str
    result_key: str = ""
    parent_run_id: str = ""  # the bench matrix run the cell runs nest under
    sys_path: list[str] = field(default_factory=list)
    plugins: list[str] = field(default_factory=list)

    @property
    def cell(self) -> Cell:
        return Cell(self.seed, self.defense, self.train_attack)


# ---------------------------------------------------------------------------------------------
# The worker side

def _locking_runner_class():
    from trajrobust.runner import Runner

    class LockingRunner(Runner):
        """A Runner that holds the model key's file lock while it trains or loads a model."""

        _held: set

        def model(self, defense, train_attack, options=None):  # type: ignore[override]
            held = self.__dict__.setdefault("_held", set())
            key = run_key(self.spec(defense, train_attack, options), scope="model")
            if key in self._models or key in held:
                return super().model(defense, train_attack, options)
            held.add(key)
            try:
                with store.model_lock(self.cache_dir, key):
                    return super().model(defense, train_attack, options)
            finally:
                held.discard(key)

    return LockingRunner


_RUNNERS: dict[str, Any] = {}  # per process: config JSON -> Runner (keeps splits and models loaded)


def _runner(config: dict[str, Any]):
    import json

    key = json.dumps(config, sort_keys=True, default=str)
    if key not in _RUNNERS:
        _RUNNERS[key] = _locking_runner_class()(_config_from_json(config))
    return _RUNNERS[key]


def _prepare_worker(task: Task) -> None:
    for p in task.sys_path:
        if p not in sys.path:
            sys.path.append(p)
    for m in task.plugins:
        importlib.import_module(m)
    store.quiet_mlflow()


def run_task(task: Task | dict[str, Any]) -> dict[str, Any]:
    """Execute one task (in whichever process the executor chose); returns a status dict.

    ``status``: ``ran`` | ``reused`` (finished meanwhile) | ``busy`` (another live worker holds the
    cell) | ``failed`` | ``trained`` (a training-only task).
    """
    task = Task(**task) if isinstance(task, dict) else task
    _prepare_worker(task)
    t0 = time.time()
    out: dict[str, Any] = {"cell": asdict(task.cell), "mode": task.mode, "result_key": task.result_key}
    try:
        runner = _runner(task.config)
        if task.mode == "train":
            runner.model(task.defense, task.train_attack)
            return {**out, "status": "trained", "seconds": time.time() - t0}
        return {**out, **_run_cell(task, runner), "seconds": time.time() - t0}
    except BaseException as exc:  # noqa: BLE001 - a failed cell must not stop the matrix
        if isinstance(exc, KeyboardInterrupt):
            raise
        return {**out, "status": "failed", "error": "".join(traceback.format_exception(exc))[-4000:],
                "seconds": time.time() - t0}


def _run_cell(task: Task, runner) -> dict[str, Any]:
    uri, cache = task.uri, runner.cache_dir
    lock = store.FileLock(store.cell_lock_path(cache, task.config["dataset"], task.result_key))
    # a planner probing the lock holds it for microseconds: wait a little before calling it busy
    if not lock.acquire(blocking=False, timeout=2.0):
        return {"status": "busy"}
    run_id = None
    try:
        runs = store.find_cell_runs(uri, task.experiment_id, task.result_key)
        finished = [r for r in runs if r.info.status == "FINISHED"]
        if finished:
            return {"status": "reused", "run_id": store.latest(finished).info.run_id}
        for r in runs:
            if r.info.status == "RUNNING":
                if store.run_is_alive(r) and r.data.tags.get(S.tag("lock")) != str(lock.path):
                    return {"status": "busy"}  # alive elsewhere under another cache dir
                # we hold the cell's lock, so its owner is gone
                store.mark_dead(uri, r, f"found RUNNING without a live lock holder by pid {os.getpid()} "
                                        f"at {time.time():.0f}")
        spec = runner.spec(task.defense, task.train_attack)

        model_key = run_key(spec, "model")
        result_key = run_key(spec, "result", ",".join(task.test_attacks))
        if result_key != task.result_key:
            raise RuntimeError(f"cell {task.cell.name}: the worker computed result key {result_key}, the planner "
                               f"{task.result_key}; the dataset cache or code changed during the matrix")
        run_id = store.start_cell_run(uri, task.experiment_id, spec, runner.cfg, task.test_attacks, result_key,
                                      model_key, lock=lock.path, parent_run_id=task.parent_run_id or None)
        store.track_cell(uri, run_id, runner, lambda: runner.run(task.defense, task.train_attack, task.test_attacks))
        return {"status": "ran", "run_id": run_id}
    finally:
        lock.release()


def _failed(t: Task, error: str) -> dict[str, Any]:
    return {"cell": asdict(t.cell), "mode": t.mode, "result_key": t.result_key, "status": "failed", "error": error}
