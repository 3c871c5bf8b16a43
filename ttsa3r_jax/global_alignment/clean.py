"""``clean_pointcloud``: lower the confidence of points that another camera sees behind its own surface.

For every ordered pair (i, j), i != j, in order: image i's world points are projected into camera j (depth z and
the pixel rounded half to even); a visible point (z > 0, inside the image) is bad when it lies in front of camera
j's depth map by more than ``tol`` (z < (1 - tol) D_j) and its current confidence is below camera j's current
confidence there; bad points get min(conf, bad_conf). Host side, float32.
"""

from __future__ import annotations

import numpy as np

F32 = np.float32


def clean_pointcloud(
    im_conf: np.ndarray,
    c2w: np.ndarray,
    focals: np.ndarray,
    pp: np.ndarray,
    depth: np.ndarray,
    pts3d: np.ndarray,
    tol: float = 0.001,
    bad_conf: float = 0.0,
) -> np.ndarray:
    """Cleaned copy of ``im_conf (n, H, W)``; ``c2w (n, 4, 4)``, ``focals (n,)``, ``pp (n, 2)``, ``depth (n, H, W)``,
    ``pts3d (n, H, W, 3)`` world points."""
    if not 0 <= tol < 1:
        raise ValueError(f"tol must be in [0, 1), got {tol}")
    res = np.array(im_conf, F32, copy=True)
    n, h, w = res.shape
    w2c = np.linalg.inv(np.asarray(c2w, F32)).astype(F32)
    k = np.zeros((n, 3, 3), F32)
    k[:, 0, 0] = k[:, 1, 1] = focals
    k[:, :2, 2] = pp
    k[:, 2, 2] = 1
    depth = np.asarray(depth, F32)
    for i in range(n):
        pts = np.asarray(pts3d[i], F32)
        for j in range(n):
            if i == j:
                continue
            proj = (pts @ w2c[j, :3, :3].T + w2c[j, :3, 3]).astype(F32)
            z = proj[..., 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                pix = (proj @ k[j].T).astype(F32)
                uv = pix[..., :2] / pix[..., 2:3]
            uv = np.round(uv)
            with np.errstate(invalid="ignore"):
                vis = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
            u = np.where(vis, uv[..., 0], 0).astype(np.int64)
            v = np.where(vis, uv[..., 1], 0).astype(np.int64)
            bad = vis & (z < F32(1 - tol) * depth[j, v, u]) & (res[i] < res[j, v, u])
            res[i] = np.where(bad, np.minimum(res[i], F32(bad_conf)), res[i])
    return res
