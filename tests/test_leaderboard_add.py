"""`bench leaderboard --add`: a plugin's entry joins the committed cards, everything is re-ranked by
the same rule, and an entry measured under another threat model is refused."""

from __future__ import annotations

import copy
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from trajrobust.report.admission import add_entries
from trajrobust.report.site import card_paths

ROOT = Path(__file__).resolve().parents[1]


def _copy_cards(tmp_path: Path, preset: str) -> Path:
    dest = tmp_path / preset
    shutil.copytree(ROOT / "results" / preset / "leaderboard", dest / "leaderboard")
    return dest


def _cards(folder: Path) -> dict[str, dict]:
    return {p.stem: json.loads(p.read_text()) for p in card_paths(folder)}


def test_an_added_entry_is_ranked_with_the_others_by_the_same_rule(tmp_path):
    folder = _copy_cards(tmp_path, "quick")
    before = _cards(folder)
    best = min(before.values(), key=lambda c: c["rank"])
    new = copy.deepcopy(best)
    new["defense"], new["name"] = "my-defense", "My defense"
    new["robust_error"]["mean"] -= 1.0
    if new.get("audit"):
        new["audit"]["worst_case_robust_error"] -= 1.0
    new["added_error"]["mean"] += 5.0
    add_entries([new], folder)
    after = _cards(folder)
    assert set(after) == set(before) | {"my-defense"}
    assert after["my-defense"]["rank"] == 1 and after["my-defense"]["rank_table2"] == 1
    assert after["my-defense"]["rank_added_error"] == len(after)
    for name, card in before.items():  # everyone else moved down one, in the same order
        assert after[name]["rank"] == card["rank"] + 1
        assert after[name]["ranked_by"] == card["ranked_by"]
    assert sorted(c["rank"] for c in after.values()) == list(range(1, len(after) + 1))


def test_an_entry_under_another_threat_model_or_seeds_is_refused(tmp_path):
    folder = _copy_cards(tmp_path, "quick")
    card = next(iter(_cards(folder).values()))
    other = copy.deepcopy(card)
    other["defense"] = "cheater"
    other["card"]["threat_model"]["eps_m"] = 0.1
    with pytest.raises(ValueError, match="not comparable with .*eps_m"):
        add_entries([other], folder)
    other = copy.deepcopy(card)
    other["defense"], other["seeds"] = "cheater", [0]
    with pytest.raises(ValueError, match="seeds"):
        add_entries([other], folder)
    assert "cheater" not in _cards(folder)


@pytest.mark.parametrize("change, field", [
    (lambda c: c["card"]["threat_model"]["optimizer_settings"].update(step_m=0.01), "optimizer_settings.step_m"),
    (lambda c: c["card"]["threat_model"]["optimizer_settings"].update(patience=0), "optimizer_settings.patience"),
    (lambda c: c["card"]["threat_model"]["optimizer_settings"].update(sign_gradient=True),
     "optimizer_settings.sign_gradient"),
    (lambda c: c["card"]["threat_model"].pop("optimizer_settings"), "optimizer_settings"),
    (lambda c: c["card"]["threat_model"].update(setting="paper"), "setting"),
    (lambda c: c.update(seeds=c["seeds"][:1]), "seeds"),
    (lambda c: c.update(audit={"worst_case_robust_error": 0.1, "per_seed": {"0": 0.1}, "seeds": [0], "flagged": [],
                               "members": ["pgd"], "robust_error_same_seeds": 0.1}), "audit"),
])
def test_admission_names_what_differs(tmp_path, change, field):
    """A relabelled export with a weaker optimiser, fewer seeds or a smaller audit entered at rank 1;
    now every field that defines the number must match, and the refusal names it."""
    folder = _copy_cards(tmp_path, "quick")
    card = min(_cards(folder).values(), key=lambda c: c["rank"])
    other = copy.deepcopy(card)
    other["defense"] = "cheater"
    other["robust_error"]["mean"] = 0.01
    change(other)
    with pytest.raises(ValueError, match=f"not comparable with .*{field.replace('.', '[.]')}"):
        add_entries([other], folder)
    assert "cheater" not in _cards(folder)


def test_audits_with_other_members_are_refused():
    from trajrobust.report.cards import incomparable

    base = {"card": {"threat_model": {"eps_m": 1.0}}, "seeds": [0]}
    a = {**base, "audit": {"members": ["pgd", "sign", "spsa"]}}
    assert incomparable(a, {**base, "audit": {"members": ["spsa", "pgd", "sign"]}}) == []
    assert incomparable(a, {**base, "audit": {"members": ["pgd"]}}) == ["audit members"]
    assert incomparable(a, base) == ["audit (on one side only)"]


