"""``bench matrix``: the grid of defenses x train attacks x seeds, each cell one trained model
evaluated on every test attack, resumable and run by one of three executors.

Grid. Defenses that train under an attack (``standard-at``, ``ssat``, ``mixup-ssat``,
``unsup-ssat``) get one cell per train attack; the others one cell per seed with train attack
``none``. ``all`` defenses = the paper's nine plus ``ssat-benign``, the shared benign AAE model
whose cells are the "without AT" column of SSAT and Unsup-SSAT in Tables 3-5.

Resumption. Before anything runs, every cell is looked up in the store by its result run key
(:func:`trajrobust.runkey.run_key`, scope ``result``): FINISHED -> reused; FAILED -> run again;
RUNNING -> alive or dead by its lock and heartbeat (:func:`trajrobust.tracking.store.run_is_alive`),
dead ones are marked KILLED and run again, live ones are left to their worker. A worker takes the
cell's ``flock`` and looks the cell up once more before it creates a run, so two workers or two
matrices never run one cell twice. Trained models are cached by model key and training resumes from
its last epoch checkpoint, so a killed matrix restarted with the same arguments loses nothing and
redoes nothing finished.

Order. ``original`` is every defense's starting point and ``ssat-benign`` that of the SSAT family:
a cell starts once the cells (same seed) that train the models it starts from have ended, and
independent cells run side by side. A dependency missing from the grid and from the model cache is
trained first as a training-only task, so a model is never trained nested inside another cell's
training (whose random state would then differ between executors). A per-model-key ``flock``
around loading and training makes sure no two workers train the same model at once.

Executors: ``sequential`` (this process), ``process`` (``--jobs N`` spawned worker processes) and
``submitit`` (Slurm through submitit's AutoExecutor, local processes where there is no Slurm).
``auto`` (the default) is ``process`` with one worker per ``torch_threads`` cores on a CPU and
``sequential`` on a GPU or for a single task. Each cell runs with the same torch thread count (the
preset's ``torch_threads`` or ``--threads``) whatever the executor, so its numbers do not depend on
it (the thread count is part of the model key).
"""

from __future__ import annotations

import importlib
import os
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from tqdm.auto import tqdm

from trajrobust.tracking import schema as S
from trajrobust.tracking import store

PAPER_DEFENSES = ("original", "train-smoothing", "test-smoothing", "heuristic-aug", "data-aug", "standard-at", "ssat",
                  "mixup-ssat", "unsup-ssat")
HELPER_DEFENSES = ("ssat-benign",)  # "without AT" of SSAT / Unsup-SSAT (Tables 3-5)
ALL_DEFENSES = PAPER_DEFENSES + HELPER_DEFENSES
PAPER_TRAIN_ATTACKS = ("ade", "lateral", "longitudinal")
EXECUTORS = ("auto", "sequential", "process", "submitit")


# ---------------------------------------------------------------------------------------------
# The grid

@dataclass(frozen=True, order=True)
class Cell:
    seed: int
    defense: str
    train_attack: str  # "none" for defenses that do not train under an attack

    @property
    def name(self) -> str:
        return store.run_name_of(self.defense, self.train_attack, self.seed)


def parse_list(value: str | list[str], everything: tuple[str, ...], kind: str, valid: list[str]) -> list[str]:
    """``all`` -> ``everything``; else a comma list, each checked against ``valid`` (order kept)."""
    names = value if isinstance(value, list) else [v.strip() for v in value.split(",") if v.strip()]
    out: list[str] = []
    for n in names:
        for m in (everything if n == "all" else (n,)):
            if m not in valid:
                raise ValueError(f"unknown {kind} {m!r}; valid: {', '.join(valid)}")
            if m not in out:
                out.append(m)
    if not out:
        raise ValueError(f"no {kind} given")
    return out


def parse_seeds(value: str | list[int]) -> list[int]:
    """``0`` | ``0,1,2`` | ``0-4`` (inclusive)."""
    if isinstance(value, list):
        return sorted(set(int(v) for v in value))
    seeds: set[int] = set()
    for part in (p.strip() for p in str(value).split(",")):
        if not part:
            continue
        try:
            a, _, b = part.partition("-")
            seeds.update(range(int(a), int(b) + 1) if b else [int(a)])
        except ValueError:
            raise ValueError(f"--seeds: {part!r} is not a seed or a range like 0-4") from None
    if not seeds:
        raise ValueError("--seeds: no seed given")
    return sorted(seeds)


