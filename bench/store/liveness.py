"""Liveness of running cells (for ``bench matrix`` resumption) and their live metrics.

A worker holds an exclusive ``flock`` on the cell's lock file (``<cache>/locks/cells/<result
key>.lock``) for as long as the cell runs, and a thread refreshes the run's
``trajrobust.heartbeat`` tag every :func:`heartbeat_interval` seconds. A RUNNING run whose lock file
on this host can be locked is dead, not a guess. A run from another host whose lock file is not
visible here (or whose file system does not share locks) is dead when its heartbeat is older than
:func:`heartbeat_stale` seconds.
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
from pathlib import Path
from typing import Any

from trajrobust.store import schema as S
from trajrobust.store.connection import _retry, client
from trajrobust.store.locks import lock_is_held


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
