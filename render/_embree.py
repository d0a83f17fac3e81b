"""Embree scenes of triangle meshes, filled straight into Embree's buffers.

embreex's ``TriangleMesh`` copies the vertices and faces into Embree's buffers one Python
index at a time (``vertices[i, 0]``, ``indices[i][0]``): about 0.5 us per face, half a
second for a million faces, as long as Embree's own BVH build. :func:`embree_scene` makes
the same calls as ``TriangleMesh`` (``rtcNewGeometry``, two ``rtcSetNewGeometryBuffer``,
``rtcCommitGeometry``, ``rtcAttachGeometry``, ``rtcReleaseGeometry``) through ``ctypes``
on the Embree library embreex has loaded, and fills each buffer with one ``memmove``:
the same scene (same buffers, same BVH, the same hits bit for bit), about 50 times faster.

The geometry is attached to an ordinary ``embreex`` ``EmbreeScene``, whose ``RTCScene``
and ``RTCDevice`` handles are read from the objects' C layout (embreex declares them
``cdef``, invisible to Python). The layout is checked on every scene (a marker written
through the public ``is_committed`` field, the scene's reference to its device, and
``rtcGetSceneDevice``); when a check fails, or the library is not found (it is looked up
among the files this process has mapped, so only on Linux), the scene is built with
``TriangleMesh`` as before.

:class:`ExtendableScene` is a scene to which triangle geometries can be added after it has
been used: Embree's two-level build (a dynamic scene of low build quality), where each
geometry keeps its own BVH and a commit after an addition builds only the new geometry's
BVH and the small top level. Its hits are those of one scene of all its faces in order
(checked bit for bit in tests/test_embree_scene.py) except, rarely, at ties between
geometries (a ray through an edge shared by two of them). The inside judgement casts
into an extendable scene of the open bodies; where those are all the faces, ``prepare``
extends it by the fans that close openings and the tracer casts into that very scene
(see docs/thickness.md, "One scene for the judgement and the tracer" and "Open meshes:
one BVH, no libigl field").
"""

from __future__ import annotations

import ctypes
import logging
import os
import threading

import numpy as np

from .cleaning import used_vertices

log = logging.getLogger(__name__)

__all__ = ["embree_scene", "ExtendableScene", "extendable_scene"]

# Embree 4 API constants (rtcore_common.h, rtcore_geometry.h, rtcore_buffer.h)
_GEOMETRY_TRIANGLE = 0
_BUFFER_INDEX = 0
_BUFFER_VERTEX = 1
_FORMAT_UINT3 = 0x5003
_FORMAT_FLOAT3 = 0x9003
_VERTEX_STRIDE = 16  # four floats per vertex, as embreex's TriangleMesh
_MARKER = 0x5A17C0DE
_SCENE_FLAG_DYNAMIC = 1
_BUILD_QUALITY_LOW = 0  # of the scene: the two-level build (each geometry its own BVH)

# "lib": the ctypes library (None: the direct path is unavailable); "device":
# (pid, EmbreeDevice)
_state = {}
_state_lock = threading.Lock()


def embree_scene(vertices, faces, robust: bool = True):
    """An embreex scene of one triangle mesh.

    Parameters
    ----------
    vertices : (nv, 3) float
        Converted to float32, as embreex does.
    faces : (nf, 3) int
        Vertex indices (non-negative, < nv).
    robust : bool
        Embree's robust (watertight) mode.

    Returns
    -------
    embreex.rtcore_scene.EmbreeScene
    """
    from embreex import rtcore, rtcore_scene

    vertices, faces = _checked(vertices, faces)
    lib = _library()
    if lib is not None and len(vertices) and len(faces):
        device = _device(rtcore)
        scene = rtcore_scene.EmbreeScene(device, robust=robust)
        handles = _handles(lib, scene, device)
        if handles is not None and _fill(lib, *handles, vertices, faces):
            return scene
    from embreex.mesh_construction import TriangleMesh

    scene = rtcore_scene.EmbreeScene(robust=robust)
    TriangleMesh(scene, vertices, faces)
    return scene


