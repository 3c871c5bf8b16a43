"""Camera geometry for CUT3R-style outputs: pose encodings, point transforms, focal estimation, pose chaining.

All functions are written in ``jax.numpy`` and jitted (shape/size arguments static; nest freely in other jits), and
accept arbitrary leading batch dimensions; the two quaternion conversions also run on the host in numpy for numpy
input (one definition for the model, the exporters and the evaluation); ``ttt3r_demo_kept_views`` and
``fov_focal`` are host-side helpers.
Conventions follow the official code: a pose encoding is ``[tx, ty, tz, qw, qx, qy, qz]`` (real part first)
describing camera-to-world; matrices are 4x4 with ``c2w @ [p_cam, 1] = [p_world, 1]``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .errors import UserError

__all__ = [
    "quaternion_to_rotation",
    "rotation_to_quaternion",
    "pose_encoding_to_c2w",
    "c2w_to_pose_encoding",
    "invert_rigid",
    "transform_points",
    "depth_from_pts3d",
    "pixel_grid",
    "estimate_focal",
    "estimate_focal_weiszfeld",
    "estimate_focal_median",
    "intrinsics_from_focal",
    "fov_focal",
    "chain_reset_poses",
    "ttt3r_demo_kept_views",
    "chain_reset_poses_ttt3r_demo",
]

_HIGHEST = jax.lax.Precision.HIGHEST


# ----------------------------------------------------------------------------------------------------------------
# Argument checks: on the host, before anything is traced (shapes only, so tracers from an enclosing jit pass too)


def _shape(x, name: str) -> tuple[int, ...]:
    """The shape of ``x`` (an array, a tracer or nested lists of numbers); a :class:`UserError` for anything else."""
    dtype = getattr(x, "dtype", None)
    if dtype is not None and hasattr(x, "shape"):
        shape = tuple(x.shape)
    else:
        try:
            arr = np.asarray(x)
        except (TypeError, ValueError) as err:  # ragged nested lists
            raise UserError(f"{name} must be an array of numbers, got {type(x).__name__} ({err})") from None
        dtype, shape = arr.dtype, arr.shape
    if not (jnp.issubdtype(dtype, jnp.number) or jnp.issubdtype(dtype, jnp.bool_)):
        raise UserError(f"{name} must be an array of numbers, got dtype {dtype} (shape {shape})")
    return shape


def _trailing(x, name: str, *tails: tuple[int, ...]) -> tuple[int, ...]:
    """The shape of ``x``, which must end with one of ``tails`` (e.g. ``(4, 4)``)."""
    shape = _shape(x, name)
    if not any(len(shape) >= len(t) and shape[len(shape) - len(t) :] == t for t in tails):
        want = " or ".join("(..., " + ", ".join(map(str, t)) + ")" for t in tails)
        raise UserError(f"{name} must have shape {want}, got {shape}")
    return shape


def _broadcast(shapes: dict[str, tuple[int, ...]], what: str) -> tuple[int, ...]:
    """The common batch shape of the named batch shapes (numpy broadcasting), else a :class:`UserError`."""
    try:
        return tuple(np.broadcast_shapes(*shapes.values()))
    except ValueError:
        listed = ", ".join(f"{k} {v}" for k, v in shapes.items())
        raise UserError(f"{what}: the batch shapes do not broadcast: {listed}") from None


def _size(v, name: str) -> int:
    """A positive image dimension (a Python or numpy integer)."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise UserError(f"{name} must be a positive integer, got {v!r}")
    return int(v)


def matmul(a, b):
    """Batched matrix product at full float32 precision (TPU/GPU default would use bf16 passes)."""
    return jnp.matmul(a, b, precision=_HIGHEST)


# ----------------------------------------------------------------------------------------------------------------
# Quaternions and pose encodings


