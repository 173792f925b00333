"""The viewer without a browser: playback layout, scene contents, controls, export, live input.

Scenes come from :func:`workbench.viewer.synthetic.synthetic_result` (a cylinder turning
+-25 deg, vision lost beyond 15 deg); expectations are computed from that construction
(the ground truth, the lost mask, the joint angles), not from the viewer's own output.
Servers bind 127.0.0.1 on a free port and are stopped by the fixtures.
"""

from __future__ import annotations

import base64
import json
import re
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from workbench.geometry import R_to_quat_wxyz
from workbench.viewer.playback import build_playback, hold_index
from workbench.viewer.synthetic import synthetic_result

DURATION = 2.0


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    return synthetic_result(duration=DURATION, urdf_dir=tmp_path_factory.mktemp("urdf"))


@pytest.fixture(scope="module")
def playback(result):
    return build_playback(result)


@pytest.fixture
def replay(playback):
    from workbench.viewer.app import ReplayViewer, make_server

    server = make_server(port=0)
    v = ReplayViewer(server, playback, start_thread=False, per_tab=False)
    yield v
    v.close()
    server.stop()


@pytest.fixture
def viewer(replay):
    """The one view of a viewer built without per-tab views (what a tab holds)."""
    return replay.tab()


def _lost_truth(t: np.ndarray) -> np.ndarray:
    """The synthetic scene's construction: vision lost while |turn| > 15 deg."""
    turn = 25.0 * np.sin(2 * np.pi * t / DURATION)
    return np.abs(turn) > 15.0


# ----------------------------------------------------------------------------- playback


def test_hold_index_is_latest_sample_at_or_before(rng):
    ts = np.sort(rng.uniform(0, 10, 50))
    q = rng.uniform(-1, 11, 200)
    got = hold_index(ts, q)
    expected = np.array([np.max(np.flatnonzero(ts <= x)) if np.any(ts <= x) else -1 for x in q])
    np.testing.assert_array_equal(got, expected)


def test_playback_errors_match_scipy_reference(result, playback):
    gt = result.tracks["ground_truth"]
    for name in ("tactile_paper", "tactile_rigid"):
        tr = result.tracks[name]
        view = playback.tracks[name]
        # Same time base (the tactile samples): error k compares sample k with truth k.
        R_err = Rotation.from_matrix(gt.Ts_palm_object[:, :3, :3]).inv() * Rotation.from_matrix(
            tr.Ts_palm_object[:, :3, :3]
        )
        np.testing.assert_allclose(view.rot_err_deg, np.degrees(R_err.magnitude()), atol=1e-7)
        d = np.linalg.norm(tr.Ts_palm_object[:, :3, 3] - gt.Ts_palm_object[:, :3, 3], axis=1)
        np.testing.assert_allclose(view.trans_err_mm, 1e3 * d, atol=1e-9)


def test_vision_is_lost_exactly_where_the_scene_hides_it(result, playback):
    vision = result.tracks["vision"]
    k = hold_index(vision.t, playback.t)
    expected_lost = _lost_truth(vision.t[k])
    got_lost = np.array(
        [playback.moment(i).poses["vision"] is None for i in range(playback.n_steps)]
    )
    np.testing.assert_array_equal(got_lost, expected_lost)
    assert expected_lost.any() and not expected_lost.all()


def test_projected_contacts_are_the_palm_contacts_for_exact_estimates(result, playback):
    # The synthetic contacts_object are the palm contacts mapped by the estimate's inverse:
    # placed with that estimate they must land back on the palm contacts.
    m = playback.moment(17, estimator="tactile_rigid")
    np.testing.assert_allclose(m.ps_projected_palm, m.ps_palm, atol=1e-12)
    np.testing.assert_allclose(m.ps_palm, result.episode.tactile[17].ps_palm)


def test_moment_rejects_out_of_range_step(playback):
    with pytest.raises(IndexError, match=r"step must be in \[0, 100\)"):
        playback.moment(playback.n_steps)


# ----------------------------------------------------------------------------- viewer


