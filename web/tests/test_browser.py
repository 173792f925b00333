"""The viewer in a real browser: headless Chromium (SwiftShader WebGL) driven by Playwright.

The viewer runs on a free localhost port with a short synthetic scene (2 s: a cylinder turning
+-25 deg about its axis, vision lost while the turn exceeds 15 deg), one tab is loaded and
shared by the tests below, and each check reads the page: viser's scene tree as the page holds
it (``window.__viserSceneTree``, poses from ``window.__viserMutable.nodePoseData``), the uPlot
charts it drew (``window.__viserTestpoints``), the
status and legend HTML, and screenshots. Expected values come from the synthetic scene's
construction (the turn is 25 sin(2 pi t / 2 s) deg; vision is lost where it exceeds 15 deg),
not from the viewer. The exported standalone HTML, the live viewer and a run still computing
are checked the same way. Screenshots go to ``web/artifacts/`` (see conftest.py).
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

# The shared page's first load and screenshot (software WebGL compiling every shader) is
# billed to the first test that uses it: minutes on a loaded 2-core machine.
pytestmark = pytest.mark.timeout(900)


def turn_deg(t):
    """The synthetic scene's turn about the cylinder axis [deg] (its construction)."""
    return 25.0 * np.sin(2 * np.pi * np.asarray(t) / DURATION)


def orange_pixels(rgb: np.ndarray) -> int:
    """Pixels of the tactile estimate's colour (orange, shaded by the scene's lights)."""
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    return int(np.count_nonzero((r > 170) & (g > 60) & (g < 205) & (b < 110) & (r - g > 40)))


def drawn_pixels(rgb: np.ndarray) -> int:
    """Pixels that are not the page's white background (anything drawn in the scene)."""
    return int(np.count_nonzero(np.any(rgb[..., :3] < 235, axis=-1)))


def scene_only(rgb: np.ndarray) -> np.ndarray:
    """The 3D view of a viewer screenshot with the panels blanked: the control panel (right),
    the legend (top left) and the camera panel (bottom left) as the viewer floats them, so
    that colour counts see the scene, not the panels' text and camera image."""
    out = rgb.copy()
    h, w = out.shape[:2]
    out[:, w - 400 :] = 255
    out[:230, :330] = 255
    out[h - 380 :, :510] = 255
    return out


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


def screenshot_until(page, pred, timeout: float = 20.0) -> np.ndarray:
    """Screenshots until ``pred(rgb)`` holds or ``timeout`` [s] passes; the last one. A
    software-WebGL page can take a moment to draw after its state changed (a white frame
    was once caught there); the assertion on the shot stays the caller's."""
    deadline = time.time() + timeout
    while True:
        shot = png_to_rgb(page.screenshot(timeout=180_000))
        if pred(shot) or time.time() > deadline:
            return shot
        time.sleep(0.3)


# The page's own state, read in the page.
SCENE_NODE = """name => {
  const st = window.__viserSceneTree && window.__viserSceneTree.getState();
  if (!st || !st[name]) return null;
  const n = st[name];
  const pose = ((window.__viserMutable || {}).nodePoseData || {})[name] || {};
  return {type: n.message.type, wxyz: pose.wxyz || null, position: pose.position || null,
          visible: n.effectiveVisibility !== undefined ? n.effectiveVisibility : n.visibility};
}"""
CHART = """title => {
  const reg = (window.__viserTestpoints || {}).uplots || {};
  for (const [uuid, tp] of Object.entries(reg)) {
    const c = tp.chart;
    const t = (c.root.querySelector('.u-title') || {}).textContent || '';
    if (t.includes(title)) return {
      uuid, title: t, creates: tp.createCount,
      labels: c.series.map(s => s.label),
      data: c.data.map(col => Array.from(col,
        v => (v === null ? null : (Number.isNaN(v) ? 'NaN' : v)))),
    };
  }
  return null;
}"""
STATUS = """() => {
  const e = [...document.querySelectorAll('[data-step]')].pop();
  if (!e) return null;
  const rows = {};
  for (const r of e.querySelectorAll('tr[data-source]')) rows[r.dataset.source] = r.dataset.state;
  return {t: parseFloat(e.dataset.t), step: +e.dataset.step, text: e.textContent, rows};
}"""
LEGEND = """() => [...document.querySelectorAll('[data-legend]')].map(e => e.dataset.legend)"""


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
    page.wait_for_selector("canvas", timeout=120_000)
    page.get_by_text("Connected").first.wait_for(timeout=120_000)
    # viser's "Software WebGL rendering detected" notice covers the legend: close it
    close = page.locator(".mantine-Notification-closeButton")
    if close.count():
        close.first.click()


