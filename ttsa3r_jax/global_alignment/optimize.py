"""The global aligner's parametrisation, loss and optax loop (JAX, float32).

Optimised parameters (a dict pytree): ``pw_poses (E, 8)`` = (q_xyzw, tau, sigma) per edge, ``im_poses (n, 7)`` =
(q_xyzw, tau) camera-to-world per image, ``im_focals (n,)`` = phi, ``im_depthmaps (n, H*W)`` = ln depth.
Rotation = quaternion normalised on use; translation = sign(tau)(exp|tau| - 1); pairwise scale
s_e = base_scale * exp(sigma_e - mean(sigma)); focal = exp(phi / 20); principal point (W/2, H/2).
Loss: confidence-log-weighted plain Euclidean distances between each image's world points and the pairwise point
maps moved by their edge pose, each half normalised by the total pixel count over the edges.
Optimiser: Adam with b1 = b2 = 0.9, eps = 1e-8 (optax), learning rate per iteration from a linear or cosine schedule.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .init import BASE_SCALE, FOCAL_BREAK

_HIGHEST = jax.lax.Precision.HIGHEST
SCHEDULES = ("linear", "cosine")
LR_MIN = 1e-6
ADAM_B1 = ADAM_B2 = 0.9
ADAM_EPS = 1e-8


def signed_expm1(x):
    return jnp.sign(x) * jnp.expm1(jnp.abs(x))


def quat_xyzw_to_rotation(q):
    """(..., 4) quaternion (x, y, z, w), normalised here, -> (..., 3, 3)."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, xz, xw, yz, yw, zw = x * y, x * z, x * w, y * z, y * w, z * w
    rows = (
        (x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)),
        (2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)),
        (2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2),
    )
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def poses_to_4x4(raw):
    """(..., 7+) raw (q, tau) -> (..., 4, 4) rigid transforms."""
    rot = quat_xyzw_to_rotation(raw[..., :4])
    t = signed_expm1(raw[..., 4:7])
    top = jnp.concatenate([rot, t[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], raw.dtype), raw.shape[:-1] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def pw_scales(pw, base_scale=BASE_SCALE):
    """Normalised pairwise scales (E,): geometric mean pinned to ``base_scale``."""
    sigma = pw[:, 7]
    return jnp.exp(sigma) * jnp.exp(np.float32(math.log(base_scale)) - jnp.mean(sigma))


def pw_poses_scaled(pw, base_scale=BASE_SCALE):
    """(E, 4, 4): the pairwise rigid transform with its rotation and translation rows multiplied by s_e."""
    m = poses_to_4x4(pw)
    s = pw_scales(pw, base_scale)
    return m.at[:, :3].multiply(s[:, None, None])


def focals_of(params):
    return jnp.exp(params["im_focals"] / FOCAL_BREAK)


def principal_points(n: int, h: int, w: int):
    return jnp.broadcast_to(jnp.array([w / 2, h / 2], jnp.float32), (n, 2))


def _transform(mats, pts):
    """(B, 4, 4) applied to (B, P, 3)."""
    return jnp.einsum("bij,bpj->bpi", mats[:, :3, :3], pts, precision=_HIGHEST) + mats[:, None, :3, 3]


def world_points(params, h: int, w: int):
    """(n, H*W, 3) world points of the depth maps: R_n (D (u - cx)/f, D (v - cy)/f, D) + t_n."""
    depth = jnp.exp(params["im_depthmaps"])
    n = depth.shape[0]
    f = focals_of(params)[:, None, None]
    pp = principal_points(n, h, w)[:, None, :]
    u, v = jnp.meshgrid(jnp.arange(w, dtype=jnp.float32), jnp.arange(h, dtype=jnp.float32), indexing="xy")
    grid = jnp.stack([u.reshape(-1), v.reshape(-1)], axis=-1)[None]
    cam = jnp.concatenate([depth[..., None] * (grid - pp) / f, depth[..., None]], axis=-1)
    return _transform(poses_to_4x4(params["im_poses"]), cam)


def _norm(x):
    """Euclidean norm over the last axis whose gradient at 0 is 0 (as torch's), not NaN; NaN stays NaN."""
    sq = jnp.sum(x * x, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), sq)


