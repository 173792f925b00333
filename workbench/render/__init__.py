"""Offscreen rendering of the hand and the marked object (pyrender on the CPU through EGL).

Importing this package is cheap; pyrender (and OpenGL) are imported when a renderer is made,
after :func:`ensure_gl` has chosen a headless platform (EGL, else OSMesa) when no display is
set. No usable OpenGL raises :class:`workbench.errors.RenderError`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ._gl import GL_PACKAGES, ensure_gl, import_pyrender

if TYPE_CHECKING:
    from .offscreen import RenderedFrame, RenderedFrameSource, SceneRenderer, project_points

__all__ = [
    "GL_PACKAGES",
    "RenderedFrame",
    "RenderedFrameSource",
    "SceneRenderer",
    "ensure_gl",
    "import_pyrender",
    "project_points",
]

_LAZY = {"RenderedFrame", "RenderedFrameSource", "SceneRenderer", "project_points"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from . import offscreen

        return getattr(offscreen, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
