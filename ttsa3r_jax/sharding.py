"""Data parallelism over a device mesh: the batch axis of :func:`ttsa3r_jax.reconstruct` on several devices.

``reconstruct(model, videos, lengths=..., mesh=make_mesh())`` (and ``reconstruct_sweep``) place their inputs with
``jax.sharding.NamedSharding``: the videos' batch axis split over every axis of the mesh, the parameters, the gate
settings and the view schedule replicated. One jitted ``jax.shard_map`` runs the single-device program on every
device's slice of the batch (the videos are independent, so no device talks to another). The batch is padded to a
multiple of the device count with blank one-frame videos, which are dropped from the result.

Every device of the mesh must belong to this process (``jax.local_devices()``). Across processes or hosts, give
each process its own share of the videos (``ttsa3r batch`` does) and a mesh of its local devices.
"""

from __future__ import annotations

import functools
from typing import Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .errors import UserError

__all__ = ["BATCH_AXIS", "make_mesh", "check_mesh", "mesh_size", "pad_batch", "place_arguments", "replicate",
           "call", "unpad_batch"]

BATCH_AXIS = "batch"


def make_mesh(devices: Optional[Sequence[jax.Device]] = None, axis_name: str = BATCH_AXIS) -> Mesh:
    """A one-axis mesh over ``devices`` (default: every device of this process, ``jax.local_devices()``)."""
    devices = list(jax.local_devices() if devices is None else devices)
    if not devices:
        raise UserError("a mesh needs at least one device")
    mesh = Mesh(np.array(devices, dtype=object), (axis_name,))
    check_mesh(mesh)
    return mesh


def check_mesh(mesh) -> Mesh:
    """Refuse anything but a ``jax.sharding.Mesh`` whose devices all belong to this process."""
    if not isinstance(mesh, Mesh):
        raise TypeError(f"mesh must be a jax.sharding.Mesh (e.g. ttsa3r_jax.sharding.make_mesh()), "
                        f"got {type(mesh).__name__}")
    here = jax.process_index()
    foreign = [d for d in mesh.devices.flat if d.process_index != here]
    if foreign:
        raise UserError(f"mesh holds {len(foreign)} device(s) of other processes (e.g. {foreign[0]}); use a mesh of "
                         "this process's devices (make_mesh()) and give each process its own share of the videos")
    return mesh


def mesh_size(mesh: Mesh) -> int:
    """Number of devices the batch axis is split over."""
    return int(mesh.devices.size)


def _batch_spec(mesh: Mesh) -> NamedSharding:
    names = tuple(mesh.axis_names)
    return NamedSharding(mesh, PartitionSpec(names if len(names) > 1 else names[0]))


def _replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def pad_batch(mesh: Mesh, images: np.ndarray, lengths) -> tuple[np.ndarray, np.ndarray, int]:
    """Pad ``images (B, T, H, W, 3)`` and ``lengths (B,)`` with blank one-frame videos to a multiple of the mesh
    size. Returns ``(images, lengths, B)``. ``lengths=None`` (one unbatched video) is refused: a mesh splits the
    batch axis, so one video would occupy one device and leave the others with copies of padding."""
    check_mesh(mesh)
    if lengths is None:
        raise UserError("mesh= splits the batch axis: pass videos (B, T, H, W, 3) with lengths=[...] "
                         "(one video runs on one device; call without mesh)")
    n = images.shape[0]
    total = -(-n // mesh_size(mesh)) * mesh_size(mesh)
    if total == n:
        return images, np.asarray(lengths), n
    pad_imgs = np.zeros((total - n,) + images.shape[1:], images.dtype)
    pad_lens = np.ones(total - n, np.asarray(lengths).dtype)
    return np.concatenate([images, pad_imgs]), np.concatenate([np.asarray(lengths), pad_lens]), n


_REPLICATED_CACHE: dict = {}


def replicate(params, mesh: Mesh):
    """``params`` copied onto every device of ``mesh`` (``NamedSharding(mesh, P())``). The last result is kept,
    so repeated calls with the same params object and mesh copy nothing."""
    key = (id(params), mesh)
    hit = _REPLICATED_CACHE.get(key)
    if hit is not None and hit[0] is params:
        return hit[1]
    placed = jax.device_put(params, _replicated(mesh))
    _REPLICATED_CACHE.clear()
    _REPLICATED_CACHE[key] = (params, placed)  # holds params, so its id stays unique while cached
    return placed


def place_arguments(mesh: Mesh, params, gate, images, frames, resets, valid, kept, keep_t) -> tuple:
    """The arguments of ``api._compiled``'s batched program, placed for ``mesh``: ``images (B, T, ...)``,
    ``valid (B, V)`` and ``keep_t (B, T)`` split along B; params, gate and the view schedule replicated."""
    batch, rep = _batch_spec(mesh), _replicated(mesh)
    return (replicate(params, mesh), jax.device_put(gate, rep), jax.device_put(images, batch),
            jax.device_put(frames, rep), jax.device_put(resets, rep), jax.device_put(valid, batch),
            jax.device_put(kept, rep), jax.device_put(keep_t, batch))


@functools.lru_cache(maxsize=16)
def _per_device(fn, mesh: Mesh, sweep: bool):
    """``fn`` (an ``api._compiled`` program) as one jitted ``shard_map``: every device runs ``fn`` on its slice of
    the batch, exactly the program one device runs for a batch of that size; no communication between devices."""
    names = tuple(mesh.axis_names)
    axis = names if len(names) > 1 else names[0]
    batch, rep = PartitionSpec(axis), PartitionSpec()
    out = PartitionSpec(None, axis) if sweep else batch
    return jax.jit(jax.shard_map(fn, mesh=mesh, in_specs=(rep, rep, batch, rep, rep, batch, rep, batch),
                                 out_specs=out, check_vma=False))


def call(mesh: Mesh, fn, sweep: bool, *args):
    """Run ``api._compiled``'s batched program ``fn(params, gate, images, frames, resets, valid, kept, keep_t)``
    over ``mesh``: the arguments placed by :func:`place_arguments`, each device computing its slice of the batch
    (outputs' batch axis: 0, or 1 for a sweep). Returns device arrays split over the mesh."""
    return _per_device(fn, mesh, bool(sweep))(*place_arguments(mesh, *args))


def unpad_batch(pred: dict, n: int, sweep: bool) -> dict:
    """Drop the padding videos: keep the first ``n`` entries of the batch axis (axis 1 for a sweep, else 0)."""
    index = (slice(None),) * int(sweep) + (slice(0, n),)
    return {k: v[index] for k, v in pred.items()}
