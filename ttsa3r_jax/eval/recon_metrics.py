"""3D-reconstruction metrics (accuracy, completeness, normal consistency) as in the official `eval/mv_recon`.

Pipeline of the official code, reproduced here: pre-align the predicted world points to the GT
(median-z shift, median-radius scale), centre-crop 224x224, go back to GT world with view 0's pose,
keep GT-valid pixels, point-to-point ICP (threshold 0.1, open3d default criteria), normals from 30
nearest neighbours, then nearest-neighbour distances both ways (scipy cKDTree).

open3d is optional.  With backend="auto" it is used when importable (exact official ICP/normals);
otherwise a compact numpy fallback runs: the same ICP loop (cKDTree correspondences within the
threshold, rigid Kabsch/Umeyama update, stop when fitness and inlier RMSE both change < 1e-6, at
most 30 iterations) and PCA normals (smallest-eigenvalue eigenvector of the biased covariance of
the 30 nearest neighbours, the point included).  Normal orientation is left arbitrary in both
backends, as open3d leaves it; the metric uses |dot|, so orientation never matters.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
from scipy.spatial import cKDTree

from ..errors import UserError

_O3D_STATE: dict = {}


def _open3d():
    """open3d module or None, imported lazily once (it is optional and slow to import)."""
    if "mod" not in _O3D_STATE:
        try:
            import open3d

            _O3D_STATE["mod"] = open3d
        except (ImportError, OSError):  # OSError: missing system libraries such as libusb
            _O3D_STATE["mod"] = None
    return _O3D_STATE["mod"]


RECON_KEYS = ("acc", "acc_med", "comp", "comp_med", "nc1", "nc1_med", "nc2", "nc2_med", "nc", "nc_med")


def has_open3d() -> bool:
    """True when open3d imported (then backend='auto' uses it)."""
    return _open3d() is not None


def resolve_backend(backend: str) -> str:
    if backend not in ("auto", "open3d", "numpy"):
        raise UserError(f"backend must be 'auto', 'open3d' or 'numpy', got {backend!r}")
    if backend == "open3d" and not has_open3d():
        raise ImportError("backend='open3d' requested but open3d is not importable")
    if backend == "auto":
        return "open3d" if has_open3d() else "numpy"
    return backend


def _points(name: str, x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
        raise ValueError(f"{name}: expected a non-empty (N,3) point array, got {x.shape}")
    return x


def _nan_lower_median(x: np.ndarray, axis=None):
    """torch.nanmedian semantics: lower middle value of the non-NaN entries."""
    x = np.asarray(x)
    if axis is None:
        x = x[~np.isnan(x)]
        if x.size == 0:
            raise ValueError("median over no valid values")
        k = (x.size - 1) // 2
        return np.partition(x, k)[k]
    return np.array([_nan_lower_median(v) for v in np.moveaxis(x, axis, 0)])


def _transform(c2w: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ c2w[:3, :3].T + c2w[:3, 3]


# ---------------------------------------------------------------------------- official pre-alignment
def official_prealign(pred_pts, gt_pts_world, valid, first_c2w, crop: int = 224):
    """Pre-align a predicted sequence of point maps to the GT the official way; return flat clouds.

    pred_pts: (T,H,W,3) predicted points in the prediction's own world (pts3d_in_other_view);
    gt_pts_world: (T,H,W,3) GT points in GT world; valid: (T,H,W) GT validity; first_c2w: (4,4) GT
    camera-to-world of view 0.  Returns (pred (M,3), gt (M,3)) in GT world, centre-cropped, masked.
    """
    pred = np.asarray(pred_pts, dtype=np.float32).copy()
    gt_world = np.asarray(gt_pts_world, dtype=np.float32)
    valid = np.asarray(valid, dtype=bool)
    c2w = np.asarray(first_c2w, dtype=np.float32)
    if pred.ndim != 4 or pred.shape[-1] != 3 or pred.shape != gt_world.shape or valid.shape != pred.shape[:3]:
        raise ValueError(f"shapes: pred {pred.shape}, gt {gt_world.shape}, valid {valid.shape}; need (T,H,W,3)")
    if c2w.shape != (4, 4):
        raise ValueError(f"first_c2w must be (4,4), got {c2w.shape}")
    if not valid.any():
        raise ValueError("no valid GT pixels")
    _, h, w, _ = pred.shape
    if h < crop or w < crop:
        raise UserError(f"images {h}x{w} smaller than the {crop}x{crop} centre crop")
    gt = _transform(np.linalg.inv(c2w), gt_world).astype(np.float32)  # GT in camera-0 frame

    gt_shift = _nan_lower_median(gt[..., 2][valid])
    pred_shift = _nan_lower_median(pred[..., 2][valid])
    gt[..., 2] -= gt_shift
    pred[..., 2] -= pred_shift

    def median_radius(p):
        v = p[valid]
        centre = _nan_lower_median(v, axis=1)
        return _nan_lower_median(np.linalg.norm(v - centre, axis=-1))

    gt_scale = median_radius(gt)
    pred_scale = np.clip(median_radius(pred), 1e-3, 1e3)
    pred *= gt_scale / pred_scale

    cy, cx = h // 2, w // 2
    sl = (slice(None), slice(cy - crop // 2, cy + crop // 2), slice(cx - crop // 2, cx + crop // 2))
    pred, gt, m = pred[sl], gt[sl], valid[sl]
    pred[..., 2] += gt_shift
    gt[..., 2] += gt_shift
    return _transform(c2w, pred[m]).astype(np.float64), _transform(c2w, gt[m]).astype(np.float64)


# ------------------------------------------------------------------------------------------- ICP
def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    ms, md = src.mean(0), dst.mean(0)
    cov = (dst - md).T @ (src - ms) / len(src)
    u, _, vt = np.linalg.svd(cov)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[-1] = -1.0
    r = (u * sign) @ vt
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = r, md - r @ ms
    return out


def _icp_numpy(src, dst, threshold, init, max_iteration, relative_fitness, relative_rmse):
    tree = cKDTree(dst)

    def evaluate(pts):
        d, j = tree.query(pts, k=1, distance_upper_bound=threshold)
        ok = np.isfinite(d)
        n = int(ok.sum())
        fit = n / len(pts)
        rmse = float(np.sqrt(np.sum(d[ok] ** 2) / n)) if n else 0.0
        return fit, rmse, np.flatnonzero(ok), j[ok]

    trans = np.array(init, dtype=np.float64)
    cur = _transform(trans, src)
    fit, rmse, i_src, i_dst = evaluate(cur)
    for _ in range(max_iteration):
        update = _kabsch(cur[i_src], dst[i_dst]) if len(i_src) else np.eye(4)
        trans = update @ trans
        cur = _transform(update, cur)
        prev_fit, prev_rmse = fit, rmse
        fit, rmse, i_src, i_dst = evaluate(cur)
        if abs(prev_fit - fit) < relative_fitness and abs(prev_rmse - rmse) < relative_rmse:
            break
    return trans, fit, rmse


def icp_point_to_point(
    source,
    target,
    threshold: float = 0.1,
    init=None,
    *,
    max_iteration: int = 30,
    relative_fitness: float = 1e-6,
    relative_rmse: float = 1e-6,
    backend: str = "auto",
):
    """Rigid point-to-point ICP of source onto target; returns (T (4,4), fitness, inlier_rmse)."""
    src, dst = _points("source", source), _points("target", target)
    init = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)
    if resolve_backend(backend) == "numpy":
        return _icp_numpy(src, dst, threshold, init, max_iteration, relative_fitness, relative_rmse)
    reg = _open3d().pipelines.registration
    res = reg.registration_icp(
        _o3d_cloud(src),
        _o3d_cloud(dst),
        threshold,
        init,
        reg.TransformationEstimationPointToPoint(),
        reg.ICPConvergenceCriteria(relative_fitness, relative_rmse, max_iteration),
    )
    return np.asarray(res.transformation), float(res.fitness), float(res.inlier_rmse)


def _o3d_cloud(pts: np.ndarray):
    o3d = _open3d()
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(pts)
    return pcd


# --------------------------------------------------------------------------------------- normals
def estimate_normals(points, knn: int = 30, *, backend: str = "auto", chunk: int = 200_000) -> np.ndarray:
    """Unit normals from PCA of the `knn` nearest neighbours (open3d's default estimation)."""
    pts = _points("points", points)
    if resolve_backend(backend) == "open3d":
        pcd = _o3d_cloud(pts)
        pcd.estimate_normals(_open3d().geometry.KDTreeSearchParamKNN(knn))
        return np.asarray(pcd.normals).copy()
    normals = np.tile(np.array([0.0, 0.0, 1.0]), (len(pts), 1))  # open3d's value for < 3 neighbours
    k = min(knn, len(pts))
    if k < 3:
        return normals
    tree = cKDTree(pts)
    for start in range(0, len(pts), chunk):
        _, idx = tree.query(pts[start : start + chunk], k=k)
        nb = pts[idx]  # (c,k,3)
        centred = nb - nb.mean(axis=1, keepdims=True)
        cov = np.einsum("nki,nkj->nij", centred, centred) / k
        _, vecs = np.linalg.eigh(cov)
        normals[start : start + chunk] = vecs[:, :, 0]
    return normals


# --------------------------------------------------------------------------------------- metrics
def accuracy(gt_points, rec_points, gt_normals=None, rec_normals=None):
    """Distances from each reconstructed point to its nearest GT point: mean, median (+ |n.n|)."""
    gt, rec = _points("gt_points", gt_points), _points("rec_points", rec_points)
    dist, idx = cKDTree(gt).query(rec, workers=-1)
    out = (float(np.mean(dist)), float(np.median(dist)))
    if gt_normals is None or rec_normals is None:
        return out
    dots = np.abs(np.sum(np.asarray(gt_normals)[idx] * np.asarray(rec_normals), axis=-1))
    return out + (float(np.mean(dots)), float(np.median(dots)))


def completion(gt_points, rec_points, gt_normals=None, rec_normals=None):
    """Distances from each GT point to its nearest reconstructed point: mean, median (+ |n.n|)."""
    gt, rec = _points("gt_points", gt_points), _points("rec_points", rec_points)
    dist, idx = cKDTree(rec).query(gt, workers=-1)
    out = (float(np.mean(dist)), float(np.median(dist)))
    if gt_normals is None or rec_normals is None:
        return out
    dots = np.abs(np.sum(np.asarray(gt_normals) * np.asarray(rec_normals)[idx], axis=-1))
    return out + (float(np.mean(dots)), float(np.median(dots)))


def recon_metrics(pred_points, gt_points, *, icp_threshold: float | None = 0.1, backend: str = "auto") -> dict:
    """Official scene metrics of two clouds already in GT world: ICP (unless None), normals, acc/comp/NC."""
    pred, gt = _points("pred_points", pred_points), _points("gt_points", gt_points)
    transform = np.eye(4)
    if icp_threshold is not None:
        transform, _, _ = icp_point_to_point(pred, gt, icp_threshold, backend=backend)
        pred = _transform(transform, pred)
    n_pred = estimate_normals(pred, backend=backend)
    n_gt = estimate_normals(gt, backend=backend)
    acc, acc_med, nc1, nc1_med = accuracy(gt, pred, n_gt, n_pred)
    comp, comp_med, nc2, nc2_med = completion(gt, pred, n_gt, n_pred)
    return dict(
        acc=acc,
        acc_med=acc_med,
        comp=comp,
        comp_med=comp_med,
        nc1=nc1,
        nc1_med=nc1_med,
        nc2=nc2,
        nc2_med=nc2_med,
        nc=(nc1 + nc2) / 2,
        nc_med=(nc1_med + nc2_med) / 2,
        icp_transform=transform,
    )


def mean_over_scenes(results: Iterable[Mapping]) -> dict:
    """Plain mean of each metric over scenes (the official summary line, printed to 3 decimals)."""
    results = list(results)
    if not results:
        raise ValueError("no scene results to average")
    return {k: float(np.mean([r[k] for r in results])) for k in RECON_KEYS}
