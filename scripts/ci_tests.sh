#!/usr/bin/env bash
# CI step: the README's test command, then the slow end-to-end tests it leaves out (-m slow), with
# the leaderboard site's browser test required (it fails instead of skipping without a browser:
# Debian's chromium and chromium-driver are installed with apt where no Chromium or Chrome is there,
# as a pip tool's browser download fails in this workplace). The workflow's step; .ci/run runs the
# same commands inline, so both run the README's test command and then the slow tests.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/ci_browser.sh
export TRAJROBUST_REQUIRE_BROWSER=1
python3 -m pytest "$@"           # the README's command (pyproject: -m "not slow")
python3 -m pytest -m slow "$@"   # everything it leaves out
