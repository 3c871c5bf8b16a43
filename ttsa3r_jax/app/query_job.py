"""``ttsa3r query``: render virtual cameras from the state a ``ttsa3r run`` saved (CUT3R's ``inference_step``).

The run's ``DIR/state/`` holds the final state (``Reconstructor.save``: carry, pose chain, settings, weights
digest) and ``cameras.json`` (frame size, the first frame's intrinsics, the transform from an input trajectory's
world to the run's). Each camera of a trajectory (the formats ``--poses`` reads) becomes a ray map at the run's
frame size and is decoded against that state; nothing is written to the state.

Output layout (``QDIR/``, written into a hidden sibling and renamed when complete)::

    depth/query_XXXXX.png   16-bit depth, round(depth * 1000), 0 = invalid
    rgb/query_XXXXX.png     the predicted colours (the head's (-1, 1) mapped to 0..255)
    points.ply              every camera's points in the run's world frame (conf_self >= --conf-threshold)
    predictions.npz         pts3d_in_self_view, conf_self, pts3d_in_other_view, conf, rgb, camera_pose,
                            cam_to_world (predicted), depth, focal, intrinsics, and query_c2w / query_intrinsics
                            (the cameras asked for, in the run's world)
    query.png               a contact sheet: colour and depth of every camera

Units: the state lives in the model's units. A run scaled to metres (``--metric-poses``, ``--scale-distance``:
``run_info.json``'s ``metric_scale.scale`` s) writes every length times s, so the cameras asked for are in its
written world (metres) and divided by s before they become ray maps, and every length of the answer (depth, points,
camera positions) is multiplied by s again: the query of a metric run is s times the query of the same run unscaled.
A trajectory in the frame of a run's ``--poses`` (``input_to_run``) is in the state's own units: mapped, not divided.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..geometry import ray_map
from ..provenance import load_model_cached
from ..streaming import Reconstructor, read_stream_meta
from . import exports, scale
from . import known_cameras as kc
from . import user_files as uf
from .run_job import CAMERAS_NAME, DEPTH_PNG_SCALE, RUN_INFO_NAME, STATE_DIR, check_output_dir, write_staged

__all__ = ["query_job", "load_run_state", "query_rays", "read_cameras_meta", "run_scale", "render_cameras", "decode"]


def load_run_state(run_dir, model):
    """The ``Reconstructor`` of a run folder, restored from ``DIR/state/`` with the run's settings, and its
    ``cameras.json`` (checked: :func:`read_cameras_meta`) with ``length_scale``, the scale of its written lengths
    (:func:`run_scale`). A missing or damaged state (a file deleted, truncated or
    garbled, a JSON that is not JSON or lacks a field), or one made with other weights or settings, is one
    :class:`UserError` naming the folder, raised before anything is written."""

    state_dir = Path(run_dir) / STATE_DIR
    meta_file, cams_file = state_dir / "stream.json", state_dir / CAMERAS_NAME
    if not state_dir.is_dir() or not meta_file.is_file() and not cams_file.is_file():
        raise UserError(
            f"{run_dir} holds no saved state ({state_dir}/stream.json and {CAMERAS_NAME}); "
            "reconstruct with 'ttsa3r run' (it saves the state unless --no-state)"
        )
    for f in (meta_file, cams_file):
        if not f.is_file():
            raise UserError(f"the saved state {state_dir} is damaged: no {f.name}")
    cams_meta = {**read_cameras_meta(cams_file), "length_scale": run_scale(run_dir)}
    stream = read_stream_meta(state_dir)  # a damaged stream.json or state/: one error naming it
    settings = stream["settings"]
    if cams_meta["frame_size"] != stream["frame_size"]:
        raise UserError(f"the saved state {state_dir} is damaged: {CAMERAS_NAME} and stream.json differ in frame_size")
    kwargs = {k: v for k, v in settings.items() if k not in _NOT_RUN_SETTINGS}
    try:
        rec = Reconstructor(model, kwargs.pop("update"), **kwargs)
    except (KeyError, TypeError, ValueError) as err:  # a field missing, unknown or of the wrong type
        raise UserError(f"{meta_file}: not a state saved by ttsa3r run ({err})") from None
    rec.restore(state_dir)  # refuses other weights or settings (digest, model config) and a damaged state/
    return rec, cams_meta


# recorded in stream.json's settings, but not settings of the Reconstructor (the restore compares them)
_NOT_RUN_SETTINGS = ("added_resets", "model_config", "compute_dtype")


def read_cameras_meta(path) -> dict:
    """A run's ``state/cameras.json``, checked field by field (one :class:`UserError` naming the file and the
    field): ``frame_size`` and ``source_size`` (or null) ``[h, w]``, ``intrinsics`` 3x3
    (:func:`known_cameras.check_intrinsics`), ``size`` > 0, ``square_ok`` true/false, ``input_to_run`` (or null) a
    rigid 4x4."""
    top = f"{path}:"
    meta = uf.read_json(path, f"a run's {CAMERAS_NAME}")
    if not isinstance(meta, dict):
        raise UserError(f"{top} expected an object, got {type(meta).__name__}")
    out = {"frame_size": _hw(uf.json_field(meta, "frame_size", top, list), f"{path}: frame_size")}
    k = uf.json_matrix(uf.json_field(meta, "intrinsics", top, list), f"{path}: intrinsics", 3, 3)
    out["intrinsics"] = kc.check_intrinsics(k[None], f"{path}: intrinsics")[0].tolist()
    out["size"] = uf.json_field(meta, "size", top, int)
    if not 0 < out["size"] < 100_000:
        raise UserError(f"{path}: size must be a positive image size, got {out['size']}")
    out["square_ok"] = uf.json_field(meta, "square_ok", top, bool)
    source = _nullable(meta, "source_size", path)
    out["source_size"] = None if source is None else _hw(source, f"{path}: source_size")
    to_run = _nullable(meta, "input_to_run", path)
    if to_run is not None:
        m = uf.json_matrix(to_run, f"{path}: input_to_run", 4, 4)
        to_run = kc.check_rigid(m[None], f"{path}: input_to_run")[0].tolist()
    out["input_to_run"] = to_run
    return {**meta, **out}


def run_scale(run_dir) -> float:
    """The one scale a run multiplied every length it wrote by (``run_info.json``'s ``metric_scale.scale``, from
    ``--metric-poses`` or ``--scale-distance``); 1.0 for a run in the model's units, or a folder without
    ``run_info.json``. A damaged record is one :class:`UserError` naming the file."""
    path = Path(run_dir) / RUN_INFO_NAME
    if not path.is_file():
        return 1.0
    info = uf.read_json(path, f"a run's {RUN_INFO_NAME}")
    if not isinstance(info, dict):
        raise UserError(f"{path}: expected an object, got {type(info).__name__}")
    record = uf.json_field(info, "metric_scale", f"{path}:", dict, required=False)
    if record is None:
        return 1.0
    s = float(uf.json_field(record, "scale", f"{path}: metric_scale", float))
    if not s > 0:
        raise UserError(f"{path}: metric_scale: scale must be positive, got {s}")
    return s


def _nullable(meta: dict, key: str, path) -> list | None:
    if key not in meta:
        raise UserError(f"{path}: no field {key!r}")
    return None if meta[key] is None else uf.json_value(meta[key], f"{path}: {key}", list)


def _hw(value, where: str) -> list[int]:
    if len(value) != 2:
        raise UserError(f"{where}: expected [height, width], got {len(value)} values")
    return list(kc.check_image_size(*(uf.json_value(v, where, int) for v in value), where))


def query_rays(cams_meta: dict, state, poses: str, intrinsics: str | None = None):
    """Ray maps ``(K, H, W, 6)`` of the cameras of ``poses`` in the state's frame and units, their poses in the
    run's written world ``(K, 4, 4)`` (metres for a metric run: module docstring) and intrinsics at the run's frame
    size ``(K, 3, 3)``."""

    cams = kc.read_trajectory(poses)
    s = cams_meta.get("length_scale", 1.0)
    if cams_meta.get("input_to_run") is not None:  # the run's world is its first input camera, in the state's units
        model_c2w = np.asarray(cams_meta["input_to_run"], np.float64) @ cams.c2w
        c2w = _scale_positions(model_c2w, s)
    else:
        c2w = np.asarray(cams.c2w, np.float64)
        model_c2w = _scale_positions(c2w, 1.0 / s)
    h, w = cams_meta["frame_size"]
    if intrinsics is not None:
        k = kc.parse_intrinsics(intrinsics, len(cams))
        source = cams_meta.get("source_size") or [h, w]
        k = kc.model_intrinsics(k, tuple(source), None, (h, w), cams_meta["size"], cams_meta["square_ok"], intrinsics)
    elif cams.intrinsics is not None and cams.image_size is not None and tuple(cams.image_size) == (h, w):
        k = cams.intrinsics
    else:
        k = np.asarray(cams_meta["intrinsics"], np.float64)[None]  # the run's first frame
    k = np.broadcast_to(k, (len(cams), 3, 3)) if len(k) == 1 else k
    return state_rays(state, model_c2w, k, (h, w)), c2w, k


def _scale_positions(c2w, s: float) -> np.ndarray:
    out = np.array(c2w, np.float64)
    scale.scale_in_place("cam_to_world", out, s)
    return out


def render_cameras(rec, cams_meta: dict, cam_to_world, intrinsics) -> dict:
    """The predictions of cameras ``cam_to_world (K, 4, 4)`` given in the run's written world (metres for a
    metric run) with ``intrinsics (K, 3, 3)`` at the run's frame size, decoded against ``rec``'s state
    (:func:`load_run_state`), every length in the run's written units (the viewer's "render from this
    viewpoint")."""
    s = cams_meta.get("length_scale", 1.0)
    rays = state_rays(rec.final_state, _scale_positions(cam_to_world, 1.0 / s), intrinsics, cams_meta["frame_size"])
    return decode(rec, rays, s)


