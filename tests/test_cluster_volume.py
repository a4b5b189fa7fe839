"""Volumes deformed by blocks of output leaves across a Dask cluster (spacedeform.deformation.cluster:
deform_volume_file): a generated .vdb of a fog grid, a level set and a vec3s grid on a LocalCluster of two
worker processes, against the single-process ``sd.deform`` active voxel by active voxel; a worker killed
mid-block; an interrupted run resumed; the command line with ``--workers``."""
import os
import signal
import time

import numpy as np
import pytest

pyopenvdb = pytest.importorskip("pyopenvdb")
distributed = pytest.importorskip("distributed")

import spacedeform as sd  # noqa: E402
from spacedeform.datasets import fog_sphere, level_set_sphere, swirl_velocity, volume_cage  # noqa: E402
from spacedeform.deformation.cluster import (VolumeBlockDeformer, deform_volume_file,  # noqa: E402
                                             deform_volume_on_cluster)
from spacedeform.deformation.volume.cage_map import CageMap  # noqa: E402
from spacedeform.deformation.volume.grid import GridDeformation  # noqa: E402
from spacedeform.mesh.cage import as_cage, posed_positions  # noqa: E402

NAMES = ["density", "surface", "vel"]


def bent(cage):
    """A posed cage that bends and stretches space (a non-affine map: no block is trivial)."""
    v = cage.vertices - cage.centre
    return cage.centre + v * [1.15, 1.0, 0.9] + 0.12 * np.sin(2.0 * v[:, [1, 2, 0]])


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cluster_volume")
    fog = fog_sphere(0.8, 0.1)
    volume = sd.Volume([fog, level_set_sphere(0.55, 0.1), swirl_velocity(0.8, 0.1)],
                       {"creator": "test_cluster_volume"})
    sd.write(folder / "in.vdb", volume)
    vertices, triangles = volume_cage(fog, 1)
    sd.write(folder / "cage.obj", sd.TriangleMesh(vertices, triangles))
    sd.write(folder / "posed.obj", sd.TriangleMesh(bent(sd.Cage(vertices, triangles)), triangles))
    cage = as_cage(str(folder / "cage.obj"))          # as the command line reads them
    posed = posed_positions(cage, str(folder / "posed.obj"))
    expected = sd.deform(sd.read(folder / "in.vdb"), cage, posed, progress=False)
    return folder, cage, posed, expected


def active_items(grid):
    """Sorted ``(min, max, value)`` of the grid's active voxels and tiles: equal lists, equal grids."""
    return sorted((tuple(item["min"]), tuple(item["max"]), item["value"]) for item in grid.citerOnValues())


def assert_same_volume(path, expected):
    got = sd.read(path)
    assert got.names == expected.names == NAMES
    assert got.metadata.get("creator") == "test_cluster_volume"
    for grid in expected.grids:
        out = got[grid.name]
        assert grid.activeVoxelCount() > 0
        assert out.gridClass == grid.gridClass and out.background == grid.background
        assert out.transform.voxelSize() == grid.transform.voxelSize()
        assert active_items(out) == active_items(grid), grid.name


def test_cluster_volume_is_the_single_process_volume(client, scene, tmp_path, engine):
    folder, cage, posed, expected = scene
    report = deform_volume_file(folder / "in.vdb", tmp_path / "out.vdb", cage, posed, client=client, progress=False)
    assert report["parts"] >= 3 * 4 and report["skipped"] == 0     # several blocks per grid
    assert_same_volume(tmp_path / "out.vdb", expected)
    assert not os.path.exists(tmp_path / "out.vdb.parts")            # blocks removed once merged
    for got, single in zip(report["grids"], expected.report):        # the blocks' counters add up
        assert (got.evaluated, got.converged, got.outside_cage, got.output_active) == \
               (single.evaluated, single.converged, single.outside_cage, single.output_active)
        assert got.max_residual == single.max_residual and got.lattice_nodes >= single.lattice_nodes


def test_single_process_file_and_bad_settings(scene, tmp_path, engine):
    folder, cage, posed, expected = scene
    report = deform_volume_file(folder / "in.vdb", tmp_path / "one.vdb", cage, posed, progress=False)
    assert "parts" not in report
    assert_same_volume(tmp_path / "one.vdb", expected)
    sd.deform_file(folder / "in.vdb", tmp_path / "file.vdb", cage, posed, progress=False)   # routes .vdb here
    assert_same_volume(tmp_path / "file.vdb", expected)
    with pytest.raises(ValueError, match="for point clouds"):
        sd.deform_file(folder / "in.vdb", tmp_path / "x.vdb", cage, posed, chunk_points=1000, progress=False)
    with pytest.raises(ValueError, match="need a cluster"):
        deform_volume_file(folder / "in.vdb", tmp_path / "x.vdb", cage, posed, resume=True, progress=False)
    sd.write(tmp_path / "points.ply", sd.PointCloud(np.zeros((4, 3))))
    with pytest.raises(ValueError, match="not a volume"):
        deform_volume_file(tmp_path / "points.ply", tmp_path / "x.vdb", cage, posed, progress=False)
    assert not (tmp_path / "x.vdb").exists()


