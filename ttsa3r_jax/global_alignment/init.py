"""Minimum-spanning-tree initialisation of the global aligner (host side, numpy / scipy / OpenCV).

What the official ``init_minimum_spanning_tree`` + ``init_from_pts3d`` do, step by step (see the fixture README
``tests/fixtures/ga/README.md`` for the facts): edge scores, a maximum-score spanning tree, chaining the edges'
point maps into one world frame by weighted Umeyama registrations, Weiszfeld focals (including the official stale
edge variable), PnP for images the tree leaves without a pose (identity when PnP is impossible), then every
pairwise pose from a registration and the depth maps from the world points. Arithmetic is float32 where the
official is float32 (means, covariances, transforms); scalars that the official turns into Python floats
(scores, focals, log scale) are float64.
"""

from __future__ import annotations

import numpy as np

from .. import geometry

MIN_CONF_THR = 3.0  # official default of the aligner: PnP uses pixels with im_conf > 3
BASE_SCALE = 0.5  # geometric mean of the pairwise scales
FOCAL_BREAK = 20.0  # focal parameter phi = 20 ln f
NITER_PNP = 10  # RANSAC iterations of the PnP fallback

F32 = np.float32


def image_confidence(edges: np.ndarray, conf_i: np.ndarray, conf_j: np.ndarray, n: int) -> np.ndarray:
    """Per-image confidence ``(n, H, W)``: elementwise max over the edges that mention the image, from 0."""
    out = np.zeros((n,) + conf_i.shape[1:], F32)
    for e, (i, j) in enumerate(edges):
        out[i] = np.maximum(out[i], conf_i[e])
        out[j] = np.maximum(out[j], conf_j[e])
    return out


def edge_scores(conf_i: np.ndarray, conf_j: np.ndarray) -> np.ndarray:
    """mean(conf_i) * mean(conf_j) per edge: float32 means and product, returned as float64 (Python floats)."""
    mi = conf_i.reshape(conf_i.shape[0], -1).mean(axis=1, dtype=np.float64).astype(F32)
    mj = conf_j.reshape(conf_j.shape[0], -1).mean(axis=1, dtype=np.float64).astype(F32)
    return (mi * mj).astype(np.float64)


# ----------------------------------------------------------------------------------------------------------------
# Small geometry helpers (numpy)