def test_tick_advances_with_speed_and_loops(viewer):
    viewer.play()
    viewer.tick(0.5)
    assert viewer.snapshot()["t"] == pytest.approx(0.5)
    viewer.set_speed(2.0)
    viewer.tick(0.25)
    assert viewer.t == pytest.approx(1.0)
    assert viewer.shown_step == viewer.playback.step_at(1.0)
    span = viewer.t1 - viewer.t0
    viewer.tick(0.5 * (span - 1.0) + 0.1)  # 0.2 s of run time past the end
    assert viewer.playing
    assert viewer.t == pytest.approx(viewer.t0 + 0.2, abs=1e-9)


def test_without_loop_playback_stops_at_the_end(viewer):
    viewer.loop = False
    viewer.play()
    viewer.tick(10.0)
    assert not viewer.playing
    assert viewer.t == viewer.t1
    assert viewer.shown_step == viewer.playback.n_steps - 1


def test_step_and_seek(viewer):
    viewer.play()
    viewer.seek(1.0)
    k = viewer.shown_step
    viewer.step(+1)
    assert not viewer.playing and viewer.shown_step == k + 1
    viewer.step(-3)
    assert viewer.shown_step == k - 2
    viewer.seek(-5.0)
    assert viewer.t == viewer.t0 and viewer.shown_step == 0
    viewer.seek(1e6)
    assert viewer.t == viewer.t1


def test_scene_places_each_object_at_its_source(viewer, result):
    assert viewer.estimator == "tactile_rigid"  # the workbench's default estimator
    pb = viewer.viewer.playback
    for k in (0, 23, 61):
        viewer.render_step(k)
        t = pb.t[k]
        for source in ("ground_truth", viewer.estimator, "fused"):
            tr = result.tracks[source]
            T = tr.Ts_palm_object[hold_index(tr.t, np.array([t]))[0]]
            node = viewer.layers.objects[source]
            np.testing.assert_allclose(node.position, T[:3, 3], atol=1e-12)
            q = R_to_quat_wxyz(T[:3, :3])
            assert abs(abs(np.dot(node.wxyz, q)) - 1.0) < 1e-9
        vt = result.tracks["vision"].t
        lost = bool(_lost_truth(vt[hold_index(vt, np.array([t]))])[0])
        assert viewer.layers.objects["vision"].visible == (not lost)
        # a gap is drawn as a gap: the greyed outline at the last pose, its state named
        assert viewer.layers.gaps["vision"].visible == lost
        assert viewer.layers.gap_labels["vision"].visible == lost
        if lost:
            assert viewer.layers.gap_labels["vision"].text == "vision: lost"
            vi = hold_index(vt, np.array([t]))[0]
            last_ok = max(i for i in range(vi + 1) if result.tracks["vision"].status[i] == "ok")
            T_last = result.tracks["vision"].Ts_palm_object[last_ok]
            np.testing.assert_allclose(
                viewer.layers.gaps["vision"].position, T_last[:3, 3], atol=1e-12
            )
        # badge and visible fraction are those of the frame on screen (before any frame is
        # shown, vision's state at this step)
        if viewer._shown_frame >= 0:
            frame_lost = not pb.frame_detection(viewer._shown_frame).ok
        else:
            frame_lost = lost
        assert ("vision lost" in viewer.status.content) == frame_lost


def test_estimator_choice_moves_the_tactile_object(viewer, result):
    viewer.set_estimator("tactile_paper")
    viewer.render_step(40)
    T = result.tracks["tactile_paper"].Ts_palm_object[40]
    node = viewer.layers.objects["tactile_paper"]
    np.testing.assert_allclose(node.position, T[:3, 3], atol=1e-12)
    assert node.visible and not viewer.layers.objects["tactile_rigid"].visible
    with pytest.raises(ValueError, match="estimator must be one of"):
        viewer.set_estimator("tactile_magic")


def test_layer_toggles_hide_and_show(viewer):
    viewer.render_step(5)
    node = viewer.layers.objects["tactile_rigid"]
    viewer.set_layer("tactile_rigid", False)
    assert not node.visible
    viewer.render_step(6)
    assert not node.visible  # stays hidden while playing
    viewer.set_layer("tactile_rigid", True)
    assert node.visible
    with pytest.raises(ValueError, match="unknown layer"):
        viewer.set_layer("sparkles", True)


