"""Known intrinsics against the predicted focal: the trajectory error of ``ttsa3r run --intrinsics`` (alone) and of a
plain run, with the bundled default model on synthetic rooms whose intrinsics and trajectory are exact.

Each room is a held-out synthetic sequence (``synthetic/clips.py``: the bundled ``examples/synthetic_room`` first,
then test seeds ``TEST_SEED_BASE + 2000 + k``, never seen in training), 16 frames at 128x128, written as PNG frames
the way the demo sequence is. Both runs use ``--size 128 --square-ok`` (the model's training resolution: the loader
keeps the frames as they are, so the given K is the model frames' K). The trajectory is read back from the run's
``trajectory_tum.txt`` (the exports: the predicted poses, or with ``--intrinsics`` the poses solved with K) and scored
as the evaluation does (``eval.sequence_metrics.trajectory_errors``, ``eval.pose_metrics.evaluate_poses``: ATE after
the Sim(3) Umeyama alignment, RPE translation / rotation between consecutive frames after it). A third row per room
scores the plain run's poses solved by the same fit ``--intrinsics`` uses (``eval.pose_metrics.solve_pose``) from the
model's own self-view points, i.e. with its predicted focal: the fit's share of the difference. The focal error is the
mean over frames of ``|f - f_true| / f_true`` of the intrinsics the exports carry (``colmap/cameras.txt``: the
model's Weiszfeld focal in a plain run, the given K with ``--intrinsics``).

    python benchmarks/known_intrinsics.py [--rooms 4] [--update ttsa3r]

Prints one row per room and run and the means, as a Markdown table. A few minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ttsa3r_jax.app.cli import enable_compile_cache
from ttsa3r_jax.app.known_cameras import read_trajectory
from ttsa3r_jax.app.options import RunOptions
from ttsa3r_jax.app.run_job import run_job
from ttsa3r_jax.assets import DEFAULT_MODEL, DEMO_SEQUENCE_DIR
from ttsa3r_jax.core.spec import RunSpec
from ttsa3r_jax.eval.pose_metrics import evaluate_poses, solve_pose
from ttsa3r_jax.eval.sequence_metrics import in_first_camera, trajectory_errors
from ttsa3r_jax.provenance import load_model_cached
from ttsa3r_jax.synthetic.clips import DEMO_SEQUENCE, TEST_SEED_BASE, load_demo_sequence, render_clip

SIZE = 128
#: the third row of each room: the plain run's poses solved like --intrinsics does, with the model's own self-view
#: points (its focal), to tell the fit's share of the difference from the given K's
SOLVED = "poses solved, predicted focal"


def cpu_name() -> str:
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def rooms(n: int, folder: Path) -> list[dict]:
    """``n`` rooms: ``{"name", "frames" (folder of PNGs), "c2w" (T,4,4), "k" (3,3)}``; the first is the bundled one."""
    from PIL import Image

    demo = load_demo_sequence(DEMO_SEQUENCE_DIR)
    out = [
        dict(
            name=f"synthetic_room (seed {demo['seed']}, {demo['trajectory']})",
            frames=DEMO_SEQUENCE_DIR,
            c2w=demo["cam_to_world"],
            k=demo["intrinsics"][0],
        )
    ]
    for k in range(n - 1):
        seed = TEST_SEED_BASE + 2000 + k
        clip = render_clip(seed, DEMO_SEQUENCE["num_frames"], (SIZE, SIZE), stride=DEMO_SEQUENCE["stride"])
        d = folder / f"room_{seed}"
        d.mkdir()
        frames = np.clip(np.rint((clip["images"].astype(np.float64) + 1.0) * 127.5), 0, 255).astype(np.uint8)
        for i, frame in enumerate(frames):
            Image.fromarray(frame).save(d / f"frame_{i:03d}.png")
        out.append(
            dict(name=f"seed {seed} ({clip['kind']})", frames=d, c2w=clip["cam_to_world"], k=clip["intrinsics"][0])
        )
    return out


def exported_focals(run: Path) -> np.ndarray:
    """(T, 2) fx, fy of every frame's exported camera (``colmap/images.txt`` with its ``cameras.txt``)."""
    k = read_trajectory(run / "colmap" / "images.txt").intrinsics
    return np.stack([k[:, 0, 0], k[:, 1, 1]], axis=1)


