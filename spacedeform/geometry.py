"""Geometry kinds that a cage deforms: point clouds, triangle meshes and polygon soups.

Every kind offers the same two things to the engine, which knows nothing else about it:

- ``points``: the query points, an ``(n, 3)`` float64 array;
- ``moved(new_points)``: a copy with the points replaced and every other attribute kept,
  normals brought up to date.
"""
