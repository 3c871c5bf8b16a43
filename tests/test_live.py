"""``ttsa3r live``: fake live sources (a video played at its fps, a folder a thread fills, an HTTP MJPEG stream on
127.0.0.1 read through OpenCV) give the run folder ``ttsa3r run`` writes on the same frames; Ctrl-C mid-stream
leaves the complete folder of the frames seen, a second Ctrl-C nothing; the live viewer's client sees frusta and
points grow chunk by chunk within the point budget; known cameras (--poses) give the folder of ttsa3r run with
them; Rerun live (--rerun-connect to ``rerun --port P --save FILE``, --rerun-serve read by ``rerun URL --save
FILE``) delivers each chunk as it is shown with the entities and values of the --rerun recording; the writer's
thread keeps the order and raises its errors; the run writer, the viewer and the latency record stay bounded.

Frames are 64x48 (the tiny checkpoint at --size 64 keeps them as they are: no resize, no crop), so the frames a
live run recorded (its images/) are exactly the model's inputs. The runs compared push one frame at a time
(``--chunk-size 1``): a live run pushes what has arrived, and where two runs split the stream into other pushes,
``cam_to_world`` can differ in the last float32 bit (the pose chain is composed per push); every other array is
the same whatever the split.
"""

from __future__ import annotations

import http.server
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import FIXTURES
from run_folders import folder_digest

from ttsa3r_jax.app.cli import main
from ttsa3r_jax.app.run_writer import is_run_output

TINY = FIXTURES / "tiny_dpt.pth"
EXAMPLES = Path(__file__).resolve().parent.parent / "ttsa3r_jax" / "examples"
N = 6
COMMON = ["--checkpoint", str(TINY), "--size", "64", "--no-glb", "--no-previews", "--quiet"]
ONE = ["--chunk-size", "1"]  # the same pushes in the live run and ttsa3r run
#: run_info fields of a live run that a 'ttsa3r run' folder has not, or has other values of
LIVE_INFO = ("live", "command", "input_description", "input", "input_kind", "source_fps")


def _frames(n: int = N) -> list[np.ndarray]:
    """n BGR frames of 64x48 (example photos)."""
    files = sorted(EXAMPLES.glob("*.jpg"))
    return [
        cv2.resize(cv2.imread(str(files[i % len(files)])), (64, 48), interpolation=cv2.INTER_AREA) for i in range(n)
    ]


def _same_run(live_dir: Path, run_dir: Path, ignore_npz=(), ignore_files=()) -> None:
    """Every file equal, digest for digest; run_info equal but for the live fields (and the measured ones)."""
    a, b = folder_digest(live_dir), folder_digest(run_dir)
    skip = ("run_info.json", "predictions.npz", *ignore_files)
    differ = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k) and k not in skip)
    assert not differ, differ
    la, lb = (json.loads((d / "run_info.json").read_text()) for d in (live_dir, run_dir))
    drop = ("timing", "created_unix", "source_frames") + LIVE_INFO
    assert {k: v for k, v in la.items() if k not in drop} == {k: v for k, v in lb.items() if k not in drop}
    with np.load(live_dir / "predictions.npz") as za, np.load(run_dir / "predictions.npz") as zb:
        assert za.files == zb.files
        for k in za.files:
            if k not in ignore_npz:
                np.testing.assert_array_equal(za[k], zb[k], err_msg=k)


def _live_info(out: Path) -> dict:
    return json.loads((out / "run_info.json").read_text())["live"]


# ---------------------------------------------------------------------------------------------------------------------
# fake live sources against ttsa3r run
# ---------------------------------------------------------------------------------------------------------------------


