"""Single-image depth benchmark (CUT3R ``eval/monodepth``): NYU-v2, Sintel, Bonn, KITTI.

Every image is run alone (a clip of one frame; with ``batch_sequences > 1`` several such clips share one
batched call through ``lengths``). The official launch loads images with ``load_images_for_eval(size=512,
crop=False)``: the long side is resized to 512 and the image is then *resized* (LANCZOS) to the largest
multiples of 16 instead of centre-cropped (``preprocess_no_crop``). The depth (z of ``pts3d_in_self_view``)
is scored per frame by :func:`~ttsa3r_jax.eval.depth_metrics.monodepth_metrics` and averaged over all frames
with the valid-pixel counts as weights (:func:`~ttsa3r_jax.eval.depth_metrics.average_frames`); the driver is
:mod:`ttsa3r_jax.eval.tasks.monodepth`.

Layouts (the official ``data/`` folders; ``--root`` points at the dataset's own folder):

* nyu: ``<root>/val/nyu_images/*.png`` and ``<root>/val/nyu_depths/*.npy`` (paired in sorted order);
* sintel: ``<root>/training/final/<seq>/*.png`` and ``<root>/training/depth/<seq>/*.dpt``, every sequence
  folder (the official launch sets ``full_seq`` for Sintel, and ``eval_metrics.py`` then takes every ``.dpt``);
* bonn: ``<root>/rgbd_bonn_dataset/rgbd_bonn_<seq>/{rgb_110,depth_110}/*.png`` of the 5 official sequences;
* kitti: ``<root>/depth_selection/val_selection_cropped/{image_gathered,groundtruth_depth_gathered}/<drive>/*.png``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import UserError
from ..images import crop_geometry, normalize_uint8
from . import datasets as DS
from . import protocols as P
from .depth_metrics import MONODEPTH_CAPS

NYU_LAYOUT = "<root>/val/{nyu_images/*.png,nyu_depths/*.npy}"
SINTEL_LAYOUT = "<root>/training/{final/<seq>/*.png,depth/<seq>/*.dpt}"
BONN_LAYOUT = "<root>/rgbd_bonn_dataset/rgbd_bonn_<seq>/{rgb_110,depth_110}/*.png"
KITTI_LAYOUT = "<root>/depth_selection/val_selection_cropped/{image_gathered,groundtruth_depth_gathered}/<drive>/*.png"
OFFICIAL_SIZE = 512  # eval/monodepth/launch.py: load_img_size = 512


def _pair(name: str, images: list[str], depths: list[str]) -> DS.EvalSequence:
    if len(images) != len(depths):
        raise UserError(f"{name}: {len(images)} images but {len(depths)} GT depth maps")
    return DS.EvalSequence(name, images, depths)


def load_monodepth(dataset: str, root, sequences=None) -> list[DS.EvalSequence]:
    """The benchmark's folders as EvalSequences of (image, GT depth) pairs, sorted by file name."""
    root = Path(root)
    if dataset == "nyu":
        img = DS.need_dir(root / "val" / "nyu_images", NYU_LAYOUT)
        dep = DS.need_dir(root / "val" / "nyu_depths", NYU_LAYOUT)
        return [_pair("nyu", DS.list_files(img, (".png",)), DS.list_files(dep, (".npy",)))]
    if dataset == "sintel":
        final = DS.need_dir(root / "training" / "final", SINTEL_LAYOUT)
        names = list(sequences) if sequences else DS.subdirs(final)
        return [
            _pair(
                s,
                DS.list_files(DS.need_dir(final / s, SINTEL_LAYOUT), (".png",)),
                DS.list_files(DS.need_dir(root / "training" / "depth" / s, SINTEL_LAYOUT), (".dpt",)),
            )
            for s in names
        ]
    if dataset == "bonn":
        out = []
        for s in list(sequences) if sequences else P.BONN_SEQUENCES:
            base = DS.need_dir(root / "rgbd_bonn_dataset" / f"rgbd_bonn_{s}", BONN_LAYOUT)
            out.append(
                _pair(
                    s,
                    DS.list_files(DS.need_dir(base / "rgb_110", BONN_LAYOUT), (".png",)),
                    DS.list_files(DS.need_dir(base / "depth_110", BONN_LAYOUT), (".png",)),
                )
            )
        return out
    if dataset == "kitti":
        base = DS.need_dir(root / "depth_selection" / "val_selection_cropped", KITTI_LAYOUT)
        img_root = DS.need_dir(base / "image_gathered", KITTI_LAYOUT)
        gt_root = DS.need_dir(base / "groundtruth_depth_gathered", KITTI_LAYOUT)
        names = list(sequences) if sequences else DS.subdirs(img_root)
        return [
            _pair(
                d,
                DS.list_files(DS.need_dir(img_root / d, KITTI_LAYOUT), (".png",)),
                DS.list_files(DS.need_dir(gt_root / d, KITTI_LAYOUT), (".png",)),
            )
            for d in names
        ]
    raise UserError(f"no monodepth benchmark {dataset!r}; expected one of {', '.join(MONODEPTH_CAPS)}")


def read_gt(dataset: str, path) -> np.ndarray:
    """GT depth with the official reader: NYU ``np.load`` (dtype as stored), the others as video depth."""
    if dataset == "nyu":
        return np.load(path)
    return DS.DEPTH_READERS[dataset](path)


def preprocess_no_crop(image, size: int = OFFICIAL_SIZE, square_ok: bool = False) -> np.ndarray:
    """One image file as ``load_images_for_eval(..., crop=False)`` prepares it: the official resize of the long
    side, then a LANCZOS resize (not a crop) to the crop box's size. (H, W, 3) float32 in [-1, 1]."""
    import PIL.Image
    from PIL.ImageOps import exif_transpose

    with PIL.Image.open(image) as opened:
        opened.load()
        img = exif_transpose(opened).convert("RGB")
    w0, h0 = img.size
    (w, h), box = crop_geometry(w0, h0, size, square_ok)
    img = img.resize((w, h), PIL.Image.LANCZOS if max(w0, h0) > max(w, h) else PIL.Image.BICUBIC)
    target = (int(round(box[2] - box[0])), int(round(box[3] - box[1])))
    if min(target) < 1:
        raise UserError(f"image {w0}x{h0} is too small for size={size}")
    if target != img.size:  # Pillow returns a copy for an unchanged size, so the branches agree
        img = img.resize(target, PIL.Image.LANCZOS)
    return normalize_uint8(np.asarray(img))


def load_frames_no_crop(paths, size: int) -> np.ndarray:
    frames = [preprocess_no_crop(p, size) for p in paths]
    shapes = {f.shape for f in frames}
    if len(shapes) > 1:
        raise UserError(f"frames preprocess to different sizes {sorted(shapes)}")
    return np.stack(frames)
