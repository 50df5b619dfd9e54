"""Installed import names never shadow popular packages (a bare `datasets` is Hugging Face's)."""

import subprocess
import sys
import textwrap
import tomllib
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_only_trajrobust_is_a_top_level_import_name():
    dist = metadata.distribution("trajrobust")
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = pyproject["tool"]["setuptools"]["packages"]
    assert all(p == "trajrobust" or p.startswith("trajrobust.") for p in packages)
    assert dist.entry_points.select(group="console_scripts")["bench"].value == "trajrobust.cli:main"


def test_every_package_folder_is_listed_in_pyproject():
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    listed = set(pyproject["tool"]["setuptools"]["packages"])
    mapping = pyproject["tool"]["setuptools"]["package-dir"]
    for pkg, folder in mapping.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            name = ".".join([pkg, *rel.parts]) if rel.parts else pkg
            if "tests" in init.parts or name.startswith(tuple(k + "." for k in mapping if k != pkg)):
                continue
            assert name in listed, f"{name} ({init.parent}) is missing from pyproject's packages"


def test_hugging_face_style_datasets_and_ours_import_side_by_side(tmp_path):
    """A top-level `datasets` package (Hugging Face's, or a stand-in where it is not installed)
    and `trajrobust.datasets` are both importable in one interpreter, each the right one."""
    fake = tmp_path / "site" / "datasets"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("WHO = 'huggingface-standin'\n")
    code = textwrap.dedent("""
        import importlib.util, sys
        spec = importlib.util.find_spec("datasets")
        import datasets
        import trajrobust.datasets as ours
        from trajrobust.datasets.scenario import Scenario
        assert "trajrobust" not in (datasets.__file__ or ""), datasets.__file__
        assert ours.__name__ == "trajrobust.datasets"
        print("ok", getattr(datasets, "WHO", "huggingface"))
    """)
    env_path = str(tmp_path / "site")
    # run from a neutral folder so the repository root is not on sys.path
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                         env={"PYTHONPATH": env_path, "PATH": "/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok")


def test_dataset_adapters_do_not_load_torch():
    # the worker processes that parse a split import only the adapters: torch would add about a
    # second to each worker's start-up (and the plugin API still re-exports the dataset classes)
    code = ("import sys, trajrobust.datasets.builtin, trajrobust.datasets.cache; "
            "assert 'torch' not in sys.modules, 'torch was imported'; "
            "import trajrobust.api as api, trajrobust.datasets.base as base; "
            "assert api.DatasetOptions is base.DatasetOptions and api.register_dataset is base.register_dataset")
    subprocess.run([sys.executable, "-c", code], check=True)
