"""A defense's facts come from its runs' tag (so reports need no plugin), else its installed class."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from trajrobust.registry import DEFENSES
from trajrobust.store.facts import FACTS_COLUMN, Facts, facts_from_runs


def runs(*rows: tuple[str, str, int]) -> pd.DataFrame:
    return pd.DataFrame([{"defense": d, FACTS_COLUMN: f, "end_time": t} for d, f, t in rows])


def test_the_logged_facts_win_and_the_latest_run_counts():
    old = json.dumps({"label": "Old label", "paper_order": None})
    new = json.dumps({"label": "My Defense", "uses_train_attack": True, "in_table2": True})
    got = facts_from_runs(runs(("mine", new, 2), ("mine", old, 1), ("ssat", "", 1)))
    assert got["mine"]["label"] == "My Defense" and got["mine"]["uses_train_attack"] is True
    assert got["mine"]["helper"] is False  # a field the run did not log takes its default
    assert got["ssat"] == {**got["ssat"], **DEFENSES.get("ssat").facts()}  # no tag: the installed class


def test_an_unknown_defense_without_a_tag_is_shown_by_its_name_after_the_papers_rows():
    facts = Facts(facts_from_runs(runs(("zzz-plugin", "", 1), ("original", "", 1), ("ssat-benign", "", 1))))
    assert facts.label("zzz-plugin") == "zzz-plugin"
    assert facts.order(["zzz-plugin", "ssat", "ssat-benign", "original"]) == ["original", "ssat", "zzz-plugin"]
    assert facts.at_rows(["original", "standard-at", "ssat", "unsup-ssat", "mixup-ssat"]) == \
        ["standard-at", "ssat", "unsup-ssat"]
    assert facts.without_at("unsup-ssat") == "ssat-benign"


@pytest.mark.parametrize("bad", ["{not json", "[1, 2]"])
def test_a_malformed_tag_is_an_error_naming_the_defense(bad):
    with pytest.raises(ValueError, match="defense 'mine'.*defense_facts"):
        facts_from_runs(runs(("mine", bad, 1)))


def test_the_builtin_facts_reproduce_the_papers_tables():
    facts = Facts(facts_from_runs(runs(*((n, "", 1) for n in DEFENSES.names()))))
    paper = [n for n in facts.order(DEFENSES.names()) if facts.of(n)["paper_order"] is not None]
    assert paper == ["original", "train-smoothing", "test-smoothing", "heuristic-aug", "data-aug", "standard-at",
                     "ssat", "mixup-ssat", "unsup-ssat"]
    assert [facts.label(n) for n in paper[:3]] == ["Original", "Train-time Smo.", "Test-time Smo."]
    assert {n for n in DEFENSES.names() if facts.of(n)["uses_labels"]} >= {"ssat", "mixup-ssat", "ssat-benign"}
    assert not facts.of("unsup-ssat")["uses_labels"] and not facts.of("unsup-ssat")["in_table2"]
