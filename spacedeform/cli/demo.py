"""The demo behind ``spacedeform demo OUTDIR`` and ``make demo``.

Implementation notes: ``docs/guide/implementation.md``.
"""
import time
from pathlib import Path

import matplotlib
import numpy as np

from ..deformation.one_pass import deform
from ..deformation.posing import CagePoser
from ..geometry import TriangleMesh, Volume
from ..io import write
from ..io.atomic import atomic_output
from ..mesh.cage import Cage
from ..mesh.make_cage import make_cage

__all__ = ["run_demo", "before_after_picture", "handles_demo", "volume_demo"]


def _cage_edges(triangles):
    t = np.asarray(triangles, dtype=np.int64)
    edges = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    return np.unique(np.sort(edges, axis=1), axis=0)


def _rgb(cloud, index):
    attrs = cloud.attributes
    if all(k in attrs for k in ("red", "green", "blue")):
        rgb = np.stack([np.asarray(attrs[k])[index] for k in ("red", "green", "blue")], 1).astype(np.float64)
        top = 255.0 if rgb.max(initial=0) <= 255 else 65535.0
        return np.clip(rgb / top, 0.0, 1.0)
    z = cloud.points[index, 2]
    span = np.ptp(z) or 1.0
    return matplotlib.colormaps["viridis"]((z - z.min()) / span)[:, :3]


_LIGHT = np.array([-0.5, -0.8, 0.45]) / np.linalg.norm([-0.5, -0.8, 0.45])


def _shade(cloud, index):
    """Soft Lambert shading from the normals (1 everywhere when there are none): shows the relief."""
    if cloud.normals is None:
        return np.ones(len(index))
    lambert = np.abs(np.asarray(cloud.normals)[index] @ _LIGHT)
    return np.nan_to_num(0.6 + 0.4 * lambert, nan=1.0)


def before_after_picture(path, rest, deformed, cage_vertices, posed_vertices, triangles, *,
                         max_points=30_000, seed=0, titles=("rest", "deformed"), colour_by=None, markers=None,
                         suptitle="mean value coordinates"):
    """Write a PNG of the rest and deformed clouds side by side, cage wireframes overlaid.

    Parameters
    ----------
    path : str or os.PathLike
        Output PNG file (written atomically).
    rest, deformed : PointCloud
        The clouds before and after; the same points are shown in both (a random subset of
        at most ``max_points``), coloured by their ``red``/``green``/``blue`` attributes.
    cage_vertices, posed_vertices : (V, 3) array_like of float
        Rest and posed cage vertices.
    triangles : (F, 3) array_like of int
        Cage triangles.
    max_points : int
        Number of points drawn per panel at most.
    seed : int
        Seed of the subsampling.
    titles : (str, str)
        Panel titles.
    colour_by : str, optional
        A scalar attribute of ``deformed`` (e.g. ``"distortion"``): a third panel shows the
        deformed cloud coloured by it, with a colour bar.
    markers : ((k, 3), (k, 3)) array_like, optional
        Points drawn large in red on the rest and the deformed panels (handles and their targets).
    suptitle : str
        What the figure's title says deformed the scan.

    Returns
    -------
    pathlib.Path
    """
    # the Agg canvas directly, no pyplot: works headless and leaves the user's backend alone
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    path = Path(path)
    n = len(rest.points)
    rng = np.random.default_rng(seed)
    index = np.sort(rng.choice(n, size=min(n, int(max_points)), replace=False)) if n else np.zeros(0, int)
    colours = _rgb(rest, index)
    shades = [_shade(rest, index), _shade(deformed, index)]
    edges = _cage_edges(triangles)
    panels = [
        (np.asarray(rest.points)[index], np.asarray(cage_vertices, dtype=np.float64), titles[0]),
        (np.asarray(deformed.points)[index], np.asarray(posed_vertices, dtype=np.float64), titles[1]),
    ]
    everything = np.concatenate([p for pts, cage, _ in panels for p in (pts, cage)])
    lo, hi = everything.min(axis=0), everything.max(axis=0)
    lo, hi = lo - 0.03 * (hi - lo).max(), hi + 0.03 * (hi - lo).max()

    elev, azim = 14.0, -62.0
    towards_viewer = np.array([np.cos(np.radians(elev)) * np.cos(np.radians(azim)),
                               np.cos(np.radians(elev)) * np.sin(np.radians(azim)), np.sin(np.radians(elev))])
    clouds = [rest, deformed]
    shaded = [colours * shades[0][:, None], colours * shades[1][:, None]]
    if colour_by is not None:
        values = np.asarray(deformed.attributes[colour_by], dtype=np.float64)[index]
        low, high = np.percentile(values, [1, 99]) if len(values) else (0.0, 1.0)
        colour_map = matplotlib.colormaps["magma"]
        shaded.append(colour_map(np.clip((values - low) / max(high - low, 1e-12), 0, 1))[:, :3])
        panels.append((panels[1][0], panels[1][1], f"deformed, coloured by {colour_by}"))
        clouds.append(deformed)
    fig = Figure(figsize=(5.5 * len(panels), 8), dpi=110)
    FigureCanvasAgg(fig)
    for k, (pts, cage, title) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1, projection="3d")
        rgb = shaded[k]
        normals = clouds[k].normals
        if normals is not None:
            # matplotlib has no depth test: draw only the points facing the viewer
            front = np.asarray(normals)[index] @ towards_viewer > -0.05
            pts, rgb = pts[front], rgb[front]
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=rgb, s=1.0, marker="o", edgecolors="none",
                   depthshade=False)
        ax.add_collection3d(Line3DCollection(cage[edges], colors=(0.15, 0.15, 0.2, 0.55), linewidths=0.7))
        ax.scatter(cage[:, 0], cage[:, 1], cage[:, 2], c="k", s=4, depthshade=False)
        if markers is not None and k < 2:
            shown = np.asarray(markers[k], dtype=np.float64)
            ax.scatter(shown[:, 0], shown[:, 1], shown[:, 2], c="red", s=60, depthshade=False, edgecolors="k")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(tuple(hi - lo))  # equal scaling on the three axes
        ax.locator_params(nbins=4)
        ax.view_init(elev=elev, azim=azim)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
        ax.set_title(f"{title} ({len(index):,} of {n:,} points shown)")
        if k == 2:
            from matplotlib.cm import ScalarMappable
            from matplotlib.colors import Normalize
            fig.colorbar(ScalarMappable(Normalize(low, high), colour_map), ax=ax, shrink=0.5, pad=0.08,
                         label=f"{colour_by} (s_max / s_min of the Jacobian)")
    fig.suptitle(f"spacedeform: cage-based deformation of a synthetic scan ({suptitle})")
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.02, top=0.92, wspace=-0.2)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as handle:
        fig.savefig(handle, format="png")
    return path


