"""Streaming reconstruction for live sources: push frames (or chunks), get predictions as they come.

Built on the same scan as :func:`ttsa3r_jax.reconstruct` (``recurrent.scan_views``); the carry between pushes is the
same :class:`~ttsa3r_jax.recurrent.RecurrentState` plus a small :class:`PoseChain` (how chunk-local poses map into
the world frame), both kept on the device, so streaming a video equals reconstructing it at once and a push needs
no device->host round trip before the next. The carry can be saved with orbax and restored to resume a stream;
the saved stream records every setting and a digest of the weights, and a mismatch is refused.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path
from typing import Optional

import flax
import jax
import jax.numpy as jnp
import numpy as np

from . import gates as gates_lib
from . import geometry
from .errors import UserError
from .loading import Model
from .memory import trim_after_compile
from .model import layers
from .model.config import ModelConfig, config_to_string
from .predictions import Predictions, add_camera_geometry, heads_for
from .recurrent import RecurrentState, StepOptions, bucket_size, initial_carry, scan_views, view_schedule
from .validation import (check_images, check_outputs, check_pose_chaining, check_reset_every, pad_axis,
                         reset_pose_param)


@flax.struct.dataclass
class PoseChain:
    """Where the stream's chunk-local poses sit in the world frame (the pose part of the carry).

    ``anchor (4, 4)``: world <- current chunk (anchored chaining) or the product of earlier reset views' poses
    (TTT3R demo chaining); ``last_local (4, 4)``: chunk-local pose of the last decoded view; ``new_chunk ()``: the
    state was reset after the last decoded view.
    """
    anchor: jax.Array
    last_local: jax.Array
    new_chunk: jax.Array

    @classmethod
    def start(cls) -> "PoseChain":
        eye = jnp.eye(4, dtype=jnp.float32)
        return cls(anchor=eye, last_local=eye, new_chunk=jnp.zeros((), jnp.bool_))


def chain_chunk(chain: PoseChain, local, resets, n_views, pose_chaining: str):
    """World poses of a chunk's ``local (V, 4, 4)`` views (``resets (V,)``; views from ``n_views`` on are padding)
    and the chain after its last real view; :func:`geometry.chain_reset_poses` /
    :func:`geometry.chain_reset_poses_ttt3r_demo` over the stream so far."""
    last = n_views - 1
    if pose_chaining == "anchored":
        # the previous view leads the sequence, so a reset after it anchors this chunk's first view to it
        seq = jnp.concatenate([chain.last_local[None], local], axis=0)
        flags = jnp.concatenate([chain.new_chunk[None], resets], axis=0)
        world = geometry._matmul(chain.anchor, geometry.chain_reset_poses(seq, flags)[1:])
        anchor = geometry._matmul(world[last], geometry.invert_rigid(local[last]))
    else:
        # an identity view appended after the chunk reads off the product of its reset views' poses
        seq = jnp.concatenate([local, jnp.eye(4, dtype=local.dtype)[None]], axis=0)
        flags = jnp.concatenate([resets, jnp.zeros((1,), bool)], axis=0)
        flags = flags & (jnp.arange(flags.shape[0]) < n_views)
        chained = geometry.chain_reset_poses_ttt3r_demo(seq, flags)
        world = geometry._matmul(chain.anchor, chained[:-1])
        anchor = geometry._matmul(chain.anchor, chained[-1])
    return world, PoseChain(anchor=anchor, last_local=local[last], new_chunk=resets[last])


@functools.lru_cache(maxsize=16)
def _chunk_fn(cfg: ModelConfig, options: StepOptions, outputs: Optional[tuple[str, ...]], pose_chaining: str,
              trace_settings: tuple = ()):
    """One jitted chunk: scan (views padded to a bucket, padding invalid), pose chaining, kept views, camera
    geometry and the requested ``outputs`` (None: all). ``trace_settings``: :func:`layers.trace_settings`, only a
    cache key."""
    def run(params, gate, carry, chain, images, frames, resets, valid, kept, n_views):
        carry, raw = scan_views(params, cfg, gate, images, frames, resets, valid, options, carry=carry)
        local = geometry.pose_encoding_to_c2w(raw["camera_pose"])
        world, chain = chain_chunk(chain, local, resets, n_views, pose_chaining)
        out = add_camera_geometry({k: jnp.take(v, kept, axis=0) for k, v in raw.items()})
        out["cam_to_world"] = jnp.take(world, kept, axis=0)
        if outputs is not None:
            out = {k: out[k] for k in outputs}
        return carry, chain, out
    return jax.jit(run)


def params_digest(params) -> str:
    """BLAKE2b of every weight (path, dtype, shape, bytes) in path order: identifies the weights of a stream."""
    h = hashlib.blake2b(digest_size=16)
    for path, leaf in sorted(jax.tree_util.tree_leaves_with_path(params), key=lambda pl: jax.tree_util.keystr(pl[0])):
        arr = np.asarray(leaf)
        h.update(f"{jax.tree_util.keystr(path)}|{arr.dtype}|{arr.shape}|".encode())
        h.update(np.ascontiguousarray(arr).view(np.uint8).reshape(-1).data)
    return h.hexdigest()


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
        self.model = model
        self.gate = gates_lib.gate_config(update, tau=tau, fusion=fusion, abs_after_mean=abs_after_mean)
        self.reset_every = check_reset_every(reset_every)
        self.outputs = check_outputs(outputs, return_states)
        self.options = StepOptions(pose_param_after_reset=reset_pose_param(reset_pose), return_states=return_states,
                                   heads=heads_for(self.outputs))
        self.pose_chaining = check_pose_chaining(pose_chaining)
        # every setting that shapes the stream's results; a saved stream resumes only under the same ones
        self.settings = {"update": update, "tau": float(tau), "fusion": fusion, "abs_after_mean": bool(abs_after_mean),
                         "reset_every": self.reset_every, "reset_pose": reset_pose, "pose_chaining": pose_chaining,
                         "return_states": bool(return_states),
                         "outputs": None if self.outputs is None else list(self.outputs),
                         "model_config": config_to_string(model.cfg), "compute_dtype": model.cfg.compute_dtype}
        self.frame_size: Optional[tuple[int, int]] = None
        self.state: Optional[RecurrentState] = None
        self.chain = PoseChain.start()
        self.frames_seen = 0
        self._digest: Optional[str] = None

    @property
    def update(self) -> str:
        return self.settings["update"]

    # --- pushing -----------------------------------------------------------------------------------------------
    def push(self, frame) -> Predictions:
        """Process one frame; returns its predictions (no time axis)."""
        pred = self.push_chunk(np.asarray(frame)[None])
        return Predictions({k: v[0] for k, v in pred.items()})

    def push_chunk(self, frames) -> Predictions:
        """Process ``(n, H, W, 3)`` frames in one scan; returns predictions with a leading n axis."""
        imgs = check_images(frames, self.model.cfg.patch_size, batched=False)
        hw = tuple(imgs.shape[1:3])
        if self.frame_size is None:
            self.frame_size = hw
            self.state = initial_carry(self.model.params, self.model.cfg, self._num_tokens(hw))
        elif hw != self.frame_size:
            raise UserError(f"frame size {hw[0]}x{hw[1]} differs from the stream's {self.frame_size[0]}x"
                             f"{self.frame_size[1]} (HxW); start a new Reconstructor")
        frames_idx, resets, dups = view_schedule(imgs.shape[0], self.reset_every, start=self.frames_seen)
        n_views, n_frames = len(frames_idx), imgs.shape[0]
        v_pad, t_pad = bucket_size(n_views), bucket_size(n_frames)
        valid = pad_axis(np.ones(n_views, bool), v_pad)
        kept = pad_axis(np.flatnonzero(~dups).astype(np.int32), t_pad)
        fn = _chunk_fn(self.model.cfg, self.options, self.outputs, self.pose_chaining, layers.trace_settings())
        with trim_after_compile():
            self.state, self.chain, out = fn(self.model.params, self.gate, self.state, self.chain,
                                             pad_axis(imgs, t_pad), pad_axis(frames_idx, v_pad),
                                             pad_axis(resets, v_pad), valid, kept, np.int32(n_views))
            out = jax.device_get(out)
        self.frames_seen += n_frames
        return Predictions({k: v[:n_frames] for k, v in out.items()})

    def _num_tokens(self, hw) -> int:
        patch = self.model.cfg.patch_size
        return (hw[0] // patch) * (hw[1] // patch)

    def _weights_digest(self) -> str:
        if self._digest is None:
            self._digest = params_digest(self.model.params)
        return self._digest

    # --- saving and resuming -------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Save the stream position (carry, pose chain, counters, settings, weights digest) to a new directory."""
        import orbax.checkpoint as ocp

        if self.state is None:
            raise UserError("nothing to save: no frame has been pushed yet")
        path = Path(path).resolve()
        if path.exists():
            raise FileExistsError(f"{path} already exists")
        meta = {"frame_size": list(self.frame_size), "frames_seen": self.frames_seen, "settings": self.settings,
                "weights_digest": self._weights_digest()}
        tree = jax.tree_util.tree_map(np.asarray, {"carry": self.state, "chain": self.chain})
        with ocp.StandardCheckpointer() as ckptr:
            ckptr.save(path / "state", tree)
        (path / "stream.json").write_text(json.dumps(meta, indent=2))

    def restore(self, path: str | os.PathLike) -> "Reconstructor":
        """Resume from :meth:`save` output; the model's weights and every setting must be the saved ones."""
        import orbax.checkpoint as ocp

        path = Path(path).resolve()
        meta_file = path / "stream.json"
        if not meta_file.is_file():
            raise FileNotFoundError(f"{path} is not a saved stream (no stream.json)")
        meta = json.loads(meta_file.read_text())
        saved = meta.get("settings", {})
        differ = [f"{k}={saved.get(k)!r} (now {v!r})" for k, v in self.settings.items() if saved.get(k) != v]
        if differ:
            raise UserError(f"the saved stream {path} used other settings: {'; '.join(differ)}")
        if meta.get("weights_digest") != self._weights_digest():
            raise UserError(f"the saved stream {path} was made with other weights (digest "
                             f"{meta.get('weights_digest')}, this model {self._weights_digest()})")
        hw = tuple(meta["frame_size"])
        abstract = jax.tree_util.tree_map(np.asarray, {
            "carry": initial_carry(self.model.params, self.model.cfg, self._num_tokens(hw)),
            "chain": PoseChain.start()})
        with ocp.StandardCheckpointer() as ckptr:
            tree = ckptr.restore(path / "state", abstract)
        self.state = jax.tree_util.tree_map(jnp.asarray, tree["carry"])
        self.chain = jax.tree_util.tree_map(jnp.asarray, tree["chain"])
        self.frame_size, self.frames_seen = hw, int(meta["frames_seen"])
        return self
