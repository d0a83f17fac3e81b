"""Scene options of RGB views: lights, ambient, background, jitter, material factors.

:class:`SceneOptions` is a frozen, JSON-friendly record (``to_dict`` / ``from_dict``) stored
in each sample's metadata; :func:`sample_scene_options` draws one from an explicit
``np.random.Generator``. Used by both RGB backends (:mod:`render.rgb`,
:mod:`render.raycast_shading`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Dict, Optional, Tuple

import numpy as np

from .materials import SHADINGS

__all__ = ["SceneOptions", "sample_scene_options", "kelvin_to_rgb", "DEFAULT_RANGES",
           "ANTIALIAS", "AUTO_SSAA2_FACES_PER_PIXEL", "resolve_antialias"]


def kelvin_to_rgb(kelvin: float) -> np.ndarray:
    """Colour of a black body at ``kelvin`` as linear RGB with unit luminance.

    Uses Tanner Helland's fit of the blackbody sRGB colour (1000-40000 K), decoded to
    linear light and scaled to Rec. 709 luminance 1, so a light's intensity is independent
    of its temperature.

    Returns
    -------
    (3,) float64
    """
    t = float(np.clip(kelvin, 1000.0, 40000.0)) / 100.0
    if t <= 66:
        r = 255.0
        g = 99.4708025861 * np.log(t) - 161.1195681661
        b = 0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307
    else:
        r = 329.698727446 * (t - 60) ** -0.1332047592
        g = 288.1221695283 * (t - 60) ** -0.0755148492
        b = 255.0
    srgb = np.clip(np.array([r, g, b]) / 255.0, 0.0, 1.0)
    lin = srgb ** 2.2
    lum = float(lin @ np.array([0.2126, 0.7152, 0.0722]))
    return lin / lum


def _tuple3(v, what: str) -> Tuple[float, float, float]:
    a = np.asarray(v, dtype=np.float64).ravel()
    if a.size != 3 or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be 3 finite numbers, got {v!r}")
    return tuple(float(x) for x in a)


@dataclass(frozen=True)
class SceneOptions:
    """Lighting, background and material settings of an RGB view (all JSON-friendly).

    Attributes
    ----------
    light_directions : tuple of (3,) tuples
        Unit vectors *towards* each directional light, in the camera frame when
        ``light_frame == 'camera'`` (x right, y up, z towards the viewer) or in world
        coordinates when ``'world'``.
    light_intensities : tuple of float
        pyrender intensities (3 = a bright key light on a white Lambertian surface).
    light_temperatures : tuple of float
        Colour temperature of each light in kelvin (6500 ~ neutral).
    ambient : float
        Intensity of white ambient light.
    background : (3,) tuple in [0, 1] or None
        Background colour; ``None`` renders a transparent background (``rgb`` is then the
        un-premultiplied object colour, 0 outside the object, and ``mask`` its alpha).
    exposure : float
        Multiplies every light (mild exposure jitter).
    color_gains : (3,) tuple
        Per-channel multipliers of every light (mild white-balance jitter).
    palette_color : (3,) tuple in [0, 1]
        sRGB colour of parts with neither a texture, colours nor a source colour.
    roughness, metallic : float
        PBR parameters of all materials.
    two_sided : bool
        Render back faces (open surfaces, flipped normals); normals are turned towards
        the viewer, so both sides are lit alike.
    shading : {'auto', 'smooth', 'flat'}
        'auto' is smooth except across creases sharper than ~35 degrees.
    light_frame : {'camera', 'world'}
    antialias : {'auto', 'ssaa2', 'msaa4'}
        How the pyrender backend anti-aliases (:data:`ANTIALIAS`): ``'ssaa2'`` renders
        2 x 2 sub-pixels per pixel without multisampling and box-averages them (every
        sub-sample shaded, like the ray-cast backend's 2 x 2 rays); ``'msaa4'`` is
        pyrender's 4x MSAA, the renderer's behaviour before ``'ssaa2'``. Both give a
        coverage ``mask`` in quarters (0, 64, 128, 191, 255). ``'auto'`` (the default)
        is the cheaper of the two for the mesh and image size, by a fixed rule
        (:func:`resolve_antialias`: ``'ssaa2'`` when the mesh has more than
        :data:`AUTO_SSAA2_FACES_PER_PIXEL` triangles per output pixel, else ``'msaa4'``):
        MSAA's cost grows with the triangles, supersampling's with the pixels (llvmpipe).
        The renderer returns the resolved mode in ``RGBResult.options``. The ray-cast
        backend ignores it (its own ``samples``).
    """

    light_directions: Tuple[Tuple[float, float, float], ...] = (
        (-0.45, 0.65, 0.61), (0.7, 0.1, 0.7))
    light_intensities: Tuple[float, ...] = (2.6, 1.0)
    light_temperatures: Tuple[float, ...] = (5600.0, 6500.0)
    ambient: float = 0.45
    background: Optional[Tuple[float, float, float]] = (1.0, 1.0, 1.0)
    exposure: float = 1.0
    color_gains: Tuple[float, float, float] = (1.0, 1.0, 1.0)
    palette_color: Tuple[float, float, float] = (0.72, 0.72, 0.74)
    roughness: float = 0.7
    metallic: float = 0.0
    two_sided: bool = True
    shading: str = "auto"
    light_frame: str = "camera"
    antialias: str = "auto"

    def __post_init__(self):
        dirs = tuple(_tuple3(d, "light direction") for d in self.light_directions)
        norms = [np.linalg.norm(d) for d in dirs]
        if any(n < 1e-9 for n in norms):
            raise ValueError("light directions must be non-zero")
        dirs = tuple(tuple(float(x / n) for x in d) for d, n in zip(dirs, norms))
        inten = tuple(float(x) for x in self.light_intensities)
        temps = tuple(float(x) for x in self.light_temperatures)
        if not (len(dirs) == len(inten) == len(temps)):
            raise ValueError("light_directions, light_intensities and light_temperatures need "
                             f"one entry per light, got {len(dirs)}, {len(inten)}, {len(temps)}")
        if any(not np.isfinite(x) or x < 0 for x in inten):
            raise ValueError(f"light intensities must be >= 0, got {inten}")
        if any(not (1000.0 <= t <= 40000.0) for t in temps):
            raise ValueError(f"light temperatures must be in [1000, 40000] K, got {temps}")
        if not (np.isfinite(self.ambient) and self.ambient >= 0):
            raise ValueError(f"ambient must be >= 0, got {self.ambient}")
        bg = self.background
        if bg is not None:
            bg = _tuple3(bg, "background")
            if min(bg) < 0 or max(bg) > 1:
                raise ValueError(f"background must be in [0, 1], got {bg}")
        if not (np.isfinite(self.exposure) and self.exposure > 0):
            raise ValueError(f"exposure must be > 0, got {self.exposure}")
        gains = _tuple3(self.color_gains, "color_gains")
        if min(gains) < 0:
            raise ValueError(f"color_gains must be >= 0, got {gains}")
        pal = _tuple3(self.palette_color, "palette_color")
        if min(pal) < 0 or max(pal) > 1:
            raise ValueError(f"palette_color must be in [0, 1], got {pal}")
        if not (0.0 <= self.roughness <= 1.0 and 0.0 <= self.metallic <= 1.0):
            raise ValueError("roughness and metallic must be in [0, 1]")
        if self.shading not in SHADINGS:
            raise ValueError(f"shading must be one of {SHADINGS}, got {self.shading!r}")
        if self.antialias not in ANTIALIAS:
            raise ValueError(f"antialias must be one of {ANTIALIAS}, got {self.antialias!r}")
        if self.light_frame not in ("camera", "world"):
            raise ValueError(f"light_frame must be 'camera' or 'world', got {self.light_frame!r}")
        for name, value in (("light_directions", dirs), ("light_intensities", inten),
                            ("light_temperatures", temps), ("background", bg),
                            ("color_gains", gains), ("palette_color", pal),
                            ("ambient", float(self.ambient)), ("exposure", float(self.exposure)),
                            ("roughness", float(self.roughness)),
                            ("metallic", float(self.metallic)),
                            ("two_sided", bool(self.two_sided))):
            object.__setattr__(self, name, value)

    def to_dict(self) -> Dict[str, Any]:
        """JSON-friendly dict (lists instead of tuples); inverse of :meth:`from_dict`."""
        def conv(v):
            if isinstance(v, tuple):
                return [conv(x) for x in v]
            return v
        return {k: conv(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "SceneOptions":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown SceneOptions fields {sorted(unknown)}")
        kw = dict(d)
        if "light_directions" in kw:
            kw["light_directions"] = tuple(tuple(x) for x in kw["light_directions"])
        for k in ("light_intensities", "light_temperatures", "color_gains", "palette_color"):
            if k in kw:
                kw[k] = tuple(kw[k])
        if kw.get("background") is not None:
            kw["background"] = tuple(kw["background"])
        return cls(**kw)

    def geometry_key(self) -> tuple:
        """The fields that change the uploaded vertex data (renderer cache key); the
        material factors are set per view on the cached meshes."""
        return (self.two_sided, self.shading)


#: :attr:`SceneOptions.antialias` values: the cheaper of the two modes per mesh and image size
#: (the default), 2 x 2 supersampling, pyrender's 4x MSAA.
ANTIALIAS = ("auto", "ssaa2", "msaa4")

#: ``'auto'`` picks ``'ssaa2'`` above this many mesh triangles per output pixel (W * H), else
#: ``'msaa4'``. Measured on llvmpipe (process CPU, msaa4 and ssaa2 interleaved; icospheres,
#: built-in solids, YCB scans and subdivided scans of 320..1.3M faces at 128..520 px, 96
#: mesh/size pairs; docs/rgb.md, "Anti-aliasing"): the two cost the same at 0.3-0.5
#: triangles per pixel (scans lower, spheres higher); 0.4 costs 0.6 % over the cheaper mode
#: on average, 11 % at worst (at 256^2: ssaa2 above 26,214 faces).
AUTO_SSAA2_FACES_PER_PIXEL = 0.4


def resolve_antialias(mode: str, n_faces: int, width: int, height: int) -> str:
    """The anti-aliasing mode a view is rendered with: ``mode`` itself unless it is
    ``'auto'``, which is ``'ssaa2'`` when ``n_faces > AUTO_SSAA2_FACES_PER_PIXEL * width *
    height`` and ``'msaa4'`` otherwise (a function of the mesh and the size only, never of
    timings: the same mesh and size always get the same mode and bytes).

    Parameters
    ----------
    mode : {'auto', 'ssaa2', 'msaa4'}
    n_faces : int
        Triangles of the mesh drawn (all parts).
    width, height : int
        Output image size in pixels.

    Returns
    -------
    str
        ``'ssaa2'`` or ``'msaa4'``.
    """
    if mode not in ANTIALIAS:
        raise ValueError(f"antialias must be one of {ANTIALIAS}, got {mode!r}")
    if mode != "auto":
        return mode
    return "ssaa2" if n_faces > AUTO_SSAA2_FACES_PER_PIXEL * width * height else "msaa4"


#: Default sampling ranges of :func:`sample_scene_options` (``(low, high)`` uniform).
DEFAULT_RANGES: Dict[str, Any] = {
    "n_lights": (1, 3),              # directional lights (integers, inclusive)
    "key_intensity": (2.0, 3.5),
    "fill_ratio": (0.2, 0.6),        # each fill light = key intensity x ratio
    "temperature": (4500.0, 7500.0),  # kelvin, per light
    "key_azimuth_deg": (-70.0, 70.0),  # 0 = from the camera, positive = from the right
    "key_elevation_deg": (15.0, 65.0),
    "fill_azimuth_deg": (-150.0, 150.0),
    "fill_elevation_deg": (-15.0, 60.0),
    "ambient": (0.3, 0.6),
    "exposure": (0.9, 1.1),
    "color_jitter": (0.0, 0.04),     # max relative deviation of each channel gain
    "roughness": (0.45, 0.9),
    "metallic": (0.0, 0.1),
    "palette_jitter": 0.05,
    "palette": (
        (0.80, 0.80, 0.82), (0.60, 0.62, 0.66), (0.25, 0.25, 0.27), (0.75, 0.20, 0.18),
        (0.20, 0.40, 0.72), (0.22, 0.55, 0.30), (0.90, 0.75, 0.25), (0.55, 0.38, 0.24),
        (0.92, 0.90, 0.85), (0.45, 0.25, 0.55),
    ),
    "background": (1.0, 1.0, 1.0),
    "two_sided": True,
    "shading": "auto",
    "antialias": "auto",             # fixed, not drawn (SceneOptions.antialias)
}


def _range(ranges, name) -> Tuple[float, float]:
    v = ranges[name]
    if np.isscalar(v):
        lo = hi = float(v)
    else:
        if len(v) != 2:
            raise ValueError(f"range {name!r} must be a scalar or (low, high), got {v!r}")
        lo, hi = float(v[0]), float(v[1])
    if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
        raise ValueError(f"range {name!r} must have finite low <= high, got {v!r}")
    return lo, hi


def _direction(azimuth_deg: float, elevation_deg: float) -> Tuple[float, float, float]:
    """Unit vector towards a light in the camera frame; azimuth 0 / elevation 0 = the camera."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    return (float(np.cos(el) * np.sin(az)), float(np.sin(el)), float(np.cos(el) * np.cos(az)))


def sample_scene_options(rng: np.random.Generator, **ranges) -> SceneOptions:
    """Sample a product-photo scene: soft directional key/fill lights plus ambient.

    Every value is drawn in a fixed order from ``rng`` (the same seed and ranges give the
    same options); the result's :meth:`SceneOptions.to_dict` records them all.

    Parameters
    ----------
    rng : np.random.Generator
    **ranges
        Overrides of :data:`DEFAULT_RANGES`; a scalar fixes a value, ``(low, high)`` is a
        uniform range.  ``palette`` is a sequence of sRGB colours, ``background`` a colour
        or ``None``.

    Returns
    -------
    SceneOptions
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    unknown = set(ranges) - set(DEFAULT_RANGES)
    if unknown:
        raise ValueError(f"unknown scene ranges {sorted(unknown)}; known: {sorted(DEFAULT_RANGES)}")
    r = dict(DEFAULT_RANGES, **ranges)
    lo, hi = _range(r, "n_lights")
    if lo < 1 or int(lo) != lo or int(hi) != hi:
        raise ValueError(f"n_lights must be integers >= 1, got {r['n_lights']!r}")
    max_lights = int(hi)
    u = lambda name: float(rng.uniform(*_range(r, name)))  # noqa: E731
    n_lights = int(rng.integers(int(lo), max_lights + 1))
    key_i = u("key_intensity")
    dirs, intens, temps = [], [], []
    for i in range(max_lights):  # always draw all, so later draws do not depend on n_lights
        if i == 0:
            d = _direction(u("key_azimuth_deg"), u("key_elevation_deg"))
            inten = key_i
        else:
            d = _direction(u("fill_azimuth_deg"), u("fill_elevation_deg"))
            inten = key_i * u("fill_ratio")
        t = u("temperature")
        if i < n_lights:
            dirs.append(d)
            intens.append(inten)
            temps.append(t)
    ambient = u("ambient")
    exposure = u("exposure")
    jitter = u("color_jitter")
    gains = tuple(float(g) for g in 1.0 + rng.uniform(-jitter, jitter, size=3))
    roughness = u("roughness")
    metallic = u("metallic")
    palette = np.asarray(r["palette"], dtype=np.float64).reshape(-1, 3)
    if len(palette) == 0:
        raise ValueError("palette must hold at least one colour")
    base = palette[int(rng.integers(len(palette)))]
    pj = float(r["palette_jitter"])
    pal = tuple(float(x) for x in np.clip(base + rng.uniform(-pj, pj, size=3), 0.0, 1.0))
    return SceneOptions(light_directions=tuple(dirs), light_intensities=tuple(intens),
                        light_temperatures=tuple(temps), ambient=ambient,
                        background=r["background"], exposure=exposure, color_gains=gains,
                        palette_color=pal, roughness=roughness, metallic=metallic,
                        two_sided=bool(r["two_sided"]), shading=r["shading"],
                        antialias=r["antialias"])
