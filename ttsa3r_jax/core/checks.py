"""Checks of a sequence's arrays, shared by ``reconstruct``, ``reconstruct_sweep`` and the ``Reconstructor``: the
images, the views (:class:`Views`, the one host struct of images, ray maps and masks) and padding.

Every check runs on the host before anything is traced or compiled; each failure is one clear ``ValueError``
(or ``TypeError``) naming the argument.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from ..errors import UserError


def check_images(images, patch: int, batched: bool) -> np.ndarray:
    if isinstance(images, (list, tuple)):
        raise TypeError("images must be an array (T, H, W, 3); use ttsa3r_jax.load_images(paths) to read files")
    shape = tuple(np.shape(images))
    want = "(B, T, H, W, 3)" if batched else "(T, H, W, 3)"
    if len(shape) != (5 if batched else 4):
        raise UserError(f"images must have shape {want} in [-1, 1], got {shape}")
    if shape[-1] != 3:
        if shape[-3] == 3:
            raise UserError(
                f"images have shape {shape}, which looks like official (T, 3, H, W) tensors; "
                f"pass channels-last {want} arrays (e.g. images.transpose(0, 2, 3, 1))"
            )
        raise UserError(f"images must have 3 colour channels last, got shape {shape}")
    if shape[-4] == 0:
        raise UserError("images hold no frames (T = 0)")
    h, w = shape[-3], shape[-2]
    if h % patch or w % patch or h == 0 or w == 0:
        raise UserError(
            f"image size {h}x{w} (HxW) must be a positive multiple of the patch size {patch}; "
            "load_images crops to such sizes"
        )
    dtype = np.asarray(images).dtype if not isinstance(images, jax.Array) else images.dtype
    if not np.issubdtype(dtype, np.floating):
        raise UserError(f"images must be float in [-1, 1] (as load_images returns), got dtype {dtype}")
    arr = np.asarray(images, np.float32)
    check_image_values(arr)
    return arr


def check_image_values(arr: np.ndarray) -> None:
    """Refuse non-finite pixels and values outside [-1, 1] beyond rounding (host-side, no compile)."""
    if not np.isfinite(arr).all():
        raise UserError(
            f"images hold {int(np.size(arr) - np.isfinite(arr).sum())} non-finite values (NaN or inf); "
            "pass images in [-1, 1] as ttsa3r_jax.load_images returns them"
        )
    lo, hi = float(arr.min()), float(arr.max())
    if lo < -1.0 - IMAGE_RANGE_SLACK or hi > 1.0 + IMAGE_RANGE_SLACK:
        hint = " (these look like 0..255 pixel values)" if hi > 2.0 else ""
        raise UserError(
            f"images must lie in [-1, 1], got values in [{lo:.4g}, {hi:.4g}]{hint}; "
            "ttsa3r_jax.load_images (or images.preprocess_frame) normalises them"
        )


IMAGE_RANGE_SLACK = 1e-3  # rounding of resized or re-encoded images may step just past +-1


def pad_axis(x: np.ndarray, size: int, axis: int = 0) -> np.ndarray:
    pad = [(0, 0)] * x.ndim
    pad[axis] = (0, size - x.shape[axis])
    return np.pad(x, pad)


def _check_mask(mask, t: int, name: str) -> np.ndarray | None:
    if mask is None:
        return None
    arr = np.asarray(mask)
    if arr.shape != (t,) or not (arr.dtype == bool or np.issubdtype(arr.dtype, np.integer)):
        raise UserError(
            f"{name} must be a bool array of shape ({t},) (one flag per frame), got {arr.dtype} {arr.shape}"
        )
    if np.issubdtype(arr.dtype, np.integer) and not np.isin(arr, (0, 1)).all():
        raise UserError(f"{name} must hold booleans, got values {np.unique(arr).tolist()}")
    return arr.astype(bool)


@dataclasses.dataclass(frozen=True)
class Views:
    """A sequence's views on the host, checked once (:func:`check_views`): CUT3R's view model.

    ``images (T, H, W, 3)`` float32 in [-1, 1] (``(B, T, ...)`` for a batch of videos, with ``lengths (B,)``);
    ``ray_maps`` of the same frame size with 6 channels, or None; ``image_mask``, ``ray_mask`` and ``write_mask``
    ``(T,)`` bool, one flag per frame (all True, True where ray maps are given, all True by default).
    """

    images: np.ndarray
    ray_maps: np.ndarray | None
    image_mask: np.ndarray
    ray_mask: np.ndarray
    write_mask: np.ndarray
    lengths: np.ndarray | None = None

    @property
    def batched(self) -> bool:
        return self.lengths is not None

    @property
    def num_frames(self) -> int:
        return self.images.shape[-4]

    @property
    def frame_size(self) -> tuple[int, int]:
        return tuple(self.images.shape[-3:-1])

    @property
    def num_videos(self) -> int:
        return self.images.shape[0] if self.batched else 1

    def with_batch_axis(self) -> Views:
        """The same views with a leading video axis (a single video as a batch of one, its length its frames)."""
        if self.batched:
            return self
        return dataclasses.replace(
            self,
            images=self.images[None],
            ray_maps=None if self.ray_maps is None else self.ray_maps[None],
            lengths=np.array([self.num_frames]),
        )


def check_views(
    images, patch: int, *, lengths=None, ray_maps=None, image_mask=None, ray_mask=None, write_mask=None
) -> Views:
    """Check a sequence's views (CUT3R's view model) and return them as :class:`Views`: images ``(T, H, W, 3)``
    (``(B, T, ...)`` when ``lengths`` lists one length per video), ``ray_maps`` of the same frame size with 6
    channels, per-frame masks ``(T,)``. Images may be NaN only where ``image_mask`` is False (they are ignored
    there and replaced by zeros); every view needs an image or a ray map."""
    batched = lengths is not None
    shape = tuple(np.shape(images))
    t = shape[-4] if len(shape) == (5 if batched else 4) else None
    img_mask = _check_mask(image_mask, t, "image_mask") if t is not None else None
    if img_mask is not None and not img_mask.all():
        arr = np.array(images, np.float32)
        arr[..., ~img_mask, :, :, :] = 0.0
        images = arr
    imgs = check_images(images, patch, batched)
    t = imgs.shape[-4]
    rays = None
    if ray_maps is not None:
        rays = np.asarray(ray_maps, np.float32)
        want = imgs.shape[:-1] + (6,)
        if rays.shape != want:
            raise UserError(
                f"ray_maps must have shape {want} (one (H, W, 6) ray map per frame, as "
                f"ttsa3r_jax.ray_map builds), got {rays.shape}"
            )
    r_mask = _check_mask(ray_mask, t, "ray_mask")
    if r_mask is None:
        r_mask = np.full(t, rays is not None)
    if r_mask.any() and rays is None:
        raise UserError("ray_mask selects views with a ray map, but no ray_maps were given")
    if rays is not None:
        sel = rays[..., r_mask, :, :, :]
        if not np.isfinite(sel).all():
            raise UserError(
                f"ray_maps hold {int(sel.size - np.isfinite(sel).sum())} non-finite values in views that use them"
            )
        rays = np.where(r_mask.reshape((t, 1, 1, 1)), rays, 0.0).astype(np.float32)
    i_mask = np.ones(t, bool) if img_mask is None else img_mask
    empty = np.flatnonzero(~i_mask & ~r_mask)
    if len(empty):
        raise UserError(f"view(s) {empty.tolist()} have neither an image (image_mask) nor a ray map (ray_mask)")
    w_mask = _check_mask(write_mask, t, "write_mask")
    if batched:
        lengths = np.asarray(lengths)
        if lengths.ndim != 1 or lengths.shape[0] != imgs.shape[0]:
            raise UserError(f"lengths must list one length per video ({imgs.shape[0]}), got {lengths.tolist()}")
        if not np.issubdtype(lengths.dtype, np.integer) or (lengths < 1).any() or (lengths > t).any():
            raise UserError(
                f"every length must be an integer in [1, {t}] (frames in the batch), got {lengths.tolist()}"
            )
    return Views(
        images=imgs,
        ray_maps=rays,
        image_mask=i_mask,
        ray_mask=r_mask,
        write_mask=np.ones(t, bool) if w_mask is None else w_mask,
        lengths=lengths,
    )
