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
reader :class:`RunOutput` does not (the Rerun recording uses it too).
"""

from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
import zipfile
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..provenance import load_model_cached
from .query_job import STATE_DIR, load_run_state, state_rays
from .run_writer import RUN_INFO_NAME, export_intrinsics, is_run_output

__all__ = [
    "RunOutput",
    "Viewer",
    "build_viewer",
    "serve",
    "viser_missing",
    "find_chromium",
    "screenshot",
    "POINT_SOURCES",
]

#: labels of the point-source toggle -> (points key, confidence key); "self" points are moved by cam_to_world
POINT_SOURCES = {
    "self view + pose": ("pts3d_in_self_view", "conf_self"),
    "world frame": ("pts3d_in_other_view", "conf"),
}
SHOW_MODES = ("all frames", "current frame", "frames up to current")
_REQUIRED = ("pts3d_in_self_view", "conf_self", "cam_to_world", "intrinsics", "focal")
_CURRENT_COLOUR = (255, 40, 40)
_CAMERA_COLOUR = (60, 60, 60)
_TRAJECTORY_COLOUR = (230, 120, 20)


def viser_missing() -> str | None:
    """None when viser can be imported, otherwise the message to show."""
    try:
        import viser  # noqa: F401
    except ImportError as err:
        return f"the viewer needs viser ({err}); install it with: pip install 'ttsa3r-jax[viewer]'"
    return None


# ---------------------------------------------------------------------------------------------------------------------
# reading a run output directory
# ---------------------------------------------------------------------------------------------------------------------


def _npz_arrays(path: Path) -> dict[str, np.ndarray]:
    """Read-only memory maps of the members of an uncompressed ``.npz`` (what ``ttsa3r run`` writes); compressed
    members are loaded. Arrays are only read where they are sliced, so a long run costs no memory up front."""
    out: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(path) as zf, open(path, "rb") as f:
        for info in zf.infolist():
            if not info.filename.endswith(".npy"):
                continue
            key = info.filename[:-4]
            if info.compress_type != zipfile.ZIP_STORED:
                with zf.open(info) as member:
                    out[key] = np.lib.format.read_array(member, allow_pickle=False)
                continue
            f.seek(info.header_offset)
            local = f.read(30)
            if local[:4] != b"PK\x03\x04":
                raise UserError(f"{path}: corrupt zip member {info.filename}")
            name_len, extra_len = int.from_bytes(local[26:28], "little"), int.from_bytes(local[28:30], "little")
            f.seek(info.header_offset + 30 + name_len + extra_len)
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            if dtype.hasobject:
                raise UserError(f"{path}: member {key} holds Python objects")
            if int(np.prod(shape)) == 0:
                out[key] = np.zeros(shape, dtype)
            else:
                out[key] = np.memmap(
                    path, dtype=dtype, mode="r", offset=f.tell(), shape=tuple(shape), order="F" if fortran else "C"
                )
    return out


@dataclasses.dataclass
class RunOutput:
    """What the viewer and the Rerun recording read from a ``ttsa3r run`` output directory.

    ``arrays``: memory maps of ``predictions.npz``; ``cam_to_world`` (T,4,4) float64; ``intrinsics`` (T,3,3): the
    exports' intrinsics (60-degree focal where the model's was unusable); ``conf_threshold``/``stride``: the run's
    point-cloud options."""

    path: Path
    info: dict
    arrays: dict
    cam_to_world: np.ndarray
    intrinsics: np.ndarray
    num_frames: int
    height: int
    width: int
    conf_threshold: float
    stride: int

    @classmethod
    def open(cls, path) -> RunOutput:
        """Open ``path``; UserError / FileNotFoundError (one line) when it is not a complete run output."""

        path = Path(path).expanduser()
        if not path.exists():
            raise FileNotFoundError(f"no such directory: {path}")
        if not path.is_dir():
            raise NotADirectoryError(f"not a directory: {path} (expected a 'ttsa3r run' output directory)")
        if not is_run_output(path):
            raise UserError(
                f"{path} is not a 'ttsa3r run' output directory (no {RUN_INFO_NAME} written by 'ttsa3r run')"
            )
        info = json.loads((path / RUN_INFO_NAME).read_text())
        npz = path / "predictions.npz"
        if not npz.is_file():
            raise FileNotFoundError(f"{path}: predictions.npz is missing (incomplete run output)")
        try:
            arrays = _npz_arrays(npz)
        except (zipfile.BadZipFile, OSError, ValueError) as err:
            raise UserError(f"{npz}: unreadable ({err})") from None
        missing = [k for k in _REQUIRED if k not in arrays]
        if missing:
            raise UserError(f"{npz} lacks {', '.join(missing)} (not written by 'ttsa3r run'?)")
        if arrays["pts3d_in_self_view"].ndim != 4 or arrays["pts3d_in_self_view"].shape[-1] != 3:
            raise UserError(
                f"{npz}: pts3d_in_self_view has shape {arrays['pts3d_in_self_view'].shape}, expected (T, H, W, 3)"
            )
        t, h, w, _ = arrays["pts3d_in_self_view"].shape
        for key in ("conf_self", "cam_to_world", "intrinsics", "focal"):
            if arrays[key].shape[0] != t:
                raise UserError(f"{npz}: {key} has {arrays[key].shape[0]} frames, pts3d_in_self_view {t}")
        if t == 0:
            raise UserError(f"{npz}: no frames")
        c2w = np.asarray(arrays["cam_to_world"], np.float64)
        k, _ = export_intrinsics(np.asarray(arrays["focal"]), np.asarray(arrays["intrinsics"]), h, w)
        for i in range(t):
            if not (path / "images" / f"frame_{i:05d}.png").is_file():
                raise FileNotFoundError(f"{path}: images/frame_{i:05d}.png is missing (incomplete run output)")
        opts = info.get("options", {}) if isinstance(info.get("options"), dict) else {}
        return cls(
            path=path,
            info=info,
            arrays=arrays,
            cam_to_world=c2w,
            intrinsics=k,
            num_frames=t,
            height=h,
            width=w,
            conf_threshold=float(opts.get("conf_threshold", 1.5)),
            stride=int(opts.get("stride", 2)),
        )

    def image(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB input frame ``i`` (model resolution)."""
        import cv2

        bgr = cv2.imread(str(self.path / "images" / f"frame_{i:05d}.png"), cv2.IMREAD_COLOR)
        if bgr is None:
            raise UserError(f"{self.path}: cannot read images/frame_{i:05d}.png")
        return np.ascontiguousarray(bgr[..., ::-1])

    def has(self, key: str) -> bool:
        return key in self.arrays and self.arrays[key].shape[:1] == (self.num_frames,)

    def world_points(self, i: int, source: str = "pts3d_in_self_view", stride: int = 1) -> np.ndarray:
        """(h, w, 3) float32 world points of frame ``i`` (pixel stride ``stride``): ``pts3d_in_other_view`` as
        predicted, or ``pts3d_in_self_view`` moved by the frame's ``cam_to_world``."""
        p = np.asarray(self.arrays[source][i, ::stride, ::stride], np.float64)
        if source == "pts3d_in_self_view":
            c2w = self.cam_to_world[i]
            p = p @ c2w[:3, :3].T + c2w[:3, 3]
        return p.astype(np.float32)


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
                fr.color = _CURRENT_COLOUR if i == t else _CAMERA_COLOUR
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
            h, w = pred["depth"].shape[1:]
            c2w = np.asarray(pred["query_c2w"][0], np.float64)
            rgb = np.rint(np.clip((pred["rgb"][0] + 1.0) / 2.0, 0, 1) * 255).astype(np.uint8)  # head: (-1, 1)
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
            pc2w = np.asarray(pred["cam_to_world"][0], np.float64)
            pts = pred["pts3d_in_self_view"][0] @ pc2w[:3, :3].T + pc2w[:3, 3]
            keep = pred["conf_self"][0] >= float(self.gui["conf"].value)
            pts, col = pts[keep].astype(np.float32), rgb[keep]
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