def test_hand_joints_follow_the_trajectory(viewer, result):
    urdf = viewer.layers.urdf
    frames = {j.name: f for j, f in zip(urdf._joint_map_values, urdf._joint_frames, strict=False)}
    names = result.episode.joints.names
    for k in (3, 50):
        viewer.render_step(k)
        q = result.episode.joints.q[k, names.index("ff_j1")]
        # ff_j1: origin without rotation, axis x: the joint frame is a pure rotation about x.
        expected = R_to_quat_wxyz(Rotation.from_rotvec([q, 0, 0]).as_matrix())
        assert abs(abs(np.dot(frames["ff_j1"].wxyz, expected)) - 1.0) < 1e-9


def test_contacts_forces_and_normals_drawn(viewer, result):
    viewer.render_step(10)
    s = result.episode.tactile[10]
    np.testing.assert_allclose(viewer.layers.palm_points.points, s.ps_palm, atol=1e-6)
    arrows = viewer.layers.forces.points
    np.testing.assert_allclose(arrows[:, 0], s.ps_palm, atol=1e-6)
    np.testing.assert_allclose(arrows[:, 1] - arrows[:, 0], 0.01 * s.forces_palm, atol=1e-6)


def test_plot_playhead_is_a_vertical_line_at_the_time(viewer):
    viewer.seek(1.234)
    for plot in viewer.plots.values():
        cols = plot.handle.data
        head = cols[-1]
        finite = np.flatnonzero(np.isfinite(head))
        assert len(finite) == 2 and finite[1] == finite[0] + 1
        shown_t = viewer.viewer.playback.t[viewer.shown_step]  # the step on screen, at or before t
        assert shown_t <= viewer.t < shown_t + 0.021
        assert cols[0][finite[0]] == cols[0][finite[1]] == shown_t
        assert np.all(np.diff(cols[0]) >= 0)  # x stays sorted for uPlot
        lo, hi = head[finite]
        assert lo < hi


def test_status_shows_numbers_of_every_source(viewer, result):
    viewer.render_step(30)
    html = viewer.status.content
    for name in ("tactile_paper", "tactile_rigid", "fused", "vision"):
        assert name in html
    err = viewer.viewer.playback.tracks["tactile_paper"].rot_err_deg[30]
    assert f"{err:.1f}" in html


def test_each_tab_has_its_own_time_and_estimator(playback):
    from workbench.viewer.app import ReplayViewer, make_server
    from workbench.viewer.bench import _DrainingClient

    server = make_server(port=0)
    v = ReplayViewer(server, playback, autoplay=True, start_thread=False)
    url = f"ws://127.0.0.1:{server.get_port()}"
    a = b = None
    try:
        a = _DrainingClient(url)  # two websocket clients, as two browser tabs
        ta = v.wait_tab()
        b = _DrainingClient(url)
        assert _wait(lambda: len(v.tabs) == 2)
        tb = next(t for t in v.tabs.values() if t is not ta)
        assert ta.playing and tb.playing  # autoplay in every new tab
        v.pause(ta.client_id)
        v.tick(0.5)
        assert ta.t == ta.t0 and tb.t == pytest.approx(0.5)
        v.set_estimator("tactile_paper", tb.client_id)
        assert ta.estimator == "tactile_rigid" and tb.estimator == "tactile_paper"
        a.close()
        a = None
        assert _wait(lambda: list(v.tabs) == [tb.client_id])
    finally:
        for c in (a, b):
            if c is not None:
                c.close()
        v.close()
        server.stop()


# ----------------------------------------------------------------------------- frames


def test_frame_cache_shrinks_and_prefetches(result):
    from workbench.viewer.frames import FrameCache

    cache = FrameCache(result.episode.frames, max_width=160)
    try:
        f = cache.get(3)
        assert f is not None and f.image.shape == (120, 160, 3)
        deadline = time.time() + 5
        while cache.peek(5) is None and time.time() < deadline:  # prefetched after 3
            time.sleep(0.01)
        assert cache.peek(5) is not None
    finally:
        cache.close()


def test_recording_frames_keep_a_copy(result):
    from workbench.viewer.frames import RecordingFrames, shrink

    src = result.episode.frames
    rec = RecordingFrames(src, max_width=160)
    full = rec.get(2)
    assert full.shape == (240, 320, 3) and rec.kept == 1
    again = rec.get(2)
    assert again.shape == (120, 160, 3)
    diff = np.abs(again.astype(int) - shrink(src.get(2), 160).astype(int))
    assert diff.mean() < 3.0  # JPEG-kept copy of the same frame


