"""What the deformation did to each grid, and the warning for input outside the rest cage."""


class OutsideCageWarning(UserWarning):
    """Active voxels of the input lie outside the rest cage."""


class GridReport:
    """What the deformation did to one grid; ``str()`` gives a one-paragraph summary."""

    def __init__(self, name, kind, grid_class):
        self.name, self.kind, self.grid_class = name, kind, grid_class
        self.deformed = True
        self.input_active = 0
        self.input_leaves = 0
        self.active_outside_cage = 0
        self.output_leaves = 0
        self.content_blocks = 0
        self.inside_tested = 0
        self.exact_jacobians = 0
        self.lattice_nodes = 0
        self.evaluated = 0
        self.interpolated = 0
        self.converged = 0
        self.not_converged = 0
        self.outside_cage = 0
        self.max_residual = 0.0
        self.tolerance = 0.0
        self.evaluations = 0
        self.output_active = 0
        self.timings = {}

    def as_dict(self):
        return dict(vars(self))

    def __str__(self):
        if not self.deformed:
            return f"grid {self.name!r} ({self.kind}, {self.grid_class}): copied unchanged (not selected)"
        stages = ", ".join(f"{k} {v:.2f} s" for k, v in self.timings.items())
        return (f"grid {self.name!r} ({self.kind}, {self.grid_class}): {self.input_active:,} active voxels in, "
                f"{self.output_active:,} out; {self.evaluated:,} voxels mapped in {self.output_leaves:,} "
                f"leaves ({self.lattice_nodes:,} lattice nodes; {self.interpolated:,} voxels interpolated from "
                f"them, the others by Newton), {self.converged:,} converged to "
                f"{self.tolerance:g} voxel (max residual {self.max_residual:.2g}), {self.not_converged:,} not "
                f"converged, {self.outside_cage:,} outside the rest cage (background); "
                f"{self.active_outside_cage:,} input active voxels outside the rest cage; {stages}")