def new_tab(viewer, page):
    """Load the viewer in ``page`` and return the Tab the viewer made for it."""
    before = set(viewer.tabs)
    open_viewer(page, viewer.url)
    assert wait_until(lambda: set(viewer.tabs) - before)
    (cid,) = set(viewer.tabs) - before
    tab = viewer.tab(cid)
    page.wait_for_function("() => document.querySelector('[data-step]') !== null")
    return tab


#: The shared tab's page while it is open (see ``_freeze_the_shared_page``).
_SHARED: dict[str, object] = {}


def set_frozen(page, frozen: bool) -> None:
    """Freeze a page (no rendering, no script: Chromium's page lifecycle, over CDP) or wake
    it. The viewer's page renders WebGL in software every animation frame; an idle one
    left running takes CPU from the page and the server a test is using."""
    cdp = page.context.new_cdp_session(page)
    try:
        cdp.send("Page.setWebLifecycleState", {"state": "frozen" if frozen else "active"})
    finally:
        cdp.detach()


@pytest.fixture(autouse=True)
def _freeze_the_shared_page(request):
    """Tests that do not use the shared tab run with it frozen (it keeps its state)."""
    page = _SHARED.get("page")
    if page is None or "viewer_page" in request.fixturenames:
        yield
        return
    set_frozen(page, True)
    try:
        yield
    finally:
        set_frozen(page, False)


@pytest.fixture(scope="module")
def viewer_page(browser, viewer):
    """One tab on the viewer, shared by the tests below (a page load costs seconds in
    software WebGL); each test leaves its tab paused."""
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    page = context.new_page()
    page.set_default_timeout(120_000)
    tab = new_tab(viewer, page)
    with viewer._lock:
        tab.pause()
    # The first frame compiles every shader (tens of seconds in SwiftShader on a loaded
    # machine): pay it once here.
    page.screenshot(timeout=180_000)
    _SHARED["page"] = page
    yield page, tab
    _SHARED.pop("page", None)
    context.close()


def seek(viewer, tab, page, t: float) -> None:
    with viewer._lock:
        tab.pause()
        tab.seek(t)
    k = viewer.playback.step_at(t)
    page.wait_for_function(
        "k => [...document.querySelectorAll('[data-step]')].some(e => +e.dataset.step === k)",
        arg=k,
        timeout=15_000,
    )


def test_orange_detector_matches_the_tactile_colour():
    patch = np.zeros((4, 4, 3), np.uint8)
    patch[:2] = COLOURS["tactile_rigid"]
    patch[2:] = COLOURS["hand"]
    assert orange_pixels(patch) == 8


def test_play_advances_this_tabs_time_and_the_scene_is_drawn(viewer, viewer_page, artifacts):
    page, tab = viewer_page
    t_before = tab.t
    page.get_by_role("button", name="Play").click()
    assert wait_until(lambda: tab.playing)
    assert wait_until(lambda: tab.t > t_before + 0.3)
    page.get_by_role("button", name="Pause").wait_for(timeout=10_000)
    page.get_by_role("button", name="Pause").click()
    assert wait_until(lambda: not tab.playing)
    # Wherever it paused, the scene is drawn (the hand and the objects: not a blank page).
    # How orange the tactile object looks there depends on the moment: the translucent
    # vision and fused objects cover it while vision is seen (a CI run paused where only
    # 274 orange pixels showed), so its colour is checked where vision is lost.
    shot = screenshot_until(page, lambda rgb: drawn_pixels(scene_only(rgb)) > 5000)
    assert drawn_pixels(scene_only(shot)) > 5000, "the scene is not drawn"
    seek(viewer, tab, page, 0.5)  # |turn| = 25 deg: vision lost (the scene's construction)
    shot = screenshot_until(page, lambda rgb: orange_pixels(scene_only(rgb)) > 3000)
    assert orange_pixels(scene_only(shot)) > 3000, "the tactile object is not on screen"