def test_draw_detection_outlines_the_corners():
    from workbench.viewer.frames import CORNER_COLOUR, LOST_COLOUR, draw_detection

    img = np.full((100, 120, 3), 128, np.uint8)
    corners = np.array([[30.0, 30], [80, 30], [80, 70], [30, 70]])

    def near(px, colour):  # anti-aliased lines: the centre pixel is close to the colour
        return np.abs(px.astype(int) - np.array(colour)).max() < 60

    out = draw_detection(img, corners)
    assert near(out[50, 30], CORNER_COLOUR) and near(out[30, 55], CORNER_COLOUR)
    assert tuple(out[50, 55]) == (128, 128, 128)  # inside untouched
    out = draw_detection(img, corners, rejected=True, lost=True, reason="edges")
    assert near(out[50, 80], LOST_COLOUR) and not near(out[50, 80], CORNER_COLOUR)
    assert np.array_equal(img, np.full((100, 120, 3), 128, np.uint8))  # input not modified


# ----------------------------------------------------------------------------- export


def _read_embedded(path: Path, estimator: str = "tactile_rigid") -> dict:
    import msgspec
    import zstandard

    text = path.read_text()
    recs = json.loads(re.search(r"window.__WB_RECS=(\{.*?\});", text).group(1))
    raw = base64.b64decode(recs[estimator])
    inner = zstandard.ZstdDecompressor().decompress(raw[8:], max_output_size=1 << 30)
    n = int.from_bytes(inner[:8], "little")
    return msgspec.msgpack.decode(inner[8 : 8 + n])


def test_export_records_the_run(playback, result, tmp_path):
    from workbench.viewer.export import export_html

    out = tmp_path / "replay.html"
    stats = export_html(playback, out, fps=20.0, frame_rate=5.0)
    rec = _read_embedded(out)
    assert rec["durationSeconds"] == pytest.approx(stats.duration_s + 1 / 20.0)
    assert stats.frames == pytest.approx(5.0 * DURATION, abs=2)
    assert set(stats.estimators) == {"tactile_paper", "tactile_rigid"}
    moves = [
        (t, m["position"])
        for t, m in rec["messages"]
        if m.get("type") == "SetPositionMessage" and m.get("name") == "/objects/tactile_rigid"
    ]
    assert len(moves) > 20
    tr = result.tracks["tactile_rigid"]  # the default estimator is the one exported
    for t_rec, pos in moves[5::7]:
        # Recorded at time t_rec, the object sits where the estimate was at run time t_rec.
        T = tr.Ts_palm_object[hold_index(tr.t, np.array([t_rec]))[0]]
        np.testing.assert_allclose(pos, T[:3, 3], atol=1e-9)
    hud = [m for _, m in rec["messages"] if m.get("name") == "/hud" and "updates" in m]
    assert any("VISION LOST" in m["updates"]["text"] for m in hud)
    # The panel beside the scene: plots' data, the status table's numbers, the switch.
    text = out.read_text()
    data = json.loads(re.search(r"var D=(\{.*?\});var est=", text).group(1))
    view = playback.tracks["tactile_rigid"]
    k = len(data["t"]) // 3
    step = playback.step_at(data["t"][k])
    assert data["sources"]["tactile_rigid"]["angle"][k] == pytest.approx(
        view.angle_deg[step], abs=1e-3
    )
    assert data["estimators"] == ["tactile_paper", "tactile_rigid"]
    assert any(data["occluded"]) and not all(data["occluded"])
    assert len(data["frames"]["src"]) == stats.frames


def test_export_rejects_bad_arguments(playback, tmp_path):
    from workbench.viewer.export import export_html

    with pytest.raises(ValueError, match="must be an .html file"):
        export_html(playback, tmp_path / "x.txt")
    with pytest.raises(ValueError, match="fps must be > 0"):
        export_html(playback, tmp_path / "x.html", fps=0)


# ----------------------------------------------------------------------------- CLI