def test_video_played_at_its_fps_equals_run(tmp_path):
    fps = 20.0
    video = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), fps, (64, 48))
    for f in _frames():
        w.write(f)
    w.release()
    live, run = tmp_path / "live", tmp_path / "run"
    assert main(["live", str(video), "--out", str(live), "--keep-all", *ONE, *COMMON]) == 0
    assert main(["run", str(video), "--out", str(run), *ONE, *COMMON]) == 0
    info = _live_info(live)
    assert info["ended"] == "end of file" and info["frames_read"] == N and info["frames_dropped"] == 0
    assert info["source_fps_measured"] <= fps * 1.25  # played at its frame rate, not as fast as it decodes
    assert info["capture_to_display_latency_s"]["count"] == N
    _same_run(live, run)


def test_folder_filled_by_a_thread_followed(tmp_path):
    folder, live, run = tmp_path / "incoming", tmp_path / "live", tmp_path / "run"
    folder.mkdir()

    def fill():
        for i, f in enumerate(_frames()):
            time.sleep(0.15)
            tmp = folder / f"frame_{i:03d}.part"  # written whole, then renamed into the watched name
            cv2.imwrite(str(tmp) + ".png", f)
            os.replace(str(tmp) + ".png", folder / f"frame_{i:03d}.png")

    filler = threading.Thread(target=fill)
    filler.start()
    args = ["live", str(folder), "--follow", "--max-frames", str(N), "--keep-all", "--out", str(live), *ONE, *COMMON]
    try:
        assert main(args) == 0
    finally:
        filler.join()
    info = _live_info(live)
    assert info["ended"] == "max_frames" and info["frames_dropped"] == 0
    assert main(["run", str(folder), "--out", str(run), "--max-frames", str(N), *ONE, *COMMON]) == 0
    _same_run(live, run)


class _MJPEG(http.server.BaseHTTPRequestHandler):
    frames: list[bytes] = []
    fps = 20.0

    def do_GET(self):  # noqa: N802
        self.send_response(200)
        self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
        self.end_headers()
        for jpg in self.frames:
            self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\n")
            self.wfile.write(f"Content-Length: {len(jpg)}\r\n\r\n".encode() + jpg + b"\r\n")
            self.wfile.flush()
            time.sleep(1.0 / self.fps)

    def log_message(self, *args):
        pass


def test_http_mjpeg_stream_read_through_opencv(tmp_path):
    _MJPEG.frames = [cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes() for f in _frames()]
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _MJPEG)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{server.server_address[1]}/stream.mjpg"
    live, run = tmp_path / "live", tmp_path / "run"
    try:
        assert main(["live", url, "--out", str(live), "--keep-all", *ONE, *COMMON]) == 0
    finally:
        server.shutdown()
    info = _live_info(live)
    assert info["source_kind"] == "stream" and info["ended"] == "stream ended"
    assert info["frames_read"] == N and info["frames_dropped"] == 0
    # the same frames through ttsa3r run: those the stream delivered, as the live run recorded them
    assert main(["run", str(live / "images"), "--out", str(run), *ONE, *COMMON]) == 0
    # the stream's frames are named URL#i and stamped in seconds of the stream (the summary's title, the TUM times)
    _same_run(live, run, ignore_npz=("source_index", "timestamp"), ignore_files=("summary.png", "trajectory_tum.txt"))


def test_newest_frames_win_when_the_model_is_slower(tmp_path):
    """A video played at 200 fps outruns the model: frames are dropped and counted, the written ones are the
    newest of each wait, in order, and their predictions are those of ttsa3r run on exactly those frames."""
    video = tmp_path / "fast.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 200.0, (64, 48))
    for f in _frames(60):
        w.write(f)
    w.release()
    live = tmp_path / "live"
    assert main(["live", str(video), "--out", str(live), "--chunk-size", "2", *COMMON]) == 0
    info, got = _live_info(live), json.loads((live / "run_info.json").read_text())
    with np.load(live / "predictions.npz") as z:
        idx = z["source_index"]
    assert info["frames_read"] == 60 and info["frames_dropped"] > 0
    assert len(idx) + info["frames_dropped"] + info["frames_unprocessed"] == 60
    assert got["frames"] == len(idx) and np.all(np.diff(idx) > 0)


