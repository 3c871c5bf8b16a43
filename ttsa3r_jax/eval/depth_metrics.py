"""Depth alignment and error metrics with the semantics of the official `eval/video_depth` code, and
the single-image protocol of CUT3R's `eval/monodepth` (`monodepth_metrics`, `average_frames`: per-frame
median scaling, dataset caps, valid-pixel-weighted averages).

One alignment is fitted per sequence over all valid pixels of all frames pooled. The arithmetic runs
in the promoted dtype of (prediction, GT), as the official torch code does: float32 for Sintel
(.dpt is float32) and float64 for Bonn/KITTI (their PNG readers return float64).

The `scale&shift` Adam fit keeps (s, t), their gradients and Adam moments in the prediction dtype
but its L1 loss -- and so the early-stop test |previous loss - loss| < 1e-6 -- in the promoted
dtype, float64 for Bonn/KITTI GT; the jitted loop runs under `jax.enable_x64` for that. (A float32
loss stops as soon as two consecutive losses round to the same float32, which on near-flat steps
happens hundreds of steps before the float64 loss stops: that moved the fitted shift by up to
0.01 on a KITTI sequence.) The pooled pixels are padded to a power-of-two length with a False
weight, so the fit compiles once per size bucket, not once per valid-pixel count. The aligned
prediction ``s * p + t`` is rounded after the product and after the sum, as torch's two kernels
are; XLA on CPU would otherwise contract it into one FMA, which moved the fitted (s, t) by up to
3.5e-6 relative after 1000 steps. What is left is the order of the float32 sum of the scale
gradient sum(sign(r) * p): ours is accumulated in float64 and rounded once, torch's CPU kernel is a
float32 cascade (ATen's multi_row_sum over 8-lane vectors) whose full reductions are also split by
thread count. With that one sum replaced by a float64 one, torch's loop gives our (s, t) bit for bit
(2026-12-19, torch 2.13 CPU; a torch loop with an emulated float32 cascade gives torch's own).
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping

import cv2
import numpy as np
from PIL import Image

from ..errors import UserError

ALIGN_MODES = ("scale", "scale&shift", "metric")
# Keys exactly as the official result JSON names them (so outputs can be compared key by key).
METRIC_KEYS = (
    "Abs Rel",
    "Sq Rel",
    "RMSE",
    "Log RMSE",
    "δ < 1.",
    "δ < 1.25",
    "δ < 1.25^2",
    "δ < 1.25^3",
)
SINTEL_TAG = 202021.25


# ----------------------------------------------------------------------------------------- readers
def read_sintel_depth(path) -> np.ndarray:
    """Read a Sintel .dpt file (float32 tag 202021.25, int32 width, int32 height, float32 data)."""
    with open(path, "rb") as f:
        tag = np.fromfile(f, dtype=np.float32, count=1)
        if tag.size != 1 or tag[0] != np.float32(SINTEL_TAG):
            raise UserError(f"{path}: not a Sintel .dpt file (bad tag {tag[:1]})")
        width = int(np.fromfile(f, dtype=np.int32, count=1)[0])
        height = int(np.fromfile(f, dtype=np.int32, count=1)[0])
        size = width * height
        if not (width > 0 and height > 0 and 1 < size < 100_000_000):
            raise UserError(f"{path}: bad .dpt size {width}x{height}")
        data = np.fromfile(f, dtype=np.float32, count=-1)
    if data.size != size:
        raise UserError(f"{path}: .dpt holds {data.size} values, header says {width}x{height}")
    return data.reshape(height, width)


def _read_png16(path, divisor: float) -> np.ndarray:
    raw = np.asarray(Image.open(path)).astype(np.int64)
    if raw.ndim != 2 or raw.max() <= 255:
        raise UserError(f"{path}: expected a 16-bit single-channel depth PNG")
    depth = raw.astype(np.float64) / divisor
    depth[raw == 0] = -1.0
    return depth


def read_bonn_depth(path) -> np.ndarray:
    """Bonn RGB-D depth: 16-bit PNG / 5000 (metres), float64; a 0 becomes -1 (invalid)."""
    return _read_png16(path, 5000.0)


def read_kitti_depth(path) -> np.ndarray:
    """KITTI depth: 16-bit PNG / 256 (metres), float64; a 0 becomes -1 (invalid)."""
    return _read_png16(path, 256.0)


# ----------------------------------------------------------------------------------------- helpers
def lower_median(x) -> np.generic:
    """torch.median semantics: the lower of the two middle values; NaN if any element is NaN."""
    x = np.asarray(x).ravel()
    if x.size == 0:
        raise ValueError("median of an empty array")
    if np.isnan(x).any():
        return x.dtype.type(np.nan)
    k = (x.size - 1) // 2
    return np.partition(x, k)[k]


def resize_to_gt(pred_seq, height: int, width: int) -> np.ndarray:
    """Resize every predicted frame to (height, width) with OpenCV bicubic, always (as officially)."""
    pred_seq = np.asarray(pred_seq)
    if pred_seq.dtype not in (np.float32, np.float64):
        pred_seq = pred_seq.astype(np.float32)
    return np.stack([cv2.resize(f, (width, height), interpolation=cv2.INTER_CUBIC) for f in pred_seq], axis=0)


def _irls_scale(p: np.ndarray, g: np.ndarray, iters: int = 10, min_scale: float = 1e-3):
    """Scale-only fit: mean-ratio start, then `iters` reweighted least-squares steps (L1-like).

    Mirrors torch promotion: s*p stays in the prediction dtype, sums run in the promoted dtype.
    """
    s = np.nanmean(g) / np.nanmean(p)
    for _ in range(iters):
        sp = p.dtype.type(s) * p  # torch casts the 0-dim scale to the prediction dtype first
        w = 1.0 / (np.abs(sp - g) + 1e-8)
        s = np.sum(w * p * g) / np.sum(w * (p * p))
    return np.maximum(s, min_scale)  # NaN propagates, as torch.clamp does


def _fit_bucket(n: int) -> int:
    """Padded length for `n` pooled pixels: a power of two (>= 4096), so the jitted fit compiles
    once per bucket, not once per valid-pixel count."""
    return max(4096, 1 << (int(n) - 1).bit_length())


@functools.cache
def _adam_l1_fitter(lr: float, max_iters: int, tol: float, param_dtype: str, loss_dtype: str):
    """Jitted Adam L1 fit; built and called under `jax.enable_x64` so float64 is honoured."""
    import jax
    import jax.numpy as jnp

    pdt, ldt = jnp.dtype(param_dtype), jnp.dtype(loss_dtype)
    b1, b2, eps = 0.9, 0.999, 1e-8  # torch.optim.Adam defaults

    def fit(p, g, w, s0):
        # p: prediction (param dtype), g: GT, w: bool weight (False on padding), s0: start scale.
        def loss_and_grads(params):
            aligned = _mul_then_add(params[0], p, params[1])  # in the parameter dtype, two roundings
            r = aligned.astype(ldt) - g.astype(ldt)  # promoted: float64 for float64 GT
            # Terms in the loss dtype; the sum accumulated in float64 and rounded once (the
            # closest stand-in for torch's cascade summation).
            loss = jnp.sum(jnp.where(w, jnp.abs(r), 0).astype(jnp.float64)).astype(ldt)
            # d|r|/dr = sign(r) (0 at 0, as torch), cast back to the parameter dtype as autograd does.
            sgn = jnp.where(w, jnp.sign(r), 0).astype(pdt)
            gs = jnp.sum((sgn * p).astype(jnp.float64)).astype(pdt)
            gt_ = jnp.sum(sgn.astype(jnp.float64)).astype(pdt)
            return loss, jnp.stack([gs, gt_])

        def _mul_then_add(a, b, c):
            # torch's `s * p + t` is two kernels, each rounded to the parameter dtype. XLA's CPU backend
            # contracts a*b + c into one FMA (one rounding: 28 % of float32 products land 1 ulp apart), so
            # for float32 each operation runs in float64 and is rounded back: the float64 product of two
            # float32 is exact and a float64 sum rounded to float32 is the float32 sum (double rounding is
            # innocuous for 53 >= 2 * 24 + 2 bits), and the conversions stop the contraction.
            if pdt != jnp.float32:
                return jax.lax.optimization_barrier(a * b) + c
            f64 = jnp.float64
            prod = (a.astype(f64) * b.astype(f64)).astype(pdt)
            return (prod.astype(f64) + c.astype(f64)).astype(pdt)

        def fused(a, b, c):
            # a*b + c rounded once (torch's vectorised CPU kernels use FMA): exact in float64 for
            # float32 operands up to a rare double rounding; plain arithmetic for float64 parameters.
            if pdt == jnp.float32:
                return (a.astype(jnp.float64) * b.astype(jnp.float64) + c.astype(jnp.float64)).astype(pdt)
            return a * b + c

        def adam(params, m, v, k, grads):
            # torch.optim.Adam, single-tensor CPU path, operation for operation: m.lerp_(g, 1-b1),
            # v.mul_(b2).addcmul_(g, g, value=1-b2), bias corrections in float64 (Python floats),
            # denom = sqrt(v)/sqrt(bc2) + eps, param.addcdiv_(m, denom, value=-lr/bc1).
            m = fused(pdt.type(1 - b1), grads - m, m)
            v = fused(pdt.type(1 - b2) * grads, grads, v * pdt.type(b2))
            kf = k.astype(jnp.float64)
            bc1 = 1.0 - jnp.float64(b1) ** kf
            bc2 = 1.0 - jnp.float64(b2) ** kf
            step = (lr / bc1).astype(pdt)
            denom = jnp.sqrt(v) / jnp.sqrt(bc2).astype(pdt) + pdt.type(eps)
            return params + (-step * m) / denom, m, v

        def cond(c):
            return (c[4] < max_iters) & jnp.logical_not(c[5])

        def body(c):
            params, m, v, prev, i, _ = c
            loss, grads = loss_and_grads(params)
            params, m, v = adam(params, m, v, i + 1, grads)
            # Official rule: stop once |previous loss - loss| < tol, checked after the step, in the
            # loss dtype (float64 for Bonn/KITTI GT, float32 for Sintel).
            done = (i > 0) & (jnp.abs(prev - loss) < ldt.type(tol))
            return params, m, v, loss, i + 1, done

        params = jnp.stack([s0.astype(pdt), jnp.zeros((), pdt)])
        zeros = jnp.zeros_like(params)
        init = (params, zeros, zeros, jnp.asarray(jnp.inf, ldt), jnp.asarray(0, jnp.int32), jnp.asarray(False))
        params, _, _, _, n, _ = jax.lax.while_loop(cond, body, init)
        return params[0], params[1], n

    return jax.jit(fit)


def _adam_l1_scale_shift(p, g, lr=1e-4, max_iters=1000, tol=1e-6):
    """Adam on (s, t) minimising sum|s p + t - g|; s starts at the median ratio, t at 0.

    Parameters and gradients are in the prediction dtype; the loss (and so the early-stop test)
    is in the promoted dtype of (prediction, GT), as in the official torch code: float64 for
    Bonn/KITTI. A float32 loss stops early on near-flat steps where the float64 one does not.
    The pooled pixels are padded to a power-of-two bucket with a False weight (one compile per bucket).
    """
    import jax
    import jax.numpy as jnp

    pdt = np.dtype(p.dtype)
    ldt = np.result_type(p.dtype, g.dtype)
    s0 = float(lower_median(g) / lower_median(p))
    n = p.size
    size = _fit_bucket(n)
    pp = np.zeros(size, pdt)
    pp[:n] = p
    gg = np.zeros(size, g.dtype)
    gg[:n] = g
    ww = np.zeros(size, bool)
    ww[:n] = True
    with jax.enable_x64(True):
        fitter = _adam_l1_fitter(float(lr), int(max_iters), float(tol), pdt.name, ldt.name)
        s, t, steps = fitter(jnp.asarray(pp), jnp.asarray(gg), jnp.asarray(ww), jnp.float64(s0))
        return float(s), float(t), int(steps)


# ----------------------------------------------------------------------------------------- public
def align_depth(pred, gt, mask, mode: str, *, lr: float = 1e-4, max_iters: int = 1000):
    """Fit the official per-sequence alignment on `mask` and apply it to the whole `pred`.

    Returns (aligned_pred, scale, shift, info); info has 'steps' (Adam steps for scale&shift).
    """
    if mode not in ALIGN_MODES:
        raise ValueError(f"unknown alignment mode {mode!r}; expected one of {ALIGN_MODES}")
    pred = np.asarray(pred)
    gt = np.asarray(gt)
    mask = np.asarray(mask, dtype=bool)
    if pred.shape != gt.shape or mask.shape != gt.shape:
        raise ValueError(f"shape mismatch: pred {pred.shape}, gt {gt.shape}, mask {mask.shape}")
    if pred.dtype not in (np.float32, np.float64):
        pred = pred.astype(np.float32)
    p = pred[mask]
    g = gt[mask]
    if p.size == 0:
        raise ValueError("no valid pixels to align on")
    if mode == "metric":
        return pred, 1.0, 0.0, {"steps": 0}
    if mode == "scale":
        s, t, n = float(_irls_scale(p, g)), 0.0, 10
    else:
        s, t, n = _adam_l1_scale_shift(p, g, lr=lr, max_iters=max_iters)
    aligned = pred.dtype.type(s) * pred + pred.dtype.type(t)
    return aligned.astype(pred.dtype), s, t, {"steps": n}


def _metrics_on(p: np.ndarray, g: np.ndarray) -> dict:
    diff = p - g
    out = {
        "Abs Rel": np.mean(np.abs(diff) / g),
        "Sq Rel": np.mean(diff**2 / g),
        "RMSE": np.sqrt(np.mean(diff**2)),
    }
    pc = np.maximum(p, p.dtype.type(1e-5))
    out["Log RMSE"] = np.sqrt(np.mean((np.log(pc) - np.log(g)) ** 2))
    ratio = np.maximum(pc / g, g / pc)
    for key, thr in zip(METRIC_KEYS[4:], (1.0, 1.25, 1.25**2, 1.25**3)):
        out[key] = np.mean(ratio < thr)
    return {k: float(v) for k, v in out.items()}


def depth_metrics(
    pred_seq,
    gt_seq,
    mode: str,
    max_depth: float | None = None,
    clip_pred: float | None = None,
    *,
    lr: float = 1e-4,
    max_iters: int = 1000,
) -> dict:
    """Official video-depth metrics of one sequence.

    pred_seq (T,h,w) is resized to the GT size (T,H,W) with bicubic; valid = gt>0 (& gt<max_depth);
    `clip_pred` clips the aligned prediction from above (Sintel: 70). Returns METRIC_KEYS plus
    'valid_pixels', 'scale', 'shift'.
    """
    gt = np.asarray(gt_seq)
    pred = np.asarray(pred_seq)
    if gt.ndim != 3 or pred.ndim != 3:
        raise ValueError(f"expected (T,H,W) arrays, got pred {pred.shape} and gt {gt.shape}")
    if gt.shape[0] != pred.shape[0]:
        raise ValueError(f"{pred.shape[0]} predicted frames for {gt.shape[0]} GT frames")
    if gt.dtype.kind != "f":
        gt = gt.astype(np.float64)
    pred = resize_to_gt(pred, gt.shape[1], gt.shape[2])
    mask = gt > 0
    if max_depth is not None:
        mask &= gt < max_depth
    n_valid = int(mask.sum())
    if n_valid == 0:
        return {**{k: 0.0 for k in METRIC_KEYS}, "valid_pixels": 0, "scale": float("nan"), "shift": 0.0}
    aligned, s, t, _ = align_depth(pred, gt, mask, mode, lr=lr, max_iters=max_iters)
    p = aligned[mask]
    g = gt[mask]
    if clip_pred is not None:
        p = np.minimum(p, p.dtype.type(clip_pred))
    out = _metrics_on(p, g)
    out.update(valid_pixels=n_valid, scale=s, shift=t)
    return out


def average_sequences(results: Iterable[Mapping]) -> dict:
    """Average per-sequence metrics weighted by their valid pixel counts (as the official JSON)."""
    results = list(results)
    if not results:
        raise ValueError("no sequence results to average")
    weights = np.array([r["valid_pixels"] for r in results], dtype=np.float64)
    if weights.sum() <= 0:
        raise ValueError("all sequences have zero valid pixels")
    out = {k: float(np.average([r[k] for r in results], weights=weights)) for k in METRIC_KEYS}
    out["valid_pixels"] = int(weights.sum())
    out["num_sequences"] = len(results)
    return out


def summarize_sequences(results: list[Mapping]) -> dict:
    """A report's summary row: :func:`average_sequences`, or NaN metrics (with a note) where nothing is left."""
    if not results:
        return {k: float("nan") for k in METRIC_KEYS}
    try:
        return average_sequences(results)
    except ValueError as e:  # every sequence without valid pixels
        return {**{k: float("nan") for k in METRIC_KEYS}, "num_sequences": len(results), "note": str(e)}