def test_cli_export_of_a_session(tmp_path, result):
    from workbench.cli import main
    from workbench.session import write_session

    session = write_session(result.episode, tmp_path / "session")
    out = tmp_path / "out" / "replay.html"
    assert main(["export", str(session), "--html", str(out), "--quiet", "--fps", "10"]) == 0
    rec = _read_embedded(out)
    names = {m.get("name") for _, m in rec["messages"]}
    assert {"/objects/tactile_rigid", "/objects/ground_truth", "/camera", "/hand"} <= names


def test_cli_errors_are_one_line(tmp_path, capsys):
    from workbench.cli import main

    assert main(["view", str(tmp_path / "nope.toml")]) == 2
    err = capsys.readouterr().err
    assert "nope.toml" in err and err.count("\n") == 1
    assert main(["view", str(tmp_path), "--camera", "0"]) == 2
    assert "--live" in capsys.readouterr().err
    assert main(["export", str(tmp_path), "--html", str(tmp_path / "a.png")]) == 2
    assert ".html" in capsys.readouterr().err


# ----------------------------------------------------------------------------- live


def test_parse_message_round_trip(result):
    from workbench.live import format_contacts, parse_message

    s = result.episode.tactile[7]
    back = parse_message(format_contacts(s))
    assert back.fingers == s.fingers and back.t == s.t
    np.testing.assert_array_equal(back.ps_palm, s.ps_palm)
    np.testing.assert_array_equal(back.forces_palm, s.forces_palm)
    np.testing.assert_array_equal(back.normals_palm, s.normals_palm)


@pytest.mark.parametrize(
    ("line", "match"),
    [
        ("not json", "not JSON"),
        ("[1, 2]", "JSON object"),
        ('{"type": "contacts", "contacts": []}', "finite number 't'"),
        ('{"type": "wrench", "t": 1}', "'contacts' or 'joints'"),
        ('{"type": "contacts", "t": 1, "contacts": [{"finger": "ff", "p": [0, 0]}]}',
         r"contacts\[0\].p at t=1 must be a list of 3"),
        ('{"type": "contacts", "t": 1, "contacts": [{"finger": "ff", "p": [0, 0, 0], "x": 1}]}',
         "unknown keys"),
        ('{"type": "contacts", "t": 1, "contacts": [{"finger": "ff", "p": [0, 0, 0],'
         ' "n": [1, 0, 0]}, {"finger": "mf", "p": [1, 0, 0]}]}', "every contact or none"),
        ('{"type": "contacts", "t": 1, "contacts": [{"finger": "ff", "p": [0, 0, 0]},'
         ' {"finger": "ff", "p": [1, 0, 0]}]}', "unique"),
        ('{"type": "joints", "t": 1, "q": {"a": "x"}}', "name: angle"),
        ('{"type": "contacts", "t": 1, "contacts": [{"finger": "ff", "p": [NaN, 0, 0]}]}',
         "3 finite numbers"),
    ],
)  # fmt: skip
def test_parse_message_rejects_bad_lines(line, match):
    from workbench.live import StreamError, parse_message

    with pytest.raises(StreamError, match=match):
        parse_message(line)


def _wait(pred, timeout=5.0):
    deadline = time.time() + timeout
    while not pred() and time.time() < deadline:
        time.sleep(0.01)
    return pred()


@pytest.mark.parametrize("scheme", ["udp", "tcp"])
def test_live_session_tracks_streamed_contacts(result, scheme):
    from workbench.live import LiveSession, StreamSender, format_joints

    ep = result.episode
    session = LiveSession(
        ep.surface, ep.T_palm_object_initial, estimators=("rigid",),
        contacts=f"{scheme}://127.0.0.1:0",
    )  # fmt: skip
    n = 60
    try:
        with StreamSender(session.contacts_address) as tx:
            for k in range(n):
                tx.send(ep.tactile[k])
                if scheme == "udp":
                    time.sleep(0.002)  # no flow control on UDP: don't outrun the receiver
            tx.send_line(format_joints(1.0, {"ff_j1": 0.3}))
            # time going back a little: rejected (only a restart from ~0 is a new run)
            tx.send_line('{"type": "contacts", "t": 1.1, "contacts": []}\n')
            assert _wait(lambda: session.state()["messages"] + session.state()["rejected"] >= n + 2)
        st = session.state()
        assert st["rejected"] == 1 and "time must increase" in st["last_error"]
        assert st["joints"] == {"ff_j1": 0.3}
        src = st["sources"]["tactile_rigid"]
        assert src.status == "ok" and src.updates == n
        # Noise-free anchored contacts on a rigid object: the pose is the ground truth.
        np.testing.assert_allclose(src.T_palm_object, ep.Ts_palm_object_gt[n - 1], atol=1e-9)
    finally:
        session.close()


