"""Data parallelism over a device mesh: the batch axis of :func:`ttsa3r_jax.reconstruct` on several devices.

``reconstruct(model, videos, lengths=..., mesh=make_mesh())`` (and ``reconstruct_sweep``) split the videos' batch
axis over the mesh's devices: JAX's own way, one jitted program (the same chunk program as one device) whose
inputs are placed with ``NamedSharding`` on the batch axis; the parameters and the gate settings are replicated.
The batch is padded to a multiple of the device count with blank one-frame videos, which are dropped from the
result. The videos are independent, so no device talks to another. XLA compiles the partitioned program with its
own float32 roundings: results differ from one device's by ~2e-6 of an output's magnitude on CPU (tiny model).

Every device of the mesh must belong to this process (``jax.local_devices()``). Across processes or hosts, give
each process its own share of the videos (``ttsa3r batch`` does) and a mesh of its local devices.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .errors import UserError

__all__ = [
    "BATCH_AXIS",
    "make_mesh",
    "check_mesh",
    "mesh_size",
    "pad_batch",
    "replicate",
    "replicated",
    "place_batch",
    "place_views",
]

BATCH_AXIS = "batch"


def make_mesh(devices: Sequence[jax.Device] | None = None, axis_name: str = BATCH_AXIS) -> Mesh:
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
        raise TypeError(
            f"mesh must be a jax.sharding.Mesh (e.g. ttsa3r_jax.sharding.make_mesh()), got {type(mesh).__name__}"
        )
    here = jax.process_index()
    foreign = [d for d in mesh.devices.flat if d.process_index != here]
    if foreign:
        raise UserError(
            f"mesh holds {len(foreign)} device(s) of other processes (e.g. {foreign[0]}); use a mesh of "
            "this process's devices (make_mesh()) and give each process its own share of the videos"
        )
    return mesh


def mesh_size(mesh: Mesh) -> int:
    """Number of devices the batch axis is split over."""
    return int(mesh.devices.size)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def pad_batch(mesh: Mesh, images: np.ndarray, lengths, ray_maps=None):
    """Pad ``images (B, T, H, W, 3)``, ``lengths (B,)`` (and ``ray_maps (B, T, H, W, 6)``) with blank one-frame
    videos to a multiple of the mesh size. Returns ``(images, lengths, ray_maps)``. ``lengths=None`` (one unbatched
    video) is refused: a mesh splits the batch axis."""
    check_mesh(mesh)
    if lengths is None:
        raise UserError(
            "mesh= splits the batch axis: pass videos (B, T, H, W, 3) with lengths=[...] "
            "(one video runs on one device; call without mesh)"
        )
    n = images.shape[0]
    total = -(-n // mesh_size(mesh)) * mesh_size(mesh)
    if total == n:
        return images, np.asarray(lengths), ray_maps
    pad = lambda x: np.concatenate([x, np.zeros((total - n,) + x.shape[1:], x.dtype)])
    pad_lens = np.ones(total - n, np.asarray(lengths).dtype)
    return pad(images), np.concatenate([np.asarray(lengths), pad_lens]), None if ray_maps is None else pad(ray_maps)


_REPLICATED_CACHE: dict = {}


def replicate(params, mesh: Mesh):
    """``params`` copied onto every device of ``mesh`` (``NamedSharding(mesh, P())``). The last result is kept,
    so repeated calls with the same params object and mesh copy nothing."""
    key = (id(params), mesh)
    hit = _REPLICATED_CACHE.get(key)
    if hit is not None and hit[0] is params:
        return hit[1]
    placed = jax.device_put(params, replicated(mesh))
    _REPLICATED_CACHE.clear()
    _REPLICATED_CACHE[key] = (params, placed)  # holds params, so its id stays unique while cached
    return placed


def place_batch(mesh: Mesh, tree, axis: int = 0):
    """Every leaf of ``tree`` split over ``mesh`` along ``axis`` (the batch axis) with ``NamedSharding``."""
    names = tuple(mesh.axis_names)
    spec = PartitionSpec(*((None,) * axis + (names if len(names) > 1 else names[0],)))
    return jax.device_put(tree, NamedSharding(mesh, spec))


def place_views(mesh: Mesh, views):
    """A chunk's :class:`~ttsa3r_jax.core.recurrent.ViewInputs` placed for the mesh: images, ray maps and the validity
    split along their batch axis (axis 1, after the view axis); the per-view flags replicated."""
    rep = replicated(mesh)
    return views.replace(
        image=place_batch(mesh, views.image, 1),
        ray_map=None if views.ray_map is None else place_batch(mesh, views.ray_map, 1),
        valid=place_batch(mesh, views.valid, 1),
        has_image=jax.device_put(views.has_image, rep),
        has_ray=jax.device_put(views.has_ray, rep),
        write=jax.device_put(views.write, rep),
        reset_after=jax.device_put(views.reset_after, rep),
    )