def test_unopenable_source_and_live_only_options_fail_cleanly(tmp_path, capfd):
    out = tmp_path / "out"
    assert main(["live", "rtsp://127.0.0.1:1/none", "--out", str(out), *COMMON]) == 2
    assert "cannot open stream" in capfd.readouterr().err
    # a camera that is not there (none on a CI machine): one line, without OpenCV's own warnings on stderr
    assert main(["live", "7", "--out", str(out), *COMMON]) == 2
    err = capfd.readouterr().err
    assert err.strip().splitlines() == ["ttsa3r: error: cannot open camera 7: OpenCV cannot read it"], err
    assert main(["live", str(tmp_path / "missing.mp4"), "--out", str(out), *COMMON]) == 2
    assert "live source not found" in capfd.readouterr().err
    assert main(["live", str(tmp_path), "--revisit", "2", "--out", str(out), *COMMON]) == 2
    assert "seen once" in capfd.readouterr().err
    assert not out.exists() and not list(tmp_path.glob(".out.partial-*"))


# ---------------------------------------------------------------------------------------------------------------------
# Ctrl-C
# ---------------------------------------------------------------------------------------------------------------------


def _start_cli(folder: Path, out: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "ttsa3r_jax", "live", str(folder), "--follow", "--out", str(out), "--chunk-size", "2"]
    cmd += [a for a in COMMON if a != "--quiet"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env)


def _wait_for(proc: subprocess.Popen, text: str, timeout: float = 240) -> list[str]:
    lines, start = [], time.monotonic()
    while time.monotonic() - start < timeout:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if text in line:
            return lines
    raise AssertionError(f"no {text!r} in: {''.join(lines)}")


@pytest.mark.slow  # two CLI processes, each loading jax and compiling (~30-60 s)
def test_sigint_mid_stream_writes_the_frames_seen_and_a_second_aborts(tmp_path):
    folder = tmp_path / "incoming"
    folder.mkdir()
    for i, f in enumerate(_frames(4)):
        cv2.imwrite(str(folder / f"frame_{i:03d}.png"), f)
    out = tmp_path / "out"
    proc = _start_cli(folder, out)
    _wait_for(proc, "frames ")  # a chunk is written; the folder is followed, so the stream never ends alone
    proc.send_signal(signal.SIGINT)
    rest = proc.communicate(timeout=240)[1]
    assert proc.returncode == 0, rest
    info = json.loads((out / "run_info.json").read_text())
    assert is_run_output(out) and info["live"]["ended"] == "interrupted"
    n = info["frames"]  # the frames processed before Ctrl-C: those are the folder's
    assert 1 <= n <= 4 and n == len(list((out / "images").iterdir()))
    assert n + info["live"]["frames_unprocessed"] + info["live"]["frames_dropped"] == info["live"]["frames_read"]
    with np.load(out / "predictions.npz") as z:
        assert len(z["depth"]) == n

    out2 = tmp_path / "out2"
    proc = _start_cli(folder, out2)
    _wait_for(proc, "frames ")
    proc.send_signal(signal.SIGINT)
    _wait_for(proc, "stopping")  # the first Ctrl-C is being handled: the folder is being written
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=240)
    assert proc.returncode == 130
    assert not out2.exists() and not list(tmp_path.glob(".out2.partial-*"))


# ---------------------------------------------------------------------------------------------------------------------
# the live viewer
# ---------------------------------------------------------------------------------------------------------------------


