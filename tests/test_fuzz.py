"""Damaged and hostile files: every reader refuses them cleanly or reads correct geometry.

Each shared-data file and each format spacedeform writes is damaged by seeded mutations (truncations,
bit flips, overwritten runs, huge counts in headers, NaN and infinite numbers); empty files, a directory
and a FIFO stand in for files too. Every case is read in a worker process (``tests/fuzz_worker.py``)
under an address-space limit and a time limit, and must end in the reader's documented error or in a
read whose values are finite. ``--fuzz-cases N`` sets the damaged variants per file (a long run:
``pytest tests/test_fuzz.py --fuzz-cases 200``).
"""
import importlib.util
import io
import json
import os
import random
import re
import select
import shutil
import struct
import subprocess
import sys
import tempfile
import zipfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import spacedeform as sd
from spacedeform.datasets import SHARED_FILES, icosphere
from spacedeform.deformation.binding import bind

from conftest import shared_data, shared_data_dir

WORKER = Path(__file__).with_name("fuzz_worker.py")
#: Address space a worker may map beyond what it holds after its imports.
MEMORY_ALLOWANCE = 2 << 30
#: Seconds a worker may take to answer one case (more than the tetrahedral reader's own limit), and to start.
CASE_SECONDS, START_SECONDS = 40, 120
#: Shared files larger than this are fuzzed as a prefix of this many bytes (text formats), or with
#: a quarter of the cases (binary formats).
PREFIX = 256 << 10
WORKERS = 2
#: Cage files among the shared data, also read by Cage.load.
SHARED_CAGES = ("cages-gc-bar/bar_cage_3d.obj", "cages-mvc-horse/Horse_2_Cage.obj",
                "cages-tri-misc/bunny-cage-robust.obj", "cages-tri-misc/hand_bones_bounding-proxy.obj")
#: Shared files that are refused as they are (a double grid, which spacedeform does not handle).
REFUSED_INTACT = ("vdb/smoke_double_dense.vdb",)
TEXT_FORMATS = (".obj", ".off", ".xyz", ".mesh", ".msh", ".vtk", ".node", ".ele", ".json", ".csv")
HUGE = (b"4294967295", b"2147483648", b"99999999999999999999", b"-1", b"1e30")
NON_FINITE = (b"nan", b"inf", b"-inf", b"1e999", b"NaN")


@dataclass
class Source:
    """A file to damage: ``files`` (name -> bytes) written side by side, ``target`` the one damaged,
    ``read`` the one passed to ``reader`` (a key of ``fuzz_worker.READERS``)."""

    name: str
    reader: str
    files: dict
    target: str
    read: str

    @property
    def costly(self):
        """Read through a child process of its own (tetrahedral files, 0.5 s a read): a quarter of the cases."""
        return os.path.splitext(self.read)[1] in (".mesh", ".msh", ".vtk", ".node")

    @property
    def text(self):
        return os.path.splitext(self.target)[1] in TEXT_FORMATS or self.files[self.target][:4] in (b"ply\n", b"ply\r")


# ---- the corpus ------------------------------------------------------------------------------------

def _lzf_literals(data):
    """LZF stream of literal runs only (valid input for any LZF decoder)."""
    out = bytearray()
    for start in range(0, len(data), 32):
        chunk = data[start:start + 32]
        out += bytes([len(chunk) - 1]) + chunk
    return bytes(out)


def _pcd(cloud, mode):
    fields = ("x", "y", "z", "intensity")
    table = np.column_stack([cloud.points, cloud.attributes["intensity"]]).astype(np.float32)
    head = (f"VERSION 0.7\nFIELDS {' '.join(fields)}\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
            f"WIDTH {len(table)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(table)}\nDATA {mode}\n").encode()
    if mode == "ascii":
        return head + "".join(" ".join(f"{v:.7g}" for v in row) + "\n" for row in table).encode()
    raw = np.ascontiguousarray(table.T).tobytes()                      # one field after the other
    packed = _lzf_literals(raw)
    return head + struct.pack("<II", len(packed), len(raw)) + packed