def run_demo(outdir, *, n_points=300_000, device=None, dtype="float32", progress=True):
    """Generate, cage, pose and deform a synthetic scan; write the results into ``outdir``.

    Parameters
    ----------
    outdir : str or os.PathLike
        Output folder, created if needed. Receives ``scan_rest.ply``, ``scan_deformed.ply``,
        ``cage_rest.ply``, ``cage_posed.ply`` and ``before_after.png``; ``scan_handles.ply``,
        ``cage_handles.ply`` and ``handles_before_after.png`` (:func:`handles_demo`); ``cage_auto.ply``,
        ``scan_auto_cage.ply`` and ``auto_cage_before_after.png`` (:func:`auto_cage_demo`); and the volume's.
    n_points : int
        Number of points of the synthetic scan.
    device : str, optional
        Engine device (see :func:`spacedeform.deform`); ``None`` picks the default.
    dtype : {"float32", "float64"}
        Precision on the device.
    progress : bool
        Show progress bars.

    Returns
    -------
    dict
        ``timings`` (seconds per step: ``generate``, ``deform``, ``write``, ``picture``,
        ``total``), ``paths`` (name -> pathlib.Path of each file written), ``n_points``,
        ``cage_vertices``, ``cage_triangles`` and ``outdir``.
    """
    from spacedeform.datasets import posed_cage, scan_cage, synthetic_scan

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    timings = {}
    start = time.perf_counter()

    def step(name, t0):
        timings[name] = time.perf_counter() - t0
        return time.perf_counter()

    t0 = time.perf_counter()
    scan = synthetic_scan(n_points)
    cage_vertices, cage_triangles = scan_cage()
    posed = posed_cage(cage_vertices)
    cage = Cage(cage_vertices, cage_triangles)
    t0 = step("generate", t0)
    print(f"generate: synthetic scan of {len(scan):,} points, cage of {len(cage_vertices)} vertices / "
          f"{len(cage_triangles)} triangles, posed (bent and twisted) ... {timings['generate']:.2f} s", flush=True)

    deformed = deform(scan, cage, posed, method="mvc", device=device, dtype=dtype, progress=progress,
                      distortion=True)
    t0 = step("deform", t0)
    print(f"bind+deform: mean value coordinates with exact Jacobians (normals, distortion), {len(scan):,} "
          f"points x {len(cage_vertices)} cage vertices ({dtype}) ... {timings['deform']:.2f} s", flush=True)

    paths = {
        "scan_rest": outdir / "scan_rest.ply",
        "scan_deformed": outdir / "scan_deformed.ply",
        "cage_rest": outdir / "cage_rest.ply",
        "cage_posed": outdir / "cage_posed.ply",
    }
    write(paths["scan_rest"], scan)
    write(paths["scan_deformed"], deformed)
    write(paths["cage_rest"], TriangleMesh(cage_vertices, cage_triangles))
    write(paths["cage_posed"], TriangleMesh(posed, cage_triangles))
    t0 = step("write", t0)
    print(f"write: {', '.join(p.name for p in paths.values())} in {outdir} ... {timings['write']:.2f} s", flush=True)

    paths["before_after"] = before_after_picture(outdir / "before_after.png", scan, deformed,
                                                 cage_vertices, posed, cage_triangles, colour_by="distortion")
    t0 = step("picture", t0)
    print(f"picture: {paths['before_after']} ... {timings['picture']:.2f} s", flush=True)

    paths.update(handles_demo(outdir, scan, cage, device=device, dtype=dtype, progress=progress))
    t0 = step("handles", t0)
    print(f"handles: the scan posed by three handles (its top pulled aside; ARAP of the cage, no hand-posed "
          f"cage); scan_handles.ply, cage_handles.ply, handles_before_after.png ... {timings['handles']:.2f} s",
          flush=True)

    try:
        import pymeshlab  # noqa: F401
    except ImportError:
        print("automatic cage: skipped (pymeshlab is not installed: pip install pymeshlab)", flush=True)
    else:
        paths.update(auto_cage_demo(outdir, scan, device=device, dtype=dtype, progress=progress))
        t0 = step("auto_cage", t0)
        print(f"automatic cage: a 150-vertex cage wrapped around the scan (sd.make_cage), bent and deformed; "
              f"cage_auto.ply, scan_auto_cage.ply, auto_cage_before_after.png ... {timings['auto_cage']:.2f} s",
              flush=True)

    try:
        import pyopenvdb  # noqa: F401
    except ImportError:
        print("volume: skipped (OpenVDB's Python module is not installed)", flush=True)
    else:
        paths.update(volume_demo(outdir, device=device, dtype=dtype, progress=progress))
        t0 = step("volume", t0)
        print(f"volume: fog sphere deformed by its bent, twisted cage; fog_rest.vdb, fog_deformed.vdb, "
              f"fog_before_after.png ... {timings['volume']:.2f} s", flush=True)
    timings["total"] = time.perf_counter() - start
    print(f"done in {timings['total']:.2f} s", flush=True)
    return {
        "outdir": outdir,
        "n_points": len(scan),
        "cage_vertices": len(cage_vertices),
        "cage_triangles": len(cage_triangles),
        "timings": timings,
        "paths": paths,
    }


