"""RGB views with pyrender, aligned pixel for pixel with the ray caster.

All pyrender specifics live here (plus mesh/material conversion in
:mod:`render.materials`).  One :class:`RGBRenderer` per worker process holds the
OpenGL context; it is created lazily, reused across samples and resolutions (the
offscreen viewport is resized, never recreated) and closed with :meth:`RGBRenderer.close`
or a ``with`` block.

Each view takes two passes over the same uploaded geometry:

* a colour pass, anti-aliased as :attr:`SceneOptions.antialias` says: ``'ssaa2'``
  renders 2W x 2H pixels without multisampling and averages each 2 x 2 block, ``'msaa4'``
  renders W x H with pyrender's 4x MSAA, ``'auto'`` (the default) is the cheaper of the two
  for the mesh's triangle count and W x H
  (:func:`render.scene_options.resolve_antialias`); both give ``rgb`` and the coverage
  ``mask`` (the alpha channel, 0..255; 64/128/191 are partial coverage). Only the colour
  buffer is read back (pyrender also reads and linearises the depth buffer, unused here);
* a single-sample depth pass (pyrender's segmentation pass, which disables
  multisampling) giving ``depth`` sampled at pixel **centres** -- the same rays as
  :meth:`render.camera.Camera.rays`, so ``depth > 0`` equals the ray caster's hit mask.

The near/far planes sent to OpenGL are tightened to the mesh's depth range (within the
camera's own ``znear``/``zfar``), which changes nothing visible but makes the 24-bit depth
buffer precise.  pyrender linearises every depth buffer with the perspective formula; for
orthographic cameras the value is re-linearised here (``d = n + w (f - n)``).
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import tempfile
from dataclasses import replace
from typing import Any, Dict, Optional, Tuple

import numpy as np

from .camera import Camera, look_at
from .gl import setup_headless_gl
from .materials import build_pyrender_meshes, srgb_to_shader_linear
from .rgb_base import MeshCache, RGBResult, check_view_args, scene_lights
from .scene_options import (DEFAULT_RANGES, SceneOptions, kelvin_to_rgb, resolve_antialias,
                            sample_scene_options)

log = logging.getLogger(__name__)

__all__ = ["SceneOptions", "sample_scene_options", "RGBRenderer", "RGBResult", "kelvin_to_rgb",
           "pyrender_camera", "DEFAULT_RANGES"]


def _pyrender():
    """Import pyrender after choosing the headless OpenGL platform."""
    setup_headless_gl()
    import pyrender

    return pyrender


_scene_class: Dict[str, type] = {}


def _ordered_scene_class():
    """A ``pyrender.Scene`` that hands its lights and meshes to the renderer in the order
    they were added.

    pyrender keeps nodes in sets, so its renderer visits lights (and meshes) in the order of
    their hashes, i.e. of their memory addresses, which change from process to process and
    from render to render. The fragment shader adds the lights' contributions up in that
    order, and float addition is not associative: a pixel whose colour lies within an ulp of
    a rounding boundary of the 8-bit output then flips by 1 from run to run (measured: one
    channel of one pixel in ~40 % of the runs of a 60-sample generation). Visiting the nodes
    in insertion order makes the summation order a function of the
    :class:`SceneOptions` alone.
    """
    cls = _scene_class.get("cls")
    if cls is not None:
        return cls
    pyrender = _pyrender()

    class OrderedScene(pyrender.Scene):
        def __init__(self, *args, **kwargs):
            self._rank: Dict[Any, int] = {}
            super().__init__(*args, **kwargs)

        def add_node(self, node, parent_node=None):
            self._rank.setdefault(node, len(self._rank))
            return super().add_node(node, parent_node)

        def _ordered(self, nodes) -> list:
            return sorted(nodes, key=self._rank.__getitem__)

        @property
        def mesh_nodes(self):
            return self._ordered(super().mesh_nodes)

        @property
        def light_nodes(self):
            return self._ordered(super().light_nodes)

    _scene_class["cls"] = OrderedScene
    return OrderedScene


# ---------------------------------------------------------------------------- camera
def pyrender_camera(camera: Camera, znear: Optional[float] = None, zfar: Optional[float] = None):
    """The pyrender camera of a :class:`Camera` (optionally with other clip planes).

    Perspective: ``PerspectiveCamera(yfov, aspectRatio=W / H)``; orthographic:
    ``OrthographicCamera(xmag, ymag)``.  The pose is the camera's ``pose`` (camera-to-world,
    looking down -Z) and goes on the scene node.
    """
    pyrender = _pyrender()
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be a render.Camera, got {type(camera).__name__}")
    n = camera.znear if znear is None else float(znear)
    f = camera.zfar if zfar is None else float(zfar)
    if camera.is_orthographic:
        return pyrender.OrthographicCamera(xmag=camera.xmag, ymag=camera.ymag, znear=n, zfar=f)
    return pyrender.PerspectiveCamera(yfov=camera.yfov, aspectRatio=camera.width / camera.height,
                                      znear=n, zfar=f)


def _clip_range(bounds: np.ndarray, camera: Camera) -> Tuple[float, float]:
    """Tight near/far planes around the camera-space depth range of an AABB."""
    lo, hi = bounds
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    d = -camera.world_to_camera(corners)[:, 2]
    dmin, dmax = float(d.min()), float(d.max())
    pad = 1e-3 * max(dmax - dmin, 1e-6) + 1e-6 * max(abs(dmax), 1.0)
    near = max(camera.znear, dmin - pad)
    far = min(camera.zfar, dmax + pad)
    if not far > near:  # the mesh lies outside the camera's clip range: nothing is visible
        return camera.znear, camera.zfar
    return near, far


# ---------------------------------------------------------------------------- shaders
_NORMAL_LINE = "vec3 n = normalize(get_normal());"
_NORMAL_PATCH = (_NORMAL_LINE +
                 "\n    if (dot(n, cam_pos - frag_position) < 0.0) { n = -n; }"
                 "  // thickgen: two-sided lighting")


_SRGB_LINE = ("vec3 lin_out = mix( srgb.xyz/vec3(12.92), pow((srgb.xyz+vec3(0.055))/vec3(1.055),"
              "vec3(2.4)), b_less );")
_SRGB_PATCH = "vec3 lin_out = pow(srgb.xyz, vec3(2.2));  // thickgen: inverse of the output pow(1/2.2)"


#: Loops of mesh.frag over light kinds RGBRenderer never adds (it adds directional lights
#: only, so pyrender sets their counts to 0).
_UNUSED_LIGHT_LOOPS = ("for (int i = 0; i < n_point_lights; i++)",
                       "for (int i = 0; i < n_spot_lights; i++)")


def _drop_block(text: str, header: str) -> Optional[str]:
    """``text`` without the statement ``header { ... }`` (braces matched), or None when
    ``header`` is not there once."""
    if text.count(header) != 1:
        return None
    start = text.index(header)
    i = text.find("{", start + len(header))
    if i < 0 or text[start + len(header):i].strip():
        return None
    depth = 0
    for j in range(i, len(text)):
        depth += {"{": 1, "}": -1}.get(text[j], 0)
        if depth == 0:
            return text[:start] + "// thickgen: unused light loop removed" + text[j + 1:]
    return None


_shader_dir_cache: Dict[str, Optional[str]] = {}


def _patched_shader_dir() -> Optional[str]:
    """A copy of pyrender's shaders with mesh.frag patched (None if pyrender changed).

    Three changes: normals are turned towards the viewer (two-sided lighting of open
    surfaces and flipped faces); textures are decoded with ``pow(t, 2.2)``, the exact
    inverse of pyrender's output encoding ``pow(c, 1/2.2)``, so that a texel under unit
    white light shows its own value (pyrender decodes with the sRGB curve, which darkens
    dark texels by up to ~6/255); and the loops over point and spot lights are removed.
    :class:`RGBRenderer` adds directional lights only, so those loops run zero times and
    removing them changes no output byte -- but on llvmpipe, whose shading cost grows ~3.6x
    under 4x MSAA (as if it shaded every sample), the two empty loops cost about half of the
    colour pass
    (measured: 188 -> 100 ms per 256^2 view of a 262k-face mesh, 19 -> 11 ms on 16k faces,
    the same bytes on every view compared).

    The folder is named after a digest of its contents in the temp directory, written once
    (atomically) and shared by all processes; nothing is left per renderer.
    """
    if "dir" in _shader_dir_cache:
        d = _shader_dir_cache["dir"]
        if d is None or os.path.isdir(d):
            return d
    pyrender = _pyrender()
    src = os.path.join(os.path.dirname(pyrender.__file__), "shaders")
    with open(os.path.join(src, "mesh.frag")) as fh:
        text = fh.read()
    if _NORMAL_LINE not in text or _SRGB_LINE not in text:
        log.warning("pyrender's mesh.frag changed; using it unpatched (one-sided lighting)")
        _shader_dir_cache["dir"] = None
        return None
    text = text.replace(_NORMAL_LINE, _NORMAL_PATCH, 1).replace(_SRGB_LINE, _SRGB_PATCH, 1)
    for header in _UNUSED_LIGHT_LOOPS:
        dropped = _drop_block(text, header)
        if dropped is None:
            log.warning("pyrender's mesh.frag changed; keeping its loop %r (slower)", header)
        else:
            text = dropped
    files = {}
    for name in sorted(os.listdir(src)):
        with open(os.path.join(src, name), "rb") as fh:
            files[name] = fh.read()
    files["mesh.frag"] = text.encode()
    digest = hashlib.sha1(b"".join(k.encode() + v for k, v in files.items())).hexdigest()[:16]
    out = os.path.join(tempfile.gettempdir(), f"thickgen-shaders-{digest}")
    if not os.path.isfile(os.path.join(out, "mesh.frag")):
        tmp = tempfile.mkdtemp(prefix=f"thickgen-shaders-{digest}.", dir=tempfile.gettempdir())
        for name, data in files.items():
            with open(os.path.join(tmp, name), "wb") as fh:
                fh.write(data)
        os.chmod(tmp, 0o755)  # shared by every user's processes
        try:
            os.rename(tmp, out)
        except OSError:  # another process was faster
            shutil.rmtree(tmp, ignore_errors=True)
    _shader_dir_cache["dir"] = out
    return out


# ---------------------------------------------------------------------------- renderer
_live_contexts = [0]  # OffscreenRenderers alive in this process
_gl_pid = [None]  # the process that created a GL context (its driver's threads live there)


def gl_started_in_process() -> bool:
    """Whether this process has created a GL context (an ``RGBRenderer`` rendered here).

    Mesa's llvmpipe keeps rasteriser threads for the rest of the process; a ``fork`` copies
    only the calling thread, so a forked child's first render would wait forever on a thread
    that does not exist in it. Process pools use this to start fresh interpreters instead."""
    return _gl_pid[0] == os.getpid()


def _delete_offscreen(offscreen) -> None:
    """Free an OffscreenRenderer without breaking the other renderers of the process.

    pyrender's ``EGLPlatform.delete_context`` calls ``eglTerminate`` on the display, which
    EGL shares between all contexts of a device: any other live renderer would then fail
    with ``EGL_BAD_DISPLAY``.  Here the display is terminated only with the last context.
    """
    platform = offscreen._platform
    _live_contexts[0] = max(0, _live_contexts[0] - 1)
    if platform is None:
        return
    platform.make_current()
    offscreen._renderer.delete()
    display = getattr(platform, "_egl_display", None)
    if display is not None:
        from OpenGL import EGL

        EGL.eglMakeCurrent(display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)
        if platform._egl_context is not None:
            EGL.eglDestroyContext(display, platform._egl_context)
            platform._egl_context = None
        if _live_contexts[0] == 0:
            EGL.eglTerminate(display)
        platform._egl_display = None
    else:
        platform.delete_context()
    offscreen._renderer = None
    offscreen._platform = None


#: Samples of pyrender's multisampled main framebuffer (hard-coded in
#: ``Renderer._configure_main_framebuffer``).
PYRENDER_MSAA_SAMPLES = 4


def _install_framebuffer_hooks(renderer) -> None:
    """Two per-instance hooks on the ``pyrender.Renderer`` of an :class:`RGBRenderer`.

    * ``renderer._thickgen_samples`` (set before each render) is the sample count of the
      main framebuffer: pyrender's is always 4; 0 (no multisampling, for ``'ssaa2'``)
      re-specifies the storage of its two multisampled renderbuffers after pyrender has
      configured them (the framebuffer keeps its attachments).
    * The colour pass reads the colour buffer only: pyrender's ``_read_main_framebuffer``
      also blits, reads and linearises the depth buffer, which the colour pass discards
      (``SEG`` and depth-only passes keep pyrender's own read).
    """
    from OpenGL import GL
    from pyrender.constants import RenderFlags

    cls = type(renderer)
    renderer._thickgen_samples = PYRENDER_MSAA_SAMPLES
    renderer._thickgen_fb = (None, PYRENDER_MSAA_SAMPLES)  # (framebuffer, dims), samples

    def configure_main_framebuffer():
        cls._configure_main_framebuffer(renderer)
        fb = (renderer._main_fb_ms, renderer._main_fb_dims)
        have = renderer._thickgen_fb[1] if renderer._thickgen_fb[0] == fb else PYRENDER_MSAA_SAMPLES
        want = renderer._thickgen_samples
        if have != want:
            w, h = renderer._main_fb_dims
            for rb, fmt in ((renderer._main_cb_ms, GL.GL_RGBA),
                            (renderer._main_db_ms, GL.GL_DEPTH_COMPONENT24)):
                GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, rb)
                GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, want, fmt, w, h)
        renderer._thickgen_fb = (fb, want)

    def read_main_framebuffer(scene, flags):
        if flags & (RenderFlags.SEG | RenderFlags.DEPTH_ONLY) or not flags & RenderFlags.RGBA:
            return cls._read_main_framebuffer(renderer, scene, flags)
        w, h = renderer._main_fb_dims
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, renderer._main_fb_ms)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, renderer._main_fb)
        GL.glBlitFramebuffer(0, 0, w, h, 0, 0, w, h, GL.GL_COLOR_BUFFER_BIT, GL.GL_LINEAR)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, renderer._main_fb)
        buf = GL.glReadPixels(0, 0, w, h, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE)
        return np.flip(np.frombuffer(buf, dtype=np.uint8).reshape(h, w, 4), axis=0), None

    renderer._configure_main_framebuffer = configure_main_framebuffer
    renderer._read_main_framebuffer = read_main_framebuffer


def _box_average(color: np.ndarray, s: int) -> np.ndarray:
    """(s H, s W, C) uint8 -> (H, W, C) uint8: the mean of each s x s block, rounded half up
    (for s = 2 a coverage mask of 0/255 sub-samples becomes 0, 64, 128, 191 or 255, the levels
    of 4x MSAA). A sum of s * s strided views in uint16 (5x faster than a reduction over
    the block axes at 512^2)."""
    c = np.asarray(color, dtype=np.uint16)
    total = sum(c[i::s, j::s] for i in range(s) for j in range(s))
    total += (s * s) // 2
    total //= s * s
    return total.astype(np.uint8)


class _CacheEntry:
    __slots__ = ("color_mesh", "depth_mesh", "bounds", "looks", "n_faces")

    def __init__(self, color_mesh, depth_mesh, bounds, looks, n_faces):
        self.color_mesh, self.depth_mesh = color_mesh, depth_mesh
        self.bounds, self.looks, self.n_faces = bounds, looks, n_faces


def _set_material_factors(entry: _CacheEntry, options: SceneOptions) -> None:
    """Per-view material uniforms of cached meshes: roughness, metallic, palette colour."""
    palette = np.append(srgb_to_shader_linear(options.palette_color), 1.0)
    for prim, look in zip(entry.color_mesh.primitives, entry.looks):
        mat = prim.material
        mat.roughnessFactor = options.roughness
        mat.metallicFactor = options.metallic
        if look.origin == "palette":
            mat.baseColorFactor = palette


class RGBRenderer:
    """A reusable pyrender offscreen renderer (one per process; not thread-safe).

    The OpenGL context is created on the first :meth:`render`; the viewport is resized
    for every camera.  The uploaded geometry of the last ``cache_size`` meshes is kept, so
    several views of one mesh upload it once.

    Parameters
    ----------
    cache_size : int
        Meshes whose GPU buffers are kept between renders (>= 1).

    Examples
    --------
    >>> with RGBRenderer() as r:                                  # doctest: +SKIP
    ...     res = r.render(mesh, camera, SceneOptions())
    """

    #: On OSMesa (Mesa 22.3 llvmpipe) every draw leaks ~3 MB inside Mesa, in stock pyrender
    #: as here; deleting the context frees it, so an OSMesa context is recreated after this
    #: many renders (costs one context + shader compilation, ~20 ms per view amortised).
    OSMESA_RECYCLE = 50

    backend = "pyrender"

    def __init__(self, cache_size: int = 2):
        self._cache = MeshCache(cache_size)
        self.cache_size = self._cache.size
        self._since_create = 0
        self._offscreen = None
        self._platform = None
        self._pid = os.getpid()
        self.renders = 0

    # -------------------------------------------------------------- lifecycle
    @property
    def platform(self) -> Optional[str]:
        """The OpenGL platform in use, or None before the first render."""
        return self._platform

    def _recycle_if_needed(self) -> None:
        if (self._offscreen is not None and self._platform == "osmesa"
                and self._since_create >= self.OSMESA_RECYCLE):
            log.debug("recreating the OSMesa context after %d renders", self._since_create)
            self._cache.clear()  # buffers belong to the old context
            _delete_offscreen(self._offscreen)
            self._offscreen = None

    def _ensure(self, width: int, height: int):
        if self._offscreen is not None and self._pid != os.getpid():
            # forked child: the parent's context is not ours to use or free
            self._offscreen = None
            self._cache.clear()
            self._pid = os.getpid()
        if self._offscreen is None:
            self._since_create = 0
            self._platform = setup_headless_gl().name
            pyrender = _pyrender()
            from pyrender.shader_program import ShaderProgramCache

            self._offscreen = pyrender.OffscreenRenderer(width, height)
            _live_contexts[0] += 1
            _gl_pid[0] = os.getpid()
            if self._platform == "osmesa":
                # pyrender renders OSMesa into the window buffer (RGB only, no MSAA, a new
                # context per size); Mesa supports framebuffer objects, so use them.
                self._offscreen._platform.supports_framebuffers = lambda: True
            shader_dir = _patched_shader_dir()
            if shader_dir is not None:
                self._offscreen._renderer._program_cache = ShaderProgramCache(shader_dir)
            _install_framebuffer_hooks(self._offscreen._renderer)
            log.debug("created pyrender OffscreenRenderer (%s)", self._platform)
        self._offscreen.viewport_width = width
        self._offscreen.viewport_height = height
        return self._offscreen

    def close(self) -> None:
        """Free the OpenGL context and the uploaded meshes (safe to call twice)."""
        self._cache.clear()
        if self._offscreen is not None and self._pid == os.getpid():
            try:
                _delete_offscreen(self._offscreen)
            except Exception as exc:  # the context may already be gone at exit
                log.debug("error while deleting the renderer: %s", exc)
        self._offscreen = None

    def __enter__(self) -> "RGBRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # -------------------------------------------------------------- meshes
    def _meshes(self, mesh, options: SceneOptions) -> _CacheEntry:
        def build(parts, source_color):
            color_mesh, depth_mesh, looks = build_pyrender_meshes(
                parts, source_color, options.palette_color, two_sided=options.two_sided,
                shading=options.shading, roughness=options.roughness, metallic=options.metallic)
            lo = np.min([p.bounds[0] for p in parts], axis=0)
            hi = np.max([p.bounds[1] for p in parts], axis=0)
            n_faces = sum(len(p.faces) for p in parts)  # input triangles ('auto' antialias)
            return _CacheEntry(color_mesh, depth_mesh, np.stack([lo, hi]), looks, n_faces)

        entry, _ = self._cache.get(mesh, options.geometry_key(), build)
        _set_material_factors(entry, options)
        return entry

    # -------------------------------------------------------------- render
    def render(self, mesh, camera: Camera, options: Optional[SceneOptions] = None,
               depth: bool = True) -> RGBResult:
        """Render one view.

        Parameters
        ----------
        mesh : trimesh.Trimesh, list of trimesh.Trimesh, trimesh.Scene, or an object with
            ``.mesh`` (and optionally ``.color``), e.g. ``Solid`` or ``LoadedMesh``.
        camera : Camera
        options : SceneOptions, optional
            Defaults to ``SceneOptions()`` (white background, soft key + fill light).
        depth : bool
            Also run the single-sample depth pass (``RGBResult.depth``). Without it the view
            costs about 40 % less on llvmpipe and ``depth`` is None.

        Returns
        -------
        RGBResult
        """
        want_depth = bool(depth)
        pyrender = _pyrender()
        options = check_view_args(camera, options)
        from pyrender.constants import MAX_N_LIGHTS

        n_lights = sum(1 for x in options.light_intensities if x > 0)
        if n_lights > MAX_N_LIGHTS:
            # pyrender would silently drop all but MAX_N_LIGHTS of them, chosen by set order
            raise ValueError(f"pyrender draws at most {MAX_N_LIGHTS} directional lights, "
                             f"got {n_lights} (SceneOptions.light_intensities > 0)")
        W, H = camera.width, camera.height
        self._recycle_if_needed()
        entry = self._meshes(mesh, options)
        if options.antialias == "auto":  # the result records the mode it was rendered with
            options = replace(options, antialias=resolve_antialias(
                options.antialias, entry.n_faces, W, H))
        ss = 2 if options.antialias == "ssaa2" else 1
        r = self._ensure(W * ss, H * ss)

        near, far = _clip_range(entry.bounds, camera)
        gains = np.asarray(options.color_gains) * options.exposure
        bg = options.background
        bg_rgba = (0.0, 0.0, 0.0, 0.0) if bg is None else (*bg, 0.0)
        scene = _ordered_scene_class()(bg_color=bg_rgba,
                                       ambient_light=np.clip(options.ambient * gains, 0, None))
        color_node = scene.add(entry.color_mesh)
        depth_node = scene.add(entry.depth_mesh)
        scene.add(pyrender_camera(camera, near, far), pose=np.asarray(camera.pose))
        for towards, color, inten in scene_lights(options, camera):
            scale = float(color.max())
            light = pyrender.DirectionalLight(color=color / scale, intensity=inten * scale)
            scene.add(light, pose=look_at(towards, (0.0, 0.0, 0.0)))

        entry.depth_mesh.is_visible = False
        entry.color_mesh.is_visible = True
        r._renderer._thickgen_samples = 0 if ss > 1 else PYRENDER_MSAA_SAMPLES
        color, _ = r.render(scene, pyrender.RenderFlags.RGBA)
        if ss > 1:
            color = _box_average(color, ss)
        depth = None
        if want_depth:
            r._renderer._thickgen_samples = PYRENDER_MSAA_SAMPLES
            r.viewport_width, r.viewport_height = W, H
            entry.depth_mesh.is_visible = True
            _, depth = r.render(scene, pyrender.RenderFlags.SEG,
                                seg_node_map={depth_node: (255, 255, 255)})
            entry.depth_mesh.is_visible = False
        scene.remove_node(color_node)
        scene.remove_node(depth_node)
        self.renders += 1
        self._since_create += 1

        if depth is not None:
            depth = np.array(depth, dtype=np.float32)
            if camera.is_orthographic:
                depth = _relinearise_ortho(depth, near, far)
        color = np.asarray(color)
        mask = np.ascontiguousarray(color[..., 3])
        rgb = np.ascontiguousarray(color[..., :3])
        if bg is None:
            a = mask.astype(np.float32)
            with np.errstate(divide="ignore", invalid="ignore"):
                straight = np.where(a[..., None] > 0, rgb * (255.0 / a[..., None]), 0.0)
            rgb = np.clip(np.round(straight), 0, 255).astype(np.uint8)
        return RGBResult(rgb=rgb, mask=mask, depth=depth, camera=camera, options=options,
                         platform=self._platform or "", backend=self.backend)


def _relinearise_ortho(depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """Undo pyrender's perspective linearisation and apply the orthographic one.

    pyrender returns ``D = 2 n f / (f + n - z (f - n))`` with ``z = 2 w - 1`` for window
    depth ``w``; an orthographic projection has ``d = n + w (f - n)``.
    """
    out = np.zeros(depth.shape, dtype=np.float32)
    hit = depth > 0
    D = depth[hit].astype(np.float64)
    n, f = float(near), float(far)
    z = (f + n - 2.0 * n * f / D) / (f - n)
    w = 0.5 * (z + 1.0)
    out[hit] = (n + w * (f - n)).astype(np.float32)
    return out
