"""MLflow logging of benchmark runs, the queries tables read, and the liveness of running cells.

The store is MLflow's: ``sqlite:///mlflow.db`` in the working directory unless ``--tracking-uri``
or ``MLFLOW_TRACKING_URI`` says otherwise (``http://HOST:PORT`` for an ``mlflow server`` shared by
several machines). One experiment per dataset, ``trajrobust-<dataset>``; one MLflow run per
*cell*, i.e. one trained model evaluated on all its test attacks, with per-attack metrics named by
:mod:`trajrobust.tracking.schema`.

Liveness (for ``bench matrix`` resumption): a worker holds an exclusive ``flock`` on the cell's
lock file (``<cache>/locks/cells/<result key>.lock``) for as long as the cell runs, and a thread
refreshes the run's ``trajrobust.heartbeat`` tag every :func:`heartbeat_interval` seconds. The
kernel drops an ``flock`` when its process dies, however it dies (SIGKILL included), so a RUNNING
run whose lock file on this host can be locked is dead, not a guess. A run from another host whose
lock file is not visible here (or whose file system does not share locks) is dead when its
heartbeat is older than :func:`heartbeat_stale` seconds.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import functools
import io
import json
import logging
import os
import platform
import socket
import subprocess
import tempfile
import threading
import time
import traceback
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import pandas as pd

from trajrobust.tracking import schema as S
from trajrobust.tracking.facts import FACTS_COLUMN

DEFAULT_URI = "sqlite:///mlflow.db"
KIND_CELL = "cell"
KIND_MATRIX = "matrix"
KIND_TABLES = "tables"
KIND_AUDIT = "audit"

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------
# Store and experiments

def quiet_mlflow() -> None:
    """Keep MLflow's and alembic's INFO lines (database creation, migrations) out of our output,
    and MLflow's usage telemetry off (set the variables yourself to override)."""
    os.environ.setdefault("MLFLOW_LOGGING_LEVEL", "WARNING")  # read when mlflow configures its loggers
    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")  # no usage reports from a benchmark run
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    for name in ("mlflow", "alembic", "alembic.runtime.migration", "sqlalchemy"):
        logging.getLogger(name).setLevel(logging.WARNING)
    # MLflow's own store code trips a SQLAlchemy deprecation warning that says nothing to our users
    warnings.filterwarnings("ignore", message=r".*``noload`` loader strategy.*", category=DeprecationWarning)


def resolve_uri(uri: str | None = None) -> str:
    """The tracking URI to use; a relative sqlite path becomes absolute so workers started
    elsewhere (spawned processes, submitit jobs) write to the same file."""
    uri = uri or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_URI
    if uri.startswith("sqlite:///") and not uri.startswith("sqlite:////"):
        rel = uri[len("sqlite:///"):]
        if rel and rel != ":memory:":
            uri = "sqlite:///" + str(Path(rel).resolve())
    return uri


def sqlite_path(uri: str) -> Path | None:
    if uri.startswith("sqlite:///"):
        return Path(uri[len("sqlite:///"):])  # "sqlite:////abs" -> "/abs", "sqlite:///rel" -> "rel"
    return None


@functools.lru_cache(maxsize=8)
def client(uri: str):
    """An ``MlflowClient`` for ``uri`` (one per process and URI)."""
    quiet_mlflow()
    from mlflow.tracking import MlflowClient

    path = sqlite_path(uri)
    if path is None:
        try:
            c = MlflowClient(tracking_uri=uri)
        except Exception as exc:  # e.g. an unsupported scheme: say so before any work is done
            first = (str(exc).strip().splitlines() or [""])[0][:300]
            raise RuntimeError(f"--tracking-uri {uri!r}: cannot be used ({type(exc).__name__}: {first})") from None
    else:
        c = open_sqlite_store(lambda: MlflowClient(tracking_uri=uri), path)
    quiet_mlflow()  # mlflow configures its loggers on import
    return c


