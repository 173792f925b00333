"""Episodes and runs for the viewer: a scene or a session in, a RunResult out.

The viewer computes nothing itself: a scene TOML is simulated (:func:`workbench.sim.simulate`),
a session folder read (:func:`workbench.session.read_session`), and the whole run computed by
:func:`workbench.pipeline.run_episode` before playback starts. The camera frames the pipeline
renders (or reads) for vision are kept, shrunk, on the way (:class:`RecordingFrames`), so
playback shows them without rendering twice.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from ..episode import Episode, RunResult
from .frames import RecordingFrames

#: Tactile estimators the viewer runs by default (all three, so any can be chosen); the live
#: session runs the same (:data:`workbench.live.DEFAULT_ESTIMATORS`).
DEFAULT_ESTIMATORS = ("paper", "rigid", "robust")


def default_scene_path() -> Path:
    """The embedded default scene (a cylinder turned in the hand, occluded during the turn)."""
    from importlib import resources

    from ..errors import SceneError

    try:
        from .. import scene as scene_module

        fn = getattr(scene_module, "default_scene_path", None)
        if fn is not None:
            return Path(fn())
    except ImportError:
        pass
    base = resources.files("workbench") / "data"
    for rel in ("scenes/default.toml", "default_scene.toml", "scenes/cylinder_rotate.toml"):
        p = Path(str(base / rel))
        if p.is_file():
            return p
    found = sorted(Path(str(base)).glob("**/*.toml"))
    if found:
        return found[0]
    raise SceneError("no embedded default scene found under the package's data/ folder")


def load_episode(
    path: str | Path, *, noise: float | None = None, seed: int | None = None
) -> Episode:
    """A scene TOML (simulated) or a session folder (read) as an Episode."""
    p = Path(path)
    if p.is_dir():
        from ..session import read_session

        if noise is not None or seed is not None:
            raise ValueError(f"--noise/--seed apply to a simulated scene, not to the session {p}")
        return read_session(p)
    if not p.exists():
        raise FileNotFoundError(f"no scene file or session folder at {p}")
    if p.suffix.lower() != ".toml":
        raise ValueError(f"expected a scene .toml file or a session folder, got {p}")
    from ..scene import load_scene
    from ..sim import simulate

    return simulate(load_scene(p), noise_percent=noise, seed=seed)


def with_recorded_frames(
    episode: Episode, *, vision: bool = True, frame_width: int = 640
) -> Episode:
    """``episode`` with its camera frames wrapped in a :class:`RecordingFrames` (rendered from
    the ground truth when it has none), so the frames vision uses are kept, shrunk, for
    playback; unchanged without vision or frames."""
    frames = episode.frames
    if (
        vision
        and frames is None
        and episode.camera is not None
        and episode.marker is not None
        and episode.gt_t is not None
    ):
        from ..render import RenderedFrameSource

        frames = RenderedFrameSource(episode)  # what the pipeline would render itself
    if vision and frames is not None and len(frames):
        return replace(episode, frames=RecordingFrames(frames, max_width=frame_width))
    return episode


def run_for_viewer(
    episode: Episode,
    *,
    estimators: Sequence[str] = DEFAULT_ESTIMATORS,
    mode: str = "anchored",
    vision: bool = True,
    fused: bool = True,
    progress: bool = False,
    frame_width: int = 640,
    on_update: Callable[[str, int, float, Any], None] | None = None,
    recorded: bool = False,
) -> RunResult:
    """Run the pipeline over ``episode``, keeping shrunk copies of the camera frames.

    ``on_update``: the pipeline's per-update hook (results streaming to the viewer).
    ``recorded``: the episode already went through :func:`with_recorded_frames`."""
    from ..pipeline import run_episode

    if not recorded:
        episode = with_recorded_frames(episode, vision=vision, frame_width=frame_width)
    return run_episode(
        episode,
        estimators=tuple(estimators),
        mode=mode,
        vision=vision,
        fused=fused,
        progress=progress,
        **({"on_update": on_update} if on_update is not None else {}),
    )