def _ascii_stl(soup):
    lines = ["solid fuzz"]
    for triangle in soup.corners:
        lines += ["facet normal 0 0 0", "outer loop"] + [f"vertex {x!r} {y!r} {z!r}" for x, y, z in triangle] + [
            "endloop", "endfacet"]
    return ("\n".join(lines + ["endsolid fuzz"]) + "\n").encode()


def _tet_mesh():
    v = np.array([[x, y, z] for x in (0.0, 1.0) for y in (0.0, 1.0) for z in (0.0, 1.0)])
    tets = [[0, 1, 3, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 6, 4, 7], [0, 4, 5, 7], [0, 5, 1, 7]]
    return sd.TetMesh(v, tets, vertex_attributes={"temperature": np.linspace(0, 1, 8)})


def written_sources(folder):
    """One Source per format spacedeform writes (small files, written by sd.write where it writes them)."""
    rng = np.random.default_rng(7)
    vertices, triangles = icosphere(1, 1.0)
    mesh = sd.TriangleMesh(vertices, triangles)
    points = rng.uniform(-0.5, 0.5, size=(40, 3))
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    attributes = {"intensity": rng.uniform(0, 1, 40).astype(np.float32),
                  "classification": rng.integers(0, 9, 40).astype(np.uint8)}
    cloud = sd.PointCloud(points, normals=normals, attributes=attributes)
    plain = sd.PointCloud(points, attributes={"intensity": attributes["intensity"]})
    written = {
        "cloud_binary.ply": cloud,
        "cloud_ascii.ply": sd.PointCloud(points, normals=normals, attributes=attributes,
                                         source={"format": "ply", "text": True}),
        "mesh.ply": mesh, "cloud.pcd": cloud, "cloud.xyz": sd.PointCloud(points, normals=normals),
        "cloud.las": plain, "cloud.laz": plain, "mesh.obj": mesh, "mesh.off": mesh, "mesh.stl": mesh,
        "tets.mesh": _tet_mesh(), "tets.msh": _tet_mesh(), "tets.vtk": _tet_mesh(), "tets.node": _tet_mesh(),
    }
    try:
        from spacedeform.datasets import fog_sphere, level_set_sphere, swirl_velocity
        written["volume.vdb"] = sd.Volume([fog_sphere(0.4, 0.1), level_set_sphere(0.4, 0.1),
                                           swirl_velocity(0.4, 0.1)], {"creator": "fuzz"})
    except ImportError:                                      # no pyopenvdb on this machine
        pass
    for name, geometry in written.items():
        sd.write(folder / name, geometry)
    contents = {name: (folder / name).read_bytes() for name in written}
    contents["tets.ele"] = (folder / "tets.ele").read_bytes()
    contents["cloud_ascii.pcd"] = _pcd(plain, "ascii")
    contents["cloud_compressed.pcd"] = _pcd(plain, "binary_compressed")
    contents["mesh_ascii.stl"] = _ascii_stl(sd.read(folder / "mesh.stl"))
    bind(points, sd.Cage(vertices * 2.0, triangles), device="numpy", progress=False).save(folder / "b.npz")
    contents["binding.npz"] = (folder / "b.npz").read_bytes()
    contents["handles.json"] = json.dumps({"handles": [{"vertex": 3, "target": [0.1, 0.2, 1.5]},
                                                       {"point": [0.0, 0.1, 0.2], "target": [0.0, 0.1, 0.4]}]}).encode()
    contents["handles_vertex.csv"] = b"vertex,tx,ty,tz\n3,0.1,0.2,1.5\n7,0.0,0.0,-1.25\n"
    contents["handles_point.csv"] = b"x,y,z,tx,ty,tz\n0.0,0.1,0.2,0.0,0.1,0.4\n"
    sources = []
    for name, data in sorted(contents.items()):
        extension = os.path.splitext(name)[1]
        if extension == ".ele":
            continue
        reader = {".npz": "binding", ".json": "handles", ".csv": "handles"}.get(extension, "geometry")
        if extension == ".node":
            pair = {"tets.node": data, "tets.ele": contents["tets.ele"]}
            sources += [Source("written/tets.node", reader, pair, "tets.node", "tets.node"),
                        Source("written/tets.ele", reader, pair, "tets.ele", "tets.node")]
            continue
        sources.append(Source(f"written/{name}", reader, {name: data}, name, name))
    sources.append(Source("written/cage.obj", "cage", {"cage.obj": contents["mesh.obj"]}, "cage.obj", "cage.obj"))
    return sources


