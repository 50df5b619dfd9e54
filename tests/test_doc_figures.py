"""Every result figure the README and docs/ quote is rendered from the committed results folders
(scripts/render_doc_figures.py, trajrobust.report.docfigures): a block that differs from what the
script renders fails here, naming the file and the block."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from trajrobust.report import docfigures

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "render_doc_figures.py"


def test_every_quoted_figure_is_what_the_results_files_give():
    stale = docfigures.render_all(ROOT, write=False)
    assert not stale, f"stale result figures (run python scripts/render_doc_figures.py): {stale}"


def test_every_block_is_used_somewhere():
    used = {m.group("name") for p in docfigures.doc_files(ROOT) for m in docfigures.BLOCK.finditer(p.read_text())}
    assert used == set(docfigures.RENDERERS), f"renderers no doc uses: {sorted(set(docfigures.RENDERERS) - used)}"


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    """A copy of the docs and of the results files the renderers read (weights as empty files)."""
    for name in ("README.md", "CONTRIBUTING.md"):
        shutil.copy(ROOT / name, tmp_path / name)
    shutil.copytree(ROOT / "docs", tmp_path / "docs", ignore=shutil.ignore_patterns("*.png"))
    shutil.copytree(ROOT / "results", tmp_path / "results",
                    ignore=shutil.ignore_patterns("*.png", "*.npz", "records-*.parquet", "*.html", "*.tex"))
    return tmp_path


def run(root: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), "--root", str(root), *args], capture_output=True, text=True)


def test_an_altered_figure_is_caught_and_re_rendered(repo: Path):
    readme = repo / "README.md"
    text = readme.read_text()
    body = text[text.index("<!-- results:begin headline -->"):text.index("<!-- results:end headline -->")]
    row = next(line for line in body.splitlines() if line.startswith("| 3 |"))
    readme.write_text(text.replace(row, row.replace("| 3 |", "| 1 |", 1)))
    res = run(repo, "--check")
    assert res.returncode == 1 and "README.md: block headline" in res.stderr, res.stderr
    assert run(repo).returncode == 0
    assert readme.read_text() == text and run(repo, "--check").returncode == 0


def test_new_results_are_rendered_whatever_their_values(repo: Path):
    """A regenerated folder (here: one card's numbers changed) re-renders, and --check then passes."""
    import json

    card = repo / "results" / "apolloscape" / "leaderboard" / "apolloscape" / "real" / "ssat.json"
    data = json.loads(card.read_text())
    data["mitigation_pct"].update(mean=-3.25, ci95=[-7.5, 1.0])
    card.write_text(json.dumps(data))
    assert run(repo, "--check").returncode == 1
    assert run(repo).returncode == 0 and run(repo, "--check").returncode == 0
    assert "-3.2 [-7.5, 1.0]" in (repo / "README.md").read_text()


def test_a_missing_row_names_its_file(repo: Path):
    table1 = repo / "results" / "quick" / "table1.csv"
    lines = table1.read_text().splitlines(keepends=True)
    table1.write_text("".join(line for line in lines if ",original,none,ade,ade,benign," not in line))
    res = run(repo, "--check")
    assert res.returncode == 2 and "results/quick/table1.csv" in res.stderr and "benign" in res.stderr, res.stderr


def test_a_block_without_its_end_or_of_an_unknown_name_is_an_error(repo: Path):
    readme = repo / "README.md"
    text = readme.read_text()
    readme.write_text(text.replace("<!-- results:end headline -->", ""))
    res = run(repo, "--check")
    assert res.returncode == 2 and "README.md: block headline has no" in res.stderr, res.stderr
    readme.write_text(text + "\n<!-- results:begin nosuch -->\n<!-- results:end nosuch -->\n")
    res = run(repo, "--check")
    assert res.returncode == 2 and "nosuch" in res.stderr and "known blocks" in res.stderr, res.stderr


def test_the_second_modules_blocks_are_checked_and_name_their_files(repo: Path):
    """trajrobust.report.docfigures_docs's renderers are in RENDERERS: a stale block of it fails
    --check, a missing source file names itself."""
    from trajrobust.report import docfigures_docs

    assert {"budgets-apolloscape", "certified-quick", "tuning-lanegcn"} <= set(docfigures.RENDERERS)
    assert docfigures.RENDERERS["certified-quick"] is docfigures_docs.certified_quick
    assert set(docfigures_docs.DOC_RENDERERS) <= set(docfigures.RENDERERS)
    budgets = repo / "docs" / "BUDGETS.md"
    text = budgets.read_text()
    budgets.write_text(text.replace("| standard-at | rate x64, benign 1 |", "| standard-at | rate x16 |", 1))
    res = run(repo, "--check")
    assert res.returncode == 1 and "docs/BUDGETS.md: block budgets-apolloscape" in res.stderr, res.stderr
    (repo / "docs" / "budgets" / "apolloscape" / "chosen.json").unlink()
    res = run(repo, "--check")
    assert res.returncode == 2 and "docs/budgets/apolloscape/chosen.json: missing" in res.stderr, res.stderr