def test_a_stream_restarting_from_zero_starts_a_new_run(result):
    from workbench.live import LiveSession

    ep = result.episode
    session = LiveSession(ep.surface, ep.T_palm_object_initial, estimators=("rigid",))
    try:
        for k in range(60):
            session.apply_sample(ep.tactile[k])
        t_end = ep.tactile[59].t
        assert session.state()["run"] == 1
        # The bridge restarts: t back to 0, the same motion again from the initial pose.
        for k in range(10):
            session.apply_sample(ep.tactile[k])
        st = session.state()
        assert st["run"] == 2 and st["rejected"] == 0 and st["messages"] == 70
        # the trackers restarted at the initial pose: the pose is the truth again, not a jump
        src = st["sources"]["tactile_rigid"]
        np.testing.assert_allclose(src.T_palm_object, ep.Ts_palm_object_gt[9], atol=1e-9)
        # one timeline: the new run is placed after the first, both kept
        hist = session.histories()["tactile_rigid"]
        ts = [h[0] for h in hist]
        assert len(hist) == 70 and all(b > a for a, b in zip(ts, ts[1:], strict=False))
        assert ts[60] > t_end and st["timeline_t"] == pytest.approx(ts[-1])
    finally:
        session.close()


def test_a_video_file_is_played_at_its_frame_rate(tmp_path):
    import cv2

    from workbench.live import paced_video_frames

    path = tmp_path / "clip.avi"
    fps = 20.0
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (64, 48))
    for i in range(30):
        w.write(np.full((48, 64, 3), 8 * i, np.uint8))
    w.release()
    clock = [100.0]
    waits: list[float] = []

    def sleep(dt):  # a fake clock: the pacing is checked exactly, not by wall time
        waits.append(dt)
        clock[0] += dt

    frames = list(paced_video_frames(path, clock=lambda: clock[0], sleep=sleep))
    ts = np.array([t for t, _ in frames])
    assert len(frames) == 30
    np.testing.assert_allclose(np.diff(ts), 1 / fps, atol=1e-3)
    # each frame handed out when its timestamp has passed on the clock, never before
    assert clock[0] - 100.0 == pytest.approx(ts[-1] - ts[0], abs=1e-6)
    assert sum(waits) == pytest.approx(29 / fps, abs=1e-3)


def test_live_viewer_shows_the_session(result):
    from workbench.live import LiveSession
    from workbench.viewer.app import make_server
    from workbench.viewer.live_app import LiveViewer

    ep = result.episode
    frames = [(float(ep.frames.times[i]), ep.frames.get(i)) for i in range(3)]
    session = LiveSession(
        ep.surface, ep.T_palm_object_initial, estimators=("paper", "rigid"),
        camera=ep.camera, marker=ep.marker, frame_source=iter(frames),
    )  # fmt: skip
    server = make_server(port=0)
    viewer = LiveViewer(server, session, urdf=ep.hand_urdf, start_thread=False)
    try:
        # Before any message: the known initial pose is drawn, the state is "waiting".
        node = viewer.layers.objects["tactile_rigid"]
        assert node.visible
        np.testing.assert_allclose(node.position, ep.T_palm_object_initial[:3, 3], atol=1e-12)
        assert "waiting for the first message" in viewer.status.content
        for k in range(20):
            session.apply_sample(ep.tactile[k])
        assert _wait(lambda: session.state()["frame_count"] == 3)
        for _ in range(20):
            viewer.tick()
        T = ep.Ts_palm_object_gt[19]
        np.testing.assert_allclose(node.position, T[:3, 3], atol=1e-9)
        # The synthetic frames hold no real ArUco marker: vision reports lost, drawn as a gap.
        assert viewer.layers.gap_labels["vision"].visible
        assert "vision lost" in viewer.status.content
        assert "messages 20" in viewer.status.content
        # the stream's own time, not the viewer's clock
        assert f"t = {ep.tactile[19].t:.2f} s" in viewer.status.content
        angle = viewer.plots["angle"]
        handle = angle.handle
        assert angle.x[-1] == pytest.approx(ep.tactile[19].t)
        # More messages: the same plot handle, updated in place (never rebuilt).
        for k in range(20, 40):
            session.apply_sample(ep.tactile[k])
        for _ in range(10):
            viewer.tick()
        assert viewer.plots["angle"].handle is handle and not handle._impl.removed
        assert angle.x[-1] == pytest.approx(ep.tactile[39].t)
    finally:
        viewer.close()
        session.close()
        server.stop()


