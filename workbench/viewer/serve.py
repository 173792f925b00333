"""Start-to-finish serving for the commands: server up first, run computed, then playback.

The URL is printed before the run is computed (simulation, frame rendering and the
estimators take a while for a long scene); a browser opened meanwhile shows "preparing" and
then the run, which plays on its own from the moment a browser is connected (``autoplay``).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from .app import ReplayViewer, make_server, server_url
from .playback import build_playback

if TYPE_CHECKING:
    from ..episode import RunResult


def say(text: str, *, quiet: bool = False) -> None:
    if not quiet:
        print(text, flush=True)


def serve_replay(
    compute: Callable[[], RunResult],
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    title: str = "run",
    autoplay: bool = True,
    loop: bool = True,
    speed: float = 1.0,
    estimator: str | None = None,
    quiet: bool = False,
    block: bool = True,
) -> tuple[Any, ReplayViewer]:
    """Serve the run ``compute()`` returns; blocks until Ctrl-C unless ``block=False``.

    Returns ``(server, viewer)`` (only reached with ``block=False``).
    """
    server = make_server(host, port)
    url = server_url(server)
    say(f"workbench viewer: {url}  (open it in a browser; Ctrl-C stops)", quiet=quiet)
    note = server.gui.add_markdown(
        f"**Preparing {title}…** simulating, rendering the camera frames and running the "
        "estimators; playback starts when it is ready."
    )
    t0 = time.perf_counter()
    try:
        result = compute()
        playback = build_playback(result)
    except BaseException:
        server.stop()
        raise
    note.remove()
    viewer = ReplayViewer(
        server, playback, autoplay=autoplay, loop=loop, speed=speed, estimator=estimator
    )
    if autoplay and server.get_clients():
        viewer._on_connect(next(iter(server.get_clients().values())))
    say(
        f"ready: {playback.episode.name}, {playback.n_steps} steps over "
        f"{playback.t[-1] - playback.t[0]:.1f} s, sources {', '.join(playback.tracks)} "
        f"(prepared in {time.perf_counter() - t0:.1f} s)",
        quiet=quiet,
    )
    if not block:
        return server, viewer
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        say("stopping", quiet=quiet)
    finally:
        viewer.close()
        server.stop()
    return server, viewer


def progress_enabled(quiet: bool) -> bool:
    return not quiet and sys.stderr.isatty()