class ExtendableScene:
    """An Embree scene of several triangle geometries, whose primitive ids run on from one
    geometry to the next (the ids of one scene of all their faces in order).

    Made by :func:`extendable_scene`. ``run`` takes embreex's ``EmbreeScene.run``
    arguments and returns the same arrays, the primitive ids renumbered.

    Attributes
    ----------
    scene : embreex.rtcore_scene.EmbreeScene
    robust : bool
    num_faces : int
        Faces of all geometries so far.
    """

    def __init__(self, scene, handles, robust: bool, num_faces: int):
        self.scene, self._handles, self.robust = scene, handles, robust
        self._offsets = np.zeros(1, np.int32)
        self.num_faces = int(num_faces)

    def extend(self, vertices, faces) -> bool:
        """Add one triangle geometry (``faces`` index ``vertices``; its primitive ids follow
        the faces already there); False (the scene unchanged) if Embree reports an error."""
        vertices, faces = _checked(vertices, faces)
        if not len(faces):
            return True
        v, f = used_vertices(vertices, faces)
        if not _fill(_library(), *self._handles, np.ascontiguousarray(v), f.astype(np.int32)):
            return False
        self._offsets = np.append(self._offsets, np.int32(self.num_faces))
        self.num_faces += len(faces)
        self.scene.is_committed = 0  # embreex commits again on the next run
        return True

    def run(self, origins, directions, output=None, **kwargs):
        if len(self._offsets) == 1:
            return self.scene.run(origins, directions, output=output, **kwargs)
        res = self.scene.run(origins, directions, output=1, **kwargs)
        prim = res["primID"]
        hit = prim >= 0
        prim[hit] += self._offsets[res["geomID"][hit]]
        return res if output else prim


def extendable_scene(vertices, faces, robust: bool = True):
    """An :class:`ExtendableScene` of one triangle mesh (arguments as :func:`embree_scene`),
    or None where scenes cannot be filled directly (see the module docstring)."""
    from embreex import rtcore, rtcore_scene

    vertices, faces = _checked(vertices, faces)
    lib = _library()
    if lib is None or not len(vertices) or not len(faces):
        return None
    device = _device(rtcore)
    scene = rtcore_scene.EmbreeScene(device, robust=robust)
    handles = _handles(lib, scene, device)
    if handles is None:
        return None
    lib.rtcSetSceneFlags(handles[1], lib.rtcGetSceneFlags(handles[1]) | _SCENE_FLAG_DYNAMIC)
    lib.rtcSetSceneBuildQuality(handles[1], _BUILD_QUALITY_LOW)
    if lib.rtcGetDeviceError(handles[0]) != 0 or not _fill(lib, *handles, vertices, faces):
        return None
    return ExtendableScene(scene, handles, robust, len(faces))


def _checked(vertices, faces):
    """``vertices`` (nv, 3) float32 and ``faces`` (nf, 3) int32, contiguous and checked."""
    vertices = np.ascontiguousarray(vertices, dtype=np.float32)
    faces = np.ascontiguousarray(faces, dtype=np.int32)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"expected (n, 3) vertices and (m, 3) faces, got {vertices.shape} "
                         f"and {faces.shape}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"face indices out of range [0, {len(vertices)})")
    return vertices, faces


def _device(rtcore):
    """One Embree device per process for the scenes built here (creating one costs
    ~0.2 ms, a tenth of a small mesh's setup; scenes keep theirs alive). A forked child
    gets its own: Embree's worker threads do not survive a fork."""
    with _state_lock:
        pid, device = _state.get("device", (None, None))
        if pid != os.getpid():
            device = rtcore.EmbreeDevice()
            _state["device"] = (os.getpid(), device)
        return device


def _library():
    """The ctypes handle of the Embree library embreex's scene module is linked against
    (the very copy already mapped into this process), or None."""
    with _state_lock:
        if "lib" not in _state:
            _state["lib"] = _load_library()
        return _state["lib"]


