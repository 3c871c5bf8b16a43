"""The live viewer (viser): the reconstruction grows in the browser as chunks finish.

Each chunk adds its points (``pts3d_in_self_view`` moved by ``cam_to_world``, the run's ``--stride``, every
confidence kept so that the slider can filter them), its camera frusta textured with its frames, and the camera
trajectory so far. Memory stays flat over hours:

* at most ``max_points`` points are held (and drawn): when a chunk would exceed the budget, the older chunks are
  thinned (every second point kept) until it fits; at most ``max_chunks`` point-cloud nodes exist: beyond, the two
  oldest are merged into one;
* at most ``max_frusta`` camera frusta are shown: when there are more, every second older one is removed (the
  newest ``max_frusta // 2`` are always kept);
* the trajectory keeps at most ``max_trajectory`` camera centres, thinned the same way.

The status panel shows the frame count, the model's and the source's fps, the dropped frames and the latency from
capture to display; the controls pause and resume the stream, reset the state at the current frame (recorded in
``run_info.json``), and set the confidence threshold. Needs the optional ``viewer`` extra (viser).
"""

from __future__ import annotations

import math
import threading

import numpy as np

from ..run_writer import export_intrinsics
from ..viewer.gui import CAMERA_COLOUR, CURRENT_COLOUR, TRAJECTORY_COLOUR, scene_extent, thumbnail, viser_missing

__all__ = ["LiveViewer"]