class _ViserClient:
    """A websocket client of a viser server that decodes what it is sent: the scene nodes created (name -> message
    type) and each point cloud's number of points."""

    def __init__(self, url: str):
        import msgspec
        import viser
        import websockets.sync.client
        import zstandard

        self.nodes: dict[str, str] = {}
        self.points: dict[str, int] = {}
        self.removed: set[str] = set()
        self._lock = threading.Lock()
        self._ws = websockets.sync.client.connect(
            url.replace("http://", "ws://"), subprotocols=[f"viser-v{viser.__version__}"], max_size=None
        )
        self._msgpack, self._zstd = msgspec.msgpack, zstandard.ZstdDecompressor()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            for raw in self._ws:
                size, csize = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
                body = self._msgpack.decode(self._zstd.decompress(raw[16 : 16 + csize], max_output_size=size))
                lengths = body.get("binaryBufferLengths", ())
                for m in body["messages"]:
                    kind, name = m.get("type", ""), m.get("name")
                    if not (isinstance(name, str) and name.startswith("/live/")):
                        continue
                    with self._lock:
                        if kind == "RemoveSceneNodeMessage":
                            self.nodes.pop(name, None)
                        elif "props" in m and not m.get("virtual"):  # a node created (or made anew)
                            self.nodes[name] = kind
                        fields = m.get("props") if "props" in m else m.get("updates")
                        colors = fields.get("colors") if isinstance(fields, dict) else None
                        if isinstance(colors, dict) and "__binary_index" in colors:  # (N, 3) uint8
                            self.points[name] = lengths[colors["__binary_index"]] // 3
        except Exception:
            pass

    def snapshot(self) -> tuple[dict, dict]:
        with self._lock:
            return dict(self.nodes), dict(self.points)

    def close(self) -> None:
        self._ws.close()


def test_viewer_client_sees_frusta_and_points_grow_chunk_by_chunk(tmp_path):
    pytest.importorskip("viser", reason="the viewer extra (viser) is not installed")
    from ttsa3r_jax.app.live.session import Controls, LiveOptions, live_job
    from ttsa3r_jax.app.live.viewer import LiveViewer
    from ttsa3r_jax.app.options import RunOptions

    video = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (64, 48))
    for f in _frames():
        w.write(f)
    w.release()
    controls = Controls()
    viewer = LiveViewer(controls, port=0, stride=1, conf_threshold=1.0, max_frusta=4)
    small = LiveViewer(controls, port=0, stride=1, conf_threshold=1.0, max_points=2000)
    client = _ViserClient(viewer.url)
    seen, budget = [], []

    class Watch:  # after each chunk: what the client has been sent (its frusta: the viewer's, this chunk's last)
        def add_chunk(self, pred, chunk, first):
            last = f"/live/cameras/frame_{first + len(chunk) - 1:06d}"
            want = {f"/live/cameras/frame_{i:06d}" for i in viewer.frusta}
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                nodes = client.snapshot()[0]
                if last in nodes and {n for n, k in nodes.items() if k == "CameraFrustumMessage"} == want:
                    break
                time.sleep(0.02)
            nodes, points = client.snapshot()
            seen.append(
                (
                    sorted(n for n, k in nodes.items() if k == "CameraFrustumMessage"),
                    sum(v for n, v in points.items() if n in nodes),
                    sum(1 for k in nodes.values() if k == "PointCloudMessage"),
                )
            )
            budget.append(small.num_points)

        def status(self, st):
            pass

    try:
        opts = RunOptions(size=64, chunk_size=2, stride=1, glb=False, previews=False, progress=False)
        live_job(
            video,
            TINY,
            tmp_path / "out",
            opts,
            LiveOptions(keep_all=True),
            log=lambda m: None,
            sinks=(viewer, small, Watch()),
            controls=controls,
        )
    finally:
        client.close()
        viewer.close()
        small.close()
    # chunks hold what had arrived (a paced video: 1 or 2 frames each); after each, the client has been sent it
    assert len(seen) >= 3 and sum(1 for _ in seen) == len(budget)
    frusta = [len(f) for f, _, _ in seen]
    assert frusta[0] >= 1 and max(frusta) <= 4 and seen[-1][0][-1] == f"/live/cameras/frame_{N - 1:06d}"
    assert all(b >= a or a == 4 or b >= 2 for a, b in zip(frusta, frusta[1:])), frusta  # grows, then thinned
    assert [c for _, _, c in seen] == list(range(1, len(seen) + 1))  # one point-cloud node per chunk
    assert all(b > a for a, b in zip([p for _, p, _ in seen], [p for _, p, _ in seen][1:]))  # points grow
    assert max(budget) <= 2000 and budget[-1] > 0  # the point budget holds (older chunks thinned)