def test_stream_address_parsing():
    from workbench.live import StreamAddress, StreamError

    a = StreamAddress.parse("udp://127.0.0.1:9870")
    assert (a.scheme, a.host, a.port) == ("udp", "127.0.0.1", 9870)
    with pytest.raises(StreamError, match="udp://127.0.0.1:9870"):
        StreamAddress.parse("127.0.0.1:9870")


def test_docs_example_messages_parse():
    from workbench.live import JointsMessage, parse_message

    doc = (Path(__file__).parents[1] / "docs" / "live-stream.md").read_text()
    blocks = re.findall(r"```json\n(.*?)```", doc, flags=re.S)
    assert len(blocks) == 2
    kinds = [type(parse_message(json.dumps(json.loads(b)))) for b in blocks]
    assert kinds[1] is JointsMessage


# ----------------------------------------------------------------------------- bench


def test_bench_viewer_reports_rates():
    from workbench.viewer.bench import TARGET_UPDATES_PER_S, bench_viewer

    rows = bench_viewer(steps=10)
    for r in rows:
        assert {"baseline_name", "baseline_value", "name", "unit", "value"} <= set(r)
    assert rows[0]["target"] == f">= {TARGET_UPDATES_PER_S:.0f} updates/s"
    assert rows[0]["baseline_value"] == TARGET_UPDATES_PER_S
    assert all(r["value"] > 0 and r["unit"] in ("updates/s", "s") for r in rows)


def test_bench_live_latency_matches_every_drawn_update_it_receives():
    """The live bench stamps each message as the client receives it and matches the status
    counts it carries to the send times: a positive median (a count drawn before its message
    was sent would be a matching error), at most the 95th percentile, and the 30 Hz ticks
    matched (the old poller of a 16-message window missed most of them)."""
    from workbench.viewer.bench import bench_live_latency

    rows = bench_live_latency(messages=60, quick=True)
    median, p95, server = rows
    assert 0 < median["value"] <= p95["value"]
    assert server["baseline_value"] >= 10  # updates matched (~30 Hz ticks over 0.6 s)


def test_serve_replay_prints_the_url_before_computing(result, capsys):
    from workbench.viewer.serve import serve_replay

    printed_before: list[str] = []

    def compute():
        printed_before.append(capsys.readouterr().out)  # what was printed before the run
        return result

    server, viewer = serve_replay(compute, port=0, block=False)
    try:
        url = f"http://127.0.0.1:{server.get_port()}"
        assert url in printed_before[0]
        assert "ready: synthetic" in capsys.readouterr().out
        assert viewer.autoplay and viewer.loop and not viewer.tabs  # no tab connected yet
    finally:
        viewer.close()
        server.stop()


def test_joint_writer_matches_yourdfpy_forward_kinematics(rng):
    """The viewer's own joint placement against viser's ViserUrdf.update_cfg (yourdfpy)."""
    from importlib import resources

    from viser.extras import ViserUrdf

    from workbench.viewer.app import make_server
    from workbench.viewer.layers import _JointWriter

    urdf = Path(str(resources.files("workbench") / "data" / "hands" / "shadow_like.urdf"))
    server = make_server(port=0)
    try:
        ref = ViserUrdf(server, urdf, root_node_name="/ref")
        mine = ViserUrdf(server, urdf, root_node_name="/mine")
        writer = _JointWriter(mine)
        lo, hi = np.array(list(ref.get_actuated_joint_limits().values()), dtype=float).T
        for _ in range(5):
            q = rng.uniform(lo, hi)
            ref.update_cfg(q)
            writer.write(q)
            for a, b in zip(ref._joint_frames, mine._joint_frames, strict=True):
                np.testing.assert_allclose(a.position, b.position, atol=1e-9)
                assert abs(abs(np.dot(a.wxyz, b.wxyz)) - 1.0) < 1e-9
    finally:
        server.stop()


