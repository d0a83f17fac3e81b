"""RGB views without OpenGL: Embree ray casting plus a small shading model.

A fallback for machines where no headless OpenGL platform works (see :mod:`render.gl`).
:class:`RaycastRGBRenderer` has the methods of :class:`render.rgb.RGBRenderer`
(``render(mesh, camera, options) -> RGBResult``, ``close()``, context manager) and takes the
same inputs, materials (:mod:`render.materials`) and :class:`~render.scene_options.SceneOptions`
(the contract of :mod:`render.rgb_base`).

* ``depth`` comes from the rays through pixel centres, exactly as the thickness tracer.
* ``rgb`` and ``mask`` are supersampled (``samples`` x ``samples`` rays per pixel, default
  2 x 2 like 4x MSAA): ``mask`` is the share of covered sub-samples.
* Shading: pyrender's metallic-roughness BRDF (GGX, Smith, Schlick) for the directional
  lights plus ambient, in the same linear space as pyrender's shader (colours ``c ** 2.2``,
  output ``pow(1/2.2)``), so colours and brightness match pyrender's (mean colour within a
  few levels); textures are sampled bilinearly without mipmaps. Surfaces are always
  two-sided (normals face the viewer); ``two_sided=False`` is ignored.
"""

from __future__ import annotations

import logging

import numpy as np

from .camera import Camera
from .materials import _corner_normals, part_look, srgb_to_shader_linear
from .rgb_base import MeshCache, RGBResult, check_view_args, scene_lights

log = logging.getLogger(__name__)

__all__ = ["RaycastRGBRenderer"]


