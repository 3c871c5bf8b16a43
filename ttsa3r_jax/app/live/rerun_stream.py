"""``ttsa3r live --rerun-connect ADDR`` / ``--rerun-serve``: each chunk is sent to a Rerun viewer as it comes, with
the entities of the ``.rrd`` recording (:func:`ttsa3r_jax.app.rerun_log.log_frame`, the ``frame`` timeline).

``--rerun-connect`` sends to a running viewer (``rerun`` started beside, default ``rerun+http://127.0.0.1:9876/proxy``);
``--rerun-serve`` starts a gRPC server in this process that a viewer connects to (``rerun --connect URL``; the URL is
printed). Needs the optional ``rerun`` extra (rerun-sdk)."""

from __future__ import annotations

import uuid

import numpy as np

from ..rerun_log import log_frame, rerun_missing
from ..run_writer import export_intrinsics

__all__ = ["RerunStream"]


class RerunStream:
    """A Rerun recording stream connected to ``connect`` (a URL) or served (``serve``: its URL in :attr:`url`).
    ``conf_threshold``/``stride``: the run's point-cloud options (as the .rrd recording uses them)."""

    def __init__(
        self,
        *,
        connect: str | None = None,
        serve: bool = False,
        conf_threshold: float = 1.5,
        stride: int = 2,
        max_trajectory: int = 4096,
        application_id: str = "ttsa3r",
    ):
        missing = rerun_missing()
        if missing:
            raise ModuleNotFoundError(missing, name="rerun")
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream(application_id, recording_id=uuid.uuid4().hex)
        if serve:  # a relay in this process (rerun-sdk >= 0.28 names it so; serve_grpc before)
            serve_relay = getattr(self.rec, "serve_relay", None) or self.rec.serve_grpc
            self.url = serve_relay()
        else:
            self.rec.connect_grpc(connect)
            self.url = connect
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        self.thr, self.stride, self.max_trajectory = float(conf_threshold), int(stride), int(max_trajectory)
        self.centres = np.zeros((0, 3), np.float32)
        self.frames_sent = 0

    def add_chunk(self, pred: dict, chunk, first: int) -> None:
        c2w = np.asarray(pred["cam_to_world"], np.float64)
        n, h, w = pred["depth"].shape
        k, _ = export_intrinsics(np.asarray(pred["focal"]), np.asarray(pred["intrinsics"]), h, w)
        s = self.stride
        for j in range(n):
            self.centres = np.concatenate([self.centres, c2w[j : j + 1, :3, 3].astype(np.float32)])
            if len(self.centres) > self.max_trajectory:  # a long stream: the older half thinned
                half = self.max_trajectory // 2
                self.centres = np.concatenate([self.centres[:-half][::2], self.centres[-half:]])
            pts = np.asarray(pred["pts3d_in_self_view"][j, ::s, ::s], np.float64)
            world = (pts @ c2w[j, :3, :3].T + c2w[j, :3, 3]).astype(np.float32)
            log_frame(
                self.rec,
                self.rr,
                first + j,
                cam_to_world=c2w[j],
                intrinsics=k[j],
                image=np.asarray(chunk.rgb[j]),
                points=world,
                conf_self=np.asarray(pred["conf_self"][j], np.float32),
                depth=np.asarray(pred["depth"][j], np.float32),
                update_rate=None if "update_rate" not in pred else np.asarray(pred["update_rate"][j]),
                centres=self.centres,
                conf_threshold=self.thr,
                stride=s,
            )
            self.frames_sent += 1

    def status(self, st) -> None:
        pass

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