def test_same_estimators_run_and_shown_first_everywhere():
    from workbench.cli import build_parser
    from workbench.live import DEFAULT_ESTIMATORS as LIVE
    from workbench.viewer.app import default_estimator
    from workbench.viewer.runs import DEFAULT_ESTIMATORS as VIEWER

    parser = build_parser()
    replay = parser.parse_args(["replay", "x", "--out", "y"]).estimators
    view = parser.parse_args(["view", "x.toml"]).estimators
    demo = parser.parse_args(["demo"]).estimators
    assert tuple(replay) == tuple(view) == tuple(demo) == VIEWER == LIVE
    names = tuple(f"tactile_{e}" for e in VIEWER) + ("fused",)
    assert default_estimator(names) == "tactile_rigid"


def test_camera_for_a_scene_without_camera_or_marker_is_warned(result):
    import dataclasses

    from workbench.commands.view import camera_warning

    ep = result.episode
    assert camera_warning(ep, "0", target="s.toml") is None
    bare = dataclasses.replace(ep, camera=None, marker=None)
    msg = camera_warning(bare, "0", target="s.toml")
    assert "--camera 0 is ignored" in msg and "[camera] and no [marker]" in msg
    assert "[marker]" in camera_warning(dataclasses.replace(ep, marker=None), "1", target="x")


# ----------------------------------------------------------------------------- nested shells


def _cylinder_signed_distance(P: np.ndarray, r: float, h: float) -> np.ndarray:
    """Signed distance [m] of points near a z-axis cylinder's surface (radius r, height h,
    centred): positive outside. Exact near a face, which is all the shells need."""
    rho = np.linalg.norm(P[:, :2], axis=1)
    dz = np.abs(P[:, 2]) - 0.5 * h
    dr = rho - r
    inside = (dr < 0) & (dz < 0)
    return np.where(inside, np.maximum(dr, dz), np.maximum(dr, dz))


def test_source_shells_are_nested_a_step_apart_on_a_cylinder():
    from workbench.tactile.surfaces import Cylinder
    from workbench.viewer.layers import offset_shell, shell_step, vertex_normals

    cyl = Cylinder(radius=0.015, height=0.08)
    mesh = cyl.to_trimesh()
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    n = vertex_normals(V, F)
    step = shell_step(0.08)
    assert step >= 4e-4
    for k in (-3, -2, -1, 1, 2):
        sd = _cylinder_signed_distance(offset_shell(V, n, k * step).astype(float), 0.015, 0.08)
        # every vertex moved to the side asked, by the step from every face it touches
        assert np.all(np.sign(sd) == np.sign(k))
        # (outside, a vertex lies up to 1/cos(pi/sections) further: the faces are chords)
        assert np.all(np.abs(sd) >= abs(k) * step * (1 - 1e-3))
        assert np.all(np.abs(sd) <= abs(k) * step * 1.05)
    # inside-out winding gives the same outward normals
    np.testing.assert_allclose(vertex_normals(V, F[:, ::-1]), n, atol=1e-12)


def test_a_solid_enclosed_in_another_at_the_same_pose_is_not_drawn(viewer):
    """tactile sources at one pose: the inner surface is hidden (no depth fight); apart, both
    are drawn."""
    layers = viewer.layers
    solids = [n for n in layers.sources if n.startswith("tactile_")]
    assert len(solids) >= 2
    outer, inner = solids[0], solids[1]
    assert layers.shell_offset[inner] < layers.shell_offset[outer] < 0
    for name in (outer, inner):
        viewer.set_layer(name, True)
    T = np.eye(4)
    T[:3, 3] = [0.01, -0.07, 0.11]
    layers._hide_enclosed({outer: T, inner: T.copy()})
    assert all(not nd.visible for nd in layers.surface_nodes[inner])
    assert all(nd.visible for nd in layers.surface_nodes[outer])
    T2 = T.copy()
    T2[:3, :3] = Rotation.from_euler("z", 5, degrees=True).as_matrix()
    layers._hide_enclosed({outer: T, inner: T2})
    assert all(nd.visible for nd in layers.surface_nodes[inner])
