"""Where matrix tasks run: ``sequential`` (this process), ``process`` (``--jobs N`` spawned workers) or
``submitit`` (Slurm through submitit's AutoExecutor, local processes where there is no Slurm).

``auto`` (the default) is ``process`` with one worker per ``torch_threads`` cores on a CPU and
``sequential`` on a GPU or for a single task. Each cell runs with the same torch thread count
whatever the executor, so its numbers do not depend on it (the thread count is part of the model key).
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from trajrobust.matrix.config import MatrixConfig
from trajrobust.matrix.worker import Task, _failed, run_task
from trajrobust import cachepaths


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
        folder = Path(mc.submitit_folder or cachepaths.submitit_dir(mc.cache_dir)).resolve()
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
