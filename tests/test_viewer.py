"""The viser viewer of a ``ttsa3r run`` output (``ttsa3r view``, ``ttsa3r run --view``).

One CLI run of 3 example frames at --size 64 (frames 64x32, one chunk of 3: the program test_cli compiles too)
with ``--view``, whose end-of-run viewer call is intercepted; the tests then build the viewer on a free port
without blocking and check its page, its scene nodes and what its controls select against predictions.npz.
"""

import signal
import threading
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from ttsa3r_jax.app import cli
from ttsa3r_jax.app.cli import main
from ttsa3r_jax.app.viewer import gui as viewer_gui
from ttsa3r_jax.app.viewer.gui import build_viewer
from ttsa3r_jax.app.viewer.run_output import RunOutput, npz_arrays
from ttsa3r_jax.app.viewer.screenshot import find_chromium, screenshot

vtf = pytest.importorskip("viser.transforms", reason="the viewer extra (viser) is not installed")

HERE = Path(__file__).resolve().parent
TINY = HERE / "fixtures" / "tiny_dpt.pth"
EXAMPLES = HERE.parent / "ttsa3r_jax" / "examples"
T = 3


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """``ttsa3r run ... --view --port 0``: the run completes, then the viewer is opened on its output."""
    out = tmp_path_factory.mktemp("viewer") / "out"
    calls = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cli, "_serve_viewer", lambda out_dir, port, max_points=1_000_000: calls.append((out_dir, port)))
        rc = main(
            [
                str(a)
                for a in (
                    "run",
                    EXAMPLES,
                    "--checkpoint",
                    TINY,
                    "--out",
                    out,
                    "--size",
                    64,
                    "--chunk-size",
                    3,
                    "--max-frames",
                    T,
                    "--stride",
                    1,
                    "--no-glb",
                    "--no-previews",
                    "--quiet",
                    "--view",
                    "--port",
                    0,
                )
            ]
        )
    assert rc == 0
    assert calls == [(out.resolve(), 0)], calls  # --view opened the viewer on the finished output
    return out