def decode(rec, rays, s: float = 1.0) -> dict:
    """``rec.query(rays)`` as numpy arrays, every length times ``s`` (the run's scale: :func:`run_scale`)."""
    return scale.scaled_lengths({key: np.asarray(v) for key, v in rec.query(rays).items()}, s)


def state_rays(state, cam_to_world, intrinsics, hw) -> np.ndarray:
    """Ray maps ``(K, H, W, 6)`` of cameras ``cam_to_world (K, 4, 4)`` given in the run's world: the state decodes
    in its chunk's frame (world = anchor @ local), so each pose is brought there first."""
    anchor = np.asarray(state.chain.anchor, np.float64)
    local = np.linalg.inv(anchor) @ np.asarray(cam_to_world, np.float64)
    return np.asarray(ray_map(local, intrinsics, hw[0], hw[1]), np.float32)


def query_job(
    run_dir,
    poses,
    checkpoint,
    out,
    *,
    intrinsics: str | None = None,
    conf_threshold: float = 1.5,
    overwrite: bool = False,
    model=None,
    log: Callable[[str], None] = print,
):
    """Render the cameras of ``poses`` from the state saved in ``run_dir`` into ``out`` (module docstring)."""
    out = check_output_dir(out, overwrite, protected=(run_dir, poses, checkpoint))
    if model is None:
        model = load_model_cached(checkpoint)
    rec, cams_meta = load_run_state(run_dir, model)
    rays, c2w, k = query_rays(cams_meta, rec.final_state, poses, intrinsics)
    pred = decode(rec, rays, cams_meta["length_scale"])
    pred["query_c2w"], pred["query_intrinsics"] = c2w.astype(np.float32), k.astype(np.float32)
    write_staged(out, lambda tmp: _write(tmp, pred, conf_threshold))
    log(f"rendered {len(rays)} camera(s) into {out}")
    return pred