@pytest.mark.slow
def test_a_plugin_author_runs_the_matrix_and_adds_the_entry(tmp_path):
    """The example defense from its own distribution: matrix into its author's store, --add into a
    copy of the committed smoke leaderboard, and the site lists it with its source."""
    src = tmp_path / "src"  # a copy: pip's build folder must not land in the repository
    shutil.copytree(Path(__file__).resolve().parent / "plugins" / "example_defense", src)
    site = tmp_path / "site-packages"
    pip = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--quiet",
                          "--target", str(site), str(src)], capture_output=True, text=True, timeout=300)
    assert pip.returncode == 0, pip.stderr[-2000:]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]),
           "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'author.db'}", "TRAJROBUST_CACHE": str(tmp_path / "cache")}

    def bench(*args: str) -> str:
        out = subprocess.run([sys.executable, "-m", "trajrobust.cli", *args], capture_output=True, text=True,
                             env=env, cwd=tmp_path, timeout=900)
        assert out.returncode == 0, out.stderr[-3000:]
        return out.stdout

    bench("matrix", "--dataset", "synthetic", "--preset", "smoke", "--defenses", "original,gauss-smoothing",
          "--seeds", "0", "--quiet", "--executor", "sequential")
    folder = _copy_cards(tmp_path, "smoke")
    before = _cards(folder)
    out = bench("leaderboard", "--add", "gauss-smoothing", "--cards", str(folder), "--bootstrap", "50")
    assert "gauss-smoothing.json" in out
    after = _cards(folder)
    card = after["gauss-smoothing"]
    assert card["card"]["source"] == "trajrobust-example-defense 0.2.0"
    assert (card_paths(folder)[0].parent / "gauss-smoothing.png").read_bytes().startswith(b"\x89PNG")
    assert sorted(c["rank"] for c in after.values()) == list(range(1, len(before) + 2))
    assert card["name"] == "Gaussian Smo. (example)"
    assert card["card"]["paper"]["url"] == "https://example.org/gauss-smoothing"
    bench("leaderboard", "--site", str(tmp_path / "web"), "--cards", str(folder), "--include-fixtures")
    assert "gauss-smoothing" in (tmp_path / "web" / "index.html").read_text()
    # the author's tables, rebuilt where the plugin is not installed: its facts come from the runs' tags
    env.pop("PYTHONPATH")
    bench("tables", "--out", str(tmp_path / "tables"), "--preset", "smoke", "--bootstrap", "20", "--allow-dirty",
          "--no-track")
    t2 = (tmp_path / "tables" / "table2.md").read_text()
    assert "| Gaussian Smo. (example) |" in t2 and "| Original |" in t2
    plan = (tmp_path / "tables" / "table_planning.md").read_text()
    assert "Gaussian Smo. (example)" in plan
    rebuilt = json.loads(next((tmp_path / "tables" / "leaderboard").rglob("gauss-smoothing.json")).read_text())
    assert rebuilt["name"] == "Gaussian Smo. (example)" and rebuilt["card"]["paper"]["title"].startswith("An example")


def test_adding_a_defense_that_has_a_card_needs_replace(tmp_path):
    """--add original overwrote the committed reference card (every mitigation's) with no warning."""
    folder = _copy_cards(tmp_path, "quick")
    before = _cards(folder)
    new = copy.deepcopy(before["original"])
    new["robust_error"]["mean"] += 1.0
    with pytest.raises(ValueError, match="a card of original is already there; --replace"):
        add_entries([new], folder)
    assert _cards(folder)["original"] == before["original"]
    add_entries([new], folder, replace=True)
    assert _cards(folder)["original"]["robust_error"]["mean"] == pytest.approx(before["original"]["robust_error"]["mean"] + 1)


def test_another_dataset_version_split_size_predictor_code_or_audit_budget_is_not_comparable():
    """Round 3's red team admitted entries that differed in each of these (the cards did not say)."""
    from trajrobust.report.cards import incomparable

    base = {"card": {"threat_model": {"eps_m": 1.0},
                     "training": {"dataset": "synthetic", "dataset_version": {"test": "a"}, "train_scenarios": 2400},
                     "predictor": {"name": "lanegcn", "code_version": "lanegcn-2"}},
            "seeds": [0], "audit": {"members": ["pgd"], "budget": {"iterations": 20}}}

    def changed(section, key, value):
        e = copy.deepcopy(base)
        e["card"][section][key] = value
        return e

    assert incomparable(base, copy.deepcopy(base)) == []
    assert incomparable(changed("training", "dataset_version", {"test": "b"}), base) == ["training.dataset_version"]
    assert incomparable(changed("training", "train_scenarios", 48), base) == ["training.train_scenarios"]
    assert incomparable(changed("predictor", "code_version", "lanegcn-999"), base) == ["predictor.code_version"]
    weak = copy.deepcopy(base)
    weak["audit"]["budget"] = {"iterations": 1}
    assert incomparable(weak, base) == ["audit budget"]


def test_limits_from_another_cpu_are_comparable_and_other_limits_are_not():
    """An AVX-512 machine computed the synthetic lat_acc limit as 24.734438184747614 against the
    committed cards' ...713: the 14th digit. Cards compare floats at the key's precision, so that
    honest entry is admitted; a limit that really differs, or a real budget change, is still refused."""
    from trajrobust.report.cards import incomparable

    def entry(lat_acc: float, **tm) -> dict:
        return {"card": {"threat_model": {"eps_m": 1.0, "limits": {"lat_acc": lat_acc, "speed": 23.6},
                                          "optimizer_settings": {"step_m": 1.0}, **tm}}, "seeds": [0, 1, 2]}

    committed = entry(24.734438184747713)
    assert incomparable(entry(24.734438184747614), committed) == []
    assert incomparable(entry(24.7345), committed) == ["limits"]
    assert incomparable(entry(24.734438184747614, eps_m=1.001), committed) == ["eps_m"]
    other = entry(24.734438184747614)
    other["card"]["threat_model"]["optimizer_settings"]["step_m"] = 0.999
    assert incomparable(other, committed) == ["optimizer_settings.step_m"]
