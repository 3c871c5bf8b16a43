"""The example notebooks: committed executed (outputs from the defaults: the bundled default model on
``examples/synthetic_room``), and executed top to bottom here in a fresh ``python3`` kernel started from this
interpreter (a kernelspec written into a temporary JUPYTER_PATH entry), with the default settings
(``TTSA3R_CHECKPOINT`` and ``TTSA3R_SIZE`` unset). A few check cells are appended in memory only, to assert on what
the notebook computed. ``make notebooks`` (``notebooks/execute.py``) refreshes the committed outputs.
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
NAMES = ["quickstart.ipynb", "gates.ipynb"]
MAX_BYTES = 2_000_000

# Appended to each notebook: fail loudly if the kernel is not this interpreter or a result is off.
CHECKS = {
    "quickstart.ipynb": """
import sys
assert sys.executable == {exe!r}, sys.executable
assert CHECKPOINT is None and SIZE == 128, (CHECKPOINT, SIZE)
assert images.shape == (16, 128, 128, 3), images.shape
assert depth.shape == gt["depth"].shape == (16, 128, 128), depth.shape  # no crop, no resize at SIZE 128
assert np.isfinite([tr["abs_rel"], tr["delta"], tr["ate"], rn["abs_rel"], rn["delta"], rn["ate"]]).all()
assert tr["abs_rel"] < rn["abs_rel"], (tr["abs_rel"], rn["abs_rel"])  # the trained model beats random weights
assert abs(np.sqrt(np.mean(tr["cam_err"] ** 2)) - tr["ate"]) < 1e-6 * max(tr["ate"], 1e-9)
assert ply_path.is_file() and len(points) == depth.size and ply_path.is_relative_to({tmp!r})
header = ply_path.read_bytes()[:400].split(b"end_header")[0].decode()
assert f"element vertex {{len(points)}}" in header, header
assert ply_path.stat().st_size == len(header) + len("end_header\\n") + 15 * len(points)
assert np.isfinite(depth).all() and (conf >= 1).all()
""",
    "gates.ipynb": """
import sys
assert sys.executable == {exe!r}, sys.executable
assert CHECKPOINT is None and SIZE == 128, (CHECKPOINT, SIZE)
assert rate.shape == (len(TAUS), 16, model.cfg.state_size), rate.shape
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
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (test)",
        "language": "python",
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    mp = pytest.MonkeyPatch()
    mp.setenv("JUPYTER_PATH", os.pathsep.join([str(root), os.environ.get("JUPYTER_PATH", "")]).rstrip(os.pathsep))
    mp.setenv("MPLBACKEND", "Agg")
    mp.delenv("TTSA3R_SIZE", raising=False)  # the defaults: the bundled default model at 128 on synthetic_room
    mp.delenv("TTSA3R_CHECKPOINT", raising=False)
    mp.setenv("JAX_PLATFORMS", "cpu")
    # Both notebooks compile the same single-run program; a shared cache lets the second one load it.
    mp.setenv("JAX_COMPILATION_CACHE_DIR", str(_jax_cache_dir(request.config, root)))
    yield
    mp.undo()


@pytest.mark.parametrize("name", NAMES)
def test_committed_notebook_is_executed(name):
    """Committed with the outputs of one top-to-bottom run of the defaults (refresh: make notebooks)."""
    path = NOTEBOOKS / name
    assert path.stat().st_size < MAX_BYTES, f"{name} is {path.stat().st_size} bytes"
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    assert nb.nbformat == 4
    assert nb.metadata.kernelspec.name == "python3"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, f"{name} has no code cells"
    counts = [c.execution_count for c in code]
    assert counts == list(range(1, len(code) + 1)), f"{name}: execution counts {counts}; run make notebooks"
    outputs = [o for c in code for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"], f"{name} was saved with an error"
    assert not [o for o in outputs if o.output_type == "stream" and o.name == "stderr" and "Traceback" in o.text], (
        f"{name} has a traceback in its outputs"
    )
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 3, f"{name} has {len(images)} PNG figures saved"
    first = "".join(o.text for o in code[0].outputs if o.output_type == "stream")
    assert "the bundled default model" in first and "image size: 128" in first, first  # the defaults


@pytest.mark.slow  # each notebook runs top to bottom in a fresh kernel (about 1 min each on a loaded 2-core box)
@pytest.mark.parametrize("name", NAMES)
def test_notebook_executes(name, kernel_env, tmp_path, monkeypatch):
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # the quickstart's PLY lands in pytest's temporary folder
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    for cell in nb.cells:  # start from a clean notebook, as a reader re-running it would
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    checks = CHECKS[name].format(exe=sys.executable, tmp=str(tmp_path))
    nb.cells.append(nbformat.v4.new_code_cell(checks))
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()  # raises CellExecutionError naming the failing cell
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 3, f"{name} drew {len(images)} figures"