def test_marker_is_drawn_on_the_object_and_turns_with_it(viewer, viewer_page, artifacts):
    """The marker (its black modules and white quiet zone, from the marker definition) is
    drawn under each source's object (the page's scene tree), and the object carrying it
    turns by the scene's angle: at rest, mid-turn, under occlusion."""
    page, tab = viewer_page
    for part in ("white", "black"):
        node = page.evaluate(SCENE_NODE, f"/objects/tactile_rigid/marker0/{part}")
        assert node is not None and "Mesh" in node["type"], node
    assert page.evaluate(SCENE_NODE, "/objects/ground_truth/marker0") is not None  # its outline
    quats = {}
    shots = {}
    shown_t = {}
    for name, t in (("rest", 0.0), ("mid_turn", 0.25), ("occluded", 0.5)):
        seek(viewer, tab, page, t)
        time.sleep(0.6)  # let SwiftShader draw
        node = page.evaluate(SCENE_NODE, "/objects/ground_truth")
        quats[name] = np.array(node["wxyz"])
        shown_t[name] = page.evaluate(STATUS)["t"]  # the step the page shows
        shots[name] = png_to_rgb(page.screenshot(timeout=180_000))
        save_rgb(artifacts / f"viewer_{name}.png", shots[name])
    # the page's object turned about its axis by the scene's angle between rest and t
    for name in ("mid_turn", "occluded"):
        d = abs(np.dot(quats["rest"], quats[name]))
        angle = np.degrees(2 * np.arccos(min(1.0, d)))
        assert angle == pytest.approx(abs(turn_deg(shown_t[name])), abs=0.05)
    # the marker nodes hang under the objects that turned (same pose in the page)
    # and what is drawn changes where the marker is: the dark (marker) pixels move
    dark = {k: np.all(scene_only(v) < 50, axis=2) for k, v in shots.items()}
    moved = np.count_nonzero(dark["rest"] ^ dark["occluded"])
    assert moved > 50, "the marker's pixels did not change during the turn"


def test_legend_names_every_source_shown(viewer, viewer_page):
    page, tab = viewer_page
    names = page.evaluate(LEGEND)
    for source in viewer.playback.tracks:
        assert source in names, f"{source} missing from the legend {names}"


def test_a_gap_is_drawn_as_a_gap_and_named(viewer, viewer_page, result, artifacts):
    page, tab = viewer_page
    t_lost = 0.5  # |turn| = 25 deg > 15: vision lost (the scene's construction)
    seek(viewer, tab, page, t_lost)
    st = page.evaluate(STATUS)
    assert st["rows"]["vision"] == "lost" and "vision lost" in st["text"]
    # the lost source is drawn greyed at its last pose (the page's scene tree), not hidden
    gap = page.evaluate(SCENE_NODE, "/gaps/vision")
    assert gap is not None and gap["visible"]
    vt = result.tracks["vision"]
    last_ok = max(i for i, s in enumerate(vt.status) if s == "ok" and vt.t[i] <= t_lost)
    np.testing.assert_allclose(gap["position"], vt.Ts_palm_object[last_ok][:3, 3], atol=1e-6)
    assert not page.evaluate(SCENE_NODE, "/objects/vision")["visible"]
    # in the plots the gap is null (uPlot breaks the line there), not a line through it
    chart = page.evaluate(CHART, "Angle about the manipulation axis")
    x = np.array(chart["data"][0], dtype=float)
    col = chart["data"][chart["labels"].index("vision")]
    # lost where the turn exceeds 15 deg at the last camera frame (15 fps: up to 67 ms, 5 deg,
    # before the step): surely lost beyond 21 deg
    lost = np.abs(turn_deg(x)) > 21.0
    assert lost.any()
    assert all(col[i] is None for i in np.flatnonzero(lost)), "vision not a gap where lost"
    assert "NaN" not in col
    seek(viewer, tab, page, 0.0)
    assert page.evaluate(STATUS)["rows"]["vision"] == "ok"
    assert not page.evaluate(SCENE_NODE, "/gaps/vision")["visible"]


