"""``ttsa3r view OUT_DIR``: an interactive viser viewer of a ``ttsa3r run`` output directory.

The viewer reads what ``ttsa3r run`` wrote (``run_info.json``, ``predictions.npz``, ``images/``) and shows

* the fused point cloud (every frame's points, coloured by the input frames), with a confidence threshold slider
  and a point-size control;
* one camera frustum per frame, textured with its input frame, and the camera trajectory as a line;
* a frame slider with a play button (the timeline): the current camera is highlighted, and the points can be
  limited to the current frame or to the frames up to it;
* a toggle between the two point sources of the model: ``pts3d_in_other_view`` (the world-frame head, confidence
  ``conf``) and ``pts3d_in_self_view`` moved to the world by the frame's camera pose (confidence ``conf_self``, the
  source of ``pointcloud.ply``). The first is only offered where the run kept it (``--outputs`` may leave it out);
  with ``--reset-every`` it is in each chunk's own frame, while the poses are chained into one world.

Coordinates are the run's world frame (OpenCV axes: x right, y down, z forward of the first camera); the scene's up
direction is -y. :func:`build_viewer` builds the scene and returns its handles without blocking (tests use it);
:func:`serve` blocks until Ctrl-C. The camera frusta use the exports' intrinsics (the 60-degree focal where the model's
focal was unusable, as in the COLMAP/nerfstudio exports).

This module needs the optional ``viewer`` extra (``pip install 'ttsa3r-jax[viewer]'``, i.e. viser); the run-output
reader (:mod:`.run_output`) does not (the Rerun recording uses it too). The model queries behind "render from this
viewpoint" are in :mod:`.queries`, the headless screenshots in :mod:`.screenshot`.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import threading
import time

import numpy as np

from .queries import NovelViews, novel_view_scene
from .run_output import RunOutput

__all__ = [
    "Viewer",
    "build_viewer",
    "serve",
    "viser_missing",
    "scene_extent",
    "thumbnail",
    "POINT_SOURCES",
    "SHOW_MODES",
    "CURRENT_COLOUR",
    "CAMERA_COLOUR",
    "TRAJECTORY_COLOUR",
]

#: labels of the point-source toggle -> (points key, confidence key); "self" points are moved by cam_to_world
POINT_SOURCES = {
    "self view + pose": ("pts3d_in_self_view", "conf_self"),
    "world frame": ("pts3d_in_other_view", "conf"),
}
SHOW_MODES = ("all frames", "current frame", "frames up to current")
CURRENT_COLOUR = (255, 40, 40)
CAMERA_COLOUR = (60, 60, 60)
TRAJECTORY_COLOUR = (230, 120, 20)


def viser_missing() -> str | None:
    """None when viser can be imported, otherwise the message to show."""
    try:
        importlib.import_module("viser")
    except ImportError as err:
        return f"the viewer needs viser ({err}); install it with: pip install 'ttsa3r-jax[viewer]'"
    return None


# ---------------------------------------------------------------------------------------------------------------------
# the viewer
# ---------------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _Candidates:
    """Strided per-frame points of one source: pts (T,h,w,3) float32, conf (T,h,w) float32."""

    pts: np.ndarray
    conf: np.ndarray


@dataclasses.dataclass
class Viewer:
    """A running viewer: the viser server, the scene and GUI handles, and the data behind them.

    ``points``: the point-cloud node (the fused cloud in the "all frames" mode); ``frusta``: one camera frustum per
    frame; ``trajectory``: the camera-path line (None for a single frame); ``gui``: the controls by name (``conf``,
    ``point_size``, ``source``, ``show``, ``frame``, ``play``, ``fps``, ``frusta``, ``trajectory``, ``info``)."""

    server: object
    run: RunOutput
    points: object
    frusta: list
    trajectory: object
    gui: dict
    colors: np.ndarray
    candidates: dict
    max_points: int
    _lock: threading.RLock = dataclasses.field(default_factory=threading.RLock)
    _stop: threading.Event = dataclasses.field(default_factory=threading.Event)
    _player: threading.Thread | None = None

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    host: str = "127.0.0.1"

    def selected_points(self) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) float32 points and (N,3) uint8 colours the current controls select (at most ``max_points``, a
        fixed uniform sample where more pass the confidence threshold)."""
        with self._lock:
            cand = self.candidates[self.gui["source"].value]
            thr = float(self.gui["conf"].value)
            t = int(self.gui["frame"].value)
            mode = self.gui["show"].value
            frames = {
                "all frames": slice(None),
                "current frame": slice(t, t + 1),
                "frames up to current": slice(0, t + 1),
            }[mode]
            pts, conf, col = cand.pts[frames], cand.conf[frames], self.colors[frames]
            keep = (conf >= thr) & np.all(np.isfinite(pts), axis=-1)
            idx = np.flatnonzero(keep)
            if len(idx) > self.max_points:
                idx = idx[np.sort(np.random.default_rng(0).choice(len(idx), self.max_points, replace=False))]
            return pts.reshape(-1, 3)[idx], col.reshape(-1, 3)[idx]

    def refresh_points(self) -> None:
        with self._lock:
            pts, col = self.selected_points()
            if len(pts) == 0:  # keep a valid (empty-looking) node: one point far behind nothing
                pts, col = np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8)
                self.points.visible = False
            else:
                self.points.visible = True
            self.points.points = pts
            self.points.colors = col
            self.points.point_size = float(self.gui["point_size"].value)
            self._update_info(len(pts) if self.points.visible else 0)

    def set_frame(self, t: int) -> None:
        """Show frame ``t``: highlight its camera, hide the others where asked, refresh the points if they
        depend on the frame."""
        with self._lock:
            t = int(min(max(t, 0), self.run.num_frames - 1))
            if int(self.gui["frame"].value) != t:
                self.gui["frame"].value = t  # its callback lands here again
                return
            only_current = self.gui["frusta"].value == "current only"
            for i, fr in enumerate(self.frusta):
                fr.color = CURRENT_COLOUR if i == t else CAMERA_COLOUR
                fr.visible = (i == t) or (not only_current and self.gui["frusta"].value != "hidden")
            if self.gui["show"].value != "all frames":
                self.refresh_points()
            else:
                self._update_info(None)

    def _update_info(self, n_points: int | None) -> None:
        t = int(self.gui["frame"].value)
        if n_points is not None:
            self._n_points = n_points
        n = getattr(self, "_n_points", 0)
        c = self.run.cam_to_world[t, :3, 3]
        src = self.run.info.get("source_frames") or []
        name = src[t] if t < len(src) else str(t)
        self.gui["info"].content = (
            f"**frame {t}** / {self.run.num_frames - 1} (`{name}`)  \n"
            f"camera at ({c[0]:+.3f}, {c[1]:+.3f}, {c[2]:+.3f}), "
            f"focal {self.run.intrinsics[t, 0, 0]:.1f} px  \n{n:,} points shown"
        )

    def _play_loop(self) -> None:
        while not self._stop.is_set():
            fps = float(self.gui["fps"].value) if float(self.gui["fps"].value) > 0 else 5.0
            if self._stop.wait(1.0 / fps):
                break
            if self.gui["play"].value and self.run.num_frames > 1:
                self.set_frame((int(self.gui["frame"].value) + 1) % self.run.num_frames)

    novel: NovelViews | None = None

    def render_novel_view(self, cam_to_world, fov_y: float):
        """Query the run's saved state at camera ``cam_to_world (4, 4)`` (OpenCV axes, the run's world) with a
        vertical field of view ``fov_y`` (radians) at the run's frame size, and show the result in place: a
        frustum textured with the predicted colours and its points (``conf_self`` above the slider's threshold).
        Returns the query's predictions (one camera). Needs ``build_viewer(..., checkpoint=...)``."""
        if self.novel is None:
            raise RuntimeError("rendering novel views needs the run's checkpoint: ttsa3r view OUT_DIR --checkpoint")
        import viser.transforms as vtf

        with self._lock:
            pred = self.novel.render(np.asarray(cam_to_world, np.float64), float(fov_y))
            rgb, pts, col = novel_view_scene(pred, float(self.gui["conf"].value))
            h, w = rgb.shape[:2]
            c2w = np.asarray(pred["query_c2w"][0], np.float64)
            scale = self.frusta[0].scale if self.frusta else 0.1
            self.server.scene.add_camera_frustum(
                "/novel_view/camera",
                fov=float(fov_y),
                aspect=w / h,
                scale=scale * 1.5,
                thickness=scale / 30.0,
                color=(230, 60, 200),
                image=rgb,
                wxyz=vtf.SO3.from_matrix(c2w[:3, :3]).wxyz,
                position=c2w[:3, 3],
            )
            if not len(pts):
                pts, col = np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8)
            self.server.scene.add_point_cloud(
                "/novel_view/points", pts, col, point_size=float(self.gui["point_size"].value), point_shape="rounded"
            )
            self._update_info(None)
            return pred

    def close(self) -> None:
        self._stop.set()
        if self._player is not None:
            self._player.join(timeout=5)
        self.server.stop()