# ---------------------------------------------------------------------------------------------------------------------
# known cameras
# ---------------------------------------------------------------------------------------------------------------------


def _video(path: Path, fps: float = 20.0, n: int = N) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (64, 48))
    for f in _frames(n):
        w.write(f)
    w.release()
    return path


def test_known_cameras_live_equals_run(tmp_path):
    """--poses (a TUM trajectory, matched by order) and --intrinsics: the live run of a video played at its fps
    gives the folder ttsa3r run gives with them (the ray maps reach the model: the depth differs from a run
    without them), and state/cameras.json records the input's world."""
    from ttsa3r_jax.app.exports import write_tum

    video = _video(tmp_path / "clip.avi")
    c2w = np.tile(np.eye(4), (N, 1, 1))
    c2w[:, 0, 3] = 0.3 + 0.05 * np.arange(N)  # the first pose is not the identity: re-expressed relative to it
    c2w[:, 2, 3] = 0.02 * np.arange(N)
    traj = tmp_path / "traj.txt"
    write_tum(traj, c2w)
    cams = ["--poses", str(traj), "--intrinsics", "50,50,32,24"]
    live, run, plain = tmp_path / "live", tmp_path / "run", tmp_path / "plain"
    assert main(["live", str(video), "--out", str(live), "--keep-all", *cams, *ONE, *COMMON]) == 0
    assert main(["run", str(video), "--out", str(run), *cams, *ONE, *COMMON]) == 0
    assert _live_info(live)["frames_dropped"] == 0
    _same_run(live, run)
    assert main(["run", str(video), "--out", str(plain), *ONE, *COMMON]) == 0
    with np.load(live / "predictions.npz") as a, np.load(plain / "predictions.npz") as b:
        assert np.abs(a["depth"] - b["depth"]).max() > 1e-6
    meta = json.loads((live / "state" / "cameras.json").read_text())
    np.testing.assert_allclose(np.asarray(meta["input_to_run"]) @ c2w[0], np.eye(4), atol=1e-9)


def test_known_cameras_a_short_trajectory_fails_cleanly(tmp_path, capsys):
    from ttsa3r_jax.app.exports import write_tum

    video = _video(tmp_path / "clip.avi")
    traj = tmp_path / "traj.txt"
    write_tum(traj, np.tile(np.eye(4), (3, 1, 1)))  # 3 poses for 6 frames: the 4th frame has none
    out = tmp_path / "out"
    args = ["live", str(video), "--out", str(out), "--keep-all", "--poses", str(traj), "--intrinsics", "50,50,32,24"]
    assert main([*args, *ONE, *COMMON]) == 2
    assert "more frames than the 3 poses" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob(".out.partial-*"))


# ---------------------------------------------------------------------------------------------------------------------
# the model loop and the writer's thread; bounded memory
# ---------------------------------------------------------------------------------------------------------------------


def test_chunk_worker_keeps_the_order_propagates_errors_and_aborts():
    from ttsa3r_jax.app.live.pipeline import ChunkWorker

    done = []
    with ChunkWorker(lambda i: (time.sleep(0.002), done.append(i)), depth=2) as w:
        for i in range(20):
            w.put(i)
        w.drain()
    assert done == list(range(20))

    def fail(i):
        if i == 3:
            raise OSError("disk full")
        done.append(i)

    done.clear()
    with pytest.raises(OSError, match="disk full"):
        with ChunkWorker(fail, depth=2) as w:
            for i in range(50):
                w.put(i)
            w.drain()
    assert done == [0, 1, 2]  # nothing after the failed item

    done.clear()
    started, gate = threading.Event(), threading.Event()
    w = ChunkWorker(lambda i: (started.set(), gate.wait(5), done.append(i)), depth=2)
    w.put(0)
    assert started.wait(5)
    w.put(1)
    threading.Timer(0.2, gate.set).start()
    w.abort()  # item 0, being handled, finishes (abort waits for it); item 1, waiting, is dropped
    assert done == [0] and not w.running