def test_angle_plot_follows_ground_truth(viewer, viewer_page):
    page, tab = viewer_page
    chart = page.evaluate(CHART, "Angle about the manipulation axis")
    assert chart is not None
    for source in viewer.playback.tracks:
        assert source in chart["labels"]
    assert "occluded" in chart["labels"]
    x = np.array(chart["data"][0], dtype=float)
    gt = np.array(
        [np.nan if v is None else v for v in chart["data"][chart["labels"].index("ground_truth")]]
    )
    rigid = np.array(
        [np.nan if v is None else v for v in chart["data"][chart["labels"].index("tactile_rigid")]]
    )
    ok = np.isfinite(gt)
    assert ok.sum() > 50
    np.testing.assert_allclose(gt[ok], turn_deg(x[ok]), atol=1e-2)  # the truth is the turn
    both = ok & np.isfinite(rigid)
    assert np.max(np.abs(rigid[both] - gt[both])) < 5.0  # the estimate follows it
    # occlusion shading where the marker is hidden
    band = chart["data"][chart["labels"].index("occluded")]
    assert any(v is not None for v in band) and any(v is None for v in band)


def test_estimator_switch_updates_the_plots_in_place(viewer, viewer_page):
    page, tab = viewer_page
    before = page.evaluate(CHART, "Fitting error")
    dd = page.locator(
        "xpath=//label[text()='Estimator']/ancestor::div[contains(@class, 'mantine-Flex-root')][1]"
        "//input"
    ).first
    dd.click()
    page.get_by_role("option", name="tactile_paper").click()
    assert wait_until(lambda: tab.estimator == "tactile_paper")
    page.wait_for_function(
        "() => [...document.querySelectorAll('.u-title')].some(e => e.textContent.includes("
        "'tactile_paper'))",
        timeout=15_000,
    )
    after = page.evaluate(CHART, "Fitting error")
    assert after["uuid"] == before["uuid"] and after["creates"] == before["creates"] == 1
    with viewer._lock:
        tab.set_estimator("tactile_rigid")


def test_two_tabs_hold_different_times(viewer, viewer_page, browser, artifacts):
    page_a, tab_a = viewer_page
    ctx = browser.new_context(viewport={"width": 1000, "height": 700})
    try:
        page_b = ctx.new_page()
        page_b.set_default_timeout(120_000)
        set_frozen(page_a, True)  # A idle while B loads (its state is kept)
        try:
            tab_b = new_tab(viewer, page_b)
        finally:
            set_frozen(page_a, False)
        seek(viewer, tab_a, page_a, 0.5)
        # tab B: its own time, set from its own page's timeline box
        with viewer._lock:
            tab_b.pause()
        box = page_b.locator(
            "xpath=//label[text()='Time [s]']/ancestor::div[contains(@class,"
            " 'mantine-Flex-root')][1]//input[contains(@class, 'NumberInput-input')]"
        )
        box.fill("1.5")
        box.press("Enter")
        assert wait_until(lambda: abs(tab_b.t - 1.5) < 0.05), tab_b.snapshot()
        page_b.wait_for_function(
            "() => Math.abs(parseFloat([...document.querySelectorAll('[data-t]')].pop()"
            ".dataset.t) - 1.5) < 0.05",
            timeout=15_000,
        )
        ta, tb = page_a.evaluate(STATUS)["t"], page_b.evaluate(STATUS)["t"]
        assert ta == pytest.approx(0.5, abs=0.03) and tb == pytest.approx(1.5, abs=0.03)
        assert tab_a.t == pytest.approx(0.5, abs=0.03)  # A did not follow B
        # closing B leaves A as it was
        page_b.close()
        assert wait_until(lambda: tab_b.client_id not in viewer.tabs)
        assert tab_a.t == pytest.approx(0.5, abs=0.03)
    finally:
        ctx.close()


@pytest.fixture
def exported(result, tmp_path):
    from workbench.viewer.export import export_html
    from workbench.viewer.playback import build_playback

    stats = export_html(build_playback(result), tmp_path / "replay.html", fps=20.0, frame_rate=5.0)
    print(f"export: {stats.bytes / 1e6:.2f} MB")
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}/replay.html"
    httpd.shutdown()
    httpd.server_close()


