"""Screenshot of the MLflow UI on a store, taken in headless Chromium (docs/TRACKING.md).

    python scripts/screenshot_mlflow_ui.py --store sqlite:///mlflow.db --out docs/img/mlflow_runs.png \\
        [--dataset synthetic] [--page runs|matrix] [--chromium /usr/bin/chromium]

Starts ``mlflow ui`` on 127.0.0.1 (a free port), waits until it answers, opens the experiment's
runs page (``--page matrix``: the newest ``bench matrix`` run's page) in headless Chromium through
Selenium and the system driver (Debian's ``chromium`` and ``chromium-driver``; ``pip install
'trajrobust[browser]'``), closes the assistant side panel, unfolds the matrix runs so their cells
show, saves the screenshot and stops the server.
"""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from trajrobust.store import schema as S
from trajrobust import store


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(url: str, seconds: float = 90.0) -> None:
    t0 = time.time()
    while time.time() - t0 < seconds:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise RuntimeError(f"mlflow ui did not answer at {url} within {seconds:.0f} s")


def page_url(base: str, uri: str, dataset: str, page: str) -> str:
    exp = store.experiments(uri).get(dataset)
    if exp is None:
        raise ValueError(f"{uri}: no trajrobust-{dataset} experiment")
    if page == "runs":
        return f"{base}/#/experiments/{exp}/runs"
    runs = store.load_matrix_runs(uri, [dataset])
    live = store.search_frame(uri, [exp], f"tags.`{S.tag('kind')}` = '{store.KIND_MATRIX}'")
    ids = [r["run_id"] for r in runs] or list(live["run_id"])
    if not ids:
        raise ValueError(f"{uri}: no bench matrix run in trajrobust-{dataset}")
    return f"{base}/#/experiments/{exp}/runs/{ids[-1]}"


def shoot(url: str, out: Path, chromium: str, driver: str, size: str) -> None:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as EC
    from selenium.webdriver.support.ui import WebDriverWait

    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", f"--window-size={size}"):
        opts.add_argument(a)
    browser = webdriver.Chrome(service=Service(driver), options=opts)
    try:
        browser.get(url)
        wait = WebDriverWait(browser, 60)
        wait.until(EC.presence_of_element_located((By.XPATH, "//*[contains(text(), 'matching runs')]")))
        time.sleep(2)
        # the "MLflow Assistant" side panel covers a third of the table: close it when it is there
        for b in browser.find_elements(By.CSS_SELECTOR, "button[data-component-id='mlflow.assistant.chat_panel.close']"):
            b.click()
        # widen the Run Name column so the cell names (defense/train attack/seed preset budget) show whole
        from selenium.webdriver.common.action_chains import ActionChains

        for h in browser.find_elements(By.XPATH, "//*[@role='columnheader'][.//*[text()='Run Name']]"
                                                  "//*[contains(@class, 'ag-header-cell-resize')]"):
            ActionChains(browser).click_and_hold(h).move_by_offset(190, 0).release().perform()
        # unfold every matrix run (the [+] before its name) so its cells show beneath it
        for b in browser.find_elements(By.CSS_SELECTOR, "button[data-component-id*='runnamecellrenderer']"):
            b.click()
            time.sleep(0.5)
        time.sleep(2)
        browser.save_screenshot(str(out))
    finally:
        browser.quit()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", required=True, help="tracking URI, e.g. sqlite:///mlflow.db")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--dataset", default="synthetic")
    ap.add_argument("--page", choices=["runs", "matrix"], default="runs")
    ap.add_argument("--chromium", default=shutil.which("chromium") or shutil.which("chromium-browser"))
    ap.add_argument("--driver", default=shutil.which("chromedriver"))
    ap.add_argument("--size", default="1800,1000", help="window width,height in pixels")
    args = ap.parse_args()
    if not args.chromium or not args.driver:
        print("needs chromium and chromedriver: apt-get install chromium chromium-driver", file=sys.stderr)
        return 2
    uri = store.resolve_uri(args.store)
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    server = subprocess.Popen([sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", uri, "--host", "127.0.0.1",
                               "--port", str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait(base + "/health")
        url = page_url(base, uri, args.dataset, args.page)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        shoot(url, args.out, args.chromium, args.driver, args.size)
    finally:
        server.terminate()
        server.wait(timeout=30)
    print(f"{url} -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
