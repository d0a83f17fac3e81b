"""Pinhole and orthographic cameras that mirror pyrender's, in plain numpy.

Conventions (identical to pyrender / OpenGL):

* ``pose`` is the 4x4 **camera-to-world** matrix.
* The camera looks down its local **-Z** axis, **+Y** is up, **+X** is right.
* Image row 0 is the **top** of the image; column 0 is the left.
* Rays go through pixel **centres**: pixel ``(i, j)`` (row, column) has
  normalised device coordinates ``x = 2 (j + 0.5) / W - 1`` and
  ``y = 1 - 2 (i + 0.5) / H``.
* Perspective: ``yfov`` is the full vertical field of view in radians and the
  horizontal one follows from the aspect ratio ``W / H`` (pyrender's default
  when ``aspectRatio`` is not given): ``tan(xfov / 2) = (W / H) tan(yfov / 2)``.
* Orthographic: ``xmag`` and ``ymag`` are half-extents in world units: the
  image spans ``[-xmag, xmag] x [-ymag, ymag]`` in camera coordinates.

``depth`` in this package is camera-space depth (distance along the viewing
axis, ``-z_cam``), the same quantity pyrender's depth buffer holds for a
perspective camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Optional, Tuple

import numpy as np

__all__ = ["Camera", "look_at"]

_PROJECTIONS = ("perspective", "orthographic")


def _check_pose(pose) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"camera pose must be a 4x4 matrix, got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise ValueError("camera pose contains NaN or inf")
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"camera pose last row must be [0, 0, 0, 1], got {pose[3].tolist()}")
    rot = pose[:3, :3]
    if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-5) or np.linalg.det(rot) < 0:
        raise ValueError("camera pose rotation must be orthonormal and right-handed")
    return pose


def _check_size(width, height) -> Tuple[int, int]:
    if int(width) != width or int(height) != height:
        raise ValueError(f"image size must be integers, got {width} x {height}")
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width} x {height}")
    return width, height


@dataclass(frozen=True, eq=False)
class Camera:
    """A camera with an image size, a projection and a pose.

    Build one with :meth:`Camera.perspective` or :meth:`Camera.orthographic`.

    Attributes
    ----------
    width, height : int
        Image size in pixels.
    projection : {'perspective', 'orthographic'}
    yfov : float or None
        Vertical field of view in radians (perspective only).
    xmag, ymag : float or None
        Half-extents of the view in world units (orthographic only).
    pose : (4, 4) float64
        Camera-to-world transform.
    znear, zfar : float
        Clipping planes, passed on to pyrender.
    """

    width: int
    height: int
    projection: str
    pose: np.ndarray = field(repr=False)
    yfov: Optional[float] = None
    xmag: Optional[float] = None
    ymag: Optional[float] = None
    znear: float = 0.01
    zfar: float = 1000.0

    # ------------------------------------------------------------------ constructors
    @classmethod
    def perspective(cls, width: int, height: int, yfov: float, pose, znear: float = 0.01,
                    zfar: float = 1000.0) -> "Camera":
        """A pinhole camera like ``pyrender.PerspectiveCamera(yfov)``.

        Parameters
        ----------
        width, height : int
            Image size in pixels.
        yfov : float
            Full vertical field of view in radians, in (0, pi).
        pose : (4, 4) float
            Camera-to-world transform.
        """
        width, height = _check_size(width, height)
        yfov = float(yfov)
        if not (0.0 < yfov < np.pi):
            raise ValueError(f"yfov must be in (0, pi) radians, got {yfov}")
        if not (0.0 < znear < zfar):
            raise ValueError(f"need 0 < znear < zfar, got {znear}, {zfar}")
        pose = _check_pose(pose)
        pose.setflags(write=False)
        return cls(width, height, "perspective", pose, yfov=yfov, znear=float(znear),
                   zfar=float(zfar))

    @classmethod
    def orthographic(cls, width: int, height: int, xmag: float, ymag: float, pose,
                     znear: float = 0.01, zfar: float = 1000.0) -> "Camera":
        """An orthographic camera like ``pyrender.OrthographicCamera(xmag, ymag)``.

        Parameters
        ----------
        width, height : int
            Image size in pixels.
        xmag, ymag : float
            Half-width and half-height of the view in world units.
        pose : (4, 4) float
            Camera-to-world transform.
        """
        width, height = _check_size(width, height)
        xmag, ymag = float(xmag), float(ymag)
        if not (xmag > 0 and ymag > 0 and np.isfinite(xmag) and np.isfinite(ymag)):
            raise ValueError(f"xmag and ymag must be positive, got {xmag}, {ymag}")
        if not (0.0 < znear < zfar):
            raise ValueError(f"need 0 < znear < zfar, got {znear}, {zfar}")
        pose = _check_pose(pose)
        pose.setflags(write=False)
        return cls(width, height, "orthographic", pose, xmag=xmag, ymag=ymag,
                   znear=float(znear), zfar=float(zfar))

    # ------------------------------------------------------------------ properties
    @property
    def is_orthographic(self) -> bool:
        return self.projection == "orthographic"

    @property
    def aspect(self) -> float:
        return self.width / self.height

    @property
    def position(self) -> np.ndarray:
        """(3,) float64 camera centre in world coordinates."""
        return np.array(self.pose[:3, 3])

    @property
    def forward(self) -> np.ndarray:
        """(3,) float64 unit viewing direction (the camera's -Z) in world coordinates."""
        return -np.array(self.pose[:3, 2])

    def _half_extent(self) -> Tuple[float, float]:
        """Half-width and half-height of the image plane at camera depth 1 (perspective)
        or in world units (orthographic)."""
        if self.is_orthographic:
            return self.xmag, self.ymag
        ty = np.tan(self.yfov / 2.0)
        return self.aspect * ty, ty

    def image_width_at(self, depth: float = 1.0) -> float:
        """World-space width covered by the full image at camera depth ``depth``.

        For an orthographic camera this is ``2 * xmag`` whatever the depth. It is the
        unit of image2mass's normalised thickness (1 = the image's full width).
        """
        hx, _ = self._half_extent()
        if self.is_orthographic:
            return 2.0 * hx
        return 2.0 * hx * float(depth)

    def pixel_area_at(self, depth: float = 1.0) -> float:
        """World-space area of one pixel on a plane facing the camera at ``depth``."""
        hx, hy = self._half_extent()
        area = (2.0 * hx / self.width) * (2.0 * hy / self.height)
        if self.is_orthographic:
            return area
        return area * float(depth) ** 2

    def intrinsics(self) -> np.ndarray:
        """(3, 3) float64 pinhole matrix K in pixels (perspective cameras only).

        Uses the OpenCV convention (y down, principal point at the image centre), so that
        ``K @ [x, -y, -z] / -z`` gives the pixel (column, row) of a camera-space point.
        """
        if self.is_orthographic:
            raise ValueError("an orthographic camera has no pinhole intrinsics")
        hx, hy = self._half_extent()
        fx = self.width / (2.0 * hx)
        fy = self.height / (2.0 * hy)
        return np.array([[fx, 0.0, self.width / 2.0], [0.0, fy, self.height / 2.0],
                         [0.0, 0.0, 1.0]])

    # ------------------------------------------------------------------ rays
    def ndc_grid(self) -> Tuple[np.ndarray, np.ndarray]:
        """Normalised device coordinates of the pixel centres.

        Returns
        -------
        x, y : (H, W) float64
            ``x`` grows to the right, ``y`` grows upwards (row 0 has the largest y).
        """
        cols = (np.arange(self.width, dtype=np.float64) + 0.5) * (2.0 / self.width) - 1.0
        rows = 1.0 - (np.arange(self.height, dtype=np.float64) + 0.5) * (2.0 / self.height)
        x, y = np.meshgrid(cols, rows)
        return x, y

    def rays_camera(self, normalize: bool = True) -> Tuple[np.ndarray, np.ndarray]:
        """Rays in camera coordinates, one per pixel, row-major.

        Returns
        -------
        origins : (H*W, 3) float64
        directions : (H*W, 3) float64
            Unit vectors if ``normalize``; otherwise perspective directions are
            ``(x, y, -1)`` so that the ray parameter equals camera-space depth.
        """
        x, y = self.ndc_grid()
        hx, hy = self._half_extent()
        n = self.width * self.height
        if self.is_orthographic:
            origins = np.zeros((n, 3))
            origins[:, 0] = (x * hx).ravel()
            origins[:, 1] = (y * hy).ravel()
            directions = np.zeros((n, 3))
            directions[:, 2] = -1.0
        else:
            origins = np.zeros((n, 3))
            directions = np.empty((n, 3))
            directions[:, 0] = (x * hx).ravel()
            directions[:, 1] = (y * hy).ravel()
            directions[:, 2] = -1.0
            if normalize:
                directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        return origins, directions

    def rays(self, normalize: bool = True) -> Tuple[np.ndarray, np.ndarray]:
        """World-space rays through every pixel centre, in row-major pixel order.

        Parameters
        ----------
        normalize : bool
            Return unit directions (default). With ``False`` perspective directions are
            scaled so that their camera-space z component is -1 (ray parameter = depth).

        Returns
        -------
        origins : (H*W, 3) float32
        directions : (H*W, 3) float32
        """
        o, d = self.rays_camera(normalize=normalize)
        rot = self.pose[:3, :3]
        origins = o @ rot.T + self.pose[:3, 3]
        directions = d @ rot.T
        return origins.astype(np.float32), directions.astype(np.float32)

    # ------------------------------------------------------------------ projection
    def world_to_camera(self, points) -> np.ndarray:
        """(n, 3) world points -> (n, 3) camera-space points (float64)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        inv = np.linalg.inv(self.pose)
        return pts @ inv[:3, :3].T + inv[:3, 3]

    def project(self, points) -> Tuple[np.ndarray, np.ndarray]:
        """Project world points to continuous pixel coordinates.

        Returns
        -------
        pixels : (n, 2) float64
            ``(column, row)`` with pixel centres at half-integers (pixel ``(i, j)``'s
            centre is ``(j + 0.5, i + 0.5)``).
        depth : (n,) float64
            Camera-space depth ``-z``; points behind the camera have depth <= 0.
        """
        pc = self.world_to_camera(points)
        depth = -pc[:, 2]
        hx, hy = self._half_extent()
        if self.is_orthographic:
            x, y = pc[:, 0] / hx, pc[:, 1] / hy
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                x = pc[:, 0] / (depth * hx)
                y = pc[:, 1] / (depth * hy)
        cols = (x + 1.0) * 0.5 * self.width
        rows = (1.0 - y) * 0.5 * self.height
        return np.stack([cols, rows], axis=1), depth

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> Dict[str, Any]:
        """JSON-friendly description (enough to rebuild the camera with :meth:`from_dict`)."""
        d: Dict[str, Any] = {
            "projection": self.projection,
            "width": self.width,
            "height": self.height,
            "pose": np.asarray(self.pose).tolist(),
            "znear": self.znear,
            "zfar": self.zfar,
        }
        if self.is_orthographic:
            d.update(xmag=self.xmag, ymag=self.ymag)
        else:
            d.update(yfov=self.yfov, intrinsics=self.intrinsics().tolist())
        return d

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "Camera":
        if d.get("projection") == "orthographic":
            return cls.orthographic(d["width"], d["height"], d["xmag"], d["ymag"], d["pose"],
                                    znear=d.get("znear", 0.01), zfar=d.get("zfar", 1000.0))
        if d.get("projection") == "perspective":
            return cls.perspective(d["width"], d["height"], d["yfov"], d["pose"],
                                   znear=d.get("znear", 0.01), zfar=d.get("zfar", 1000.0))
        raise ValueError(f"unknown camera projection {d.get('projection')!r}; "
                         f"expected one of {_PROJECTIONS}")

    def with_size(self, width: int, height: int) -> "Camera":
        """The same view at another resolution (same field of view / magnification)."""
        if self.is_orthographic:
            return Camera.orthographic(width, height, self.xmag, self.ymag, self.pose,
                                       self.znear, self.zfar)
        return Camera.perspective(width, height, self.yfov, self.pose, self.znear, self.zfar)


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """Camera-to-world pose of a camera at ``eye`` looking at ``target``.

    The camera's -Z axis points from ``eye`` to ``target`` and its +Y axis is as close to
    ``up`` as possible. When ``up`` is parallel to the viewing direction another
    perpendicular axis is chosen, so the result is always a valid pose.

    Parameters
    ----------
    eye, target, up : (3,) float

    Returns
    -------
    pose : (4, 4) float64
    """
    eye = np.asarray(eye, dtype=np.float64).reshape(3)
    target = np.asarray(target, dtype=np.float64).reshape(3)
    up = np.asarray(up, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(eye)) and np.all(np.isfinite(target)) and np.all(np.isfinite(up))):
        raise ValueError("look_at: eye, target and up must be finite")
    z = eye - target
    norm = np.linalg.norm(z)
    if norm < 1e-12:
        raise ValueError("look_at: eye and target coincide")
    z /= norm
    x = np.cross(up, z)
    if np.linalg.norm(x) < 1e-9 * max(np.linalg.norm(up), 1e-12):
        # up is parallel to the view direction: use the axis least aligned with z
        alt = np.eye(3)[np.argmin(np.abs(z))]
        x = np.cross(alt, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose
