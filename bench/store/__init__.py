"""The only package that imports mlflow: the store's connection, a run's life in it (start, heartbeat,
finish or fail), liveness, locks, queries, the logged schema, and the exports that stand in for a
store (:mod:`.source`).

``from trajrobust import store`` gives the public names of its modules (``store.load_cells``...).
mlflow itself is imported inside the functions that talk to it, so importing this package (and the
``bench`` CLI) stays fast.
"""
# ruff: noqa: F401  (the package re-exports its modules' public names)

from trajrobust.store.connection import (
    DEFAULT_URI, EXPERIMENT_KIND, EXPERIMENT_KIND_TAG, INSERT_RACES, KIND_AUDIT, KIND_CELL, KIND_CERTIFY, KIND_MATRIX,
    KIND_TABLES, KIND_TRANSFER, RACES, client, ensure_experiment, experiment_name, experiments, open_sqlite_store, quiet_mlflow,
    resolve_uri, sqlite_path, store_folder,
)
from trajrobust.store.provenance import defense_facts_tag, environment_tags, git_info, plugin_tags, versions
from trajrobust.store.locks import FileLock, cell_lock_path, lock_is_held, model_lock, model_lock_path
from trajrobust.store.liveness import (
    Heartbeat, LiveMetrics, heartbeat_interval, heartbeat_stale, mark_dead, run_is_alive,
)
from trajrobust.store.session import (
    T, begin_run, cell_note, cell_tags, end_run, export_subset, fail_run, finish_audit_run, finish_run,
    log_audit_run, log_run, log_tables_run, preset_label, run_name_of, run_params, spec_run_name, split_inputs,
    start_audit_run, start_cell_run, start_run, track_cell, tracked,
)
from trajrobust.store.queries import (
    artifact_bytes, cell_status, download_config, download_export, download_records, find_cell_runs, kind_frame, latest,
    download_weights, load_audit_documents, load_audits, load_cells, load_matrix_runs, running_runs, search_frame,
    weights_index,
)
from trajrobust.store.transfers import finish_transfer_run, load_transfer_documents, start_transfer_run
