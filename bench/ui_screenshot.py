"""A screenshot of a grid's runs table in the MLflow UI, taken without a desktop.

Starts `combou ui --name GRID` on a free loopback port (on COMBOU_HOME), opens the URL it prints in
headless Chromium, waits until the runs table lists the grid's runs, closes MLflow's assistant panel
(it opens by itself on a browser's first visit to a local server), saves a PNG and stops the server.

    COMBOU_HOME=/tmp/h16demo python bench/ui_screenshot.py --name demo --out docs/mlflow_runs.png

Setup (Debian/Ubuntu; Playwright's own browser download is not needed, nor reachable everywhere):
    apt-get install chromium            # the browser (or set CHROMIUM=/path/to/chrome)
    pip install -e '.[ui]'              # playwright: drives it
The docs/ screenshot is of the demo grid:
    COMBOU_HOME=/tmp/h16demo OMP_NUM_THREADS=1 combou grid --envs hopper --variants all --seeds 0 \
        --profile smoke --name demo
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
URL = re.compile(r"^grid \S+: (http://\S+#/experiments/\S+)$")


def find_chromium() -> str:
    for cand in (os.environ.get("CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        path = cand and shutil.which(cand)
        if path:
            return path
    sys.exit("error: no Chromium found: apt-get install chromium (or set CHROMIUM=/path/to/chrome)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_ui(name: str, port: int) -> tuple[subprocess.Popen, str]:
    """`combou ui` in its own session; the URL it prints, once its server answers."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    ui = subprocess.Popen([sys.executable, "-m", "flows.cli", "ui", "--name", name, "--port", str(port)],
                          cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                          start_new_session=True)
    first = ui.stdout.readline().strip()
    m = URL.match(first)
    if not m:
        stop_ui(ui)
        sys.exit(f"error: combou ui printed no grid URL: {first or 'nothing'} (exit {ui.poll()})")
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and ui.poll() is None:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as r:
                if r.status == 200:
                    return ui, m[1]
        except OSError:
            time.sleep(0.5)
    stop_ui(ui)
    sys.exit(f"error: the MLflow UI did not answer on port {port}")


def stop_ui(ui: subprocess.Popen) -> None:
    if ui.poll() is None:
        ui.send_signal(signal.SIGTERM)  # `combou ui` stops its server and everything under it
        try:
            ui.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(ui.pid, signal.SIGKILL)
            ui.wait(10)


def screenshot(url: str, out: Path, chromium: str, width: int, height: int) -> int:
    """Opens `url`, waits for the table's run rows, closes the assistant panel, saves `out`; the number
    of run rows seen."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--disable-gpu"])
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(url)
            rows = page.locator(".ag-center-cols-container .ag-row")
            rows.first.wait_for(timeout=60_000)
            close = page.locator("[data-component-id='mlflow.assistant.chat_panel.close']")
            if close.count():
                close.first.click()
            page.wait_for_timeout(1000)  # the table re-lays out into the freed width
            out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out))
            return rows.count()
        finally:
            browser.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--name", required=True, help="grid (MLflow experiment) on COMBOU_HOME")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "mlflow_runs.png")
    ap.add_argument("--width", type=int, default=1440)
    ap.add_argument("--height", type=int, default=600)
    args = ap.parse_args()
    chromium = find_chromium()
    ui, url = start_ui(args.name, free_port())
    try:
        n = screenshot(url, args.out, chromium, args.width, args.height)
    finally:
        stop_ui(ui)
    print(f"{url}\n{n} run rows; screenshot {args.out} ({args.out.stat().st_size // 1024} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