def test_latency_sample_is_bounded_and_exact_while_small():
    from ttsa3r_jax.app.live.pipeline import LatencySample

    values = np.random.default_rng(0).exponential(0.2, 5000)
    small = LatencySample(cap=10_000)
    for v in values:
        small.add(v)
    s = small.summary()
    assert s["count"] == 5000 and s["median"] == round(float(np.median(values)), 4)
    assert s["p95"] == round(float(np.percentile(values, 95)), 4) and s["max"] == round(float(values.max()), 4)
    big = LatencySample(cap=1000)
    for v in np.concatenate([values] * 10):
        big.add(v)
    s = big.summary()
    assert big.values.shape == (1000,) and s["count"] == 50_000 and s["max"] == round(float(values.max()), 4)
    assert abs(s["median"] - np.median(values)) < 0.03  # a uniform sample of the stream


def _fake_chunk(first: int, n: int, h: int = 48, w: int = 64):
    from ttsa3r_jax.app.video import FrameChunk

    rng = np.random.default_rng(first)
    c2w = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
    c2w[:, 0, 3] = 0.01 * np.arange(first, first + n)
    depth = rng.uniform(1.0, 2.0, (n, h, w)).astype(np.float32)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    pts = np.stack([(xs - w / 2) / 50 * depth, (ys - h / 2) / 50 * depth, depth], axis=-1)
    k = np.array([[50, 0, w / 2], [0, 50, h / 2], [0, 0, 1]], np.float32)
    pred = {
        "depth": depth,
        "pts3d_in_self_view": pts.astype(np.float32),
        "conf_self": rng.uniform(1.0, 3.0, (n, h, w)).astype(np.float32),
        "focal": np.full(n, 50.0, np.float32),
        "intrinsics": np.tile(k, (n, 1, 1)),
        "cam_to_world": c2w,
        "update_rate": rng.uniform(0.0, 1.0, (n, 16)).astype(np.float32),
    }
    rgb = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    chunk = FrameChunk(
        images=(rgb / 127.5 - 1.0).astype(np.float32),
        rgb=rgb,
        indices=np.arange(first, first + n),
        names=[f"f{i}" for i in range(first, first + n)],
        timestamps=np.arange(first, first + n, dtype=np.float64),
    )
    return pred, chunk


def test_run_writer_memory_does_not_grow_with_the_frames(tmp_path):
    """The run writer keeps no per-frame arrays in memory (poses, thumbnails: raw files): what it allocates per
    frame past the point cloud's budget is its name and statistics, far below one 64x48 thumbnail pair (21 KB)."""
    import tracemalloc

    from ttsa3r_jax.app.options import RunOptions
    from ttsa3r_jax.app.run_writer import RunWriter

    opts = RunOptions(size=64, max_points=500, glb=False, previews=False, progress=False, save_state=False)
    writer = RunWriter(tmp_path / "out", opts, info={"input": "fake"}, title="fake", log=lambda m: None)
    tracemalloc.start()
    try:
        first = 0
        for _ in range(10):  # the point cloud reaches its budget
            writer.add_chunk(*_fake_chunk(first, 4))
            first += 4
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(40):
            writer.add_chunk(*_fake_chunk(first, 4))
            first += 4
        per_frame = (tracemalloc.get_traced_memory()[0] - before) / 160
    finally:
        tracemalloc.stop()
    assert per_frame < 3000, per_frame
    res = writer.finish(1.0)
    assert res.num_frames == 200 and (tmp_path / "out" / "summary.png").is_file()
    assert not (tmp_path / "out" / ".frames").exists() and not (tmp_path / "out" / ".arrays").exists()
    with np.load(tmp_path / "out" / "predictions.npz") as z:
        np.testing.assert_array_equal(z["cam_to_world"][:, 0, 3], (0.01 * np.arange(200)).astype(np.float32))


