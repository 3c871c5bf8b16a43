"""Digests of run output folders, and a script that writes the folders of every command that feeds the run writer.

A digest maps each file's path (relative to the folder) to a sha256 that ignores only what legitimately varies from
one run to the next:

* ``run_info.json``: the measured fields (``timing``, ``created_unix``) are dropped, and for the demo the path and
  sha256 of its model, converted anew into a temporary folder each time; the rest is hashed as canonical JSON;
* ``.npz`` files (zip archives): every member's name, order and bytes are hashed, not the archive's bytes, whose
  local headers hold the minute the member was written (``zipfile`` stamps ``time.localtime()``);
* the orbax checkpoint of the saved state (``state/state/``: random file names, timestamps in its metadata): one
  entry, the hash of the restored tree's leaves (path, dtype, shape, bytes);
* ``summary.csv`` of a batch: without its ``fps`` column (measured).

Every other file is hashed byte for byte.

``python tests/run_folders.py OUT [--tag NAME]`` writes, with the tiny checkpoint and the example photos at
``--size 64``, ``OUT/run`` (``--save-cameras --layout official``), ``OUT/run_plain`` (the first batch input alone),
``OUT/batch`` (two inputs), ``OUT/ga`` (``--global-align`` on 4 photos at ``--size 128``) and ``OUT/demo``
(``ttsa3r demo``), then ``OUT/digests.json``. Compare two such folders with ``compare``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "tests" / "fixtures" / "tiny_dpt.pth"
PHOTOS = ROOT / "ttsa3r_jax" / "examples"
#: run_info.json fields that differ between two runs of the same command on the same input
VARYING_INFO = ("timing", "created_unix")


def run_info_view(path: Path) -> dict:
    """``run_info.json`` without the fields of time and place."""
    info = json.loads(Path(path).read_text())
    drop = VARYING_INFO
    if "ttsa3r-demo-" in str(info.get("checkpoint")):  # the demo's model: converted anew into a temporary folder
        drop += ("checkpoint", "checkpoint_sha256")  # (orbax files hold their own timestamps)
    return {k: v for k, v in info.items() if k not in drop}


def file_digest(path: Path) -> str:
    path = Path(path)
    h = hashlib.sha256()
    if path.name == "run_info.json":
        h.update(json.dumps(run_info_view(path), sort_keys=True).encode())
    elif path.name == "summary.csv":
        import csv

        rows = list(csv.DictReader(path.read_text().splitlines()))
        h.update(json.dumps([{k: v for k, v in r.items() if k != "fps"} for r in rows]).encode())
    elif path.suffix == ".npz":
        with zipfile.ZipFile(path) as zf:
            for member in zf.infolist():
                h.update(member.filename.encode() + b"\0")
                h.update(zf.read(member))
    else:
        h.update(path.read_bytes())
    return h.hexdigest()


def orbax_digest(folder: Path) -> str:
    import jax
    import numpy as np
    import orbax.checkpoint as ocp

    with ocp.StandardCheckpointer() as ckptr:
        tree = ckptr.restore(Path(folder).resolve())
    h = hashlib.sha256()
    for key, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        a = np.asarray(leaf)
        h.update(f"{jax.tree_util.keystr(key)} {a.dtype} {a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def folder_digest(folder: Path) -> dict:
    """``{relative path: digest}`` of every file under ``folder`` (an orbax checkpoint folder: one entry)."""
    folder = Path(folder)
    out = {}
    ckpts = [p.parent for p in folder.rglob("_CHECKPOINT_METADATA")]
    for p in sorted(folder.rglob("*")):
        if p.is_file() and not any(c in p.parents for c in ckpts):
            out[str(p.relative_to(folder))] = file_digest(p)
    for c in ckpts:
        out[str(c.relative_to(folder)) + "/ (orbax tree)"] = orbax_digest(c)
    return dict(sorted(out.items()))


def compare(a: dict, b: dict) -> tuple[list, list, list]:
    """(equal, different, only in one) file names of two digests."""
    same = sorted(k for k in a.keys() & b.keys() if a[k] == b[k])
    diff = sorted(k for k in a.keys() & b.keys() if a[k] != b[k])
    return same, diff, sorted(a.keys() ^ b.keys())


def _ttsa3r(*args) -> None:
    if Path(args[args.index("--out") + 1]).exists():  # written by an earlier call
        return
    subprocess.run([str(Path(sys.executable).parent / "ttsa3r"), *map(str, args)], check=True, cwd=ROOT)


def write_folders(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    common = ["--checkpoint", TINY, "--size", "64", "--quiet"]
    first, second = f"{PHOTOS}/frame_000*.jpg", f"{PHOTOS}/frame_000[1-4].jpg"
    _ttsa3r("run", first, "--out", out / "run", *common, "--save-cameras", "--layout", "official")
    _ttsa3r("run", first, "--out", out / "run_plain", *common)
    manifest = out / "manifest.txt"
    manifest.write_text(f"{first}\n{second}\n")
    _ttsa3r("batch", manifest, "--out", out / "batch", *common)
    # the tiny model's Weiszfeld focal is 0 on several photos at size 64 (the aligner refuses): 4 photos at 128
    _ttsa3r("run", second, "--out", out / "ga", *common[:3], "128", "--quiet", "--global-align", "--save-cameras")
    _ttsa3r("demo", "--out", out / "demo", "--quiet")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path)
    p.add_argument("--digest-only", action="store_true", help="digest folders written before")
    args = p.parse_args()
    if not args.digest_only:
        write_folders(args.out)
    digests = {name: folder_digest(args.out / name) for name in ("run", "run_plain", "batch", "ga", "demo")}
    (args.out / "digests.json").write_text(json.dumps(digests, indent=1) + "\n")
    print({k: len(v) for k, v in digests.items()})


if __name__ == "__main__":
    main()
