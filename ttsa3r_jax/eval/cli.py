"""The `ttsa3r eval` subcommand: argument parser and entry point (`add_eval_parser`, `run_eval`).

Example: ``ttsa3r eval video_depth --dataset bonn --root data/bonn --checkpoint cut3r_512_dpt_4_64.pth
--update cut3r,ttt3r,ttsa3r --tau 1.0 --tau 1.5 --out eval_results/bonn``; single images:
``ttsa3r eval monodepth --dataset nyu --root data/nyu-v2 ...``. Options and output files: ``eval/README.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
from pathlib import Path

from .. import provenance
from ..core.gates import RULES
from ..core.spec import RunSpec
from ..errors import UserError
from . import protocols as P
from . import report, tasks
from .common import DUMP_FOLDER, Setup, check_dataset, expand_settings
from .depth_metrics import ALIGN_MODES
from .tasks import TASK_DATASETS, TASKS, long, monodepth, pose, recon, video_depth

# The rows of the papers' tables: the two baselines and TTSA3R (RunSpec's default rule, tau 1.5, fusion mul).
DEFAULT_UPDATES = ("cut3r", "ttt3r", "ttsa3r")
ERROR_PREFIX = "ttsa3r: error: "


def _split(values, cast, what: str) -> list:
    """Flatten repeatable, comma-separated option values ('a,b' 'c' -> [a, b, c]) and cast each."""
    out = []
    for v in values or []:
        for item in str(v).split(","):
            item = item.strip()
            if not item:
                continue
            try:
                out.append(cast(item))
            except ValueError:
                raise UserError(f"bad {what} value {item!r}") from None
    return out


def add_eval_parser(subparsers) -> argparse.ArgumentParser:
    """Register `eval` on an argparse subparsers object; returns the new parser (func=run_eval set)."""
    all_datasets = sorted({d for ds in TASK_DATASETS.values() for d in ds})
    p = subparsers.add_parser(
        "eval",
        help="run an official benchmark protocol and write paper-style tables",
        description="Evaluate update rules on a benchmark with the official CUT3R/TTT3R/TTSA3R protocol. "
        "Datasets per task: " + "; ".join(f"{t}: {', '.join(d)}" for t, d in TASK_DATASETS.items()),
    )
    p.add_argument("task", choices=TASKS, help="benchmark family")
    p.add_argument("--dataset", required=True, choices=all_datasets, help="benchmark dataset")
    p.add_argument("--root", required=True, help="dataset folder in the official prepared layout")
    p.add_argument("--checkpoint", required=True, help="official .pth checkpoint or converted directory")
    p.add_argument(
        "--update",
        action="append",
        metavar="RULE[,RULE]",
        help=f"update rule(s), repeatable or comma-separated (default: {','.join(DEFAULT_UPDATES)})",
    )
    p.add_argument(
        "--tau",
        action="append",
        metavar="TAU[,TAU]",
        help="TAUM threshold(s) for ttsa3r/taum, repeatable or comma-separated (default 1.5)",
    )
    p.add_argument("--size", type=int, default=512, help="model input size (512 or 224; default 512)")
    p.add_argument("--out", default=None, help="output folder (default eval_results/<task>_<dataset>)")
    p.add_argument("--reset-every", type=int, default=None, help="reset state every N frames, for every setting")
    p.add_argument("--max-sequences", type=int, default=None, help="evaluate only the first N sequences")
    p.add_argument("--sequences", action="append", metavar="NAME[,NAME]", help="evaluate only these sequences")
    p.add_argument(
        "--max-frames",
        type=int,
        default=None,
        help="cap frames per clip (recon: the protocol's max_frames; elsewhere a recorded deviation)",
    )
    p.add_argument("--align", choices=ALIGN_MODES, default="scale", help="video-depth alignment (default scale)")
    p.add_argument(
        "--no-sweep",
        action="store_true",
        help="run each setting with its own reconstruct call instead of one shared-encoder sweep",
    )
    p.add_argument(
        "--batch-sequences",
        type=int,
        default=1,
        metavar="N",
        help="video_depth/pose: N sequences per batched reconstruct call, split over the devices "
        "(ttsa3r_jax.sharding; default 1: one call per sequence)",
    )
    p.add_argument(
        "--pose-decimals",
        type=int,
        default=6,
        help="round per-sequence pose metrics before averaging (official 6; -1: full precision)",
    )
    p.add_argument(
        "--solve-pose",
        action="store_true",
        help="pose: replace the pose head's camera by the weighted Procrustes fit of the self-view "
        "points onto the world points (official relpose --solve_pose)",
    )
    p.add_argument(
        "--pose-eval-stride",
        type=int,
        default=1,
        metavar="K",
        help="pose: evaluate every K-th prepared frame and GT pose (official --pose_eval_stride; default 1)",
    )
    p.add_argument(
        "--revisit",
        type=int,
        default=1,
        metavar="R",
        help="feed every clip R times and score the last pass (official --revisit; default 1)",
    )
    p.add_argument(
        "--freeze",
        action="store_true",
        help="with --revisit > 1: no state update after the first pass (official --freeze_state)",
    )
    p.add_argument(
        "--dump",
        action="store_true",
        help="also write the per-sequence prediction files of the official eval scripts "
        "(pred_traj.txt, pred_focal.txt, pred_intrinsics.txt, depth .npy) under "
        "<out>/predictions/<setting>/ (layout: ttsa3r_jax/eval/README.md)",
    )
    g = p.add_argument_group("3D reconstruction")
    g.add_argument(
        "--recon-protocol",
        choices=("cut3r", "ttt3r"),
        default="cut3r",
        help="cut3r/ttsa3r launch (kf_every 200, NRGBD 500) or ttt3r (kf_every 2, max_frames 200)",
    )
    g.add_argument("--kf-every", type=int, default=None, help="override the keyframe stride")
    g.add_argument("--crop", type=int, default=None, help="override the 224 centre crop (recorded deviation)")
    g.add_argument("--icp-threshold", type=float, default=None, help="override the ICP threshold (0.1)")
    g.add_argument(
        "--icp-backend",
        choices=("auto", "open3d", "numpy"),
        default="auto",
        help="ICP/normal backend: open3d when importable (auto), or the numpy fallback",
    )
    g = p.add_argument_group("long sequences")
    g.add_argument(
        "--lengths",
        action="append",
        metavar="L[,L]",
        help="sequence lengths (default: the official list of the dataset)",
    )
    g.add_argument(
        "--reset-baseline",
        type=int,
        default=P.RESET_EVERY,
        help=f"add a reset baseline row resetting every N frames (default {P.RESET_EVERY}; 0: none)",
    )
    g.add_argument("--reset-baseline-update", default="cut3r", help="update rule of the reset baseline (cut3r)")
    g.add_argument(
        "--long-source",
        choices=("prefix", "folders"),
        default="prefix",
        help="prefix: run the longest clip once and score its prefixes; folders: one run per length",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run_eval)
    return p


def config_from_args(args):
    """The task module's validated ``Config`` from parsed arguments (UserError with a one-line message)."""
    check_dataset(args.task, args.dataset, TASK_DATASETS[args.task])
    for name in ("size", "reset_every", "max_sequences", "max_frames", "kf_every", "crop"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise UserError(f"--{name.replace('_', '-')} must be >= 1, got {v}")
    if args.pose_eval_stride < 1:
        raise UserError(f"--pose-eval-stride must be >= 1, got {args.pose_eval_stride}")
    if args.revisit < 1:
        raise UserError(f"--revisit must be >= 1, got {args.revisit}")
    if args.freeze and args.revisit == 1:
        raise UserError("--freeze needs --revisit > 1 (it stops state updates after the first pass)")
    if args.task != "pose" and (args.solve_pose or args.pose_eval_stride != 1):
        raise UserError(f"--solve-pose and --pose-eval-stride apply to 'pose' only, not to '{args.task}'")
    if args.dump and args.task not in ("video_depth", "monodepth", "pose"):
        raise UserError(f"--dump applies to video_depth, monodepth and pose, not to '{args.task}'")
    if args.reset_baseline < 0:
        raise UserError(f"--reset-baseline must be >= 0, got {args.reset_baseline}")
    only = {"recon": ("recon_protocol", "kf_every", "crop", "icp_threshold"), "long": ("lengths",)}
    for task, names in only.items():
        for name in names:
            if args.task != task and getattr(args, name) not in (None, "cut3r"):
                raise UserError(f"--{name.replace('_', '-')} applies to '{task}' only, not to '{args.task}'")
    updates = _split(args.update, str, "--update") or list(DEFAULT_UPDATES)
    taus = _split(args.tau, float, "--tau")
    lengths = _split(args.lengths, int, "--lengths") or None
    if args.task == "long" and lengths and min(lengths) < 2:
        raise UserError(f"--lengths must be >= 2, got {lengths}")
    if args.reset_baseline_update not in RULES:
        raise UserError(f"unknown --reset-baseline-update {args.reset_baseline_update!r}; valid: {', '.join(RULES)}")
    setup = Setup(
        dataset=args.dataset,
        root=args.root,
        checkpoint=args.checkpoint,
        settings=expand_settings(updates, taus, args.reset_every),
        size=args.size,
        max_sequences=args.max_sequences,
        sequences=_split(args.sequences, str, "--sequences") or None,
        max_frames=args.max_frames,
        sweep=not args.no_sweep,
        batch_sequences=args.batch_sequences,
        progress=not args.quiet,
    )
    spec = RunSpec(revisit=args.revisit, freeze=args.freeze)
    decimals = None if args.pose_decimals < 0 else args.pose_decimals
    if args.task == "video_depth":
        return video_depth.Config(setup, spec, align=args.align)
    if args.task == "monodepth":
        return monodepth.Config(setup, spec)
    if args.task == "pose":
        return pose.Config(
            setup, spec, pose_decimals=decimals, solve_pose=args.solve_pose, pose_eval_stride=args.pose_eval_stride
        )
    if args.task == "recon":
        return recon.Config(
            setup,
            spec,
            protocol=args.recon_protocol,
            kf_every=args.kf_every,
            crop=args.crop,
            icp_threshold=args.icp_threshold,
            icp_backend=args.icp_backend,
        )
    return long.Config(
        setup,
        spec,
        lengths=lengths,
        reset_baseline=args.reset_baseline or None,
        reset_baseline_update=args.reset_baseline_update,
        long_source=args.long_source,
        align=args.align,
        pose_decimals=decimals,
    )


def _fail(msg) -> int:
    print(ERROR_PREFIX + " ".join(str(msg).split()), file=sys.stderr)
    return 2


def _user_errors() -> tuple:
    """Errors caused by the input (bad options, missing data, bad checkpoints, a missing optional package)."""
    errors = [UserError, FileNotFoundError, FileExistsError, NotADirectoryError, PermissionError, ImportError]
    try:
        from ttsa3r_convert.converter import ConversionError
        from ttsa3r_convert.errors import CheckpointError

        errors += [CheckpointError, ConversionError]
    except ImportError:
        pass
    return tuple(errors)


def run_eval(args) -> int:
    """Run the evaluation described by parsed `eval` arguments; 0 on success, 2 on bad input or missing data."""

    try:
        cfg = config_from_args(args)
        checkpoint = cfg.setup.checkpoint
        out = Path(args.out) if args.out else Path("eval_results") / f"{cfg.task}_{cfg.setup.dataset}"
        report.check_out_dir(out)
        if not Path(checkpoint).exists():
            raise FileNotFoundError(
                f"no checkpoint at {checkpoint} (expected an official .pth file or a converted directory)"
            )
        dump = report.dump_staging(out) if getattr(args, "dump", False) else None
        try:
            if dump is not None:
                cfg = dataclasses.replace(cfg, setup=dataclasses.replace(cfg.setup, dump_dir=str(dump)))
            result = tasks.run(cfg)  # loads the sequence lists first: a missing folder fails before the model loads
            info = report.build_run_info(result, checkpoint, provenance.checkpoint_sha256(checkpoint))
            report.write_report(result, out, info, extra={DUMP_FOLDER: dump} if dump is not None else None)
        finally:
            if dump is not None:
                shutil.rmtree(dump, ignore_errors=True)
    except _user_errors() as e:  # anything else propagates: the main CLI reports it as a bug
        return _fail(e)
    if not args.quiet:
        print(f"wrote {out}/results.md")
        print(report.results_tables(result))
    return 0


def main(argv=None) -> int:
    """Standalone entry (`python -m ttsa3r_jax.eval.cli eval ...`) for use before the main CLI wires it in."""
    parser = argparse.ArgumentParser(prog="ttsa3r")
    add_eval_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
