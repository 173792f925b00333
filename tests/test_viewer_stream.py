"""Results streaming into the viewer, and the cache of a finished run.

A short copy of the embedded demo scene (one +30 deg turn, touch only, so it runs in seconds)
is computed through :class:`workbench.viewer.stream.RunStream`; what the stream collects from
the pipeline's ``on_update`` hook is compared with what :func:`workbench.pipeline.run_episode`
returns for the same episode (an independent path: the pipeline's own arrays).
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest


def _short_scene(tmp_path: Path, pause: float = 0.2) -> Path:
    from workbench.viewer.runs import default_scene_path

    src = default_scene_path()
    text = src.read_text()
    text = re.sub(r"angles_deg = \[[^\]]*\]", "angles_deg = [30.0]", text)
    text = re.sub(r"move_time = [0-9.]+", "move_time = 0.6", text)
    text = re.sub(r"(?m)^pause = [0-9.]+", f"pause = {pause}", text)
    text = re.sub(r"start_pause = [0-9.]+", "start_pause = 0.1", text)
    text = text.replace('urdf = "../hands/', f'urdf = "{src.parent.parent}/hands/')
    out = tmp_path / "short.toml"
    out.write_text(text)
    return out


def test_pipeline_on_update_is_called_for_every_update(tmp_path):
    from workbench.pipeline import run_episode
    from workbench.viewer.runs import load_episode

    ep = load_episode(_short_scene(tmp_path))
    calls: list[tuple[str, int, float]] = []
    r = run_episode(
        ep,
        estimators=("rigid",),
        vision=False,
        on_update=lambda s, i, t, u: calls.append((s, i, t)),
    )
    tr = r.tracks["tactile_rigid"]
    got = [(i, t) for s, i, t in calls if s == "tactile_rigid"]
    assert [i for i, _ in got] == list(range(len(tr.t)))
    np.testing.assert_array_equal([t for _, t in got], tr.t)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv("WORKBENCH_CACHE_DIR", str(d))
    return d


@pytest.mark.parametrize("process", [False, True], ids=["thread", "process"])
def test_stream_grows_to_the_pipeline_result_and_the_second_start_is_cached(
    tmp_path, cache, monkeypatch, process
):
    from workbench.pipeline import run_episode
    from workbench.viewer.runs import load_episode
    from workbench.viewer.stream import prepare

    scene = _short_scene(tmp_path, pause=1.5)  # >= 3 batches of 200 updates from the child
    first, stream, sources, how = prepare(
        scene, estimators=("paper", "rigid"), vision=False, process=process
    )
    assert how == "computing" and stream is not None
    # The skeleton: the object at its initial pose, every source listed, nothing computed.
    assert first.progress == 0.0 and set(first.estimators) == {"tactile_paper", "tactile_rigid"}
    m0 = first.moment(0)
    assert m0.poses["tactile_rigid"] is None and m0.poses["ground_truth"] is not None
    partials = []
    deadline = time.time() + 120
    seen = -1
    while not stream.done and time.time() < deadline:
        if stream.version != seen:
            seen = stream.version
            pb = stream.playback(sources)
            if pb is not None and 0 < pb.progress < 1:
                partials.append(pb)
        time.sleep(0.05)
    assert stream.state == "done", stream.error
    final = stream.playback(sources)
    assert final.complete and final.available_until == final.t[-1]
    assert partials, "no partial playback was seen while the run computed"
    # An independent run of the same episode: the streamed tracks are the pipeline's.
    ref = run_episode(load_episode(scene), estimators=("paper", "rigid"), vision=False)
    for name in ("tactile_paper", "tactile_rigid"):
        a, b = ref.tracks[name], stream.result.tracks[name]
        np.testing.assert_allclose(a.Ts_palm_object, b.Ts_palm_object, atol=1e-12, equal_nan=True)
        # a partial shows exactly the samples computed so far, and nothing after them
        # (a partial seen in the run's last instant may already hold every step: take one
        # from before it; a short run may stream only a few)
        early = [q for q in partials if q.available_until < final.t[-1]]
        assert early, "no partial playback before the last step was seen"
        p = early[len(early) // 2]
        view = p.tracks[name]
        k = p.last_step
        assert p.available_until < final.t[-1]
        np.testing.assert_allclose(
            view.Ts_palm_object[: k + 1][view.ok[: k + 1]],
            final.tracks[name].Ts_palm_object[: k + 1][view.ok[: k + 1]],
            atol=1e-12,
        )
        assert not view.ok[k + 1 :].any()
        # the fitting error (Eq 13) streamed with each update is the pipeline's
        fit = p.tracks[name].fitting_error_mm
        ok = view.ok[: k + 1] & np.isfinite(final.tracks[name].fitting_error_mm[: k + 1])
        assert ok.any()
        np.testing.assert_allclose(
            fit[: k + 1][ok], final.tracks[name].fitting_error_mm[: k + 1][ok], rtol=1e-9
        )
    # The second start: from the cache, complete, the same numbers.
    assert any(cache.glob("*.pkl"))
    t0 = time.perf_counter()
    again, stream2, _, how2 = prepare(scene, estimators=("paper", "rigid"), vision=False)
    print(f"second start from the cache: {time.perf_counter() - t0:.2f} s")
    assert how2 == "cache" and stream2 is None and again.complete
    np.testing.assert_allclose(
        again.tracks["tactile_rigid"].Ts_palm_object,
        final.tracks["tactile_rigid"].Ts_palm_object,
        equal_nan=True,
    )
    # --no-cache recomputes (the stream is not started here: only the choice is checked)
    from workbench.viewer import stream as stream_module

    monkeypatch.setattr(stream_module.RunStream, "start", lambda self: self)
    _, stream3, _, how3 = prepare(
        scene, estimators=("paper", "rigid"), vision=False, use_cache=False
    )
    assert how3 == "computing" and stream3 is not None and stream3.state == "starting"


def test_cache_key_follows_the_scene_and_the_options(tmp_path):
    from workbench.viewer.stream import cache_key

    scene = _short_scene(tmp_path)
    a = cache_key(scene, {"estimators": ("rigid",)})
    assert a == cache_key(scene, {"estimators": ("rigid",)})
    assert a != cache_key(scene, {"estimators": ("paper",)})
    scene.write_text(scene.read_text().replace("pause = 0.2", "pause = 0.3"))
    assert a != cache_key(scene, {"estimators": ("rigid",)})


def test_serve_target_draws_the_scene_file_first_then_the_childs_run(tmp_path, cache):
    """``demo``/``view`` on a scene file: the URL's server draws the skeleton the child made
    from the scene file (nothing simulated: the object at its initial pose, every source
    empty) before the run is done, and then the child's run, equal to the pipeline's."""
    from workbench.pipeline import run_episode
    from workbench.scene import load_scene
    from workbench.viewer.bench import _DrainingClient
    from workbench.viewer.runs import load_episode
    from workbench.viewer.serve import serve_target

    scene = _short_scene(tmp_path, pause=4.0)  # a run that outlasts the client's connect
    server, viewer = serve_target(
        scene, estimators=("rigid",), vision=False, fused=False, port=0, quiet=True,
        block=False, autoplay=False,
    )  # fmt: skip
    client = None
    try:
        first = viewer.playback
        assert first.progress == 0.0 and not first.complete
        m0 = first.moment(0)
        assert m0.poses["tactile_rigid"] is None
        np.testing.assert_allclose(m0.poses["ground_truth"], load_scene(scene).T_palm_object)
        client = _DrainingClient(f"ws://127.0.0.1:{server.get_port()}")
        assert client.wait_for(b"data-progress=", timeout=60.0), "no skeleton drawn"
        assert wait_for_complete(viewer, 180.0), "the child's run never completed"
        ref = run_episode(load_episode(scene), estimators=("rigid",), vision=False)
        got = viewer.playback.tracks["tactile_rigid"]
        exp = ref.tracks["tactile_rigid"]
        np.testing.assert_allclose(
            got.Ts_palm_object[got.ok], exp.Ts_palm_object[exp.ok], atol=1e-12
        )
        assert any(cache.glob("*.pkl"))  # the child cached it
    finally:
        if client is not None:
            client.close()
        viewer.close()
        server.stop()


def wait_for_complete(viewer, timeout: float) -> bool:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if viewer.playback.complete:
            return True
        time.sleep(0.1)
    return False


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


@pytest.mark.slow  # a demo viewer started and killed in a subprocess (~25 s loaded)
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_the_run_process_ends_when_the_viewer_is_killed(tmp_path, cache):
    """A viewer killed outright (no Ctrl-C, no cleanup) leaves no run computing behind: the
    demo's child is killed while it simulates the 19 s scene (it sends nothing then, so only
    its watchdog can notice), and must be gone within 3 s."""
    import os
    import signal
    import subprocess
    import sys

    from workbench.viewer.runs import default_scene_path

    scene = default_scene_path()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "workbench.cli", "view", str(scene), "--port", "0",
         "--no-cache", "--no-vision", "--paused"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if "http://127.0.0.1:" in line:
                break
        deadline = time.time() + 60
        kids: list[int] = []
        while time.time() < deadline and not kids:
            kids = _children(proc.pid)
            time.sleep(0.1)
        assert kids, "no run process was started"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    time.sleep(3.0)
    alive = [
        k
        for k in kids
        if Path(f"/proc/{k}/stat").exists()
        and Path(f"/proc/{k}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    ]
    assert not alive, f"run process(es) {alive} still running after the viewer was killed"