def uses_train_attack(defense: str) -> bool:
    from trajrobust.registry import DEFENSES

    return bool(DEFENSES.get(defense).uses_train_attack)


def expand_grid(defenses: list[str], train_attacks: list[str], seeds: list[int]) -> list[Cell]:
    """Every cell, in (seed, defense order, train attack order)."""
    cells = []
    for seed in seeds:
        for d in defenses:
            for ta in (train_attacks if uses_train_attack(d) else ["none"]):
                cells.append(Cell(seed, d, ta))
    return cells


def dependencies(defense: str) -> tuple[str, ...]:
    """The defenses whose trained models ``defense`` starts from (direct ones: its class's ``requires``)."""
    from trajrobust.registry import DEFENSES

    return tuple(DEFENSES.get(defense).requires)


def closure(defense: str) -> list[str]:
    out: list[str] = []
    for d in dependencies(defense):
        for x in closure(d) + [d]:
            if x not in out:
                out.append(x)
    return out


def level(defense: str) -> int:
    deps = dependencies(defense)
    return 0 if not deps else 1 + max(level(d) for d in deps)


# ---------------------------------------------------------------------------------------------
# Configuration and tasks

@dataclass
class MatrixConfig:
    dataset: str = "synthetic"
    root: Path | None = None
    model: str = "lanegcn"  # the predictor every cell trains (bench matrix --models runs one grid each)
    defenses: list[str] = field(default_factory=lambda: list(ALL_DEFENSES))
    train_attacks: list[str] = field(default_factory=lambda: list(PAPER_TRAIN_ATTACKS))
    test_attacks: list[str] = field(default_factory=lambda: list(PAPER_TRAIN_ATTACKS))
    preset: str = "quick"
    seeds: list[int] = field(default_factory=lambda: [0])
    device: str = "cpu"
    cache_dir: Path = Path(".trajrobust_cache")
    tracking_uri: str | None = None
    executor: str = "auto"  # "process" with one worker per free core on a CPU, else "sequential"
    jobs: int = 0  # 0 = cores // threads
    threads: int | None = None  # None = the preset's torch_threads
    label_fraction: float | None = None
    on_error: str = "raise"
    split_names: tuple[str, str, str] | None = None
    success_tau_m: float = 0.5
    overrides: list[str] = field(default_factory=list)  # preset overrides (bench run's --set)
    progress: bool = True
    # submitit
    submitit_folder: Path | None = None  # default <cache>/submitit
    timeout_min: int = 720
    slurm_partition: str | None = None
    gpus_per_node: int = 0
    slurm_extra: dict[str, Any] = field(default_factory=dict)


def run_config(mc: MatrixConfig, seed: int, threads: int):
    from trajrobust.runner import RunConfig

    return RunConfig(dataset=mc.dataset, root=mc.root, model=mc.model, test_attacks=list(mc.test_attacks), preset=mc.preset,
                     seed=seed, device=mc.device, cache_dir=Path(mc.cache_dir).resolve(),
                     label_fraction=mc.label_fraction, on_error=mc.on_error, split_names=mc.split_names,
                     success_tau_m=mc.success_tau_m, progress=False, threads=threads,
                     overrides=list(mc.overrides))


def _config_to_json(cfg) -> dict[str, Any]:
    d = asdict(cfg)
    for k in ("root", "cache_dir", "export_dir"):
        if d.get(k) is not None:
            d[k] = str(d[k])
    if d.get("split_names") is not None:
        d["split_names"] = list(d["split_names"])
    return d


def _config_from_json(d: dict[str, Any]):
    from trajrobust.runner import RunConfig

    d = dict(d)
    for k in ("root", "cache_dir", "export_dir"):
        if d.get(k) is not None:
            d[k] = Path(d[k])
    if d.get("split_names") is not None:
        d["split_names"] = tuple(d["split_names"])
    return RunConfig(**d)


