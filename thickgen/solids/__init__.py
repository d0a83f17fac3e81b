"""Built-in solids: the embedded default data of thickgen.

Procedurally varied primitives (boxes, spheres, cylinders, cones, tori, capsules) and hollow
objects (tubes, cups, bowls, shells) with random proportions, colours and simple procedural
textures. Each :class:`Solid` carries a watertight mesh *and* its exact geometry, so the
thickness along any ray is known in closed form (:meth:`Solid.thickness`): the ground truth
for testing the ray caster (``thickgen validate``).

>>> import numpy as np
>>> from thickgen.solids import make_solid
>>> s = make_solid("cup", np.random.default_rng(0))
>>> s.mesh.is_watertight, s.kind
(True, 'cup')
"""

from ._core import KINDS, MIN_COS, RESOLUTIONS, Solid, make_solid, random_pose, random_solid
from ._geometry import PARAMS, WALL_PRESETS, WALLS, resolve_walls
from ._mesh import TEXTURES, pale_color

__all__ = ["KINDS", "PARAMS", "TEXTURES", "RESOLUTIONS", "MIN_COS", "WALLS", "WALL_PRESETS",
           "Solid", "make_solid", "random_solid", "random_pose", "pale_color", "resolve_walls"]