def test_viewer_holds_a_bounded_scene_over_many_chunks():
    pytest.importorskip("viser", reason="the viewer extra (viser) is not installed")
    from ttsa3r_jax.app.live.session import Controls
    from ttsa3r_jax.app.live.viewer import LiveViewer

    v = LiveViewer(Controls(), port=0, max_points=3000, max_frusta=6, max_trajectory=16, max_chunks=5, stride=2)
    try:
        first = 0
        for _ in range(60):
            pred, chunk = _fake_chunk(first, 3)
            v.add_chunk(pred, chunk, first)
            first += 3
            assert v.num_points <= 3000 and len(v.chunks) <= 5
            assert len(v.frusta) <= 6 + 3 and len(v.centres) <= 16 + 3
        assert v.num_points > 0 and first - 1 in v.frusta  # the newest camera is shown
    finally:
        v.close()


# ---------------------------------------------------------------------------------------------------------------------
# Rerun live
# ---------------------------------------------------------------------------------------------------------------------


def _read_rrd(path) -> dict:
    """{entity path: {frame: {column: value}}} of an .rrd (a growing one: up to its last complete message)."""
    import warnings

    from rerun.chunk import RrdReader

    out: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a file still being written has no footer yet
        chunks = RrdReader(path).stream().to_chunks()
    for chunk in chunks:
        batch = chunk.to_record_batch()
        cols = {n: batch.column(n).to_pylist() for n in batch.schema.names if ":" in n}
        frames = batch.column("frame").to_pylist() if "frame" in batch.schema.names else [None] * batch.num_rows
        entity = out.setdefault(chunk.entity_path.lstrip("/"), {})
        for row, frame in enumerate(frames):
            entity[frame] = {n: v[row] for n, v in cols.items()}
    return out


def _same_value(a, b) -> bool:
    if a == b:
        return True
    try:
        return bool(np.allclose(np.asarray(a, float), np.asarray(b, float), rtol=1e-5, atol=1e-6))
    except (TypeError, ValueError):
        return False


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _RrdWatch:
    """A sink after the Rerun stream: after each chunk, waits until the .rrd the Rerun process writes holds the
    chunk's frames on every entity, and records the frames each entity holds then."""

    def __init__(self, stream, saved: Path):
        self.stream, self.saved, self.arrived = stream, saved, []

    def add_chunk(self, pred, chunk, first):
        from ttsa3r_jax.app.rerun_log import ENTITIES

        self.stream.rec.flush()
        want = set(range(first + len(chunk)))
        deadline, got = time.monotonic() + 30, {}
        while time.monotonic() < deadline:
            try:
                got = _read_rrd(self.saved) if self.saved.exists() else {}
            except ValueError:  # the Rerun process has created the file, not yet written its recording's header
                got = {}
            if all(want <= set(got.get(e, ())) for e in ENTITIES):
                break
            time.sleep(0.05)
        self.arrived.append({e: sorted(f for f in got.get(e, ()) if f is not None) for e in ENTITIES})

    def status(self, st):
        pass


def _live_to_rerun(tmp_path, video, stream_kw: dict, rerun_args) -> tuple[list, Path]:
    """A live run of ``video`` (one frame a chunk) into a RerunStream(**stream_kw) and a Rerun CLI process saving
    what it receives (``rerun_args(None, file)``, started first, for a server the stream connects to;
    ``rerun_args(stream, file)`` for a client of the stream served here); returns what had arrived after each
    chunk and the saved file."""
    from ttsa3r_jax.app.live.rerun_stream import RerunStream
    from ttsa3r_jax.app.live.session import LiveOptions, live_job
    from ttsa3r_jax.app.options import RunOptions

    opts = RunOptions(size=64, chunk_size=1, glb=False, previews=False, progress=False)
    saved = tmp_path / "live.rrd"
    connect = stream_kw.get("connect")
    proc = _rerun_process(rerun_args(None, saved), connect) if connect else None  # the server first
    stream = None
    try:
        stream = RerunStream(conf_threshold=opts.conf_threshold, stride=opts.stride, **stream_kw)
        if proc is None:  # a client of the stream served here
            proc = _rerun_process(rerun_args(stream, saved), None)
        watch = _RrdWatch(stream, saved)
        live_job(
            video, TINY, tmp_path / "live", opts, LiveOptions(keep_all=True), log=lambda m: None, sinks=(stream, watch)
        )
    finally:
        if stream is not None:
            stream.close()
        if proc is not None:
            time.sleep(0.5)
            proc.terminate()
            proc.wait(30)
    return watch.arrived, saved