def _write(tmp: Path, pred: dict, conf_threshold: float) -> None:
    (tmp / "depth").mkdir()
    (tmp / "rgb").mkdir()
    rgb_u8 = exports.colors_to_uint8((pred["rgb"] + 1.0) / 2.0)  # the colour head predicts (-1, 1)
    for i in range(len(pred["depth"])):
        stem = f"query_{i:05d}"
        exports.write_depth_png16(tmp / "depth" / f"{stem}.png", pred["depth"][i], scale=DEPTH_PNG_SCALE)
        _write_png(tmp / "rgb" / f"{stem}.png", rgb_u8[i])
    c2w = pred["cam_to_world"].astype(np.float64)
    world = np.einsum("kij,khwj->khwi", c2w[:, :3, :3], pred["pts3d_in_self_view"]) + c2w[:, None, None, :3, 3]
    keep = pred["conf_self"] >= conf_threshold
    exports.write_ply(tmp / "points.ply", world[keep].astype(np.float32), rgb_u8[keep])
    with open(tmp / "predictions.npz", "wb") as f:
        np.savez(f, **pred)
    _contact_sheet(tmp / "query.png", rgb_u8, pred["depth"])


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:
        raise RuntimeError(f"cannot encode {path}")
    exports.atomic_write_bytes(path, buf.tobytes())


def _contact_sheet(path: Path, rgb: np.ndarray, depth: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = len(rgb)
    cols = k if k <= 4 else math.ceil(math.sqrt(k))  # a grid of cameras, each its colour above its depth
    rows = math.ceil(k / cols)
    fig, axes = plt.subplots(2 * rows, cols, figsize=(2.6 * cols + 0.4, 4.4 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for i in range(k):
        top, col = 2 * (i // cols), i % cols
        axes[top, col].imshow(rgb[i])
        axes[top, col].set_title(f"camera {i}: colour", fontsize=9)
        d = np.where(depth[i] > 0, depth[i], np.nan)
        axes[top + 1, col].imshow(d, cmap="turbo")
        axes[top + 1, col].set_title("depth", fontsize=9)
    fig.suptitle("novel views rendered from the saved state", fontsize=10)
    fig.tight_layout()
    tmp = path.with_name("." + path.name + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)
