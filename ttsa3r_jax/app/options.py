"""The options of the commands: the argparse types, the option groups every command that runs the model shares
(``run``, ``batch``), :class:`RunOptions` (every option of a run) and :func:`run_options` (flags -> RunOptions).

The defaults live once, in :class:`RunOptions`, which takes the library's own where there is one (the update rule,
tau and fusion of :mod:`ttsa3r_jax.core.gates`); the option groups read them from there. Light on purpose (no model,
no OpenCV), so ``ttsa3r --help`` stays quick.
"""

from __future__ import annotations

import argparse
import dataclasses
import math

from ..core.gates import FUSIONS, RULES, check_tau
from ..core.spec import PoseChaining, ResetPose, RunSpec, check_count, check_outputs
from ..errors import UserError

__all__ = [
    "RunOptions",
    "run_options",
    "recorded_options",
    "add_model_options",
    "add_view_options",
    "add_output_options",
    "positive_int",
    "positive_float",
    "finite_float",
    "tau",
    "output_list",
    "image_size",
    "port",
    "DEMO_SIZE",
]

#: demo resolution: the default model's training resolution (128x128 frames stay 128x128)
DEMO_SIZE = 128
#: the layouts of a run's output folder: ours, ours plus the CUT3R demo.py folders, or ours plus the binary COLMAP
#: model sparse/0/ beside images/ (the scene folder Gaussian-splatting trainers and nerfstudio open)
LAYOUTS = ("default", "official", "colmap")
#: RunOptions fields of the outputs for the next tools; run_info.json records them only when set
NEXT_TOOL_FIELDS = ("source_resolution", "ply_confidence", "conf_percentile", "metric_poses", "scale_distance")