@pytest.fixture(scope="module")
def pred(run_dir):
    with np.load(run_dir / "predictions.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.fixture()
def view(run_dir):
    v = build_viewer(run_dir, port=0)
    yield v
    v.close()


def _sorted_rows(a):
    a = np.asarray(a)
    return a[np.lexsort(a.T[::-1])]


def _expected_points(pred, run_dir, source, thr, frames):
    run = RunOutput.open(run_dir)
    pts, cols = [], []
    for i in frames:
        if source == "self view + pose":
            c2w = pred["cam_to_world"][i].astype(np.float64)
            p = pred["pts3d_in_self_view"][i].astype(np.float64) @ c2w[:3, :3].T + c2w[:3, 3]
            keep = pred["conf_self"][i] >= thr
        else:
            p = pred["pts3d_in_other_view"][i]
            keep = pred["conf"][i] >= thr
        pts.append(p[keep].astype(np.float32))
        cols.append(run.image(i)[keep])
    return np.concatenate(pts), np.concatenate(cols)


def test_serves_its_page_on_a_free_port(view):
    assert view.port > 0 and view.url == f"http://127.0.0.1:{view.port}/"
    with urllib.request.urlopen(view.url, timeout=30) as r:
        assert r.status == 200
        assert r.headers.get("content-type", "").startswith("text/html")
        assert b"<html" in r.read().lower()


def test_scene_nodes_one_frustum_per_frame(view, pred):
    names = set(view.server.scene._handle_from_node_name)  # viser's own registry of scene nodes
    assert "/points" in names and "/trajectory" in names
    frusta = sorted(n for n in names if n.startswith("/cameras/frame_"))
    assert frusta == [f"/cameras/frame_{i:05d}" for i in range(T)]
    assert len(view.frusta) == T
    h = pred["depth"].shape[1]
    for i, fr in enumerate(view.frusta):
        c2w = pred["cam_to_world"][i].astype(np.float64)
        np.testing.assert_allclose(fr.position, c2w[:3, 3], rtol=0, atol=1e-6)
        np.testing.assert_allclose(vtf.SO3(np.asarray(fr.wxyz)).as_matrix(), c2w[:3, :3], rtol=0, atol=1e-5)
        fy = view.run.intrinsics[i, 1, 1]
        np.testing.assert_allclose(fr.fov, 2 * np.arctan2(h / 2, fy), rtol=1e-6)
        assert fr.image is not None and fr.image.ndim == 3
    # the trajectory joins consecutive camera centres
    seg = np.asarray(view.trajectory.points)
    c = pred["cam_to_world"][:, :3, 3]
    np.testing.assert_allclose(seg[:, 0], c[:-1], atol=1e-6)
    np.testing.assert_allclose(seg[:, 1], c[1:], atol=1e-6)


def test_fused_cloud_and_confidence_slider(view, pred, run_dir):
    thr = float(view.gui["conf"].value)
    assert thr == pytest.approx(1.5)  # the run's --conf-threshold
    for source in ("self view + pose", "world frame"):
        view.gui["source"].value = source
        for t in (thr, thr + 0.4):
            view.gui["conf"].value = round(t, 3)
            want_p, want_c = _expected_points(pred, run_dir, source, float(view.gui["conf"].value), range(T))
            got_p, got_c = np.asarray(view.points.points), np.asarray(view.points.colors)
            assert len(got_p) == len(want_p) > 0
            order_got, order_want = np.lexsort(got_p.T[::-1]), np.lexsort(want_p.T[::-1])
            np.testing.assert_array_equal(got_p[order_got], want_p[order_want])
            np.testing.assert_array_equal(got_c[order_got], want_c[order_want])
    assert len(np.asarray(view.points.points)) < len(_expected_points(pred, run_dir, "world frame", thr, range(T))[0])
    view.gui["point_size"].value = view.gui["point_size"].value * 2
    assert view.points.point_size == pytest.approx(view.gui["point_size"].value)


def test_max_points_caps_the_cloud(run_dir):
    v = build_viewer(run_dir, port=0, max_points=100)
    try:
        pts = np.asarray(v.points.points)
        assert len(pts) == 100 and len(np.unique(pts, axis=0)) == 100  # a sample without repeats
        cand = v.candidates["self view + pose"]
        passing = {tuple(p) for p in cand.pts[cand.conf >= v.gui["conf"].value]}
        assert len(passing) > 100 and all(tuple(p) in passing for p in pts)
    finally:
        v.close()


def test_frame_slider_modes_and_frusta(view, pred, run_dir):
    thr = float(view.gui["conf"].value)
    view.gui["show"].value = "current frame"
    view.gui["frame"].value = 1
    want, _ = _expected_points(pred, run_dir, "self view + pose", thr, [1])
    np.testing.assert_array_equal(_sorted_rows(view.points.points), _sorted_rows(want))
    assert [f.color for f in view.frusta] == [
        viewer_gui.CAMERA_COLOUR,
        viewer_gui.CURRENT_COLOUR,
        viewer_gui.CAMERA_COLOUR,
    ]
    view.gui["show"].value = "frames up to current"
    want, _ = _expected_points(pred, run_dir, "self view + pose", thr, [0, 1])
    np.testing.assert_array_equal(_sorted_rows(view.points.points), _sorted_rows(want))
    view.gui["frusta"].value = "current only"
    assert [f.visible for f in view.frusta] == [False, True, False]
    view.gui["frusta"].value = "all"
    assert all(f.visible for f in view.frusta)
    view.set_frame(99)  # clamped to the last frame
    assert view.gui["frame"].value == T - 1 and "frame 2" in view.gui["info"].content
    view.gui["trajectory"].value = False
    assert view.trajectory.visible is False


def test_play_advances_frames(view):
    view.gui["fps"].value = 30
    view.gui["play"].value = True
    import time

    deadline = time.time() + 20
    seen = set()
    while time.time() < deadline and len(seen) < T:
        seen.add(int(view.gui["frame"].value))
        time.sleep(0.01)
    view.gui["play"].value = False
    assert seen == set(range(T))


def test_predictions_are_memory_mapped_unchanged(run_dir, pred):
    arrays = npz_arrays(run_dir / "predictions.npz")
    assert sorted(arrays) == sorted(pred)
    for key, value in pred.items():
        assert isinstance(arrays[key], np.memmap), key
        assert arrays[key].dtype == value.dtype and arrays[key].shape == value.shape, key
        np.testing.assert_array_equal(arrays[key], value)


def test_run_without_the_world_frame_head_offers_only_self_view(run_dir, pred, tmp_path):
    """A run with --outputs that left out pts3d_in_other_view/conf: the toggle keeps the self-view source."""
    import shutil

    lean = tmp_path / "lean"
    shutil.copytree(run_dir, lean)
    np.savez(lean / "predictions.npz", **{k: v for k, v in pred.items() if k not in ("pts3d_in_other_view", "conf")})
    v = build_viewer(lean, port=0)
    try:
        assert v.gui["source"].options == ("self view + pose",) and v.gui["source"].disabled
        want, _ = _expected_points(pred, run_dir, "self view + pose", float(v.gui["conf"].value), range(T))
        np.testing.assert_array_equal(_sorted_rows(v.points.points), _sorted_rows(want))
    finally:
        v.close()


def test_view_command_prints_the_url_serves_and_stops(run_dir, capsys, monkeypatch):
    """``ttsa3r view DIR --port 0``: prints the URL, serves the page until Ctrl-C, then stops the server."""
    built, pages = [], []
    real_build = viewer_gui.build_viewer

    def user():  # loads the page, then presses Ctrl-C (SIGINT to the main thread, which serves)
        with urllib.request.urlopen(built[0].url, timeout=30) as r:
            pages.append(r.status)
        signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)

    def build(*args, **kwargs):
        built.append(real_build(*args, **kwargs))
        threading.Thread(target=user, daemon=True).start()
        return built[-1]

    monkeypatch.setattr(viewer_gui, "build_viewer", build)
    assert main(["view", str(run_dir), "--port", "0"]) == 0
    out = capsys.readouterr().out
    assert pages == [200] and built[0].url in out and f"({T} frames)" in out
    with pytest.raises(OSError):  # stopped: nothing answers on that port any more
        urllib.request.urlopen(built[0].url, timeout=5)


