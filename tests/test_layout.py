"""The layout rules of issue 27, checked on the source: small files, no import cycle (imports inside
functions counted, issue 41), mlflow only in the store, and function-level imports only where they
keep torch out of a cheap import."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: repository folder -> installed package (pyproject's package-dir)
FOLDERS = {"bench": "trajrobust", "attacks": "trajrobust.attacks", "defenses": "trajrobust.defenses",
           "datasets": "trajrobust.datasets"}
MAX_LINES = 400


def modules() -> dict[str, Path]:
    out = {}
    for folder, pkg in FOLDERS.items():
        for p in sorted((ROOT / folder).rglob("*.py")):
            rel = p.relative_to(ROOT / folder).with_suffix("")
            parts = [] if rel.parts == ("__init__",) else [x for x in rel.parts if x != "__init__"]
            name = ".".join([pkg, *parts])
            if folder == "bench" and parts and parts[0] in FOLDERS.values():
                continue
            out[name] = p
    return out


MODULES = modules()


def imported(node: ast.AST, module: str, is_pkg: bool) -> list[str]:
    """The trajrobust modules an import statement loads (a name imported from a package that is
    a submodule counts as that submodule)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.startswith("trajrobust")]
    if not isinstance(node, ast.ImportFrom):
        return []
    if node.level:  # relative import
        base = module.split(".") if is_pkg else module.split(".")[:-1]
        base = base[:len(base) - node.level + 1]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    if not target.startswith("trajrobust"):
        return []
    subs = [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in MODULES]
    return subs if len(subs) == len(node.names) else [target, *subs]


