"""`usv-swarm console` end to end in a real headless browser (Debian's Chromium driven by Playwright).

Live: a realtime run of real node processes, the console as a person starts it, a click on the
map; the controller's X_h is read from the run's own task_errors.csv, and the page's safe-stop
button ends the run through the operator. Replay: the page shows the USVs where trajectory.csv
has them at the slider's time. Skipped, saying why, without Chromium or Playwright.
"""

from __future__ import annotations

import http.client
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from conftest import PROJECT_ROOT
from test_distributed_lockstep import write_scenario
from runtime.localrun import LocalRunError, find_run
from usv_swarm.scenario import load_scenario
from runtime.security import _node_rules

CHROMIUM = Path("/usr/bin/chromium")
pytestmark = [pytest.mark.timeout(400), pytest.mark.slow]
#: Generous for a loaded 2-core machine: each wait ends as soon as its condition holds.
WAIT_S = 90.0
ENV = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT)}


def _browser_or_skip():
    if not CHROMIUM.exists():
        pytest.skip(f"no Chromium at {CHROMIUM} (Debian: apt-get install -y chromium; .ci/run installs it)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("Playwright for Python is not installed (pip install -e '.[test]')")
    return sync_playwright


@pytest.fixture(scope="module")
def page():
    sync_playwright = _browser_or_skip()
    with sync_playwright() as p:
        # --no-sandbox: CI runs as root in a container, where Chromium's sandbox cannot start.
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
        tab = browser.new_page(viewport={"width": 1200, "height": 800})
        tab.set_default_timeout(WAIT_S * 1000)
        yield tab
        browser.close()


class Console:
    """``usv-swarm console ARGS`` in a process of its own, as a person starts it; `url` is what it printed."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen([sys.executable, "-m", "usv_swarm", "console", "--port", "0", *args],
                                     cwd=PROJECT_ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.append(self.proc.stdout.readline()), daemon=True)
        reader.start()
        reader.join(WAIT_S)
        found = re.search(r"open (http://\S+)", lines[0] if lines else "")
        if found is None:
            self.close()
            raise AssertionError(f"the console printed no URL: {lines} {self.proc.stderr.read()}")
        self.url = found.group(1)

    def close(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(30)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _pixel_of(page, north: float, east: float) -> tuple[float, float, float]:
    """Where the page draws the NED point, from the view it publishes on the canvas (page coordinates),
    and the metres one pixel spans."""
    data = page.eval_on_selector("#map", "e => ({...e.dataset})")
    box = page.locator("#map").bounding_box()
    scale = float(data["scale"])
    x = box["x"] + box["width"] / 2 + (east - float(data["east0"])) * scale
    y = box["y"] + box["height"] / 2 - (north - float(data["north0"])) * scale
    assert box["x"] < x < box["x"] + box["width"] and box["y"] < y < box["y"] + box["height"], (x, y, box)
    return x, y, 1.0 / scale


def _wait_for_run(swarm: str, run: subprocess.Popen):
    deadline = time.monotonic() + WAIT_S
    while True:
        try:
            info = find_run(swarm=swarm)
            if info.endpoints:
                return info
        except LocalRunError:
            pass
        assert run.poll() is None, f"the run ended before the console joined: {run.communicate()}"
        assert time.monotonic() < deadline, "the run did not publish its endpoints"
        time.sleep(0.2)


def test_a_click_on_the_map_moves_the_swarms_target_and_the_stop_button_ends_the_run(tmp_path, page):
    scenario = load_scenario(write_scenario(tmp_path, 120.0))
    out = tmp_path / "out"
    run = subprocess.Popen([sys.executable, "-m", "usv_swarm", "run", str(scenario.source), "--mode", "realtime",
                            "--out", str(out), "--no-plots", "--quiet"], cwd=PROJECT_ROOT, env=ENV,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for_run(scenario.run.swarm, run)
        with Console("--swarm", scenario.run.swarm) as console:
            page.goto(console.url)
            page.wait_for_function("() => usvConsole.positions().length === 4 && usvConsole.time() > 0.5")
            # A point up and left of the map's centre: north-west of the swarm, away from where the
            # scenario's target goes (north-east), so only the click can put X_h there.
            view = page.evaluate("usvConsole.view()")
            box = page.locator("#map").bounding_box()
            north = view["north0"] + 0.3 * box["height"] / view["scale"]
            east = view["east0"] - 0.3 * box["width"] / view["scale"]
            x, y, metres_per_pixel = _pixel_of(page, north, east)
            page.mouse.click(x, y)
            # The operator publishes the person's X_h: wait until the page sees it come back.
            page.wait_for_function("([n, e, tol]) => { const c = usvConsole.snapshot().command; "
                                   "return c && Math.abs(c.x - n) <= tol && Math.abs(c.y - e) <= tol; }",
                                   arg=[north, east, metres_per_pixel])
            assert "target (" in page.inner_text("#message")
            page.click("#stop")
            page.wait_for_function("() => usvConsole.snapshot().status.phase === 'stopped'")
            stdout, stderr = run.communicate(timeout=WAIT_S)
    finally:
        if run.poll() is None:
            run.send_signal(signal.SIGINT)
            run.wait(30)
    assert run.returncode == 3, stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] is False
    assert "operator node 'operator' ended the run: safe stop asked by usv-swarm console" \
        in metrics["incomplete_reason"]
    errors = np.genfromtxt(out / "task_errors.csv", delimiter=",", names=True)
    # The controller's X_h at the last recorded step: the clicked point, within a pixel's worth of metres.
    assert abs(errors["target_x"][-1] - north) <= metres_per_pixel
    assert abs(errors["target_y"][-1] - east) <= metres_per_pixel
    assert metrics["steps"] < scenario.run.n_steps, "the run went to its end: the stop did nothing"


def test_replay_shows_the_usvs_where_trajectory_csv_has_them(tmp_path, page):
    from usv_swarm.inprocess import run_inprocess

    scenario = load_scenario(write_scenario(tmp_path, 3.0))
    run_inprocess(scenario, tmp_path / "res", progress=False)
    trajectory = np.genfromtxt(tmp_path / "res" / "trajectory.csv", delimiter=",", names=True)
    with Console("--replay", str(tmp_path / "res")) as console:
        page.goto(console.url)
        page.wait_for_selector("#map[data-ready=replay]")
        frames = int(page.get_attribute("#time", "max")) + 1
        assert frames == len(np.unique(trajectory["t"]))
        for frame in (0, frames * 2 // 3, frames - 1):
            page.eval_on_selector("#time", "(e, i) => { e.value = i; e.dispatchEvent(new Event('input')); }",
                                  frame)
            t = float(page.get_attribute("#map", "data-t"))
            shown = {p["id"]: p for p in page.evaluate("usvConsole.positions()")}
            rows = trajectory[trajectory["t"] == t]
            assert len(rows) == len(scenario.usv_ids) == len(shown), (t, frame)
            for row in rows:
                p = shown[int(row["usv"])]
                assert (p["x"], p["y"], p["psi"]) == (row["x"], row["y"], row["psi"]), (t, row)
                # And the map draws a hull there: the pixel at its position is the USV colour (#1d4f91).
                x, y, _ = _pixel_of(page, row["x"], row["y"])
                colour = page.evaluate("([x, y]) => { const c = document.getElementById('map'); "
                                       "const r = c.getBoundingClientRect(), d = window.devicePixelRatio || 1; "
                                       "return Array.from(c.getContext('2d').getImageData("
                                       "Math.round((x - r.left) * d), Math.round((y - r.top) * d), 1, 1).data); }",
                                       [x, y])
                assert colour[:3] == [29, 79, 145], (t, int(row["usv"]), colour)


def test_every_request_needs_the_token_and_bad_input_says_which_option(tmp_path):
    (tmp_path / "empty").mkdir()
    proc = subprocess.run([sys.executable, "-m", "usv_swarm", "console", "--replay", str(tmp_path / "empty")],
                          cwd=PROJECT_ROOT, env=ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"--replay {tmp_path / 'empty'}: " in proc.stderr and "trajectory.csv" in proc.stderr
    from usv_swarm.inprocess import run_inprocess

    scenario = load_scenario(write_scenario(tmp_path, 0.5))
    run_inprocess(scenario, tmp_path / "res", progress=False)
    # An address of no interface of this host (TEST-NET-1): the bind fails.
    proc = subprocess.run([sys.executable, "-m", "usv_swarm", "console", "--host", "192.0.2.77", "--replay",
                           str(tmp_path / "res")], cwd=PROJECT_ROOT, env=ENV, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "--host 192.0.2.77 --port 8765: cannot listen" in proc.stderr
    with Console("--replay", str(tmp_path / "res")) as console:
        bare = console.url.split("?")[0]
        for url in (bare, bare + "?token=wrong", bare + "api/snapshot"):
            with pytest.raises(urllib.error.HTTPError) as info:
                urllib.request.urlopen(url, timeout=30)
            assert info.value.code == 403, url
        with urllib.request.urlopen(console.url.replace("/?", "/api/snapshot?"), timeout=30) as reply:
            assert json.loads(reply.read())["kind"] == "replay"
        # The page's files need no token, but no path leaves their folder: this .js is the project's own.
        (PROJECT_ROOT / "controller" / "__init__.js").write_text("secret")
        try:
            # http.client sends the path as it is (a browser would fold the '..' first).
            address = urllib.parse.urlsplit(bare)
            link = http.client.HTTPConnection(address.hostname, address.port, timeout=30)
            link.request("GET", "/static/" + "../" * 3 + "controller/__init__.js")
            reply = link.getresponse()
            assert reply.status == 403 and b"secret" not in reply.read()  # not a page file: the token is asked
            link.close()
        finally:
            (PROJECT_ROOT / "controller" / "__init__.js").unlink()


def test_the_console_certificate_may_watch_steer_and_stop_but_publishes_nothing():
    ingress, egress = _node_rules("console", "console", "usv/s/*")
    assert ingress["query"] == ["usv/s/*/teleop", "usv/s/*/stop"]
    assert "put" not in ingress and "liveliness_token" not in ingress
    assert set(ingress["declare_subscriber"]) == {"usv/s/*/state/*", "usv/s/*/tau", "usv/s/*/command",
                                                  "usv/s/*/obstacles", "usv/s/*/event/**"}
    operator_in, operator_out = _node_rules("operator", "operator", "usv/s/*")
    assert "usv/s/*/stop" in operator_in["declare_queryable"] and "usv/s/*/stop" in operator_out["query"]
