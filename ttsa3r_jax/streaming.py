"""Streaming reconstruction for live sources: push frames (or chunks), get predictions as they come.

Built on the same chunk program as :func:`ttsa3r_jax.reconstruct` (``api.run_schedule``); the carry between pushes
is the same :class:`~ttsa3r_jax.core.sequence.StreamState` (the recurrent carry and the pose chain), kept on the device,
so streaming a video equals reconstructing it at once and a push needs no device->host round trip before the next.
The state can be saved with orbax and restored to resume a stream or to query it
(:meth:`Reconstructor.query`); the saved stream records every setting and a digest of the weights, and a mismatch
is refused.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import api
from .core import gates as gates_lib
from .core.checks import check_outputs, check_pose_chaining, check_reset_every, check_views
from .core.predictions import Predictions
from .core.recurrent import check_read_only
from .core.sequence import PoseChain, StreamState, check_resets, schedule, step_options
from .errors import UserError
from .loading import Model
from .model.config import config_to_string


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
    of a stream must have the same size. Options are those of :func:`ttsa3r_jax.reconstruct` (``outputs``,
    ``resets`` (absolute frame indices) and ``read_only`` too); ``push`` / ``push_chunk`` take the per-frame view
    arguments (``ray_maps``, ``image_mask``, ``ray_mask``, ``write_mask``). Every push runs through the one
    fixed-size chunk program, so a stream compiles once whatever its chunk sizes.
    """

    def __init__(
        self,
        model: Model,
        update: str = "ttsa3r",
        *,
        tau: float = gates_lib.DEFAULT_TAU,
        fusion: str = "mul",
        abs_after_mean: bool = True,
        reset_every: int | None = None,
        resets=None,
        reset_pose: str | None = None,
        pose_chaining: str = "anchored",
        return_states: bool = False,
        outputs=None,
        read_only: str = "freeze",
    ):
        self.model = model
        self.gate = gates_lib.gate_config(update, tau=tau, fusion=fusion, abs_after_mean=abs_after_mean)
        self.reset_every = check_reset_every(reset_every)
        self.resets = check_resets(resets)
        self.outputs = check_outputs(outputs, return_states)
        self.read_only = check_read_only(read_only)
        self.reset_pose = reset_pose
        step_options(update, self.outputs, return_states, reset_pose, read_only)  # checks reset_pose now
        self.return_states = bool(return_states)
        self.pose_chaining = check_pose_chaining(pose_chaining)
        # every setting that shapes the stream's results; a saved stream resumes only under the same ones
        self.settings = {
            "update": update,
            "tau": float(tau),
            "fusion": fusion,
            "abs_after_mean": bool(abs_after_mean),
            "reset_every": self.reset_every,
            "resets": list(self.resets),
            "reset_pose": reset_pose,
            "pose_chaining": pose_chaining,
            "read_only": read_only,
            "return_states": bool(return_states),
            "outputs": None if self.outputs is None else list(self.outputs),
            "model_config": config_to_string(model.cfg),
            "compute_dtype": model.cfg.compute_dtype,
        }
        self.frame_size: tuple[int, int] | None = None
        self.final_state: StreamState | None = None
        self.frames_seen = 0
        self._digest: str | None = None

    @property
    def update(self) -> str:
        return self.settings["update"]

    @property
    def state(self):
        """The recurrent carry (``final_state.carry``), None before the first push."""
        return None if self.final_state is None else self.final_state.carry

    @property
    def chain(self) -> PoseChain:
        return PoseChain.start() if self.final_state is None else self.final_state.chain

    # --- pushing -----------------------------------------------------------------------------------------------
    def push(
        self, frame, ray_map=None, *, has_image: bool = True, has_ray: bool | None = None, write: bool = True
    ) -> Predictions:
        """Process one frame (and/or its ray map); returns its predictions (no time axis)."""
        pred = self.push_chunk(
            np.asarray(frame)[None],
            None if ray_map is None else np.asarray(ray_map)[None],
            image_mask=np.array([has_image]),
            ray_mask=None if has_ray is None else np.array([has_ray]),
            write_mask=np.array([write]),
        )
        return Predictions({k: v[0] for k, v in pred.items()})

    def push_chunk(self, frames, ray_maps=None, *, image_mask=None, ray_mask=None, write_mask=None) -> Predictions:
        """Process ``(n, H, W, 3)`` frames (with the view arguments of :func:`ttsa3r_jax.reconstruct`); returns
        predictions with a leading n axis."""
        views = check_views(
            frames,
            self.model.cfg.patch_size,
            False,
            ray_maps=ray_maps,
            image_mask=image_mask,
            ray_mask=ray_mask,
            write_mask=write_mask,
        )
        imgs = views["images"]
        hw = tuple(imgs.shape[1:3])
        if self.frame_size is None:
            self.frame_size = hw
            self.final_state = api.start_program(self.model.cfg, hw)(self.model.params)
        elif hw != self.frame_size:
            raise UserError(
                f"frame size {hw[0]}x{hw[1]} differs from the stream's {self.frame_size[0]}x"
                f"{self.frame_size[1]} (HxW); start a new Reconstructor"
            )
        n_frames = imgs.shape[0]
        local_resets = [r - self.frames_seen for r in self.resets if 0 <= r - self.frames_seen < n_frames]
        sched = schedule(n_frames, self.reset_every, local_resets, start=self.frames_seen)
        options = step_options(
            None, self.outputs, self.return_states, self.reset_pose, self.read_only, views["ray_maps"] is not None
        )
        self.final_state, out = api.run_schedule(
            self.model,
            self.gate,
            sched,
            imgs,
            views["ray_maps"],
            views["image_mask"],
            views["ray_mask"],
            views["write_mask"],
            options,
            self.pose_chaining,
            self.outputs,
            state=self.final_state,
        )
        self.frames_seen += n_frames
        return Predictions({k: np.take(v, sched.kept, axis=0) for k, v in out.items()})

    def query(self, ray_maps, outputs=None) -> Predictions:
        """Render virtual cameras ``ray_maps (K, H, W, 6)`` from the stream's state (:func:`ttsa3r_jax.query`)."""
        if self.final_state is None:
            raise UserError("nothing to query: no frame has been pushed (or restored) yet")
        return api.query(self.model, self.final_state, ray_maps, outputs)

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

        if self.final_state is None:
            raise UserError("nothing to save: no frame has been pushed yet")
        path = Path(path).resolve()
        if path.exists():
            raise FileExistsError(f"{path} already exists")
        meta = {
            "frame_size": list(self.frame_size),
            "frames_seen": self.frames_seen,
            "settings": self.settings,
            "weights_digest": self._weights_digest(),
        }
        tree = jax.tree_util.tree_map(np.asarray, {"carry": self.final_state.carry, "chain": self.final_state.chain})
        with ocp.StandardCheckpointer() as ckptr:
            ckptr.save(path / "state", tree)
        (path / "stream.json").write_text(json.dumps(meta, indent=2))

    def restore(self, path: str | os.PathLike) -> Reconstructor:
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
            raise UserError(
                f"the saved stream {path} was made with other weights (digest "
                f"{meta.get('weights_digest')}, this model {self._weights_digest()})"
            )
        hw = tuple(meta["frame_size"])
        start = api.start_program(self.model.cfg, hw)(self.model.params)
        abstract = jax.tree_util.tree_map(np.asarray, {"carry": start.carry, "chain": start.chain})
        with ocp.StandardCheckpointer() as ckptr:
            tree = ckptr.restore(path / "state", abstract)
        self.final_state = StreamState(
            carry=jax.tree_util.tree_map(jnp.asarray, tree["carry"]),
            chain=jax.tree_util.tree_map(jnp.asarray, tree["chain"]),
        )
        self.frame_size, self.frames_seen = hw, int(meta["frames_seen"])
        return self
