"""The viewer in a real browser: headless Chromium (SwiftShader WebGL) driven by Playwright.

Each test starts the viewer on a free localhost port with a short synthetic scene (2 s: a
cylinder turning, vision lost during the turn), loads the page, and checks both sides: the
server's playback state (the timeline advances after pressing Play, steps, scrubs, survives a
closed tab) and what the browser drew (the tactile estimate's orange in a screenshot of the
canvas and in ``client.get_render``). The exported standalone HTML is checked the same way,
served from a local HTTP server. Screenshots are kept (see conftest.py).
"""

from __future__ import annotations

import functools
import http.server
import threading
import time

import numpy as np
import pytest

from workbench.viewer.layers import COLOURS

DURATION = 2.0


def orange_pixels(rgb: np.ndarray) -> int:
    """Pixels of the tactile estimate's colour (orange, shaded by the scene's lights)."""
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    return int(np.count_nonzero((r > 170) & (g > 60) & (g < 205) & (b < 110) & (r - g > 40)))


def png_to_rgb(data: bytes) -> np.ndarray:
    import cv2

    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def save_rgb(path, rgb: np.ndarray) -> None:
    import cv2

    cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb[..., :3]), cv2.COLOR_RGB2BGR))
    print(f"screenshot: {path}")


def wait_until(pred, timeout: float = 15.0, interval: float = 0.05) -> bool:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if pred():
            return True
        time.sleep(interval)
    return pred()


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    from workbench.viewer.synthetic import synthetic_result

    return synthetic_result(duration=DURATION, urdf_dir=tmp_path_factory.mktemp("urdf"))


@pytest.fixture(scope="module")
def viewer(result):
    from workbench.viewer.app import ReplayViewer, make_server, server_url
    from workbench.viewer.playback import build_playback

    server = make_server(port=0)
    v = ReplayViewer(server, build_playback(result))
    v.url = server_url(server)
    yield v
    v.close()
    server.stop()


def open_viewer(page, url: str) -> None:
    page.goto(url)
    page.wait_for_selector("canvas", timeout=30_000)
    page.get_by_text("Connected").first.wait_for(timeout=30_000)


@pytest.fixture(scope="module")
def viewer_page(browser, viewer):
    """One tab on the viewer, shared by the tests below (a page load costs seconds in
    software WebGL); each test leaves the viewer paused."""
    context = browser.new_context(viewport={"width": 1000, "height": 700})
    page = context.new_page()
    open_viewer(page, viewer.url)
    yield page
    context.close()


def test_orange_detector_matches_the_tactile_colour():
    patch = np.zeros((4, 4, 3), np.uint8)
    patch[:2] = COLOURS["tactile"]
    patch[2:] = COLOURS["hand"]
    assert orange_pixels(patch) == 8


def test_play_advances_the_timeline_and_the_scene_is_drawn(result, viewer, viewer_page, artifacts):
    page = viewer_page
    assert wait_until(lambda: len(viewer.server.get_clients()) == 1)
    assert not viewer.snapshot()["playing"]
    t_before = viewer.snapshot()["t"]
    page.get_by_role("button", name="Play").click()
    assert wait_until(lambda: viewer.snapshot()["playing"])
    assert wait_until(lambda: viewer.snapshot()["t"] > t_before + 0.3)
    updates = viewer.snapshot()["updates"]
    assert wait_until(lambda: viewer.snapshot()["updates"] > updates + 5)
    page.get_by_role("button", name="Pause").wait_for(timeout=10_000)

    time.sleep(1.0)  # let SwiftShader draw a few frames
    shot = png_to_rgb(page.screenshot())
    save_rgb(artifacts / "viewer.png", shot)
    box = page.locator("canvas").first.bounding_box()
    x0, y0 = int(box["x"]), int(box["y"])
    scene = shot[y0 : y0 + int(box["height"]), x0 : x0 + int(box["width"]) - 450]  # not the panel
    assert orange_pixels(scene) > 300, "the tactile object is not on screen"

    client = next(iter(viewer.server.get_clients().values()))
    # get_render draws from the client's camera at the requested size: bring it close enough
    # that the object is more than its ground-truth wireframe at this resolution
    target = np.asarray(result.episode.T_palm_object_initial)[:3, 3]
    client.camera.look_at = target
    client.camera.position = target + np.array([0.08, -0.10, 0.05])
    time.sleep(0.5)
    render = client.get_render(480, 640, timeout=30.0)
    save_rgb(artifacts / "viewer_get_render.png", render)
    assert orange_pixels(render) > 100
    page.get_by_role("button", name="Pause").click()
    assert wait_until(lambda: not viewer.snapshot()["playing"])


