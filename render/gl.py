"""Headless OpenGL platform selection for pyrender.

PyOpenGL fixes its platform (GLX, EGL, OSMesa) when ``OpenGL`` is first imported, from
the environment variable ``PYOPENGL_PLATFORM``.  Without the variable on a machine with
no X display, pyrender fails with ``NoSuchDisplayException``.  :func:`setup_headless_gl`
chooses a platform that works *before* OpenGL is imported and exports it:

1. a ``PYOPENGL_PLATFORM`` already set by the user is respected as it is;
2. otherwise ``egl`` (NVIDIA's EGL or Mesa's llvmpipe software rasteriser);
3. otherwise ``osmesa`` when ``libOSMesa`` is installed and PyOpenGL >= 3.1.10
   (older PyOpenGL lacks ``OSMesaCreateContextAttribs``, which pyrender needs).

Each candidate is probed by creating a tiny OpenGL 3.3+ context in a short-lived
subprocess (the platform of this process cannot be changed once chosen, and a failed
EGL initialisation must not poison it).  The probe uses PyOpenGL alone (about 0.2 s);
its answer is cached in the process, and the chosen value is exported in
``os.environ`` so that worker processes started afterwards inherit it without probing.

When nothing works a single :class:`RuntimeError` says what to install.
"""

from __future__ import annotations

import ctypes.util
import logging
import os
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple

__all__ = ["GLPlatform", "setup_headless_gl", "probe_platform", "INSTALL_HINT"]

log = logging.getLogger(__name__)

#: Platforms pyrender's OffscreenRenderer can drive without a display, in order of preference.
CANDIDATES: Tuple[str, ...] = ("egl", "osmesa")

#: Minimum PyOpenGL version with the OSMesa entry points pyrender uses.
OSMESA_MIN_PYOPENGL = (3, 1, 10)

INSTALL_HINT = (
    "Install headless OpenGL: on Debian/Ubuntu `apt-get install libegl1 libegl-mesa0 "
    "libgl1-mesa-dri` (Mesa EGL, software rendering with llvmpipe; NVIDIA drivers provide "
    "EGL too), or `apt-get install libosmesa6` together with `pip install 'PyOpenGL>=3.1.10'` "
    "for OSMesa. To force a platform set PYOPENGL_PLATFORM=egl or PYOPENGL_PLATFORM=osmesa "
    "before Python imports OpenGL."
)

_PROBE_TIMEOUT_S = 60.0

# The probe: create a context like pyrender does (EGL device display or OSMesa core
# profile), make it current, and print the renderer string.
_PROBE_EGL = r"""
import ctypes, os
os.environ.pop("DISPLAY", None)
import OpenGL.platform
plugin = OpenGL.platform.PlatformPlugin.by_name("egl")
impl = plugin.load()()
impl.install(vars(OpenGL.platform))
from OpenGL import EGL as egl
from OpenGL import arrays
def _fn(name, res, *args):
    addr = egl.eglGetProcAddress(name)
    if addr is None:
        return None
    proto = ctypes.CFUNCTYPE(res)
    proto.argtypes = args
    return proto(addr)
from OpenGL._opaque import opaque_pointer_cls
Dev = opaque_pointer_cls("EGLDeviceEXT")
query = _fn("eglQueryDevicesEXT", egl.EGLBoolean)
get_disp = _fn("eglGetPlatformDisplayEXT", egl.EGLDisplay)
index = int(os.environ.get("EGL_DEVICE_ID", "0"))
if query is None:
    if index != 0:
        raise SystemExit("eglQueryDevicesEXT missing; cannot select EGL_DEVICE_ID=%d" % index)
    dpy = egl.eglGetDisplay(egl.EGL_DEFAULT_DISPLAY)
else:
    n = egl.EGLint()
    if not query(0, None, ctypes.pointer(n)) or n.value < 1:
        raise SystemExit("no EGL devices")
    devs = (Dev * n.value)()
    query(n.value, devs, ctypes.pointer(n))
    if index >= n.value:
        raise SystemExit("EGL_DEVICE_ID=%d but only %d EGL devices" % (index, n.value))
    dpy = get_disp(0x313F, devs[index], None)
major, minor = ctypes.c_long(), ctypes.c_long()
if not egl.eglInitialize(dpy, major, minor):
    raise SystemExit("eglInitialize failed")
cfg_attr = arrays.GLintArray.asArray([
    egl.EGL_SURFACE_TYPE, egl.EGL_PBUFFER_BIT, egl.EGL_BLUE_SIZE, 8, egl.EGL_RED_SIZE, 8,
    egl.EGL_GREEN_SIZE, 8, egl.EGL_DEPTH_SIZE, 24, egl.EGL_COLOR_BUFFER_TYPE, egl.EGL_RGB_BUFFER,
    egl.EGL_RENDERABLE_TYPE, egl.EGL_OPENGL_BIT, egl.EGL_CONFORMANT, egl.EGL_OPENGL_BIT,
    egl.EGL_NONE])
ctx_attr = arrays.GLintArray.asArray([
    egl.EGL_CONTEXT_MAJOR_VERSION, 4, egl.EGL_CONTEXT_MINOR_VERSION, 1,
    egl.EGL_CONTEXT_OPENGL_PROFILE_MASK, egl.EGL_CONTEXT_OPENGL_CORE_PROFILE_BIT, egl.EGL_NONE])
configs = (egl.EGLConfig * 1)()
num = ctypes.c_long()
if not egl.eglChooseConfig(dpy, cfg_attr, configs, 1, num) or num.value < 1:
    raise SystemExit("eglChooseConfig found no RGB/depth-24 pbuffer config")
if not egl.eglBindAPI(egl.EGL_OPENGL_API):
    raise SystemExit("eglBindAPI(EGL_OPENGL_API) failed")
ctx = egl.eglCreateContext(dpy, configs[0], egl.EGL_NO_CONTEXT, ctx_attr)
if not ctx:
    raise SystemExit("eglCreateContext (OpenGL 4.1 core) failed")
if not egl.eglMakeCurrent(dpy, egl.EGL_NO_SURFACE, egl.EGL_NO_SURFACE, ctx):
    raise SystemExit("eglMakeCurrent failed")
from OpenGL import GL
print("RENDERER=" + GL.glGetString(GL.GL_RENDERER).decode("utf-8", "replace"))
print("VERSION=" + GL.glGetString(GL.GL_VERSION).decode("utf-8", "replace"))
egl.eglDestroyContext(dpy, ctx)
egl.eglTerminate(dpy)
"""