# ------------------------------------------------------------------------------------ single image
# Per-dataset caps of the single-image protocol (eval/monodepth/eval_metrics.py): (max_depth, post_clip_max).
MONODEPTH_CAPS = {"nyu": (None, None), "sintel": (70.0, 70.0), "bonn": (70.0, None), "kitti": (None, None)}
MONODEPTH_DATASETS = tuple(MONODEPTH_CAPS)


def _mean(x: np.ndarray):
    """Mean in the array's dtype, accumulated in float64 and rounded once (stand-in for torch's cascade sum)."""
    return (np.sum(x, dtype=np.float64) / x.size).astype(x.dtype) if x.dtype == np.float32 else np.mean(x)


def _monodepth_metrics_on(p: np.ndarray, g: np.ndarray) -> dict:
    """The official metric block on valid pixels, dtype for dtype: terms in the promoted dtype of (p, g),
    the delta ratios' booleans averaged as float32 (torch's ``.float().mean()``)."""
    diff = p - g
    out = {"Abs Rel": _mean(np.abs(diff) / g), "Sq Rel": _mean(diff**2 / g)}
    out["RMSE"] = np.sqrt(_mean(diff**2))
    pc = np.maximum(p, p.dtype.type(1e-5))
    out["Log RMSE"] = np.sqrt(_mean((np.log(pc) - np.log(g)) ** 2))
    ratio = np.maximum(pc / g, g / pc)
    for key, thr in zip(METRIC_KEYS[4:], (1.0, 1.25, 1.25**2, 1.25**3)):
        out[key] = np.float32(np.count_nonzero(ratio < thr)) / np.float32(ratio.size)
    return {k: float(v) for k, v in out.items()}


