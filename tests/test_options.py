"""The commands' options have one source: ``app/options.py``. ``RunOptions`` takes the library's defaults, and the
flags of ``run`` and ``batch`` left out give exactly ``RunOptions()``."""

from __future__ import annotations

import dataclasses

import pytest

from ttsa3r_jax.app import options
from ttsa3r_jax.app.cli import build_parser
from ttsa3r_jax.core import gates
from ttsa3r_jax.core.spec import RunSpec


def test_run_options_take_the_library_defaults():
    opts = options.RunOptions()
    spec = opts.spec
    assert (spec.update, spec.tau, spec.fusion) == (gates.DEFAULT_RULE, gates.DEFAULT_TAU, gates.DEFAULT_FUSION)
    cfg = gates.gate_config()  # the library's own defaults
    assert gates.gate_config(spec.update, tau=spec.tau, fusion=spec.fusion) == cfg
    assert opts.validate() is opts


@pytest.mark.parametrize(
    "argv",
    [
        ["run", "in.mp4", "--checkpoint", "m.pth", "--out", "o"],
        ["batch", "list.txt", "--checkpoint", "m.pth", "--out", "o"],
    ],
)
def test_flags_left_out_give_the_default_options(argv):
    args = build_parser().parse_args(argv)
    assert options.run_options(args) == options.RunOptions()


def test_every_flag_reaches_its_field():
    args = build_parser().parse_args(
        [
            "run",
            "in.mp4",
            "--checkpoint",
            "m.pth",
            "--out",
            "o",
            "--update",
            "ttt3r",
            "--tau",
            "0.5",
            "--fusion",
            "max",
            "--reset-every",
            "8",
            "--size",
            "224",
            "--square-ok",
            "--frame-interval",
            "2",
            "--max-frames",
            "9",
            "--chunk-size",
            "4",
            "--conf-threshold",
            "2",
            "--voxel-size",
            "0.1",
            "--stride",
            "3",
            "--max-points",
            "7",
            "--outputs",
            "depth",
            "--no-glb",
            "--no-previews",
            "--save-cameras",
            "--layout",
            "official",
            "--overwrite",
            "--quiet",
        ]
    )
    opts = options.run_options(args)
    got = dataclasses.asdict(opts)
    assert opts.spec == RunSpec(update="ttt3r", tau=0.5, fusion="max", reset_every=8, outputs=("depth",))
    want = dict(
        size=224,
        square_ok=True,
        frame_interval=2,
        max_frames=9,
        chunk_size=4,
        conf_threshold=2.0,
        voxel_size=0.1,
        stride=3,
        max_points=7,
        glb=False,
        previews=False,
        save_cameras=True,
        layout="official",
        overwrite=True,
        progress=False,
        seed=0,
    )
    assert {k: got[k] for k in want} == want
    assert options.run_options(args, overwrite=False).overwrite is False  # overrides win
