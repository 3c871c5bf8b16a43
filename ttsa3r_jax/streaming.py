"""Streaming reconstruction for live sources: push frames (or chunks), get predictions as they come.

Built on the same scan as :func:`ttsa3r_jax.reconstruct` (``recurrent.scan_views``); the carry between pushes is the
same :class:`~ttsa3r_jax.recurrent.RecurrentState`, so streaming a video equals reconstructing it at once. The
carry can be saved with orbax and restored to resume a stream.
"""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import gates as gates_lib
from . import geometry
from .api import (POSE_CHAININGS, Model, Predictions, _check_images, _check_outputs, _check_reset_every,
                  _pad_axis, _reset_pose_param, add_camera_geometry, heads_for)
from .config import ModelConfig
from .recurrent import RecurrentState, StepOptions, bucket_size, initial_carry, scan_views, view_schedule


@functools.lru_cache(maxsize=16)
def _chunk_fn(cfg: ModelConfig, options: StepOptions, outputs: Optional[tuple[str, ...]]):
    """One jitted chunk: scan (views padded to a bucket, padding invalid), kept views, camera geometry, the
    requested ``outputs`` (None: all) and the chunk-local camera-to-world of every view (chained on the host)."""
    def run(params, gate, carry, images, frames, resets, valid, kept):
        carry, raw = scan_views(params, cfg, gate, images, frames, resets, valid, options, carry=carry)
        local = geometry.pose_encoding_to_c2w(raw["camera_pose"])
        out = add_camera_geometry({k: jnp.take(v, kept, axis=0) for k, v in raw.items()})
        if outputs is not None:
            out = {k: out[k] for k in outputs if k in out}  # cam_to_world is chained on the host
        return carry, out, local
    return jax.jit(run)


