"""Execute the example notebooks top to bottom on the tiny random-weight model at a small image size.

Each notebook runs in a fresh ``python3`` kernel started from this interpreter (a kernelspec written into a temporary
JUPYTER_PATH entry), with ``TTSA3R_SIZE`` small and the default checkpoint lookup (``examples/tiny_dpt.pth``).
A few check cells are appended in memory only, to assert on what the notebook computed.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
TEST_SIZE = "96"  # 1920x1080 frames -> 96x48 inputs

# Appended to each notebook: fail loudly if the kernel is not this interpreter or a result is off.
CHECKS = {
    "quickstart.ipynb": """
import sys
assert sys.executable == {exe!r}, sys.executable
assert CHECKPOINT == EXAMPLES / "tiny_dpt.pth" and SIZE == {size}, (CHECKPOINT, SIZE)
assert images.shape == (6, 48, 96, 3), images.shape
assert ply_path.is_file() and len(points) > 0 and ply_path.is_relative_to({tmp!r})
header = ply_path.read_bytes()[:400].split(b"end_header")[0].decode()
assert f"element vertex {{len(points)}}" in header, header
assert ply_path.stat().st_size == len(header) + len("end_header\\n") + 15 * len(points)
assert np.isfinite(depth).all() and (conf >= 1).all()
""",
    "gates.ipynb": """
import sys
assert sys.executable == {exe!r}, sys.executable
assert CHECKPOINT == EXAMPLES / "tiny_dpt.pth" and SIZE == {size}, (CHECKPOINT, SIZE)
assert rate.shape == (len(TAUS), 6, model.cfg.state_size), rate.shape
assert np.allclose(rate[:, 0], 1.0)  # first frame: state replaced
assert (np.diff(temporal[:, 1].mean(-1)) < 0).all(), "a larger tau must lower the frame-1 temporal mask"
assert len(slice_diffs) == 12 and worst_slice_diff < 1e-4, slice_diffs
assert np.abs(taum - run["temporal_mask"][1:]).max() < 1e-5
assert np.abs(scum - run["spatial_mask"][1:]).max() < 1e-5
assert not np.allclose(rates[0], rates[1]), "fusions mul and avg gave the same rates"
""",
}


def _jax_cache_dir(config, fallback: Path) -> Path:
    """JAX's persistent compilation cache in pytest's cache (kept between runs; keys include the program and the
    jax version, so stale entries are never used), or a temporary one under ``-p no:cacheprovider``."""
    cache = getattr(config, "cache", None)
    return Path(cache.mkdir("jax_compilation_cache")) if cache is not None else fallback / "jax_cache"


@pytest.fixture(scope="module")
def kernel_env(request, tmp_path_factory):
    """Environment for the kernels: a python3 kernelspec pointing at sys.executable, a shared JAX compile cache."""
    root = tmp_path_factory.mktemp("jupyter")
    spec_dir = root / "kernels" / "python3"
    spec_dir.mkdir(parents=True)
    spec = {"argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
            "display_name": "Python 3 (test)", "language": "python"}
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    mp = pytest.MonkeyPatch()
    mp.setenv("JUPYTER_PATH", os.pathsep.join([str(root), os.environ.get("JUPYTER_PATH", "")]).rstrip(os.pathsep))
    mp.setenv("MPLBACKEND", "Agg")
    mp.setenv("TTSA3R_SIZE", TEST_SIZE)
    mp.delenv("TTSA3R_CHECKPOINT", raising=False)  # exercise the default lookup of examples/tiny_dpt.pth
    mp.setenv("JAX_PLATFORMS", "cpu")
    # Both notebooks compile the same single-run program; a shared cache lets the second one load it.
    mp.setenv("JAX_COMPILATION_CACHE_DIR", str(_jax_cache_dir(request.config, root)))
    yield
    mp.undo()


@pytest.mark.parametrize("name", ["quickstart.ipynb", "gates.ipynb"])
def test_committed_notebook_is_clean(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    assert nb.nbformat == 4
    assert nb.metadata.kernelspec.name == "python3"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{name} has no code cells"
    dirty = [i for i, c in enumerate(code) if c.outputs or c.execution_count is not None]
    assert not dirty, f"{name}: code cells {dirty} have saved outputs; clear them before committing"


@pytest.mark.slow  # each notebook runs top to bottom in a fresh kernel (1-3 min on a loaded 2-core box)
@pytest.mark.parametrize("name", ["quickstart.ipynb", "gates.ipynb"])
def test_notebook_executes(name, kernel_env, tmp_path, monkeypatch):
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # the quickstart's PLY lands in pytest's temporary folder
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    checks = CHECKS[name].format(exe=sys.executable, size=TEST_SIZE, tmp=str(tmp_path))
    nb.cells.append(nbformat.v4.new_code_cell(checks))
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError naming the failing cell
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 3, f"{name} drew {len(images)} figures"