def test_step_buttons_and_timeline_scrub(viewer, viewer_page, artifacts):
    page = viewer_page
    viewer.pause()
    viewer.seek(0.5)
    k = viewer.snapshot()["step"]
    page.get_by_role("button", name="forward ▶").click()
    assert wait_until(lambda: viewer.snapshot()["step"] == k + 1)
    page.get_by_role("button", name="◀ back").click()
    page.get_by_role("button", name="◀ back").click()
    assert wait_until(lambda: viewer.snapshot()["step"] == k - 1)
    assert not viewer.snapshot()["playing"]

    # The timeline's number box: type a time, the server jumps there.
    time_box = page.locator(
        "xpath=//label[text()='Time [s]']/ancestor::div[contains(@class, 'mantine-Flex-root')][1]"
        "//input[contains(@class, 'NumberInput-input')]"
    )
    time_box.fill("1.5")
    time_box.press("Enter")
    assert wait_until(lambda: abs(viewer.snapshot()["t"] - 1.5) < 0.05), viewer.snapshot()
    # The slider itself, from the keyboard: Home scrubs to the start, then one step right.
    thumb = page.locator(
        "xpath=//label[text()='Time [s]']/ancestor::div[contains(@class, 'mantine-Flex-root')][1]"
        "//div[@role='slider']"
    )
    thumb.focus()
    thumb.press("Home")
    assert wait_until(lambda: viewer.snapshot()["t"] == viewer.t0), viewer.snapshot()
    thumb.press("ArrowRight")
    assert wait_until(lambda: viewer.snapshot()["t"] > viewer.t0), viewer.snapshot()
    save_rgb(artifacts / "viewer_scrubbed.png", png_to_rgb(page.screenshot()))


def test_several_tabs_and_closing_one_does_not_stop_the_run(
    viewer, viewer_page, browser, artifacts
):
    ctx = browser.new_context(viewport={"width": 800, "height": 560})
    try:
        a, b = ctx.new_page(), ctx.new_page()
        for tab in (a, b):
            tab.goto(viewer.url)
        for tab in (a, b):
            tab.get_by_text("Connected").first.wait_for(timeout=30_000)
        assert wait_until(lambda: len(viewer.server.get_clients()) == 3)
        viewer.play()
        a.close()
        assert wait_until(lambda: len(viewer.server.get_clients()) == 2)
        t = viewer.snapshot()["t"]
        assert wait_until(lambda: viewer.snapshot()["t"] != t)
        assert viewer.snapshot()["playing"]
        # A tab that stayed sees the run: its status panel follows the server's steps.
        step = viewer.snapshot()["step"]
        b.wait_for_function(
            "s => [...document.querySelectorAll('[data-step]')].some(e => +e.dataset.step !== s)",
            arg=step,
            timeout=15_000,
        )
        save_rgb(artifacts / "second_tab.png", png_to_rgb(b.screenshot()))
    finally:
        viewer.pause()
        ctx.close()


@pytest.fixture
def exported(result, tmp_path):
    from workbench.viewer.export import export_html
    from workbench.viewer.playback import build_playback

    export_html(build_playback(result), tmp_path / "replay.html", fps=20.0, frame_rate=5.0)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}/replay.html"
    httpd.shutdown()
    httpd.server_close()


def test_exported_html_plays_without_a_server(exported, page, artifacts):
    page.goto(exported)
    page.wait_for_selector("canvas", timeout=30_000)
    # The player fades the scene in: poll until the tactile object shows.
    shot = None
    deadline = time.time() + 30.0
    while time.time() < deadline:
        shot = png_to_rgb(page.screenshot())
        if orange_pixels(shot) > 300:
            break
        time.sleep(0.5)
    save_rgb(artifacts / "export.png", shot)
    assert orange_pixels(shot) > 300, "the exported replay did not draw the tactile object"
    # The player's timeline moves by itself.
    t1 = page.evaluate(PLAYER_TIME)
    assert t1 is not None, "no time readout in the player"
    assert wait_until(lambda: page.evaluate(PLAYER_TIME) != t1, timeout=15.0)


# The embedded player's time readout: the first input whose value parses as a number.
PLAYER_TIME = """() => {
  for (const e of document.querySelectorAll('input')) {
    const v = parseFloat(e.value);
    if (!Number.isNaN(v)) return v;
  }
  return null;
}"""