@dataclasses.dataclass
class RunOptions:
    """Every option of a run: ``spec``, how the sequence is reconstructed (the rule and its settings, resets,
    pose chaining, revisit passes, the outputs asked for beside those the exports need), and the fields of input
    and output (the CLI flags, one to one)."""

    spec: RunSpec = dataclasses.field(default_factory=RunSpec)  # how the sequence is reconstructed
    size: int = 512
    square_ok: bool = False  # square frames stay square (official loader: cropped to 4:3 unless square_ok)
    frame_interval: int = 1
    max_frames: int | None = None
    chunk_size: int = 16
    conf_threshold: float = 1.5
    voxel_size: float | None = None
    stride: int = 2
    max_points: int = 2_000_000
    glb: bool = True
    previews: bool = True
    save_cameras: bool = False
    layout: str = "default"  # "official": also the CUT3R demo.py folders (exports/official_layout.py)
    overwrite: bool = False
    progress: bool = True
    seed: int = 0
    poses: str | None = None  # a trajectory file: every frame gets image + ray map (app/known_cameras.py)
    intrinsics: str | None = None  # fx,fy,cx,cy or a file, for the source frames (with poses)
    save_state: bool = True  # the final state in OUT/state/ (for ttsa3r query)
    source_resolution: bool = False  # images/, depth_source/ and the camera files at the input frames' size
    ply_confidence: bool = False  # pointcloud.ply carries a confidence property
    conf_percentile: float | None = None  # relative cut of the cloud, beside conf_threshold
    metric_poses: str | None = None  # a metric trajectory of some frames: every length scaled to metres
    scale_distance: tuple | None = None  # (i, j, d): the distance d between the cameras of frames i and j

    def validate(self) -> RunOptions:
        """Raise UserError naming the first bad option."""
        if not isinstance(self.spec, RunSpec):
            raise UserError(f"RunOptions.spec must be a RunSpec, got {type(self.spec).__name__}")
        if self.spec.sweep:
            raise UserError("a run reconstructs with one gate setting (sweeps: ttsa3r_jax.reconstruct_sweep)")
        for name in ("frame_interval", "chunk_size", "stride", "max_points", "size"):
            check_count(getattr(self, name), _flag(name))
        check_count(self.max_frames, _flag("max_frames"), allow_none=True)
        if self.layout not in LAYOUTS:
            raise UserError(f"--layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        if self.size != 224 and (self.size % 16 or self.size < 32):
            raise UserError(
                f"--size must be 224 or a multiple of 16 that is >= 32 (512 for the 512 models), got {self.size}"
            )
        if not (isinstance(self.conf_threshold, (int, float)) and math.isfinite(self.conf_threshold)):
            raise UserError(f"--conf-threshold must be a finite number, got {self.conf_threshold!r}")
        if self.intrinsics is not None and self.poses is None and self.spec.outputs is not None:
            missing = {"pts3d_in_other_view", "conf"} - set(self.spec.outputs)
            if missing:
                need = ", ".join(sorted(missing))
                raise UserError(f"--intrinsics without --poses solves the poses from {need}: add it to --outputs")
        if self.conf_percentile is not None and not (
            isinstance(self.conf_percentile, (int, float)) and 0 <= self.conf_percentile <= 100
        ):
            raise UserError(f"--conf-percentile must lie in [0, 100], got {self.conf_percentile!r}")
        if self.metric_poses is not None and self.scale_distance is not None:
            raise UserError("--metric-poses and --scale-distance both set the scale: give one")
        if self.scale_distance is not None:
            i, j, d = self.scale_distance
            if i == j or min(i, j) < 0 or not (math.isfinite(d) and d > 0):
                raise UserError(f"--scale-distance needs two frames I != J and a distance D > 0, got {i},{j},{d}")
        if self.voxel_size is not None and not (math.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise UserError(f"--voxel-size must be a positive number, got {self.voxel_size!r}")
        return self


_DEFAULTS = RunOptions()


def spec_flags(spec: RunSpec) -> dict:
    """A spec's settings as the flags name them (``reset_at`` for ``resets``, ``reset_pose`` None for each rule's
    own): the flags' defaults, and ``run_info.json``'s options."""
    return {
        "update": spec.update,
        "tau": spec.tau,
        "fusion": spec.fusion,
        "reset_every": spec.reset_every,
        "reset_at": spec.resets,
        "reset_pose": None if spec.reset_pose is ResetPose.RULE else spec.reset_pose.value,
        "pose_chaining": spec.pose_chaining.value,
        "revisit": spec.revisit,
        "freeze": spec.freeze,
        "outputs": spec.outputs,
    }


_SPEC_FLAGS = spec_flags(_DEFAULTS.spec)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


# ---------------------------------------------------------------------------------------------------------------------
# argparse types: each gives argparse one line to print for a bad value
# ---------------------------------------------------------------------------------------------------------------------


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
    return value


def tau(text: str) -> float:
    try:
        return check_tau(float(text))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{e} (got {text!r})") from None


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def output_list(text: str) -> tuple:
    try:
        return check_outputs(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def frame_list(text: str) -> tuple:
    """``120,240`` -> (120, 240): frame indices >= 0."""
    try:
        vals = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected frame indices like 120,240, got {text!r}") from None
    if not vals or min(vals) < 0:
        raise argparse.ArgumentTypeError(f"expected frame indices >= 0 like 120,240, got {text!r}")
    return vals


def scale_distance(text: str) -> tuple:
    """``0,10,2.5`` -> (0, 10, 2.5): two frame indices and a positive distance."""
    parts = text.split(",")
    try:
        i, j, d = int(parts[0]), int(parts[1]), float(parts[2])
        if len(parts) != 3:
            raise ValueError
    except (ValueError, IndexError):
        raise argparse.ArgumentTypeError(f"expected I,J,D like 0,10,2.5, got {text!r}") from None
    if i < 0 or j < 0 or i == j or not (math.isfinite(d) and d > 0):
        raise argparse.ArgumentTypeError(f"expected two different frames >= 0 and a distance > 0, got {text!r}")
    return i, j, d


def image_size(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 512, 224 or another multiple of 16, got {text!r}") from None
    if value != 224 and (value < 32 or value % 16):
        raise argparse.ArgumentTypeError(f"expected 512, 224 or a multiple of 16 that is >= 32, got {text!r}")
    return value


def port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number 0..65535, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number 0..65535, got {text!r}")
    return value


# ---------------------------------------------------------------------------------------------------------------------
# option groups
# ---------------------------------------------------------------------------------------------------------------------


def add_model_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("state update")
    g.add_argument(
        "--update",
        choices=RULES,
        default=_SPEC_FLAGS["update"],
        help="state update rule: cut3r (full update), ttt3r (attention-based rate), ttsa3r (temporal x "
        "spatial gate, default), taum (temporal gate only), scum (spatial gate only)",
    )
    g.add_argument(
        "--tau",
        type=tau,
        default=_SPEC_FLAGS["tau"],
        metavar="T",
        help="temporal threshold of the ttsa3r/taum gate (default: %(default)s, the official value)",
    )
    g.add_argument(
        "--fusion",
        choices=FUSIONS,
        default=_SPEC_FLAGS["fusion"],
        help="how ttsa3r fuses its temporal and spatial rates (default: %(default)s)",
    )
    g.add_argument(
        "--reset-every",
        type=positive_int,
        default=_SPEC_FLAGS["reset_every"],
        metavar="N",
        help="reset state and memory after every N-th frame (TTT3R's long-video mode); poses are "
        "chained into one world frame (default: never)",
    )
    g.add_argument(
        "--reset-at",
        type=frame_list,
        default=_SPEC_FLAGS["reset_at"],
        metavar="I,J,...",
        help="reset state and memory after these frame indices (0-based, beside --reset-every)",
    )
    g.add_argument(
        "--reset-pose",
        choices=("token", "inquire"),
        default=_SPEC_FLAGS["reset_pose"],
        help="pose token of the view after a reset: the pose_token parameter (TTT3R) or a read of the "
        "reset memory (TTSA3R); default: each rule's official code",
    )
    g.add_argument(
        "--pose-chaining",
        choices=[m.value for m in PoseChaining],
        default=_SPEC_FLAGS["pose_chaining"],
        help="how the poses of chunks between resets join: anchored (each chunk starts at the last pose "
        "of the one before) or ttt3r_demo (TTT3R demo.py); default: %(default)s",
    )


def add_view_options(p: argparse.ArgumentParser) -> None:
    """``ttsa3r run``'s view options: revisit passes and known cameras (CUT3R's view model)."""
    g = p.add_argument_group("revisit and known cameras")
    g.add_argument(
        "--revisit",
        type=positive_int,
        default=_SPEC_FLAGS["revisit"],
        metavar="R",
        help="show the frames R times (official demo/eval --revisit); the last pass is written",
    )
    g.add_argument(
        "--freeze",
        action="store_true",
        help="with --revisit: the passes after the first read the state without writing it",
    )
    g = p.add_argument_group("known cameras")
    g.add_argument(
        "--poses",
        default=None,
        metavar="TRAJ",
        help="camera-to-world poses of the frames (TUM .txt, COLMAP images.txt or nerfstudio "
        "transforms.json, one per processed frame): every frame gets its image and the camera's "
        "ray map; poses are re-expressed relative to the first",
    )
    g.add_argument(
        "--intrinsics",
        default=None,
        metavar="fx,fy,cx,cy|FILE",
        help="intrinsics of the input frames, mapped through the loader's resize and crop: with --poses, their "
        "cameras (default: those in TRAJ); alone, the exports, unprojection and point cloud use them and each "
        "frame's pose is solved with them from the predicted points (as eval --solve-pose)",
    )
    g.add_argument(
        "--no-state",
        action="store_true",
        help="do not save the final state in DIR/state/ (saved by default, for 'ttsa3r query')",
    )


def add_output_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("frames")
    g.add_argument(
        "--frame-interval",
        type=positive_int,
        default=_DEFAULTS.frame_interval,
        metavar="K",
        help="use every K-th source frame (default: every frame)",
    )
    g.add_argument(
        "--max-frames",
        type=positive_int,
        default=_DEFAULTS.max_frames,
        metavar="N",
        help="stop after N used frames (default: all)",
    )
    g.add_argument(
        "--square-ok",
        action="store_true",
        help="keep square frames square (the official loader crops them to 4:3 at sizes other than "
        "224); for models trained on square inputs, e.g. the bundled default model at --size 128",
    )
    g.add_argument(
        "--chunk-size",
        type=positive_int,
        default=_DEFAULTS.chunk_size,
        metavar="N",
        help="frames per jitted step; the recurrent state carries across chunks, so this only trades "
        "memory for speed (default: %(default)s)",
    )
    g = p.add_argument_group("point cloud")
    g.add_argument(
        "--conf-threshold",
        type=finite_float,
        default=_DEFAULTS.conf_threshold,
        metavar="C",
        help="keep pixels whose confidence (conf_self, always >= 1) is >= C (default: %(default)s)",
    )
    g.add_argument(
        "--conf-percentile",
        type=finite_float,
        default=_DEFAULTS.conf_percentile,
        metavar="P",
        help="a relative cut beside --conf-threshold: keep the cloud's points whose confidence is at least the "
        "P-th percentile (0..100) of its points' confidences (50 keeps the better half)",
    )
    g.add_argument(
        "--ply-confidence",
        action="store_true",
        help="give pointcloud.ply a float 'confidence' vertex property (the cut's confidence of each point)",
    )
    g.add_argument(
        "--stride",
        type=positive_int,
        default=_DEFAULTS.stride,
        metavar="S",
        help="keep every S-th pixel row and column in the point cloud (default: %(default)s)",
    )
    g.add_argument(
        "--voxel-size",
        type=positive_float,
        default=_DEFAULTS.voxel_size,
        metavar="V",
        help="average the points falling in each cell of a voxel grid of size V (model units; default: no voxel grid)",
    )
    g.add_argument(
        "--max-points",
        type=positive_int,
        default=_DEFAULTS.max_points,
        metavar="N",
        help="keep a uniform random sample of at most N points (default: %(default)s)",
    )
    g = p.add_argument_group("outputs")
    g.add_argument(
        "--outputs",
        type=output_list,
        default=_SPEC_FLAGS["outputs"],
        metavar="LIST",
        help="comma-separated outputs to compute and keep in predictions.npz besides those the exports "
        "need (pts3d_in_self_view, conf_self, depth, focal, intrinsics, cam_to_world, update_rate); "
        "e.g. 'camera_pose' skips the world-frame and colour heads; default: all",
    )
    g.add_argument("--no-glb", action="store_true", help="do not write scene.glb")
    g.add_argument(
        "--no-previews", action="store_true", help="do not write the colour-mapped depth and confidence preview PNGs"
    )
    g.add_argument(
        "--save-cameras",
        action="store_true",
        help="also write cameras/frame_XXXXX.npz (cam_to_world, intrinsics, focal) per frame",
    )
    g.add_argument(
        "--layout",
        choices=LAYOUTS,
        default=_DEFAULTS.layout,
        help="official: also write the CUT3R demo.py folders depth/%%06d.npy, conf/%%06d.npy, "
        "color/%%06d.png, camera/%%06d.npz (pose, intrinsics); colmap: also the binary COLMAP model "
        "sparse/0/{cameras,images,points3D}.bin beside images/, the scene folder of Gaussian-splatting trainers "
        "and nerfstudio (needs pycolmap: the colmap extra)",
    )
    g.add_argument(
        "--source-resolution",
        action="store_true",
        help="images/ hold the input frames at their original size and every camera file (COLMAP, "
        "transforms.json, cameras/) their intrinsics; depth_source/ holds the depth upsampled to that size "
        "(PNG16 and .npy)",
    )
    g = p.add_argument_group("metric scale")
    g.add_argument(
        "--metric-poses",
        default=_DEFAULTS.metric_poses,
        metavar="TRAJ",
        help="a metric trajectory of some or all frames (TUM matched by timestamp, COLMAP images.txt or "
        "transforms.json by file name): the reconstruction is scaled to it by a Sim(3) alignment; every length "
        "written is then in metres",
    )
    g.add_argument(
        "--scale-distance",
        type=scale_distance,
        default=_DEFAULTS.scale_distance,
        metavar="I,J,D",
        help="the known distance D (metres) between the cameras of frames I and J: every length is scaled by it",
    )
    g.add_argument("--overwrite", action="store_true", help="replace DIR if it exists and is not empty")
    g.add_argument("--quiet", action="store_true", help="no progress bar and no messages")


_FLAG_FIELDS = (
    "size",
    "square_ok",
    "frame_interval",
    "max_frames",
    "chunk_size",
    "conf_threshold",
    "voxel_size",
    "stride",
    "max_points",
    "overwrite",
    "layout",
    "poses",
    "intrinsics",
    "source_resolution",
    "ply_confidence",
    "conf_percentile",
    "metric_poses",
    "scale_distance",
)


def run_options(args: argparse.Namespace, **overrides) -> RunOptions:
    """The :class:`RunOptions` of parsed flags (those a command lacks keep their defaults; the run settings
    become its ``spec``), then ``overrides``."""
    fields = {f: getattr(args, f) for f in _FLAG_FIELDS if hasattr(args, f)}
    flags = {f: getattr(args, f) for f in _SPEC_FLAGS if hasattr(args, f)}
    if "reset_at" in flags:
        flags["resets"] = flags.pop("reset_at")
    fields["spec"] = RunSpec(**flags)
    fields.update(
        glb=not getattr(args, "no_glb", False),
        previews=not getattr(args, "no_previews", False),
        save_cameras=getattr(args, "save_cameras", False),
        progress=not getattr(args, "quiet", False),
        save_state=not getattr(args, "no_state", False),
    )
    fields.update(overrides)
    return RunOptions(**fields)


def recorded_options(opts: RunOptions) -> dict:
    """``run_info.json``'s ``options``: every field, but those of :data:`NEXT_TOOL_FIELDS` only when set (a run
    without them records what it recorded before they existed)."""
    record = {f.name: getattr(opts, f.name) for f in dataclasses.fields(opts) if f.name != "spec"}
    record.update(spec_flags(opts.spec))
    for name in NEXT_TOOL_FIELDS:
        if record[name] == getattr(_DEFAULTS, name):
            del record[name]
    return record