def rotmat_to_quat_xyzw(rot: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (x, y, z, w), choosing the largest of the four pivots (diagonal entries or
    trace) as the well-conditioned component; same dtype as the input."""
    m = np.asarray(rot)
    diag = np.array([m[0, 0], m[1, 1], m[2, 2]], m.dtype)
    decision = np.concatenate([diag, diag.sum(keepdims=True)])
    choice = int(np.argmax(decision))
    q = np.empty(4, m.dtype)
    if choice != 3:
        i = choice
        j, k = (i + 1) % 3, (i + 2) % 3
        q[i] = 1 - decision[3] + 2 * m[i, i]
        q[j] = m[j, i] + m[i, j]
        q[k] = m[k, i] + m[i, k]
        q[3] = m[k, j] - m[j, k]
    else:
        q[0] = m[2, 1] - m[1, 2]
        q[1] = m[0, 2] - m[2, 0]
        q[2] = m[1, 0] - m[0, 1]
        q[3] = 1 + decision[3]
    return (q / np.sqrt(np.sum(q * q, dtype=m.dtype))).astype(m.dtype)


def signed_log1p(x):
    return np.sign(x) * np.log1p(np.abs(x))


def transform(mat: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a 4x4 to points (..., 3) in float32: p @ R^T + t."""
    mat = mat.astype(F32)
    return (pts.astype(F32) @ mat[:3, :3].T + mat[:3, 3]).astype(F32)


def srt_to_4x4(scale, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    out = np.eye(4, dtype=F32)
    out[:3, :3] = (rot * F32(scale)).astype(F32)
    out[:3, 3] = np.ravel(trans)
    return out


def weighted_umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum_k w_k |s R x_k + t - y_k|^2 (Umeyama, with scale, weights normalised).

    Means, covariance and the translation are float32 as in the official float32 registration; the rotation
    (an SVD with the reflection fix) and the scale are computed in float64 from the float32 covariance and then
    rounded to float32. ``src``, ``dst`` (..., 3), ``weights`` matching (...)."""
    x = src.reshape(-1, 3).astype(F32)
    y = dst.reshape(-1, 3).astype(F32)
    w = weights.reshape(-1).astype(F32)
    w = (w / w.sum(dtype=F32)).astype(F32)
    xm = (w[:, None] * x).sum(axis=0, dtype=F32)
    ym = (w[:, None] * y).sum(axis=0, dtype=F32)
    xh, yh = x - xm, y - ym
    cov = np.einsum("k,ki,kj->ij", w, yh, xh, dtype=F32).astype(np.float64)  # sum_k w y x^T
    u, d, vt = np.linalg.svd(cov)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        vt[-1] *= -1
        d[-1] *= -1
    rot = (u @ vt).astype(F32)
    sigma2 = float((w * (xh * xh).sum(axis=-1, dtype=F32)).sum(dtype=F32))
    scale = F32(d.sum() / sigma2)
    trans = (ym - (scale * rot) @ xm).astype(F32)
    return float(scale), rot, trans


def weiszfeld_focal(pts: np.ndarray) -> float:
    """The official ``estimate_focal`` (Weiszfeld, pp = (W/2, H/2), clipped at 0 only) as a Python float."""

    h, w = pts.shape[:2]
    pp = np.array([w / 2, h / 2], F32)
    return float(np.asarray(geometry.estimate_focal_weiszfeld(pts.astype(F32), pp)))


def fast_pnp(
    pts3d: np.ndarray, focal: float | None, mask: np.ndarray, niter: int = NITER_PNP
) -> tuple[float, np.ndarray] | None:
    """(focal, camera-to-world 4x4 float32) from RANSAC PnP (SQPnP) on the masked world points; None when fewer
    than 4 pixels are masked or OpenCV finds nothing. With ``focal`` None, 21 focals from max(H, W)/2 to
    3 max(H, W) (geometric) are tried and the one with most inliers kept (first on ties), as the official code."""
    import cv2

    if int(mask.sum()) < 4:
        return None
    h, w = pts3d.shape[:2]
    pixels = np.stack(np.meshgrid(np.arange(w, dtype=F32), np.arange(h, dtype=F32), indexing="xy"), axis=-1)
    obj, img = pts3d[mask].astype(F32), pixels[mask]
    size = max(w, h)
    candidates = [focal] if focal is not None else np.geomspace(size / 2, size * 3, 21).tolist()
    best = None
    for f in candidates:
        k = np.array([(f, 0, w / 2), (0, f, h / 2), (0, 0, 1)], F32)
        try:
            ok, rvec, tvec, inliers = cv2.solvePnPRansac(
                obj, img, k, None, iterationsCount=niter, reprojectionError=5, flags=cv2.SOLVEPNP_SQPNP
            )
        except cv2.error:
            continue
        if not ok or inliers is None or len(inliers) == 0:
            continue
        if best is None or len(inliers) > best[0]:
            best = (len(inliers), rvec, tvec, f)
    if best is None:
        return None
    _, rvec, tvec, f = best
    w2c = srt_to_4x4(1.0, cv2.Rodrigues(rvec)[0], tvec)
    return float(f), np.linalg.inv(w2c).astype(F32)


def spanning_tree(n: int, edges: np.ndarray, scores: np.ndarray) -> list[tuple[float, int, int]]:
    """Maximum-score spanning tree (scipy's minimum spanning tree of -score, the directed edges read as one
    undirected graph) as (score, i, j) tuples, each edge in the direction the tree kept."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import minimum_spanning_tree

    graph = sp.dok_array((n, n))
    for (i, j), s in zip(edges.tolist(), scores.tolist()):
        graph[i, j] = -s
    tree = minimum_spanning_tree(graph).tocoo()
    return [(float(-s), int(i), int(j)) for s, i, j in zip(tree.data, tree.row, tree.col)]


# ----------------------------------------------------------------------------------------------------------------
# The initialisation


def mst_init(
    edges: np.ndarray,
    pts_i: np.ndarray,
    conf_i: np.ndarray,
    pts_j: np.ndarray,
    conf_j: np.ndarray,
    n: int,
    min_conf_thr: float = MIN_CONF_THR,
    base_scale: float = BASE_SCALE,
    niter_pnp: int = NITER_PNP,
) -> dict:
    """The raw aligner parameters after the official MST initialisation, plus the intermediate results.

    Returns ``raw`` (pw_poses (E, 8) = (q_xyzw, tau, sigma), im_poses (n, 7) = (q_xyzw, tau), im_focals (n,) = phi,
    im_depthmaps (n, H*W) = ln depth; all float32), ``im_conf``, ``edge_score``, ``msp_edges`` (attach order),
    ``mst_pts3d_world``, ``mst_im_focals_raw``, ``mst_im_poses_raw`` and ``log`` (focal and PnP calls).
    """
    edges = np.asarray(edges)
    key = {(int(i), int(j)): e for e, (i, j) in enumerate(edges)}
    im_conf = image_confidence(edges, conf_i, conf_j, n)
    scores = edge_scores(conf_i, conf_j)
    log = {"focal_calls": [], "pnp_calls": []}

    def focal_of(e):
        f = weiszfeld_focal(pts_i[e])
        log["focal_calls"].append((f"pred_i[{edges[e][0]}_{edges[e][1]}]", f))
        return f

    todo = sorted(spanning_tree(n, edges, scores))
    pts3d: list = [None] * n
    poses: list = [None] * n
    focals: list = [None] * n
    _, i, j = todo.pop()
    cur = key[(i, j)]  # the edge last attached (the official code reads its points for a missing focal)
    pts3d[i], pts3d[j] = pts_i[cur].copy(), pts_j[cur].copy()
    done = {i, j}
    poses[i] = np.eye(4, dtype=F32)
    focals[i] = focal_of(cur)
    msp = [(i, j)]
    stalled = 0  # edges put back in a row: a full round without progress means a disconnected graph
    while todo:
        if stalled > len(todo):
            raise ValueError(
                f"the edges do not connect all {n} images (no edge path reaches "
                f"{sorted(set(range(n)) - done)}): global alignment needs a connected pair graph"
            )
        score, i, j = todo.pop()
        if focals[i] is None:
            focals[i] = focal_of(cur)  # stale on purpose: the last attached edge, not (i, j)
        if i in done or j in done:
            cur = key[(i, j)]
            if i in done:
                s, rot, t = weighted_umeyama(pts_i[cur], pts3d[i], conf_i[cur])
                pts3d[j] = transform(srt_to_4x4(s, rot, t), pts_j[cur])
                done.add(j)
            else:
                s, rot, t = weighted_umeyama(pts_j[cur], pts3d[j], conf_j[cur])
                pts3d[i] = transform(srt_to_4x4(s, rot, t), pts_i[cur])
                done.add(i)
            msp.append((i, j))
            if poses[i] is None:
                poses[i] = srt_to_4x4(1.0, rot, t)
            stalled = 0
        else:
            todo.insert(0, (score, i, j))
            stalled += 1

    # complete the focals from each image's best edge where it comes first, then the poses by PnP
    for e in np.argsort(-scores, kind="stable"):
        i = int(edges[e][0])
        if focals[i] is None:
            focals[i] = focal_of(int(e))
    for i in range(n):
        if poses[i] is None:
            mask = im_conf[i] > min_conf_thr
            res = fast_pnp(pts3d[i], focals[i], mask, niter_pnp)
            log["pnp_calls"].append(
                {
                    "image": i,
                    "n_mask": int(mask.sum()),
                    "ok": res is not None,
                    "focal_in": focals[i],
                    "focal_out": None if res is None else res[0],
                }
            )
            if res is not None:
                focals[i], poses[i] = res
            else:
                poses[i] = np.eye(4, dtype=F32)
    h, w = pts_i.shape[1:3]
    # an image that is never the first of an edge and that PnP could not place keeps the aligner's initial
    # focal parameter, phi = 20 ln max(H, W) (happens for n <= 3 official pair sets)
    no_focal = [i for i in range(n) if focals[i] is None]
    for i in no_focal:
        focals[i] = float(np.exp(np.float64(F32(FOCAL_BREAK * np.log(max(h, w)))) / FOCAL_BREAK))
    log["default_focal_images"] = no_focal
    mst_pts = np.stack(pts3d).astype(F32)
    mst_poses = np.stack(poses).astype(F32)
    mst_focals = np.asarray(focals, np.float64)

    # init_from_pts3d: every pairwise pose from a registration onto the world points
    e_count = edges.shape[0]
    pw = np.zeros((e_count, 8), F32)
    for e, (i, _j) in enumerate(edges):
        s, rot, t = weighted_umeyama(pts_i[e], mst_pts[i], conf_i[e])
        pw[e, :4] = rotmat_to_quat_xyzw(rot)
        pw[e, 4:7] = signed_log1p((t / F32(s)).astype(F32))
        pw[e, 7] = np.log(s)
    s_factor = F32(np.exp(F32(np.log(base_scale)) - pw[:, 7].mean(dtype=F32)))
    cam2world = mst_poses.copy()
    cam2world[:, :3, 3] *= s_factor
    world = (mst_pts * s_factor).astype(F32)
    depth_raw = np.zeros((n, h * w), F32)
    im_poses = np.zeros((n, 7), F32)
    phi = np.zeros(n, F32)
    with np.errstate(divide="ignore", invalid="ignore"):
        for i in range(n):
            depth = transform(np.linalg.inv(cam2world[i]).astype(F32), world[i])[..., 2]
            depth_raw[i] = np.nan_to_num(np.log(depth), nan=0.0, neginf=0.0).reshape(-1)
            im_poses[i, :4] = rotmat_to_quat_xyzw(cam2world[i, :3, :3])
            im_poses[i, 4:] = signed_log1p(cam2world[i, :3, 3])
            if i in no_focal:
                phi[i] = FOCAL_BREAK * np.log(max(h, w))
            else:
                phi[i] = FOCAL_BREAK * np.log(mst_focals[i]) if mst_focals[i] > 0 else -np.inf
    return {
        "raw": {"pw_poses": pw, "im_poses": im_poses, "im_focals": phi, "im_depthmaps": depth_raw},
        "im_conf": im_conf,
        "edge_score": scores,
        "msp_edges": np.asarray(msp, np.int32),
        "mst_pts3d_world": mst_pts,
        "mst_im_focals_raw": mst_focals,
        "mst_im_poses_raw": mst_poses,
        "log": log,
    }
