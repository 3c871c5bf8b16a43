"""What a reconstruction returns: the output names, the head branch each needs, and the outputs derived inside
the jit (depth, focal, intrinsics); ``Predictions``, a dict that is also a pytree."""

from __future__ import annotations

from collections.abc import Sequence

import jax

from .. import geometry
from ..model.postprocess import HEADS


class Predictions(dict):
    """Per-frame arrays by official key name; also readable as attributes (``pred.depth``)."""

    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError:
            raise AttributeError(f"no prediction named {name!r}; available: {', '.join(sorted(self))}") from None

    def __dir__(self):
        return list(super().__dir__()) + list(self)


jax.tree_util.register_pytree_with_keys(
    Predictions,
    lambda p: (tuple((jax.tree_util.DictKey(k), p[k]) for k in sorted(p)), tuple(sorted(p))),
    lambda keys, leaves: Predictions(zip(keys, leaves)),
    flatten_func=lambda p: (tuple(p[k] for k in sorted(p)), tuple(sorted(p))),
)


# Every output by name, and the head branch it needs (None: always computed, cheap).
OUTPUTS = {
    "pts3d_in_self_view": "self",
    "conf_self": "self",
    "depth": "self",
    "focal": "self",
    "intrinsics": "self",
    "pts3d_in_other_view": "cross",
    "conf": "cross",
    "rgb": "rgb",
    "camera_pose": None,
    "cam_to_world": None,
    "update_rate": None,
    "temporal_mask": None,
    "spatial_mask": None,
    "state_change": None,
    "feat_dissimilarity": None,
    "spatial_signal": None,
    "ttt3r_logit_mean": None,
}
# the gate signals of a step (outputs of every rule but the fast cut3r path)
GATE_OUTPUTS = (
    "update_rate",
    "temporal_mask",
    "spatial_mask",
    "state_change",
    "feat_dissimilarity",
    "spatial_signal",
    "ttt3r_logit_mean",
)
STATE_OUTPUTS = ("state_in", "state_cand", "state_out", "mem_in", "mem_cand", "mem_out", "pose_in", "pose_out")


def heads_for(outputs: Sequence[str] | None) -> tuple[str, ...]:
    """The head branches (``postprocess.HEADS`` order) that the requested outputs need."""
    if outputs is None:
        return HEADS
    need = {OUTPUTS.get(o) for o in outputs}
    return tuple(h for h in HEADS if h in need)


def add_camera_geometry(out: dict) -> dict:
    """Add ``depth`` (z of the self-view points), the official Weiszfeld ``focal`` and ``intrinsics`` (traceable;
    nothing is added when the self-view points were not computed)."""
    if "pts3d_in_self_view" in out:
        pts = out["pts3d_in_self_view"]
        out["depth"] = geometry.depth_from_pts3d(pts)
        out["focal"] = geometry.estimate_focal_weiszfeld(pts)
        out["intrinsics"] = geometry.intrinsics_from_focal(out["focal"], pts.shape[-3], pts.shape[-2])
    return out