def dynamic_import(node: ast.AST) -> str | None:
    """The module an ``importlib.import_module("literal")`` call loads, else None."""
    if (isinstance(node, ast.Call) and ast.unparse(node.func) in ("importlib.import_module", "import_module")
            and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
        return node.args[0].value
    return None


def module_imports(module: str, path: Path) -> set[str]:
    """Every trajrobust module the file imports, wherever the import is: the module body, a
    function, a TYPE_CHECKING block, a relative import, ``importlib.import_module("literal")``. An
    import deferred into a function still ties the two modules together (issue 41)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        out.update(imported(node, module, path.name == "__init__.py"))
        target = dynamic_import(node)
        if target is not None:
            out.add(target)
    return {m for m in out if m in MODULES and m != module}


def function_imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text())
    out = []
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, (ast.Import, ast.ImportFrom)):
                    names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                    out += [(node.lineno, n) for n in names]
    return out


def test_no_source_file_is_over_the_line_limit():
    long = {str(p.relative_to(ROOT)): n for p in MODULES.values() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"files over {MAX_LINES} lines (split them where a concern ends): {long}"


def test_the_import_graph_has_no_cycle():
    graph = {m: module_imports(m, p) for m, p in MODULES.items()}
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    cycles = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycles.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n, stack + [n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_the_cycle_check_sees_a_cycle(tmp_path, monkeypatch):
    """The walker itself: two modules importing each other at the top are reported."""
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("from trajrobust.report import b\n")
    b.write_text("import trajrobust.report.a\n")
    monkeypatch.setitem(MODULES, "trajrobust.report.a", a)
    monkeypatch.setitem(MODULES, "trajrobust.report.b", b)
    assert module_imports("trajrobust.report.a", a) == {"trajrobust.report.b"}
    assert module_imports("trajrobust.report.b", b) == {"trajrobust.report.a"}
    with pytest.raises(AssertionError, match="import cycles"):
        test_the_import_graph_has_no_cycle()


@pytest.mark.parametrize("first, second", [
    ("def f():\n    from trajrobust.report import b\n", "def g():\n    import trajrobust.report.a\n"),
    ("def f():\n    from . import b\n", "class C:\n    def g(self):\n        from .a import x\n"),
    ("def f():\n    from .b import y\n",
     "import importlib\n\ndef g():\n    return importlib.import_module('trajrobust.report.a')\n"),
])
def test_the_cycle_check_sees_imports_inside_functions(tmp_path, monkeypatch, first, second):
    """A cycle whose imports are deferred into functions (absolute, relative, or by
    importlib.import_module) is still a cycle."""
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text(first)
    b.write_text(second)
    monkeypatch.setitem(MODULES, "trajrobust.report.a", a)
    monkeypatch.setitem(MODULES, "trajrobust.report.b", b)
    assert module_imports("trajrobust.report.a", a) == {"trajrobust.report.b"}
    assert module_imports("trajrobust.report.b", b) == {"trajrobust.report.a"}
    with pytest.raises(AssertionError, match="import cycles"):
        test_the_import_graph_has_no_cycle()


def test_mlflow_is_imported_only_under_store():
    outside = []
    for m, p in MODULES.items():
        if m.startswith("trajrobust.store"):
            continue
        tree = ast.parse(p.read_text())
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            outside += [f"{p.relative_to(ROOT)}:{node.lineno}" for n in names if n.split(".")[0] == "mlflow"]
    assert not outside, f"mlflow imported outside trajrobust.store: {outside}"


def test_function_level_imports_in_store_matrix_report_only_defer_torch():
    """Inside store/, matrix/ and report/ an import in a function is allowed only for a module
    whose import pulls in torch (or an optional dependency): those keep ``bench tables`` and the
    store cheap to import. Anything else belongs at the top of the file."""
    lazy: dict[str, list[str]] = {}
    for m, p in MODULES.items():
        if m.split(".")[1:2] in (["store"], ["matrix"], ["report"]):
            for line, name in function_imports(p):
                if name.startswith("trajrobust"):
                    lazy.setdefault(name, []).append(f"{p.relative_to(ROOT)}:{line}")
    assert lazy  # the check below has something to check
    probe = "import importlib, sys; importlib.import_module(sys.argv[1]); print('torch' in sys.modules)"
    procs = {m: subprocess.Popen([sys.executable, "-c", probe, m], stdout=subprocess.PIPE, text=True) for m in lazy}
    pulls_torch = {m: proc.communicate()[0].strip() == "True" for m, proc in procs.items()}
    cheap = {m: where for m, where in lazy.items() if not pulls_torch[m]}
    assert not cheap, f"imports inside functions of modules that are cheap to import (move them to the top): {cheap}"


@pytest.mark.parametrize("package", ["trajrobust.store", "trajrobust.matrix"])
def test_a_package_facade_exports_every_public_name_of_its_modules(package):
    """``from trajrobust import store; store.X`` works for every public X of store's modules (a name
    added to a module and forgotten in ``__init__`` failed only at run time, in a worker)."""
    import importlib

    pkg = importlib.import_module(package)
    missing = []
    for m, p in MODULES.items():
        if m.startswith(package + ".") and p.name != "__init__.py" and m != f"{package}.schema":
            tree = ast.parse(p.read_text())
            for node in tree.body:
                names = ([node.name] if isinstance(node, (ast.FunctionDef, ast.ClassDef))
                         else [t.id for t in node.targets if isinstance(t, ast.Name)] if isinstance(node, ast.Assign)
                         else [])
                missing += [f"{m}.{n}" for n in names if not n.startswith("_") and n != "log" and not hasattr(pkg, n)]
    # run sources and their files, imported by path like .source
    modules_not_reexported = {"trajrobust.store.source", "trajrobust.store.facts", "trajrobust.store.export_checks",
                              "trajrobust.store.merged", "trajrobust.store.audit_records",
                              "trajrobust.store.export_write", "trajrobust.store.side_records",
                              "trajrobust.store.certify_records"}
    missing = [x for x in missing if x.rsplit(".", 1)[0] not in modules_not_reexported]
    assert not missing, f"{package}/__init__.py does not re-export: {missing}"


def test_one_module_owns_the_cache_layout():
    """Every path into the cache is made by trajrobust.cachepaths (issue 27: the layout was built in
    four files). A path joined onto a cache folder anywhere else fails this."""
    import re

    joined = re.compile(r"cache_dir\)?(\.resolve\(\))? / ")
    outside = [f"{p.relative_to(ROOT)}:{i}" for m, p in MODULES.items() if m != "trajrobust.cachepaths"
               for i, line in enumerate(p.read_text().splitlines(), 1) if joined.search(line)]
    assert not outside, f"cache paths built outside trajrobust.cachepaths: {outside}"
