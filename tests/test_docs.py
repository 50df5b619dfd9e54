"""The repository explains itself: every docstring's pointer into docs/METHOD.md or docs/DATASETS.md
names a section that exists, and every option of the method doc's list of our choices is in the README's."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def sections(doc: Path) -> set[str]:
    """The section numbers of a doc's numbered headings: '## 3. Threat model' -> '3', '### 3.2 ...' -> '3.2'."""
    return {m.group(1) for m in re.finditer(r"^#{2,3} (\d+(?:\.\d+)?)\.? ", doc.read_text(), re.M)}


def python_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "*.py"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [ROOT / f for f in out.split()]


def test_every_docstring_citation_names_an_existing_section():
    have = {name: sections(ROOT / "docs" / name) for name in ("METHOD.md", "DATASETS.md")}
    cited, broken = 0, []
    for path in python_files():
        if path.name == "test_docs.py":  # this file names the docs to check them
            continue
        text = path.read_text()
        assert not re.search(r"(?<![/\w])(METHOD|DATASETS)\.md", text), f"{path}: cites a spec file outside docs/"
        for m in re.finditer(r"docs/(METHOD|DATASETS)\.md §(\d+(?:\.\d+)?)(?: and §(\d+(?:\.\d+)?))?", text):
            for num in filter(None, m.groups()[1:]):
                cited += 1
                if num not in have[f"{m.group(1)}.md"]:
                    broken.append(f"{path.relative_to(ROOT)}: docs/{m.group(1)}.md §{num}")
    assert cited >= 30 and not broken, broken


def test_the_deviations_table_lists_every_option_of_our_choices():
    method = (ROOT / "docs" / "METHOD.md").read_text()
    ours = method[method.index("## 9. Choices the paper does not make"):]
    deviations = (ROOT / "docs" / "DEVIATIONS.md").read_text()
    assert deviations.startswith("# Deviations from the paper")
    options = set(re.findall(r"`--(?:set|option) ([a-z_.]+)=", ours))
    assert len(options) >= 10
    missing = sorted(o for o in options if o + "=" not in deviations and o not in deviations)
    assert not missing, f"docs/DEVIATIONS.md lacks: {missing}"
    # the README points to it in its own section, so a user finds it from the front page
    readme = (ROOT / "README.md").read_text()
    assert "docs/DEVIATIONS.md" in readme[readme.index("## Deviations from the paper"):]


def test_the_readme_is_a_front_page_and_every_doc_is_in_the_index():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 250, "README.md is over 250 lines: move a topic to docs/"
    assert not re.search(r"\bissue #?\d+|under way", readme, re.I), "README.md names an issue or work under way"
    index = (ROOT / "docs" / "README.md").read_text()
    missing = [p.name for p in sorted((ROOT / "docs").glob("*.md")) if p.name != "README.md" and f"]({p.name})" not in index]
    assert not missing, f"docs/README.md does not list: {missing}"
    assert "docs/README.md" in readme


def test_the_folder_map_in_method_md_matches_the_installed_packages():
    """docs/METHOD.md's table of folders and import names is the map of the pipeline; every package
    pyproject installs is in it, and nothing in it is gone (issue 27)."""
    import re
    import tomllib

    packages = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    method = (ROOT / "docs" / "METHOD.md").read_text()
    rows = re.findall(r"^\| `([^`]+)/` \(`(trajrobust[a-z_.]*)`\) \|", method, flags=re.M)
    documented = {name for _, name in rows}
    # subpackages of a documented folder (trajrobust.datasets.synthetic) are part of its row
    missing = {p for p in packages if p not in documented and not any(p.startswith(d + ".") and d != "trajrobust"
                                                                      for d in documented)}
    assert not missing, f"packages missing from docs/METHOD.md's folder table: {sorted(missing)}"
    gone = documented - packages
    assert not gone, f"docs/METHOD.md's folder table names packages that are not installed: {sorted(gone)}"
    for folder, _ in rows:
        assert (ROOT / folder).is_dir(), f"docs/METHOD.md's folder table: {folder}/ does not exist"


def test_the_layout_picture_is_drawn_from_the_installed_packages(tmp_path):
    """docs/img/layout.png comes from scripts/layout_figure.py, whose graph has one node per package
    pyproject installs and only edges that the code's imports make."""
    import importlib.util
    import tomllib

    spec = importlib.util.spec_from_file_location("layout_figure", ROOT / "scripts" / "layout_figure.py")
    fig = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fig)
    graph = fig.package_graph()
    packages = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    assert set(graph) == packages
    assert "trajrobust.store" in graph["trajrobust.report"] and "trajrobust.report" not in graph["trajrobust.store"]
    out = fig.draw(tmp_path / "layout.png")
    assert out.read_bytes().startswith(b"\x89PNG") and (ROOT / "docs" / "img" / "layout.png").is_file()
    assert "img/layout.png" in (ROOT / "docs" / "METHOD.md").read_text()
