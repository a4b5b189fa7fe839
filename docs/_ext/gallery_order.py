"""The order of the gallery's examples (sphinx-gallery's ``within_subsection_order``): a module of its
own, so that the key pickles with Sphinx's environment. An example not listed comes after these."""
GALLERY_ORDER = ["plot_methods.py", "plot_lidar_tile.py", "plot_volume.py", "plot_jacobians.py",
                 "plot_harmonic_grid.py", "plot_bind_apply.py", "plot_cage_poser.py", "plot_make_cage.py",
                 "plot_fit.py", "plot_streamed_file.py", "plot_animation.py"]


def gallery_position(name):
    """Sort key of the example file ``name``: its place in :data:`GALLERY_ORDER`, then its name."""
    return (GALLERY_ORDER.index(name) if name in GALLERY_ORDER else len(GALLERY_ORDER), name)