def shared_sources():
    """One Source per registered shared-data file (and the cage files once more, read as cages)."""
    root = shared_data_dir()
    if root is None:
        return []
    out = []
    for relative in sorted(SHARED_FILES):
        name = os.path.basename(relative)
        readers = ("geometry", "cage") if relative in SHARED_CAGES else ("geometry",)
        for reader in readers:
            out.append(Source(f"shared/{relative}" + (" as cage" if reader == "cage" else ""), reader,
                              {name: relative}, name, name))
    return out


# ---- the mutations ---------------------------------------------------------------------------------

def truncate(data, rng, text):
    return data[:rng.randrange(len(data))], "truncated"


def flip(data, rng, text):
    out = bytearray(data)
    spots = [rng.randrange(len(out)) for _ in range(rng.randint(1, 8))]
    for spot in spots:
        out[spot] ^= 1 << rng.randrange(8)
    return bytes(out), f"bits flipped at {spots}"


def overwrite(data, rng, text):
    out = bytearray(data)
    start, length = rng.randrange(len(out)), rng.randint(1, 64)
    out[start:start + length] = bytes(rng.randrange(256) for _ in range(length))
    return bytes(out[:len(data)]), f"{length} bytes overwritten at {start}"


def huge_count(data, rng, text):
    head = data[:1024]
    numbers = [m.span() for m in re.finditer(rb"\d+", head)][:16] if text else []   # the header's first
    if numbers:
        start, stop = rng.choice(numbers)
        value = rng.choice(HUGE)
        return data[:start] + value + data[stop:], f"number at {start} replaced by {value.decode()}"
    start = rng.randrange(max(1, min(len(data) - 4, 512)))
    value = rng.choice((0xFFFFFFFF, 0x7FFFFFFF, 0x80000000, 0x40000000))
    size = rng.choice((4, 8))
    word = value.to_bytes(4, "little") + (b"\x00\x00\x00\x00" if size == 8 else b"")
    return data[:start] + word + data[start + size:], f"{size}-byte word at {start} set to {value:#x}"


