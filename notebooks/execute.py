"""Re-execute the example notebooks in place (outputs saved), in a kernel running this interpreter.

    .venv/bin/python notebooks/execute.py [NOTEBOOK ...]      # or: make notebooks

Default: quickstart.ipynb and gates.ipynb with their defaults (the bundled default model on
examples/synthetic_room; TTSA3R_CHECKPOINT / TTSA3R_SIZE are passed through if set, but the committed outputs
should come from the defaults). Run it after retraining the default model so the saved outputs match it. Cell
timings are not recorded, so a rerun only changes what the notebooks compute.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

import nbclient
import nbformat

HERE = Path(__file__).resolve().parent
DEFAULT = ["quickstart.ipynb", "gates.ipynb"]


def execute(path: Path, timeout: int = 1200) -> None:
    nb = nbformat.read(path, as_version=4)
    with tempfile.TemporaryDirectory(prefix="ttsa3r-nb-") as tmp:
        # a python3 kernelspec pointing at this interpreter (the .venv), found first on JUPYTER_PATH
        spec_dir = Path(tmp) / "kernels" / "python3"
        spec_dir.mkdir(parents=True)
        (spec_dir / "kernel.json").write_text(json.dumps(
            {"argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
             "display_name": "Python 3", "language": "python"}))
        saved = {k: os.environ.get(k) for k in ("JUPYTER_PATH", "TMPDIR")}
        os.environ["JUPYTER_PATH"] = os.pathsep.join(p for p in (tmp, saved["JUPYTER_PATH"]) if p)
        os.environ["TMPDIR"] = tmp  # the quickstart's PLY goes here and is removed afterwards
        try:
            client = nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3", record_timing=False,
                                             resources={"metadata": {"path": str(tmp)}})
            client.execute()
        finally:
            for key, value in saved.items():
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value
    nb.metadata.kernelspec = {"display_name": "Python 3", "language": "python", "name": "python3"}
    nb.metadata.pop("widgets", None)
    nbformat.validate(nb)
    nbformat.write(nb, path)
    print(f"executed {path} ({path.stat().st_size / 1e6:.2f} MB)")


def main(argv=None) -> int:
    names = (argv if argv is not None else sys.argv[1:]) or DEFAULT
    for name in names:
        p = Path(name)
        execute(p if p.is_file() else HERE / name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
