"""What a result depends on: the checkpoint's digest, software versions, the device; and a one-model load cache.

Shared by ``ttsa3r run`` (run_info.json) and ``ttsa3r eval`` (results header), so both record the same facts;
it sits below both ``app/`` and ``eval/``.
"""

from __future__ import annotations

import hashlib
import platform
from pathlib import Path

from .loading import load_model

PACKAGES = (
    "ttsa3r-jax",
    "jax",
    "jaxlib",
    "flax",
    "numpy",
    "scipy",
    "optax",
    "orbax-checkpoint",
    "opencv-python-headless",
    "evo",
    "open3d",
)

_MODEL: dict = {}
_SHA: dict = {}


def _file_key(path) -> tuple:
    p = Path(path).expanduser().resolve()
    st = p.stat()
    return str(p), st.st_size, st.st_mtime_ns, p.is_dir()


def load_model_cached(path):
    """``load_model``, remembering the last model (keyed by real path, size, mtime) so repeated runs in one process
    (the demo, tests, notebooks, several benchmarks) do not re-read the checkpoint. Holds at most one model."""

    if not Path(path).expanduser().exists():
        return load_model(path)  # raises the usual FileNotFoundError
    key = _file_key(path)
    if key not in _MODEL:
        _MODEL.clear()
        _MODEL[key] = load_model(key[0])
    return _MODEL[key]


def checkpoint_sha256(path) -> str:
    """sha256 of a ``.pth`` file, or of a converted directory (relative paths and contents, sorted); memoised."""
    key = _file_key(path)
    if key not in _SHA:
        p = Path(key[0])
        h = hashlib.sha256()
        for f in sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]:
            if p.is_dir():
                h.update(str(f.relative_to(p)).encode() + b"\0")
            with open(f, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
        _SHA[key] = h.hexdigest()
    return _SHA[key]


def software_versions() -> dict:
    """Python and package versions (None where a package is not installed)."""
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in PACKAGES:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def device_info(attention: str = "auto") -> dict:
    """The JAX devices the numbers were computed on (``attention``: the model config's attention setting)."""
    import jax

    d = jax.devices()[0]
    info = {
        "platform": d.platform,
        "kind": getattr(d, "device_kind", ""),
        "count": jax.device_count(),
        "devices": [f"{x} ({x.platform}, {getattr(x, 'device_kind', 'unknown')})" for x in jax.devices()],
    }
    if d.platform == "cpu":  # which float32 attention computed the numbers (same arithmetic, other roundings)
        from .kernels import attention as kernel
        from .model import layers

        info["attention"] = (
            "ttsa3r_jax CPU kernel"
            if layers.cpu_kernel_enabled(attention)
            else f"XLA ({kernel.unavailable_reason() or 'kernel switched off'})"
        )
    return info