def score(run: Path, room: dict, pred=None) -> dict:
    """The run's scores; ``pred``: other poses than its ``trajectory_tum.txt`` (with the run's focal)."""
    pred = read_trajectory(run / "trajectory_tum.txt").c2w if pred is None else pred
    gt = np.asarray(room["c2w"], np.float64)
    traj = trajectory_errors(pred, gt)
    poses = evaluate_poses(pred, in_first_camera(gt))
    f = exported_focals(run)
    true = np.array([room["k"][0, 0], room["k"][1, 1]], np.float64)
    return dict(
        ate=traj["ate"],
        ate_pct=traj["ate_pct"],
        rpe_trans=poses.rpe_trans,
        rpe_rot=poses.rpe_rot,
        focal_err_pct=100.0 * float(np.mean(np.abs(f - true) / true)),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rooms", type=int, default=4, help="rooms: the bundled one, then held-out test seeds")
    ap.add_argument("--update", default="ttsa3r", help="the state update rule (default: %(default)s)")
    args = ap.parse_args()
    enable_compile_cache()
    model = load_model_cached(DEFAULT_MODEL)
    print(f"machine: {cpu_name()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} (1 min) at the start")
    rows = []
    with tempfile.TemporaryDirectory(prefix="known-intrinsics-") as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        todo = rooms(args.rooms, tmp)
        print(f"{len(todo)} rooms rendered in {time.perf_counter() - t0:.1f} s")
        for r, room in enumerate(todo):
            k = room["k"]
            given = ",".join(repr(float(v)) for v in (k[0, 0], k[1, 1], k[0, 2], k[1, 2]))
            for label, intrinsics in (("predicted focal", None), ("--intrinsics (exact K)", given)):
                opts = RunOptions(
                    spec=RunSpec(update=args.update),
                    size=SIZE,
                    square_ok=True,
                    conf_threshold=1.0,
                    glb=False,
                    previews=False,
                    save_state=False,
                    progress=False,
                    intrinsics=intrinsics,
                )
                out = tmp / f"run_{r}_{'known' if intrinsics else 'plain'}"
                t0 = time.perf_counter()
                run_job(room["frames"], DEFAULT_MODEL, out, opts, model=model, log=lambda _: None)
                seconds = time.perf_counter() - t0
                rows.append(dict(room=room["name"], run=label, seconds=seconds, **score(out, room)))
                print(f"  {room['name']}, {label}: {seconds:.1f} s", flush=True)
                if intrinsics is None:  # what solving the poses does on its own: the same fit, the model's focal
                    with np.load(out / "predictions.npz") as z:
                        solved = solve_pose(
                            z["pts3d_in_self_view"], z["pts3d_in_other_view"], z["conf_self"], z["conf"]
                        )
                    rows.append(dict(room=room["name"], run=SOLVED, seconds=0.0, **score(out, room, solved)))
    print(f"load average {os.getloadavg()[0]:.2f} (1 min) at the end\n")
    print("| room | run | ATE (m) | ATE (% of extent) | RPE trans (m) | RPE rot (deg) | focal error (%) |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['room']} | {row['run']} | {row['ate']:.4f} | {row['ate_pct']:.2f} | {row['rpe_trans']:.4f} | "
            f"{row['rpe_rot']:.3f} | {row['focal_err_pct']:.2f} |"
        )
    for label in dict.fromkeys(r["run"] for r in rows):
        sel = [r for r in rows if r["run"] == label]
        mean = {key: float(np.mean([r[key] for r in sel])) for key in ("ate", "ate_pct", "rpe_trans", "rpe_rot")}
        focal = float(np.mean([r["focal_err_pct"] for r in sel]))
        print(
            f"| mean of {len(sel)} | {label} | {mean['ate']:.4f} | {mean['ate_pct']:.2f} | {mean['rpe_trans']:.4f} | "
            f"{mean['rpe_rot']:.3f} | {focal:.2f} |"
        )


if __name__ == "__main__":
    main()
