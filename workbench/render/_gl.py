"""Headless OpenGL set-up for pyrender: pick EGL (Mesa's CPU renderer works), else OSMesa.

PyOpenGL chooses its platform once, when ``OpenGL`` is first imported, from the environment
variable ``PYOPENGL_PLATFORM``. :func:`ensure_gl` therefore decides before pyrender (and with
it OpenGL) is imported: a value the user set is kept; with a display (``DISPLAY`` or
``WAYLAND_DISPLAY``) pyrender's default window platform is used; otherwise EGL is probed with
ctypes (device enumeration as pyrender does it, then ``eglInitialize``) and OSMesa is the
fallback (it needs ``libosmesa6`` and a PyOpenGL with ``OSMesaCreateContextAttribs``, which the
PyOpenGL 3.1.0 that pyrender pins lacks, so in practice EGL is the way). No usable GL raises
:class:`workbench.errors.RenderError` saying what to install.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

from ..errors import RenderError

__all__ = ["GL_PACKAGES", "ensure_gl", "import_pyrender"]

# Debian/Ubuntu packages that give Mesa's software EGL (llvmpipe): what CI installs.
GL_PACKAGES = ("libegl1", "libegl-mesa0", "libgl1", "libgl1-mesa-dri")

_EGL_PLATFORM_DEVICE_EXT = 0x313F
_chosen: str | None = None


def _probe_egl() -> str | None:
    """None when an EGL display initializes, else the reason it did not."""
    name = ctypes.util.find_library("EGL") or "libEGL.so.1"
    try:
        egl = ctypes.CDLL(name)
    except OSError as e:
        return f"libEGL not loadable ({e})"
    egl.eglGetProcAddress.restype = ctypes.c_void_p
    egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
    egl.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    egl.eglInitialize.restype = ctypes.c_uint
    egl.eglTerminate.argtypes = [ctypes.c_void_p]
    egl.eglGetDisplay.restype = ctypes.c_void_p
    egl.eglGetDisplay.argtypes = [ctypes.c_void_p]
    query = egl.eglGetProcAddress(b"eglQueryDevicesEXT")
    get_display = egl.eglGetProcAddress(b"eglGetPlatformDisplayEXT")
    display = None
    if query and get_display:
        query_f = ctypes.CFUNCTYPE(
            ctypes.c_uint,
            ctypes.c_int,
            ctypes.POINTER(ctypes.c_void_p),
            ctypes.POINTER(ctypes.c_int),
        )(query)
        n = ctypes.c_int(0)
        if not query_f(0, None, ctypes.byref(n)) or n.value < 1:
            return "EGL found no device"
        devices = (ctypes.c_void_p * n.value)()
        query_f(n.value, devices, ctypes.byref(n))
        get_display_f = ctypes.CFUNCTYPE(
            ctypes.c_void_p, ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p
        )(get_display)
        display = get_display_f(_EGL_PLATFORM_DEVICE_EXT, devices[0], None)
    else:
        display = egl.eglGetDisplay(None)
    if not display:
        return "EGL gave no display"
    major, minor = ctypes.c_int(), ctypes.c_int()
    if not egl.eglInitialize(display, ctypes.byref(major), ctypes.byref(minor)):
        return "eglInitialize failed (no EGL driver: is libegl-mesa0 / libgl1-mesa-dri installed?)"
    egl.eglTerminate(display)
    return None


def _probe_osmesa() -> str | None:
    name = ctypes.util.find_library("OSMesa") or "libOSMesa.so.8"
    try:
        ctypes.CDLL(name)
    except OSError as e:
        return f"libOSMesa not loadable ({e})"
    # pyrender's OSMesa path calls OSMesaCreateContextAttribs, which PyOpenGL 3.1.0 (the
    # version pyrender pins) lacks; check without importing OpenGL (that would fix its platform).
    from importlib.util import find_spec
    from pathlib import Path

    spec = find_spec("OpenGL")
    if spec is None or spec.origin is None:
        return "PyOpenGL is not installed"
    osmesa = Path(spec.origin).parent / "osmesa" / "__init__.py"
    if not osmesa.is_file() or "OSMesaCreateContextAttribs" not in osmesa.read_text():
        return "this PyOpenGL has no OSMesaCreateContextAttribs (pyrender needs it for OSMesa)"
    return None


def ensure_gl() -> str:
    """Choose the OpenGL platform before pyrender is imported; return its name.

    Returns ``"egl"``, ``"osmesa"`` or the user's/display platform (``"display"`` when a
    display is set and ``PYOPENGL_PLATFORM`` is not). Raises RenderError when neither EGL nor
    OSMesa can be used and there is no display.
    """
    global _chosen
    if _chosen is not None:
        return _chosen
    preset = os.environ.get("PYOPENGL_PLATFORM")
    if preset:
        _chosen = preset
        return preset
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        _chosen = "display"
        return _chosen
    egl_reason = _probe_egl()
    if egl_reason is None:
        os.environ["PYOPENGL_PLATFORM"] = "egl"
        _chosen = "egl"
        return _chosen
    osmesa_reason = _probe_osmesa()
    if osmesa_reason is None:
        os.environ["PYOPENGL_PLATFORM"] = "osmesa"
        _chosen = "osmesa"
        return _chosen
    raise RenderError(
        "no OpenGL for offscreen rendering: expected Mesa EGL (or OSMesa) without a display; "
        f"EGL: {egl_reason}; OSMesa: {osmesa_reason}. "
        f"On Debian/Ubuntu: apt-get install {' '.join(GL_PACKAGES)}"
    )


def import_pyrender():  # -> module
    """Set up headless GL (:func:`ensure_gl`) and return the imported ``pyrender`` module."""
    platform = ensure_gl()
    try:
        import pyrender
    except Exception as e:  # PyOpenGL raises assorted errors when a platform library is missing
        raise RenderError(
            f"pyrender could not be imported with PYOPENGL_PLATFORM={platform!r}: {e}"
        ) from e
    return pyrender
