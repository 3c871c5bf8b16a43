"""Video-depth alignment/metrics: known answers, official quirks, readers."""

import math

import cv2
import numpy as np
import pytest
from PIL import Image

from ttsa3r_jax.eval import depth_metrics as D


def _rng(seed=0):
    return np.random.default_rng(seed)


def test_scale_mode_recovers_factor_two():
    gt = _rng().uniform(1.0, 20.0, (4, 12, 16))
    pred = (gt / 2.0).astype(np.float32)
    out = D.depth_metrics(pred, gt, "scale", max_depth=70)
    assert abs(out["scale"] - 2.0) < 1e-6
    assert out["Abs Rel"] < 1e-6 and out["RMSE"] < 1e-5
    assert out["δ < 1.25"] == 1.0 and out["valid_pixels"] == gt.size


def test_metric_mode_hand_computed():
    # 5 pixels: one invalid (gt=0) and one above max_depth; 4 valid with gt=1.
    gt = np.array([[[1.0, 1.0, 1.0], [1.0, 0.0, 80.0]]])
    pred = np.array([[[1.1, 1.5, 1.9], [3.0, 7.0, 7.0]]], dtype=np.float32)
    out = D.depth_metrics(pred, gt, "metric", max_depth=70)
    p = np.array([1.1, 1.5, 1.9, 3.0], dtype=np.float32).astype(np.float64)
    assert out["valid_pixels"] == 4
    assert math.isclose(out["Abs Rel"], np.mean(np.abs(p - 1)), rel_tol=1e-12)
    assert math.isclose(out["Sq Rel"], np.mean((p - 1) ** 2), rel_tol=1e-12)
    assert math.isclose(out["RMSE"], math.sqrt(np.mean((p - 1) ** 2)), rel_tol=1e-12)
    assert math.isclose(out["Log RMSE"], math.sqrt(np.mean(np.log(p) ** 2)), rel_tol=1e-7)
    assert (out["δ < 1.25"], out["δ < 1.25^2"], out["δ < 1.25^3"]) == (0.25, 0.5, 0.75)
    assert out["δ < 1."] == 0.0


def test_scale_and_shift_recovers_median_scale():
    gt = _rng(1).uniform(0.5, 30.0, (3, 10, 10)).astype(np.float32)
    pred = gt / 3.0
    aligned, s, t, info = D.align_depth(pred, gt, gt > 0, "scale&shift")
    assert abs(s - 3.0) < 2e-3 and abs(t) < 2e-3
    out = D.depth_metrics(pred, gt, "scale&shift")
    assert out["Abs Rel"] < 1e-3


def test_scale_and_shift_early_stop_rule():
    gt = _rng(2).uniform(1.0, 5.0, (2, 8, 8)).astype(np.float32)
    # Perfect prediction: loss 0, zero gradient -> the second loss equals the first -> 2 steps.
    _, s, t, info = D.align_depth(gt.copy(), gt, gt > 0, "scale&shift")
    assert info["steps"] == 2 and s == 1.0 and t == 0.0
    # A noisy prediction keeps improving: runs to the step cap.
    noisy = gt * _rng(3).uniform(0.5, 1.5, gt.shape).astype(np.float32)
    _, _, _, info = D.align_depth(noisy, gt, gt > 0, "scale&shift", max_iters=40)
    assert info["steps"] == 40