def _sample_texture(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup with wrap-around (GL_REPEAT); ``image`` (h, w, 3) float, uv (n, 2)."""
    h, w = image.shape[:2]
    x = (uv[:, 0] % 1.0) * w - 0.5
    y = (1.0 - (uv[:, 1] % 1.0)) * h - 0.5  # v = 1 is the top row of the image
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0w, x1w = x0 % w, (x0 + 1) % w
    y0w, y1w = y0 % h, (y0 + 1) % h
    top = image[y0w, x0w] * (1 - fx) + image[y0w, x1w] * fx
    bot = image[y1w, x0w] * (1 - fx) + image[y1w, x1w] * fx
    return top * (1 - fy) + bot * fy


def _brdf(n, v, l, base, roughness, metallic):
    """pyrender's metallic-roughness BRDF times n.l (mesh.frag ``compute_brdf``).

    n, v : (k, 3) unit normals and directions to the camera; l : (3,) towards the light;
    base : (k, 3) linear base colour. Returns (k, 3) outgoing colour per unit radiance.
    """
    roughness = float(np.clip(roughness, 0.04, 1.0))
    metallic = float(np.clip(metallic, 0.0, 1.0))
    f0 = 0.04 * (1.0 - metallic) + base * metallic
    c_diff = base * (1.0 - 0.04) * (1.0 - metallic)
    h = v + l
    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
    nl = np.clip(n @ l, 0.001, 1.0)[:, None]
    nv = np.clip(np.abs(np.einsum("ij,ij->i", n, v)), 0.001, 1.0)[:, None]
    nh = np.clip(np.einsum("ij,ij->i", n, h), 0.0, 1.0)[:, None]
    vh = np.clip(np.einsum("ij,ij->i", v, h), 0.0, 1.0)[:, None]
    F = f0 + (1.0 - f0) * (1.0 - vh) ** 5
    k = (roughness + 1.0) ** 2 / 8.0
    G = nv / (nv * (1 - k) + k) * nl / (nl * (1 - k) + k)
    a2 = roughness ** 4
    D = a2 / (np.pi * (nh * nh * (a2 - 1.0) + 1.0) ** 2)
    return nl * ((1.0 - F) * c_diff / np.pi + F * G * D / (4.0 * nl * nv + 0.001))


class _Scene:
    """Embree scene plus per-face shading data of one mesh (all parts)."""

    def __init__(self, parts, source_color, palette_color, shading):
        from embreex import mesh_construction, rtcore_scene

        self.looks, verts, faces, normals = [], [], [], []
        self.part_of_face = []
        offset = 0
        for i, part in enumerate(parts):
            look = part_look(part, source_color, palette_color)
            self.looks.append(look)
            verts.append(np.asarray(part.vertices, dtype=np.float64))
            faces.append(np.asarray(part.faces) + offset)
            normals.append(_corner_normals(part, shading).reshape(-1, 3, 3))
            self.part_of_face.append(np.full(len(part.faces), i))
            offset += len(part.vertices)
        self.parts = parts
        self.vertices = np.concatenate(verts)
        self.faces = np.concatenate(faces)
        self.corner_normals = np.concatenate(normals).astype(np.float64)
        self.part_of_face = np.concatenate(self.part_of_face)
        self.face_start = np.cumsum([0] + [len(p.faces) for p in parts])
        self.images = [None if lk.image is None else np.asarray(lk.image, dtype=np.float64) / 255.0
                       for lk in self.looks]
        self.bounds = np.stack([self.vertices.min(0), self.vertices.max(0)])
        self.scale = float(np.linalg.norm(self.bounds[1] - self.bounds[0])) or 1.0
        self.embree = rtcore_scene.EmbreeScene()
        mesh_construction.TriangleMesh(self.embree, self.vertices.astype(np.float32),
                                       self.faces.astype(np.int32))

    def cast(self, origins, directions):
        out = self.embree.run(origins.astype(np.float32), directions.astype(np.float32),
                              output=1)
        return out["primID"], out["u"], out["v"], out["tfar"]

    def base_color(self, face, u, v):
        """Linear base colour and colour multiplier at hits (face ids, barycentrics u, v).

        Like pyrender, vertex/face colours multiply the lit result (base colour white), while
        textures and uniform colours are the BRDF's base colour.

        Returns
        -------
        base, multiplier : (n, 3) float64
        """
        color = np.empty((len(face), 3))
        mult = np.ones((len(face), 3))
        w = np.stack([1.0 - u - v, u, v], axis=1)
        parts = self.part_of_face[face]
        for i, look in enumerate(self.looks):
            sel = parts == i
            if not sel.any():
                continue
            local = face[sel] - self.face_start[i]
            lf = np.asarray(self.parts[i].faces)[local]
            if look.origin == "texture":
                uv = np.einsum("nk,nkj->nj", w[sel], look.uv[lf])
                texel = _sample_texture(self.images[i], uv)
                color[sel] = np.clip(texel, 0, 1) ** 2.2 * srgb_to_shader_linear(look.factor)
            elif look.origin == "vertex":
                c = srgb_to_shader_linear(look.vertex_colors[lf])
                color[sel] = 1.0
                mult[sel] = np.einsum("nk,nkj->nj", w[sel], c)
            elif look.origin == "face":
                color[sel] = 1.0
                mult[sel] = srgb_to_shader_linear(look.face_colors[local])
            else:
                color[sel] = srgb_to_shader_linear(look.factor)
        return color, mult

    def normal(self, face, u, v, view_dir):
        w = np.stack([1.0 - u - v, u, v], axis=1)
        n = np.einsum("nk,nkj->nj", w, self.corner_normals[face])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        flip = np.einsum("ij,ij->i", n, view_dir) > 0  # view_dir points from camera to hit
        n[flip] *= -1.0
        return n


class RaycastRGBRenderer:
    """RGB views by ray casting (no OpenGL); same methods as :class:`render.rgb.RGBRenderer`.

    Parameters
    ----------
    samples : int
        Sub-samples per pixel side for ``rgb``/``mask`` (2 -> 4 rays per pixel).
    cache_size : int
        Meshes whose Embree scenes are kept between renders.
    """

    backend = "raycast"
    platform = "raycast"

    def __init__(self, samples: int = 2, cache_size: int = 2):
        if int(samples) < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        self.samples = int(samples)
        self._cache = MeshCache(cache_size)
        self.cache_size = self._cache.size
        self.renders = 0

    def close(self) -> None:
        self._cache.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _scene(self, mesh, options) -> _Scene:
        scene, _ = self._cache.get(
            mesh, (options.palette_color, options.shading),
            lambda parts, source_color: _Scene(parts, source_color, options.palette_color,
                                               options.shading))
        return scene

    def _rays(self, camera: Camera, s: int):
        """Sub-pixel rays: (H*s, W*s) grid, row-major, unnormalised perspective dirs."""
        sub = camera.with_size(camera.width * s, camera.height * s)
        return sub.rays(normalize=False)

    def render(self, mesh, camera: Camera, options=None, depth: bool = True):
        """Render one view; see :meth:`render.rgb.RGBRenderer.render`."""
        want_depth = bool(depth)
        options = check_view_args(camera, options)
        scene = self._scene(mesh, options)
        W, H, s = camera.width, camera.height, self.samples

        # depth: centre rays, like the thickness tracer (clip planes as in pyrender)
        o, d = camera.rays(normalize=False)
        face, u, v, t = scene.cast(o, d)
        depth_cam = -camera.world_to_camera(o + d * t[:, None].astype(np.float64))[:, 2]
        ok = (face >= 0) & (depth_cam >= camera.znear) & (depth_cam <= camera.zfar)
        depth = np.where(ok, depth_cam, 0.0).astype(np.float32).reshape(H, W)

        # colour: s x s sub-samples per pixel
        o, d = self._rays(camera, s)
        face, u, v, t = scene.cast(o, d)
        pts = o + d * t[:, None].astype(np.float64)
        dc = -camera.world_to_camera(pts)[:, 2]
        hit = (face >= 0) & (dc >= camera.znear) & (dc <= camera.zfar)
        lin = np.zeros((len(face), 3))
        if hit.any():
            fh, uh, vh = face[hit], u[hit].astype(np.float64), v[hit].astype(np.float64)
            view = d[hit].astype(np.float64)
            view /= np.linalg.norm(view, axis=1, keepdims=True)
            n = scene.normal(fh, uh, vh, view)
            base, mult = scene.base_color(fh, uh, vh)
            gains = np.asarray(options.color_gains) * options.exposure
            acc = base * options.ambient * gains
            for towards, color, inten in scene_lights(options, camera):
                radiance = color * inten
                acc += _brdf(n, -view, towards / np.linalg.norm(towards), base,
                             options.roughness, options.metallic) * radiance
            lin[hit] = np.clip(acc * mult, 0.0, 1.0) ** (1.0 / 2.2)
        cov = hit.reshape(H, s, W, s).mean(axis=(1, 3))
        obj = lin.reshape(H, s, W, s, 3).sum(axis=(1, 3)) / (s * s)  # premultiplied
        bg = options.background
        if bg is None:
            with np.errstate(divide="ignore", invalid="ignore"):
                rgbf = np.where(cov[..., None] > 0, obj / cov[..., None], 0.0)
        else:
            rgbf = obj + (1.0 - cov[..., None]) * np.asarray(bg)
        rgb = np.clip(np.round(rgbf * 255.0), 0, 255).astype(np.uint8)
        mask = np.clip(np.round(cov * 255.0), 0, 255).astype(np.uint8)
        self.renders += 1
        return RGBResult(rgb=rgb, mask=mask, depth=depth if want_depth else None,
                         camera=camera, options=options, platform=self.platform,
                         backend=self.backend)