@pytest.mark.slow  # a page of its own: the longest browser test (~4 min on a loaded machine)
def test_exported_html_plays_with_its_plots_table_and_switch(exported, page, artifacts):
    page.goto(exported)
    page.wait_for_selector("canvas", timeout=120_000)
    shot = None
    deadline = time.time() + 30.0
    while time.time() < deadline:
        shot = png_to_rgb(page.screenshot(timeout=180_000))
        if orange_pixels(shot) > 300:
            break
        time.sleep(0.5)
    save_rgb(artifacts / "export.png", shot)
    assert orange_pixels(shot) > 300, "the exported replay did not draw the tactile object"
    # the panel: plots with a line per source, the status table, the estimator switch
    n_lines = page.evaluate(
        "() => document.querySelectorAll('svg[data-plot=angle] polyline').length"
    )
    assert n_lines >= 4
    sources = page.evaluate(
        "() => [...new Set([...document.querySelectorAll('svg[data-plot=angle] [data-source]')]"
        ".map(e => e.dataset.source))]"
    )
    assert {"ground_truth", "tactile_rigid", "vision", "fused"} <= set(sources)
    assert page.evaluate("() => document.querySelectorAll('svg .wb-occluded').length") > 0
    options = page.evaluate(
        "() => [...document.querySelectorAll('#wb-estimator option')].map(o => o.value)"
    )
    assert options == ["tactile_paper", "tactile_rigid"]
    # the status follows the player's time
    t1 = page.evaluate(PLAYER_TIME)
    assert t1 is not None, "no time readout in the player"
    first = page.evaluate("() => document.querySelector('#wb-status [data-t]').dataset.t")
    assert wait_until(lambda: page.evaluate(PLAYER_TIME) != t1, timeout=15.0)
    assert wait_until(
        lambda: (
            page.evaluate("() => document.querySelector('#wb-status [data-t]').dataset.t") != first
        ),
        timeout=15.0,
    )
    rows = page.evaluate(
        "() => [...document.querySelectorAll('#wb-status tr[data-source]')]"
        ".map(r => r.dataset.source)"
    )
    assert {"tactile_rigid", "vision", "fused"} <= set(rows)
    # the switch reloads with the other estimator's scene
    page.select_option("#wb-estimator", "tactile_paper")
    page.wait_for_function("() => window.__WB_ESTIMATOR === 'tactile_paper'", timeout=120_000)


# The embedded player's time readout: the first input whose value parses as a number.
PLAYER_TIME = """() => {
  for (const e of document.querySelectorAll('input')) {
    const v = parseFloat(e.value);
    if (!Number.isNaN(v)) return v;
  }
  return null;
}"""


def _video(path, n: int, fps: float) -> None:
    import cv2

    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (320, 240))
    for i in range(n):
        w.write(np.full((240, 320, 3), (7 * i) % 255, np.uint8))
    w.release()


@pytest.mark.slow  # a page of its own and a 4 s video played at its rate
def test_live_viewer_draws_before_its_first_message_and_paces_a_video(
    result, browser, tmp_path, artifacts
):
    from workbench.live import LiveSession, StreamSender
    from workbench.viewer.app import make_server, server_url
    from workbench.viewer.live_app import LiveViewer

    ep = result.episode
    fps, n = 10.0, 40  # a 4 s video
    video = tmp_path / "clip.avi"
    _video(video, n, fps)
    session = LiveSession(
        ep.surface, ep.T_palm_object_initial, camera=ep.camera, marker=ep.marker,
        contacts="udp://127.0.0.1:0", camera_device=str(video),
    )  # fmt: skip
    t_start = time.monotonic()
    samples: list[tuple[float, int]] = []
    sampling = threading.Event()

    def sample() -> None:  # the session's frame count against the wall clock
        while not sampling.is_set():
            samples.append((time.monotonic() - t_start, session.state()["frame_count"]))
            time.sleep(0.05)

    threading.Thread(target=sample, daemon=True).start()
    server = make_server(port=0)
    viewer = LiveViewer(server, session, urdf=ep.hand_urdf)
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        page = ctx.new_page()
        page.set_default_timeout(120_000)
        open_viewer(page, server_url(server))
        page.get_by_text("waiting for the first message").first.wait_for(timeout=15_000)
        assert session.state()["messages"] == 0
        node = page.evaluate(SCENE_NODE, "/objects/tactile_rigid")
        assert node is not None and node["visible"]
        np.testing.assert_allclose(node["position"], ep.T_palm_object_initial[:3, 3], atol=1e-6)
        time.sleep(0.5)
        shot = png_to_rgb(page.screenshot(timeout=180_000))
        save_rgb(artifacts / "live_before_first_message.png", shot)
        assert orange_pixels(scene_only(shot)) > 300, (
            "the initial pose is not drawn before any message"
        )
        page.wait_for_function(
            "() => document.querySelector('[data-frame-age]') !== null", timeout=10_000
        )
        with StreamSender(session.contacts_address) as tx:
            for k in range(10):
                tx.send(ep.tactile[k])
                time.sleep(0.01)
        page.wait_for_function(
            "() => [...document.querySelectorAll('[data-messages]')]"
            ".some(e => +e.dataset.messages >= 10)",
            timeout=15_000,
        )
        assert f"t = {ep.tactile[9].t:.2f} s" in page.evaluate(
            "() => [...document.querySelectorAll('[data-messages]')].pop().textContent"
        )
        # after the video ends the vision state says so (no stale "vision ok")
        assert wait_until(lambda: session.state()["frame_ended"], timeout=20.0)
        page.get_by_text("camera stream ended").first.wait_for(timeout=20_000)
        # the video played at its frame rate, not as fast as it decodes: the frame count
        # followed fps x elapsed time until the last frame
        sampling.set()
        playing = [(t, c) for t, c in samples if 0 < c < n]
        assert len(playing) > 10, samples[:5]
        t_all = min(t for t, c in samples if c == n)
        assert t_all >= 0.85 * (n - 1) / fps, f"all {n} frames after {t_all:.2f} s"
        err = [c - fps * t for t, c in playing]
        assert max(abs(e) for e in err) <= 3 + 0.15 * n, err
    finally:
        sampling.set()
        ctx.close()
        viewer.close()
        session.close()
        server.stop()


