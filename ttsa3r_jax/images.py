"""Image loading and preprocessing, bit-identical to the CUT3R / TTT3R / TTSA3R input pipeline.

Pipeline per frame (what the official loader does): EXIF orientation, RGB, Pillow resize (LANCZOS when the
image shrinks, BICUBIC otherwise), crop, then ``(u8 / 255 - 0.5) / 0.5`` in float32.

* ``size == 224``: the long side is resized to ``round(224 * max(W/H, H/W))`` so the short side becomes ~224,
  then the centred square of side ``2 * min(W//2, H//2)`` is cut out.
* any other positive ``size``: the long side is resized to ``size``, then the centred box whose sides are the
  largest multiples of 16 is cut out (for square images the height is 3/4 of the width unless ``square_ok``).

Output is channels-last: ``(H, W, 3)`` per frame, ``(T, H, W, 3)`` for a sequence, values in [-1, 1].
"""

from __future__ import annotations

import glob
import os
from collections.abc import Iterable, Sequence

import numpy as np
import PIL.Image
from PIL.ImageOps import exif_transpose

from .errors import UserError

__all__ = [
    "IMAGE_EXTENSIONS",
    "list_image_files",
    "resize_and_crop",
    "crop_geometry",
    "intrinsics_after_crop",
    "normalize_uint8",
    "preprocess_frame",
    "load_images",
]

#: File endings treated as images when a directory or glob pattern is given.
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")

FrameLike = str | os.PathLike | PIL.Image.Image | np.ndarray


def _check_size(size) -> int:
    """Accept any positive Python/numpy integer (bool excluded); 224 selects the square-crop branch."""
    if isinstance(size, (bool, np.bool_)) or not isinstance(size, (int, np.integer)):
        raise UserError(f"size must be a positive int (224 or e.g. 512), got {size!r}")
    if int(size) <= 0:
        raise UserError(f"size must be a positive int (224 or e.g. 512), got {size!r}")
    return int(size)


def _resize_long_side(img: PIL.Image.Image, long_side: int) -> PIL.Image.Image:
    """Scale so the longer side becomes ``long_side`` (rounded per side); LANCZOS shrinks, BICUBIC enlarges."""
    longest = max(img.size)
    method = PIL.Image.LANCZOS if longest > long_side else PIL.Image.BICUBIC
    target = tuple(int(round(side * long_side / longest)) for side in img.size)
    return img.resize(target, method)


