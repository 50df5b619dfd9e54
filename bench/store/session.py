"""A run's life in the store: start (params, tags, inputs), finish (metrics, artifacts, exports) or fail;
the tables, audit and matrix runs beside the cells."""

from __future__ import annotations

import contextlib
import io
import json
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any, Callable, TypeVar

import numpy as np
import pandas as pd

from trajrobust.registry import DEFAULT_PREDICTOR
from trajrobust.runkey import run_key
from trajrobust.store import schema as S
from trajrobust.store.connection import (
    INSERT_RACES,
    KIND_AUDIT,
    KIND_CELL,
    KIND_TABLES,
    _retry,
    client,
    ensure_experiment,
    resolve_uri,
)
from trajrobust.store.facts import FACTS_COLUMN
from trajrobust.store.liveness import Heartbeat, LiveMetrics
from trajrobust.store.provenance import defense_facts_tag, environment_tags, plugin_tags

T = TypeVar("T")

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
            "model": getattr(spec, "model", DEFAULT_PREDICTOR), "result_key": result_key, "model_key": model_key, "label_fraction": str(spec.label_fraction),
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
    model = getattr(spec, "model", DEFAULT_PREDICTOR)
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


def start_audit_run(uri: str, params: dict[str, str]) -> str:
    """A RUNNING ``audit`` run (tag ``trajrobust.kind = audit``) in the dataset's experiment, created
    before the audit's work; :func:`finish_audit_run` ends it (through :func:`tracked`)."""
    note = (f"`bench audit` of **{params['defense']}** ({params['train_attack']}), preset `{params['preset']}`, "
            f"seed {params['seed']}: running")
    run = _kind_run(resolve_uri(uri), params["dataset"], KIND_AUDIT, note,
                    f"audit {params['defense']} {params['train_attack']} s{params['seed']}",
                    device=params.get("device", "cpu"), tags={S.tag("model_key"): params.get("model_key", "")})
    return run.info.run_id


def finish_audit_run(uri: str, run_id: str, params: dict[str, str], result: Any, out_dir: Path) -> None:
    """The audit's params (dataset, preset, seed, defense, train_attack, model_key, members, ...), one
    metric per objective and member (``audit.<objective>.<member>.attacked`` / ``.added`` /
    ``.success_rate``, ``member`` = ``worst`` for the worst case), the flags (1 = flagged) and
    ``out_dir``'s files as artifacts; then FINISHED."""
    from mlflow.entities import Metric, Param

    c = client(resolve_uri(uri))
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
    _retry(c.log_batch, run_id, metrics=metrics, params=[Param(k, str(v)) for k, v in sorted(params.items())])
    note = (f"`bench audit` of **{params['defense']}** ({params['train_attack']}), preset `{params['preset']}`, "
            f"seed {params['seed']}: {'flagged' if result.flagged else 'no flag'}")
    _retry(c.set_tag, run_id, "mlflow.note.content", note)
    _retry(c.log_artifacts, run_id, str(out_dir))
    _retry(c.set_terminated, run_id, "FINISHED")


def log_audit_run(uri: str, params: dict[str, str], result: Any, out_dir: Path) -> str:
    """An audit already done, logged in one go (:func:`start_audit_run` + :func:`finish_audit_run`)."""
    run_id = start_audit_run(uri, params)
    tracked(resolve_uri(uri), run_id, lambda: result, lambda r, _: finish_audit_run(uri, run_id, params, r, out_dir))
    return run_id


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
    model = getattr(spec, "model", DEFAULT_PREDICTOR)
    return run_name_of(spec.defense if model == DEFAULT_PREDICTOR else f"{model}:{spec.defense}", spec.train_attack, spec.seed,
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


def tracked(uri: str, run_id: str, work: Callable[[], T], finish: Callable[[T, int], None], runner: Any = None) -> T:
    """A started run's life: alive while ``work()`` runs (a heartbeat, and ``runner``'s epoch
    metrics as they come when a runner is given), then ``finish(result, live_steps_logged)``; or
    FAILED with the error, which is raised again. ``bench run``, the matrix's cells and ``bench
    audit`` all end their runs here, so a run is never left RUNNING by a failure."""
    try:
        live_metrics = LiveMetrics(uri, run_id, runner) if runner is not None else contextlib.nullcontext()
        with Heartbeat(uri, run_id), live_metrics as live:
            result = work()
        finish(result, live.logged if live is not None else 0)
        return result
    except BaseException as exc:
        with contextlib.suppress(Exception):  # the store itself failed: the dead lock still marks the run
            fail_run(uri, run_id, exc)
        raise


def track_cell(uri: str, run_id: str, runner: Any, work: Callable[[], Any]) -> Any:
    """:func:`tracked` for a cell: ``work()`` returns the runner's result, logged by :func:`finish_run`."""
    return tracked(uri, run_id, work, lambda result, logged: finish_run(uri, run_id, result, runner.epoch_log,
                                                                           steps_logged=logged), runner)


def end_run(uri: str, run_id: str, metrics: dict[str, float], ok: bool) -> None:
    """Log a run's summary ``metrics`` and end it FINISHED (``ok``) or FAILED."""
    from mlflow.entities import Metric

    c = client(uri)
    now = int(time.time() * 1000)
    _retry(c.log_batch, run_id, metrics=[Metric(k, float(v), now, 0) for k, v in metrics.items()])
    _retry(c.set_terminated, run_id, "FINISHED" if ok else "FAILED")
