"""Deformation on a Dask cluster (spacedeform.deformation.cluster): a LocalCluster on 127.0.0.1 of two
worker processes with one thread each; multi-chunk LAS, LAZ and PLY files and a directory of tiles
against the single-process result byte for byte; a worker killed mid-task; an interrupted run resumed."""
import filecmp
import os
import sys
import time
from pathlib import Path

import laspy
import numpy as np
import pytest

import spacedeform as sd
from spacedeform.datasets import posed_cage, synthetic_scan
from spacedeform.deformation.cluster import deform_on_cluster
from spacedeform.deformation.streaming import ChunkDeformer

from conftest import concave_cage

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_scale import KillingDeformer     # noqa: E402  (kills its worker once; workers import it too)

distributed = pytest.importorskip("distributed")

N = 9_000
CHUNK = 1_000        # nine parts (a part per 1000 points: fewer than N / (4 x 2 workers))


CAGE = concave_cage()
SCENE = (CAGE, posed_cage(CAGE.vertices))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cluster")
    scan = synthetic_scan(N, seed=11)
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = [0.0001] * 3, [0.0] * 3
    header.add_extra_dims([laspy.ExtraBytesParams("tag", "i4")])
    las = laspy.LasData(header)
    las.x, las.y, las.z = scan.points.T
    las.intensity, las.tag = np.arange(N) % 4000, np.arange(N) * 3
    las.gps_time = np.linspace(0, 1, N)
    las.write(str(folder / "scan.las"))
    las.write(str(folder / "scan.laz"))
    sd.write(folder / "scan.ply", scan)
    os.makedirs(folder / "tiles")
    for k in range(3):
        sd.write(folder / "tiles" / f"tile{k}.pcd", sd.PointCloud(scan.points[k::3], attributes={"k": np.full(N // 3, k)}))
    return folder


def _single(source, target):
    cage, posed = SCENE
    sd.deform_file(source, target, cage, posed, chunk_points=CHUNK, progress=False)


@pytest.mark.parametrize("name, output", [("scan.las", "out.las"), ("scan.laz", "out.laz"), ("scan.ply", "out.ply"),
                                          ("scan.laz", "out.ply"), ("scan.las", "out.laz")])
def test_cluster_output_is_the_single_process_output(client, files, tmp_path, name, output, engine):
    """LAS/LAZ into LAS/LAZ: the workers encode the output records; into another format: the points."""
    cage, posed = SCENE
    _single(files / name, tmp_path / ("single_" + output))
    report = sd.deform_file(files / name, tmp_path / output, cage, posed, chunk_points=CHUNK, client=client,
                            progress=False)
    assert report["parts"] == N // CHUNK and report["skipped"] == 0
    assert filecmp.cmp(tmp_path / ("single_" + output), tmp_path / output, shallow=False)
    assert not os.path.exists(tmp_path / (output + ".parts"))          # parts removed once assembled


def test_cluster_directory_of_tiles(client, files, tmp_path, engine):
    cage, posed = SCENE
    _single(files / "tiles", tmp_path / "single")
    report = sd.deform_file(files / "tiles", tmp_path / "out", cage, posed, chunk_points=CHUNK, client=client,
                            progress=False)
    assert report["files"] == 3
    for k in range(3):
        name = f"tile{k}.pcd"
        assert filecmp.cmp(tmp_path / "single" / name, tmp_path / "out" / name, shallow=False), name


def test_a_killed_worker_costs_only_its_part(client, files, tmp_path, engine):
    cage, posed = SCENE
    _single(files / "scan.laz", tmp_path / "single.laz")
    os.makedirs(tmp_path / "log")
    pids = set(client.run(os.getpid).values())
    deformer = KillingDeformer(cage, posed, marker=str(tmp_path / "killed"), log=str(tmp_path / "log"))
    report = deform_on_cluster(files / "scan.laz", tmp_path / "out.laz", deformer, None, client=client,
                               chunk_points=CHUNK, progress=False)
    assert os.path.exists(tmp_path / "killed")
    client.wait_for_workers(2)
    assert set(client.run(os.getpid).values()) != pids                # a worker process was replaced
    assert len(os.listdir(tmp_path / "log")) == report["parts"]        # each part deformed once: none redone
    assert filecmp.cmp(tmp_path / "single.laz", tmp_path / "out.laz", shallow=False)


class FailingDeformer(ChunkDeformer):
    """Fails on the chunk holding the point of index ``bad`` of the file (a broken run)."""

    def __init__(self, *args, bad_point, **kwargs):
        super().__init__(*args, **kwargs)
        self.bad_point = bad_point

    def __call__(self, cloud):
        if np.any(np.all(cloud.points == self.bad_point, axis=1)):
            raise RuntimeError("this part fails")
        return super().__call__(cloud)


def test_resume_keeps_the_finished_parts(client, files, tmp_path, engine):
    cage, posed = SCENE
    _single(files / "scan.las", tmp_path / "single.las")
    last = sd.read(files / "scan.las").points[-1]
    broken = FailingDeformer(cage, posed, bad_point=last)
    with pytest.raises(RuntimeError, match="this part fails"):
        deform_on_cluster(files / "scan.las", tmp_path / "out.las", broken, None, client=client, chunk_points=CHUNK,
                          progress=False)
    assert not (tmp_path / "out.las").exists()
    parts = tmp_path / "out.las.parts"
    for _ in range(100):      # the other parts, submitted already, finish on the cluster
        if len([p for p in os.listdir(parts) if p.startswith("part-")]) == N // CHUNK - 1:
            break
        time.sleep(0.1)
    with pytest.raises(ValueError, match="other settings"):
        sd.deform_file(files / "scan.las", tmp_path / "out.las", cage, posed, method="green", chunk_points=CHUNK,
                       client=client, resume=True, progress=False)
    report = sd.deform_file(files / "scan.las", tmp_path / "out.las", cage, posed, chunk_points=CHUNK, client=client,
                            resume=True, progress=False)
    assert report["skipped"] == N // CHUNK - 1                       # only the failed part was computed again
    assert filecmp.cmp(tmp_path / "single.las", tmp_path / "out.las", shallow=False)


def test_cli_local_cluster(files, tmp_path, engine):
    from spacedeform.cli.main import main

    cage = concave_cage()
    sd.write(tmp_path / "cage.obj", sd.TriangleMesh(cage.vertices, cage.triangles))
    sd.write(tmp_path / "posed.obj", sd.TriangleMesh(posed_cage(cage.vertices), cage.triangles))
    _single(files / "scan.ply", tmp_path / "single.ply")
    assert main(["deform", "--cage", str(tmp_path / "cage.obj"), "--posed", str(tmp_path / "posed.obj"), "--quiet",
                 "--workers", "2", "--chunk-points", str(CHUNK), str(files / "scan.ply"), str(tmp_path / "c.ply")]) == 0
    assert filecmp.cmp(tmp_path / "single.ply", tmp_path / "c.ply", shallow=False)