def monodepth_metrics(pred, gt, dataset: str) -> dict:
    """Official single-image depth metrics of one frame (CUT3R ``eval/monodepth``, default branch).

    ``pred`` (h, w) at the model's resolution is resized to the GT size (H, W) with OpenCV bicubic; valid
    pixels are ``gt > 0`` (and ``gt < 70`` for sintel and bonn); the prediction is scaled by
    ``median(gt) / median(pred)`` over them (torch's lower median, the ratio in the promoted dtype, applied in
    the prediction dtype); sintel then clips it at 70. ``gt`` keeps its reader's dtype (float32 for Sintel
    and NYU, float64 for the Bonn/KITTI PNG readers): the arithmetic follows it. Returns the official keys
    (``METRIC_KEYS``), ``valid_pixels`` and ``scale``; a frame without valid pixels gives zeros (weight 0).
    """
    if dataset not in MONODEPTH_CAPS:
        raise UserError(f"unknown monodepth dataset {dataset!r}; expected one of {', '.join(MONODEPTH_DATASETS)}")
    max_depth, clip = MONODEPTH_CAPS[dataset]
    pred = np.asarray(pred)
    gt = np.asarray(gt)
    if pred.ndim != 2 or gt.ndim != 2:
        raise ValueError(f"expected (h, w) prediction and (H, W) GT, got {pred.shape} and {gt.shape}")
    if gt.dtype.kind != "f":
        gt = gt.astype(np.float64)
    pred = resize_to_gt(pred[None], gt.shape[0], gt.shape[1])[0]
    mask = gt > 0
    if max_depth is not None:
        mask &= gt < max_depth
    n_valid = int(mask.sum())
    if n_valid == 0:  # the official code zeroes every metric of such a frame
        return {**{k: 0.0 for k in METRIC_KEYS}, "valid_pixels": 0, "scale": float("nan")}
    p, g = pred[mask], gt[mask]
    # A 0-dim ratio of the two medians: float32 / float32 stays float32, float64 / float32 is float64.
    scale = np.divide(lower_median(g), lower_median(p), dtype=np.result_type(g.dtype, p.dtype))
    p = p * p.dtype.type(scale)  # torch's in-place multiply keeps the prediction dtype
    if clip is not None:
        p = np.minimum(p, p.dtype.type(clip))
    out = _monodepth_metrics_on(p, g)
    out.update(valid_pixels=n_valid, scale=float(scale))
    return out


def average_frames(results: Iterable[Mapping]) -> dict:
    """Dataset average of per-frame `monodepth_metrics`: each official metric weighted by the frame's
    ``valid_pixels`` (np.average, as the official ``eval_metrics.py``); adds the total ``valid_pixels`` and
    ``num_frames``."""
    results = list(results)
    if not results:
        raise ValueError("no frame results to average")
    weights = np.array([r["valid_pixels"] for r in results], dtype=np.float64)
    if weights.sum() <= 0:
        raise ValueError("all frames have zero valid pixels")
    out = {k: float(np.average([r[k] for r in results], weights=weights)) for k in METRIC_KEYS}
    out["valid_pixels"] = int(weights.sum())
    out["num_frames"] = len(results)
    return out