def plugin_modules(dataset: str, defenses: list[str], attacks: list[str]) -> list[str]:
    """Modules outside the package that registered the dataset, defenses and attacks a matrix uses
    in this process (e.g. a script's own plugin): workers import them so that they see the same
    registries. A preset such a module adds to ``PRESETS`` travels with it."""
    from trajrobust.registry import ATTACKS, DATASETS, DEFENSES

    objs = [DATASETS.get(dataset)] + [DEFENSES.get(d) for d in defenses] + [ATTACKS.get(a) for a in attacks]
    mods = {getattr(o, "__module__", "") or "" for o in objs}
    return sorted(m for m in mods if m and not m.startswith("trajrobust") and m != "__main__")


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
    from trajrobust.runkey import run_key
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
        from trajrobust.runkey import run_key

        model_key = run_key(spec, "model")
        result_key = run_key(spec, "result", ",".join(task.test_attacks))
        if result_key != task.result_key:
            raise RuntimeError(f"cell {task.cell.name}: the worker computed result key {result_key}, the planner "
                               f"{task.result_key}; the dataset cache or code changed during the matrix")
        run_id = store.start_cell_run(uri, task.experiment_id, spec, runner.cfg, task.test_attacks, result_key,
                                      model_key, lock=lock.path, parent_run_id=task.parent_run_id or None)
        with store.Heartbeat(uri, run_id), store.LiveMetrics(uri, run_id, runner) as live:
            result = runner.run(task.defense, task.train_attack, task.test_attacks)
        store.finish_run(uri, run_id, result, runner.epoch_log, steps_logged=live.logged)
        return {"status": "ran", "run_id": run_id}
    except BaseException as exc:
        if run_id is not None:
            try:
                store.fail_run(uri, run_id, exc)
            except Exception:  # the store itself failed: the lock release still marks the run dead
                pass
        raise
    finally:
        lock.release()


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
    from trajrobust.runkey import run_key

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
    from trajrobust.presets import apply_overrides, get_preset

    return int(mc.threads or apply_overrides(get_preset(mc.preset), list(mc.overrides)).torch_threads)


def _tasks(mc: MatrixConfig, planned: list[PlannedCell], runners: dict[int, Any], uri: str,
           experiment_id: str) -> list[Task]:
    """The cells to run, plus training-only tasks for dependencies neither in the grid nor cached."""
    from trajrobust.runkey import run_key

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
        if not (Path(runners[seed].cache_dir) / "models" / key / "model.safetensors").exists():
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


def _failed(t: Task, error: str) -> dict[str, Any]:
    return {"cell": asdict(t.cell), "mode": t.mode, "result_key": t.result_key, "status": "failed", "error": error}


class _Sequential:
    """Runs each task in this process when it is submitted."""

    capacity = 1

    def __init__(self) -> None:
        self._results: dict[int, dict[str, Any]] = {}
        self._n = 0

    def submit(self, task: Task) -> int:
        self._n += 1
        self._results[self._n] = run_task(task)
        return self._n

    def wait_any(self, handles: list[int]) -> list[tuple[int, dict[str, Any]]]:
        return [(h, self._results.pop(h)) for h in handles]

    def close(self) -> None:
        pass


