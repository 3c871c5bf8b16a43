"""``ttsa3r live`` against ``ttsa3r run`` on the same input and machine: capture-to-display latency, live
throughput, and RSS over a long synthetic stream.

All in one process, every program compiled first (so no number holds a compile):

1. **offline**: ``ttsa3r run`` (``run_job``) on a synthetic video of ``--frames`` frames, warm. Its fps is frames /
   the seconds of its frame loop: reading and preprocessing the frames, the model, and the run writer's per-chunk
   files (the per-frame PNGs, arrays, point cloud), from the call until the writer starts the whole-sequence
   exports (its "writing exports" line), which the live run does once at the end too. That is what ``ttsa3r run``
   achieves with the same outputs written; the model time alone (``RunResult.fps``) is printed beside it.
2. **live throughput**: ``ttsa3r live`` on the same video, read as fast as it decodes (``--keep-all``, not paced),
   without sinks and with the live viewer attached (viser, a websocket client connected); fps = frames / (first
   frame read .. last frame shown). The overhead is ``1 - live fps / offline fps`` (goal: <= 10 %). Offline and
   live alternate ``--repeats`` times; medians are printed, with the live run's time split (model, writer, sinks).
3. **latency**: the same video played at ``--latency-fps`` (default: 80 % of the offline fps, so the model keeps up),
   newest frames winning; the capture-to-display latency per frame (median, p95), from run_info.json.
4. **RSS**: a stream of ``--long`` frames (a video, not paced, ``--keep-all``, viewer attached, the run's
   ``--max-points`` ``--long-max-points``); the process RSS after every chunk, printed at 10 %, 25 %, 50 %, 75 % and
   100 % of the stream with the slope over the second half.

``python benchmarks/live_latency.py [--checkpoint P] [--size 128] [--frames 48] [--long 2000] [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ttsa3r_jax.app.live.session import Controls, LiveOptions, live_job
from ttsa3r_jax.app.live.viewer import LiveViewer
from ttsa3r_jax.app.options import RunOptions
from ttsa3r_jax.app.run_job import run_job
from ttsa3r_jax.provenance import load_model_cached

ROOT = Path(__file__).resolve().parent.parent


def cpu_name() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def make_video(path: Path, n: int, fps: float, wh=(128, 96)) -> Path:
    """A synthetic clip: the example photos, panned so consecutive frames differ."""
    photos = sorted((ROOT / "ttsa3r_jax" / "examples").glob("*.jpg"))
    base = [cv2.imread(str(p)) for p in photos]
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, wh)
    for i in range(n):
        img = base[(i // 8) % len(base)]
        h0, w0 = img.shape[:2]
        x = int((i % 8) / 8 * w0 * 0.2)
        w.write(cv2.resize(img[:, x : x + int(w0 * 0.8)], wh, interpolation=cv2.INTER_AREA))
    w.release()
    return path


class _Client:
    """A websocket client of the viewer (so that the server really sends every update)."""

    def __init__(self, url: str):
        import threading

        import viser
        import websockets.sync.client

        self.ws = websockets.sync.client.connect(
            url.replace("http://", "ws://"), subprotocols=[f"viser-v{viser.__version__}"], max_size=None
        )
        self.bytes = 0
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        try:
            for raw in self.ws:
                self.bytes += len(raw)
        except Exception:
            pass

    def close(self):
        self.ws.close()


class _RSS:
    def __init__(self):
        self.samples: list[tuple[int, float]] = []

    def add_chunk(self, pred, chunk, first):
        self.samples.append((first + len(chunk), rss_mb()))

    def status(self, st):
        pass

    def close(self):
        pass


def _live(video, ckpt, out, opts, live, model, *, viewer_points=300_000, extra=()):
    controls = Controls()
    viewer = LiveViewer(
        controls, port=0, stride=opts.stride, conf_threshold=opts.conf_threshold, max_points=viewer_points
    )
    client = _Client(viewer.url)
    try:
        t0 = time.perf_counter()
        res = live_job(
            video, ckpt, out, opts, live, model=model, log=lambda m: None, sinks=(viewer, *extra), controls=controls
        )
        wall = time.perf_counter() - t0
    finally:
        client.close()
        viewer.close()
    info = json.loads((Path(out) / "run_info.json").read_text())
    return res, info, wall, viewer


def _offline(video, ckpt, out, opts, model) -> tuple[float, float]:
    """``ttsa3r run``: (fps of its frame loop, fps of model time)."""
    marks = {}

    def log(msg):
        if msg.startswith("writing exports"):
            marks["loop_end"] = time.perf_counter()

    t0 = time.perf_counter()
    res = run_job(video, ckpt, out, opts, model=model, log=log)
    return res.num_frames / (marks["loop_end"] - t0), res.fps


def _load() -> str:
    with open("/proc/loadavg") as f:
        return " ".join(f.read().split()[:3])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--checkpoint", default=str(ROOT / "ttsa3r_jax" / "examples" / "default_model" / "cut3r_small_synthetic.pth")
    )
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--chunk-size", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--long", type=int, default=2000, help="frames of the RSS stream (0: skip)")
    ap.add_argument(
        "--long-max-points",
        type=int,
        default=100_000,
        help="the RSS stream's --max-points (the PLY's sample, bounded at twice this while it streams)",
    )
    ap.add_argument("--latency-fps", type=float, default=None)
    args = ap.parse_args()

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout
    loads = [_load()]
    model = load_model_cached(args.checkpoint)
    opts = RunOptions(
        size=args.size, chunk_size=args.chunk_size, glb=False, previews=False, progress=False, save_state=False
    )
    fast = LiveOptions(keep_all=True, pace=False)
    with tempfile.TemporaryDirectory(prefix="ttsa3r-live-bench-") as tmp:
        tmp = Path(tmp)
        video = make_video(tmp / "clip.avi", args.frames, 30.0)
        run_job(video, args.checkpoint, tmp / "warm", opts, model=model, log=lambda m: None)  # compiles
        _live(video, args.checkpoint, tmp / "live_warm", opts, fast, model)
        rows = {"run": [], "run_model": [], "live": [], "live_viewer": []}
        splits = []
        for r in range(args.repeats):  # alternated, so that a change of the machine's load hits both
            loop_fps, model_fps = _offline(video, args.checkpoint, tmp / f"offline{r}", opts, model)
            rows["run"].append(loop_fps)
            rows["run_model"].append(model_fps)
            res = live_job(video, args.checkpoint, tmp / f"bare{r}", opts, fast, model=model, log=lambda m: None)
            info = json.loads((tmp / f"bare{r}" / "run_info.json").read_text())
            rows["live"].append(res.num_frames / info["live"]["stream_seconds"])
            res_l, info, _, _ = _live(video, args.checkpoint, tmp / f"live{r}", opts, fast, model)
            rows["live_viewer"].append(res_l.num_frames / info["live"]["stream_seconds"])
            splits.append(info["live"]["seconds"] | {"stream": info["live"]["stream_seconds"]})
            loads.append(_load())
        med = {k: float(np.median(v)) for k, v in rows.items()}
        split = {k: float(np.median([s[k] for s in splits])) for k in splits[0]}
        # latency at a source rate the model keeps up with
        fps_src = args.latency_fps or max(1.0, round(0.8 * med["run"], 1))
        paced = make_video(tmp / "paced.avi", args.frames, fps_src)
        _, info_p, _, _ = _live(paced, args.checkpoint, tmp / "paced", opts, LiveOptions(), model)
        lat = info_p["live"]["capture_to_display_latency_s"]
        loads.append(_load())
        print(
            f"machine: {cpu_name()}, {os.cpu_count()} CPUs; jax {__import__('jax').__version__} "
            f"({__import__('jax').default_backend()}); commit {commit.strip()}"
        )
        print(
            f"input: {args.frames} frames of 128x96 at --size {args.size}, chunk {args.chunk_size}, {args.checkpoint}; "
            f"medians of {args.repeats} alternated runs (fps: "
            + "; ".join(f"{k} " + " ".join(f"{x:.1f}" for x in v) for k, v in rows.items())
            + ")"
        )
        print(f"offline ttsa3r run: {med['run']:.2f} fps (frame loop: read, model, run writer; warm)")
        print(f"offline ttsa3r run, model time alone: {med['run_model']:.2f} fps")
        for key, what in (("live", "no sinks"), ("live_viewer", "viewer + client")):
            paired = np.median(np.asarray(rows[key]) / np.asarray(rows["run"]))  # each live run / the run before it
            print(
                f"live (not paced, --keep-all, {what}): {med[key]:.2f} fps; overhead "
                f"{100 * (1 - med[key] / med['run']):+.1f} % of the offline run's fps "
                f"(median of the paired ratios: {100 * (1 - paired):+.1f} %), "
                f"{100 * (1 - med[key] / med['run_model']):+.1f} % of its model-time fps"
            )
        print(
            "live with the viewer, where the time went (s, medians; writer and sinks overlap the model): "
            + ", ".join(f"{k} {v:.3f}" for k, v in split.items())
        )
        print(
            f"live at {fps_src:g} fps (newest wins): capture-to-display latency "
            f"median {lat['median'] * 1000:.0f} ms, "
            f"p95 {lat['p95'] * 1000:.0f} ms, {info_p['live']['frames_dropped']} of "
            f"{info_p['live']['frames_read']} frames dropped"
        )
        if args.long:
            long_video = make_video(tmp / "long.avi", args.long, 30.0)
            rss = _RSS()
            _, info_r, wall_r, viewer = _live(
                long_video,
                args.checkpoint,
                tmp / "long",
                dataclasses.replace(opts, max_points=args.long_max_points),
                fast,
                model,
                viewer_points=100_000,
                extra=(rss,),
            )
            loads.append(_load())
            s = rss.samples
            pick = lambda q: s[min(len(s) - 1, int(q * len(s)))]  # noqa: E731
            half = s[len(s) // 2 :]
            frames = np.array([f for f, _ in half], float)
            mb = np.array([m for _, m in half])
            slope = np.polyfit(frames, mb, 1)[0] * 1000 if len(half) > 2 else float("nan")
            print(
                f"RSS over {args.long} frames ({len(s)} chunks, --max-points {args.long_max_points:,}, "
                f"viewer budget 100,000 points, "
                f"{viewer.num_points:,} held at the end, {len(viewer.chunks)} point-cloud nodes): "
                + ", ".join(f"{f} frames {m:.0f} MB" for f, m in (pick(0.1), pick(0.25), pick(0.5), pick(0.75), s[-1]))
                + f"; slope over the second half {slope:+.2f} MB per 1000 frames"
            )
        print("load average (1, 5, 15 min) while measuring: " + "; ".join(loads))


if __name__ == "__main__":
    main()