_PROBE_OSMESA = r"""
from OpenGL import arrays
from OpenGL import GL
from OpenGL.osmesa import (OSMesaCreateContextAttribs, OSMesaMakeCurrent, OSMesaDestroyContext,
    OSMESA_FORMAT, OSMESA_RGBA, OSMESA_PROFILE, OSMESA_CORE_PROFILE,
    OSMESA_CONTEXT_MAJOR_VERSION, OSMESA_CONTEXT_MINOR_VERSION, OSMESA_DEPTH_BITS)
attrs = arrays.GLintArray.asArray([OSMESA_FORMAT, OSMESA_RGBA, OSMESA_DEPTH_BITS, 24,
    OSMESA_PROFILE, OSMESA_CORE_PROFILE, OSMESA_CONTEXT_MAJOR_VERSION, 3,
    OSMESA_CONTEXT_MINOR_VERSION, 3, 0])
ctx = OSMesaCreateContextAttribs(attrs, None)
if not ctx:
    raise SystemExit("OSMesaCreateContextAttribs (OpenGL 3.3 core) failed")
buf = arrays.GLubyteArray.zeros((8, 8, 4))
if not OSMesaMakeCurrent(ctx, buf, GL.GL_UNSIGNED_BYTE, 8, 8):
    raise SystemExit("OSMesaMakeCurrent failed")
print("RENDERER=" + GL.glGetString(GL.GL_RENDERER).decode("utf-8", "replace"))
print("VERSION=" + GL.glGetString(GL.GL_VERSION).decode("utf-8", "replace"))
OSMesaDestroyContext(ctx)
"""

_PROBES = {"egl": _PROBE_EGL, "osmesa": _PROBE_OSMESA}


@dataclass(frozen=True)
class GLPlatform:
    """The outcome of :func:`setup_headless_gl`.

    Attributes
    ----------
    name : str
        The value of ``PYOPENGL_PLATFORM`` in use (``'egl'``, ``'osmesa'``, ...).
    source : {'user', 'probe'}
        ``'user'`` when ``PYOPENGL_PLATFORM`` was set before the call.
    renderer : str or None
        ``GL_RENDERER`` reported by the probe (``None`` for a user-chosen platform).
    version : str or None
        ``GL_VERSION`` reported by the probe.
    tried : dict
        Candidate -> reason it was rejected (empty when the first candidate worked).
    """

    name: str
    source: str
    renderer: Optional[str] = None
    version: Optional[str] = None
    tried: Dict[str, str] = field(default_factory=dict)


_lock = threading.Lock()
_cached: Optional[GLPlatform] = None
_probe_cache: Dict[str, Tuple[bool, str, Optional[str], Optional[str]]] = {}


def _pyopengl_version() -> Optional[Tuple[int, ...]]:
    try:
        from importlib.metadata import version
        text = version("PyOpenGL")
    except Exception:  # not installed or broken metadata
        return None
    parts = []
    for p in text.split("."):
        digits = "".join(ch for ch in p if ch.isdigit())
        if not digits:
            break
        parts.append(int(digits))
    return tuple(parts)


def _library_present(platform: str) -> Tuple[bool, str]:
    """Cheap pre-check that the shared libraries of a platform can be found."""
    if platform == "egl":
        if ctypes.util.find_library("EGL") is None:
            return False, "libEGL not found (apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri)"
        return True, ""
    if platform == "osmesa":
        if ctypes.util.find_library("OSMesa") is None:
            return False, "libOSMesa not found (apt-get install libosmesa6)"
        ver = _pyopengl_version()
        if ver is None:
            return False, "PyOpenGL is not installed"
        if ver < OSMESA_MIN_PYOPENGL:
            return False, ("PyOpenGL %s lacks OSMesaCreateContextAttribs; OSMesa needs "
                           "PyOpenGL>=3.1.10" % ".".join(map(str, ver)))
        return True, ""
    return False, f"unknown platform {platform!r}"


