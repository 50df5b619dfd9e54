#!/usr/bin/env bash
# CI step: a browser for the leaderboard site's test, which CI requires (it fails
# instead of skipping without a browser: Debian's chromium and chromium-driver are installed with apt
# where no Chromium or Chrome is there, as a pip tool's browser download fails in this workplace).
# Run by .ci/run and by .github/workflows/ci.yml, so both run the same command.
set -euo pipefail
cd "$(dirname "$0")/.."
# GitHub's ubuntu runners ship Google Chrome and chromedriver; Ubuntu's own chromium is a snap stub
browser=""
for b in chromium chromium-browser google-chrome google-chrome-stable; do
  command -v "$b" >/dev/null && browser=$b && break
done
if [ -z "$browser" ] || ! command -v chromedriver >/dev/null; then
  sudo=""; [ "$(id -u)" -ne 0 ] && sudo="sudo"
  $sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq chromium chromium-driver > /dev/null
fi