def _quaternion_to_rotation(q, xp):
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    s = 2.0 / xp.sum(q * q, axis=-1)
    rows = (
        (1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)),
        (s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)),
        (s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)),
    )
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def _rotation_to_quaternion(m, xp):
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    four_sq = xp.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1)
    pivot = xp.sqrt(xp.maximum(four_sq, 0.0))  # 2|w|, 2|x|, 2|y|, 2|z|
    # candidate k is 2*q*q_k (so dividing by 2*q_k gives q), rows k = pivot on w, x, y, z
    cand = xp.stack(
        [
            xp.stack([four_sq[..., 0], m21 - m12, m02 - m20, m10 - m01], axis=-1),
            xp.stack([m21 - m12, four_sq[..., 1], m10 + m01, m02 + m20], axis=-1),
            xp.stack([m02 - m20, m10 + m01, four_sq[..., 2], m12 + m21], axis=-1),
            xp.stack([m10 - m01, m02 + m20, m12 + m21, four_sq[..., 3]], axis=-1),
        ],
        axis=-2,
    )
    best = xp.argmax(pivot, axis=-1)
    chosen = xp.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    denom = 2.0 * xp.take_along_axis(pivot, best[..., None], axis=-1)
    quat = chosen / xp.maximum(denom, 1e-12)  # denom >= 2 for a true rotation
    quat = quat / xp.maximum(xp.linalg.norm(quat, axis=-1, keepdims=True), 1e-12)
    return xp.where(quat[..., :1] < 0, -quat, quat)


_quaternion_to_rotation_jit = jax.jit(functools.partial(_quaternion_to_rotation, xp=jnp))
_rotation_to_quaternion_jit = jax.jit(functools.partial(_rotation_to_quaternion, xp=jnp))


def _host_float(x) -> np.ndarray:
    x = np.asarray(x)
    return x if x.dtype in (np.float32, np.float64) else x.astype(np.float64)


def quaternion_to_rotation(q):
    """(..., 4) quaternion (w, x, y, z) -> (..., 3, 3) rotation; q need not be unit (scaled by 2/|q|^2).

    The one definition of this conversion: a numpy array in gives numpy out, on the host, in its float dtype
    (float64 for the exporters and the evaluation); anything else (jax arrays, tracers) runs jitted.
    """
    _trailing(q, "quaternion_to_rotation: q", (4,))
    if isinstance(q, (np.ndarray, np.generic)):
        return _quaternion_to_rotation(_host_float(q), np)
    return _quaternion_to_rotation_jit(jnp.asarray(q))


def rotation_to_quaternion(rot):
    """(..., 3, 3) rotation -> unit quaternion (w, x, y, z) with w >= 0.

    Numerically stable: four candidate quaternions are formed, each from one of 1+-m00+-m11+-m22 (which equal
    4w^2, 4x^2, 4y^2, 4z^2), and the candidate whose pivot component is largest is kept. numpy in -> numpy out
    (host, same float dtype); jax arrays and tracers run jitted.
    """
    _trailing(rot, "rotation_to_quaternion: rot", (3, 3))
    if isinstance(rot, (np.ndarray, np.generic)):
        return _rotation_to_quaternion(_host_float(rot), np)
    return _rotation_to_quaternion_jit(jnp.asarray(rot))


def pose_encoding_to_c2w(pose7):
    """(..., 7) ``[tx, ty, tz, qw, qx, qy, qz]`` -> (..., 4, 4) camera-to-world (official absT_quaR decoding)."""
    shape = _shape(pose7, "pose encoding")
    if not shape or shape[-1] != 7:
        raise UserError(f"pose encoding must end with 7 values [t(3), q(4)], got shape {shape}")
    return _pose_encoding_to_c2w(pose7)


