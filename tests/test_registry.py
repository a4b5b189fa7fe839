"""The method registry: what each method declares is what its function takes, and bind, deform,
the volume map and the command line read it (a method added to the registry works everywhere)."""
import inspect
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import spacedeform as sd
from conftest import concave_cage, inside_points
from spacedeform.cli import main
from spacedeform.coordinates import METHODS, Coordinates, Method, Option, method_named
from spacedeform.coordinates.method import DOMAINS, STORAGES
from spacedeform.coordinates.mvc import mean_value_weights_numpy
from spacedeform.datasets import posed_cage, scan_cage
from spacedeform.mesh.queries import normalized_cage_frame

#: Everything ``import spacedeform as sd`` exported before the restructure (issue 12), and more.
PUBLIC_NAMES = ["Binding", "BindingError", "Cage", "CageError", "Coordinates", "DeviceError", "GeometryError",
                "GeometryFileError", "PointCloud", "PolygonSoup", "TriangleMesh", "Volume", "bind", "deform", "make_cage",
                "green_coordinates", "harmonic_coordinates", "mean_value_coordinates",
                "positive_mean_value_coordinates", "read", "write", "__version__"]


def test_public_api_is_kept():
    for name in PUBLIC_NAMES:
        assert name in sd.__all__ and hasattr(sd, name), name
    assert callable(sd.deform) and callable(sd.bind)
    assert sorted(sd.METHODS) == ["green", "harmonic", "mvc", "pmvc"]


@pytest.mark.parametrize("name", sorted(METHODS))
def test_declarations_match_the_functions(name):
    method = METHODS[name]
    assert method.name == name and method_named(name) is method
    assert method.domain in DOMAINS and method.storage in STORAGES
    parameters = inspect.signature(method.coordinates).parameters
    for keyword in ("dtype", "device", "progress") + method.keywords:
        assert keyword in parameters, f"{name} declares {keyword!r}, its function does not take it"
    undeclared = set(parameters) - {"points", "cage", "dtype", "device", "progress"} - set(method.keywords)
    assert not undeclared, f"{name}: undeclared keywords {undeclared}"
    assert ("outside" in method.option_names) == (method.domain == "inside")
    if method.weight_chunks is not None:
        chunk_parameters = inspect.signature(method.weight_chunks).parameters
        assert {"dtype", "device", "progress"} <= set(chunk_parameters)


def test_a_flag_means_one_option():
    flags = {}
    for method in METHODS.values():
        for option in method.options:
            if option.flag:
                assert flags.setdefault(option.flag, option.name) == option.name


