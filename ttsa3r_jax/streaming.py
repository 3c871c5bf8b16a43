"""Streaming reconstruction for live sources: push frames (or chunks), get predictions as they come.

Built on the same chunk program as :func:`ttsa3r_jax.reconstruct` (``api.run_schedule``); the carry between pushes
is the same :class:`~ttsa3r_jax.core.sequence.StreamState` (the recurrent carry and the pose chain), kept on the device,
so streaming a video equals reconstructing it at once and a push needs no device->host round trip before the next.
The state can be saved with orbax and restored to resume a stream or to query it
(:meth:`Reconstructor.query`); the saved stream records every setting and a digest of the weights, and a mismatch
is refused.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import api
from .core.checks import check_views
from .core.predictions import Predictions
from .core.sequence import PoseChain, StreamState, schedule
from .core.spec import RunSpec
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


STREAM_META_FIELDS = {"frame_size": list, "frames_seen": int, "settings": dict, "weights_digest": str}
_MAX_META_BYTES = 16 << 20
_MAX_COUNT = 10**12  # frames and passes of a stream


def _unique_keys(pairs) -> dict:
    out = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"the key {k[:40]!r} appears twice in one object")
        out[k] = v
    return out


def read_stream_meta(path) -> dict:
    """``stream.json`` of a saved stream folder ``path``, checked: JSON (bounded in size and nesting) holding an
    object with ``frame_size`` (two positive integers), ``frames_seen`` (>= 0), ``settings`` and ``weights_digest``,
    and the orbax folder ``state/`` beside it. One :class:`UserError` naming the folder and what is wrong."""
    path = Path(path)
    meta_file = path / "stream.json"
    if not meta_file.is_file():
        raise UserError(f"{path} is not a saved stream (no stream.json)")
    try:
        data = meta_file.read_bytes()[: _MAX_META_BYTES + 1]
        if len(data) > _MAX_META_BYTES:
            raise UserError(f"the saved stream {path} is damaged: stream.json is over {_MAX_META_BYTES >> 20} MiB")
        meta = json.loads(data.decode("utf-8-sig"), object_pairs_hook=_unique_keys)
    except (UnicodeDecodeError, ValueError, RecursionError) as err:
        if isinstance(err, UserError):
            raise
        why = "not UTF-8 text" if isinstance(err, UnicodeDecodeError) else "not JSON"
        raise UserError(f"the saved stream {path} is damaged: stream.json is {why} ({str(err)[:120]})") from None
    except OSError as err:
        raise UserError(f"the saved stream {path}: cannot read stream.json ({err.strerror or err})") from None
    if not isinstance(meta, dict):
        raise UserError(f"the saved stream {path} is damaged: stream.json does not hold an object")
    for key, kind in STREAM_META_FIELDS.items():
        if key not in meta:
            raise UserError(f"the saved stream {path} is damaged: stream.json has no field {key!r}")
        value = meta[key]
        if not isinstance(value, kind) or isinstance(value, bool):
            raise UserError(f"the saved stream {path} is damaged: stream.json's {key!r} is not a {kind.__name__}")
    hw = meta["frame_size"]
    if len(hw) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and 0 < v < 100_000 for v in hw):
        raise UserError(f"the saved stream {path} is damaged: stream.json's frame_size {str(hw)[:80]} is not H, W")
    if not 0 <= meta["frames_seen"] < _MAX_COUNT:
        raise UserError(f"the saved stream {path} is damaged: stream.json's frames_seen is out of range")
    passes = meta.get("passes", {})
    if not isinstance(passes, dict) or any(
        not isinstance(passes.get(k, 0), int)
        or isinstance(passes.get(k, 0), bool)
        or not 0 <= passes.get(k, 0) < _MAX_COUNT
        for k in ("index", "start")
    ):
        raise UserError(f"the saved stream {path} is damaged: stream.json's 'passes' is not an object of integers")
    if not (path / "state").is_dir():
        raise UserError(f"the saved stream {path} is damaged: no state/ folder (the saved carry) beside stream.json")
    return meta


def _restore_tree(ocp, path: Path, abstract, digest: str | None = None) -> dict:
    """The orbax tree of ``path/state`` shaped as ``abstract``; a missing, truncated or garbled file of it, arrays
    of other shapes or with non-finite values, or (where stream.json records it: ``state_digest``, the
    :func:`params_digest` of the saved tree) other bytes than were saved, are one :class:`UserError` naming the
    folder."""
    try:
        with ocp.StandardCheckpointer() as ckptr:
            tree = ckptr.restore(path / "state", abstract)
    except Exception as err:  # orbax / tensorstore raise many types for damaged files; none is a bug of ours
        msg = " ".join(str(err).split())[:200] or type(err).__name__
        raise UserError(f"the saved stream {path} is damaged: its state/ cannot be restored ({msg})") from None
    want = jax.tree_util.tree_leaves_with_path(abstract)
    got = jax.tree_util.tree_leaves(tree)
    if len(got) != len(want):
        raise UserError(f"the saved stream {path} is damaged: its state/ holds {len(got)} arrays, not {len(want)}")
    for (key, ref), arr in zip(want, got):
        arr = np.asarray(arr)
        name = jax.tree_util.keystr(key)
        if arr.shape != ref.shape or arr.dtype != ref.dtype:
            raise UserError(
                f"the saved stream {path} is damaged: state{name} is {arr.dtype}{list(arr.shape)}, "
                f"expected {ref.dtype}{list(ref.shape)}"
            )
        if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
            raise UserError(f"the saved stream {path} is damaged: state{name} holds non-finite values")
    if digest is not None and params_digest(tree) != digest:
        raise UserError(f"the saved stream {path} is damaged: its state/ does not hold the arrays saved (digest)")
    return tree


class Reconstructor:
    """``Reconstructor(model, spec)``; ``push(frame)`` -> one frame's :class:`Predictions`.

    ``spec``: a :class:`~ttsa3r_jax.RunSpec` (or a rule's name; None: the defaults, TTSA3R), and keyword settings
    as :func:`ttsa3r_jax.reconstruct` takes them (``resets`` are absolute frame indices). ``frame``: ``(H, W, 3)``
    float in [-1, 1] (as ``load_images`` / ``images.preprocess_frame`` give); every frame of a stream has the same
    size. ``push`` / ``push_chunk`` take the per-frame view arguments (``ray_maps``, ``image_mask``, ``ray_mask``,
    ``write_mask``). Every push runs through the one fixed-size chunk program, so a stream compiles once whatever
    its chunk sizes. The carried state is donated to the next push: keep :attr:`final_state` only until then.

    Revisit passes (``spec.revisit``): push the frames once, call :meth:`next_pass`, push them again; the listed
    ``resets`` apply in every pass and, with ``spec.freeze``, the passes after the first do not write.
    """

    def __init__(self, model: Model, spec: RunSpec | str | None = None, **settings):
        spec = api.run_spec(spec, **settings)
        if spec.sweep:
            raise UserError("a Reconstructor streams one gate setting; sweep with ttsa3r_jax.reconstruct_sweep")
        self.model = model
        self.spec = spec
        self.frame_size: tuple[int, int] | None = None
        self.final_state: StreamState | None = None
        self.frames_seen = 0
        self.pass_index = 0
        self.pass_start = 0  # frames_seen when this pass began
        self.pass_frames: int | None = None  # frames of the first pass
        self.added_resets: tuple[int, ...] = ()  # resets requested while streaming (add_reset)
        self._digest: str | None = None

    @property
    def settings(self) -> dict:
        """Every setting that shapes the stream's results (a saved stream resumes only under the same ones)."""
        return {
            **self.spec.describe(),
            "added_resets": list(self.added_resets),
            "model_config": config_to_string(self.model.cfg),
            "compute_dtype": self.model.cfg.compute_dtype,
        }

    @property
    def update(self) -> str:
        return self.spec.update

    @property
    def state(self):
        """The recurrent carry (``final_state.carry``), None before the first push."""
        return None if self.final_state is None else self.final_state.carry

    @property
    def chain(self) -> PoseChain:
        return PoseChain.start() if self.final_state is None else self.final_state.chain

    # --- passes and resets ---------------------------------------------------------------------------------------
    def next_pass(self) -> None:
        """Start the next revisit pass (``spec.revisit`` passes in all): the frames are pushed again from the
        first; the spec's ``resets`` apply again, and with ``spec.freeze`` the pass does not write."""
        if self.pass_index + 1 >= self.spec.revisit:
            raise UserError(f"the spec has {self.spec.revisit} pass(es); pass {self.pass_index + 2} cannot start")
        seen = self.frames_seen - self.pass_start
        if self.pass_frames is None:
            self.pass_frames = seen
        elif seen != self.pass_frames:
            raise UserError(f"pass {self.pass_index + 1} pushed {seen} frames, the first {self.pass_frames}")
        self.pass_index += 1
        self.pass_start = self.frames_seen

    def add_reset(self, frame: int | None = None) -> int:
        """Reset state and memory after absolute frame ``frame`` (default: the next frame to be pushed), as a
        listed reset would; recorded in :attr:`settings`. Returns the frame index."""
        frame = self.frames_seen if frame is None else int(frame)
        if frame < self.frames_seen:
            raise UserError(f"frame {frame} has been pushed already (frames seen: {self.frames_seen})")
        self.added_resets = tuple(sorted(set(self.added_resets) | {frame}))
        return frame

    def _resets_in(self, first: int, n: int) -> list[int]:
        """The chunk-local resets of frames ``first .. first + n - 1`` (absolute indices)."""
        listed = [r + self.pass_start for r in self.spec.resets]  # per pass
        return sorted({r - first for r in (*listed, *self.added_resets) if 0 <= r - first < n})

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
            ray_maps=ray_maps,
            image_mask=image_mask,
            ray_mask=ray_mask,
            write_mask=write_mask,
        )
        hw = views.frame_size
        if self.frame_size is None:
            self.frame_size = hw
            self.final_state = api.start_program(self.model.cfg, hw, (1, 1))(self.model.params)
            self.final_state = jax.tree_util.tree_map(lambda x: x[0, 0], self.final_state)
        elif hw != self.frame_size:
            raise UserError(
                f"frame size {hw[0]}x{hw[1]} differs from the stream's {self.frame_size[0]}x"
                f"{self.frame_size[1]} (HxW); start a new Reconstructor"
            )
        if self.spec.freeze and self.pass_index > 0:
            views = dataclasses.replace(views, write_mask=np.zeros_like(views.write_mask))
        n_frames = views.num_frames
        local = self.spec.replace(resets=self._resets_in(self.frames_seen, n_frames), revisit=1, freeze=False)
        sched = schedule(n_frames, local, start=self.frames_seen)
        state = jax.tree_util.tree_map(lambda x: x[None, None], self.final_state)
        state, out = api.run_schedule(self.model, self.spec, sched, views.with_batch_axis(), state=state)
        self.final_state = jax.tree_util.tree_map(lambda x: x[0, 0], state)
        self.frames_seen += n_frames
        return Predictions({k: np.take(v[:, 0, 0], sched.kept, axis=0) for k, v in out.items()})

    def query(self, ray_maps, outputs=None) -> Predictions:
        """Render virtual cameras ``ray_maps (K, H, W, 6)`` from the stream's state (:func:`ttsa3r_jax.query`)."""
        if self.final_state is None:
            raise UserError("nothing to query: no frame has been pushed (or restored) yet")
        return api.query(self.model, self.final_state, ray_maps, outputs)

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
            "passes": {"index": self.pass_index, "start": self.pass_start, "first_frames": self.pass_frames},
            "settings": self.settings,
            "weights_digest": self._weights_digest(),
        }
        tree = jax.tree_util.tree_map(np.asarray, {"carry": self.final_state.carry, "chain": self.final_state.chain})
        meta["state_digest"] = params_digest(tree)  # restore refuses other bytes than these
        with ocp.StandardCheckpointer() as ckptr:
            ckptr.save(path / "state", tree)
        (path / "stream.json").write_text(json.dumps(meta, indent=2))

    def restore(self, path: str | os.PathLike) -> Reconstructor:
        """Resume from :meth:`save` output; the model's weights and every setting must be the saved ones."""
        import orbax.checkpoint as ocp

        path = Path(path).resolve()
        meta = read_stream_meta(path)  # a damaged folder: one UserError naming it, before anything changes
        saved = meta["settings"]
        differ = [
            f"{k}={saved.get(k)!r} (now {v!r})"
            for k, v in self.settings.items()
            if k != "added_resets" and saved.get(k) != v
        ]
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
        tree = _restore_tree(ocp, path, abstract, meta.get("state_digest"))
        self.final_state = StreamState(
            carry=jax.tree_util.tree_map(jnp.asarray, tree["carry"]),
            chain=jax.tree_util.tree_map(jnp.asarray, tree["chain"]),
        )
        self.frame_size, self.frames_seen = hw, int(meta["frames_seen"])
        passes = meta.get("passes", {})
        self.pass_index, self.pass_start = int(passes.get("index", 0)), int(passes.get("start", 0))
        self.pass_frames = passes.get("first_frames")
        self.added_resets = tuple(saved.get("added_resets", ()))
        return self