@jax.jit
def _pose_encoding_to_c2w(pose7):
    pose7 = jnp.asarray(pose7)
    rot = quaternion_to_rotation(pose7[..., 3:7])
    top = jnp.concatenate([rot, pose7[..., :3, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def c2w_to_pose_encoding(c2w):
    """(..., 4, 4) or (..., 3, 4) camera-to-world -> (..., 7) ``[t, q]`` with unit q and q_w >= 0."""
    _trailing(c2w, "c2w", (4, 4), (3, 4))
    return _c2w_to_pose_encoding(c2w)


@jax.jit
def _c2w_to_pose_encoding(c2w):
    c2w = jnp.asarray(c2w)
    return jnp.concatenate([c2w[..., :3, 3], rotation_to_quaternion(c2w[..., :3, :3])], axis=-1)


def invert_rigid(c2w):
    """Inverse of a rigid (rotation + translation) 4x4 transform: [R^T, -R^T t]; assumes R orthonormal."""
    _trailing(c2w, "invert_rigid: c2w", (4, 4))
    return _invert_rigid(c2w)


@jax.jit
def _invert_rigid(c2w):
    c2w = jnp.asarray(c2w)
    rot_t = jnp.swapaxes(c2w[..., :3, :3], -1, -2)
    trans = -jnp.einsum("...ij,...j->...i", rot_t, c2w[..., :3, 3], precision=_HIGHEST)
    top = jnp.concatenate([rot_t, trans[..., None]], axis=-1)
    return jnp.concatenate([top, c2w[..., 3:4, :]], axis=-2)


# ----------------------------------------------------------------------------------------------------------------
# Points


def transform_points(c2w, pts):
    """Apply ``R p + t`` (official geotrf with a 4x4 / 3x4 matrix).

    ``c2w``: (*B, 4, 4) or (*B, 3, 4); ``pts``: (*B, *P, 3), i.e. the leading dims of pts start with the batch dims
    of c2w and any number of point dims follow (e.g. c2w (T, 4, 4) with pts (T, H, W, 3)).
    """
    cs, ps = _shape(c2w, "transform_points: c2w"), _shape(pts, "transform_points: pts")
    if len(cs) < 2 or cs[-2:] not in ((4, 4), (3, 4)) or not ps or ps[-1] != 3:
        raise UserError(f"transform_points needs c2w (..., 4, 4) and pts (..., 3), got {cs} and {ps}")
    batch = len(cs) - 2
    if len(ps) - 1 - batch < 0 or ps[:batch] != cs[:batch]:
        raise UserError(f"pts {ps} must start with the batch dims of c2w {cs[:batch]}")
    return _transform_points(c2w, pts)


@jax.jit
def _transform_points(c2w, pts):
    c2w = jnp.asarray(c2w)
    pts = jnp.asarray(pts)
    batch = c2w.ndim - 2
    n_point_dims = pts.ndim - 1 - batch
    expand = (slice(None),) * batch + (None,) * n_point_dims
    rot = c2w[..., :3, :3][expand]
    trans = c2w[..., :3, 3][expand]
    return jnp.einsum("...ij,...j->...i", rot, pts, precision=_HIGHEST) + trans


def depth_from_pts3d(pts3d_self):
    """Depth map of points in their own camera frame: the z channel, (..., H, W, 3) -> (..., H, W)."""
    _trailing(pts3d_self, "depth_from_pts3d: pts3d_self", (3,))
    return _depth_from_pts3d(pts3d_self)


@jax.jit
def _depth_from_pts3d(pts3d_self):
    return jnp.asarray(pts3d_self)[..., 2]


# ----------------------------------------------------------------------------------------------------------------
# Focal length from known depth


def pixel_grid(H: int, W: int, dtype=jnp.float32):
    """(H, W, 2) pixel coordinates: [..., 0] = column index x, [..., 1] = row index y."""
    if not isinstance(H, jax.core.Tracer):
        H, W = _size(H, "pixel_grid: H"), _size(W, "pixel_grid: W")
    xs, ys = jnp.meshgrid(jnp.arange(W, dtype=dtype), jnp.arange(H, dtype=dtype), indexing="xy")
    return jnp.stack([xs, ys], axis=-1)


def _default_pp(batch_shape, H, W, dtype):
    return jnp.broadcast_to(jnp.array([W // 2, H // 2], dtype=dtype), tuple(batch_shape) + (2,))


def _centred_pixels(pts3d, pp):
    """Flattened (..., HW, 2) pixel coordinates minus the principal point, and (..., HW, 3) points."""
    pts3d = jnp.asarray(pts3d)
    if pts3d.ndim < 3 or pts3d.shape[-1] != 3:
        raise ValueError(f"pts3d must have shape (..., H, W, 3), got {pts3d.shape}")
    H, W = pts3d.shape[-3], pts3d.shape[-2]
    batch = pts3d.shape[:-3]
    pp = _default_pp(batch, H, W, pts3d.dtype) if pp is None else jnp.asarray(pp, dtype=pts3d.dtype)
    if pp.shape[-1] != 2:
        raise ValueError(f"pp must have shape (..., 2), got {pp.shape}")
    pix = pixel_grid(H, W, pts3d.dtype).reshape(H * W, 2) - pp[..., None, :]
    pix = jnp.broadcast_to(pix, batch + (H * W, 2))
    return pix, pts3d.reshape(batch + (H * W, 3)), H, W


def fov_focal(H: int, W: int, fov_degrees: float = 60.0) -> float:
    """Focal (pixels) of a `fov_degrees` field of view over the longer image side max(H, W).

    The 60-degree value is the official unit of the focal clip and the exports' fallback where the model's
    focal is unusable.
    """
    return max(H, W) / (2.0 * math.tan(math.radians(fov_degrees) / 2.0))


def _clip_focal(focal, H, W, min_focal, max_focal):
    """Clip to [min_focal, max_focal] in units of the 60-degree focal (:func:`fov_focal`)."""
    base = fov_focal(H, W)
    return jnp.clip(focal, min_focal * base, max_focal * base)


def _check_focal_args(pts3d, pp, what: str) -> None:
    shape = _shape(pts3d, f"{what}: pts3d")
    if len(shape) < 3 or shape[-1] != 3:
        raise UserError(f"{what}: pts3d must have shape (..., H, W, 3), got {shape}")
    if pp is not None:
        pps = _shape(pp, f"{what}: pp")
        if not pps or pps[-1] != 2:
            raise UserError(f"{what}: pp must have shape (..., 2), got {pps}")
        _broadcast({"pts3d": shape[:-3], "pp": pps[:-1]}, what)


def estimate_focal_weiszfeld(pts3d, pp=None, iters: int = 10, min_focal: float = 0.0, max_focal: float = float("inf")):
    """Focal f (...,) minimising sum_i |p_i - f * (x_i/z_i, y_i/z_i)| by Weiszfeld iterations (official demo mode).

    ``pts3d`` (..., H, W, 3) in the camera frame; ``pp`` (..., 2), default (W//2, H//2); p_i = pixel (column, row)
    minus pp. x/z, y/z that are inf or NaN count as 0. Start: least squares; each iteration reweights by
    1/max(residual, 1e-8). Result clipped as in the official code (by default: to >= 0).
    """
    _check_focal_args(pts3d, pp, "estimate_focal_weiszfeld")
    return _estimate_focal_weiszfeld(pts3d, pp, iters=iters, min_focal=min_focal, max_focal=max_focal)


@functools.partial(jax.jit, static_argnames=("iters", "min_focal", "max_focal"))
def _estimate_focal_weiszfeld(pts3d, pp, iters, min_focal, max_focal):
    pix, pts, H, W = _centred_pixels(pts3d, pp)
    ray = pts[..., :2] / pts[..., 2:3]
    ray = jnp.where(jnp.isfinite(ray), ray, 0.0)
    dot_rp = jnp.sum(ray * pix, axis=-1)
    dot_rr = jnp.sum(ray * ray, axis=-1)
    focal = jnp.mean(dot_rp, axis=-1) / jnp.mean(dot_rr, axis=-1)

    def step(f, _):
        resid = jnp.linalg.norm(pix - f[..., None, None] * ray, axis=-1)
        w = 1.0 / jnp.maximum(resid, 1e-8)
        return jnp.mean(w * dot_rp, axis=-1) / jnp.mean(w * dot_rr, axis=-1), None

    focal, _ = jax.lax.scan(step, focal, None, length=iters)
    return _clip_focal(focal, H, W, min_focal, max_focal)


def estimate_focal_median(pts3d, pp=None, min_focal: float = 0.0, max_focal: float = float("inf")):
    """Focal (...,) as the median of the per-pixel votes u*z/x and v*z/y (official "median" mode).

    Like torch.nanmedian: NaN votes are ignored and for an even count the lower middle value is taken.
    """
    _check_focal_args(pts3d, pp, "estimate_focal_median")
    return _estimate_focal_median(pts3d, pp, min_focal=min_focal, max_focal=max_focal)


@functools.partial(jax.jit, static_argnames=("min_focal", "max_focal"))
def _estimate_focal_median(pts3d, pp, min_focal, max_focal):
    pix, pts, H, W = _centred_pixels(pts3d, pp)
    fx = (pix[..., 0] * pts[..., 2]) / pts[..., 0]
    fy = (pix[..., 1] * pts[..., 2]) / pts[..., 1]
    votes = jnp.sort(jnp.concatenate([fx, fy], axis=-1), axis=-1)  # NaNs sort last
    n_valid = jnp.sum(~jnp.isnan(votes), axis=-1)
    idx = jnp.maximum((n_valid - 1) // 2, 0)
    focal = jnp.take_along_axis(votes, idx[..., None], axis=-1)[..., 0]
    return _clip_focal(focal, H, W, min_focal, max_focal)


def estimate_focal(
    pts3d, pp=None, mode: str = "weiszfeld", iters: int = 10, min_focal: float = 0.0, max_focal: float = float("inf")
):
    """Dispatch to :func:`estimate_focal_weiszfeld` (default, what the demos use) or :func:`estimate_focal_median`."""
    if mode == "weiszfeld":
        return estimate_focal_weiszfeld(pts3d, pp, iters=iters, min_focal=min_focal, max_focal=max_focal)
    if mode == "median":
        return estimate_focal_median(pts3d, pp, min_focal=min_focal, max_focal=max_focal)
    raise UserError(f"focal mode must be 'weiszfeld' or 'median', got {mode!r}")


def intrinsics_from_focal(focal, H: int, W: int):
    """(...,) focal -> (..., 3, 3) pinhole K = [[f, 0, W//2], [0, f, H//2], [0, 0, 1]] (demo convention)."""
    _shape(focal, "intrinsics_from_focal: focal")
    return _intrinsics_from_focal(focal, _size(H, "intrinsics_from_focal: H"), _size(W, "intrinsics_from_focal: W"))


@functools.partial(jax.jit, static_argnames=("H", "W"))
def _intrinsics_from_focal(focal, H: int, W: int):
    focal = jnp.asarray(focal, dtype=jnp.float32)
    zero = jnp.zeros_like(focal)
    one = jnp.ones_like(focal)
    cx = jnp.full_like(focal, W // 2)
    cy = jnp.full_like(focal, H // 2)
    return jnp.stack(
        [jnp.stack([focal, zero, cx], -1), jnp.stack([zero, focal, cy], -1), jnp.stack([zero, zero, one], -1)], -2
    )


# ----------------------------------------------------------------------------------------------------------------
# Chaining poses across state resets


def _cumulative_matmul(mats, axis):
    """Inclusive prefix product M_0 @ M_1 @ ... @ M_t along ``axis`` (parallel associative scan)."""
    return jax.lax.associative_scan(matmul, mats, axis=axis)


def _check_chain_args(c2w, flags, name: str, what: str) -> None:
    cs, fs = _shape(c2w, f"{what}: c2w"), _shape(flags, f"{what}: {name}")
    if len(cs) < 3 or cs[-2:] != (4, 4) or fs != cs[:-2]:
        raise UserError(f"{what}: need c2w (..., T, 4, 4) and {name} (..., T), got {cs} and {fs}")


def chain_reset_poses(c2w, reset_after):
    """Express chunks estimated independently after state resets in one world frame (anchored chaining).

    ``c2w`` (..., T, 4, 4): per-frame camera-to-world, each relative to its own chunk's frame. ``reset_after``
    (..., T) bool: the state is reset after frame t, so frame t+1 opens a new chunk k (first frame t_k). Chunk 0 is
    unchanged; chunk k is anchored so that its first frame lands on the pose of the previous frame:
        G(t) = G(t_k - 1) @ inv(L(t_k)) @ L(t)     for t in chunk k,
    i.e. the relative motion L(t_k)^-1 L(t) inside the chunk is kept and frames t_k - 1 and t_k are assumed to
    be the same camera (true for the duplicated reset view of the TTT3R demo; an approximation otherwise).
    Unlike :func:`chain_reset_poses_ttt3r_demo` this removes the chunk's own first pose L(t_k) instead of
    assuming it is the identity. Rigid inputs assumed (inverse = [R^T, -R^T t]). No resets -> identity map.
    On the TTT3R demo's view list pass all V views with ``reset_after = reset_flag`` (the duplicate view is then
    each chunk's first frame) and drop the duplicates afterwards with :func:`ttt3r_demo_kept_views`.
    """
    _check_chain_args(c2w, reset_after, "reset_after", "chain_reset_poses")
    return _chain_reset_poses(c2w, reset_after)


@jax.jit
def _chain_reset_poses(c2w, reset_after):
    c2w = jnp.asarray(c2w)
    reset_after = jnp.asarray(reset_after, dtype=bool)
    axis = c2w.ndim - 3
    # step into frame t: L(t-1) @ inv(L(t)) where a chunk starts at t, identity elsewhere
    prev = jnp.concatenate([c2w[..., :1, :, :], c2w[..., :-1, :, :]], axis=-3)
    starts = jnp.concatenate([jnp.zeros_like(reset_after[..., :1]), reset_after[..., :-1]], axis=-1)
    step = matmul(prev, invert_rigid(c2w))
    eye = jnp.eye(4, dtype=c2w.dtype)
    step = jnp.where(starts[..., None, None], step, eye)
    anchors = _cumulative_matmul(step, axis)
    return matmul(anchors, c2w)


def ttt3r_demo_kept_views(reset_flag) -> np.ndarray:
    """(V,) bool mask of the views TTT3R's demo keeps: every view except the duplicate that follows a reset view.

    Host-side helper (numpy): dropping views changes shapes, so it is not meant to be jitted.
    """
    reset_flag = np.asarray(reset_flag, dtype=bool)
    if reset_flag.ndim != 1:
        raise UserError(f"reset_flag must be 1-D (V,), got shape {reset_flag.shape}")
    follows_reset = np.concatenate([[False], reset_flag[:-1]])
    return ~follows_reset


def chain_reset_poses_ttt3r_demo(c2w, is_reset_view):
    """Reproduce TTT3R ``demo.prepare_output`` pose chaining on the kept views (duplicates already dropped).

    ``c2w`` (..., T, 4, 4) kept views' camera-to-world as predicted (each relative to its chunk);
    ``is_reset_view`` (..., T) bool: the kept view was a reset view (the last view processed with the old state).
    Returns B(t) @ c2w(t) with B(t) = product, in order, of c2w(s) over reset views s < t (identity if none).
    Difference to :func:`chain_reset_poses`: the demo takes the reset view's chunk-local pose as the next chunk's
    anchor and multiplies by the next chunk's poses as they are, i.e. it assumes the dropped duplicate view
    (first frame of the new chunk) has identity pose; the anchored variant divides by that pose instead.
    To get the demo's input from all V processed views: ``kept = ttt3r_demo_kept_views(reset_flag)``, then
    ``c2w[kept]``, ``reset_flag[kept]``.
    """
    _check_chain_args(c2w, is_reset_view, "is_reset_view", "chain_reset_poses_ttt3r_demo")
    return _chain_reset_poses_ttt3r_demo(c2w, is_reset_view)


@jax.jit
def _chain_reset_poses_ttt3r_demo(c2w, is_reset_view):
    c2w = jnp.asarray(c2w)
    is_reset_view = jnp.asarray(is_reset_view, dtype=bool)
    axis = c2w.ndim - 3
    eye = jnp.eye(4, dtype=c2w.dtype)
    factors = jnp.where(is_reset_view[..., None, None], c2w, eye)
    shifted = jnp.concatenate([jnp.broadcast_to(eye, factors[..., :1, :, :].shape), factors[..., :-1, :, :]], axis=-3)
    bases = _cumulative_matmul(shifted, axis)
    return matmul(bases, c2w)


# ----------------------------------------------------------------------------------------------------------------
# Cameras as ray maps


def ray_map(cam_to_world, intrinsics, height: int, width: int):
    """CUT3R's ray map of a camera: ``(..., H, W, 6)`` = (origin xyz, direction xyz) per pixel.

    ``cam_to_world (..., 4, 4)`` (relative to the first camera of the sequence, which is the identity, as in
    CUT3R's training data) and ``intrinsics (..., 3, 3)`` at the model's resolution. CUT3R's own construction
    (``get_ray_map`` of its dataset base class): the integer pixel grid ``(u, v)`` (no half-pixel offset),
    ``d = K^-1 [u, v, 1]``, direction ``normalize((c2w @ [d; 1])[:3])`` (the camera's translation IS added before
    normalising, as the model was trained; it is not a pure rotation of ``d``), origin = the camera centre.
    The batch shapes of ``cam_to_world`` and ``intrinsics`` broadcast (one K for every camera: ``(3, 3)``).
    """
    cs = _trailing(cam_to_world, "ray_map: cam_to_world", (4, 4))
    ks = _trailing(intrinsics, "ray_map: intrinsics", (3, 3))
    _broadcast({"cam_to_world": cs[:-2], "intrinsics": ks[:-2]}, "ray_map")
    if not isinstance(height, jax.core.Tracer):
        height, width = _size(height, "ray_map: height"), _size(width, "ray_map: width")
    c2w = jnp.asarray(cam_to_world, jnp.float32)
    k = jnp.asarray(intrinsics, jnp.float32)
    u, v = jnp.meshgrid(jnp.arange(width, dtype=jnp.float32), jnp.arange(height, dtype=jnp.float32), indexing="xy")
    grid = jnp.stack([u, v, jnp.ones_like(u)], axis=-1)  # (H, W, 3)
    k_inv = jnp.linalg.inv(k)
    d = jnp.einsum("...ij,hwj->...hwi", k_inv, grid, precision=_HIGHEST)
    d_h = jnp.concatenate([d, jnp.ones(d.shape[:-1] + (1,), d.dtype)], axis=-1)
    world = jnp.einsum("...ij,...hwj->...hwi", c2w, d_h, precision=_HIGHEST)[..., :3]
    direction = world / jnp.linalg.norm(world, axis=-1, keepdims=True)
    origin = jnp.broadcast_to(c2w[..., None, None, :3, 3], direction.shape)
    return jnp.concatenate([origin, direction], axis=-1)
