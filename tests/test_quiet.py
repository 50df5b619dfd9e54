"""``--quiet`` silences every bar, also the ones that pass ``disable=`` themselves (dataset builders)."""

from __future__ import annotations

import pytest

from trajrobust.cli import main


@pytest.mark.slow
def test_quiet_run_prints_no_progress_bar(tmp_path, capfd):
    rc = main(["run", "--preset", "smoke", "--test-attack", "lateral", "--cache-dir", str(tmp_path / "c"),
               "--no-track", "--quiet", "--set", "sizes.train=600"])  # 600: above the synthetic bar's threshold
    out, err = capfd.readouterr()
    assert rc == 0 and "Benign" in out
    assert "it/s" not in err and "synthetic train" not in err, err[-500:]