def test_a_run_still_computing_is_drawn_and_grows(result, browser, artifacts):
    """The scene is drawn before the run finishes: a stream held at 30 % of the run."""
    from workbench.viewer.serve import serve_stream
    from workbench.viewer.stream import RunStream, skeleton_playback

    ep = result.episode
    gate = threading.Event()
    sources = tuple(result.tracks)

    def run(episode, *, on_update):
        vt = result.tracks["vision"]
        events = sorted(
            [(float(t), 1, k) for k, t in enumerate(ep.gt_t)]
            + [(float(t), 0, i) for i, t in enumerate(vt.t)]
        )
        for n, (t, kind, i) in enumerate(events):
            if n == int(0.3 * len(events)):
                gate.wait(600)
            if kind == 0:
                on_update(
                    "vision", i, t, {"T_palm_object": vt.Ts_palm_object[i], "status": vt.status[i]}
                )
                continue
            for name in ("tactile_paper", "tactile_rigid", "fused"):
                tr = result.tracks[name]
                on_update(
                    name, i, t, {"T_palm_object": tr.Ts_palm_object[i], "status": tr.status[i]}
                )
        return result

    stream = RunStream(lambda: ep, run).start()
    skel = skeleton_playback(ep, sources)
    server, viewer = serve_stream(
        skel, stream, sources=sources, port=0, quiet=True, block=False, poll_s=0.2
    )
    from workbench.viewer.app import server_url

    viewer.url = server_url(server)
    ctx = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        assert wait_until(lambda: 0.2 < stream.progress < 0.4, timeout=15.0)
        page = ctx.new_page()
        page.set_default_timeout(120_000)
        tab = new_tab(viewer, page)
        page.get_by_text("computing").first.wait_for(timeout=15_000)
        assert not stream.done
        # a moment of what exists where vision is lost, so that no translucent object
        # covers the tactile one's colour (see the play test)
        assert tab.t1 > 0.4
        seek(viewer, tab, page, 0.4)
        shot = screenshot_until(page, lambda rgb: orange_pixels(scene_only(rgb)) > 300)
        save_rgb(artifacts / "viewer_computing.png", shot)
        assert orange_pixels(scene_only(shot)) > 300, "nothing drawn while the run computes"
        assert not stream.done  # (the run waits for the gate: drawn before it finished)
        assert tab.t1 < 0.5 * DURATION  # playback only over what exists
        gate.set()
        assert wait_until(lambda: stream.done, timeout=30.0)
        assert wait_until(lambda: viewer.playback.complete, timeout=10.0)
        page.wait_for_function(
            "() => ![...document.querySelectorAll('[data-step]')].pop()"
            ".textContent.includes('computing')",
            timeout=15_000,
        )
        assert tab.t1 == pytest.approx(float(ep.gt_t[-1]))
    finally:
        gate.set()
        ctx.close()
        viewer.close()
        server.stop()
