"""The browser viewer (viser): simulated, replayed and live runs, touch beside vision.

- :mod:`.playback`: a RunResult laid out on playback steps (no viser, no estimation).
- :mod:`.layers`: the 3D scene (hand URDF, palm axes, the object three times, contacts,
  camera frustum); :mod:`.plots`: uPlot charts with a playhead; :mod:`.frames`: lazy,
  cached camera frames with the detected marker drawn.
- :mod:`.app`: :class:`ReplayViewer` (playback thread, controls, status);
  :mod:`.live_app`: :class:`LiveViewer` for :class:`workbench.live.LiveSession`.
- :mod:`.export`: a standalone HTML replay (viser's scene serializer).
- :mod:`.runs` / :mod:`.serve`: what the ``demo``, ``view`` and ``export`` commands run.
- :mod:`.bench`: scene updates per second with the full scene.

Importing this package does not import viser; the submodules that need it do.
"""