class NovelViews:
    """The run's saved state (``OUT_DIR/state/``) and its model, for rendering virtual cameras
    (:mod:`ttsa3r_jax.app.query_job`); the model is loaded and the state restored on the first render."""

    def __init__(self, run_dir, checkpoint):
        self.run_dir, self.checkpoint = Path(run_dir), checkpoint
        if not (self.run_dir / STATE_DIR / "stream.json").is_file():
            raise UserError(
                f"{run_dir} holds no saved state ({STATE_DIR}/): novel views need a run saved by "
                "'ttsa3r run' (without --no-state)"
            )
        self._rec = self._meta = None

    def render(self, cam_to_world: np.ndarray, fov_y: float):
        if self._rec is None:
            self._rec, self._meta = load_run_state(self.run_dir, load_model_cached(self.checkpoint))
        h, w = self._meta["frame_size"]
        f = (h / 2.0) / math.tan(fov_y / 2.0)
        k = np.array([[f, 0, w / 2.0], [0, f, h / 2.0], [0, 0, 1.0]])
        rays = state_rays(self._rec.final_state, cam_to_world[None], k[None], (h, w))
        pred = {key: np.asarray(v) for key, v in self._rec.query(rays).items()}
        pred["query_c2w"] = cam_to_world[None].astype(np.float32)
        return pred


