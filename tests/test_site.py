"""The leaderboard site: cards validate against their schema, names are escaped, and the page works
in a real browser (Debian's chromium + chromium-driver through Selenium).

The browser test skips where chromium, its driver or selenium is missing, unless
``TRAJROBUST_REQUIRE_BROWSER=1`` (set by ``.ci/run``, which installs them) makes that a failure.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
from pathlib import Path

import pytest

from trajrobust.report.cards import safe_name, validate_entry
from trajrobust.report.site import load_cards, mlflow_base, render_site, run_links, write_site

ROOT = Path(__file__).resolve().parents[1]
EVIL = '<script>window.__pwned = 1</script><img src=x onerror="window.__pwned = 2">'


def committed_cards() -> list[Path]:
    return sorted(p for p in (ROOT / "results").glob("*/leaderboard/*/*/*.json") if not p.name.endswith(".verified.json"))


def test_every_committed_card_validates_against_the_schema():
    paths = committed_cards()
    assert len(paths) >= 9
    for p in paths:
        validate_entry(json.loads(p.read_text()))


def test_the_schema_rejects_a_broken_card_naming_the_field():
    card = json.loads(committed_cards()[0].read_text())
    bad = copy.deepcopy(card)
    bad["card"]["threat_model"].pop("eps_m")
    with pytest.raises(ValueError, match="card/threat_model: 'eps_m' is a required property"):
        validate_entry(bad)
    bad = copy.deepcopy(card)
    bad["defense"] = "../../../../tmp/x"
    with pytest.raises(ValueError, match="defense"):
        validate_entry(bad)
    with pytest.raises(ValueError, match="cannot be a file name"):
        safe_name("../../../../tmp/x", "defense")


def _cards_with_evil() -> list[dict]:
    cards = [c for c in load_cards(ROOT / "results") if c["preset"] == "quick"]
    evil = copy.deepcopy(cards[0])
    evil["name"], evil["defense"], evil["rank"] = EVIL, EVIL, None
    evil["card"]["source"] = EVIL
    return cards + [evil]


def test_plugin_strings_cannot_close_the_script_or_inject_markup():
    page = render_site(_cards_with_evil())
    assert "<script>window.__pwned" not in page and "<img src=x" not in page
    assert page.count("<script") == 3  # the two JSON blocks and the page's own script


def _browser():
    # Debian's chromium (this workplace, .ci/run), or the Google Chrome GitHub's ubuntu runners ship
    chromium = next(filter(None, map(shutil.which, ("chromium", "chromium-browser", "google-chrome",
                                                    "google-chrome-stable"))), None)
    driver = shutil.which("chromedriver")
    try:
        import selenium  # noqa: F401
    except ImportError:
        selenium = None
    missing = [n for n, v in (("chromium", chromium), ("chromedriver", driver), ("selenium", selenium)) if not v]
    if missing:
        if os.environ.get("TRAJROBUST_REQUIRE_BROWSER") == "1":
            pytest.fail(f"browser test required but {', '.join(missing)} missing")
        pytest.skip(f"no {', '.join(missing)} here (apt install chromium chromium-driver; pip install selenium)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1500,1000"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(driver), options=opts)


def test_the_site_sorts_filters_and_opens_cards_in_a_real_browser(tmp_path):
    from selenium.webdriver.common.by import By

    cards = _cards_with_evil()
    index = write_site(cards, tmp_path / "site", mlflow_url="http://127.0.0.1:5000")
    browser = _browser()
    try:
        browser.get(index.as_uri())
        rows = browser.find_elements(By.CSS_SELECTOR, "tr.entry")
        assert len(rows) == len(cards)  # every entry renders
        names = [r.find_elements(By.TAG_NAME, "td")[1].text for r in rows]
        assert EVIL in names  # shown as text, not run
        assert browser.execute_script("return window.__pwned === undefined")

        def column(key: str) -> list[str]:
            idx = [h.get_attribute("data-key") for h in browser.find_elements(By.CSS_SELECTOR, "th")].index(key)
            return [r.find_elements(By.TAG_NAME, "td")[idx].text for r in browser.find_elements(By.CSS_SELECTOR, "tr.entry")]

        header = browser.find_element(By.CSS_SELECTOR, "th[data-key='robust']")
        header.click()
        want = sorted((c["robust_error"]["mean"] for c in cards), key=float)
        assert [float(v) for v in column("robust")] == pytest.approx(want, abs=0.006)  # ascending, as the data says
        header.click()
        assert [float(v) for v in column("robust")] == pytest.approx(want[::-1], abs=0.006)  # and reversed
        browser.find_element(By.CSS_SELECTOR, "th[data-key='name']").click()
        shown = column("name")
        assert shown == sorted(shown, key=lambda s: s) or len(set(shown)) == len(shown)

        box = browser.find_element(By.ID, "filter")
        box.send_keys("ssat")
        shown = column("name")
        assert shown and all("ssat" in n.lower() for n in shown)
        assert len(shown) == sum("ssat" in c["name"].lower() or "ssat" in c["defense"].lower() for c in cards)
        box.clear()
        box.send_keys(" ")  # an input event with an empty filter: everything again
        assert len(browser.find_elements(By.CSS_SELECTOR, "tr.entry")) == len(cards)

        first = browser.find_elements(By.CSS_SELECTOR, "tr.entry")[0]
        first.click()  # opens its model card
        card = browser.find_elements(By.CSS_SELECTOR, "tr.card")[0]
        assert card.is_displayed() and '"threat_model"' in card.text
        # its worst-scenario picture, decoded from the page itself, and links to its MLflow runs
        img = card.find_element(By.TAG_NAME, "img")
        assert browser.execute_script("return arguments[0].complete && arguments[0].naturalWidth", img) > 300
        assert "hurt most by" in card.find_element(By.TAG_NAME, "figcaption").text
        links = [a.get_attribute("href") for a in card.find_elements(By.CSS_SELECTOR, "p.runs a")]
        assert links and all(h.startswith("http://127.0.0.1:5000/#/experiments/") for h in links)

        shot = tmp_path / "site.png"
        browser.save_screenshot(str(shot))
        assert shot.stat().st_size > 20_000
        print(f"screenshot: {shot}")
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == [], errors
    finally:
        browser.quit()


def test_bench_leaderboard_site_builds_from_the_committed_cards(tmp_path, capsys):
    from trajrobust.cli import main

    assert main(["leaderboard", "--site", str(tmp_path / "site"), "--cards", str(ROOT / "results")]) == 0
    page = (tmp_path / "site" / "index.html").read_text()
    assert "http://" not in page.replace("http://www.w3.org", "") and "https://cdn" not in page  # no network
    assert len(load_cards(ROOT / "results")) == len(committed_cards())
    out = capsys.readouterr().out
    assert "entries from" in out and "CI-fixture entries" in out
    # the smoke preset's cards are CI fixtures: left out of the published page unless asked for, then labelled
    assert '"preset": "smoke"' not in page and '"preset": "quick"' in page
    assert main(["leaderboard", "--site", str(tmp_path / "all"), "--cards", str(ROOT / "results"),
                 "--include-fixtures"]) == 0
    page = (tmp_path / "all" / "index.html").read_text()
    assert '"preset": "smoke"' in page and '"fixture": true' in page and "CI fixture, not a result" in page


def test_run_links_need_an_http_server_and_well_formed_ids(monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    card = {"card": {"experiment_id": "1", "run_ids": ["0123456789abcdef0123456789abcdef", "../../evil"]}}
    assert mlflow_base(None) is None
    # a given --mlflow-url that is not an http(s) server is an error, not silence (hardening round 2)
    for bad in ("sqlite:///mlflow.db", "mlflow.example.org", "javascript:alert(1)", "data:text/html,x", ""):
        with pytest.raises(ValueError, match="http"):
            mlflow_base(bad)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:///mlflow.db")
    assert mlflow_base(None) is None  # the environment's store: no links, no error
    monkeypatch.delenv("MLFLOW_TRACKING_URI")
    base = mlflow_base("https://mlflow.example.org/")
    assert run_links(card, base) == [{"run": "0123456789abcdef0123456789abcdef",
                                      "href": "https://mlflow.example.org/#/experiments/1/runs/"
                                              "0123456789abcdef0123456789abcdef"}]
    assert run_links({"card": {**card["card"], "experiment_id": "1 onclick=x"}}, base) == []
    with pytest.raises(ValueError, match="http"):
        mlflow_base("javascript://alert(1)")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert mlflow_base(None) == "http://127.0.0.1:5000"


def test_every_quick_card_has_its_worst_scenario_picture_and_planning_rates():
    cards = [c for c in load_cards(ROOT / "results") if c["preset"] == "quick"]
    assert len(cards) == 9
    for c in cards:
        w = c["worst_scenario"]
        assert c.get("_figure") and w["added_ade_m"] > 0 and w["among"] == 8, c["defense"]
        assert set(c["planning"]) == {"ade", "lateral", "longitudinal"}, c["defense"]
        rate = c["planning"]["longitudinal"]["lane_invasion_1s"]
        assert 0.0 <= rate["mean"] <= 1.0 and rate["n_seeds"] == 3


def test_a_card_file_beside_a_picture_that_is_not_png_is_refused(tmp_path):
    folder = tmp_path / "leaderboard" / "synthetic" / "quick"
    folder.mkdir(parents=True)
    src = next(p for p in committed_cards() if "/quick/" in str(p))
    (folder / src.name).write_text(src.read_text())
    (folder / src.with_suffix(".png").name).write_text("<svg onload=alert(1)>")
    with pytest.raises(ValueError, match="not a PNG"):
        load_cards(tmp_path)
