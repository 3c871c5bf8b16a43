"""The binary COLMAP model of a splatting-ready folder (``sparse/0/{cameras,images,points3D}.bin``), written with
pycolmap (the optional ``colmap`` extra, imported when first used).

The folder ``DIR/`` with ``images/`` and ``sparse/0/`` is the scene layout the Gaussian-splatting trainers
(``train.py -s DIR``) and nerfstudio's COLMAP data parser open. Cameras are PINHOLE (fx fy cx cy) taken as given,
like :func:`~.cameras.write_colmap_text`; images hold world-to-camera poses, no 2D points; points3D carry colours,
error 0 and empty tracks.
"""

from __future__ import annotations

import os

import numpy as np

from ...errors import UserError
from .common import check_array, check_image_size, check_intrinsics, check_len, check_names, check_poses

__all__ = ["write_colmap_binary", "import_pycolmap", "SPARSE_DIR"]

#: where the binary model lives inside a scene folder
SPARSE_DIR = os.path.join("sparse", "0")


def import_pycolmap():
    """pycolmap, or a UserError saying how to install it."""
    try:
        import pycolmap
    except ImportError:
        raise UserError(
            "the COLMAP binary model needs pycolmap: pip install 'ttsa3r-jax[colmap]' (or pip install pycolmap)"
        ) from None
    return pycolmap


def write_colmap_binary(
    dir, cam_to_world, intrinsics, image_size, image_names, points=None, colors=None, shared_camera=None
) -> None:
    """Write ``cameras.bin``, ``images.bin``, ``points3D.bin`` (and pycolmap's ``rigs.bin``, ``frames.bin``) into
    ``dir``. ``cam_to_world (T,4,4)`` OpenCV camera-to-world; ``intrinsics (T,3,3)`` or ``(3,3)`` of images of
    ``image_size (H, W)``; ``image_names`` relative to the folder's ``images/``; ``points (P,3)``, ``colors (P,3)``
    uint8. ``shared_camera``: None shares one camera when every frame's intrinsics are equal."""
    pycolmap = import_pycolmap()
    c2w = check_poses(cam_to_world)
    n = c2w.shape[0]
    k = check_intrinsics(intrinsics, n)
    h, w = check_image_size(image_size)
    names = check_names(image_names, n, "image_names")
    if len(set(names)) != n:
        raise ValueError("image_names must be unique")
    if points is None:
        pts, col = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    else:
        pts = check_array(points, "points", 2, (3,), "(P,3)").astype(np.float64)
        col = np.asarray(colors, np.uint8)
        check_len(col, len(pts), "colors", "(P,3)")
    params = np.stack([k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2]], axis=1)
    if shared_camera is None:
        shared_camera = bool(n) and bool(np.allclose(params, params[:1], rtol=1e-7, atol=0.0))
    rec = pycolmap.Reconstruction()
    cams = params.mean(axis=0, keepdims=True) if shared_camera and n else params
    for j, p in enumerate(cams):
        rec.add_camera_with_trivial_rig(
            pycolmap.Camera(model="PINHOLE", width=w, height=h, params=[float(v) for v in p], camera_id=j + 1)
        )
    w2c = np.linalg.inv(c2w)
    for i in range(n):
        image = pycolmap.Image(name=names[i], camera_id=1 if shared_camera else i + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(w2c[i, :3, :4]))
    for p, c in zip(pts, col):
        rec.add_point3D(p, pycolmap.Track(), c)
    if os.path.exists(dir) and not os.path.isdir(dir):
        raise ValueError(f"dir must be a directory, {dir!r} is a file")
    os.makedirs(dir, exist_ok=True)
    rec.write_binary(os.fspath(dir))