def _candidates(run: RunOutput, source: str, conf_key: str, stride: int) -> _Candidates:
    t = run.num_frames
    pts = np.stack([run.world_points(i, source, stride) for i in range(t)])
    conf = np.asarray(run.arrays[conf_key][:, ::stride, ::stride], np.float32)
    return _Candidates(pts=pts, conf=conf)


def _scene_extent(pts: np.ndarray, centres: np.ndarray) -> tuple[float, np.ndarray]:
    """Robust (2..98 percentile) diagonal of points and camera centres, and their median."""
    p = pts.reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) > 200_000:
        p = p[:: len(p) // 200_000]
    allp = np.concatenate([p.astype(np.float64), centres], axis=0)
    lo, hi = np.percentile(allp, 2, axis=0), np.percentile(allp, 98, axis=0)
    diag = float(np.linalg.norm(hi - lo))
    return (diag if np.isfinite(diag) and diag > 1e-9 else 1.0), np.median(allp, axis=0)


def _thumbnail(image: np.ndarray, side: int) -> np.ndarray:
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
        thumbs.append(_thumbnail(image, image_side))
    colors = np.stack(colors)
    default_source = "self view + pose"
    centres = run.cam_to_world[:, :3, 3]
    extent, middle = _scene_extent(candidates[default_source].pts, centres)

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
                    color=_CAMERA_COLOUR,
                    image=thumbs[i],
                    wxyz=vtf.SO3.from_matrix(c2w[:3, :3]).wxyz,
                    position=c2w[:3, 3],
                )
            )
        trajectory = None
        if t > 1:
            segments = np.stack([centres[:-1], centres[1:]], axis=1).astype(np.float32)
            trajectory = server.scene.add_line_segments(
                "/trajectory", segments, _TRAJECTORY_COLOUR, thickness=fov_scale / 20.0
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


def _block() -> None:
    """Wait until Ctrl-C (KeyboardInterrupt)."""
    while True:
        time.sleep(3600)


def serve(out_dir, *, port: int = 8080, host: str = "127.0.0.1", log=print, **kwargs) -> None:
    """Build the viewer of ``out_dir``, print its URL and serve until Ctrl-C."""
    viewer = build_viewer(out_dir, port=port, host=host, **kwargs)
    log(f"ttsa3r viewer of {viewer.run.path} ({viewer.run.num_frames} frames): {viewer.url}  (Ctrl-C to stop)")
    try:
        _block()
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()


# ---------------------------------------------------------------------------------------------------------------------
# headless screenshots (tests, README figure)
# ---------------------------------------------------------------------------------------------------------------------


def find_chromium() -> str | None:
    """Path of a Chromium/Chrome executable on PATH (Debian's ``chromium`` first), or None."""
    import shutil

    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _png_complete(path: Path) -> bool:
    """True when ``path`` holds a whole, decodable image (Chromium may still be writing it)."""
    from PIL import Image

    try:
        if path.stat().st_size == 0:
            return False
        with Image.open(path) as img:
            img.load()
        return True
    except (OSError, SyntaxError, ValueError):
        return False


def _run_browser(cmd: list[str], png: Path, *, deadline_s: float, settle_s: float) -> tuple[int | None, str]:
    """Run ``cmd`` (headless Chromium writing ``png``) in its own process group; return (its exit code, or None
    when it had to be killed; the last lines of its stderr). Chromium with ``--virtual-time-budget`` on a page with
    an open websocket (the viewer's) sometimes writes the screenshot and then never exits: once a whole image has
    sat there for ``settle_s`` it counts as taken. Whatever of the group still runs at the end (the browser after
    ``deadline_s``, or its helper processes) is killed, so nothing is left behind."""
    import os
    import signal
    import subprocess
    import tempfile

    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True
        )
        start, written_at = time.monotonic(), None
        try:
            while proc.poll() is None and time.monotonic() - start < deadline_s:
                if written_at is None and _png_complete(png):
                    written_at = time.monotonic()
                if written_at is not None and time.monotonic() - written_at >= settle_s:
                    break
                time.sleep(0.1)
        finally:
            killed = proc.poll() is None
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            proc.wait()
        err.seek(0)
        tail = " ".join(err.read().decode("utf-8", "replace").strip().splitlines()[-3:])
    return (None if killed else proc.returncode), tail