def claimed(marker):
    """Whether this call made the folder ``marker`` (true once, in whichever worker comes first)."""
    try:
        os.mkdir(marker)
        return True
    except FileExistsError:
        return False


class KillingBlocks(VolumeBlockDeformer):
    """Kills its own worker in the first block it ever sees (a marker file), logs every block done."""

    def __init__(self, *args, marker, log, **kwargs):
        super().__init__(*args, **kwargs)
        self.marker, self.log = marker, log

    def __call__(self, name, leaves):
        if claimed(self.marker):
            os.kill(os.getpid(), signal.SIGKILL)
        result = super().__call__(name, leaves)
        open(os.path.join(self.log, f"{name}-{leaves[0][0]}-{leaves[0][1]}-{leaves[0][2]}"), "x").close()
        return result


def test_a_killed_worker_costs_only_its_block(client, scene, tmp_path, engine):
    folder, cage, posed, expected = scene
    os.makedirs(tmp_path / "log")
    pids = set(client.run(os.getpid).values())
    deformer = KillingBlocks(folder / "in.vdb", cage, posed, marker=str(tmp_path / "killed"), log=str(tmp_path / "log"))
    report = deform_volume_on_cluster(tmp_path / "out.vdb", deformer, client=client, progress=False)
    assert os.path.exists(tmp_path / "killed")
    client.wait_for_workers(2)
    assert set(client.run(os.getpid).values()) != pids                 # a worker process was replaced
    assert len(os.listdir(tmp_path / "log")) == report["parts"]         # each block computed once: none redone
    assert_same_volume(tmp_path / "out.vdb", expected)


class FailingBlocks(VolumeBlockDeformer):
    """Fails on the block of grid ``bad_grid`` that holds the output leaf ``bad_leaf`` (a broken run)."""

    def __init__(self, *args, bad_grid, bad_leaf, **kwargs):
        super().__init__(*args, **kwargs)
        self.bad_grid, self.bad_leaf = bad_grid, bad_leaf

    def __call__(self, name, leaves):
        if name == self.bad_grid and np.any(np.all(leaves == self.bad_leaf, axis=1)):
            raise RuntimeError("this block fails")
        return super().__call__(name, leaves)


def test_resume_keeps_the_finished_blocks(client, scene, tmp_path, engine):
    folder, cage, posed, expected = scene
    source = sd.read(folder / "in.vdb")
    last = GridDeformation(source["surface"], CageMap(cage, posed, "mvc", dtype="float32", device=None,
                                                      options={})).region()[-1]
    broken = FailingBlocks(folder / "in.vdb", cage, posed, bad_grid="surface", bad_leaf=last)
    with pytest.raises(RuntimeError, match="this block fails"):
        deform_volume_on_cluster(tmp_path / "out.vdb", broken, client=client, progress=False)
    assert not (tmp_path / "out.vdb").exists()
    done = None
    for _ in range(100):      # the blocks under way when the run failed finish on the cluster
        time.sleep(0.25)
        now = sorted(p for p in os.listdir(tmp_path / "out.vdb.parts") if p.endswith(".npz"))
        if now == done and not any(client.processing().values()):
            break
        done = now
    assert any(p.startswith("grid-000-") for p in done) and any(p.startswith("grid-001-") for p in done)
    with pytest.raises(ValueError, match="other settings"):
        deform_volume_file(folder / "in.vdb", tmp_path / "out.vdb", cage, posed, method="green", client=client,
                           resume=True, progress=False)
    report = deform_volume_file(folder / "in.vdb", tmp_path / "out.vdb", cage, posed, client=client, resume=True,
                                progress=False)
    assert report["skipped"] == len(done) < report["parts"]          # only the missing blocks were computed
    assert_same_volume(tmp_path / "out.vdb", expected)


def test_cli_volume_on_a_local_cluster(scene, tmp_path, engine, capsys):
    from spacedeform.cli.main import main

    folder, cage, posed, expected = scene
    assert main(["deform", "--cage", str(folder / "cage.obj"), "--posed", str(folder / "posed.obj"),
                 "--workers", "2", str(folder / "in.vdb"), str(tmp_path / "c.vdb")]) == 0
    assert "blocks" in capsys.readouterr().err
    assert_same_volume(tmp_path / "c.vdb", expected)
