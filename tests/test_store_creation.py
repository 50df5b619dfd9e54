"""Several processes creating one fresh sqlite store at once: one creates it, the others wait."""

from __future__ import annotations

import subprocess
import sys

import pytest

SCRIPT = "import sys\nfrom trajrobust import store\nprint(store.ensure_experiment(sys.argv[1], 'synthetic'))\n"


def test_concurrent_creation_of_a_fresh_store_succeeds_everywhere(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    procs = [subprocess.Popen([sys.executable, "-c", SCRIPT, uri], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(4)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, [o[1][-2000:] for o in outs]
    assert len({o[0].strip() for o in outs}) == 1  # one experiment, the same id everywhere


def test_a_store_that_cannot_be_opened_says_so_and_what_to_do(tmp_path):
    from trajrobust import store

    bad = tmp_path / "bad.db"
    bad.write_bytes(b"not a database at all")
    with pytest.raises(RuntimeError, match=r"bad\.db: cannot be opened .*move it away"):
        store.ensure_experiment(f"sqlite:///{bad}", "synthetic")


def test_a_store_whose_folder_cannot_be_made_names_the_option(tmp_path):
    from trajrobust import store

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    for db in (blocker / "mlflow.db", blocker / "sub" / "mlflow.db"):  # a file where its folder should be
        with pytest.raises(RuntimeError, match=rf"--tracking-uri sqlite:///{db}: the store's folder .* is not a "
                                               r"writable folder \("):
            store.ensure_experiment(f"sqlite:///{db}", "synthetic")