def _rerun_process(args: list, url: str | None) -> subprocess.Popen:
    """``python -m rerun ARGS``; with ``url`` (a server it starts), once that accepts connections."""
    import socket
    from urllib.parse import urlparse

    proc = subprocess.Popen(
        [sys.executable, "-m", "rerun", *map(str, args)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    if url is None:
        return proc
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            socket.create_connection(("127.0.0.1", urlparse(url).port), timeout=0.5).close()
            return proc
        except OSError:
            time.sleep(0.1)
    proc.kill()
    pytest.skip("the rerun CLI did not start a gRPC server")


def _check_rerun_stream(tmp_path, video, arrived: list, saved: Path) -> None:
    """After chunk k, frames 0..k on every entity; the whole stream as the ``ttsa3r run --rerun`` recording of
    the same frames: entity paths, frames, columns, values."""
    from ttsa3r_jax.app.rerun_log import ENTITIES

    assert len(arrived) == N  # one frame per chunk
    for k, entities in enumerate(arrived):
        assert all(frames == list(range(k + 1)) for frames in entities.values()), (k, entities)
    rrd = tmp_path / "run.rrd"
    assert main(["run", str(video), "--out", str(tmp_path / "run"), "--rerun", str(rrd), *ONE, *COMMON]) == 0
    live, ref = _read_rrd(saved), _read_rrd(rrd)
    assert sorted(live) == sorted(ref) and set(ENTITIES) <= set(live)
    for entity in ENTITIES:
        assert sorted(live[entity]) == sorted(ref[entity]) == list(range(N)), entity
        for frame in range(N):
            a, b = live[entity][frame], ref[entity][frame]
            assert sorted(a) == sorted(b), (entity, frame)
            for col in a:  # the same frames and predictions: images equal, positions to float32 rounding
                assert _same_value(a[col], b[col]), (entity, frame, col)


def test_rerun_connect_streams_each_chunk_with_the_recording_entities(tmp_path):
    """--rerun-connect: a live run sent to a real Rerun gRPC server (``rerun --port P --save FILE``); after each
    chunk the server has received that chunk's frames on every entity, and the whole stream holds the entity
    paths, frames and values of the .rrd recording that ``ttsa3r run --rerun`` writes of the same frames."""
    pytest.importorskip("rerun", reason="the rerun extra (rerun-sdk) is not installed")
    pytest.importorskip("rerun.chunk", reason="this rerun-sdk has no RRD reader")
    video = _video(tmp_path / "clip.avi")
    port = _free_port()
    arrived, saved = _live_to_rerun(
        tmp_path,
        video,
        {"connect": f"rerun+http://127.0.0.1:{port}/proxy"},
        lambda stream, saved: ["--port", port, "--save", saved],
    )
    _check_rerun_stream(tmp_path, video, arrived, saved)


def test_rerun_serve_is_read_by_a_rerun_client(tmp_path):
    """--rerun-serve: a Rerun client (``rerun URL --save FILE``) connected to the stream this process serves
    receives each chunk as it is shown, with the entities of the recording."""
    pytest.importorskip("rerun", reason="the rerun extra (rerun-sdk) is not installed")
    pytest.importorskip("rerun.chunk", reason="this rerun-sdk has no RRD reader")
    video = _video(tmp_path / "clip.avi")
    arrived, saved = _live_to_rerun(
        tmp_path, video, {"serve": True}, lambda stream, saved: [stream.url, "--port", _free_port(), "--save", saved]
    )
    _check_rerun_stream(tmp_path, video, arrived, saved)
