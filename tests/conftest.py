"""Shared test set-up: float32 at full matmul precision, golden-file access and the error measure used everywhere."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

jax.config.update("jax_default_matmul_precision", "highest")

FIXTURES = Path(__file__).parent / "fixtures"
EXAMPLES = Path(__file__).parent.parent / "ttsa3r_jax" / "examples"


def golden(name: str) -> dict:
    with np.load(FIXTURES / name, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def rel_err(ours, ref) -> tuple[float, float]:
    """(max abs error, max abs error / max |ref|) over the finite entries of ``ref``; never a mean."""
    ours = np.asarray(ours, np.float64)
    ref = np.asarray(ref, np.float64)
    assert ours.shape == ref.shape, f"shape {ours.shape} != golden {ref.shape}"
    finite = np.isfinite(ref)
    assert finite.any()
    err = np.abs(ours - ref)[finite]
    assert np.isfinite(err).all(), "non-finite values where the golden is finite"
    abs_err = float(err.max())
    return abs_err, abs_err / float(np.abs(ref[finite]).max())


def assert_rel(ours, ref, bar: float, what: str) -> float:
    abs_err, rel = rel_err(ours, ref)
    assert rel <= bar, f"{what}: max abs {abs_err:.3g}, max abs / max |golden| {rel:.3g} > {bar:g}"
    return rel


@pytest.fixture(scope="session")
def tiny_dpt():
    import ttsa3r_jax
    return ttsa3r_jax.load_model(FIXTURES / "tiny_dpt.pth")


@pytest.fixture(scope="session")
def tiny_linear():
    import ttsa3r_jax
    return ttsa3r_jax.load_model(FIXTURES / "tiny_linear.pth")
