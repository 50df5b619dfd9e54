# The benchmark's CI, for this repository and for a fork or a repository that uses it: install,
# test, rebuild every committed results folder from its export, regenerate smoke, and build the
# leaderboard site as an artifact (a zip of one index.html; to publish it with Pages, add a job with
# actions/upload-pages-artifact and actions/deploy-pages and the pages: write permission). Each step is a script in scripts/, the
# same ones .ci/run runs.
name: ci

on:
  push:
  pull_request:
  workflow_dispatch:

permissions:
  contents: read

jobs:
  test-and-rebuild:
    runs-on: ubuntu-latest
    timeout-minutes: 90
    env:
      # the results folders ci_results.sh rebuilt: build_site.sh publishes only their verified cards
      TRAJROBUST_REBUILT: ${{ github.workspace }}/../rebuilt.txt
    steps:
      - uses: actions/checkout@v5
      - uses: actions/setup-python@v6
        with:
          python-version: "3.11"
      - name: Cache pip downloads
        uses: actions/cache@v5
        with:
          path: ~/.cache/pip
          key: pip-${{ runner.os }}-${{ hashFiles('pyproject.toml') }}
          restore-keys: pip-${{ runner.os }}-
      - name: Install (torch's CPU build where no GPU is wanted)
        env:
          PIP_EXTRA_INDEX_URL: https://download.pytorch.org/whl/cpu
        run: bash scripts/setup.sh
      - name: Tests (the README's test command, then the slow ones; browser test included)
        run: bash scripts/ci_tests.sh
      - name: Rebuild every committed results folder from its export; regenerate smoke
        run: bash scripts/ci_results.sh
      - name: Build the leaderboard site
        run: bash scripts/build_site.sh site
      - name: Upload the site
        uses: actions/upload-artifact@v6
        with:
          name: leaderboard-site
          path: site/

  verify-entries:
    # a pull request that adds or changes a leaderboard card, a defense or a plugin: bench verify
    # re-creates those entries from their cards and shipped weights (scripts/ci_verify.sh says which)
    if: github.event_name == 'pull_request'
    runs-on: ubuntu-latest
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v5
        with:
          fetch-depth: 0
      - uses: actions/setup-python@v6
        with:
          python-version: "3.11"
      - name: Cache pip downloads
        uses: actions/cache@v5
        with:
          path: ~/.cache/pip
          key: pip-${{ runner.os }}-${{ hashFiles('pyproject.toml') }}
          restore-keys: pip-${{ runner.os }}-
      - name: Install (torch's CPU build where no GPU is wanted)
        env:
          PIP_EXTRA_INDEX_URL: https://download.pytorch.org/whl/cpu
        run: bash scripts/setup.sh
      - name: bench verify on the entries the pull request adds or changes
        env:
          BASE_REF: ${{ github.base_ref }}
        run: bash scripts/ci_verify.sh
