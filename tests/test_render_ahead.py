"""Frames rendered beside the simulation (workbench.render.ahead) are the pipeline's own."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from workbench.scene import load_scene

pytestmark = pytest.mark.render

SCENES = Path(__file__).resolve().parents[1] / "scenes"


def _short(name: str, duration: float = 1.5):
    s = load_scene(SCENES / f"{name}.toml")
    a = max(abs(x) for x in s.motion.angles_deg)
    motion = dataclasses.replace(
        s.motion, angles_deg=(a,), move_time=1.0, pause=0.2, start_pause=0.2, duration=duration
    )
    return dataclasses.replace(s, motion=motion)


@pytest.mark.parametrize("process", [True, False])
def test_frames_rendered_ahead_are_the_frames_rendered_after(process):
    from workbench.pipeline import run_episode
    from workbench.render import RenderedFrameSource
    from workbench.render.ahead import AheadFrames, simulate_rendering
    from workbench.sim import simulate

    scene = _short("cylinder_rotate")
    ahead = simulate_rendering(scene, process=process)
    plain = simulate(scene)
    assert ahead.frames.process == process
    assert isinstance(ahead.frames, AheadFrames) and plain.frames is None
    np.testing.assert_array_equal(ahead.joints.q, plain.joints.q)
    ref = RenderedFrameSource(plain)
    assert len(ahead.frames) == len(ref) > 20
    for i in range(len(ref)):
        np.testing.assert_array_equal(ahead.frames.get(i), ref.get(i), err_msg=f"frame {i}")
    np.testing.assert_array_equal(ahead.frames.visible_fraction, ref.visible_fraction)
    # a frame read again is rendered again, the same
    np.testing.assert_array_equal(ahead.frames.get(3), ref.get(3))
    ref.close()
    ahead.frames.close()
    # and the run on it is the run on the plain episode
    a = run_episode(simulate_rendering(scene, process=process), estimators=["rigid"])
    b = run_episode(plain, estimators=["rigid"])
    for src in ("vision", "tactile_rigid", "fused"):
        np.testing.assert_array_equal(a.tracks[src].Ts_palm_object, b.tracks[src].Ts_palm_object)
        assert a.tracks[src].status == b.tracks[src].status
    np.testing.assert_array_equal(a.marker_visible_fraction, b.marker_visible_fraction)


def test_a_failing_render_reaches_the_reader(monkeypatch):
    """An error in the render thread is raised where the frame is read, as itself."""
    from workbench.errors import RenderError
    from workbench.render import RenderedFrameSource
    from workbench.render.ahead import simulate_rendering

    def boom(self, i, T, link_poses):
        raise RenderError(f"no GL for frame {i}")

    monkeypatch.setattr(RenderedFrameSource, "render_at", boom)
    ep = simulate_rendering(_short("cylinder_rotate", 0.6), process=False)
    with pytest.raises(RenderError, match="no GL for frame 0"):
        ep.frames.get(0)
    ep.frames.close()


def test_a_render_process_that_dies_leaves_the_frames_to_the_reader():
    """The child killed mid-run: every frame is still had, rendered here, and the same."""
    from workbench.render import RenderedFrameSource
    from workbench.render.ahead import simulate_rendering
    from workbench.sim import simulate

    scene = _short("cylinder_rotate", 0.8)
    ep = simulate_rendering(scene, process=True)
    assert ep.frames.process and ep.frames._proc is not None
    first = ep.frames.get(0)
    ep.frames._proc.kill()
    ep.frames._proc.join(5)
    ref = RenderedFrameSource(simulate(scene))
    np.testing.assert_array_equal(first, ref.get(0))
    for i in range(1, len(ref)):
        np.testing.assert_array_equal(ep.frames.get(i), ref.get(i), err_msg=f"frame {i}")
    ep.frames.close()
    ref.close()


def test_scenes_without_a_hand_are_simulated_as_usual():
    from workbench.render.ahead import simulate_rendering

    s2 = _short("cylinder_rotate", 0.5)
    s2 = dataclasses.replace(s2, marker=None, markers=())
    assert simulate_rendering(s2).frames is None


@pytest.mark.parametrize("children", [1, 2])
def test_a_mujoco_scene_s_frames_render_after_it_in_processes_as_in_the_pipeline(children):
    """A scene the simulation has no per-step hook for (MuJoCo's) is simulated, then its frames
    render in render processes beside the reader: the same pixels and occlusion records as the
    pipeline's own renderer, split over ``children`` processes."""
    from workbench.render import RenderedFrameSource
    from workbench.render.ahead import AheadFrames, simulate_rendering
    from workbench.sim import simulate

    s = load_scene(SCENES / "physics_box.toml")
    s = dataclasses.replace(s, motion=dataclasses.replace(s.motion, duration=1.0))
    ep = simulate_rendering(s, process=True, children=children)
    assert isinstance(ep.frames, AheadFrames) and ep.frames.process
    assert len(ep.frames._children) == children
    ref = RenderedFrameSource(simulate(s))
    assert len(ep.frames) == len(ref) > 20
    for i in range(len(ref)):
        np.testing.assert_array_equal(ep.frames.get(i), ref.get(i), err_msg=f"frame {i}")
    np.testing.assert_array_equal(ep.frames.visible_fraction, ref.visible_fraction)
    np.testing.assert_array_equal(ep.frames.corners_px, ref.corners_px)
    ep.frames.close()
    ref.close()


def test_prestarted_render_processes_are_taken_and_give_the_same_frames():
    """Render processes started before the scene is known (``prestart``) are the ones the next
    episode uses, and render what an in-process renderer renders."""
    from workbench.render import RenderedFrameSource, ahead
    from workbench.sim import simulate

    ahead.prestart(1)
    assert len(ahead._WARM) == 1
    warm_pid = ahead._WARM[0][0].pid
    scene = _short("cylinder_rotate", 0.8)
    ep = ahead.simulate_rendering(scene, process=True, children=1)
    assert ep.frames._proc.pid == warm_pid and not ahead._WARM
    ref = RenderedFrameSource(simulate(scene))
    for i in range(len(ref)):
        np.testing.assert_array_equal(ep.frames.get(i), ref.get(i), err_msg=f"frame {i}")
    ep.frames.close()
    ref.close()


def test_a_second_render_process_starts_when_the_reader_waits(monkeypatch):
    """With room for two processes, the second starts once the simulation has finished and the
    reader has waited for frames; every frame is still the in-process renderer's."""
    from workbench.render import RenderedFrameSource, ahead
    from workbench.sim import simulate

    monkeypatch.setenv("WORKBENCH_RENDER_AHEAD", "2")
    monkeypatch.setattr(ahead, "EXTRA_AFTER_WAIT_S", 0.05)
    monkeypatch.setattr(ahead, "EXTRA_MIN_FRAMES", 5)
    scene = _short("cylinder_rotate", 6.0)  # (work left for the second, under load too)
    ep = ahead.simulate_rendering(scene, process=True)
    assert ep.frames.n_children == 2 and ep.frames._lazy
    got = [ep.frames.get(i) for i in range(len(ep.frames))]  # read as fast as they come
    assert len(ep.frames._children) == 2  # the reader waited: the second one was started
    assert all(len(c.outstanding) == 0 for c in ep.frames._children)
    assert ep.frames._children[1].sent > 0  # and it rendered some of them
    ref = RenderedFrameSource(simulate(scene))
    assert len(got) == len(ref)
    for i in range(len(ref)):
        np.testing.assert_array_equal(got[i], ref.get(i), err_msg=f"frame {i}")
    ep.frames.close()
    ref.close()


@pytest.mark.parametrize("value", ["two", "0", "-1", "1.5"])
def test_a_bad_render_process_count_is_one_error_naming_the_variable(monkeypatch, value):
    from workbench.errors import RenderError
    from workbench.render.ahead import ahead_children

    monkeypatch.setenv("WORKBENCH_RENDER_AHEAD", value)
    with pytest.raises(RenderError, match="WORKBENCH_RENDER_AHEAD"):
        ahead_children()
    monkeypatch.setenv("WORKBENCH_RENDER_AHEAD", "3")
    assert ahead_children() == 3