def open_sqlite_store(make_client: Callable[[], Any], path: Path) -> Any:
    """``make_client()`` (which opens, creates or migrates the sqlite store at ``path``) under a
    file lock beside it: processes that create one fresh store at once would otherwise race
    MLflow's schema migrations and leave it half-migrated. A store that cannot be opened gets an
    error saying what to do."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(path.with_name(f".{path.name}.lock")):
        try:
            c = make_client()
            c.search_experiments(max_results=1)
        except Exception as exc:
            first = (str(exc).strip().splitlines() or [""])[0][:300]
            raise RuntimeError(
                f"MLflow store {path}: cannot be opened ({type(exc).__name__}: {first}). If an interrupted "
                f"command left it half-created, move it away and rerun; if another MLflow version made it, "
                f"run `mlflow db upgrade sqlite:///{path}`") from None
    return c


def experiment_name(dataset: str) -> str:
    return f"trajrobust-{dataset}"


#: MLflow 3 opens an experiment without this tag on its GenAI page ("Send your first trace")
EXPERIMENT_KIND_TAG, EXPERIMENT_KIND = "mlflow.experimentKind", "custom_model_development"


def ensure_experiment(uri: str, dataset: str) -> str:
    """The id of the dataset's experiment, creating the store and the experiment when missing.

    Call this once in the parent before starting workers: several processes creating a fresh
    sqlite store at once make MLflow's migrations collide.
    """
    uri = resolve_uri(uri)
    path = sqlite_path(uri)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
    c = client(uri)
    name = experiment_name(dataset)
    exp = c.get_experiment_by_name(name)
    if exp is not None:
        if exp.tags.get(EXPERIMENT_KIND_TAG) != EXPERIMENT_KIND:  # a store made before the tag existed
            _retry(c.set_experiment_tag, exp.experiment_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND)
        return exp.experiment_id
    artifact_location = None
    if path is not None:  # keep artifacts beside the database, not in ./mlruns of whatever cwd
        artifact_location = (path.parent / "mlartifacts" / name).resolve().as_uri()
    try:
        return c.create_experiment(name, artifact_location=artifact_location,
                                   tags={EXPERIMENT_KIND_TAG: EXPERIMENT_KIND})
    except Exception:  # created meanwhile by another process
        exp = c.get_experiment_by_name(name)
        if exp is None:
            raise
        return exp.experiment_id


def experiments(uri: str) -> dict[str, str]:
    """dataset -> experiment id of every ``trajrobust-<dataset>`` experiment in the store."""
    c = client(resolve_uri(uri))
    out = {}
    for exp in c.search_experiments(max_results=1000):
        if exp.name.startswith("trajrobust-"):
            out[exp.name[len("trajrobust-"):]] = exp.experiment_id
    return dict(sorted(out.items()))


RACES = ("locked",)
#: two workers logging the same split at once: MLflow looks the dataset up, then inserts it, so the
#: slower one hits the unique index; a retry finds the row and only links it to its run
INSERT_RACES = ("locked", "unique constraint", "integrityerror")


def _retry(fn, *args, attempts: int = 8, races: tuple[str, ...] = RACES, **kw):
    """sqlite answers 'database is locked' while another process writes; wait and retry."""
    for i in range(attempts):
        try:
            return fn(*args, **kw)
        except Exception as exc:  # MlflowException wraps sqlalchemy's OperationalError
            text = str(exc).lower()
            if not any(r in text for r in races) or i == attempts - 1:
                raise
            time.sleep(0.2 * 2 ** i)
    raise AssertionError("unreachable")


# ---------------------------------------------------------------------------------------------
# Provenance

@functools.lru_cache(maxsize=1)
def git_info() -> dict[str, str]:
    """Commit and dirty flag of the checkout the package runs from (empty when it is no checkout)."""
    import trajrobust

    root = Path(trajrobust.__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return {}
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=20).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {}
    return {"git_commit": commit, "git_dirty": "true" if dirty else "false"}


@functools.lru_cache(maxsize=1)
def versions() -> dict[str, str]:
    from importlib import metadata

    import torch

    def v(dist: str) -> str:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return "unknown"

    return {"version": v("trajrobust"), "torch_version": torch.__version__, "mlflow_version": v("mlflow"),
            "numpy_version": np.__version__, "python_version": platform.python_version()}


def environment_tags(device: str) -> dict[str, str]:
    tags = {S.tag(k): val for k, val in {**git_info(), **versions()}.items()}
    # MLflow's own source tags, so its UI shows the command and commit of every run
    tags.update({"mlflow.source.name": "bench", "mlflow.source.type": "LOCAL"})
    if git_info().get("git_commit"):
        tags["mlflow.source.git.commit"] = git_info()["git_commit"]
    tags.update({S.tag("device"): str(device), S.tag("host"): socket.gethostname(), S.tag("pid"): str(os.getpid()),
                 S.tag("metric_schema"): S.SCHEMA})
    return tags


def defense_facts_tag(defense: str) -> str:
    """The defense's :meth:`~trajrobust.api.Defense.facts` as the JSON of the run's tag (reports read it)."""
    from trajrobust.registry import DEFENSES

    return json.dumps(DEFENSES.get(defense).facts(), sort_keys=True)


def plugin_tags(dataset: str, defenses: list[str], attacks: list[str]) -> dict[str, str]:
    """``trajrobust.plugin.<kind>.<name>`` = the registry's source of each entry a run used."""
    from trajrobust.registry import ATTACKS, DATASETS, DEFENSES

    out = {S.tag(f"plugin.dataset.{dataset}"): DATASETS.source(dataset)}
    for d in defenses:
        out[S.tag(f"plugin.defense.{d}")] = DEFENSES.source(d)
    for a in attacks:
        if a != "none":
            out[S.tag(f"plugin.attack.{a}")] = ATTACKS.source(a)
    return out


# ---------------------------------------------------------------------------------------------
# Locks and heartbeats

