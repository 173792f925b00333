"""Frames rendered in worker processes (workbench.render.pool) against the in-process renderer.

Reference: :class:`workbench.render.RenderedFrameSource` rendering the same episode in the test's
process; the pooled frames must be the same images (noise included: drawn from the seed and
the frame index) with the same occlusion, in any read order.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_pipeline import make_episode

from workbench.errors import RenderError

pytestmark = pytest.mark.render


@pytest.fixture(scope="module")
def pool():
    from workbench.render.pool import RenderPool

    p = RenderPool(1)
    yield p
    p.close()


def _noisy(ep):
    return dataclasses.replace(ep, meta={**ep.meta, "camera_noise_std": 3.0, "seed": 5})


def test_pooled_frames_equal_in_process_frames(pool):
    from workbench.render import RenderedFrameSource
    from workbench.render.pool import PooledFrameSource

    ep = _noisy(make_episode(duration=0.5))
    ref = RenderedFrameSource(ep)
    src = PooledFrameSource(ep, pool=pool, chunk=3, ahead=6)
    assert len(src) == len(ref) and np.array_equal(src.times, ref.times)
    order = [*range(len(src)), 4, 0, 9]  # in order, then again out of order
    for i in order:
        np.testing.assert_array_equal(src.get(i), ref.render(i).rgb)
    ref.close()
    np.testing.assert_array_equal(src.visible_fraction, ref.visible_fraction)
    np.testing.assert_array_equal(src.corners_px, ref.corners_px)
    assert np.isfinite(src.visible_fraction).all() and src.render_cpu_s > 0
    src.close()


def test_pooled_frames_keep_the_real_camera_model(pool):
    """A realcam scene's degradations (here JPEG, sensor noise, motion blur) reach the workers:
    the pooled frames are the in-process ones, and differ from the clean render."""
    from workbench.render import RenderedFrameSource
    from workbench.render.pool import PooledFrameSource
    from workbench.render.realcam import RealCameraModel

    model = RealCameraModel(jpeg_quality=80, full_well=2000.0, read_noise=2.0, exposure_time=0.01)
    ep = make_episode(duration=0.3)
    ep = dataclasses.replace(ep, meta={**ep.meta, "camera_realcam": model, "seed": 3})
    ref = RenderedFrameSource(ep)
    clean = RenderedFrameSource(make_episode(duration=0.3))
    src = PooledFrameSource(ep, pool=pool, chunk=2, ahead=4)
    for i in (0, 3, 7):
        np.testing.assert_array_equal(src.get(i), ref.render(i).rgb)
        assert not np.array_equal(src.get(i), clean.render(i).rgb)
    for s in (ref, clean, src):
        s.close()


def test_pipeline_gets_the_same_result_from_the_pool(pool, monkeypatch):
    """run_episode through frame_source (pooled) and with rendering in-process agree."""
    from workbench.pipeline import run_episode
    from workbench.render import pool as pool_mod

    ep = make_episode(duration=1.0)
    monkeypatch.setattr(pool_mod, "MIN_POOLED_FRAMES", 1)
    monkeypatch.setattr(pool_mod, "shared_pool", lambda workers=None: pool)
    monkeypatch.setenv("WORKBENCH_RENDER_WORKERS", "1")  # (none by default on 2 cores)
    pooled = run_episode(ep)
    assert type(pooled.episode.frames).__name__ == "PooledFrameSource"
    monkeypatch.setenv("WORKBENCH_RENDER_WORKERS", "0")
    local = run_episode(ep)
    assert type(local.episode.frames).__name__ == "RenderedFrameSource"
    a, b = pooled.tracks["vision"], local.tracks["vision"]
    assert a.status == b.status
    np.testing.assert_array_equal(a.Ts_palm_object, b.Ts_palm_object)
    np.testing.assert_array_equal(pooled.marker_visible_fraction, local.marker_visible_fraction)


def test_worker_errors_come_back_as_render_errors(pool):
    """An error raised inside a worker (here the renderer refusing a negative noise level, which
    only the worker's renderer checks) reaches the caller as one RenderError naming the episode."""
    from workbench.render.pool import PooledFrameSource

    ep = make_episode(duration=0.2)
    src = PooledFrameSource(ep, pool=pool, noise_std=-1.0)
    with pytest.raises(RenderError, match=f"episode {ep.name!r} in a worker process"):
        src.get(0)
    src.close()


def test_worker_count_from_the_environment(monkeypatch):
    from workbench.render.pool import default_workers

    monkeypatch.setenv("WORKBENCH_RENDER_WORKERS", "3")
    assert default_workers() == 3
    monkeypatch.setenv("WORKBENCH_RENDER_WORKERS", "two")
    with pytest.raises(RenderError, match="WORKBENCH_RENDER_WORKERS.*'two'"):
        default_workers()


def _workers_in_a_daemon(q):  # module level: a spawned process imports it
    from workbench.render.pool import default_workers

    q.put(default_workers())


def test_no_render_workers_inside_a_daemonic_process(monkeypatch):
    """A Dask or multiprocessing worker is daemonic and may not start processes (a study's
    physics cells failed with "daemonic processes are not allowed to have children"): frames
    render in-process there."""
    import multiprocessing as mp

    monkeypatch.delenv("WORKBENCH_RENDER_WORKERS", raising=False)
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_workers_in_a_daemon, args=(q,), daemon=True)
    p.start()
    got = q.get(timeout=60)
    p.join(timeout=30)
    assert got == 0


def test_antialiased_pass_still_available():
    """pyrender's 4x multisampled pass (antialias=True, the default) against the single-sample
    pass: the same scene, differing only along edges."""
    from workbench.render import SceneRenderer

    ep = make_episode(duration=0.2)
    T = ep.Ts_palm_object_gt[0]
    with SceneRenderer(ep.camera, ep.surface, ep.marker, antialias=False) as r:
        single = r.render(T)
    with SceneRenderer(ep.camera, ep.surface, ep.marker) as r:
        multi = r.render(T)
    diff = np.any(single.rgb != multi.rgb, axis=2)
    assert 0 < diff.mean() < 0.05  # edges only
    assert abs(single.visible_fraction - multi.visible_fraction) < 0.02
