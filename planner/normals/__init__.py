"""The normal n of every extrusion point: the deposition direction.

n is the unit vector perpendicular to the path tangent that points from the material supporting
the bead to the bead. Two stages, data flowing one way:

- `sheet`: per layer, the normal of the sheet the layer lies on (planar layers exactly (0, 0, 1);
  non-planar ones from a local fit (`fit`) or an XY Delaunay mesh). Where a layer is a sheet on the
  part this is the deposition direction.
- `walls`: where a layer is not such a sheet (a wall, a continuous spiral vase, a lone track: its
  points lie on a steep surface or have no sheet around them), the direction from the point
  beneath (the nearest earlier-printed point under it: the previous turn or layer) to the point,
  made perpendicular to the tangent.
"""
from .sheet import NormalOptions, Normals, _verify, estimate_normals, seed_normals

__all__ = ["NormalOptions", "Normals", "estimate_normals", "seed_normals", "_verify"]
