"""The real demo in the browser: screenshots at rest, mid-turn and under occlusion (slow).

Runs the embedded demo scene (from the run cache when an identical run is there: see
docs/viewer.md), opens it in headless Chromium, and keeps three screenshots in
``web/artifacts/``: ``demo_rest.png``, ``demo_mid_turn.png``, ``demo_occluded.png``. With
``WORKBENCH_UPDATE_DOCS_IMG=1`` they are also copied to ``docs/img/`` (the README's picture).
Checks read the page: at rest vision is ok, under occlusion the status names vision's state
and the marker's visible fraction is below the occlusion threshold, and the object drawn turns
between the shots by the ground truth's angle.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from test_browser import (
    SCENE_NODE,
    STATUS,
    new_tab,
    orange_pixels,
    png_to_rgb,
    save_rgb,
    scene_only,
)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(2400)]


def test_demo_screenshots_at_rest_mid_turn_and_occluded(browser, artifacts):
    from workbench.pipeline import OCCLUDED_BELOW
    from workbench.viewer.app import ReplayViewer, make_server, server_url
    from workbench.viewer.runs import DEFAULT_ESTIMATORS, default_scene_path
    from workbench.viewer.stream import prepare

    first, stream, _, _ = prepare(default_scene_path(), estimators=DEFAULT_ESTIMATORS)
    if stream is not None:
        stream.join(1800)
        assert stream.state == "done", stream.error
        first = stream.playback()
    pb = first
    gt = pb.tracks["ground_truth"].angle_deg
    vis = pb.visible_fraction
    k_rest = int(np.argmax(pb.t >= 0.5))
    k_mid = int(np.argmax(np.abs(gt) >= 15.0))  # half way into the +30 deg turn
    occluded = np.flatnonzero((vis < OCCLUDED_BELOW) & (np.abs(gt) > 25.0))
    assert len(occluded), "the demo has no occluded moment"
    k_occ = int(occluded[len(occluded) // 2])

    server = make_server(port=0)
    viewer = ReplayViewer(server, pb)
    viewer.url = server_url(server)
    ctx = browser.new_context(viewport={"width": 1400, "height": 860})
    try:
        page = ctx.new_page()
        page.set_default_timeout(120_000)
        tab = new_tab(viewer, page)
        shots, quats = {}, {}
        for name, k in (("rest", k_rest), ("mid_turn", k_mid), ("occluded", k_occ)):
            with viewer._lock:
                tab.pause()
                tab.seek(float(pb.t[k]))
            page.wait_for_function(
                "k => [...document.querySelectorAll('[data-step]')].some(e => +e.dataset.step"
                " === k)",
                arg=k,
            )
            time.sleep(2.0)  # the camera frame and SwiftShader
            quats[name] = np.array(page.evaluate(SCENE_NODE, "/objects/tactile_rigid")["wxyz"])
            shots[name] = png_to_rgb(page.screenshot(timeout=180_000))
            save_rgb(artifacts / f"demo_{name}.png", shots[name])
            st = page.evaluate(STATUS)
            if name == "rest":
                assert st["rows"]["vision"] == "ok"
            if name == "occluded":
                assert st["rows"]["vision"] in ("lost", "ambiguous"), st["rows"]
        for shot in shots.values():
            assert orange_pixels(scene_only(shot)) > 100  # the demo object is small
        d = abs(float(np.dot(quats["rest"], quats["occluded"])))
        turned = np.degrees(2 * np.arccos(min(1.0, d)))
        assert turned == pytest.approx(abs(gt[k_occ] - gt[k_rest]), abs=5.0)
        if os.environ.get("WORKBENCH_UPDATE_DOCS_IMG"):
            img = Path(__file__).parents[2] / "docs" / "img"
            img.mkdir(parents=True, exist_ok=True)
            for name in shots:
                shutil.copy(artifacts / f"demo_{name}.png", img / f"viewer_{name}.png")
    finally:
        ctx.close()
        viewer.close()
        server.stop()