def test_unknown_method_and_option_are_refused_by_name():
    cage = concave_cage()
    points = inside_points(cage, 5, np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown method 'nope'; available: green, harmonic, mvc, pmvc"):
        sd.bind(points, cage, method="nope")
    with pytest.raises(ValueError, match="method 'mvc' has no option 'resolution'"):
        sd.bind(points, cage, method="mvc", resolution=16)
    with pytest.raises(ValueError, match="method 'pmvc' has no option 'gradients'"):
        sd.deform(points, cage, cage, method="pmvc", gradients=True)


def _nearest_vertex_coordinates(points, cage, *, dtype="float32", device=None, progress=True, sharpness=1.0):
    """A toy method: MVC weights raised to ``sharpness`` and renormalised (computed by the twin)."""
    local_points, local_vertices = normalized_cage_frame(cage, np.asarray(points, dtype=np.float64))
    weights = np.abs(mean_value_weights_numpy(local_points, local_vertices, cage.triangles)) ** sharpness
    weights /= weights.sum(axis=1, keepdims=True)
    return Coordinates(weights, cage, "toy", {"sharpness": sharpness})


@pytest.fixture()
def toy(monkeypatch):
    method = Method(name="toy", title="toy coordinates", reference="(a test)",
                    coordinates=_nearest_vertex_coordinates, domain="everywhere", gradients=False,
                    face_weights=False, storage="vertex-major",
                    options=(Option("sharpness", "exponent of the weights", flag="--sharpness", type=float),))
    monkeypatch.setitem(METHODS, "toy", method)
    return method


def test_a_registered_method_works_in_bind_and_deform(toy):
    cage = concave_cage()
    points = inside_points(cage, 20, np.random.default_rng(1))
    posed = posed_cage(cage.vertices)
    binding = sd.bind(points, cage, method="toy", sharpness=1.0)
    assert binding.method == "toy" and binding.coordinates.parameters == {"sharpness": 1.0}
    moved = sd.deform(points, cage, posed, method="toy", sharpness=1.0)
    np.testing.assert_allclose(moved, binding.apply(posed), atol=1e-12)
    reference = sd.deform(points, cage, posed, method="mvc", device="numpy")
    np.testing.assert_allclose(moved, reference, atol=1e-9)   # sharpness 1: MVC inside the cage
    with pytest.raises(ValueError, match="method 'toy' has no gradients"):
        sd.deform(sd.PointCloud(points), cage, posed, method="toy", distortion=True)


def test_the_volume_map_reads_the_declarations(toy):
    from spacedeform.deformation.volume.cage_map import CageMap

    cage = concave_cage()
    posed = posed_cage(cage.vertices)
    toy_map = CageMap(cage, posed, "toy", dtype="float32", device="numpy", options={"sharpness": 1.0})
    assert not toy_map.has_gradients and toy_map.options == {"sharpness": 1.0}
    points = inside_points(cage, 10, np.random.default_rng(4))
    moved, jacobians = toy_map(points, jacobians=True)     # central differences: no gradients
    np.testing.assert_allclose(moved, sd.deform(points, cage, posed, device="numpy"), atol=1e-9)
    assert jacobians.shape == (10, 3, 3) and np.isfinite(jacobians).all()
    inside_only = CageMap(cage, posed, "pmvc", dtype="float32", device=None, options={})
    assert inside_only.options == {"outside": "mvc"}     # defined inside only: MVC carries the map outside
    with pytest.raises(ValueError, match="method 'green' has no option 'resolution'"):
        CageMap(cage, posed, "green", dtype="float32", device=None, options={"resolution": 8})


def test_a_registered_method_has_its_command_line_flags(toy, tmp_path, capsys):
    vertices, triangles = scan_cage()
    sd.write(tmp_path / "rest.obj", sd.TriangleMesh(vertices, triangles))
    points = inside_points(sd.Cage(vertices, triangles), 50, np.random.default_rng(2))
    sd.write(tmp_path / "points.xyz", sd.PointCloud(points))
    assert main(["bind", "--cage", str(tmp_path / "rest.obj"), "--method", "toy", "--sharpness", "2",
                 "--quiet", str(tmp_path / "points.xyz"), str(tmp_path / "b.npz")]) == 0
    assert sd.Binding.load(tmp_path / "b.npz").coordinates.parameters == {"sharpness": 2.0}
    assert main(["bind", "--cage", str(tmp_path / "rest.obj"), "--method", "mvc", "--sharpness", "2",
                 "--quiet", str(tmp_path / "points.xyz"), str(tmp_path / "c.npz")]) == 1
    assert "--sharpness does not apply to method mvc (it is an option of toy)" in capsys.readouterr().err
    assert not (tmp_path / "c.npz").exists()


def test_command_line_flags_are_checked_against_the_method(tmp_path, capsys):
    vertices, triangles = scan_cage()
    sd.write(tmp_path / "rest.obj", sd.TriangleMesh(vertices, triangles))
    points = inside_points(sd.Cage(vertices, triangles), 30, np.random.default_rng(3))
    sd.write(tmp_path / "points.xyz", sd.PointCloud(points))
    common = ["bind", "--cage", str(tmp_path / "rest.obj"), "--quiet", "--device", "numpy"]
    assert main(common + ["--method", "mvc", "--resolution", "16", str(tmp_path / "points.xyz"),
                          str(tmp_path / "a.npz")]) == 1
    assert "--resolution does not apply to method mvc (it is an option of harmonic, pmvc)" in capsys.readouterr().err
    assert main(common + ["--method", "pmvc", "--gradients", str(tmp_path / "points.xyz"),
                          str(tmp_path / "a.npz")]) == 1
    assert "method pmvc has no gradients" in capsys.readouterr().err
    assert main(["bind", "--cage", str(tmp_path / "rest.obj"), "--quiet", "--method", "pmvc", "--resolution", "8",
                 "--form", "displacement", "--quadrature", "moment", str(tmp_path / "points.xyz"),
                 str(tmp_path / "p.npz")]) == 0
    parameters = sd.Binding.load(tmp_path / "p.npz").coordinates.parameters
    assert parameters["form"] == "displacement" and parameters["quadrature"] == "moment"
    assert parameters["resolution"] == 8


def test_no_import_cycles():
    """Imports point one way, function-level ones included (the shared tool of the project)."""
    candidates = [Path(__file__).resolve().parents[2] / "shared", Path("/work/shared")]
    tool = next((c / "tools" / "import_cycles.py" for c in candidates if (c / "tools" / "import_cycles.py").is_file()),
                None)
    if tool is None:
        pytest.skip("the shared import-cycle tool is not on this machine")
    package = Path(sd.__file__).resolve().parent
    result = subprocess.run([sys.executable, str(tool), package.name], cwd=package.parent,
                            capture_output=True, text=True)
    assert result.returncode == 0 and not result.stdout.strip(), result.stdout


def test_kernel_files_have_no_tolerance_defaults(engine):
    """The re-evaluation thresholds have one value, on the host: a kernel built without them fails."""
    import pyopencl as cl

    from spacedeform.backend.engine import kernel_source

    for name in ("mvc", "green"):
        assert "#define ERROR_TOLERANCE" not in kernel_source(name)
        assert '#include "tolerances.cl"' in (Path(__file__).resolve().parents[1] / "kernels" / f"{name}.cl").read_text()
    with pytest.raises(cl.RuntimeError, match="spacedeform.tolerances"):
        cl.Program(engine.context, kernel_source("mvc")).build(options=["-DREAL=float", "-DLANES=16"])