def probe_platform(platform: str, timeout: float = _PROBE_TIMEOUT_S
                   ) -> Tuple[bool, str, Optional[str], Optional[str]]:
    """Try to create an OpenGL context on ``platform`` in a subprocess.

    Parameters
    ----------
    platform : {'egl', 'osmesa'}
    timeout : float
        Seconds before the probe counts as failed.

    Returns
    -------
    ok : bool
    reason : str
        Why it failed ('' on success).
    renderer, version : str or None
        ``GL_RENDERER`` / ``GL_VERSION`` of the probed context.
    """
    if platform not in _PROBES:
        raise ValueError(f"cannot probe platform {platform!r}; known: {sorted(_PROBES)}")
    if platform in _probe_cache:
        return _probe_cache[platform]
    ok, reason = _library_present(platform)
    renderer = version = None
    if ok:
        env = dict(os.environ, PYOPENGL_PLATFORM=platform)
        try:
            proc = subprocess.run([sys.executable, "-c", _PROBES[platform]], env=env,
                                  capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            ok, reason = False, f"context creation did not finish within {timeout:.0f} s"
        except OSError as exc:
            ok, reason = False, f"could not start the probe subprocess: {exc}"
        else:
            for line in proc.stdout.splitlines():
                if line.startswith("RENDERER="):
                    renderer = line[len("RENDERER="):]
                elif line.startswith("VERSION="):
                    version = line[len("VERSION="):]
            if proc.returncode != 0 or renderer is None:
                ok = False
                lines = (proc.stderr.strip() or proc.stdout.strip()).splitlines()
                reason = lines[-1] if lines else f"probe exited with status {proc.returncode}"
    result = (ok, reason, renderer, version)
    _probe_cache[platform] = result
    return result


def _preload_conflicting_modules() -> None:
    """Import modules that crash when first loaded after a GL context exists.

    Measured here (triton 3.8.0, the one torch 2.14.1 pulls in, Mesa 22.3 EGL): ``import
    triton`` after pyrender has created an EGL context segfaults the process, and timm
    imports triton. Importing it before any context exists is safe (~0.2 s), so a process
    that renders and later trains or predicts does not die.
    """
    if "triton" in sys.modules:
        return
    try:
        import importlib.util

        if importlib.util.find_spec("triton") is None:
            return
        import triton  # noqa: F401
    except Exception as exc:  # a broken triton must not stop rendering
        log.debug("could not pre-import triton: %s", exc)


def setup_headless_gl(candidates: Tuple[str, ...] = CANDIDATES) -> GLPlatform:
    """Choose and export a headless OpenGL platform before pyrender/OpenGL is imported.

    Call it at the top of a process (or worker) that renders, before ``import pyrender``.
    Safe to call many times: the answer is cached.

    Parameters
    ----------
    candidates : tuple of str
        Platforms to try in order when ``PYOPENGL_PLATFORM`` is not set.

    Returns
    -------
    GLPlatform

    Raises
    ------
    RuntimeError
        When ``OpenGL`` was already imported without ``PYOPENGL_PLATFORM`` (its platform is
        then fixed to the default, which needs a display), or when no candidate works; the
        message says what to install.
    """
    global _cached
    with _lock:
        _preload_conflicting_modules()
        user = os.environ.get("PYOPENGL_PLATFORM", "").strip()
        if _cached is not None and (not user or user == _cached.name):
            return _cached
        if user:
            _cached = GLPlatform(name=user, source="user")
            log.debug("using PYOPENGL_PLATFORM=%s set by the user", user)
            return _cached
        if "OpenGL" in sys.modules:
            raise RuntimeError(
                "setup_headless_gl() must run before OpenGL (or pyrender) is imported: OpenGL "
                "is already loaded with its default platform, which needs an X display. Call "
                "render.gl.setup_headless_gl() first or set PYOPENGL_PLATFORM=egl before "
                "starting Python.")
        tried: Dict[str, str] = {}
        for name in candidates:
            ok, reason, renderer, version = probe_platform(name)
            if ok:
                os.environ["PYOPENGL_PLATFORM"] = name
                _cached = GLPlatform(name=name, source="probe", renderer=renderer,
                                     version=version, tried=dict(tried))
                log.info("headless OpenGL: %s (%s, %s)", name, renderer, version)
                return _cached
            tried[name] = reason
            log.debug("OpenGL platform %s rejected: %s", name, reason)
        details = "; ".join(f"{k}: {v}" for k, v in tried.items()) or "no candidates given"
        raise RuntimeError(f"no headless OpenGL platform works ({details}). {INSTALL_HINT}")


def _reset_cache_for_tests() -> None:
    """Forget cached answers (tests only)."""
    global _cached
    with _lock:
        _cached = None
        _probe_cache.clear()
