"""What the tests share: fixture paths, the parity bars, golden-file access, the error measure used everywhere and
the ``ttsa3r eval`` command line on the tiny checkpoint."""

from __future__ import annotations

from pathlib import Path

import numpy as np

FIXTURES = Path(__file__).parent / "fixtures"
EXAMPLES = Path(__file__).parent.parent / "ttsa3r_jax" / "examples"

# Parity bars, max abs error / max |golden|: 1e-5 for states, 1e-4 for head outputs.
HEAD_KEYS = ("pts3d_in_self_view", "conf_self", "rgb", "camera_pose", "pts3d_in_other_view", "conf")
STATE_BAR = 1e-5
HEAD_BAR = 1e-4
# Encoder tokens: the official float16 rounding of q/k around RoPE turns float32 reordering noise into flipped
# roundings; even a float64 evaluation lands at ~5e-5 of the golden (test_parity_tiny_dpt.test_encoder_tokens).
ENCODER_BAR = 1e-4
# Free-running pose tokens read mean(F_t) and inherit that noise (teacher-forced they meet STATE_BAR).
POSE_FREE_BAR = 3e-5
# Free-running states of the gated tiny_dpt runs: the TTSA3R goldens' decoder outputs come from SDPA (ours: explicit
# softmax, like TTT3R) and F_t carries the noise above; together 1.01e-5 on one frame of tiny_dpt ttsa3r.
FREE_STATE_BAR = 2e-5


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


def max_rel_predictions(a: dict, b: dict, check_focal: bool = True) -> float:
    """Worst relative error over every prediction but the focal: with random weights the Weiszfeld focal is a tiny
    (~1e-3 px), ill-conditioned estimate dominated by pixels with z ~ 0, so 1e-5 changes of the points move it by
    10 %. With ``check_focal`` each focal is instead checked bit for bit against its own points (not possible for
    predictions stacked from several calls, whose focals were estimated in other batch shapes)."""
    from ttsa3r_jax.geometry import estimate_focal_weiszfeld

    for p in (a, b) if check_focal else ():
        np.testing.assert_array_equal(
            np.asarray(p["focal"]), np.asarray(estimate_focal_weiszfeld(p["pts3d_in_self_view"]))
        )
    return max(rel_err(a[k], b[k])[1] for k in b if k not in ("focal", "intrinsics"))


def eval_parser():
    """The ``ttsa3r eval`` command line alone (its subcommand parsers)."""
    import argparse

    from ttsa3r_jax.eval import cli

    parser = argparse.ArgumentParser(prog="ttsa3r")
    cli.add_eval_parser(parser.add_subparsers(dest="command", required=True))
    return parser


def eval_cli(*argv) -> int:
    """``ttsa3r eval ARGV`` on the tiny checkpoint at size 64, quiet; returns the exit status."""
    from ttsa3r_jax.eval import cli

    args = eval_parser().parse_args(
        ["eval", *map(str, argv), "--checkpoint", str(FIXTURES / "tiny_dpt.pth"), "--size", "64", "--quiet"]
    )
    return cli.run_eval(args)


def chunk_call(model, spec, images):
    """The compiled chunk program of ``spec`` and its inputs for one video ``images (T, H, W, 3)`` (T <= the chunk
    size, padded to it): ``(program, gate, fresh_state, views)``; ``fresh_state()`` gives a new start state each
    call (the program donates the state it is given)."""
    from ttsa3r_jax import api
    from ttsa3r_jax.core.checks import check_views, pad_axis
    from ttsa3r_jax.core.sequence import gather_views, schedule
    from ttsa3r_jax.core.stacking import resolve_stacking

    views = check_views(images, model.cfg.patch_size).with_batch_axis()
    inputs = gather_views(np, schedule(views.num_frames, spec), views)
    import jax

    inputs = jax.tree_util.tree_map(lambda x: pad_axis(np.asarray(x), api.CHUNK_VIEWS), inputs)
    gate = spec.stacked_gate()
    lead = (1, gate.tau.shape[0])
    options = spec.step_options(traced_gate=True)
    program = api.chunk_program(model.cfg, options, spec.pose_chaining, spec.outputs, resolve_stacking(spec.stacking))
    return program, gate, lambda: api.start_program(model.cfg, views.frame_size, lead)(model.params), inputs