def screenshot(
    url: str,
    path,
    *,
    size: tuple[int, int] = (1280, 800),
    wait_ms: int = 8000,
    browser: str | None = None,
    timeout: float = 30.0,
    blank_retries: int = 2,
    settle_s: float = 3.0,
) -> Path:
    """Open ``url`` in headless Chromium (software WebGL, no network beyond ``url``, a fresh profile) and save a
    PNG screenshot of ``size`` (width, height) to ``path`` after ``wait_ms`` of (virtual) time.

    A page that has not painted yet (every pixel the same colour: a busy machine can take longer than ``wait_ms``
    to load the viewer's scripts) is taken again, up to ``blank_retries`` times, each time waiting twice as long;
    the last image is kept whatever it shows. A browser that writes its image but does not exit is stopped
    ``settle_s`` after the image is whole; one that writes nothing within ``timeout`` seconds (plus the wait) is
    killed and tried again, on the same budget of attempts (Chromium 156 on the live viewer: 1 of 65 runs here hung
    without an image, the retry took 3 s; a normal shot takes 2.5-11 s). RuntimeError when no browser is found or
    no attempt wrote an image (``path`` is then left as it was)."""
    import tempfile

    from PIL import Image

    browser = browser or find_chromium()
    if browser is None:
        raise RuntimeError("no Chromium executable found (Debian: apt-get install chromium)")
    path = Path(path).resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    failures, taken = [], False
    for attempt in range(int(blank_retries) + 1):
        wait = int(wait_ms) * 2**attempt
        # each attempt writes beside ``path`` and is moved there only once whole, so a failed attempt neither
        # leaves a partial file nor removes the image of an earlier (blank) one
        shot = path.with_name(f".{path.stem}.attempt{attempt}{path.suffix}")
        shot.unlink(missing_ok=True)
        with tempfile.TemporaryDirectory(prefix="ttsa3r-chromium-") as profile:
            cmd = [
                browser,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--enable-unsafe-swiftshader",
                "--disable-quic",
                "--disable-dev-shm-usage",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--hide-scrollbars",
                f"--user-data-dir={profile}",
                f"--window-size={int(size[0])},{int(size[1])}",
                f"--virtual-time-budget={wait}",
                f"--screenshot={shot}",
                url,
            ]
            deadline = float(timeout) + wait / 1000.0
            rc, tail = _run_browser(cmd, shot, deadline_s=deadline, settle_s=float(settle_s))
        if not _png_complete(shot):
            reason = f"exit {rc}" if rc is not None else f"no image after {deadline:.0f} s, killed"
            failures.append(f"attempt {attempt + 1}: {reason}: {tail}")
            shot.unlink(missing_ok=True)
            continue
        shot.replace(path)
        taken = True
        with Image.open(path) as img:
            blank = all(lo == hi for lo, hi in img.convert("RGB").getextrema())
        if not blank:
            break
    if not taken:
        raise RuntimeError(f"{browser} wrote no screenshot of {url}; " + " | ".join(failures))
    return path
