"""Writers for reconstruction results, one module per kind of output:

  * `pointcloud`: fuse_point_cloud, write_ply (binary PLY);
  * `glb`: write_glb (binary glTF scene: points and camera frusta), frustum_corners_world;
  * `colmap_model`: write_colmap_binary (the binary COLMAP model sparse/0/ of a splatting-ready folder, pycolmap);
  * `cameras`: write_tum (TUM trajectory), write_colmap_text (COLMAP text model), write_transforms_json
    (nerfstudio), opencv_to_nerfstudio_c2w;
  * `depth_png`: write_depth_png16 / read_depth_png16 (16-bit depth PNGs), write_preview_png (colour-mapped);
  * `official_layout`: write_official_frames (the official CUT3R demo.py folders depth/ conf/ color/ camera/);
  * `common`: atomic writes, argument checks, colour conversion, number format; `_text`: vectorised text tables.

Rotation maths comes from `ttsa3r_jax.geometry` and colour maps from `ttsa3r_jax.app.colormaps`. Besides those,
only numpy, the standard library, OpenCV (PNG encoding) and matplotlib (colour maps, lazily) are used.

Conventions shared by every function here:
  * camera poses are camera-to-world 4x4 matrices in the OpenCV camera convention (x right, y down, z forward);
  * intrinsics are 3x3 pinhole matrices in pixels, zero skew, given as (T,3,3) or one shared (3,3);
  * image_size is (H, W);
  * every file is written to a temporary file in the target directory and renamed over the target only once it is
    complete, so a failure never leaves a half-written or stale-named file behind; all input checking happens before
    anything touches the filesystem.
"""

from .cameras import opencv_to_nerfstudio_c2w, write_colmap_text, write_transforms_json, write_tum
from .colmap_model import SPARSE_DIR, write_colmap_binary
from .common import atomic_write_bytes, colors_to_uint8
from .depth_png import read_depth_png16, write_depth_png16, write_preview_png
from .glb import OPENCV_TO_GLTF, frustum_corners_world, write_glb
from .official_layout import official_colors, write_official_frames
from .pointcloud import fuse_point_cloud, write_ply

__all__ = [
    "atomic_write_bytes",
    "colors_to_uint8",
    "fuse_point_cloud",
    "write_ply",
    "write_glb",
    "write_tum",
    "write_colmap_text",
    "write_colmap_binary",
    "SPARSE_DIR",
    "write_transforms_json",
    "write_depth_png16",
    "read_depth_png16",
    "write_preview_png",
    "write_official_frames",
    "official_colors",
    "frustum_corners_world",
    "opencv_to_nerfstudio_c2w",
    "OPENCV_TO_GLTF",
]