def test_view_refuses_a_directory_that_is_not_a_run_output(tmp_path, capsys):
    (tmp_path / "some.txt").write_text("x")
    assert main(["view", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ttsa3r: error:") and "not a 'ttsa3r run' output" in err[0]
    assert main(["view", str(tmp_path / "absent")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such directory" in err[0]
    assert main(["view", str(tmp_path / "some.txt")]) == 2
    assert "not a directory" in capsys.readouterr().err
    assert main(["view", str(tmp_path), "--port", "70000"]) == 2
    assert "port" in capsys.readouterr().err


def test_view_rejects_a_run_output_with_missing_predictions(run_dir, tmp_path, capsys):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(run_dir, broken)
    (broken / "predictions.npz").write_bytes(b"not a zip file")
    assert main(["view", str(broken)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ttsa3r: error:") and "predictions.npz: unreadable" in err[0]
    (broken / "predictions.npz").unlink()
    assert main(["view", str(broken)]) == 2
    assert "predictions.npz is missing" in capsys.readouterr().err


def test_run_view_without_viser_fails_before_running(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(viewer_gui, "viser_missing", lambda: "the viewer needs viser (test)")
    out = tmp_path / "out"
    rc = main(
        [str(a) for a in ("run", EXAMPLES, "--checkpoint", TINY, "--out", out, "--size", 64, "--quiet", "--view")]
    )
    assert rc == 2 and "the viewer needs viser (test)" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.iterdir())


def test_headless_chromium_screenshot(view, tmp_path):
    browser = find_chromium()
    if browser is None:
        pytest.skip("headless Chromium is not installed (Debian: apt-get install chromium); no screenshot taken")
    from PIL import Image

    path = screenshot(view.url, tmp_path / "viewer.png", size=(1024, 640), wait_ms=8000, browser=browser)
    img = np.asarray(Image.open(path).convert("RGB"))
    assert img.shape == (640, 1024, 3)
    # the page rendered something: the viewer's GUI panel and the scene, not a blank page
    assert img.std() > 5.0 and len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    # the 3D scene itself drew points and frusta: the canvas between the notice (top left), the GUI panel (right)
    # and the axes gizmo (bottom left) is not all background (an empty scene gives 0 there, this one ~1-3 %)
    canvas = img[160:-80, 80:-360].astype(int)
    assert (np.abs(canvas - 255).sum(-1) > 30).mean() > 0.003


def _fake_browser(tmp_path, body: str) -> str:
    """An executable standing in for Chromium: ``body`` runs with ``out`` (the --screenshot path) and ``pids`` (a
    file it may log process ids to) defined."""
    import sys

    fake = tmp_path / "fake-chromium"
    fake.write_text(f"""#!{sys.executable}
import os, subprocess, sys, time
out = [a for a in sys.argv[1:] if a.startswith("--screenshot=")][0].split("=", 1)[1]
pids = {str(tmp_path / "pids.txt")!r}
{body}
""")
    fake.chmod(0o755)
    return str(fake)


def test_screenshot_takes_a_blank_page_again_waiting_longer(tmp_path):
    """A page not painted yet (one colour) is shot again with twice the wait; a painted one is kept at once."""
    log = tmp_path / "calls.txt"
    # writes a white PNG for its first `blank` calls, then a noisy one; logs the virtual-time budget of each call
    fake = _fake_browser(
        tmp_path,
        f"""
import numpy as np
from PIL import Image
budget = [a for a in sys.argv[1:] if a.startswith("--virtual-time-budget=")][0].split("=")[1]
with open({str(log)!r}, "a") as f:
    f.write(budget + "\\n")
n = len(open({str(log)!r}).read().split())
blank = int(open({str(tmp_path / "blank.txt")!r}).read())
if n <= blank:
    img = np.full((8, 8, 3), 255, np.uint8)
else:
    img = np.random.default_rng(n).integers(0, 255, (8, 8, 3), np.uint8)
Image.fromarray(img).save(out)
""",
    )
    for blank, expect in ((0, ["100"]), (1, ["100", "200"]), (5, ["100", "200", "400"])):
        log.write_text("")
        (tmp_path / "blank.txt").write_text(str(blank))
        path = screenshot("http://127.0.0.1:1/", tmp_path / f"shot{blank}.png", wait_ms=100, browser=fake)
        assert log.read_text().split() == expect
        assert path.is_file()


def _alive(pid: int) -> bool:
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie still answers kill(0); it has exited all the same
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_screenshot_stops_a_browser_that_wrote_its_image_but_never_exits(tmp_path):
    """Chromium on a page with an open websocket can write the PNG and then hang: the image is taken
    ``settle_s`` after it is whole, and the browser and the helper process it started are killed."""
    import time

    from PIL import Image

    fake = _fake_browser(
        tmp_path,
        """
import numpy as np
from PIL import Image
helper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
open(pids, "w").write(f"{os.getpid()} {helper.pid}")
Image.fromarray(np.random.default_rng(0).integers(0, 255, (8, 8, 3), np.uint8)).save(out)
time.sleep(600)
""",
    )
    start = time.monotonic()
    path = screenshot(
        "http://127.0.0.1:1/", tmp_path / "hung.png", wait_ms=100, browser=fake, timeout=120.0, settle_s=0.5
    )
    assert time.monotonic() - start < 30.0  # not the 120 s deadline
    img = np.asarray(Image.open(path).convert("RGB"))
    assert img.shape == (8, 8, 3) and img.std() > 5.0
    pids = [int(p) for p in (tmp_path / "pids.txt").read_text().split()]
    assert len(pids) == 2 and not any(_alive(p) for p in pids)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fake-chromium", "hung.png", "pids.txt"]


def test_screenshot_kills_a_silent_browser_and_says_so(tmp_path):
    """A browser that writes nothing is killed after ``timeout`` (plus the wait), every attempt; the error names
    each attempt, an existing file at the path is left as it was and no attempt's file stays behind."""
    import time

    fake = _fake_browser(
        tmp_path,
        """
with open(pids, "a") as f:
    f.write(f"{os.getpid()} ")
time.sleep(600)
""",
    )
    target = tmp_path / "old.png"
    target.write_bytes(b"an earlier screenshot")
    start = time.monotonic()
    with pytest.raises(RuntimeError, match=r"wrote no screenshot.*attempt 1: no image after 1 s, killed.*attempt 2"):
        screenshot("http://127.0.0.1:1/", target, wait_ms=100, browser=fake, timeout=1.0, blank_retries=1)
    assert time.monotonic() - start < 30.0
    assert target.read_bytes() == b"an earlier screenshot"
    pids = [int(p) for p in (tmp_path / "pids.txt").read_text().split()]
    assert len(pids) == 2 and not any(_alive(p) for p in pids)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fake-chromium", "old.png", "pids.txt"]


def test_screenshot_rejects_a_truncated_image(tmp_path):
    """A browser that exits after writing part of a PNG has taken no screenshot."""
    fake = _fake_browser(
        tmp_path,
        """
import io
import numpy as np
from PIL import Image
buf = io.BytesIO()
Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), np.uint8)).save(buf, format="PNG")
open(out, "wb").write(buf.getvalue()[: len(buf.getvalue()) // 2])
sys.stderr.write("half written\\n")
""",
    )
    with pytest.raises(RuntimeError, match=r"attempt 1: exit 0: half written"):
        screenshot("http://127.0.0.1:1/", tmp_path / "half.png", wait_ms=100, browser=fake, blank_retries=0)
    assert not (tmp_path / "half.png").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fake-chromium"]


@pytest.mark.slow  # loads the model and compiles the query (~20 s)
def test_render_from_this_viewpoint_queries_the_saved_state(run_dir, pred, tmp_path):
    """With the run's checkpoint the viewer has a "render from this viewpoint" button; rendering at a frame's own
    camera queries the saved state (api.query on a ray map of that camera) and adds a frustum and points."""
    import math

    import ttsa3r_jax
    from ttsa3r_jax.app.query_job import load_run_state

    v = build_viewer(run_dir, port=0, checkpoint=TINY)
    try:
        assert "render" in v.gui
        c2w = pred["cam_to_world"][2].astype(np.float64)
        got = v.render_novel_view(c2w, fov_y=math.radians(55.0))
        model = ttsa3r_jax.load_model(TINY)
        rec, meta = load_run_state(run_dir, model)
        h, w = meta["frame_size"]
        f = (h / 2.0) / math.tan(math.radians(55.0) / 2.0)
        k = np.array([[f, 0, w / 2.0], [0, f, h / 2.0], [0, 0, 1.0]])
        local = np.linalg.inv(np.asarray(rec.final_state.chain.anchor, np.float64)) @ c2w  # the state's frame
        rays = ttsa3r_jax.ray_map(local[None], k[None], h, w)
        ref = ttsa3r_jax.query(model, rec.final_state, rays)
        np.testing.assert_allclose(got["depth"], ref["depth"], rtol=0, atol=1e-6 * np.abs(ref["depth"]).max())
        assert got["depth"].shape == (1, h, w)
    finally:
        v.close()
    from ttsa3r_jax.app.viewer.queries import NovelViews
    from ttsa3r_jax.errors import UserError

    with pytest.raises(UserError, match="no saved state"):
        NovelViews(run_dir / "depth", TINY)