class FileLock:
    """An exclusive ``flock`` on ``path`` (released by the kernel when the holder dies)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._fd: int | None = None

    def acquire(self, blocking: bool = True, timeout: float | None = None) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking and deadline is None else fcntl.LOCK_NB))
                break
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    os.close(fd)
                    raise
                if deadline is None or time.monotonic() >= deadline:
                    os.close(fd)
                    return False
                time.sleep(0.05)
        os.ftruncate(fd, 0)
        os.write(fd, f"{socket.gethostname()} {os.getpid()}\n".encode())
        self._fd = fd
        return True

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "FileLock":
        self.acquire()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()


def lock_is_held(path: str | os.PathLike) -> bool:
    """Whether some open file (any process, this one included) holds an ``flock`` on ``path``."""
    try:
        fd = os.open(path, os.O_RDWR)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            return True
        raise
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)


def cell_lock_path(cache_dir: str | os.PathLike, dataset: str, result_key: str) -> Path:
    return Path(cache_dir).resolve() / "locks" / "cells" / f"{dataset}-{result_key}.lock"


def model_lock_path(cache_dir: str | os.PathLike, model_key: str) -> Path:
    return Path(cache_dir).resolve() / "locks" / "models" / f"{model_key}.lock"


def heartbeat_interval() -> float:
    return float(os.environ.get("TRAJROBUST_HEARTBEAT_S", "30"))


def heartbeat_stale() -> float:
    return float(os.environ.get("TRAJROBUST_HEARTBEAT_STALE_S", str(10 * heartbeat_interval())))


class Heartbeat:
    """Refreshes ``trajrobust.heartbeat`` on a run from a daemon thread while the block runs."""

    def __init__(self, uri: str, run_id: str, interval: float | None = None):
        self.uri, self.run_id = uri, run_id
        self.interval = heartbeat_interval() if interval is None else interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True, name=f"heartbeat-{run_id[:8]}")

    def _beat(self) -> None:
        while not self._stop.wait(self.interval):
            with contextlib.suppress(Exception):  # a missed beat only makes the run look older
                client(self.uri).set_tag(self.run_id, S.tag("heartbeat"), f"{time.time():.3f}")

    def __enter__(self) -> "Heartbeat":
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


class LiveMetrics:
    """While the block runs, each training epoch's metrics go to the run as step metrics at once
    (``runner.on_epoch``), so the UI's charts follow a ten-minute training live; ``logged`` counts
    the epoch rows sent, and :func:`finish_run` logs only the rest. A store that refuses a write
    leaves the row to :func:`finish_run` (training never stops for the UI)."""

    def __init__(self, uri: str, run_id: str, runner: Any):
        self.uri, self.run_id, self.runner, self.logged = uri, run_id, runner, 0
        self._failed = False

    def _send(self, row: dict[str, Any]) -> None:
        from mlflow.entities import Metric

        if self._failed:
            return
        now = int(time.time() * 1000)
        try:
            metrics = [Metric(k, v, now, step) for k, v, step in S.step_metrics([row])]
            _retry(client(self.uri).log_batch, self.run_id, metrics=metrics)
            self.logged += 1
        except Exception:  # noqa: BLE001 (finish_run logs what was not sent)
            self._failed = True

    def __enter__(self) -> "LiveMetrics":
        self.runner.on_epoch = self._send
        return self

    def __exit__(self, *exc: Any) -> None:
        self.runner.on_epoch = None


def run_is_alive(run: Any, now: float | None = None) -> bool:
    """Whether a RUNNING run's process is still working on it (see the module docstring)."""
    tags = run.data.tags
    lock = tags.get(S.tag("lock"))
    host = tags.get(S.tag("host"))
    if lock and Path(lock).exists():
        if lock_is_held(lock):
            return True
        if host == socket.gethostname():
            return False  # the kernel released its flock: the process is gone
    beat = float(tags.get(S.tag("heartbeat")) or run.info.start_time / 1000.0)
    return ((now or time.time()) - beat) < heartbeat_stale()


def mark_dead(uri: str, run: Any, why: str) -> None:
    c = client(uri)
    _retry(c.set_tag, run.info.run_id, S.tag("dead"), why)
    _retry(c.set_terminated, run.info.run_id, "KILLED")


# ---------------------------------------------------------------------------------------------
# Writing runs

def preset_label(preset: str, overrides: list[str] | None = None) -> str:
    """The preset as tables name it: ``smoke``, or ``smoke[train.epochs=6]`` with ``--set`` overrides
    (an overridden preset is another configuration, never mixed with the plain one)."""
    return f"{preset}[{','.join(overrides)}]" if overrides else str(preset)


def run_params(spec: Any, cfg: Any, test_attacks: list[str], result_key: str, model_key: str) -> dict[str, str]:
    label = preset_label(cfg.preset, list(getattr(cfg, "overrides", None) or []))
    return {"dataset": spec.dataset, "preset": label, "seed": str(spec.seed), "defense": spec.defense,
            "train_attack": spec.train_attack, "test_attacks": ",".join(test_attacks) or "none",
            "model": getattr(spec, "model", "lanegcn"), "result_key": result_key, "model_key": model_key, "label_fraction": str(spec.label_fraction),
            "success_tau_m": str(spec.success_tau_m), "device": str(cfg.device),
            "limits_source": str(getattr(spec, "limits_source", "") or "unknown"),
            "over_limits": str((spec.eval_budget or {}).get("over_limits", "raise")),
            "eval_settings": ",".join((spec.preset or {}).get("eval_settings") or ["default"]),
            # non-default --option values of the cell's defense: tables report the default ("{}") only
            "defense_options": json.dumps(dict(getattr(cfg, "defense_options", None) or {}), sort_keys=True)}


