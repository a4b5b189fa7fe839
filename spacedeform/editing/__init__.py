"""Handle-driven deformation of triangle meshes: as-rigid-as-possible (``arap``, its local step in
``rotations``) and Laplacian editing (``laplacian``)."""