class LiveViewer:
    """A viser server on ``host:port`` (0: a free port) that shows a live run as it grows (module docstring).

    ``controls``: the :class:`~ttsa3r_jax.app.live.session.Controls` its buttons set. ``conf_threshold`` and
    ``stride``: the run's point-cloud options (the slider's start, the pixel stride)."""

    def __init__(
        self,
        controls,
        *,
        port: int = 8080,
        host: str = "127.0.0.1",
        max_points: int = 300_000,
        max_frusta: int = 120,
        max_trajectory: int = 4096,
        max_chunks: int = 64,
        stride: int = 2,
        conf_threshold: float = 1.5,
        image_side: int = 96,
        verbose: bool = False,
    ):
        missing = viser_missing()
        if missing:
            raise ModuleNotFoundError(missing, name="viser")
        import viser

        self.controls, self.host = controls, host
        self.max_points, self.max_frusta, self.max_trajectory = int(max_points), int(max_frusta), int(max_trajectory)
        self.max_chunks = max(2, int(max_chunks))
        self._chunk_count = 0  # chunks added (the nodes' names)
        self.stride, self.image_side = max(1, int(stride)), int(image_side)
        self._lock = threading.RLock()
        self.chunks: list[dict] = []  # per chunk: name, pts (N,3) float32, col (N,3) uint8, conf (N,), node
        self.frusta: dict[int, object] = {}  # frame index -> frustum handle
        self._current = None  # the frustum drawn in the current colour
        self.centres = np.zeros((0, 3), np.float32)
        self.centre_frames = np.zeros((0,), np.int64)
        self.trajectory = None
        self.scale: float | None = None
        self.server = viser.ViserServer(host=host, port=port, label="ttsa3r live", verbose=verbose)
        try:
            self.server.scene.set_up_direction("-y")
            self.server.scene.world_axes.visible = False
            gui = self.gui = {}
            with self.server.gui.add_folder("Live"):
                gui["status"] = self.server.gui.add_markdown("waiting for the first chunk")
                gui["pause"] = self.server.gui.add_button("pause", hint="stop taking frames (resume to go on)")
                gui["reset"] = self.server.gui.add_button(
                    "reset state", hint="reset the recurrent state at the current frame (recorded in run_info.json)"
                )
            with self.server.gui.add_folder("Points"):
                gui["conf"] = self.server.gui.add_slider(
                    "confidence >=", min=1.0, max=10.0, step=0.05, initial_value=float(max(1.0, conf_threshold))
                )
                gui["point_size"] = self.server.gui.add_slider(
                    "point size", min=0.0005, max=0.05, step=0.0005, initial_value=0.005
                )
            gui["pause"].on_click(lambda _: self.toggle_pause())
            gui["reset"].on_click(lambda _: self.controls.reset_requested.set())
            gui["conf"].on_update(lambda _: self.refresh_points())
            gui["point_size"].on_update(lambda _: self.refresh_points())
        except BaseException:
            self.server.stop()
            raise

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    @property
    def num_points(self) -> int:
        """Points held (and the most drawn) across all chunks."""
        with self._lock:
            return sum(len(c["pts"]) for c in self.chunks)

    def toggle_pause(self) -> None:
        paused = self.controls.paused
        if paused.is_set():
            paused.clear()
            self.gui["pause"].label = "pause"
        else:
            paused.set()
            self.gui["pause"].label = "resume"

    # --- chunks ------------------------------------------------------------------------------------------------
    def add_chunk(self, pred: dict, chunk, first: int) -> None:
        """Show the chunk of frames ``first ..`` (its predictions and its :class:`FrameChunk`)."""
        import viser.transforms as vtf

        s = self.stride
        c2w = np.asarray(pred["cam_to_world"], np.float64)
        n, h, w = pred["depth"].shape
        pts = np.asarray(pred["pts3d_in_self_view"][:, ::s, ::s], np.float32).reshape(n, -1, 3)
        r, t = c2w[:, :3, :3].astype(np.float32), c2w[:, None, :3, 3].astype(np.float32)
        world = (pts @ r.transpose(0, 2, 1) + t).reshape(-1, 3)  # float32 matmul: what the viewer draws
        conf = np.asarray(pred["conf_self"][:, ::s, ::s], np.float32).reshape(-1)
        col = np.asarray(chunk.rgb[:, ::s, ::s]).reshape(-1, 3)
        ok = np.all(np.isfinite(world), axis=1)
        world, conf, col = world[ok], conf[ok], col[ok]
        if len(world) > self.max_points:
            keep = np.linspace(0, len(world) - 1, self.max_points).astype(np.int64)
            world, conf, col = world[keep], conf[keep], col[keep]
        k, _ = export_intrinsics(np.asarray(pred["focal"]), np.asarray(pred["intrinsics"]), h, w)
        with self._lock:
            if self.scale is None:  # the first chunk sets the scale and the start view: behind and above camera 0
                extent, middle = scene_extent(world, c2w[:, :3, 3])
                self.scale = extent / 20.0
                c0 = c2w[0]
                self.server.initial_camera.position = tuple(c0[:3, 3] - c0[:3, 2] * extent - c0[:3, 1] * 0.5 * extent)
                self.server.initial_camera.look_at = tuple(middle)
                self.server.initial_camera.up = tuple(-c0[:3, 1])
                self.gui["point_size"].value = float(np.clip(extent / 600.0, 0.0005, 0.05))
            name = f"/live/points/chunk_{self._chunk_count:06d}"
            self._chunk_count += 1
            node = self.server.scene.add_point_cloud(
                name,
                np.zeros((1, 3), np.float32),
                np.zeros((1, 3), np.uint8),
                point_size=float(self.gui["point_size"].value),
                point_shape="rounded",
                precision="float32",
            )
            self.chunks.append({"name": name, "pts": world, "col": col, "conf": conf, "node": node})
            self._thin_points()
            self._merge_chunks()
            for c in self.chunks[:-1]:
                if c.get("stale"):
                    self._draw(c)
            self._draw(self.chunks[-1])
            if self._current is not None and self._current in self.frusta:
                self.frusta[self._current].color = CAMERA_COLOUR  # the one current frustum before this chunk
            self._current = first + n - 1
            for j in range(n):
                i = first + j
                self.frusta[i] = self.server.scene.add_camera_frustum(
                    f"/live/cameras/frame_{i:06d}",
                    fov=float(2 * math.atan2(h / 2.0, k[j, 1, 1])),
                    aspect=w / h,
                    scale=self.scale,
                    thickness=self.scale / 40.0,
                    color=CURRENT_COLOUR if j == n - 1 else CAMERA_COLOUR,
                    image=thumbnail(np.asarray(chunk.rgb[j]), self.image_side),
                    wxyz=vtf.SO3.from_matrix(c2w[j, :3, :3]).wxyz,
                    position=c2w[j, :3, 3],
                )
            self._thin_frusta()
            self.centres = np.concatenate([self.centres, c2w[:, :3, 3].astype(np.float32)])
            self.centre_frames = np.concatenate([self.centre_frames, np.arange(first, first + n)])
            self._thin_trajectory()
            if len(self.centres) > 1:
                segments = np.stack([self.centres[:-1], self.centres[1:]], axis=1)
                self.trajectory = self.server.scene.add_line_segments(
                    "/live/trajectory", segments, TRAJECTORY_COLOUR, thickness=self.scale / 20.0
                )

    def _thin_points(self) -> None:
        """Halve the older chunks' points until all fit ``max_points``."""
        while sum(len(c["pts"]) for c in self.chunks) > self.max_points:
            older = [c for c in self.chunks[:-1] if len(c["pts"]) > 1]
            for c in older or self.chunks[-1:]:  # the older ones first; the newest too once they are spent
                c["pts"], c["col"], c["conf"] = c["pts"][::2], c["col"][::2], c["conf"][::2]
                c["stale"] = True
            if not older and len(self.chunks[-1]["pts"]) <= 1:  # one point per chunk left: drop the oldest
                self.chunks.pop(0)["node"].remove()

    def _merge_chunks(self) -> None:
        """Merge the two oldest chunks into one node while there are more than ``max_chunks``."""
        while len(self.chunks) > self.max_chunks:
            a, b = self.chunks[0], self.chunks.pop(1)
            for key in ("pts", "col", "conf"):
                a[key] = np.concatenate([a[key], b[key]])
            a["stale"] = True
            b["node"].remove()

    def _thin_frusta(self) -> None:
        if len(self.frusta) <= self.max_frusta:
            return
        frames = sorted(self.frusta)
        old = frames[: len(frames) - self.max_frusta // 2]
        for i in old[1::2]:
            self.frusta.pop(i).remove()

    def _thin_trajectory(self) -> None:
        if len(self.centres) <= self.max_trajectory:
            return
        keep_new = self.max_trajectory // 2
        old = np.arange(len(self.centres) - keep_new)
        keep = np.concatenate([old[::2], np.arange(len(self.centres) - keep_new, len(self.centres))])
        self.centres, self.centre_frames = self.centres[keep], self.centre_frames[keep]

    def _draw(self, c: dict) -> None:
        keep = c["conf"] >= float(self.gui["conf"].value)
        node = c["node"]
        if keep.any():
            node.points, node.colors, node.visible = c["pts"][keep], c["col"][keep], True
        else:
            node.points, node.colors, node.visible = np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8), False
        node.point_size = float(self.gui["point_size"].value)
        c["stale"] = False

    def refresh_points(self) -> None:
        """Re-filter every chunk by the confidence slider (and apply the point size)."""
        with self._lock:
            for c in self.chunks:
                self._draw(c)

    def drawn_points(self) -> int:
        """Points the scene draws now (those above the slider's threshold)."""
        with self._lock:
            return sum(int(np.sum(c["conf"] >= float(self.gui["conf"].value))) for c in self.chunks)

    # --- status ------------------------------------------------------------------------------------------------
    def status(self, st) -> None:
        fmt = lambda v, unit: "–" if v is None else f"{v:.2f} {unit}"  # noqa: E731
        lat = "–" if st.latency_s is None else f"{st.latency_s * 1000:.0f} ms"
        self.gui["status"].content = (
            f"**{st.frames} frames** ({st.chunks} chunks){' — paused' if st.paused else ''}  \n"
            f"model {fmt(st.model_fps, 'fps')}, source {fmt(st.source_fps, 'fps')}  \n"
            f"dropped {st.dropped} of {st.read} read  \n"
            f"capture to display {lat}  \n"
            f"{self.num_points:,} points held (budget {self.max_points:,}), {len(self.frusta)} cameras shown"
            + (f"  \nresets after frames {', '.join(map(str, st.resets))}" if st.resets else "")
        )

    def close(self) -> None:
        self.server.stop()