def loss_data(edges, pts_i, conf_i, pts_j, conf_j) -> dict:
    """The constant inputs of the loss as device arrays (weights = ln conf, pixels raveled row-major)."""
    e = edges.shape[0]
    return {
        "ei": jnp.asarray(edges[:, 0], jnp.int32),
        "ej": jnp.asarray(edges[:, 1], jnp.int32),
        "pred_i": jnp.asarray(pts_i, jnp.float32).reshape(e, -1, 3),
        "pred_j": jnp.asarray(pts_j, jnp.float32).reshape(e, -1, 3),
        "w_i": jnp.log(jnp.asarray(conf_i, jnp.float32).reshape(e, -1)),
        "w_j": jnp.log(jnp.asarray(conf_j, jnp.float32).reshape(e, -1)),
    }


def loss_fn(params: dict, data: dict, h: int, w: int, base_scale: float = BASE_SCALE):
    """The aligner's loss (a float32 scalar)."""
    area = float(data["ei"].shape[0] * h * w)  # total pixel count over the edges (both halves)
    pw = pw_poses_scaled(params["pw_poses"], base_scale)
    world = world_points(params, h, w)
    li = jnp.sum(_norm(world[data["ei"]] - _transform(pw, data["pred_i"])) * data["w_i"]) / area
    lj = jnp.sum(_norm(world[data["ej"]] - _transform(pw, data["pred_j"])) * data["w_j"]) / area
    return li + lj


loss_jit = jax.jit(loss_fn, static_argnames=("h", "w", "base_scale"))


def learning_rates(niter: int, lr: float, schedule: str, lr_min: float = LR_MIN) -> np.ndarray:
    """(niter,) float64: the learning rate of iteration k = 0..niter-1 (t = k / niter, the official schedules)."""
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {', '.join(SCHEDULES)}, got {schedule!r}")
    t = np.arange(niter, dtype=np.float64) / niter
    if schedule == "linear":
        return lr + (lr_min - lr) * t
    return lr_min + (lr - lr_min) * (1 + np.cos(t * np.pi)) / 2


def make_optimizer() -> optax.GradientTransformation:
    """optax Adam (b1 = b2 = 0.9, eps = 1e-8 added to the bias-corrected sqrt(v), as torch.optim.Adam), its
    learning rate a hyperparameter set before every step (as the official loop sets it per iteration)."""
    return optax.inject_hyperparams(optax.adam)(learning_rate=0.0, b1=ADAM_B1, b2=ADAM_B2, eps=ADAM_EPS)


@functools.partial(jax.jit, static_argnames=("h", "w", "base_scale"))
def _run_steps(params, opt_state, data, lrs, h: int, w: int, base_scale: float = BASE_SCALE):
    """One Adam iteration per entry of ``lrs`` in a lax.scan; returns the losses evaluated before each step."""
    opt = make_optimizer()
    grad_fn = jax.value_and_grad(functools.partial(loss_fn, h=h, w=w, base_scale=base_scale))

    def body(carry, lr):
        p, s = carry
        value, grads = grad_fn(p, data)
        s.hyperparams["learning_rate"] = lr
        updates, s = opt.update(grads, s, p)
        return (optax.apply_updates(p, updates), s), value

    (params, opt_state), losses = jax.lax.scan(body, (params, opt_state), lrs)
    return params, opt_state, losses


def optimize(
    params: dict,
    data: dict,
    h: int,
    w: int,
    lrs: np.ndarray,
    progress: bool = False,
    chunk: int = 10,
    base_scale: float = BASE_SCALE,
):
    """Run ``len(lrs)`` iterations; returns (params, loss_history float64). Without ``progress`` the whole loop is
    one jitted scan; with it a tqdm bar advances every ``chunk`` iterations (scans of ``chunk`` steps)."""
    params = jax.tree_util.tree_map(jnp.asarray, params)
    niter = len(lrs)
    state = make_optimizer().init(params)
    lrs32 = jnp.asarray(lrs, jnp.float32)
    if niter == 0:
        return params, np.zeros(0, np.float64)
    if not progress:
        params, state, losses = _run_steps(params, state, data, lrs32, h, w, base_scale)
        return params, np.asarray(losses, np.float64)
    from tqdm import tqdm

    out = []
    with tqdm(total=niter, desc="global alignment", unit="it") as bar:
        done = 0
        while done < niter:
            k = min(chunk, niter - done)
            params, state, losses = _run_steps(params, state, data, lrs32[done : done + k], h, w, base_scale)
            out.append(np.asarray(losses, np.float64))
            done += k
            bar.set_postfix_str(f"lr={lrs[done - 1]:.3g} loss={out[-1][-1]:.6g}")
            bar.update(k)
    return params, np.concatenate(out)