def non_finite(data, rng, text):
    if text:
        numbers = [m.span() for m in re.finditer(rb"-?\d+\.\d+(?:[eE][-+]?\d+)?", data)]
        if numbers:
            start, stop = rng.choice(numbers[len(numbers) // 10:])
            value = rng.choice(NON_FINITE)
            return data[:start] + value + data[stop:], f"number at {start} replaced by {value.decode()}"
    start = rng.randrange(min(64, len(data) - 1), max(len(data) - 8, 65))
    value = rng.choice((float("nan"), float("inf"), -float("inf")))
    word = struct.pack(rng.choice(("<f", "<d")), value)
    return data[:start] + word + data[start + len(word):], f"{value} ({len(word)} bytes) written at {start}"


MUTATIONS = (truncate, flip, overwrite, huge_count, non_finite)


@dataclass
class Case:
    source: Source
    label: str
    files: dict          # name -> bytes, or "directory" / "fifo" for what stands in for a file
    expect_read: bool = False


def cases(source, count, data):
    """The intact file (which must read, unless it is in REFUSED_INTACT) and ``count`` seeded mutations of
    ``source``'s target (of its first PREFIX bytes for a large text file; a quarter as many for a large
    binary one or a costly reader)."""
    files = dict(data)
    big = len(files[source.target]) > PREFIX
    if big and source.text:
        files[source.target] = files[source.target][:PREFIX]
    intact = not any(source.name.endswith(name) for name in REFUSED_INTACT)
    out = [Case(source, "intact", dict(data), expect_read=intact)]
    for index in range(max(1, count // 4) if (big and not source.text) or source.costly else count):
        rng = random.Random(f"{source.name}:{index}")
        mutation = MUTATIONS[index % len(MUTATIONS)]
        damaged, what = mutation(files[source.target], rng, source.text)
        out.append(Case(source, f"case {index}: {what}", dict(files, **{source.target: damaged})))
    return out


def special_cases(source):
    """An empty file, a directory and a FIFO in place of ``source``'s target."""
    return [Case(source, "empty file", dict(source.files, **{source.target: b""})),
            Case(source, "directory", dict(source.files, **{source.target: "directory"})),
            Case(source, "fifo", dict(source.files, **{source.target: "fifo"}))]


# ---- the workers -----------------------------------------------------------------------------------

class Worker:
    """One ``fuzz_worker.py`` process; restarted after a crash or a hang."""

    def __init__(self):
        self.log = tempfile.TemporaryFile(mode="w+")
        self.process = None

    def start(self):
        self.process = subprocess.Popen([sys.executable, str(WORKER), str(MEMORY_ALLOWANCE)], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, stderr=self.log, text=True,
                                        env=dict(os.environ, MALLOC_ARENA_MAX="2"))
        ready = self._line(START_SECONDS)
        if not ready or "ready" not in ready:
            raise RuntimeError(f"fuzz worker did not start: {self._stderr()}")

    def _line(self, seconds):
        readable, _, _ = select.select([self.process.stdout], [], [], seconds)
        return self.process.stdout.readline() if readable else None

    def _stderr(self):
        self.log.seek(0)
        text = self.log.read()[-600:]
        self.log.seek(0)
        self.log.truncate()
        return text.strip()

    def ask(self, request):
        if self.process is None or self.process.poll() is not None:
            self.start()
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()
        line = self._line(CASE_SECONDS)
        if line:
            return json.loads(line)
        if line is None:
            self.process.kill()
            outcome = {"outcome": "hang", "message": f"no answer within {CASE_SECONDS} s"}
        else:
            outcome = {"outcome": "crash", "message": f"worker exit status {self.process.wait()}"}
        self.process.wait()
        outcome["message"] += f"; stderr: {self._stderr()}"
        self.process = None
        return outcome

    def close(self):
        if self.process is not None:
            self.process.kill()
            self.process.wait()
        self.log.close()


class Pool:
    """WORKERS workers, each fed its share of the cases by a thread of its own."""

    def __init__(self):
        self.workers = [Worker() for _ in range(WORKERS)]

    def run(self, folder, all_cases):
        """The answers to ``all_cases``, in order (case ``i`` written in ``folder / str(i)``)."""
        answers = [None] * len(all_cases)

        def share(worker, first):
            for index in range(first, len(all_cases), WORKERS):
                answers[index] = self._run_case(worker, folder / str(index), all_cases[index])

        with ThreadPoolExecutor(WORKERS) as executor:
            for future in [executor.submit(share, worker, k) for k, worker in enumerate(self.workers)]:
                future.result()
        return answers

    @staticmethod
    def _run_case(worker, folder, case):
        folder.mkdir(parents=True)
        for name, content in case.files.items():
            path = folder / name
            if content == "directory":
                path.mkdir()
            elif content == "fifo":
                os.mkfifo(path)
            else:
                path.write_bytes(content)
        answer = worker.ask({"reader": case.source.reader, "path": str(folder / case.source.read)})
        for name in case.files:
            path = folder / name
            path.rmdir() if path.is_dir() else path.unlink()
        folder.rmdir()
        return answer

    def close(self):
        for worker in self.workers:
            worker.close()


@pytest.fixture(scope="module")
def pool():
    workers = Pool()
    yield workers
    workers.close()


def _check(source, all_cases, answers):
    failures = []
    for case, answer in zip(all_cases, answers):
        if case.label == "intact" and (answer["outcome"] == "read") != case.expect_read:
            failures.append(f"{case.label}: the intact file {'did not read' if case.expect_read else 'read'}: {answer}")
        elif answer["outcome"] not in ("read", "refused"):
            failures.append(f"{case.label}: {answer['outcome']}: {answer.get('type', '')}: {answer['message']} "
                            f"{answer.get('where', '')}")
        elif case.label in ("directory", "fifo") and answer["outcome"] != "refused":
            failures.append(f"{case.label}: read as if it were a file")
    assert not failures, f"{source.name} ({source.reader}):\n" + "\n".join(failures)


def _contents(source):
    if source.name.startswith("shared/"):
        return {name: shared_data(relative).read_bytes() for name, relative in source.files.items()}
    return source.files


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    return {source.name: source for source in written_sources(tmp_path_factory.mktemp("written"))}


#: What written_sources makes (the VDB file only where pyopenvdb is).
WRITTEN = ("binding.npz", "cage.obj", "cloud.las", "cloud.laz", "cloud.pcd", "cloud.xyz", "cloud_ascii.pcd",
           "cloud_ascii.ply", "cloud_binary.ply", "cloud_compressed.pcd", "handles.json", "handles_point.csv",
           "handles_vertex.csv", "mesh.obj", "mesh.off", "mesh.ply", "mesh.stl", "mesh_ascii.stl", "tets.ele",
           "tets.mesh", "tets.msh", "tets.node", "tets.vtk", "volume.vdb")


def test_the_corpus_has_every_written_format(written):
    made = {name.split("/", 1)[1] for name in written}
    vdb = importlib.util.find_spec("pyopenvdb") is not None
    assert made == set(WRITTEN) - (set() if vdb else {"volume.vdb"})


@pytest.mark.parametrize("name", WRITTEN)
def test_written_formats_survive_damage(name, written, pool, tmp_path, request):
    if f"written/{name}" not in written:
        pytest.skip(f"{name} cannot be written here (no pyopenvdb)")
    source = written[f"written/{name}"]
    all_cases = cases(source, request.config.getoption("--fuzz-cases"), source.files) + special_cases(source)
    _check(source, all_cases, pool.run(tmp_path, all_cases))


@pytest.mark.parametrize("source", shared_sources() or [None], ids=lambda s: "no-shared-data" if s is None else s.name)
def test_shared_files_survive_damage(source, pool, tmp_path, request):
    if source is None:
        pytest.skip("shared test data not available")
    contents = _contents(source)
    all_cases = cases(source, request.config.getoption("--fuzz-cases"), contents)
    _check(source, all_cases, pool.run(tmp_path, all_cases))


def _las_with_vlr_count(folder, count):
    sd.write(folder / "c.las", sd.PointCloud(np.zeros((3, 3)) + [1.0, 2.0, 3.0]))
    data = bytearray((folder / "c.las").read_bytes())
    data[100:104] = struct.pack("<I", count)
    return {"c.las": bytes(data)}


def _vdb_with_nan(folder):
    vdb = pytest.importorskip("pyopenvdb")
    grid = vdb.FloatGrid()
    grid.name = "density"
    grid.getAccessor().setValueOn((1, 2, 3), float("nan"))
    sd.write(folder / "nan.vdb", sd.Volume([grid]))
    return {"nan.vdb": (folder / "nan.vdb").read_bytes()}


def _npz_with_a_huge_shape(folder):
    member = io.BytesIO()
    np.lib.format.write_array_header_1_0(member, {"descr": "<f8", "fortran_order": False, "shape": (10 ** 12, 3)})
    member.write(bytes(48))
    with zipfile.ZipFile(folder / "b.npz", "w") as archive:
        archive.writestr("weights.npy", member.getvalue())
    return {"b.npz": (folder / "b.npz").read_bytes()}


def _tetgen_without_elements(folder):
    sd.write(folder / "t.node", _tet_mesh())
    return {"t.node": (folder / "t.node").read_bytes(), "t.ele": b"# nothing but a comment\n\n"}


HOSTILE = {   # name -> (reader, the file read, its files, what the refusal must say)
    "OFF with huge counts": ("geometry", "m.off", lambda f: {"m.off": b"OFF\n4294967295 4294967295 0\n0 0 0\n"},
                             r"header announces 4294967295 vertices"),
    "ascii PLY with a huge count": ("geometry", "c.ply", lambda f: {"c.ply": b"ply\nformat ascii 1.0\nelement vertex "
                                    b"4294967295\nproperty float x\nproperty float y\nproperty float z\n"
                                    b"end_header\n0 0 0\n"}, r"'vertex' announces 4294967295 rows"),
    "binary PLY with a huge count": ("geometry", "c.ply", lambda f: {"c.ply": b"ply\nformat binary_little_endian 1.0\n"
                                     b"element vertex 4000000000\nproperty double x\nproperty double y\n"
                                     b"property double z\nend_header\n" + bytes(24)}, r"announces 4000000000 rows"),
    "LAS with 2^31 VLRs": ("geometry", "c.las", lambda f: _las_with_vlr_count(f, 0x7FFFFFFF),
                           r"VLR 0 of 2147483647 runs past the point data"),
    "PCD announcing 4e9 points": ("geometry", "c.pcd", lambda f: {"c.pcd": b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
                                  b"WIDTH 4000000000\nHEIGHT 1\nPOINTS 4000000000\nDATA binary\n" + bytes(12)},
                                  r"4000000000 points need"),
    "VDB with a NaN voxel": ("geometry", "nan.vdb", _vdb_with_nan, r"grid 'density', buffers: 1 non-finite"),
    "binding member claiming 3e12 values": ("binding", "b.npz", _npz_with_a_huge_shape,
                                            r"member 'weights.npy': a float64 array of shape \(1000000000000, 3\)"),
    "JSON nested 100,000 deep": ("handles", "h.json", lambda f: {"h.json": b"[" * 100_000 + b"]" * 100_000},
                                 r"not valid JSON \(RecursionError"),
    "TetGen element file without elements": ("geometry", "t.node", _tetgen_without_elements,
                                             r"t.ele: empty TetGen file"),
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_files_are_refused_naming_what_is_wrong(name, pool, tmp_path):
    reader, target, make, message = HOSTILE[name]
    made = tmp_path / "made"
    made.mkdir()
    files = make(made)
    source = Source(f"hostile/{name}", reader, files, target, target)
    [answer] = pool.run(tmp_path, [Case(source, name, files)])
    assert answer["outcome"] == "refused" and re.search(message, answer["message"]), answer


@pytest.mark.parametrize("codec,bits", [(codec, bits) for codec in ("none", "zip", "blosc", "active")
                                        for bits in (32, 16)])
def test_vdb_codecs_read_alike_and_survive_damage(codec, bits, pool, tmp_path, request):
    """Files OpenVDB writes uncompressed, zlib, blosc or active-mask compressed, in full or half floats
    (``vdb_tool``), walk and read to the values written; damaged, they are refused or read finite."""
    tool = shutil.which("vdb_tool")
    if tool is None:
        pytest.skip("vdb_tool (libopenvdb-tools) not installed")
    from spacedeform.datasets import fog_sphere, level_set_sphere, swirl_velocity

    original = sd.Volume([fog_sphere(0.5, 0.05), level_set_sphere(0.5, 0.05), swirl_velocity(0.5, 0.05)])
    sd.write(tmp_path / "in.vdb", original)
    subprocess.run([tool, "-read", str(tmp_path / "in.vdb"), "-write", f"codec={codec}", f"bits={bits}",
                    str(tmp_path / "out.vdb")], check=True, capture_output=True)
    back = sd.read(tmp_path / "out.vdb")
    for grid in original.grids:
        (lo, hi), copy = grid.evalActiveVoxelBoundingBox(), back[grid.name]
        shape = tuple(b - a + 1 for a, b in zip(lo, hi)) + (() if isinstance(grid.background, float) else (3,))
        expected, found = np.zeros(shape, np.float32), np.zeros(shape, np.float32)
        grid.copyToArray(expected, ijk=lo)
        copy.copyToArray(found, ijk=lo)
        np.testing.assert_allclose(found, expected, atol=0 if bits == 32 else 2e-3 * np.abs(expected).max())
    source = Source(f"vdb_tool/{codec}_{bits}.vdb", "geometry", {"v.vdb": (tmp_path / "out.vdb").read_bytes()},
                    "v.vdb", "v.vdb")
    all_cases = cases(source, max(2, request.config.getoption("--fuzz-cases") // 4), source.files)
    _check(source, all_cases, pool.run(tmp_path / "cases", all_cases))
