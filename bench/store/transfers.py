"""``transfer`` runs (``bench transfer``, :mod:`trajrobust.transfer`): one per dataset, preset, seed
and set of predictors, holding the rows as metrics and as ``transfer.json``; ``bench tables``
reads them back (:func:`load_transfer_documents`) for ``table_transfer.md``."""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

from trajrobust.store.connection import KIND_TRANSFER, _retry, client, resolve_uri
from trajrobust.store.queries import artifact_bytes, kind_frame
from trajrobust.store.schema import TRANSFER_ROW_FIELDS
from trajrobust.store.session import _kind_run


def start_transfer_run(uri: str, params: dict[str, str]) -> str:
    """A RUNNING ``transfer`` run in the dataset's experiment, created before the work;
    :func:`finish_transfer_run` ends it (through :func:`trajrobust.store.tracked`)."""
    note = f"`bench transfer` of {params['models']}, preset `{params['preset']}`, seed {params['seed']}: running"
    run = _kind_run(resolve_uri(uri), params["dataset"], KIND_TRANSFER, note,
                    f"transfer {params['models']} s{params['seed']}", device=params.get("device", "cpu"))
    return run.info.run_id


def finish_transfer_run(uri: str, run_id: str, params: dict[str, str], doc: dict[str, Any]) -> None:
    """The params, one metric per row and value (``transfer.<source>.<target>.<attack>.<value>``),
    ``doc`` as ``transfer.json``; then FINISHED."""
    from mlflow.entities import Metric, Param

    c = client(resolve_uri(uri))
    now = int(time.time() * 1000)
    metrics = [Metric(f"transfer.{r['source']}.{r['target']}.{r['attack']}.{k}", float(r[k]), now, 0)
               for r in doc["rows"] for k in TRANSFER_ROW_FIELDS[4:]]
    metrics.append(Metric("transfer.seconds", float(doc["seconds"]), now, 0))
    _retry(c.log_batch, run_id, metrics=metrics, params=[Param(k, str(v)) for k, v in sorted(params.items())])
    with tempfile.TemporaryDirectory(prefix="trajrobust-transfer-") as tmp:
        path = Path(tmp) / "transfer.json"
        path.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
        _retry(c.log_artifact, run_id, str(path))
    _retry(c.set_tag, run_id, "mlflow.note.content",
           f"`bench transfer` of {params['models']}, preset `{params['preset']}`, seed {params['seed']}: "
           f"{len(doc['rows'])} rows")
    _retry(c.set_terminated, run_id, "FINISHED")


def load_transfer_documents(uri: str, datasets: list[str] | None = None,
                            preset: str | None = None) -> list[dict[str, Any]]:
    """The latest FINISHED transfer run per (dataset, preset, seed, predictors): its params and its
    ``transfer.json`` (``doc``: rows, model keys, seconds), sorted."""
    df = kind_frame(uri, KIND_TRANSFER, datasets, preset, finished=True)
    if df.empty:
        return []
    df = df.rename(columns=lambda col: col[len("params."):] if col.startswith("params.") else col)
    df = df.sort_values(["end_time", "run_id"]).drop_duplicates(["dataset", "preset", "seed", "models"], keep="last")
    out = []
    for r in df.sort_values(["dataset", "preset", "seed", "models"]).to_dict("records"):
        blob = artifact_bytes(uri, r["run_id"], "transfer.json")
        if blob is None:  # a FINISHED transfer run always logged it: its files were not copied with the store
            raise ValueError(f"{uri}: transfer run {r['run_id']} has no transfer.json artifact")
        doc = json.loads(blob.decode())
        out.append({"run_id": r["run_id"], "dataset": r["dataset"], "preset": r["preset"], "seed": int(r["seed"]),
                    "models": r["models"], "doc": doc})
    return out

