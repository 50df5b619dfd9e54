"""scripts/apolloscape_results.sh, the one command that reproduces results/apolloscape: its two
matrix calls (LaneGCN's grid and Trajectron++'s originals, side by side), then the tables; a failed
matrix stops it before the tables; a wrong folder is refused. A stand-in ``bench`` records the calls."""

import hashlib
import os
import signal
import subprocess
import time
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "apolloscape_results.sh"


def _release(tmp: Path) -> Path:
    root = tmp / "apollo"
    (root / "prediction_train").mkdir(parents=True)
    data = b"1 1 1 0.0 0.0 0 4 2 1.5 0.0\r\n"
    (root / "prediction_train" / "result_9048_1_frame.txt").write_bytes(data)
    (root / "SHA256SUMS").write_text(f"{hashlib.sha256(data).hexdigest()}  prediction_train/result_9048_1_frame.txt\n")
    return root


def _run(tmp: Path, *args: str, fail: str = "", fail_rc: int = 3) -> tuple[subprocess.CompletedProcess, list[str]]:
    bin_dir = tmp / "bin"
    bin_dir.mkdir(exist_ok=True)
    log = tmp / "calls.log"
    fake = bin_dir / "bench"
    # each call appends its arguments; FAIL_ON=word makes the call whose arguments hold it fail
    fake.write_text('#!/usr/bin/env bash\necho "$*" >> "$CALLS"\n'
                    'if [ -n "$FAIL_ON" ] && [[ " $* " == *" $FAIL_ON "* ]]; then exit "${FAIL_RC:-3}"; fi\n')
    fake.chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "CALLS": str(log), "FAIL_ON": fail,
           "FAIL_RC": str(fail_rc)}
    res = subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, env=env, timeout=60)
    return res, (log.read_text().splitlines() if log.exists() else [])


def test_both_matrices_then_the_tables(tmp_path):
    root = _release(tmp_path)
    res, calls = _run(tmp_path, str(root), str(tmp_path / "out"), "--quiet")
    assert res.returncode == 0, res.stderr
    grid = [c for c in calls if c.startswith("matrix") and "--models trajectron" not in c]
    traj = [c for c in calls if c.startswith("matrix") and "--models trajectron" in c]
    assert len(grid) == 1 and len(traj) == 1 and len(calls) == 3
    assert f"--root {root}" in grid[0] and "--preset real --seeds 0,1,2" in grid[0] and grid[0].endswith("--quiet")
    assert "--defenses original --executor sequential" in traj[0] and traj[0].endswith("--quiet")
    assert calls[-1] == f"tables --out {tmp_path / 'out'} --dataset apolloscape --preset real --export-runs"


def test_a_failed_matrix_stops_before_the_tables(tmp_path):
    root = _release(tmp_path)
    for word in ("trajectron", "0,1,2"):  # Trajectron++'s call alone; then both calls
        (tmp_path / "calls.log").unlink(missing_ok=True)
        res, calls = _run(tmp_path, str(root), str(tmp_path / "out"), fail=word)
        assert res.returncode == 1 and "run this again to resume" in res.stderr
        assert not any(c.startswith("tables") for c in calls)


def test_a_wrong_folder_or_a_changed_release_is_refused(tmp_path):
    res, calls = _run(tmp_path, str(tmp_path / "nowhere"))
    assert res.returncode == 2 and "no such folder" in res.stderr and not calls
    root = _release(tmp_path)
    (root / "prediction_train" / "result_9048_1_frame.txt").write_bytes(b"changed\r\n")
    res, calls = _run(tmp_path, str(root))
    assert res.returncode == 2 and "differ from its SHA256SUMS" in res.stderr and not calls
    res, calls = _run(tmp_path, str(root), "--quiet")
    assert res.returncode == 2 and "give OUT" in res.stderr


def test_bad_input_says_fix_it_not_resume(tmp_path):
    root = _release(tmp_path)
    res, calls = _run(tmp_path, str(root), str(tmp_path / "out"), fail="0,1,2", fail_rc=2)
    assert res.returncode == 1 and "fix the error above" in res.stderr and "resume" not in res.stderr
    assert not any(c.startswith("tables") for c in calls)


def test_options_the_tables_would_not_follow_are_refused_before_any_work(tmp_path):
    root = _release(tmp_path)
    out = str(tmp_path / "out")
    for opts in (["--set", "train.epochs=2"], ["--models", "lanegcn"], ["--defenses=all"], ["--preset", "quick"]):
        res, calls = _run(tmp_path, str(root), out, *opts)
        assert res.returncode == 2 and "sets that itself" in res.stderr and not calls, opts
    res, calls = _run(tmp_path, str(root), out, "--tracking-uri=sqlite:///x.db")
    assert res.returncode == 2 and "MLFLOW_TRACKING_URI" in res.stderr and not calls
    res, calls = _run(tmp_path, str(root), out, "--jobs", "2", "--quiet")  # allowed: they reach both calls
    assert res.returncode == 0 and sum("--jobs 2 --quiet" in c for c in calls) == 2
    (tmp_path / "calls.log").unlink()
    res, calls = _run(tmp_path, str(root), out, "--plan")  # plans only: no tables of an empty store
    assert res.returncode == 0 and len(calls) == 2 and not any(c.startswith("tables") for c in calls)


def test_no_root_an_empty_out_or_a_foreign_out_folder_is_refused(tmp_path):
    res, calls = _run(tmp_path)
    assert res.returncode == 2 and "usage:" in res.stderr and not calls
    root = _release(tmp_path)
    res, calls = _run(tmp_path, str(root), "")
    assert res.returncode == 2 and "OUT is empty" in res.stderr and not calls
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine\n")
    res, calls = _run(tmp_path, str(root), str(foreign))
    assert res.returncode == 2 and "no meta.json" in res.stderr and not calls


def test_a_file_the_sums_do_not_list_is_refused(tmp_path):
    root = _release(tmp_path)
    (root / "prediction_train" / "result_9999_1_frame.txt").write_bytes(b"1 1 1 0.0 0.0 0 4 2 1.5 0.0\r\n")
    res, calls = _run(tmp_path, str(root), str(tmp_path / "out"))
    assert res.returncode == 2 and "does not list" in res.stderr and "result_9999_1_frame.txt" in res.stderr
    assert not calls


def test_sigterm_stops_both_matrix_calls(tmp_path):
    root = _release(tmp_path)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    pids = tmp_path / "pids"
    (bin_dir / "bench").write_text('#!/usr/bin/env bash\necho $$ >> "$PIDS"\nexec sleep 60\n')
    (bin_dir / "bench").chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}", "PIDS": str(pids)}
    script = subprocess.Popen(["bash", str(SCRIPT), str(root), str(tmp_path / "out")], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and len(pids.read_text().split() if pids.exists() else []) < 2:
        time.sleep(0.1)
    started = [int(p) for p in pids.read_text().split()]
    assert len(started) == 2
    script.send_signal(signal.SIGTERM)
    assert script.wait(timeout=20) == 143

    def alive(pid: int) -> bool:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
        except FileNotFoundError:
            return False
        return state != "Z"

    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(alive(p) for p in started):
        time.sleep(0.1)
    assert not any(alive(p) for p in started), "a bench matrix call outlived the script"