def _candidates(run: RunOutput, source: str, conf_key: str, stride: int) -> _Candidates:
    t = run.num_frames
    pts = np.stack([run.world_points(i, source, stride) for i in range(t)])
    conf = np.asarray(run.arrays[conf_key][:, ::stride, ::stride], np.float32)
    return _Candidates(pts=pts, conf=conf)


def scene_extent(pts: np.ndarray, centres: np.ndarray) -> tuple[float, np.ndarray]:
    """Robust (2..98 percentile) diagonal of points and camera centres, and their median."""
    p = pts.reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) > 200_000:
        p = p[:: len(p) // 200_000]
    allp = np.concatenate([p.astype(np.float64), centres], axis=0)
    lo, hi = np.percentile(allp, 2, axis=0), np.percentile(allp, 98, axis=0)
    diag = float(np.linalg.norm(hi - lo))
    return (diag if np.isfinite(diag) and diag > 1e-9 else 1.0), np.median(allp, axis=0)


def thumbnail(image: np.ndarray, side: int) -> np.ndarray:
    step = max(1, math.ceil(max(image.shape[:2]) / side))
    return np.ascontiguousarray(image[::step, ::step])


def build_viewer(
    out_dir,
    *,
    port: int = 8080,
    host: str = "127.0.0.1",
    max_points: int = 1_000_000,
    stride: int | None = None,
    image_side: int = 256,
    verbose: bool = False,
    checkpoint=None,
) -> Viewer:
    """Open the run output ``out_dir`` and start a viser server on ``host:port`` (0: a free port) with its scene.

    Returns at once (the server runs in background threads); :meth:`Viewer.close` stops it. ``max_points``: most
    points drawn at once; ``stride``: pixel stride of the per-frame points (default: the run's stride, raised so
    that all frames together hold at most ~4 M candidate points); ``image_side``: long side of the frustum images.
    ``checkpoint``: the run's checkpoint; adds a "render from this viewpoint" button that queries the run's saved
    state at the browser's camera (:meth:`Viewer.render_novel_view`).
    """
    missing = viser_missing()
    if missing:
        raise ModuleNotFoundError(missing, name="viser")
    import viser
    import viser.transforms as vtf

    run = RunOutput.open(out_dir)
    novel = NovelViews(out_dir, checkpoint) if checkpoint is not None else None
    t, h, w = run.num_frames, run.height, run.width
    if stride is None:
        stride = max(run.stride, math.ceil(math.sqrt(t * h * w / 4_000_000)))
    sources = {label: keys for label, keys in POINT_SOURCES.items() if run.has(keys[0]) and run.has(keys[1])}
    candidates = {label: _candidates(run, *keys, stride) for label, keys in sources.items()}
    colors, thumbs = [], []  # one full-resolution frame in memory at a time
    for i in range(t):
        image = run.image(i)
        colors.append(image[::stride, ::stride])
        thumbs.append(thumbnail(image, image_side))
    colors = np.stack(colors)
    default_source = "self view + pose"
    centres = run.cam_to_world[:, :3, 3]
    extent, middle = scene_extent(candidates[default_source].pts, centres)

    server = viser.ViserServer(host=host, port=port, label="ttsa3r", verbose=verbose)
    try:
        server.scene.set_up_direction("-y")
        server.scene.world_axes.visible = False
        finite = np.concatenate([c.conf[np.isfinite(c.conf)] for c in candidates.values()])
        conf_max = float(np.percentile(finite, 99.5)) if finite.size else 2.0
        conf_max = max(conf_max, run.conf_threshold + 0.1, 1.1)
        conf_init = float(min(max(run.conf_threshold, 1.0), conf_max))
        size_init = extent / 600.0
        gui = {}
        with server.gui.add_folder("Points"):
            gui["source"] = server.gui.add_dropdown(
                "source",
                tuple(sources),
                initial_value=default_source,
                disabled=len(sources) < 2,
                hint="world frame: pts3d_in_other_view (conf; with --reset-every each chunk's own frame); "
                "self view + pose: pts3d_in_self_view moved by cam_to_world (conf_self, as pointcloud.ply)",
            )
            gui["conf"] = server.gui.add_slider(
                "confidence >=",
                min=1.0,
                max=round(conf_max, 3),
                step=round(max((conf_max - 1.0) / 200.0, 1e-3), 4),
                initial_value=round(conf_init, 3),
            )
            gui["point_size"] = server.gui.add_slider(
                "point size", min=size_init / 10, max=size_init * 10, step=size_init / 20, initial_value=size_init
            )
            gui["show"] = server.gui.add_dropdown("show", SHOW_MODES, initial_value="all frames")
        with server.gui.add_folder("Frames"):
            gui["frame"] = server.gui.add_slider(
                "frame", min=0, max=max(t - 1, 0), step=1, initial_value=0, disabled=t < 2
            )
            gui["play"] = server.gui.add_checkbox("play", False, disabled=t < 2)
            gui["fps"] = server.gui.add_slider("fps", min=1, max=30, step=1, initial_value=5)
            gui["frusta"] = server.gui.add_dropdown(
                "cameras",
                ("all", "current only", "hidden"),
                initial_value="all",
                hint="hidden still shows the current camera",
            )
            gui["trajectory"] = server.gui.add_checkbox("trajectory", True)
            gui["info"] = server.gui.add_markdown("")
        if novel is not None:
            with server.gui.add_folder("Novel view"):
                gui["render"] = server.gui.add_button(
                    "render from this viewpoint",
                    hint="decode the run's saved state at the current camera (CUT3R's inference_step)",
                )

        points = server.scene.add_point_cloud(
            "/points",
            np.zeros((1, 3), np.float32),
            np.zeros((1, 3), np.uint8),
            point_size=size_init,
            point_shape="rounded",
            precision="float32",
        )
        fov_scale = extent / 12.0
        frusta = []
        for i in range(t):
            c2w, k = run.cam_to_world[i], run.intrinsics[i]
            frusta.append(
                server.scene.add_camera_frustum(
                    f"/cameras/frame_{i:05d}",
                    fov=float(2 * math.atan2(h / 2.0, k[1, 1])),
                    aspect=w / h,
                    scale=fov_scale,
                    thickness=fov_scale / 40.0,
                    color=CAMERA_COLOUR,
                    image=thumbs[i],
                    wxyz=vtf.SO3.from_matrix(c2w[:3, :3]).wxyz,
                    position=c2w[:3, 3],
                )
            )
        trajectory = None
        if t > 1:
            segments = np.stack([centres[:-1], centres[1:]], axis=1).astype(np.float32)
            trajectory = server.scene.add_line_segments(
                "/trajectory", segments, TRAJECTORY_COLOUR, thickness=fov_scale / 20.0
            )
        # start behind and above the first camera, looking at the middle of the scene
        c0 = run.cam_to_world[0]
        server.initial_camera.position = tuple(c0[:3, 3] - c0[:3, 2] * 1.0 * extent - c0[:3, 1] * 0.5 * extent)
        server.initial_camera.look_at = tuple(middle)
        server.initial_camera.up = tuple(-c0[:3, 1])

        viewer = Viewer(
            server=server,
            run=run,
            points=points,
            frusta=frusta,
            trajectory=trajectory,
            gui=gui,
            colors=colors,
            candidates=candidates,
            max_points=max_points,
            host=host,
            novel=novel,
        )
        if novel is not None:

            def on_render(event) -> None:
                cam = event.client.camera
                c2w = np.eye(4)
                c2w[:3, :3] = vtf.SO3(np.asarray(cam.wxyz)).as_matrix()
                c2w[:3, 3] = np.asarray(cam.position)
                viewer.render_novel_view(c2w, float(cam.fov))

            gui["render"].on_click(on_render)
        gui["conf"].on_update(lambda _: viewer.refresh_points())
        gui["source"].on_update(lambda _: viewer.refresh_points())
        gui["show"].on_update(lambda _: viewer.refresh_points())
        gui["point_size"].on_update(lambda _: setattr(viewer.points, "point_size", float(gui["point_size"].value)))
        gui["frame"].on_update(lambda _: viewer.set_frame(int(gui["frame"].value)))
        gui["frusta"].on_update(lambda _: viewer.set_frame(int(gui["frame"].value)))
        if trajectory is not None:
            gui["trajectory"].on_update(lambda _: setattr(trajectory, "visible", bool(gui["trajectory"].value)))
        viewer.refresh_points()
        viewer.set_frame(0)
        viewer._player = threading.Thread(target=viewer._play_loop, name="ttsa3r-viewer-play", daemon=True)
        viewer._player.start()
    except BaseException:
        server.stop()
        raise
    return viewer


def serve(out_dir, *, port: int = 8080, host: str = "127.0.0.1", log=print, **kwargs) -> None:
    """Build the viewer of ``out_dir``, print its URL and serve until Ctrl-C."""
    viewer = build_viewer(out_dir, port=port, host=host, **kwargs)
    log(f"ttsa3r viewer of {viewer.run.path} ({viewer.run.num_frames} frames): {viewer.url}  (Ctrl-C to stop)")
    try:
        while True:  # until Ctrl-C
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
