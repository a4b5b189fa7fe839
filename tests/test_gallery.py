"""The documentation's runnable parts: every gallery example (docs/examples/plot_*.py) and the
README's Python and command-line examples, each run in a subprocess as a user would run it, on
the device the kernel tests use (its name is in the test ids)."""
import os
import re
import subprocess
import sys
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

import spacedeform as sd
from spacedeform.datasets import synthetic_scan

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "docs" / "examples").glob("plot_*.py"))
SLOW = {"plot_methods", "plot_make_cage", "plot_volume", "plot_lidar_tile"}   # 6 to 10 s each here

# Runs one example as __main__ with matplotlib's non-interactive backend, then saves every figure
# it left open (sphinx-gallery scrapes the same figures) as figure_<n>.png in the working folder.
RUNNER = """
import runpy, sys
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
runpy.run_path(sys.argv[1], run_name="__main__")
for number in plt.get_fignums():
    plt.figure(number).savefig(f"figure_{number}.png", dpi=50)
"""


def _run(arguments, folder, engine, timeout=300):
    env = dict(os.environ, MPLBACKEND="Agg", SPACEDEFORM_DEVICE=engine.device.name.strip())
    return subprocess.run(arguments, cwd=folder, env=env, capture_output=True, text=True, timeout=timeout)


def test_the_gallery_has_every_example():
    names = {path.stem for path in EXAMPLES}
    assert {"plot_methods", "plot_lidar_tile", "plot_volume", "plot_jacobians", "plot_harmonic_grid",
            "plot_bind_apply", "plot_cage_poser", "plot_make_cage", "plot_fit", "plot_streamed_file",
            "plot_animation"} <= names


@pytest.mark.parametrize("example", [pytest.param(path, id=path.stem, marks=[pytest.mark.slow] if path.stem in SLOW else [])
                                     for path in EXAMPLES])
def test_example_runs_and_draws_its_figure(example, engine, tmp_path):
    result = _run([sys.executable, "-c", RUNNER, str(example)], tmp_path, engine)
    assert result.returncode == 0, f"{example.name} failed:\n{result.stderr[-3000:]}"
    figures = sorted(tmp_path.glob("figure_*.png"))
    assert figures, f"{example.name} drew no figure"
    for figure in figures:
        pixels = matplotlib.image.imread(figure)
        assert pixels.shape[0] > 100 and pixels.shape[1] > 100
        assert np.ptp(pixels[..., :3]) > 0.5, f"{figure.name} of {example.name} is blank"
    assert not [p for p in tmp_path.iterdir() if p.suffix != ".png"], "an example left files behind"


def _readme_block(language, containing):
    text = (ROOT / "README.md").read_text()
    blocks = [block for block in re.findall(rf"```{language}\n(.*?)```", text, flags=re.S) if containing in block]
    assert len(blocks) == 1, f"the README should have one {language} block with {containing!r}, it has {len(blocks)}"
    return blocks[0]


def test_readme_is_short_and_its_examples_run(engine, tmp_path):
    text = (ROOT / "README.md").read_text()
    assert len(text) < 6000, f"README.md has {len(text)} characters"
    for link in re.findall(r"\]\(((?:docs|benchmarks)/[^)#]+)", text):
        assert (ROOT / link).exists(), f"README links to {link}, which does not exist"
    pictures = re.findall(r"!\[[^]]*\]\(([^)]+\.png)\)", text)
    assert len(pictures) == 1 and (ROOT / pictures[0]).stat().st_size < 150_000, pictures
    python = _readme_block("python", "import spacedeform")
    assert len([line for line in python.splitlines() if line.strip()]) <= 10
    result = _run([sys.executable, "-c", python], tmp_path, engine)
    assert result.returncode == 0, result.stderr[-3000:]
    commands = [line.split("#")[0].strip() for line in _readme_block("sh", "spacedeform ").splitlines()]
    commands = [line for line in commands if line.startswith("spacedeform ")]
    assert len(commands) == 3
    spacedeform = Path(sys.executable).with_name("spacedeform")
    for command in commands:
        result = _run([str(spacedeform), *command.split()[1:]], tmp_path, engine)
        assert result.returncode == 0, f"{command}:\n{result.stderr[-3000:]}"
    written = {path.name for path in tmp_path.iterdir()}
    assert {"scan_bent.ply", "cage.ply", "cage_posed.ply", "scan_back.ply", "scan.binding.npz"} <= written, written
    back, rest = sd.read(tmp_path / "scan_back.ply"), synthetic_scan(20_000)
    assert np.abs(back.points - rest.points).max() < 0.01 * np.ptp(rest.points)   # bent there and back
