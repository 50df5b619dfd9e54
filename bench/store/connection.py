"""The MLflow store: its URI, a client that survives concurrent writers, one experiment per dataset.

The store is MLflow's: ``sqlite:///mlflow.db`` in the working directory unless ``--tracking-uri``
or ``MLFLOW_TRACKING_URI`` says otherwise (``http://HOST:PORT`` for an ``mlflow server`` shared by
several machines). One experiment per dataset, ``trajrobust-<dataset>``; one MLflow run per
*cell*, i.e. one trained model evaluated on all its test attacks, with per-attack metrics named by
:mod:`trajrobust.store.schema`.
"""

from __future__ import annotations

import functools
import logging
import os
import time
import warnings
from pathlib import Path
from typing import Any, Callable

from trajrobust.store.locks import FileLock

DEFAULT_URI = "sqlite:///mlflow.db"
KIND_CELL = "cell"
KIND_MATRIX = "matrix"
KIND_TABLES = "tables"
KIND_AUDIT = "audit"
KIND_TRANSFER = "transfer"
KIND_CERTIFY = "certify"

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
    store_folder(path)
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


def store_folder(path: Path) -> None:
    """Create the folder of the sqlite store ``path`` (and check a file can be made in it), or say
    which option points where it cannot be, before any work is done."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        probe = path.parent / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise RuntimeError(f"--tracking-uri sqlite:///{path}: the store's folder {path.parent} is not a writable "
                           f"folder ({exc.strerror or exc})") from None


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
        store_folder(path)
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