def _load_library():
    from embreex import rtcore_scene  # noqa: F401 - maps the library into the process

    try:
        with open("/proc/self/maps") as f:
            rows = [line.split(None, 5) for line in f]
        paths = {r[5].strip() for r in rows if len(r) == 6}
    except OSError:
        log.debug("no /proc/self/maps: embreex's TriangleMesh builds the scenes")
        return None
    found = sorted(p for p in paths if os.path.basename(p).startswith("libembree4"))
    if len(found) != 1:
        log.debug("Embree library not found once among the mapped files: %s", found)
        return None
    try:
        lib = ctypes.CDLL(found[0])
        vp, c_int, c_uint, c_size = ctypes.c_void_p, ctypes.c_int, ctypes.c_uint, ctypes.c_size_t
        for name, res, args in (
                ("rtcNewGeometry", vp, [vp, c_int]),
                ("rtcSetNewGeometryBuffer", vp, [vp, c_int, c_uint, c_int, c_size, c_size]),
                ("rtcCommitGeometry", None, [vp]),
                ("rtcAttachGeometry", c_uint, [vp, vp]),
                ("rtcReleaseGeometry", None, [vp]),
                ("rtcGetSceneDevice", vp, [vp]),
                ("rtcGetSceneFlags", c_int, [vp]),
                ("rtcSetSceneFlags", None, [vp, c_int]),
                ("rtcSetSceneBuildQuality", None, [vp, c_int]),
                ("rtcGetDeviceError", c_int, [vp])):
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = res, args
    except (OSError, AttributeError):
        log.debug("Embree library %s not usable through ctypes", found[0], exc_info=True)
        return None
    return lib


def _handles(lib, scene, device):
    """``(RTCDevice, RTCScene)`` of an embreex scene built on ``device``, or None when
    the objects do not have the layout this module reads.

    embreex 4: ``EmbreeScene {PyObject_HEAD; RTCScene scene_i; int is_committed;
    EmbreeDevice device}`` and ``EmbreeDevice {PyObject_HEAD; RTCDevice device}``."""
    head, ptr = object.__basicsize__, ctypes.sizeof(ctypes.c_void_p)
    if type(scene).__basicsize__ != head + 3 * ptr or \
            type(device).__basicsize__ != head + ptr:
        return None
    base = id(scene)
    scene.is_committed = _MARKER
    marked = ctypes.c_int.from_address(base + head + ptr).value == _MARKER
    scene.is_committed = 0
    if not marked or ctypes.c_void_p.from_address(base + head + 2 * ptr).value != id(device):
        return None
    scene_ptr = ctypes.c_void_p.from_address(base + head).value
    device_ptr = ctypes.c_void_p.from_address(id(device) + head).value
    if not scene_ptr or not device_ptr or lib.rtcGetSceneDevice(scene_ptr) != device_ptr:
        return None
    return device_ptr, scene_ptr


def _fill(lib, device_ptr, scene_ptr, vertices, faces) -> bool:
    """Attach one triangle geometry of ``vertices`` (nv, 3) float32 and ``faces`` (nf, 3)
    int32 to the scene; False (nothing attached) if Embree reports an error."""
    geom = lib.rtcNewGeometry(device_ptr, _GEOMETRY_TRIANGLE)
    if not geom:
        return False
    try:
        vbuf = lib.rtcSetNewGeometryBuffer(geom, _BUFFER_VERTEX, 0, _FORMAT_FLOAT3,
                                           _VERTEX_STRIDE, len(vertices))
        ibuf = lib.rtcSetNewGeometryBuffer(geom, _BUFFER_INDEX, 0, _FORMAT_UINT3, 12,
                                           len(faces))
        if not vbuf or not ibuf or lib.rtcGetDeviceError(device_ptr) != 0:
            return False
        padded = np.zeros((len(vertices), _VERTEX_STRIDE // 4), np.float32)
        padded[:, :3] = vertices
        ctypes.memmove(vbuf, padded.ctypes.data, padded.nbytes)
        ctypes.memmove(ibuf, faces.view(np.uint32).ctypes.data, faces.nbytes)
        lib.rtcCommitGeometry(geom)
        if lib.rtcGetDeviceError(device_ptr) != 0:
            return False
        lib.rtcAttachGeometry(scene_ptr, geom)
        return lib.rtcGetDeviceError(device_ptr) == 0
    finally:
        lib.rtcReleaseGeometry(geom)  # the scene holds its own reference once attached
