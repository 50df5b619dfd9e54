"""A SIGKILL at any point of `bench tables`, `bench leaderboard --add` or `--site` leaves the previous
output complete and unchanged (issue 26, cases 14 and 15).

Each command runs in a child process whose every rename (``os.replace``, ``os.rename``, and the
folder swap) is counted; the child kills itself with SIGKILL just before the N-th one. A first run
with no kill gives the count, and the kills fall at the first write, in the middle, at the last
file and at the swap itself."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from trajrobust.io import replace_dir, staging_dir

pytestmark = pytest.mark.slow  # SIGKILLs real bench processes at every write (CI runs it)

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "results" / "smoke"

CHILD = r"""
import atexit, os, signal, sys
kill_at, count = int(sys.argv[1]), [0]
def counted(f):
    def g(*a, **k):
        count[0] += 1
        if count[0] == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
        return f(*a, **k)
    return g
os.replace, os.rename = counted(os.replace), counted(os.rename)
import trajrobust.io as tio
tio._exchange = counted(tio._exchange)
atexit.register(lambda: print(f"RENAMES {count[0]}"))
from trajrobust.cli import main
sys.exit(main(sys.argv[2:]))
"""


def bench_counted(kill_at: int, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MLFLOW_TRACKING_URI": "sqlite:////nonexistent/never-used.db"}
    return subprocess.run([sys.executable, "-c", CHILD, str(kill_at), *args], capture_output=True, text=True,
                          env=env, timeout=600)


def renames_of(proc: subprocess.CompletedProcess) -> int:
    assert proc.returncode == 0, proc.stderr[-2000:]
    return int(proc.stdout.rsplit("RENAMES ", 1)[1].split()[0])


def snapshot(folder: Path) -> dict[str, str]:
    """Every entry under ``folder`` (staging leftovers beside it are not in it) and its content hash."""
    return {p.relative_to(folder).as_posix(): (hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir")
            for p in sorted(folder.rglob("*"))}


def kill_points(total: int) -> list[int]:
    return sorted({1, max(total // 2, 1), max(total - 1, 1), total})


def assert_survives_kills(folder: Path, *args: str) -> None:
    """Run the command to completion once (its output is the 'previous' one), then kill a rerun at
    each point: the folder must be exactly as it was, and a last full run must clean up after them."""
    total = renames_of(bench_counted(10**9, *args))
    before = snapshot(folder)
    assert before
    for n in kill_points(total):
        proc = bench_counted(n, *args)
        assert proc.returncode == -9, f"kill at rename {n} of {total}: the child ended with {proc.returncode}"
        assert snapshot(folder) == before, f"kill at rename {n} of {total} changed {folder}"
    assert renames_of(bench_counted(10**9, *args)) == total
    assert set(snapshot(folder)) == set(before)  # the same files (a provenance line may name a newer time)
    assert not [p for p in folder.parent.iterdir() if ".staging-" in p.name or p.name.endswith(".previous")]


@pytest.mark.skipif(not (SMOKE / "runs").is_dir(), reason="needs the committed smoke export")
def test_a_killed_bench_tables_leaves_the_previous_output_whole(tmp_path):
    out = tmp_path / "tables"
    assert_survives_kills(out, "tables", "--from", str(SMOKE / "runs"), "--out", str(out), "--bootstrap", "10",
                          "--allow-dirty")


@pytest.mark.skipif(not (SMOKE / "runs").is_dir(), reason="needs the committed smoke export")
def test_a_killed_leaderboard_add_leaves_the_previous_cards_whole(tmp_path):
    cards = tmp_path / "smoke"
    shutil.copytree(SMOKE / "leaderboard", cards / "leaderboard")
    assert_survives_kills(cards / "leaderboard", "leaderboard", "--from", str(SMOKE / "runs"), "--add", "ssat,original",
                          "--replace", "--cards", str(cards), "--bootstrap", "10")


def test_a_killed_site_build_leaves_the_previous_page_whole(tmp_path):
    site = tmp_path / "site"
    assert_survives_kills(site, "leaderboard", "--site", str(site), "--cards", str(ROOT / "results"))


def test_a_swap_cut_between_its_two_renames_is_undone(tmp_path, monkeypatch):
    """Where the system cannot swap two folders in one step, replace_dir renames twice; a kill between
    them leaves only ``.NAME.previous``, which the next writer's staging_dir puts back."""
    import trajrobust.io as tio

    target = tmp_path / "out"
    target.mkdir()
    (target / "a.txt").write_text("old")
    staged = staging_dir(target, keep=lambda rel: True)
    (staged / "a.txt").unlink()
    (staged / "a.txt").write_text("new")
    monkeypatch.setattr(tio, "_exchange", lambda a, b: False)
    real_rename, calls = os.rename, []

    def cut(src, dst):
        calls.append(src)
        if len(calls) == 2:
            raise KeyboardInterrupt  # stands for the kill between the renames
        real_rename(src, dst)

    monkeypatch.setattr(os, "rename", cut)
    with pytest.raises(KeyboardInterrupt):
        replace_dir(staged, target)
    monkeypatch.setattr(os, "rename", real_rename)
    assert not target.exists() and (tmp_path / ".out.previous").is_dir()
    again = staging_dir(target, keep=lambda rel: True)
    assert (target / "a.txt").read_text() == "old" and (again / "a.txt").read_text() == "old"
    assert not (tmp_path / ".out.previous").exists()