def crop_geometry(width: int, height: int, size: int = 512, square_ok: bool = False):
    """The official resize-and-crop of a ``width x height`` image as numbers: ``((resized_w, resized_h),
    crop_box)``, the box ``(left, top, right, bottom)`` as Pillow receives it (floats where the official code
    passes floats; Pillow rounds them)."""
    size = _check_size(size)
    w0, h0 = width, height
    if w0 <= 0 or h0 <= 0:
        raise UserError(f"image has an empty size {w0}x{h0}")
    long_side = round(size * max(w0 / h0, h0 / w0)) if size == 224 else size
    longest = max(w0, h0)
    w, h = (int(round(side * long_side / longest)) for side in (w0, h0))
    cx, cy = w // 2, h // 2
    if size == 224:
        half = min(cx, cy)
        box = (cx - half, cy - half, cx + half, cy + half)
    else:
        half_w = ((2 * cx) // 16) * 8
        half_h = ((2 * cy) // 16) * 8
        if not square_ok and w == h:
            half_h = 3 * half_w / 4  # float on purpose: Pillow rounds the box, as in the official code
        box = (cx - half_w, cy - half_h, cx + half_w, cy + half_h)
    return (w, h), box


def resize_and_crop(img: PIL.Image.Image, size: int = 512, square_ok: bool = False) -> PIL.Image.Image:
    """Resize and crop an RGB PIL image exactly like the official loader (see module docstring)."""
    size = _check_size(size)
    w0, h0 = img.size
    (w, h), box = crop_geometry(w0, h0, size, square_ok)
    longest = max(img.size)
    method = PIL.Image.LANCZOS if longest > max(w, h) else PIL.Image.BICUBIC
    img = img.resize((w, h), method)
    out = img.crop(box)
    if out.size[0] == 0 or out.size[1] == 0:
        raise UserError(f"image {w0}x{h0} is too small for size={size}: crop would be {out.size[0]}x{out.size[1]}")
    return out


def intrinsics_after_crop(intrinsics, width: int, height: int, size: int = 512, square_ok: bool = False):
    """Camera intrinsics ``(..., 3, 3)`` of a ``width x height`` image mapped through the loader's resize and crop
    (:func:`crop_geometry`) to the model's frames: pixel centres scale as ``(x + 0.5) * s - 0.5`` per axis, then
    the crop's top-left corner (rounded as Pillow rounds it) is subtracted. Returns float64."""
    k = np.array(intrinsics, np.float64)
    if k.shape[-2:] != (3, 3):
        raise UserError(f"intrinsics must be 3x3 matrices, got shape {k.shape}")
    (w, h), box = crop_geometry(width, height, size, square_ok)
    left, top = int(round(box[0])), int(round(box[1]))
    sx, sy = w / width, h / height
    out = k.copy()
    out[..., 0, 0] = k[..., 0, 0] * sx
    out[..., 0, 1] = k[..., 0, 1] * sx
    out[..., 1, 1] = k[..., 1, 1] * sy
    out[..., 0, 2] = (k[..., 0, 2] + 0.5) * sx - 0.5 - left
    out[..., 1, 2] = (k[..., 1, 2] + 0.5) * sy - 0.5 - top
    return out


def normalize_uint8(arr: np.ndarray) -> np.ndarray:
    """uint8 (H, W, 3) -> float32 in [-1, 1] as ToTensor + Normalize(0.5, 0.5): (u8/255 - 0.5)/0.5 in float32."""
    x = arr.astype(np.float32) / np.float32(255.0)
    return (x - np.float32(0.5)) / np.float32(0.5)


def _to_rgb_pil(image: FrameLike, name: str) -> PIL.Image.Image:
    """Open a path / accept a PIL image / an RGB uint8 array, apply EXIF orientation, convert to RGB."""
    if isinstance(image, (str, os.PathLike)):
        path = os.fspath(image)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"image file not found: {path}")
        try:
            with PIL.Image.open(path) as opened:
                opened.load()
                pil = exif_transpose(opened).convert("RGB")
        except (PIL.UnidentifiedImageError, OSError, SyntaxError) as err:
            raise UserError(f"cannot read image {path}: {err}") from None
        return pil
    if isinstance(image, PIL.Image.Image):
        return exif_transpose(image).convert("RGB")
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise UserError(f"{name}: arrays must be RGB uint8 of shape (H, W, 3), got {image.dtype} {image.shape}")
        return PIL.Image.fromarray(np.ascontiguousarray(image))
    raise UserError(f"{name}: unsupported frame type {type(image).__name__} (use a path, PIL image or uint8 array)")


def preprocess_frame(image: FrameLike, size: int = 512, square_ok: bool = False) -> np.ndarray:
    """One frame -> (H, W, 3) float32 in [-1, 1], identical to the official loader.

    ``image`` is a file path, a PIL image, or a uint8 (H, W, 3) array in **RGB** order (convert OpenCV's BGR
    frames first, e.g. ``frame[..., ::-1]``). EXIF orientation is applied to files and PIL images.
    """
    size = _check_size(size)
    pil = _to_rgb_pil(image, "frame")
    return normalize_uint8(np.asarray(resize_and_crop(pil, size, square_ok)))


def list_image_files(source: str | os.PathLike) -> list[str]:
    """A directory (its image files) or a glob pattern (matching image files), sorted by path."""
    source = os.fspath(source)
    if os.path.isdir(source):
        candidates = [os.path.join(source, n) for n in os.listdir(source)]
        where = f"directory {source}"
    else:
        candidates = glob.glob(source)
        where = f"glob pattern {source!r}"
    files = sorted(p for p in candidates if os.path.isfile(p) and p.lower().endswith(IMAGE_EXTENSIONS))
    if not files:
        raise FileNotFoundError(f"no image files ({', '.join(IMAGE_EXTENSIONS)}) found for {where}")
    return files


def _expand_source(source) -> list:
    """Turn the accepted input forms into a flat list of frames (paths, PIL images, arrays)."""
    if isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        if os.path.isfile(path):
            return [path]
        if os.path.isdir(path) or glob.has_magic(path):
            return list_image_files(path)
        raise FileNotFoundError(f"image file, directory or glob pattern not found: {path}")
    if isinstance(source, np.ndarray):
        if source.ndim == 4:
            return list(source)
        return [source]
    if isinstance(source, PIL.Image.Image):
        return [source]
    if isinstance(source, Iterable):
        return list(source)
    raise UserError(f"unsupported input type {type(source).__name__} for load_images")


def _describe(frame, index: int) -> str:
    if isinstance(frame, (str, os.PathLike)):
        return f"frame {index} ({os.fspath(frame)})"
    return f"frame {index}"


def load_images(paths: FrameLike | Sequence[FrameLike], size: int = 512, square_ok: bool = False) -> np.ndarray:
    """Load and preprocess a sequence of frames -> (T, H, W, 3) float32 in [-1, 1].

    ``paths``: list of image paths / PIL images / RGB uint8 (H, W, 3) arrays, a (T, H, W, 3) uint8 array,
    or a single file, directory or glob pattern (directory and glob give their image files in sorted order).
    Bit-identical to the official ``load_images(..., size)`` of CUT3R (channels-last instead of (1, 3, H, W)).
    All frames must end up with the same shape, as the models process one fixed resolution.
    """
    size = _check_size(size)
    frames = _expand_source(paths)
    if not frames:
        raise UserError("load_images got an empty list of frames")
    out = []
    for i, frame in enumerate(frames):
        pil = _to_rgb_pil(frame, _describe(frame, i))
        arr = normalize_uint8(np.asarray(resize_and_crop(pil, size, square_ok)))
        if out and arr.shape != out[0].shape:
            raise UserError(
                f"{_describe(frame, i)} preprocesses to {arr.shape[1]}x{arr.shape[0]} (WxH) but "
                f"{_describe(frames[0], 0)} gave {out[0].shape[1]}x{out[0].shape[0]}: all frames need one size"
            )
        out.append(arr)
    return np.stack(out, axis=0)
