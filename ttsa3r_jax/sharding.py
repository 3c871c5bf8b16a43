"""Data parallelism over a device mesh: the batch axis of :func:`ttsa3r_jax.reconstruct` on several devices.

``reconstruct(model, videos, lengths=..., mesh=make_mesh())`` (and ``reconstruct_sweep``) split the videos' batch
axis over the mesh's devices; the parameters, the gate settings and the view schedule are replicated. The batch is
padded to a multiple of the device count with blank one-frame videos, which are dropped from the result. The videos
are independent, so no device talks to another. Two ways to run it (``mesh_program``):

- ``"per_device"`` (default): every device runs the one-device program on its slice of the batch, dispatched
  concurrently from threads of this process. Each video's result equals a one-device run bit for bit. The program
  is compiled once per device (concurrently; on GPUs XLA's persistent cache, which ignores the device number there,
  turns the later ones into cache loads).
- ``"spmd"``: one jitted ``jax.shard_map`` over the mesh (inputs placed with ``NamedSharding``), compiled once for
  all devices. XLA compiles that partitioned program differently: on CPU its float32 results differ from one
  device's by ~2e-6 of an output's magnitude (measured on the tiny model).

Every device of the mesh must belong to this process (``jax.local_devices()``). Across processes or hosts, give
each process its own share of the videos (``ttsa3r batch`` does) and a mesh of its local devices.
"""

from __future__ import annotations

import functools
from concurrent.futures import ThreadPoolExecutor
from typing import Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .errors import UserError

__all__ = ["BATCH_AXIS", "MESH_PROGRAMS", "make_mesh", "check_mesh", "check_mesh_program", "mesh_size", "pad_batch",
           "place_arguments", "split_arguments", "replicate", "call", "unpad_batch"]

BATCH_AXIS = "batch"
MESH_PROGRAMS = ("per_device", "spmd")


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


def check_mesh_program(program) -> str:
    """``mesh_program`` is one of :data:`MESH_PROGRAMS`."""
    if program not in MESH_PROGRAMS:
        raise UserError(f"mesh_program must be one of {', '.join(MESH_PROGRAMS)}, got {program!r}")
    return program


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
    """The arguments of ``api._compiled``'s batched program placed for the ``"spmd"`` program: ``images (B, T, ...)``,
    ``valid (B, V)`` and ``keep_t (B, T)`` split along B with ``NamedSharding``; params, gate and the view schedule
    replicated."""
    batch, rep = _batch_spec(mesh), _replicated(mesh)
    return (replicate(params, mesh), jax.device_put(gate, rep), jax.device_put(images, batch),
            jax.device_put(frames, rep), jax.device_put(resets, rep), jax.device_put(valid, batch),
            jax.device_put(kept, rep), jax.device_put(keep_t, batch))


def split_arguments(mesh: Mesh, params, gate, images, frames, resets, valid, kept, keep_t) -> list[tuple]:
    """The arguments of ``api._compiled``'s batched program for the ``"per_device"`` program: one tuple per device
    of ``mesh`` (in ``mesh.devices.flat`` order), committed to that device, holding its contiguous slice of the
    batch (``images``, ``valid``, ``keep_t``) and its copy of everything else (the parameters' copies are
    :func:`replicate`'s shards, so they are made once)."""
    devices = list(mesh.devices.flat)
    per = images.shape[0] // len(devices)
    if per * len(devices) != images.shape[0]:
        raise ValueError(f"batch of {images.shape[0]} is not a multiple of the mesh's {len(devices)} devices "
                         "(pad_batch pads it)")
    replicas = _replica_of_device(replicate(params, mesh))
    out = []
    for i, device in enumerate(devices):
        part = slice(i * per, (i + 1) * per)
        rest = jax.device_put((gate, images[part], frames, resets, valid[part], kept, keep_t[part]), device)
        out.append((replicas[device],) + tuple(rest))
    return out


def _replica_of_device(placed) -> dict:
    """A replicated pytree's per-device copies: ``{device: pytree of single-device arrays}`` (no copies made)."""
    leaves, treedef = jax.tree_util.tree_flatten(placed)
    by_device: dict = {}
    for leaf in leaves:
        for shard in leaf.addressable_shards:
            by_device.setdefault(shard.device, []).append(shard.data)
    return {d: jax.tree_util.tree_unflatten(treedef, v) for d, v in by_device.items()}


@functools.lru_cache(maxsize=16)
def _spmd(fn, mesh: Mesh, sweep: bool):
    """``fn`` (an ``api._compiled`` program) as one jitted ``shard_map``: every device runs ``fn`` on its slice of
    the batch; no communication between devices."""
    names = tuple(mesh.axis_names)
    axis = names if len(names) > 1 else names[0]
    batch, rep = PartitionSpec(axis), PartitionSpec()
    out = PartitionSpec(None, axis) if sweep else batch
    return jax.jit(jax.shard_map(fn, mesh=mesh, in_specs=(rep, rep, batch, rep, rep, batch, rep, batch),
                                 out_specs=out, check_vma=False))


def call(mesh: Mesh, fn, sweep: bool, *args, program: str = "per_device"):
    """Run ``api._compiled``'s batched program ``fn(params, gate, images, frames, resets, valid, kept, keep_t)``
    over ``mesh`` as ``program`` says (see the module's text), the batch already padded to a multiple of the device
    count. Returns the outputs with the whole batch (batch axis 0, or 1 for a sweep): host arrays for
    ``"per_device"``, device arrays split over the mesh for ``"spmd"``."""
    check_mesh_program(program)
    if program == "spmd":
        return _spmd(fn, mesh, bool(sweep))(*place_arguments(mesh, *args))
    parts = split_arguments(mesh, *args)
    if len(parts) == 1:
        return fn(*parts[0])
    # one thread per device: the first call compiles every device's program at once, later ones only dispatch
    with ThreadPoolExecutor(max_workers=len(parts), thread_name_prefix="ttsa3r-device") as pool:
        outs = list(pool.map(lambda a: fn(*a), parts))
    outs = jax.device_get(outs)
    axis = int(bool(sweep))
    return {k: np.concatenate([o[k] for o in outs], axis=axis) for k in outs[0]}


def unpad_batch(pred: dict, n: int, sweep: bool) -> dict:
    """Drop the padding videos: keep the first ``n`` entries of the batch axis (axis 1 for a sweep, else 0)."""
    index = (slice(None),) * int(sweep) + (slice(0, n),)
    return {k: v[index] for k, v in pred.items()}
