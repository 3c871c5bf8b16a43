"""Clips of synthetic sequences as training and evaluation read them, the seed ranges that keep them apart, and
the bundled demo sequence (``examples/synthetic_room``: PNG frames + ``ground_truth.npz``, what ``ttsa3r demo``
scores), which is one held-out clip.

Regenerate the demo sequence with ``python -m ttsa3r_jax.training.evaluate --write-demo-sequence [DIR]``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..assets import DEMO_SEQUENCE_DIR, GROUND_TRUTH_NAME
from .render import intrinsics_for, make_sequence, render_views

VAL_SEED_BASE = 1_000_000  # training sequences use seeds below this; held-out ones start here
TEST_SEED_BASE = VAL_SEED_BASE + 500_000  # never seen in training nor used for validation during training

#: how ``examples/synthetic_room`` is rendered: ``render_clip(seed, num_frames, size, stride, trajectory=...)``
DEMO_SEQUENCE = dict(seed=TEST_SEED_BASE + 1001, num_frames=16, size=(128, 128), stride=2, trajectory="walk")


def render_clip(seed: int, clip_len: int, size, stride: int = 1, start: int = 0, trajectory=None) -> dict:
    """Views ``start, start + stride, ...`` of synthetic sequence ``seed`` (only those frames are rendered):
    ``images`` (T,H,W,3) float32 in [-1, 1], ``depth`` (T,H,W), ``cam_to_world`` (T,4,4), ``intrinsics`` (T,3,3)
    (float32) and the trajectory ``kind``."""
    n = start + stride * (clip_len - 1) + 1
    scene, c2w, fov, kind = make_sequence(seed, n, trajectory)
    c2w = c2w[start::stride][:clip_len]
    K = np.broadcast_to(intrinsics_for(fov, *size), (clip_len, 3, 3))
    images, depth = render_views(scene, c2w, K, size)
    return dict(
        images=(images * 2.0 - 1.0).astype(np.float32),
        depth=depth.astype(np.float32),
        cam_to_world=c2w.astype(np.float32),
        intrinsics=np.array(K, np.float32),
        kind=kind,
    )


def _frame_file(i: int) -> str:
    return f"frame_{i:03d}.png"


def render_demo_sequence() -> dict:
    """The demo sequence rendered afresh: ``images`` (T,H,W,3) float32 in [-1, 1], ``frames`` (T,H,W,3) uint8
    (what the PNGs hold: ``round((image + 1) * 127.5)``), ``depth``, ``cam_to_world``, ``intrinsics`` (float32),
    ``seed``, ``trajectory``, ``stride``."""
    d = DEMO_SEQUENCE
    seq = render_clip(d["seed"], d["num_frames"], d["size"], stride=d["stride"], trajectory=d["trajectory"])
    frames = np.clip(np.rint((seq["images"].astype(np.float64) + 1.0) * 127.5), 0, 255).astype(np.uint8)
    return dict(seq, frames=frames, seed=d["seed"], trajectory=d["trajectory"], stride=d["stride"])


def write_demo_sequence(dst=DEMO_SEQUENCE_DIR) -> Path:
    """Write the demo sequence into ``dst``: ``frame_000.png`` ... (RGB, 8 bit) and ``ground_truth.npz``
    (compressed: ``depth`` (T,H,W) metres along the camera z, ``cam_to_world`` (T,4,4) OpenCV axes,
    ``intrinsics`` (T,3,3), ``seed``, ``trajectory``, ``stride``). Other files in ``dst`` (its README) are kept;
    stale frames are removed. Deterministic: the same seed gives the same pixels and arrays."""
    from PIL import Image

    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    seq = render_demo_sequence()
    for old in dst.glob("frame_*.png"):
        old.unlink()
    for i, frame in enumerate(seq["frames"]):
        Image.fromarray(frame).save(dst / _frame_file(i), optimize=True)
    np.savez_compressed(
        dst / GROUND_TRUTH_NAME,
        depth=seq["depth"],
        cam_to_world=seq["cam_to_world"],
        intrinsics=seq["intrinsics"],
        seed=np.int64(seq["seed"]),
        trajectory=np.array(seq["trajectory"]),
        stride=np.int64(seq["stride"]),
    )
    return dst


def load_demo_sequence(src=DEMO_SEQUENCE_DIR) -> dict:
    """The bundled demo sequence: ``frames`` (T,H,W,3) uint8 from the PNGs, ``images`` in [-1, 1] (the model
    input, ``(u8 / 255 - 0.5) / 0.5``), ``frame_files`` and the arrays of ``ground_truth.npz``."""
    from PIL import Image

    src = Path(src)
    files = sorted(src.glob("frame_*.png"))
    if not files or not (src / GROUND_TRUTH_NAME).is_file():
        raise FileNotFoundError(f"no demo sequence in {src} (expected frame_*.png and {GROUND_TRUTH_NAME})")
    frames = np.stack([np.asarray(Image.open(f).convert("RGB")) for f in files])
    with np.load(src / GROUND_TRUTH_NAME) as z:
        gt = {k: z[k] for k in z.files}
    out = dict(
        frames=frames,
        images=(frames.astype(np.float32) / np.float32(255.0) - np.float32(0.5)) / np.float32(0.5),
        frame_files=files,
        depth=gt["depth"],
        cam_to_world=gt["cam_to_world"],
        intrinsics=gt["intrinsics"],
        seed=int(gt["seed"]),
        trajectory=str(gt["trajectory"]),
        stride=int(gt["stride"]),
    )
    if out["depth"].shape != frames.shape[:3]:
        raise ValueError(f"{src}: depth {out['depth'].shape} does not match the frames {frames.shape[:3]}")
    return out
