"""The page in a real browser: Playwright drives Debian's Chromium (headless) against a server the test starts.

`make test` installs Debian's `chromium` where it is missing (apt-get, as root); Playwright is handed its path
and never downloads a browser of its own. The test skips, saying why, only where no Chromium is installed.
It saves a screenshot of the finished navigation; with VPNAV_SCREENSHOT=docs/tap-to-navigate.png it writes the
README's screenshot there (so a plain `make test` changes no tracked file).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from vpnav.app.server import background_server, create_app
from vpnav.app.service import TapService
from vpnav.data.episodes import load_episodes

REPOSITORY = Path(__file__).resolve().parents[2]
AGENT_RGB = (255, 157, 46)  # the agent's path on the map (app.js, AGENT)
COUNT_PIXELS = """rgb => {
    const c = document.querySelector('#map');
    const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
    let n = 0;
    for (let i = 0; i < d.length; i += 4)
        if ([0, 1, 2].every(k => Math.abs(d[i + k] - rgb[k]) < 8)) n++;
    return n; }"""


def chromium() -> str | None:
    for candidate in (shutil.which("chromium"), "/usr/bin/chromium"):
        if candidate and Path(candidate).is_file():
            return candidate
    return None


def followed_route(service: TapService, world: Path) -> tuple[str, list[str], list[dict]]:
    """A one-floor val_unseen episode whose start, middle and goal the follower follows to the goal when tapped:
    (scan, the three viewpoints, the navigation's events). The first one-floor episode when none does."""
    chosen = None
    for episode in load_episodes(world / "R2R_val_unseen.json"):
        node2pix = service.node2pix(episode.scan)
        path = episode.path
        if len({node2pix[v][2] for v in path}) > 1:
            continue
        viewpoints = [path[0], path[len(path) // 2], path[-1]]
        route = service.route(episode.scan, [(node2pix[v][2], tuple(node2pix[v][0])) for v in viewpoints])
        events = list(service.navigate(route, "follower", 15))
        chosen = chosen or (episode.scan, viewpoints, events)
        if events[-1]["SR"] == 100.0 and events[-1]["steps"] > 1:
            return episode.scan, viewpoints, events
    assert chosen is not None
    return chosen


def launch(playwright, executable: str):
    return playwright.chromium.launch(executable_path=executable, headless=True, args=["--no-sandbox"])


def open_floor(browser, url: str, scan: str, floor: int, setting: str = "discrete"):
    """A page showing `floor` of `scan` in `setting`, ready for taps."""
    page = browser.new_context(viewport={"width": 1280, "height": 720}, has_touch=True).new_page()
    page.goto(url)
    page.wait_for_selector("body[data-state=ready]")
    if setting != "discrete":
        page.select_option("#setting", setting)
        page.wait_for_function("s => window.tapToNavigate.setting === s", arg=setting)
    page.select_option("#scan", scan)  # the page reads loading until the scan's first floor is shown
    page.wait_for_selector("body[data-state=ready]")
    page.select_option("#floor", str(floor))
    page.wait_for_selector("body[data-state=ready]")
    assert page.evaluate("() => window.tapToNavigate.floor") == floor
    return page


def needs_browser() -> tuple[str, object]:
    executable = chromium()
    if executable is None:
        pytest.skip("Debian's chromium is not installed (make test installs it with apt-get where it runs as root)")
    return executable, pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed")


def test_tap_three_points_navigate_and_see_the_path(world, tmp_path):
    executable, sync_api = needs_browser()
    service = TapService(world)
    scan, viewpoints, events = followed_route(service, world)
    expected, visited = events[-1], 1 + sum(len(e["points"]) for e in events[1:-1])
    node2pix = service.node2pix(scan)
    floor = node2pix[viewpoints[0]][2]
    with background_server(create_app(service)) as url, sync_api.sync_playwright() as playwright:
        browser = launch(playwright, executable)
        try:
            page = open_floor(browser, url, scan, floor)
            centre = np.mean([node2pix[v][0] for v in viewpoints], axis=0).tolist()
            x, y = page.evaluate("([u, v]) => window.tapToNavigate.clientPoint(u, v)", centre)
            spread = "([a, b]) => Math.hypot(...[0, 1].map(i => window.tapToNavigate.clientPoint(...a)[i] " \
                     "- window.tapToNavigate.clientPoint(...b)[i]))"
            ends = [node2pix[viewpoints[0]][0], node2pix[viewpoints[-1]][0]]
            before = page.evaluate(spread, ends)
            page.mouse.move(x, y)
            page.mouse.wheel(0, -150)  # zoom in about the route's centre
            page.wait_for_function(f"ends => ({spread})(ends) > 1.1 * {before}", arg=ends)
            page.mouse.down()
            page.mouse.move(x + 40, y + 30, steps=5)  # a drag pans: no waypoint
            page.mouse.up()
            assert page.text_content("#message") == ""
            for k, viewpoint in enumerate(viewpoints):
                (u, v) = node2pix[viewpoint][0]
                x, y = page.evaluate("([u, v]) => window.tapToNavigate.clientPoint(u, v)", [u + 1.5, v - 1.5])
                if k == 1:
                    page.touchscreen.tap(x, y)
                else:
                    page.mouse.click(x, y)
                page.wait_for_function("n => document.querySelector('#message').textContent"
                                       ".startsWith(n + ' waypoint')", arg=k + 1)
            assert page.locator("#prompts img").count() == 1
            assert page.evaluate(COUNT_PIXELS, list(AGENT_RGB)) == 0
            page.click("#navigate")
            page.wait_for_selector("body[data-state=done]", timeout=60_000)
            assert page.text_content("#steps") == str(expected["steps"])
            assert page.text_content("#path-count") == f"{visited} viewpoints"
            assert page.text_content("#ne") == f"{expected['NE']:.2f} m"
            assert page.get_attribute("#view", "src").startswith("data:image/jpeg;base64,")
            assert page.evaluate(COUNT_PIXELS, list(AGENT_RGB)) > 50  # the agent's path is drawn over the map
            screenshot = REPOSITORY / os.environ.get("VPNAV_SCREENSHOT", str(tmp_path / "tap-to-navigate.png"))
            page.screenshot(path=str(screenshot))
            assert screenshot.stat().st_size > 10_000
        finally:
            browser.close()


def test_continuous_setting_free_taps_navigate_and_see_the_path(world, episode, tmp_path):
    """Three free taps in the continuous setting (the one-floor episode's start, middle and goal viewpoints), then
    Navigate: the page shows the low-level actions, every position and the scores the server streamed."""
    executable, sync_api = needs_browser()
    service = TapService(world)
    node2pix = service.node2pix(episode.scan)
    path = episode.path
    viewpoints = [path[0], path[len(path) // 2], path[-1]]
    floor = node2pix[viewpoints[0]][2]
    with background_server(create_app(service)) as url, sync_api.sync_playwright() as playwright:
        browser = launch(playwright, executable)
        try:
            page = open_floor(browser, url, episode.scan, floor, "continuous")
            for k, viewpoint in enumerate(viewpoints):
                (u, v) = node2pix[viewpoint][0]
                x, y = page.evaluate("([u, v]) => window.tapToNavigate.clientPoint(u, v)", [u + 1.5, v - 1.5])
                page.mouse.click(x, y)
                page.wait_for_function("n => document.querySelector('#message').textContent"
                                       ".startsWith(n + ' waypoint')", arg=k + 1)
            assert page.locator("#prompts img").count() == 1
            with page.expect_response("**/api/navigate") as answer:
                page.click("#navigate")
            page.wait_for_selector("body[data-state=done]", timeout=60_000)
            stream = [json.loads(line) for line in answer.value.text().splitlines()]
            end, positions = stream[-1], 1 + sum(len(e["points"]) for e in stream[1:-1])
            assert end["event"] == "end" and end["steps"] == positions - 1 > 1
            assert page.text_content("#steps") == str(end["steps"])
            assert page.text_content("#path-count") == f"{positions} positions"
            assert page.text_content("#ne") == f"{end['NE']:.2f} m"
            assert page.text_content("#collisions") == str(end["collisions"])
            assert page.get_attribute("#view", "src").startswith("data:image/jpeg;base64,")
            assert page.evaluate(COUNT_PIXELS, list(AGENT_RGB)) > 50  # the agent's path is drawn over the map
            page.screenshot(path=str(tmp_path / "tap-to-navigate-continuous.png"))
        finally:
            browser.close()