def cell_note(spec: Any, cfg: Any, test_attacks: list[str]) -> str:
    """The run's description in MLflow's UI (``mlflow.note.content``): what it trained and tested."""
    label = preset_label(cfg.preset, list(getattr(cfg, "overrides", None) or []))
    trained = f"trained under the {spec.train_attack} attack" if spec.train_attack != "none" else "no train-time attack"
    b = spec.eval_budget or {}
    budget = (f"{b.get('iterations')} iterations x {b.get('restarts')} restarts on {b.get('subset')} test scenarios, "
              f"eps {b.get('eps_m')} m, {b.get('optimizer')} optimiser, {b.get('feasibility')} feasibility") if b else "no budget"
    model = getattr(spec, "model", "lanegcn")
    return (f"**{spec.defense}** ({model}) on {spec.dataset}, preset `{label}`, seed {spec.seed}, {trained}; "
            f"tested with {', '.join(test_attacks) or 'no attack'} ({budget}). "
            f"Label fraction {spec.label_fraction}, success threshold {spec.success_tau_m} m.")


def cell_tags(spec: Any, cfg: Any, test_attacks: list[str], result_key: str, model_key: str,
              lock: Path | None = None, parent_run_id: str | None = None) -> dict[str, str]:
    tags = environment_tags(cfg.device)
    tags["mlflow.note.content"] = cell_note(spec, cfg, test_attacks)
    if parent_run_id:  # nested under its bench matrix run in the UI
        tags["mlflow.parentRunId"] = parent_run_id
    tags.update(plugin_tags(spec.dataset, [spec.defense], test_attacks))
    tags[S.tag(FACTS_COLUMN)] = defense_facts_tag(spec.defense)
    tags.update({S.tag("kind"): KIND_CELL, S.tag("result_key"): result_key, S.tag("model_key"): model_key,
                 S.tag("heartbeat"): f"{time.time():.3f}"})
    if lock is not None:
        tags[S.tag("lock")] = str(lock)
    return tags


def start_run(uri: str, experiment_id: str, *, run_name: str, params: dict[str, str], tags: dict[str, str]) -> str:
    """A RUNNING MLflow run with its params and tags; returns its id."""
    from mlflow.entities import Param

    c = client(uri)
    run = _retry(c.create_run, experiment_id, run_name=run_name, tags=tags)
    _retry(c.log_batch, run.info.run_id, params=[Param(k, str(v)) for k, v in params.items()])
    return run.info.run_id


