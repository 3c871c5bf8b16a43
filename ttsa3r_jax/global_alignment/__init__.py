"""Global alignment of pairwise point maps (the official ``demo_ga.py`` + DUSt3R-style ``PointCloudOptimizer``).

``pair_predictions(model, images)`` runs the official forward/backward pair sequences through the network (one
batched ``reconstruct``) and returns the edges in the official order with the four per-edge arrays;
``global_align(edges, pts_i, conf_i, pts_j, conf_j)`` runs the MST initialisation, the Adam optimisation of per-image
depth maps, poses and focals plus one pose and scale per edge, and ``clean_pointcloud``.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import clean as _clean
from . import init as _init
from . import optimize as _opt
from .pairs import check_inputs, num_pairs, pair_edges, pair_predictions, view_sequences

__all__ = ["pair_predictions", "global_align", "view_sequences", "pair_edges", "num_pairs", "scene_state", "INITS"]

INITS = ("mst",)


@functools.partial(jax.jit, static_argnames=("h", "w"))
def _scene_arrays(params: dict, h: int, w: int) -> dict:
    n = params["im_poses"].shape[0]
    return {
        "c2w": _opt.poses_to_4x4(params["im_poses"]),
        "focals": _opt.focals_of(params),
        "pp": _opt.principal_points(n, h, w),
        "depth": jnp.exp(params["im_depthmaps"]).reshape(n, h, w),
        "pts3d": _opt.world_points(params, h, w).reshape(n, h, w, 3),
        "pw_poses": _opt.pw_poses_scaled(params["pw_poses"]),
        "pw_scale": _opt.pw_scales(params["pw_poses"]),
    }


def scene_state(params: dict, h: int, w: int, conf: np.ndarray) -> dict:
    """The outputs of a raw parameter state: per image ``c2w (n, 4, 4)``, ``focals (n,)``, ``pp (n, 2)``,
    ``depth (n, H, W)``, ``pts3d (n, H, W, 3)`` (world) and the given ``conf (n, H, W)``; per edge ``pw_poses
    (E, 4, 4)`` (scaled pairwise poses) and ``pw_scale (E,)``; numpy float32."""
    params = {k: jnp.asarray(v, jnp.float32) for k, v in params.items()}
    out = {k: np.asarray(v, np.float32) for k, v in _scene_arrays(params, h, w).items()}
    out["conf"] = np.asarray(conf, np.float32)
    return out


def global_align(
    edges,
    pts_i,
    conf_i,
    pts_j,
    conf_j,
    *,
    niter: int = 300,
    lr: float = 0.01,
    schedule: str = "linear",
    init: str = "mst",
    lr_min: float = _opt.LR_MIN,
    clean: bool = True,
    progress: bool = False,
) -> dict:
    """Globally align pairwise predictions into one world frame (the official demo_ga settings by default).

    ``edges (E, 2)`` = (i, j) per edge over images 0..n-1; ``pts_i (E, H, W, 3)`` / ``conf_i (E, H, W)``: image i's
    points in its own camera and their confidence; ``pts_j (E, H, W, 3)`` / ``conf_j (E, H, W)``: image j's points in
    camera i's frame and their confidence (``pair_predictions``' pred1_pts3d_in_self_view, pred1_conf_self,
    pred2_pts3d_in_other_view, pred2_conf). Returns a dict with ``init`` and ``final`` (each: ``c2w (n, 4, 4)``
    camera-to-world, ``focals (n,)``, ``pp (n, 2)``, ``depth (n, H, W)``, ``pts3d (n, H, W, 3)`` world points,
    ``conf (n, H, W)``; the final conf is the cleaned one, 0 = removed), ``loss_history (niter,)`` (loss before
    each step), ``final_loss``, ``lr_history``, ``edges`` and ``raw`` (initial and final raw parameters),
    ``mst`` (tree, focals and poses of the initialisation stage).
    """
    if init not in INITS:
        raise ValueError(f"init must be one of {', '.join(INITS)}, got {init!r}")
    if isinstance(niter, bool) or not isinstance(niter, (int, np.integer)) or niter < 0:
        raise ValueError(f"niter must be an integer >= 0, got {niter!r}")
    if isinstance(lr, bool) or not (
        isinstance(lr, (int, float, np.integer, np.floating)) and math.isfinite(lr) and lr > 0
    ):
        raise ValueError(f"lr must be a positive number, got {lr!r}")
    lrs = _opt.learning_rates(int(niter), float(lr), schedule, lr_min)
    edges, pts_i, conf_i, pts_j, conf_j = check_inputs(edges, pts_i, conf_i, pts_j, conf_j)
    n = int(edges.max()) + 1
    h, w = pts_i.shape[1:3]

    state = _init.mst_init(edges, pts_i, conf_i, pts_j, conf_j, n)
    raw0 = state["raw"]
    params0 = {
        "pw_poses": raw0["pw_poses"],
        "im_poses": raw0["im_poses"],
        "im_focals": raw0["im_focals"],
        "im_depthmaps": raw0["im_depthmaps"],
    }
    data = _opt.loss_data(edges, pts_i, conf_i, pts_j, conf_j)
    params, losses = _opt.optimize(params0, data, h, w, lrs, progress=progress)
    final_loss = float(_opt.loss_jit(params, data, h=h, w=w))
    init_out = scene_state(params0, h, w, state["im_conf"])
    final_out = scene_state(params, h, w, state["im_conf"])
    if clean:
        final_out["conf"] = _clean.clean_pointcloud(
            state["im_conf"],
            final_out["c2w"],
            final_out["focals"],
            final_out["pp"],
            final_out["depth"],
            final_out["pts3d"],
        )
    return {
        "init": init_out,
        "final": final_out,
        "loss_history": losses,
        "final_loss": final_loss,
        "lr_history": lrs,
        "edges": edges.astype(np.int32),
        "raw": {
            "init": {k: np.asarray(v) for k, v in params0.items()},
            "final": {k: np.asarray(v) for k, v in params.items()},
        },
        "mst": {
            k: state[k]
            for k in ("edge_score", "msp_edges", "mst_pts3d_world", "mst_im_focals_raw", "mst_im_poses_raw", "log")
        },
    }
