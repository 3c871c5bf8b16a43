"""Checks of the user's arguments, shared by ``reconstruct``, ``reconstruct_sweep`` and the ``Reconstructor``.

Every check runs on the host before anything is traced or compiled; each failure is one clear ``ValueError``
(or ``TypeError``) naming the argument.
"""

from __future__ import annotations

import jax
import numpy as np

from ..errors import UserError
from .predictions import OUTPUTS, STATE_OUTPUTS

POSE_CHAININGS = ("anchored", "ttt3r_demo")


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


def check_reset_every(reset_every) -> int | None:
    if reset_every is None:
        return None
    if isinstance(reset_every, bool) or not isinstance(reset_every, (int, np.integer)) or reset_every < 1:
        raise UserError(f"reset_every must be an integer >= 1 or None, got {reset_every!r}")
    return int(reset_every)


def reset_pose_param(reset_pose: str | None) -> bool | None:
    """``StepOptions.pose_param_after_reset`` for the user's ``reset_pose`` (None: each rule's official path)."""
    if reset_pose is None:
        return None
    if reset_pose not in ("token", "inquire"):
        raise UserError(f"reset_pose must be 'token', 'inquire' or None, got {reset_pose!r}")
    return reset_pose == "token"


def check_outputs(outputs, return_states: bool) -> tuple[str, ...] | None:
    """Requested outputs as a sorted tuple (None: all of them)."""
    if outputs is None:
        return None
    if isinstance(outputs, str):
        outputs = [o for o in outputs.split(",") if o]
    outputs = tuple(sorted(set(outputs)))
    allowed = tuple(OUTPUTS) + (STATE_OUTPUTS if return_states else ())
    bad = [o for o in outputs if o not in allowed]
    if bad or not outputs:
        raise UserError(f"unknown output(s) {', '.join(bad) or '(none requested)'}; choose from {', '.join(allowed)}")
    return outputs


def check_pose_chaining(pose_chaining: str) -> str:
    if pose_chaining not in POSE_CHAININGS:
        raise UserError(f"pose_chaining must be one of {', '.join(POSE_CHAININGS)}, got {pose_chaining!r}")
    return pose_chaining


def pad_axis(x: np.ndarray, size: int, axis: int = 0) -> np.ndarray:
    pad = [(0, 0)] * x.ndim
    pad[axis] = (0, size - x.shape[axis])
    return np.pad(x, pad)


STACKINGS = ("map", "vmap")


def default_stacking() -> str:
    """How a sweep's settings and a batch's videos share one program: ``"map"`` (a loop, one setting / video at a
    time: every slice runs exactly the computation of its own single run, so it equals that run bit for bit) on
    CPU, where batching gains little (measured at the released size: B = 4 videos ran at 1.07x the frames/s of one);
    ``"vmap"`` (batched arithmetic, equal to single runs up to float32 summation order) on accelerators, where
    batching is the point."""
    return "map" if jax.default_backend() == "cpu" else "vmap"


def check_stacking(stacking: str | None) -> str:
    if stacking is None:
        return default_stacking()
    if stacking not in STACKINGS:
        raise UserError(
            f"stacking must be one of {', '.join(STACKINGS)} (or None for the backend's default), got {stacking!r}"
        )
    return stacking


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


def check_views(
    images, patch: int, batched: bool, ray_maps=None, image_mask=None, ray_mask=None, write_mask=None
) -> dict:
    """Check a sequence's views (CUT3R's view model): images ``(T, H, W, 3)`` (``(B, T, ...)`` when batched),
    ``ray_maps`` of the same frame size with 6 channels, per-frame masks ``(T,)``. Images may be NaN only where
    ``image_mask`` is False (they are ignored there and replaced by zeros); every view needs an image or a ray
    map. Returns the host arrays as a dict (``images``, ``ray_maps``, ``image_mask``, ``ray_mask``,
    ``write_mask``; None where not given)."""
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
    return {
        "images": imgs,
        "ray_maps": rays,
        "image_mask": img_mask,
        "ray_mask": r_mask if rays is not None else None,
        "write_mask": w_mask,
    }
