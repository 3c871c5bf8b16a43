"""The ``ttsa3r run`` pipeline: stream a video / image folder through a model into a run folder.

Frames are read chunk by chunk (:class:`~ttsa3r_jax.app.video.FrameSource`), pushed through one
:class:`~ttsa3r_jax.streaming.Reconstructor` (the recurrent state carries across chunks, so the result equals one
``reconstruct`` call), and each chunk's predictions go to the :class:`~ttsa3r_jax.app.run_writer.RunWriter`, which
writes the folder (its layout: ``run_writer``). This module keeps the frame loop: revisit passes (only the last one
is written), ``--freeze``, the ray maps of ``--poses``, and the final state saved in ``OUT/state/``.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..core.spec import RunSpec
from ..errors import UserError
from ..geometry import ray_map
from ..images import crop_geometry
from ..provenance import load_model_cached
from ..streaming import Reconstructor
from . import exports
from . import known_cameras as kc
from .options import RunOptions
from .run_writer import (
    DEPTH_PNG_SCALE,
    RUN_INFO_NAME,
    STATE_DIR,
    FrameStats,
    RunResult,
    RunWriter,
    check_output_dir,
    is_run_output,
    run_provenance,
    write_staged,
)
from .video import FrameSource

__all__ = [
    "RunOptions",
    "RunResult",
    "FrameStats",
    "run_job",
    "check_output_dir",
    "DEPTH_PNG_SCALE",
    "RUN_INFO_NAME",
    "is_run_output",
    "reconstructor_for",
    "reopen",
    "write_staged",
    "STATE_DIR",
    "CAMERAS_NAME",
    "EXPORT_OUTPUTS",
    "KnownRays",
    "save_state",
]


# What the exports need: always computed, whatever --outputs asks for (no world-frame or colour head among them).
EXPORT_OUTPUTS = ("pts3d_in_self_view", "conf_self", "depth", "focal", "intrinsics", "cam_to_world", "update_rate")


# ---------------------------------------------------------------------------------------------------------------------
# the run
# ---------------------------------------------------------------------------------------------------------------------


def run_job(
    input_path,
    checkpoint,
    out,
    options: RunOptions | None = None,
    *,
    model=None,
    log: Callable[[str], None] = print,
    finalize: Callable[[Path], None] | None = None,
    truth: dict | None = None,
) -> RunResult:
    """Reconstruct ``input_path`` (video file, image folder or glob) with ``checkpoint`` into directory ``out``.

    ``model``: an already loaded :class:`~ttsa3r_jax.api.Model` for ``checkpoint`` (skips loading). ``finalize``:
    called with the complete, still temporary output directory just before it is renamed into place (e.g. to write
    a Rerun recording from it); an exception there discards the output like any other. ``truth``: exact ground
    truth for the summary plot (:class:`~ttsa3r_jax.app.run_writer.RunWriter`). Raises ValueError /
    FileNotFoundError / FileExistsError (and the converter's CheckpointError / ConversionError) on bad input,
    before anything is written or with the partial output removed.
    """
    opts = (options or RunOptions()).validate()
    out = check_output_dir(out, opts.overwrite, protected=(input_path, checkpoint))
    source = FrameSource(
        input_path,
        size=opts.size,
        frame_interval=opts.frame_interval,
        max_frames=opts.max_frames,
        square_ok=opts.square_ok,
    )
    try:
        if model is None:
            model = load_model_cached(checkpoint)
        note = size_note(model.cfg, opts.size)
        if note:
            log(note)
        return _run(source, model, checkpoint, out, opts, log, finalize, truth)
    finally:
        source.close()


def size_note(cfg, size: int) -> str | None:
    """A note when ``--size`` is not the long side the model was trained at (its config's ``img_size``: 512 for
    the released 512 models, 224 for the 224 one, 128 for the bundled default model), else None."""
    trained = max(cfg.img_size)
    if int(size) == trained:
        return None
    return (
        f"note: this model was trained at {trained} px (its img_size {cfg.img_size[1]}x{cfg.img_size[0]}) and "
        f"runs at --size {size} here; --size {trained} matches its training"
    )


def reconstructor_for(model, opts: RunOptions) -> Reconstructor:
    """The streaming :class:`~ttsa3r_jax.streaming.Reconstructor` of a run: its spec, with the outputs it asked
    for plus those the exports need (None: all)."""
    return Reconstructor(model, export_spec(opts.spec))


def export_spec(spec: RunSpec) -> RunSpec:
    """``spec`` with the outputs the exports need added to those it asks for (None: all)."""
    outputs = None if spec.outputs is None else tuple(sorted(set(spec.outputs) | set(EXPORT_OUTPUTS)))
    return spec.replace(outputs=outputs)


CAMERAS_NAME = "cameras.json"  # in STATE_DIR: how the run's frames and world relate to the input (ttsa3r query)


class KnownRays:
    """Ray maps of the frames of a run with ``--poses``: the trajectory re-expressed relative to the pose of its
    frame ``first`` (the run's first frame: its world), the intrinsics at the model's frames (app/known_cameras.py);
    checked before anything is computed. ``source``: the run's FrameSource or a live source (its ``files``, None
    for a video, a camera or a stream: poses by order; ``original_size()``: its frames' (h, w) before the resize)."""

    def __init__(self, opts: RunOptions, source, first: int = 0):
        cams, files = kc.read_trajectory(opts.poses), getattr(source, "files", None)
        if cams.names is not None and files is None and source.kind == "images":
            raise UserError(
                f"{opts.poses} names its frames, but a followed folder's frames are not known ahead: give a TUM "
                "trajectory (matched by order), or leave out --follow"
            )
        # COLMAP / nerfstudio name their images: each input frame gets the pose of its file name (TUM: by order)
        cams = kc.match_frames(cams, files, source.path, opts.poses)
        if source.num_frames is not None:
            kc.check_count(len(cams), source.num_frames, opts.poses)
        self.num, self.what = len(cams), opts.poses
        self.rel, self.to_run = kc.relative_to_first(cams.c2w, first)
        self.source_size = source.original_size()
        (_, _), box = crop_geometry(self.source_size[1], self.source_size[0], opts.size, opts.square_ok)
        box = [int(round(v)) for v in box]
        self.frame_size = (box[3] - box[1], box[2] - box[0])
        if opts.intrinsics is not None:
            k, given = kc.parse_intrinsics(opts.intrinsics, len(cams)), None
        elif cams.intrinsics is not None:
            k, given = cams.intrinsics, cams.image_size
        else:
            raise UserError(f"{opts.poses} holds no intrinsics: give --intrinsics fx,fy,cx,cy (of the input frames)")
        k = kc.model_intrinsics(
            k, self.source_size, given, self.frame_size, opts.size, opts.square_ok, opts.intrinsics or opts.poses
        )
        self.k = np.broadcast_to(k, (len(cams), 3, 3)) if len(k) == 1 else k

    def for_frames(self, positions, hw) -> np.ndarray:
        """The ray maps of the frames at ``positions`` (their order among the input's kept frames)."""
        positions = np.asarray(positions, np.int64)
        if len(positions) and positions.max() >= self.num:
            raise UserError(f"the input has more frames than the {self.num} poses of the trajectory {self.what}")
        if tuple(hw) != self.frame_size:
            raise UserError(
                f"frames are {hw[1]}x{hw[0]}, the intrinsics were mapped for {self.frame_size[1]}x{self.frame_size[0]}"
            )
        return np.asarray(ray_map(self.rel[positions], self.k[positions], hw[0], hw[1]))


def _run(source: FrameSource, model, checkpoint, out: Path, opts: RunOptions, log, finalize, truth) -> RunResult:
    """Stream ``source`` through the model; every chunk of the last pass goes to the run writer."""
    from tqdm import tqdm

    rec = reconstructor_for(model, opts)
    rays = KnownRays(opts, source) if opts.poses else None
    total = None if source.num_frames is None else source.num_frames * opts.spec.revisit
    compute_s = 0.0
    with RunWriter(
        out,
        opts,
        info=run_provenance(source, model, checkpoint, opts),
        title=f"{Path(source.path).name}: {opts.spec.update}",
        finalize=finalize,
        truth=truth,
        log=log,
        save_state=(lambda folder: save_state(folder, rec, opts, rays, writer)) if opts.save_state else None,
    ) as writer:
        bar = tqdm(
            total=total,
            unit="frame",
            desc="reconstructing",
            disable=not opts.progress,
            dynamic_ncols=True,
            file=sys.stderr,
        )
        try:
            for p in range(opts.spec.revisit):  # revisit passes: only the last one is written
                if p > 0:
                    rec.next_pass()
                src = source if p == 0 else reopen(source)
                last, seen = p == opts.spec.revisit - 1, 0
                for chunk in src.chunks(opts.chunk_size):
                    t0 = time.perf_counter()
                    kw = {}
                    if rays is not None:
                        kw["ray_maps"] = rays.for_frames(np.arange(seen, seen + len(chunk)), chunk.images.shape[1:3])
                    pred = {k: np.asarray(v) for k, v in rec.push_chunk(chunk.images, **kw).items()}
                    compute_s += time.perf_counter() - t0
                    seen += len(chunk)
                    bar.update(writer.add_chunk(pred, chunk) if last else len(chunk))
                if p > 0 and seen != rec.pass_frames:
                    raise UserError(f"{source.path}: pass {p + 1} read {seen} frames, the first {rec.pass_frames}")
        finally:
            bar.close()
        if writer.num_frames == 0:
            raise UserError(f"{source.path}: no frames to process")
        if rays is not None:
            kc.check_count(rays.num, writer.num_frames, opts.poses)
        return writer.finish(compute_s)


def reopen(source: FrameSource) -> FrameSource:
    """A new reader of the same input with the same settings (a video is read once per reader)."""
    return FrameSource(
        source.path,
        size=source.size,
        frame_interval=source.frame_interval,
        max_frames=source.max_frames,
        square_ok=source.square_ok,
    )


def save_state(folder: Path, rec, opts: RunOptions, rays: KnownRays | None, writer: RunWriter) -> None:
    """The run's final state (``Reconstructor.save``) and ``cameras.json``: the frames' size, the first frame's
    intrinsics at that size, and the transform from the input trajectory's world to the run's (``--poses``)."""
    rec.save(folder)
    k0 = np.asarray(rays.k[0] if rays is not None else writer.intrinsics[0], np.float64)
    meta = {
        "frame_size": list(writer.frame_size),
        "intrinsics": k0.tolist(),
        "size": opts.size,
        "square_ok": opts.square_ok,
        "source_size": None if rays is None else list(rays.source_size),
        "input_to_run": None if rays is None else rays.to_run.tolist(),
    }
    exports.atomic_write_bytes(folder / CAMERAS_NAME, (json.dumps(meta, indent=2) + "\n").encode())