class _ProcessPool:
    """``--jobs`` spawned worker processes (each keeps its loaded splits and models between tasks)."""

    def __init__(self, jobs: int):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.capacity = jobs
        self.pool = ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn"))
        self._tasks: dict[Any, Task] = {}

    def submit(self, task: Task):
        f = self.pool.submit(run_task, asdict(task))
        self._tasks[f] = task
        return f

    def wait_any(self, handles: list) -> list[tuple[Any, dict[str, Any]]]:
        from concurrent.futures import FIRST_COMPLETED, wait

        finished, _ = wait(handles, return_when=FIRST_COMPLETED)
        out = []
        for f in finished:
            t = self._tasks.pop(f)
            try:
                out.append((f, f.result()))
            except Exception as exc:  # the worker process itself died
                out.append((f, _failed(t, f"worker process failed: {type(exc).__name__}: {exc}")))
        return out

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class _Submitit:
    """submitit's AutoExecutor: Slurm when it is there, local processes otherwise; one job per task,
    at most ``--jobs`` at a time."""

    def __init__(self, mc: MatrixConfig, threads: int):
        try:
            import submitit
        except ImportError:
            raise RuntimeError("--executor submitit needs the submitit package: pip install 'trajrobust[cluster]' "
                               "(or pip install submitit)") from None
        folder = Path(mc.submitit_folder or Path(mc.cache_dir) / "submitit").resolve()
        self.executor = submitit.AutoExecutor(folder=str(folder))
        params: dict[str, Any] = {"timeout_min": int(mc.timeout_min), "cpus_per_task": int(threads),
                                  "name": f"trajrobust-{mc.dataset}-{mc.preset}"}
        if mc.gpus_per_node:
            params["gpus_per_node"] = int(mc.gpus_per_node)
        if mc.slurm_partition:
            params["slurm_partition"] = mc.slurm_partition
        params.update(mc.slurm_extra)
        self.executor.update_parameters(**params)
        self.cluster = self.executor.cluster
        self.capacity = max(1, int(mc.jobs))
        self._tasks: dict[Any, Task] = {}

    def submit(self, task: Task):
        job = self.executor.submit(run_task, asdict(task))
        self._tasks[job] = task
        return job

    def wait_any(self, handles: list) -> list[tuple[Any, dict[str, Any]]]:
        while True:
            finished = [j for j in handles if j.done()]
            if finished:
                break
            time.sleep(0.5)
        out = []
        for job in finished:
            t = self._tasks.pop(job)
            try:
                out.append((job, job.result()))
            except Exception as exc:  # the job itself died (timeout, node failure, ...)
                out.append((job, _failed(t, f"submitit job {job.job_id} failed: {type(exc).__name__}: {exc}")))
        return out

    def close(self) -> None:
        pass


def run_matrix(mc: MatrixConfig, *, echo: Callable[[str], None] = print) -> MatrixReport:
    """Plan, run what is missing, and record the invocation in the store."""
    from trajrobust.registry import ATTACKS, DATASETS, DEFENSES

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
               unit="cell", disable=not mc.progress, dynamic_ncols=True)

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


def resolve_executor(mc: MatrixConfig, threads: int, n_tasks: int) -> MatrixConfig:
    """``auto`` executor and ``jobs=0`` made concrete: on a CPU one worker per ``threads`` cores
    (more threads than cores makes OpenMP spin: 2-thread cells ran 7x slower next to one busy
    core here), on a GPU one cell at a time."""
    from dataclasses import replace

    jobs = int(mc.jobs) or max(1, (os.cpu_count() or 1) // max(1, threads))
    executor = mc.executor
    if executor == "auto":
        on_cpu = str(mc.device).startswith("cpu")
        executor = "process" if on_cpu and jobs > 1 and n_tasks > 1 else "sequential"
    return replace(mc, executor=executor, jobs=jobs if executor != "sequential" else 1)


def _start_matrix_run(mc: MatrixConfig, uri: str, experiment_id: str, threads: int, n: int):
    lock = store.FileLock(Path(mc.cache_dir).resolve() / "locks" / "matrix" / f"{os.getpid()}-{time.time_ns()}.lock")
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
    from mlflow.entities import Metric

    c = store.client(uri)
    now = int(time.time() * 1000)
    vals = {"wall_seconds": report.wall_seconds, "cells_total": len(report.cells), "cells_ran": report.ran,
            "cells_reused": report.reused, "cells_failed": len(report.failed), "cells_busy": report.busy,
            "dependencies_trained": report.trained_dependencies}
    try:
        store._retry(c.log_batch, run_id, metrics=[Metric(S.run_metric(k), float(v), now, 0) for k, v in vals.items()])
        store._retry(c.set_terminated, run_id, "FINISHED" if ok else "FAILED")
    except Exception as exc:  # never hide the matrix's own outcome behind a store error
        print(f"bench matrix: could not record the matrix run in the store: {exc}", file=sys.stderr)


def _reap_dead_matrix_runs(uri: str, experiment_id: str) -> None:
    """Mark matrix invocations that were killed (lock released, heartbeat stopped) as KILLED."""
    runs = store._search(uri, [experiment_id],
                         f"attributes.status = 'RUNNING' and tags.`{S.tag('kind')}` = '{store.KIND_MATRIX}'")
    for r in runs:
        if not store.run_is_alive(r):
            store.mark_dead(uri, r, "matrix process gone (lock released)")