class Reconstructor:
    """``Reconstructor(model, update="ttsa3r", ...)``; ``push(frame)`` -> one frame's :class:`Predictions`.

    ``frame``: ``(H, W, 3)`` float in [-1, 1] (as ``load_images`` / ``images.preprocess_frame`` give). Every frame
    of a stream must have the same size. Options are those of :func:`ttsa3r_jax.reconstruct` (``outputs`` too).
    Chunks are padded to a power-of-two number of views, so a stream of equal chunks compiles once (plus once
    for a shorter last chunk of another bucket).
    """

    def __init__(self, model: Model, update: str = "ttsa3r", *, tau: float = gates_lib.DEFAULT_TAU,
                 fusion: str = "mul", abs_after_mean: bool = True, reset_every: Optional[int] = None,
                 reset_pose: Optional[str] = None, pose_chaining: str = "anchored", return_states: bool = False,
                 outputs=None):
        if pose_chaining not in POSE_CHAININGS:
            raise ValueError(f"pose_chaining must be one of {', '.join(POSE_CHAININGS)}, got {pose_chaining!r}")
        self.model = model
        self.update = update
        self.gate = gates_lib.gate_config(update, tau=tau, fusion=fusion, abs_after_mean=abs_after_mean)
        self.reset_every = _check_reset_every(reset_every)
        self.outputs = _check_outputs(outputs, return_states)
        self.options = StepOptions(pose_param_after_reset=_reset_pose_param(reset_pose), return_states=return_states,
                                   heads=heads_for(self.outputs))
        self.pose_chaining = pose_chaining
        self.frame_size: Optional[tuple[int, int]] = None
        self.state: Optional[RecurrentState] = None
        self.frames_seen = 0
        self._anchor = np.eye(4)          # anchored chaining: world <- current chunk
        self._last_pose = np.eye(4)       # global pose of the last decoded view
        self._new_chunk = True            # the next decoded view opens a chunk
        self._views_decoded = 0

    # --- pushing -----------------------------------------------------------------------------------------------
    def push(self, frame) -> Predictions:
        """Process one frame; returns its predictions (no time axis)."""
        pred = self.push_chunk(np.asarray(frame)[None])
        return Predictions({k: v[0] for k, v in pred.items()})

    def push_chunk(self, frames) -> Predictions:
        """Process ``(n, H, W, 3)`` frames in one scan; returns predictions with a leading n axis."""
        imgs = _check_images(frames, self.model.cfg.patch_size, batched=False)
        hw = tuple(imgs.shape[1:3])
        if self.frame_size is None:
            self.frame_size = hw
            n_tokens = (hw[0] // self.model.cfg.patch_size) * (hw[1] // self.model.cfg.patch_size)
            self.state = initial_carry(self.model.params, self.model.cfg, n_tokens)
        elif hw != self.frame_size:
            raise ValueError(f"frame size {hw[0]}x{hw[1]} differs from the stream's {self.frame_size[0]}x"
                             f"{self.frame_size[1]} (HxW); start a new Reconstructor")
        frames_idx, resets, dups = view_schedule(imgs.shape[0], self.reset_every, start=self.frames_seen)
        n_views, n_frames = len(frames_idx), imgs.shape[0]
        v_pad, t_pad = bucket_size(n_views), bucket_size(n_frames)
        valid = _pad_axis(np.ones(n_views, bool), v_pad)
        kept = _pad_axis(np.flatnonzero(~dups).astype(np.int32), t_pad)
        fn = _chunk_fn(self.model.cfg, self.options, self.outputs)
        self.state, raw, local = fn(self.model.params, self.gate, self.state, _pad_axis(imgs, t_pad),
                                    _pad_axis(frames_idx, v_pad), _pad_axis(resets, v_pad), valid, kept)
        raw, local = jax.device_get((raw, local))
        self.frames_seen += n_frames
        pred = self._finish({k: v[:n_frames] for k, v in raw.items()}, local[:n_views], resets, dups)
        if self.outputs is not None and "cam_to_world" not in self.outputs:
            del pred["cam_to_world"]
        return pred

    def _finish(self, out, local, resets, dups) -> Predictions:
        local = np.asarray(local, np.float64)
        poses = []
        for v in range(local.shape[0]):
            if self.pose_chaining == "anchored" and self._new_chunk and self._views_decoded > 0:
                self._anchor = self._last_pose @ np.linalg.inv(local[v])
            g = self._anchor @ local[v]
            if not dups[v]:
                poses.append(g)
            if self.pose_chaining == "ttt3r_demo" and resets[v]:
                self._anchor = self._anchor @ local[v]   # TTT3R demo: product of earlier reset views' poses
            self._last_pose = g
            self._new_chunk = bool(resets[v])
            self._views_decoded += 1
        out["cam_to_world"] = np.stack(poses).astype(np.float32)
        return Predictions(out)

    # --- saving and resuming -------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Save the stream position (carry, pose anchors, counters) to a new directory with orbax."""
        import orbax.checkpoint as ocp

        if self.state is None:
            raise ValueError("nothing to save: no frame has been pushed yet")
        path = Path(path).resolve()
        if path.exists():
            raise FileExistsError(f"{path} already exists")
        meta = {"frame_size": list(self.frame_size), "frames_seen": self.frames_seen, "update": self.update,
                "reset_every": self.reset_every, "pose_chaining": self.pose_chaining,
                "new_chunk": self._new_chunk, "views_decoded": self._views_decoded}
        tree = {"carry": jax.tree_util.tree_map(np.asarray, self.state), "anchor": self._anchor,
                "last_pose": self._last_pose}
        with ocp.StandardCheckpointer() as ckptr:
            ckptr.save(path / "state", tree)
        (path / "stream.json").write_text(json.dumps(meta, indent=2))

    def restore(self, path: str | os.PathLike) -> "Reconstructor":
        """Resume from :meth:`save` output (same model and options); returns self."""
        import orbax.checkpoint as ocp

        path = Path(path).resolve()
        meta_file = path / "stream.json"
        if not meta_file.is_file():
            raise FileNotFoundError(f"{path} is not a saved stream (no stream.json)")
        meta = json.loads(meta_file.read_text())
        if meta["reset_every"] != self.reset_every or meta["pose_chaining"] != self.pose_chaining:
            raise ValueError("saved stream used other reset/pose options: "
                             f"reset_every={meta['reset_every']}, pose_chaining={meta['pose_chaining']}")
        hw = tuple(meta["frame_size"])
        cfg = self.model.cfg
        n_tokens = (hw[0] // cfg.patch_size) * (hw[1] // cfg.patch_size)
        abstract = {"carry": jax.tree_util.tree_map(np.asarray, initial_carry(self.model.params, cfg, n_tokens)),
                    "anchor": np.eye(4), "last_pose": np.eye(4)}
        with ocp.StandardCheckpointer() as ckptr:
            tree = ckptr.restore(path / "state", abstract)
        self.state = jax.tree_util.tree_map(jnp.asarray, tree["carry"])
        self._anchor, self._last_pose = np.asarray(tree["anchor"]), np.asarray(tree["last_pose"])
        self.frame_size, self.frames_seen = hw, int(meta["frames_seen"])
        self._new_chunk = bool(meta["new_chunk"])
        self._views_decoded = int(meta["views_decoded"])
        return self
