"""Draw the pipeline's folders and which imports which, from the code itself (docs/img/layout.png).

    python scripts/layout_figure.py [OUT.png]

Nodes are the packages pyproject installs (``trajrobust.store``, ``trajrobust.report``, ...); an
arrow A -> B means a module of A imports a module of B when it is imported (function-level imports,
which defer torch, are left out). docs/METHOD.md §0 shows the picture; tests/test_docs.py checks that
its folder table and this graph name the same packages.
"""

from __future__ import annotations

import ast
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDER_OF = {"trajrobust": "bench", "trajrobust.attacks": "attacks", "trajrobust.defenses": "defenses",
             "trajrobust.datasets": "datasets"}


def packages() -> list[str]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]


def folder(package: str) -> Path:
    for prefix in sorted(FOLDER_OF, key=len, reverse=True):
        if package == prefix or package.startswith(prefix + "."):
            rest = package[len(prefix):].lstrip(".")
            return ROOT / FOLDER_OF[prefix] / rest.replace(".", "/")
    raise ValueError(package)


def package_graph() -> dict[str, set[str]]:
    """package -> the packages its modules import at import time."""
    pkgs = packages()
    owner = lambda mod: max((p for p in pkgs if mod == p or mod.startswith(p + ".")), key=len, default=None)  # noqa: E731
    graph: dict[str, set[str]] = {p: set() for p in pkgs}
    for p in pkgs:
        for f in sorted(folder(p).glob("*.py")):
            for node in ast.parse(f.read_text()).body:
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
                for n in names:
                    q = owner(n) if n.startswith("trajrobust") else None
                    if q and q != p:
                        graph[p].add(q)
    return graph


def draw(out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    graph = package_graph()
    # one column per stage, left to right, as the data flows
    columns = [["trajrobust.datasets", "trajrobust.datasets.synthetic"], ["trajrobust.model"],
               ["trajrobust.attacks", "trajrobust.defenses"], ["trajrobust"], ["trajrobust.store"],
               ["trajrobust.matrix", "trajrobust.report"], ["trajrobust.cli"]]
    placed = {p for col in columns for p in col}
    columns[-1] += sorted(set(graph) - placed)  # a new package shows up rather than vanish
    xy = {p: (2.4 * i, -1.3 * j + 0.65 * (len(col) - 1)) for i, col in enumerate(columns) for j, p in enumerate(col)
          if p in graph}
    fig, ax = plt.subplots(figsize=(13, 4.0))
    for a, targets in sorted(graph.items()):
        for b in sorted(targets):
            ax.annotate("", xy=xy[b], xytext=xy[a],
                        arrowprops=dict(arrowstyle="-|>", color="#7788aa", lw=0.9, shrinkA=30, shrinkB=30,
                                        mutation_scale=12, connectionstyle="arc3,rad=0.18", alpha=0.85))
    for p, (x, y) in xy.items():
        label = f"{folder(p).relative_to(ROOT)}/\n{p}"
        ax.text(x, y, label, ha="center", va="center", fontsize=8.5,
                bbox=dict(boxstyle="round,pad=0.45", fc="#fdf0e6" if p == "trajrobust.store" else "#eef4fb", ec="#557"))
    ax.set_xlim(-1.3, 2.4 * (len(columns) - 1) + 1.3)
    ax.set_ylim(-1.6, 1.6)
    ax.axis("off")
    ax.set_title("trajrobust: folders (import names) and their imports at import time; mlflow only in store/",
                 fontsize=10)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out


if __name__ == "__main__":
    print(f"wrote {draw(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / 'docs' / 'img' / 'layout.png')}")
