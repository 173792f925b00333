"""Start-to-finish serving for the commands: the scene drawn at once, results streaming in.

:func:`serve_stream` (``demo``, ``view``): the server is up and the URL printed first; a tab
that connects is drawn at once from the skeleton (hand, object at its initial pose, camera,
panels) and the run's results stream in as they are computed (timeline growing, a progress
bar, playback over what exists), or come from the cache of an earlier identical run.
:func:`serve_replay`: the older blocking form (compute, then serve), kept for callers that
already hold a finished run.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from .app import ReplayViewer, make_server, server_url
from .playback import Playback, build_playback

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


def serve_stream(
    skeleton: Playback,
    stream: Any,
    *,
    sources: tuple[str, ...],
    host: str = "127.0.0.1",
    port: int = 8080,
    autoplay: bool = True,
    loop: bool = True,
    speed: float = 1.0,
    estimator: str | None = None,
    quiet: bool = False,
    block: bool = True,
    poll_s: float = 0.5,
    on_ready: Callable[[Any], None] | None = None,
    server: Any = None,
    t_launch: float | None = None,
) -> tuple[Any, ReplayViewer]:
    """Serve ``skeleton`` at once, then what ``stream`` (a RunStream, or None for a finished
    run already in ``skeleton``) computes, swapped in every ``poll_s`` seconds.

    ``server``: one already up (its URL already printed; see :func:`serve_target`), else one
    is made on ``host:port``. Returns ``(server, viewer)`` (only reached with
    ``block=False``; the updater thread runs until the stream is done or the viewer closes).
    """
    import threading

    if t_launch is None:
        t_launch = time.perf_counter()
    if server is None:
        server = make_server(host, port)
        say(
            f"workbench viewer: {server_url(server)}  (open it in a browser; Ctrl-C stops)",
            quiet=quiet,
        )
    viewer = ReplayViewer(
        server, skeleton, autoplay=autoplay, loop=loop, speed=speed, estimator=estimator
    )

    def update() -> None:
        seen = -1
        last_print = 0.0
        while stream is not None and not viewer._stop.is_set():
            v = stream.version
            if v != seen:
                seen = v
                pb = stream.playback(sources)
                if pb is not None:
                    viewer.set_playback(pb)
                if not quiet and time.perf_counter() - last_print > 5.0 and not stream.done:
                    last_print = time.perf_counter()
                    say(f"computing: {100 * stream.progress:.0f}%", quiet=quiet)
            if stream.done:
                # the run may have finished after this pass read its version: draw the last
                # state too (else the viewer could keep a partial run for good)
                if stream.version != seen:
                    pb = stream.playback(sources)
                    if pb is not None:
                        viewer.set_playback(pb)
                if stream.state == "failed":
                    err = stream.error
                    say(
                        f"workbench viewer: the run failed: {type(err).__name__}: {err}",
                        quiet=False,
                    )
                else:
                    pb = viewer.playback
                    say(
                        f"ready: {pb.episode.name}, {pb.n_steps} steps over "
                        f"{pb.t[-1] - pb.t[0]:.1f} s, sources {', '.join(pb.tracks)} "
                        f"(computed in {stream.ready_s:.1f} s; results shown as they came)",
                        quiet=quiet,
                    )
                    if on_ready is not None:
                        on_ready(viewer)
                return
            viewer._stop.wait(poll_s)

    if stream is None:
        pb = skeleton
        say(
            f"ready: {pb.episode.name}, {pb.n_steps} steps over {pb.t[-1] - pb.t[0]:.1f} s, "
            f"sources {', '.join(pb.tracks)} (from the cache, "
            f"{time.perf_counter() - t_launch:.1f} s)",
            quiet=quiet,
        )
    else:
        threading.Thread(target=update, name="stream-updater", daemon=True).start()
    if not block:
        return server, viewer
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        say("stopping", quiet=quiet)
    finally:
        viewer.close()
        if stream is not None and hasattr(stream, "close"):
            stream.close()
        server.stop()
    return server, viewer


def serve_target(
    target: Any,
    *,
    estimators: tuple[str, ...],
    mode: str = "anchored",
    vision: bool = True,
    fused: bool = True,
    noise: float | None = None,
    seed: int | None = None,
    use_cache: bool = True,
    host: str = "127.0.0.1",
    port: int = 8080,
    autoplay: bool = True,
    loop: bool = True,
    speed: float = 1.0,
    estimator: str | None = None,
    quiet: bool = False,
    block: bool = True,
) -> tuple[Any, ReplayViewer]:
    """``workbench demo`` / ``view``: a scene file or a session folder served from launch.

    In this order: the run starts in a child process (unless an identical run is cached),
    the server comes up and its URL is printed, then the first playback is served: the
    cached run, or the skeleton the child makes from the scene file alone before simulating
    (hand at rest, object at its initial pose, camera), or a session folder read here;
    results stream in from the child as they are computed.
    """
    from pathlib import Path

    from .stream import cache_path_for, first_playback, load_cached_playback, run_options
    from .worker import ProcessRunStream

    t_launch = time.perf_counter()
    p = Path(target)
    options = run_options(estimators, mode=mode, vision=vision, fused=fused, noise=noise, seed=seed)
    cache_path = cache_path_for(p, options)
    cached_file = use_cache and cache_path is not None and cache_path.is_file()
    stream = None
    if not cached_file and p.is_file():  # start computing before anything else
        stream = ProcessRunStream(p, options, cache_path=cache_path).start()
    server = make_server(host, port)
    say(
        f"workbench viewer: {server_url(server)}  (open it in a browser; Ctrl-C stops)", quiet=quiet
    )
    try:
        first = None
        if cached_file:
            assert cache_path is not None
            cached = load_cached_playback(cache_path)
            if cached is not None:
                first, sources = cached, tuple(cached.tracks)
            else:  # unreadable or of another format: compute it again
                stream = ProcessRunStream(p, options, cache_path=cache_path).start()
        if first is None and stream is not None:  # a scene file: its child draws first
            first, sources = stream.wait_skeleton(timeout=600.0)
        if first is None:
            first, sources, session = first_playback(p, options)
            if stream is None:
                stream = ProcessRunStream(
                    p, options, cache_path=cache_path,
                    fallback_frames=session.frames if session is not None else None,
                ).start()  # fmt: skip
    except BaseException:
        if stream is not None:
            stream.close()
        server.stop()
        raise
    return serve_stream(
        first, stream, sources=sources, autoplay=autoplay, loop=loop, speed=speed,
        estimator=estimator, quiet=quiet, block=block, server=server, t_launch=t_launch,
    )  # fmt: skip


def progress_enabled(quiet: bool) -> bool:
    return not quiet and sys.stderr.isatty()
