"""The viewer's model queries: the run's saved state (``OUT_DIR/state/``) rendered at a virtual camera
(:mod:`ttsa3r_jax.app.query_job`), and what of the result the scene shows."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ...errors import UserError
from ...provenance import load_model_cached
from ..query_job import STATE_DIR, load_run_state, render_cameras

__all__ = ["NovelViews", "novel_view_scene"]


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
        # the viewer's world is the run's written one (metres for a metric run): render_cameras converts
        pred = render_cameras(self._rec, self._meta, cam_to_world[None], k[None])
        pred["query_c2w"] = cam_to_world[None].astype(np.float32)
        return pred


def novel_view_scene(pred: dict, conf_threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the scene shows of one rendered camera (:meth:`NovelViews.render`): its (H, W, 3) uint8 colours (the
    colour head's (-1, 1) mapped to 0..255), and its points in the run's world (``pts3d_in_self_view`` moved by the
    predicted ``cam_to_world``, ``conf_self >= conf_threshold``) with their colours: (N, 3) float32, (N, 3) uint8."""
    rgb = np.rint(np.clip((pred["rgb"][0] + 1.0) / 2.0, 0, 1) * 255).astype(np.uint8)
    c2w = np.asarray(pred["cam_to_world"][0], np.float64)
    pts = pred["pts3d_in_self_view"][0] @ c2w[:3, :3].T + c2w[:3, 3]
    keep = pred["conf_self"][0] >= float(conf_threshold)
    return rgb, pts[keep].astype(np.float32), rgb[keep]