def test_staging_removes_what_a_killed_writer_left_but_not_a_live_ones(tmp_path):
    target = tmp_path / "out"
    dead = tmp_path / ".out.staging-999999999-abc"
    live = tmp_path / f".out.staging-{os.getpid()}-abc"
    dead.mkdir()
    live.mkdir()
    staged = staging_dir(target)
    assert not dead.exists() and live.is_dir() and staged.is_dir() and not any(staged.iterdir())


def test_a_symlinked_output_folder_is_refused_not_followed(tmp_path):
    real = tmp_path / "elsewhere"
    real.mkdir()
    (real / "precious.txt").write_text("keep")
    link = tmp_path / "out"
    link.symlink_to(real)
    staged = staging_dir(link)
    with pytest.raises(ValueError, match="not a folder .*symlink"):
        replace_dir(staged, link)
    assert (real / "precious.txt").read_text() == "keep" and link.is_symlink()


def test_a_symlinked_folder_inside_an_output_is_refused_and_its_target_untouched(tmp_path):
    """`bench tables --out` wrote 20 files into the folder a planted `out/paper` link pointed to, and
    `--add` rewrote cards through a linked `leaderboard/synthetic`."""
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "x.md").write_text("keep")
    out = tmp_path / "out"
    out.mkdir()
    (out / "paper").symlink_to(victim)
    with pytest.raises(ValueError, match="paper: a symlink in the output folder"):
        staging_dir(out, keep=lambda rel: True)
    assert [p.name for p in victim.iterdir()] == ["x.md"] and not [p for p in tmp_path.iterdir() if "staging" in p.name]


def _smoke_cards(tmp_path: Path) -> Path:
    folder = tmp_path / "smoke"
    shutil.copytree(SMOKE / "leaderboard", folder / "leaderboard")
    return folder


@pytest.mark.skipif(not (SMOKE / "leaderboard").is_dir(), reason="needs the committed smoke cards")
def test_the_site_reads_no_card_through_a_symlinked_folder(tmp_path):
    from trajrobust.report.site import card_paths

    outside = _smoke_cards(tmp_path / "elsewhere")
    cards = tmp_path / "cards"
    (cards / "leaderboard").mkdir(parents=True)
    (cards / "leaderboard" / "synthetic").symlink_to(outside / "leaderboard" / "synthetic")
    with pytest.raises(ValueError, match="a symlinked folder among the cards"):
        card_paths(cards)


@pytest.mark.skipif(not (SMOKE / "leaderboard").is_dir(), reason="needs the committed smoke cards")
def test_the_site_refuses_hand_edited_ranks_and_labels_overridden_fixtures(tmp_path):
    import json

    from trajrobust.report.site import card_paths, check_groups, is_fixture, load_cards, publishable

    folder = _smoke_cards(tmp_path)
    paths = card_paths(folder)
    card = json.loads(paths[0].read_text())
    first = next(p for p in paths if json.loads(p.read_text())["rank"] == 1)
    if paths[0] != first:
        card["rank"] = 1  # two rank 1s, no rank n
        paths[0].write_text(json.dumps(card))
    else:
        card["rank"] = len(paths) + 3
        paths[0].write_text(json.dumps(card))
    with pytest.raises(ValueError, match=r"the ranks of .* are \[.*\], not 1\.\."):
        check_groups(load_cards(folder))
    assert is_fixture("smoke[train.epochs=2]") and is_fixture("smoke") and not is_fixture("quick")
    assert publishable([{"preset": "smoke[train.epochs=2]"}, {"preset": "quick"}]) == [{"preset": "quick"}]


@pytest.mark.skipif(not (SMOKE / "leaderboard").is_dir(), reason="needs the committed smoke cards")
def test_add_replace_without_a_picture_removes_the_old_one_and_two_adds_at_once_both_land(tmp_path):
    import copy
    import json
    import threading

    from trajrobust.report.admission import add_entries
    from trajrobust.report.site import card_paths

    folder = _smoke_cards(tmp_path)
    cards = {p.stem: json.loads(p.read_text()) for p in card_paths(folder)}
    pictures = {p.stem for p in card_paths(folder)[0].parent.glob("*.png")}
    assert "original" in pictures
    add_entries([copy.deepcopy(cards["original"])], folder, figures={}, replace=True)
    assert not (card_paths(folder)[0].parent / "original.png").exists()  # was: the old entry's picture kept

    def entry(name: str) -> dict:
        e = copy.deepcopy(cards["original"])
        e["defense"], e["name"] = name, name
        return e

    errors = []

    def add(name: str) -> None:
        try:
            add_entries([entry(name)], folder)
        except Exception as exc:  # noqa: BLE001 (reported below)
            errors.append(exc)

    threads = [threading.Thread(target=add, args=(n,)) for n in ("plugin-a", "plugin-b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    names = {p.stem for p in card_paths(folder)}
    assert not errors and {"plugin-a", "plugin-b"} <= names  # was: one of the two lost, both exit 0