def _attack_extras(records: pd.DataFrame, attacks: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per attack, the summary plus what the schema logs beyond it (own-metric means, seconds)."""
    out = {}
    for name, a in attacks.items():
        a = dict(a)
        rec = records[records["attack"] == name]
        if len(rec):
            a["attack_metric"] = float(rec["attack_metric_adv"].mean())
            a["benign_attack_metric"] = float(rec["attack_metric_benign"].mean())
        a["seconds"] = float(a.get("seconds_per_scenario", 0.0)) * float(a.get("scenarios", 0))
        out[name] = a
    return out


def export_subset(arrays: dict[str, np.ndarray], n: int = S.EXPORT_SCENARIOS,
                  seed: int = S.EXPORT_SEED) -> dict[str, np.ndarray]:
    """The export arrays of a fixed seeded handful of scenarios, chosen by id so that every defense
    (which all see the same attacked subset) logs the same scenarios, ordered by id."""
    ids = np.asarray(arrays.get("scenario_id", np.zeros(0, dtype=np.str_)))
    if len(ids) == 0:
        return {k: np.asarray(v) for k, v in arrays.items()}
    sorted_ids = np.sort(ids)
    rng = np.random.default_rng(seed)
    chosen = set(sorted_ids[np.sort(rng.choice(len(ids), size=min(n, len(ids)), replace=False))])
    rows = np.array(sorted((i for i in range(len(ids)) if ids[i] in chosen), key=lambda i: ids[i]), dtype=np.int64)
    out = {}
    for k, v in arrays.items():
        v = np.asarray(v)
        out[k] = v[rows] if v.ndim >= 1 and len(v) == len(ids) else v
    return out


def _config_json(result: Any) -> dict[str, Any]:
    from dataclasses import asdict, replace

    cfg = replace(result.config, defense=result.spec.defense if result.spec else result.config.defense,
                  train_attack=result.train_attack)
    return {"run_config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()},
            "spec": asdict(result.spec) if result.spec is not None else None, "model_key": result.model_key,
            "result_key": result.result_key, "limits": result.limits, "num_parameters": result.num_parameters}


def finish_run(uri: str, run_id: str, result: Any, epoch_log: list[dict[str, Any]] | None = None,
               steps_logged: int = 0) -> None:
    """Log a :class:`trajrobust.runner.RunResult`'s metrics and artifacts and end the run FINISHED
    (the epoch log's first ``steps_logged`` rows went to the run live, see :class:`LiveMetrics`)."""
    from mlflow.entities import Metric, Param

    c = client(uri)
    now = int(time.time() * 1000)
    extra = {S.run_metric("wall_seconds"): float(result.wall_seconds),
             S.run_metric("train_seconds"): float(result.train_seconds),
             S.run_metric("num_parameters"): float(result.num_parameters)}
    values = S.result_metrics(result.benign, _attack_extras(result.records, result.attacks), extra)
    metrics = [Metric(k, v, now, 0) for k, v in sorted(values.items())]
    metrics += [Metric(k, v, now, step) for k, v, step in S.step_metrics((epoch_log or [])[steps_logged:])]
    for i in range(0, len(metrics), 900):  # MLflow takes at most 1000 metrics per batch
        _retry(c.log_batch, run_id, metrics=metrics[i:i + 900])
    _retry(c.log_batch, run_id, params=[Param("num_parameters", str(result.num_parameters))])
    with tempfile.TemporaryDirectory(prefix="trajrobust-artifacts-") as tmp:
        d = Path(tmp)
        (d / "config.json").write_text(json.dumps(_config_json(result), indent=1, sort_keys=True, default=str))
        (d / "epoch_log.json").write_text(json.dumps(epoch_log or [], indent=1, default=float))
        result.records.to_parquet(d / "records.parquet", index=False)
        if result.exports:
            (d / "exports").mkdir()
            for name, arrays in sorted(result.exports.items()):
                buf = io.BytesIO()
                np.savez(buf, **export_subset(arrays))
                (d / "exports" / f"{name}.npz").write_bytes(buf.getvalue())
        # the weights this run trained (a model loaded from the cache was logged by the run that
        # trained it), once each: models/<model key>/model.safetensors + model.json
        for key, weights in sorted(result.trained_weights.items()):
            dest = d / "models" / key
            dest.mkdir(parents=True)
            for f in (Path(weights), Path(weights).with_suffix(".json")):
                if f.exists():
                    (dest / f.name).write_bytes(f.read_bytes())
        _retry(c.log_artifacts, run_id, str(d))
    _retry(c.set_terminated, run_id, "FINISHED")


def split_inputs(spec: Any) -> list[Any]:
    """The run's dataset splits as MLflow inputs (the UI's Dataset column): name, cache key as the
    digest, the split as context, and its requested size where the preset gives one."""
    from mlflow.entities import Dataset, DatasetInput, InputTag

    sizes = (spec.preset or {}).get("sizes") or {}
    out = []
    for split, key in sorted(spec.dataset_cache_keys.items()):
        source = json.dumps({"dataset": spec.dataset, "split": split, "cache_key": key}, sort_keys=True)
        profile = json.dumps({"num_scenarios": sizes[split]}) if split in sizes else None
        ds = Dataset(name=f"{spec.dataset}-{split}", digest=str(key)[:36], source_type="trajrobust", source=source,
                     profile=profile)
        out.append(DatasetInput(ds, tags=[InputTag("mlflow.data.context", split)]))
    return out


def _kind_run(uri: str, dataset: str, kind: str, note: str, run_name: str, device: str = "cpu",
              tags: dict[str, str] | None = None) -> Any:
    """A new RUNNING run of ``kind`` (tag ``trajrobust.kind``) with its note, in ``dataset``'s experiment."""
    all_tags = {**environment_tags(device), S.tag("kind"): kind, "mlflow.note.content": note, **(tags or {})}
    return _retry(client(uri).create_run, ensure_experiment(uri, dataset), run_name=run_name, tags=all_tags)


def log_tables_run(uri: str, datasets: list[str], out_dir: Path, prov: dict[str, Any]) -> str:
    """A ``tables`` run (tag ``trajrobust.kind = tables``) holding the generated tables, figures,
    claims and leaderboard as artifacts, in the first dataset's experiment; returns its id."""
    from mlflow.entities import Param

    note = (f"`bench tables` for preset `{prov.get('preset')}`, {prov.get('runs')} cells of {', '.join(datasets)}, "
            f"cells' commits {', '.join(c[:10] for c in prov.get('commits', []))}")
    c = client(uri)
    run = _kind_run(uri, datasets[0], KIND_TABLES, note, f"tables {prov.get('preset')} {time.strftime('%Y-%m-%d %H:%M')}")
    _retry(c.log_batch, run.info.run_id, params=[Param("preset", str(prov.get("preset"))),
                                                  Param("datasets", ",".join(datasets))])
    files = [p for p in Path(out_dir).rglob("*") if p.is_file() and "runs" not in p.relative_to(out_dir).parts]
    with tempfile.TemporaryDirectory(prefix="trajrobust-tables-") as tmp:
        for p in files:
            dest = Path(tmp) / p.relative_to(out_dir)
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(p.read_bytes())
        _retry(c.log_artifacts, run.info.run_id, tmp)
    _retry(c.set_terminated, run.info.run_id, "FINISHED")
    return run.info.run_id


def log_audit_run(uri: str, params: dict[str, str], result: Any, out_dir: Path) -> str:
    """An ``audit`` run (tag ``trajrobust.kind = audit``) in the dataset's experiment: its params
    (dataset, preset, seed, defense, train_attack, model_key, ...), one metric per objective and
    member (``audit.<objective>.<member>.attacked`` / ``.added`` / ``.success_rate``, ``member`` =
    ``worst`` for the worst case), the flags (1 = flagged) and ``out_dir``'s files as artifacts."""
    from mlflow.entities import Metric, Param

    uri = resolve_uri(uri)
    note = (f"`bench audit` of **{params['defense']}** ({params['train_attack']}), preset `{params['preset']}`, "
            f"seed {params['seed']}: {'flagged' if result.flagged else 'no flag'}")
    c = client(uri)
    run = _kind_run(uri, params["dataset"], KIND_AUDIT, note,
                    f"audit {params['defense']} {params['train_attack']} s{params['seed']}",
                    device=params.get("device", "cpu"), tags={S.tag("model_key"): params.get("model_key", "")})
    now = int(time.time() * 1000)
    metrics = []
    for r in result.summary.to_dict(orient="records"):
        for k in ("attacked", "added", "success_rate"):
            metrics.append(Metric(f"audit.{r['objective']}.{r['member']}.{k}", float(r[k]), now, 0))
    for o, flags in result.flags.items():
        for k, v in flags.items():
            metrics.append(Metric(f"audit.{o}.flag.{k}", float(bool(v)), now, 0))
    metrics.append(Metric("audit.flagged", float(result.flagged), now, 0))
    metrics.append(Metric("audit.seconds", float(result.seconds), now, 0))
    _retry(c.log_batch, run.info.run_id, metrics=metrics,
           params=[Param(k, str(v)) for k, v in sorted(params.items())])
    _retry(c.log_artifacts, run.info.run_id, str(out_dir))
    _retry(c.set_terminated, run.info.run_id, "FINISHED")
    return run.info.run_id


def load_audits(uri: str, datasets: list[str] | None = None, preset: str | None = None) -> pd.DataFrame:
    """One row per FINISHED audit run (params and ``audit.*`` metrics as columns; latest per
    dataset, preset, defense, train attack and seed)."""
    df = kind_frame(uri, KIND_AUDIT, datasets, preset, finished=True)
    if df.empty:
        return df
    df = df.rename(columns=lambda c: c[len("params."):] if c.startswith("params.") else
                   c[len("metrics."):] if c.startswith("metrics.") else c)
    df["model"] = _column(df, "model").fillna("lanegcn")  # audits from before predictors were plugins
    df = df.sort_values(["end_time", "run_id"]).drop_duplicates(
        ["dataset", "preset", "model", "defense", "train_attack", "seed"], keep="last")
    return df.sort_values(["dataset", "preset", "model", "defense", "train_attack", "seed"]).reset_index(drop=True)


def fail_run(uri: str, run_id: str, error: BaseException | str) -> None:
    text = error if isinstance(error, str) else "".join(traceback.format_exception(error))
    c = client(uri)
    with contextlib.suppress(Exception):
        _retry(c.set_tag, run_id, S.tag("error"), text[-4900:])
    _retry(c.set_terminated, run_id, "FAILED")


def run_name_of(defense: str, train_attack: str, seed: int, preset: str | None = None,
                budget: dict[str, Any] | None = None) -> str:
    """``ssat/ade/seed0 quick 20x2@80``: cell, preset label and evaluation budget (iterations x
    restarts @ subset), so runs that differ in either are told apart in the UI."""
    name = f"{defense}/{train_attack}/seed{seed}"
    if preset:
        name += f" {preset}"
    if budget:
        name += f" {budget.get('iterations')}x{budget.get('restarts')}@{budget.get('subset')}"
    return name


def spec_run_name(spec: Any, cfg: Any) -> str:
    model = getattr(spec, "model", "lanegcn")
    return run_name_of(spec.defense if model == "lanegcn" else f"{model}:{spec.defense}", spec.train_attack, spec.seed,
                       preset_label(cfg.preset, list(getattr(cfg, "overrides", None) or [])), spec.eval_budget)


def start_cell_run(uri: str, experiment_id: str, spec: Any, cfg: Any, test_attacks: list[str], result_key: str,
                   model_key: str, lock: Path | None = None, parent_run_id: str | None = None) -> str:
    """A RUNNING cell run with its name, params, tags and dataset splits (``bench run`` and matrix
    cells alike; the splits at the start, so the UI's Dataset column shows them while it runs)."""
    run_id = start_run(uri, experiment_id, run_name=spec_run_name(spec, cfg),
                       params=run_params(spec, cfg, test_attacks, result_key, model_key),
                       tags=cell_tags(spec, cfg, test_attacks, result_key, model_key, lock=lock,
                                      parent_run_id=parent_run_id))
    if spec.dataset_cache_keys:
        _retry(client(uri).log_inputs, run_id, datasets=split_inputs(spec), races=INSERT_RACES)
    return run_id


def begin_run(runner: Any, tracking_uri: str | None, test_attacks: list[str]) -> str:
    """A RUNNING cell run for ``runner``'s configured cell, created before the work starts (so the
    UI's start time and duration are the work's); end it with :func:`finish_run` or :func:`fail_run`."""
    from trajrobust.runkey import run_key

    uri = resolve_uri(tracking_uri)
    cfg = runner.cfg
    spec = runner.spec(cfg.defense, cfg.train_attack)
    return start_cell_run(uri, ensure_experiment(uri, spec.dataset), spec, cfg, test_attacks,
                          run_key(spec, "result", ",".join(test_attacks)), run_key(spec, "model"))


def log_run(result: Any, tracking_uri: str | None = None, epoch_log: list[dict[str, Any]] | None = None) -> str:
    """Log one finished ``bench run`` as a cell run; returns the MLflow run id."""
    uri = resolve_uri(tracking_uri)
    spec = result.spec
    exp = ensure_experiment(uri, spec.dataset)
    from trajrobust.settings import split_scoped

    tested = list(dict.fromkeys(split_scoped(a)[1] for a in result.attacks))  # registered names, not scopes
    run_id = start_cell_run(uri, exp, spec, result.config, tested, result.result_key, result.model_key)
    try:
        finish_run(uri, run_id, result, epoch_log)
    except BaseException as exc:
        fail_run(uri, run_id, exc)
        raise
    return run_id


# ---------------------------------------------------------------------------------------------
# Queries

def _search(uri: str, experiment_ids: list[str], filter_string: str) -> list[Any]:
    c = client(uri)
    out, token = [], None
    while True:
        page = _retry(c.search_runs, experiment_ids, filter_string=filter_string, max_results=1000,
                      page_token=token)
        out += list(page)
        token = page.token
        if not token:
            return out


def find_cell_runs(uri: str, experiment_id: str, result_key: str) -> list[Any]:
    """Every cell run (any status) with this result key."""
    return _search(uri, [experiment_id], f"tags.`{S.tag('result_key')}` = '{result_key}'")


def cell_status(uri: str, runs: list[Any]) -> str:
    """``finished`` | ``running`` (alive) | ``dead`` (RUNNING, owner gone) | ``failed`` | ``missing``."""
    statuses = [r.info.status for r in runs]
    if "FINISHED" in statuses:
        return "finished"
    running = [r for r in runs if r.info.status == "RUNNING"]
    if any(run_is_alive(r) for r in running):
        return "running"
    if running:
        return "dead"
    return "failed" if runs else "missing"


def latest(runs: list[Any]) -> Any:
    """The most recent run (end time, then start time, then id: deterministic)."""
    return max(runs, key=lambda r: (r.info.end_time or 0, r.info.start_time or 0, r.info.run_id))


def search_frame(uri: str, experiment_ids: list[str], filter_string: str) -> pd.DataFrame:
    """``mlflow.search_runs`` on the store at ``uri``: one row per run, columns ``run_id status
    start_time end_time`` and ``params.*``, ``tags.*``, ``metrics.*`` (times as epoch milliseconds,
    as the runs' own ``info`` has them)."""
    import mlflow

    previous = mlflow.get_tracking_uri() if mlflow.is_tracking_uri_set() else None
    mlflow.set_tracking_uri(uri)  # search_runs reads the global store
    try:
        df = _retry(mlflow.search_runs, experiment_ids=list(experiment_ids), filter_string=filter_string,
                    output_format="pandas")
    finally:
        if previous is not None:
            mlflow.set_tracking_uri(previous)
    for col in ("start_time", "end_time"):  # integer ns -> ms: exact, unlike float seconds x 1000
        if col in df:
            df[col] = pd.Series([None if pd.isna(t) else t.value // 1_000_000 for t in pd.to_datetime(df[col], utc=True)],
                                index=df.index, dtype=object)
    return df


def _column(df: pd.DataFrame, name: str, default: Any = None) -> pd.Series:
    return df[name] if name in df else pd.Series([default] * len(df), index=df.index, dtype=object)


def kind_frame(uri: str, kind: str, datasets: list[str] | None = None, preset: str | None = None,
               finished: bool = False) -> pd.DataFrame:
    """:func:`search_frame` over the runs of ``kind`` (tag ``trajrobust.kind``) in the datasets'
    experiments (all when None), of one preset (param) and, with ``finished``, FINISHED only."""
    uri = resolve_uri(uri)
    exps = experiments(uri)
    if datasets:
        exps = {d: e for d, e in exps.items() if d in datasets}
    if not exps:
        return pd.DataFrame()
    filt = f"tags.`{S.tag('kind')}` = '{kind}'"
    if finished:
        filt = "attributes.status = 'FINISHED' and " + filt
    if preset:
        filt += f" and params.preset = '{preset}'"
    return search_frame(uri, list(exps.values()), filt)


def load_cells(uri: str, datasets: list[str] | None = None, preset: str | None = None) -> pd.DataFrame:
    """One row per FINISHED cell run: run info, params and every schema metric as a column.

    Columns: ``run_id experiment_id dataset preset seed defense train_attack test_attacks result_key model_key
    defense_options start_time end_time``, the provenance tags, then the metric names (sorted).
    Sorted deterministically.
    """
    empty = pd.DataFrame(columns=["run_id", "dataset", "preset", "seed", "defense", "train_attack"])
    runs = kind_frame(uri, KIND_CELL, datasets, preset, finished=True)
    if runs.empty:
        return empty
    df = pd.DataFrame({"run_id": runs["run_id"], "experiment_id": _column(runs, "experiment_id")})
    for name in ("dataset", "preset", "seed", "defense", "train_attack", "test_attacks", "result_key", "model_key"):
        df[name] = _column(runs, f"params.{name}")
    df["seed"] = df["seed"].fillna(0).astype(int)
    df["model"] = _column(runs, "params.model").fillna("lanegcn")  # runs from before predictors were plugins
    df["defense_options"] = _column(runs, "params.defense_options").fillna("{}")
    for name in ("limits_source", "over_limits", "eval_settings"):  # the threat model (runs since they existed)
        if f"params.{name}" in runs:
            df[name] = _column(runs, f"params.{name}")
    if f"tags.{S.tag(FACTS_COLUMN)}" in runs:  # runs since the tag existed (trajrobust.tracking.facts)
        df[FACTS_COLUMN] = _column(runs, f"tags.{S.tag(FACTS_COLUMN)}").fillna("")
    df["start_time"], df["end_time"] = runs["start_time"], runs["end_time"]
    for k in ("git_commit", "git_dirty", "version", "torch_version", "mlflow_version", "python_version", "device"):
        df[S.tag(k)] = _column(runs, f"tags.{S.tag(k)}").fillna("")
    metrics = sorted(c for c in runs.columns if c.startswith("metrics."))
    df = pd.concat([df, runs[metrics].rename(columns=lambda c: c[len("metrics."):])], axis=1)
    return df.sort_values(["dataset", "preset", "defense", "train_attack", "seed", "end_time", "run_id"],
                          kind="mergesort").reset_index(drop=True)


def load_matrix_runs(uri: str, datasets: list[str] | None = None, preset: str | None = None) -> list[dict[str, Any]]:
    """The ``bench matrix`` invocations that ran to their end (FINISHED, or FAILED when a cell
    failed): status, params and metrics, oldest first."""
    runs = kind_frame(uri, KIND_MATRIX, datasets, preset)
    out = []
    for r in runs.to_dict("records"):
        if r["status"] not in ("FINISHED", "FAILED"):
            continue
        row = {"run_id": r["run_id"], "status": r["status"], "start_time": r["start_time"], "end_time": r["end_time"]}
        for prefix in ("params.", "metrics."):  # a run has only the params and metrics it logged
            row.update({k[len(prefix):]: v for k, v in r.items() if k.startswith(prefix) and not pd.isna(v)})
        out.append(row)
    out.sort(key=lambda r: (r["start_time"] or 0, r["run_id"]))
    return out


def download_records(uri: str, run_id: str) -> pd.DataFrame:
    """A cell's per-scenario records (``records.parquet``)."""
    c = client(resolve_uri(uri))
    with tempfile.TemporaryDirectory(prefix="trajrobust-records-") as tmp:
        path = c.download_artifacts(run_id, "records.parquet", tmp)
        return pd.read_parquet(path)


def download_config(uri: str, run_id: str) -> dict[str, Any]:
    """A cell's logged ``config.json`` (empty for a run logged before it existed)."""
    c = client(resolve_uri(uri))
    with tempfile.TemporaryDirectory(prefix="trajrobust-config-") as tmp:
        try:
            path = c.download_artifacts(run_id, "config.json", tmp)
        except Exception:
            return {}
        return json.loads(Path(path).read_text())


def load_audit_documents(uri: str, datasets: list[str] | None = None, preset: str | None = None) -> list[dict[str, Any]]:
    """The latest FINISHED audit run per (dataset, preset, model, defense, train attack, seed): its params
    and its logged ``audit.json`` (``doc``: summary, flags, checks, curves, settings)."""
    runs = load_audits(uri, datasets, preset)
    out = []
    c = client(resolve_uri(uri))
    for r in runs.to_dict("records"):
        with tempfile.TemporaryDirectory(prefix="trajrobust-audit-") as tmp:
            path = c.download_artifacts(r["run_id"], "audit.json", tmp)
            doc = json.loads(Path(path).read_text())
        out.append({"run_id": r["run_id"], "dataset": r["dataset"], "preset": r["preset"], "seed": int(r["seed"]),
                    "defense": r["defense"], "train_attack": r["train_attack"], "model_key": r.get("model_key"),
                    **({"model": r["model"]} if r.get("model", "lanegcn") != "lanegcn" else {}), "doc": doc})
    return out


def download_export(uri: str, run_id: str, attack: str) -> dict[str, np.ndarray] | None:
    """A cell's logged export arrays for ``attack`` (None when the run has none)."""
    c = client(resolve_uri(uri))
    with tempfile.TemporaryDirectory(prefix="trajrobust-export-") as tmp:
        try:
            path = c.download_artifacts(run_id, f"exports/{attack}.npz", tmp)
        except Exception:
            return None
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}


@contextlib.contextmanager
def model_lock(cache_dir: str | os.PathLike, model_key: str) -> Iterator[None]:
    """Held while a model is trained or loaded, so two workers never train the same model at once."""
    with FileLock(model_lock_path(cache_dir, model_key)):
        yield