def test_scale_and_shift_matches_a_torch_adam_loop():
    torch = pytest.importorskip("torch")
    rng = _rng(4)
    gt = rng.uniform(1.0, 10.0, 3000).astype(np.float32)
    pred = (gt * 0.4 + rng.normal(0, 0.2, gt.shape)).astype(np.float32)
    _, s, t, info = D.align_depth(pred, gt, np.ones_like(gt, bool), "scale&shift", max_iters=300)
    # Independent torch reference of the documented rule: Adam(lr=1e-4) on (s, t), sum-L1 loss.
    p_t, g_t = torch.from_numpy(pred), torch.from_numpy(gt)
    s_t = torch.tensor(
        [float(np.sort(gt)[(gt.size - 1) // 2] / np.sort(pred)[(pred.size - 1) // 2])], requires_grad=True
    )
    t_t = torch.zeros(1, requires_grad=True)
    opt = torch.optim.Adam([s_t, t_t], lr=1e-4)
    steps, last = 0, None
    for _ in range(300):
        opt.zero_grad()
        loss = (s_t * p_t + t_t - g_t).abs().sum()
        loss.backward()
        opt.step()
        steps += 1
        if last is not None and abs(last - loss.item()) < 1e-6:
            break
        last = loss.item()
    assert info["steps"] == steps
    assert abs(s - s_t.item()) <= 1e-5 * abs(s_t.item())
    assert abs(t - t_t.item()) <= 1e-5


def _near_flat_kitti_case():
    """KITTI-like case (GT = 16-bit/256, float64) whose loss is ~5e5 while the late Adam steps
    change it by ~0.03-1: consecutive float32 losses round equal (ulp 0.03) long before two
    float64 losses come within 1e-6."""
    rng = _rng(1)
    p = rng.uniform(5, 10, 20000).astype(np.float32)
    g = np.round((20 * p.astype(np.float64) + 0.3 + rng.laplace(0, 20, p.size)) * 256) / 256
    keep = g > 0
    return p[keep], g[keep]


def test_scale_and_shift_loss_in_promoted_dtype():
    # The official loss is float64 for float64 GT: it must not stop where a float32 loss would.
    p, g = _near_flat_kitti_case()
    ones = np.ones(p.size, bool)
    _, s64, t64, info64 = D.align_depth(p, g, ones, "scale&shift", max_iters=400)
    _, s32, t32, info32 = D.align_depth(p, g.astype(np.float32), ones, "scale&shift", max_iters=400)
    assert info64["steps"] == 400
    assert info32["steps"] < 400  # float32 GT: float32 loss, stops on an equal pair
    assert abs(t64 - t32) > 1e-4  # and the early stop is visible in the shift


def _torch_lad_adam(torch, p, g, iters, lr=1e-4, tol=1e-6):
    """Our re-statement of the official rule in torch: (s, t) in the prediction dtype, L1 loss in
    the promoted dtype, stop after the step once |previous loss - loss| < tol. Also returns the
    smallest consecutive loss change seen, to show the reference is not near its own threshold."""
    p_t, g_t = torch.from_numpy(p), torch.from_numpy(g)
    s0 = (torch.median(g_t) / torch.median(p_t)).item()
    s = torch.tensor([s0], dtype=p_t.dtype, requires_grad=True)
    t = torch.tensor([0.0], dtype=p_t.dtype, requires_grad=True)
    opt = torch.optim.Adam([s, t], lr=lr)
    prev, steps, min_change = None, 0, float("inf")
    for _ in range(iters):
        opt.zero_grad()
        loss = torch.abs(s * p_t + t - g_t).sum()
        loss.backward()
        opt.step()
        steps += 1
        if prev is not None:
            min_change = min(min_change, abs(prev - loss.item()))
            if torch.abs(prev - loss) < tol:
                break
        prev = loss.item()
    return s.item(), t.item(), steps, min_change


def test_scale_and_shift_float64_gt_matches_torch():
    torch = pytest.importorskip("torch")
    p, g = _near_flat_kitti_case()
    s_ref, t_ref, steps_ref, min_change = _torch_lad_adam(torch, p, g, 400)
    assert steps_ref == 400 and min_change > 1e-3  # the reference runs to the cap, robustly
    _, s, t, info = D.align_depth(p, g, np.ones(p.size, bool), "scale&shift", max_iters=400)
    assert info["steps"] == steps_ref
    assert abs(s - s_ref) <= 1e-6 * abs(s_ref)
    assert abs(t - t_ref) <= 1e-6


def test_scale_and_shift_compiles_once_per_size_bucket():
    import jax

    count = [0]

    def listen(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            count[0] += 1

    jax.monitoring.register_event_duration_secs_listener(listen)
    rng = _rng(8)
    gt = rng.uniform(1.0, 10.0, (2, 40, 50))
    pred = (gt * 0.5 + rng.normal(0, 0.1, gt.shape)).astype(np.float32)
    first = gt.copy()
    first[:, :5] = -1.0  # 3500 valid pixels
    second = gt.copy()
    second[:, :13] = -1.0  # 2700 valid pixels, same padded size (4096)
    a = D.depth_metrics(pred, first, "scale&shift", max_iters=50)
    before = count[0]
    b = D.depth_metrics(pred, second, "scale&shift", max_iters=50)
    assert (a["valid_pixels"], b["valid_pixels"]) == (3500, 2700)
    assert count[0] == before  # another valid-pixel count: no new compile
    assert a["shift"] != b["shift"]  # and the second fit did run on its own pixels
    # (That padding carries no weight is covered by the torch comparison: 20000 pixels in 32768.)


def test_irls_scale_reference_and_clamp():
    rng = _rng(5)
    g = rng.uniform(1, 10, 500)
    p = (g * rng.uniform(0.3, 0.35, 500)).astype(np.float32)
    s = g.mean() / p.astype(np.float64).mean()
    for _ in range(10):
        w = 1 / (np.abs(s * p.astype(np.float64) - g) + 1e-8)
        s = np.sum(w * p * g) / np.sum(w * p.astype(np.float64) ** 2)
    _, s_ours, _, _ = D.align_depth(p, g, np.ones(500, bool), "scale")
    assert abs(s_ours - s) < 1e-6 * s
    _, s_small, _, _ = D.align_depth(p * np.float32(1e6), g, np.ones(500, bool), "scale")
    assert s_small == pytest.approx(1e-3)


def test_clip_after_alignment_and_masking():
    gt = np.full((1, 4, 4), 60.0, dtype=np.float32)
    gt[0, 0, 0] = 75.0  # excluded by max_depth=70
    pred = np.full((1, 4, 4), 30.0, dtype=np.float32)
    pred[0, 1, 1] = 90.0  # clipped to 70 after (here: no) alignment
    out = D.depth_metrics(pred, gt, "metric", max_depth=70, clip_pred=70)
    assert out["valid_pixels"] == 15
    errs = np.array([30.0] * 14 + [10.0]) / 60.0
    assert out["Abs Rel"] == pytest.approx(errs.mean(), rel=1e-7)
    # scale mode: IRLS converges to the common ratio 2 (the outlier has no pull), then the clip.
    out = D.depth_metrics(pred, gt, "scale", max_depth=70, clip_pred=70)
    assert out["scale"] == pytest.approx(2.0, rel=1e-4)
    errs = np.array([0.0] * 14 + [10.0]) / 60.0
    assert out["Abs Rel"] == pytest.approx(errs.mean(), rel=1e-3, abs=1e-5)


def test_bicubic_resize_to_gt_size():
    rng = _rng(6)
    gt = rng.uniform(1, 5, (2, 24, 32))
    pred = rng.uniform(1, 5, (2, 12, 16)).astype(np.float32)
    out = D.depth_metrics(pred, gt, "metric")
    up = np.stack([cv2.resize(f, (32, 24), interpolation=cv2.INTER_CUBIC) for f in pred])
    assert out["Abs Rel"] == pytest.approx(np.mean(np.abs(up - gt) / gt), rel=1e-7)
    same = D.resize_to_gt(up, 24, 32)
    assert np.array_equal(same, up)  # equal size: exact copy


def test_nan_prediction_propagates_and_bad_inputs():
    gt = np.ones((1, 3, 3))
    pred = np.ones((1, 3, 3), dtype=np.float32)
    pred[0, 0, 0] = np.nan
    assert math.isnan(D.depth_metrics(pred, gt, "scale&shift")["Abs Rel"])
    with pytest.raises(ValueError, match="alignment mode"):
        D.depth_metrics(pred, gt, "median")
    with pytest.raises(ValueError, match="frames"):
        D.depth_metrics(pred[:0], gt, "metric")
    empty = D.depth_metrics(np.ones((1, 2, 2), np.float32), np.zeros((1, 2, 2)), "scale")
    assert empty["valid_pixels"] == 0 and empty["Abs Rel"] == 0.0


def test_average_sequences_weights_by_valid_pixels():
    a = {k: 1.0 for k in D.METRIC_KEYS} | {"valid_pixels": 1}
    b = {k: 3.0 for k in D.METRIC_KEYS} | {"valid_pixels": 3}
    avg = D.average_sequences([a, b])
    assert avg["Abs Rel"] == pytest.approx(2.5) and avg["valid_pixels"] == 4
    with pytest.raises(ValueError):
        D.average_sequences([])


def _write_dpt(path, depth):
    with open(path, "wb") as f:
        np.array([D.SINTEL_TAG], np.float32).tofile(f)
        np.array([depth.shape[1], depth.shape[0]], np.int32).tofile(f)
        depth.astype(np.float32).tofile(f)


def test_readers(tmp_path):
    depth = _rng(7).uniform(0.1, 50, (5, 7)).astype(np.float32)
    _write_dpt(tmp_path / "a.dpt", depth)
    got = D.read_sintel_depth(tmp_path / "a.dpt")
    assert got.dtype == np.float32 and np.array_equal(got, depth)
    (tmp_path / "bad.dpt").write_bytes(b"\x00" * 16)
    with pytest.raises(ValueError, match="tag"):
        D.read_sintel_depth(tmp_path / "bad.dpt")
    raw = np.array([[0, 5000], [10000, 256]], dtype=np.uint16)
    Image.fromarray(raw).save(tmp_path / "d.png")
    bonn = D.read_bonn_depth(tmp_path / "d.png")
    assert bonn.dtype == np.float64 and np.array_equal(bonn, [[-1.0, 1.0], [2.0, 256 / 5000]])
    kitti = D.read_kitti_depth(tmp_path / "d.png")
    assert np.array_equal(kitti, [[-1.0, 5000 / 256], [10000 / 256, 1.0]])
    Image.fromarray(np.full((2, 2), 200, np.uint8)).save(tmp_path / "e.png")
    with pytest.raises(ValueError, match="16-bit"):
        D.read_bonn_depth(tmp_path / "e.png")


def _kitti_like_cases(seed=0, n=30000, count=3):
    """Float32 predictions against float64 16-bit/256 GT with a Laplace residual, as in KITTI's video depth."""
    rng = _rng(seed)
    for _ in range(count):
        p = rng.uniform(3, 30, n).astype(np.float32)
        g = (
            np.round((rng.uniform(0.5, 2) * p.astype(np.float64) + rng.uniform(-1, 1) + rng.laplace(0, 1.0, n)) * 256)
            / 256
        )
        keep = g > 0
        yield p[keep], g[keep]


@pytest.mark.slow
def test_scale_and_shift_aligned_prediction_rounds_twice_like_torch():
    """The official `s * p + t` is two torch kernels, each rounded to float32. XLA's CPU backend contracts the
    same expression into one FMA (1 ulp apart on ~28 % of the pixels), which moved the fitted (s, t) by up to
    3.5e-6 relative from torch's after 1000 steps. With both roundings kept, the JAX fit is bit for bit torch's
    on these cases (the one remaining source of difference is the order of torch's float32 gradient sum)."""
    torch = pytest.importorskip("torch")
    for p, g in _kitti_like_cases():
        s_ref, t_ref, steps_ref, _ = _torch_lad_adam(torch, p, g, 1000)
        _, s, t, info = D.align_depth(p, g, np.ones(p.size, bool), "scale&shift")
        assert (info["steps"], s, t) == (steps_ref, s_ref, t_ref)