def handles_demo(outdir, scan, cage, *, device=None, dtype="float32", progress=True):
    """The scan posed by three handles on it, with no posed cage given: its highest point pulled
    sideways by a quarter of its height, its lowest point and a point half-way up held, the cage
    posed by :class:`~spacedeform.CagePoser` (ARAP) and the scan deformed through it. Writes
    ``scan_handles.ply``, ``cage_handles.ply`` and ``handles_before_after.png``; returns the paths."""
    outdir = Path(outdir)
    points = scan.points
    height = float(np.ptp(points[:, 2]))
    middle = np.flatnonzero(np.abs(points[:, 2] - points[:, 2].min() - 0.5 * height) < 0.05 * height)
    rows = [int(np.argmax(points[:, 2])), int(np.argmin(points[:, 2])), int(middle[np.argmax(points[middle, 0])])]
    handles = points[rows]
    targets = handles + [[0.25 * height, 0.0, -0.05 * height], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    posed = CagePoser(cage, handles, energy="arap").solve(targets)
    moved = deform(scan, cage, posed, method="mvc", device=device, dtype=dtype, progress=progress)
    paths = {"scan_handles": outdir / "scan_handles.ply", "cage_handles": outdir / "cage_handles.ply"}
    write(paths["scan_handles"], moved)
    write(paths["cage_handles"], TriangleMesh(posed, cage.triangles))
    paths["handles_before_after"] = before_after_picture(
        outdir / "handles_before_after.png", scan, moved, cage.vertices, posed, cage.triangles,
        titles=("rest, three handles (red)", "posed by moving one handle"), markers=(handles, targets),
        suptitle="its cage posed by three handles (ARAP)")
    return paths


def auto_cage_demo(outdir, scan, *, device=None, dtype="float32", progress=True):
    """The scan caged automatically (:func:`~spacedeform.make_cage`, about 150 vertices) with no cage
    given, the cage bent by the demo's pose and the scan deformed through it. Writes ``cage_auto.ply``,
    ``scan_auto_cage.ply`` and ``auto_cage_before_after.png``; returns the paths."""
    from spacedeform.datasets import posed_cage

    outdir = Path(outdir)
    cage = make_cage(scan, vertices=150)
    for note in cage.notes:
        print(f"  {note}", flush=True)
    posed = posed_cage(cage.vertices)
    moved = deform(scan, cage, posed, method="mvc", device=device, dtype=dtype, progress=progress)
    paths = {"cage_auto": outdir / "cage_auto.ply", "scan_auto_cage": outdir / "scan_auto_cage.ply"}
    write(paths["cage_auto"], TriangleMesh(cage.vertices, cage.triangles))
    write(paths["scan_auto_cage"], moved)
    paths["auto_cage_before_after"] = before_after_picture(
        outdir / "auto_cage_before_after.png", scan, moved, cage.vertices, posed, cage.triangles,
        titles=(f"rest, its automatic cage ({len(cage.vertices)} vertices)", "deformed"),
        suptitle="an automatic cage (alpha wrap), bent and twisted")
    return paths


def _max_projection(grid, lo, size, axis=1):
    array = np.zeros((size,) * 3, dtype=np.float32)
    grid.copyToArray(array, ijk=tuple(int(v) for v in lo))
    return array.max(axis=axis)


def volume_demo(outdir, *, device=None, dtype="float32", progress=True, voxel_size=0.04):
    """A generated fog volume (noise-modulated sphere, made with OpenVDB) deformed by a bent and
    twisted icosphere cage; writes ``fog_rest.vdb``, ``fog_deformed.vdb`` and a before/after
    picture of maximum projections, ``fog_before_after.png``. Returns the paths."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from spacedeform.datasets import fog_sphere, volume_cage

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    fog = fog_sphere(1.0, voxel_size)
    vertices, triangles = volume_cage(fog, 2)
    h = vertices[:, 2] / np.abs(vertices[:, 2]).max()
    angle = 1.0 * h  # twisted about z, bent towards +x, stretched along z
    posed = np.stack([np.cos(angle) * vertices[:, 0] - np.sin(angle) * vertices[:, 1] + 0.9 * h ** 2,
                      np.sin(angle) * vertices[:, 0] + np.cos(angle) * vertices[:, 1],
                      1.35 * vertices[:, 2]], axis=1)
    rest = Volume([fog], {"creator": "spacedeform demo"})
    deformed = deform(rest, Cage(vertices, triangles), posed, device=device, dtype=dtype, progress=progress)
    print(deformed.report[0], flush=True)
    paths = {"fog_rest": outdir / "fog_rest.vdb", "fog_deformed": outdir / "fog_deformed.vdb"}
    write(paths["fog_rest"], rest)
    write(paths["fog_deformed"], deformed)
    size = int(np.ceil(4.4 / voxel_size))
    lo = np.full(3, -size // 2)
    fig = Figure(figsize=(10, 5), dpi=110)
    FigureCanvasAgg(fig)
    for k, (volume, title) in enumerate(((rest, "rest"), (deformed, "deformed"))):
        ax = fig.add_subplot(1, 2, k + 1)
        image = _max_projection(volume.grids[0], lo, size).T
        extent = [lo[0] * voxel_size, (lo[0] + size) * voxel_size, lo[2] * voxel_size, (lo[2] + size) * voxel_size]
        ax.imshow(image, origin="lower", cmap="inferno", extent=extent, vmin=0, vmax=1)
        cage_points = vertices if k == 0 else posed
        ax.plot(cage_points[:, 0], cage_points[:, 2], ".", color="c", markersize=2)
        ax.set_title(f"{title}: maximum density along y ({volume.grids[0].activeVoxelCount():,} active voxels)")
        ax.set_xlabel("x")
        ax.set_ylabel("z")
    fig.suptitle("spacedeform: fog volume deformed through its cage (inverse map, mean value coordinates)")
    path = outdir / "fog_before_after.png"
    with atomic_output(path) as handle:
        fig.savefig(handle, format="png")
    paths["fog_before_after"] = path
    return paths
