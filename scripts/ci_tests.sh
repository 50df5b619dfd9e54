#!/usr/bin/env bash
# CI step: the README's test command, with the leaderboard site's browser test required (it fails
# instead of skipping when Debian's chromium and chromium-driver are missing; they are installed
# here with apt where they are not, as a pip tool's browser download fails in this workplace).
# Run by .ci/run and by .github/workflows/ci.yml, so both run the same command.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
  sudo=""; [ "$(id -u)" -ne 0 ] && sudo="sudo"
  $sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq chromium chromium-driver > /dev/null
fi
export TRAJROBUST_REQUIRE_BROWSER=1
python3 -m pytest "$@"
