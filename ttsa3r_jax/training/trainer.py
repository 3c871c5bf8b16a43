"""Train CUT3R on synthetic sequences: the recurrent scan differentiated end to end (truncated at the clip length),
optax AdamW with warm-up + cosine decay and global-norm clipping, orbax checkpoints with exact resume.

Everything a step depends on is in the checkpoint: parameters, optimizer state, the PRNG key and the data position
(the index of the next training sequence). Step ``k``'s batch is a pure function of ``(key after k steps, data
position)``, so a run stopped after step k and resumed continues exactly as the uninterrupted run would (bit for
bit on CPU: the same compiled program sees the same inputs).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import os
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..core.sequence import train_forward
from ..core.spec import RunSpec
from ..errors import UserError
from ..eval.sequence_metrics import depth_errors, trajectory_errors
from ..geometry import pose_encoding_to_c2w
from ..model.config import ModelConfig
from ..model.network import random_params
from ..synthetic.clips import VAL_SEED_BASE, render_clip
from . import losses, xla_options
from .recipes import TrainConfig, model_preset

# ---------------------------------------------------------------------------------------------------------------
# data


def batch_plan(tc: TrainConfig, key, data_index: int):
    """The clips of one batch: ``[(seed, stride, start)]`` from the step's key and the data position."""
    k1, k2 = jax.random.split(key)
    strides = np.asarray(jax.random.randint(k1, (tc.batch_size,), 1, tc.max_stride + 1))
    starts = np.asarray(jax.random.randint(k2, (tc.batch_size,), 0, max(tc.max_start, 1)))
    return [(int(data_index + b) % VAL_SEED_BASE, int(strides[b]), int(starts[b])) for b in range(tc.batch_size)]


def make_batch(tc: TrainConfig, plan) -> dict:
    clips = [render_clip(seed, tc.clip_len, tc.size, stride, start) for seed, stride, start in plan]
    return {k: np.stack([c[k] for c in clips]) for k in ("images", "depth", "cam_to_world", "intrinsics")}


# ---------------------------------------------------------------------------------------------------------------
# model forward over a clip (differentiable)

HEAD_KEYS = ("pts3d_in_self_view", "conf_self", "pts3d_in_other_view", "conf", "camera_pose", "rgb")
#: how a training clip is reconstructed: CUT3R's own update (the objective trains the network, not a gate)
TRAIN_SPEC = RunSpec(update="cut3r", outputs=HEAD_KEYS)


def forward_clip(params, cfg: ModelConfig, images):
    """``images (T, H, W, 3)`` -> per-view head outputs stacked on T: :func:`ttsa3r_jax.forward` as
    ``TRAIN_SPEC`` says (CUT3R's update, differentiated through its ``lax.scan``; the head outputs of
    :data:`HEAD_KEYS` only, so the program drops the gate signals and derived outputs the loss does not read),
    and ``pose_quat_norm (T,)``, the pose head's quaternion norm before normalisation."""
    _, out = train_forward(params, cfg, images, TRAIN_SPEC)
    return out


def batch_loss(params, cfg: ModelConfig, batch: dict, metric: bool):
    def one(images, depth, c2w, K):
        pred = forward_clip(params, cfg, images)
        total, parts = losses.cut3r_loss(
            pred, dict(images=images, depth=depth, cam_to_world=c2w, intrinsics=K), metric=metric
        )
        return total, dict(parts, quat_norm=jax.lax.stop_gradient(jnp.mean(pred["pose_quat_norm"])))

    total, parts = jax.vmap(one)(batch["images"], batch["depth"], batch["cam_to_world"], batch["intrinsics"])
    return jnp.mean(total), jax.tree_util.tree_map(jnp.mean, parts)


def regauge_pose_quaternion(params, scale):
    """Multiply the pose head's quaternion outputs (the last layer's columns 3:7 and their bias) by ``scale > 0``.

    The camera pose is unchanged (the quaternion is normalised), but its gradient is not: it flows through the
    normalisation scaled by 1 / |raw quaternion|. Trained as CUT3R is, the first view's pose is always the
    identity, which pushes the raw real part up without bound (measured here: |q| 56-160 after 5,000-13,000
    steps), and the rotation of the later views then hardly moves (two fixed clips: 84 -> 36 degrees of error in
    400 steps at that norm, 84 -> 1 degree in 100 steps after rescaling it to 1; training/README.md).
    ``TrainConfig.pose_gauge`` applies this after every step with ``scale = 1 / (the batch's mean |raw q|)``."""
    from flax.traverse_util import flatten_dict, unflatten_dict

    flat = flatten_dict(params)
    hits = 0
    for path in list(flat):
        if path[-4:-1] == ("pose_head", "mlp", "fc2") and path[-1] in ("kernel", "bias"):
            flat[path] = flat[path].at[..., 3:7].multiply(jnp.asarray(scale, flat[path].dtype))
            hits += 1
    if not hits:
        raise ValueError("no pose head in these parameters")
    return unflatten_dict(flat)


# ---------------------------------------------------------------------------------------------------------------
# optimizer and state


def make_schedule(tc: TrainConfig):
    return optax.warmup_cosine_decay_schedule(
        0.0, tc.lr, min(tc.warmup, tc.steps), max(tc.steps, tc.warmup + 1), tc.min_lr
    )


def make_optimizer(tc: TrainConfig):
    decay_mask = lambda params: jax.tree_util.tree_map(lambda p: p.ndim >= 2, params)  # no decay: biases, norms
    return optax.chain(
        optax.clip_by_global_norm(tc.clip_norm),
        optax.adamw(make_schedule(tc), b1=0.9, b2=tc.b2, weight_decay=tc.weight_decay, mask=decay_mask),
    )


def init_state(tc: TrainConfig, warm_start: bool = True) -> dict:
    """The state at step 0: random parameters, or with ``tc.init_from`` (and ``warm_start``) the parameters of
    another run's checkpoint; the optimizer state, key and data position are always fresh."""
    cfg = model_preset(tc.model)
    key = jax.random.PRNGKey(tc.seed)
    key, init_key = jax.random.split(key)
    params = random_params(cfg, seed=int(jax.random.randint(init_key, (), 0, 2**31 - 1)), hw=tc.size)
    if tc.init_from and warm_start:
        params = warm_start_params(tc.init_from, tc.model, params)
    opt_state = make_optimizer(tc).init(params)
    return dict(
        params=params,
        opt_state=opt_state,
        key=key,
        step=jnp.zeros((), jnp.int32),
        data_index=jnp.zeros((), jnp.int64 if jax.config.jax_enable_x64 else jnp.int32),
    )


def parse_init_from(spec: str):
    """``"DIR"`` -> ``(DIR, None)`` (the latest checkpoint), ``"DIR@STEP"`` -> ``(DIR, STEP)``."""
    run_dir, _, step = spec.rpartition("@") if "@" in spec else (spec, "", "")
    if step and not step.isdigit():
        raise UserError(f"init_from: expected DIR or DIR@STEP, got {spec!r}")
    return run_dir, int(step) if step else None


def warm_start_params(spec: str, model: str, template):
    """Parameters of the run ``spec`` ("DIR" for its latest checkpoint, "DIR@STEP"), or of a model: an official
    checkpoint file (e.g. the bundled default ``ttsa3r_jax/examples/default_model/cut3r_small_synthetic.pth``) or a
    converted directory ("DIR" holding ``config.json``), checked against ``template`` (same model preset, same tree
    and shapes)."""
    run_dir, step = parse_init_from(spec)
    if is_model_dir(run_dir):
        from ..loading import load_model

        if step is not None:
            raise UserError(f"init_from: {run_dir} is a model directory, which has no steps (drop '@{step}')")
        # (a .pth records no encoder_fp16_rope: the recipe's)
        loaded = load_model(run_dir, encoder_fp16_rope=model_preset(model).encoder_fp16_rope)
        if loaded.cfg != model_preset(model):
            raise UserError(f"init_from: the model in {run_dir} is not the {model!r} architecture")
        params = jax.tree_util.tree_map(jnp.asarray, loaded.params)
    elif not (Path(run_dir) / "train_config.json").is_file():
        raise UserError(
            f"init_from: {run_dir} holds no training run (train_config.json missing) and no model (config.json missing)"
        )
    else:
        src, _, params, _ = load_run(run_dir, step)
        if src.model != model:
            raise UserError(f"init_from: {run_dir} trained model {src.model!r}, this recipe trains {model!r}")
    shapes = lambda tree: jax.tree_util.tree_map(np.shape, tree)
    if jax.tree_util.tree_structure(params) != jax.tree_util.tree_structure(template) or shapes(params) != shapes(
        template
    ):
        raise UserError(f"init_from: the parameters in {run_dir} do not fit model {model!r}")
    return params


def is_model_dir(path) -> bool:
    """A model to start from and not a run: an official checkpoint file (e.g. the bundled default model's .pth) or
    a converted directory (``config.json``), as :func:`ttsa3r_jax.load_model` reads them."""
    path = Path(path)
    return path.is_file() or ((path / "config.json").is_file() and not (path / "train_config.json").is_file())


# Recipe fields the compiled training step never reads (data sampling, checkpoints, validation, logging; image size
# and clip length reach it as the batch's shapes). Every other field, including any added later, keys the cache.
_NOT_IN_STEP = (
    "size",
    "clip_len",
    "seed",
    "max_stride",
    "max_start",
    "ckpt_every",
    "keep",
    "val_every",
    "val_sequences",
    "val_len",
    "log_every",
    "init_from",
)


def make_train_step(tc: TrainConfig):
    """The jitted step of a recipe (cached on the fields it reads: runs whose recipes differ only in checkpoint,
    validation or data settings share one compiled program in a process)."""
    defaults = TrainConfig()
    return _train_step(
        dataclasses.replace(tc, **{name: getattr(defaults, name) for name in _NOT_IN_STEP}), xla_options.settings()
    )


@functools.lru_cache(maxsize=8)
def _train_step(tc: TrainConfig, compile_settings: tuple = ()):
    """``compile_settings``: :func:`xla_options.settings`, only a cache key."""
    cfg = model_preset(tc.model)
    opt = make_optimizer(tc)
    schedule = make_schedule(tc)

    @xla_options.jit
    def train_step(state, batch):
        (loss, parts), grads = jax.value_and_grad(batch_loss, has_aux=True)(state["params"], cfg, batch, tc.metric)
        updates, opt_state = opt.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        if tc.pose_gauge:
            params = regauge_pose_quaternion(params, 1.0 / jnp.maximum(parts["quat_norm"], 1e-6))
        parts = dict(parts, grad_norm=optax.tree.norm(grads), lr=schedule(state["step"]))
        new = dict(
            state,
            params=params,
            opt_state=opt_state,
            step=state["step"] + 1,
            data_index=state["data_index"] + tc.batch_size,
        )
        return new, parts

    return train_step


def next_key(state):
    """The step's data key and the carried key (split once per step)."""
    key, sub = jax.random.split(state["key"])
    return key, sub


# ---------------------------------------------------------------------------------------------------------------
# evaluation


def sequence_metrics(pred: dict, seq: dict) -> dict:
    """Depth Abs Rel and delta < 1.25 after one median scale per sequence, and ATE (Sim(3) Umeyama) in % of the
    trajectory's extent (largest distance between two ground-truth camera centres), of one sequence."""
    depth, _ = depth_errors(np.asarray(pred["pts3d_in_self_view"][..., 2]), seq["depth"])
    traj = trajectory_errors(np.asarray(pose_encoding_to_c2w(pred["camera_pose"])), seq["cam_to_world"])
    return dict(abs_rel=depth["abs_rel"], delta=depth["delta"], ate=traj["ate"], ate_pct=traj["ate_pct"])


def validation_sequences(tc: TrainConfig):
    return [render_clip(VAL_SEED_BASE + i, tc.val_len, tc.size, stride=2) for i in range(tc.val_sequences)]


forward_jit = xla_options.lazy_jit(forward_clip, static_argnums=1)
_seq_loss_jit = xla_options.lazy_jit(losses.cut3r_loss, static_argnums=2)


def validate(params, cfg, tc: TrainConfig, seqs) -> dict:
    """Loss and metrics on held-out sequences (one forward each; the loss is computed from its predictions)."""
    totals, metrics = [], []
    for s in seqs:
        pred = forward_jit(params, cfg, jnp.asarray(s["images"]))
        gt = {k: jnp.asarray(s[k]) for k in ("images", "depth", "cam_to_world", "intrinsics")}
        totals.append(float(_seq_loss_jit(pred, gt, tc.metric)[0]))
        metrics.append(sequence_metrics(pred, s))
    return dict(
        val_loss=float(np.mean(totals)),
        val_abs_rel=float(np.mean([m["abs_rel"] for m in metrics])),
        val_delta=float(np.mean([m["delta"] for m in metrics])),
        val_ate_pct=float(np.nanmean([m["ate_pct"] for m in metrics])),
    )


# ---------------------------------------------------------------------------------------------------------------
# checkpoints


def _manager(ckpt_dir: Path, tc: TrainConfig):
    import orbax.checkpoint as ocp

    opts = ocp.CheckpointManagerOptions(
        max_to_keep=tc.keep, save_interval_steps=1, enable_async_checkpointing=False, create=True
    )
    return ocp.CheckpointManager(ckpt_dir.resolve(), options=opts)


def _save(mgr, state):
    import orbax.checkpoint as ocp

    step = int(state["step"])
    mgr.save(step, args=ocp.args.StandardSave(jax.tree_util.tree_map(np.asarray, state)), force=True)
    mgr.wait_until_finished()


def _restore(mgr, template, step=None):
    import orbax.checkpoint as ocp

    step = mgr.latest_step() if step is None else step
    abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), template)
    restored = mgr.restore(step, args=ocp.args.StandardRestore(abstract))
    return jax.tree_util.tree_map(jnp.asarray, restored)


# ---------------------------------------------------------------------------------------------------------------
# the run

METRIC_FIELDS = (
    "step",
    "loss",
    "conf",
    "pose",
    "rgb",
    "regr_self",
    "regr_cross",
    "grad_norm",
    "lr",
    "seconds",
    "val_loss",
    "val_abs_rel",
    "val_delta",
    "val_ate_pct",
    "pose_rot",
    "quat_norm",
)


def _prefetch(fn, items):
    """Yield ``fn(item)`` for each item, computing the next one in a background thread (numpy releases the GIL)."""
    from concurrent.futures import ThreadPoolExecutor

    items = iter(items)
    with ThreadPoolExecutor(1) as pool:
        nxt = None
        try:
            first = next(items)
        except StopIteration:
            return
        nxt = pool.submit(fn, first)
        for item in items:
            cur, nxt = nxt, pool.submit(fn, item)
            yield cur.result()
        yield nxt.result()


def train(
    tc: TrainConfig,
    out: os.PathLike,
    resume: bool = False,
    stop_at: int | None = None,
    progress: bool = True,
    on_step: Callable | None = None,
) -> dict:
    """Run (or resume) training into ``out``: ``checkpoints/``, ``train_config.json``, ``metrics.csv``,
    ``loss.png``. ``stop_at``: stop after this step (as if interrupted; the schedule still spans ``tc.steps``).
    Returns the final state and the last metrics."""
    out = Path(out)
    cfg_path = out / "train_config.json"
    if resume:
        if not cfg_path.is_file():
            raise FileNotFoundError(f"--resume: no run to resume in {out} (train_config.json missing)")
        saved = TrainConfig.from_json(cfg_path.read_text())
        tc = dataclasses.replace(saved, steps=tc.steps)  # the saved recipe wins; --steps may extend it
        if tc != saved:  # a longer run: the cosine decay is stretched from here on (warm-up steps unchanged)
            cfg_path.write_text(tc.to_json())
    else:
        if out.exists() and any(out.iterdir()):
            raise FileExistsError(f"{out} already exists and is not empty (use --resume to continue a run)")
        state = init_state(tc)  # before writing anything: a bad init_from leaves no half-made run
        out.mkdir(parents=True, exist_ok=True)
        cfg_path.write_text(tc.to_json())
    cfg = model_preset(tc.model)
    mgr = _manager(out / "checkpoints", tc)
    if resume:
        restoring = mgr.latest_step() is not None
        state = init_state(tc, warm_start=not restoring)
        if restoring:
            state = _restore(mgr, state)
    start = int(state["step"])
    rows = _read_metrics(out / "metrics.csv", upto=start)
    _write_metrics(out / "metrics.csv", rows)
    train_step = make_train_step(tc)
    val_seqs = validation_sequences(tc)
    end = min(tc.steps, stop_at) if stop_at is not None else tc.steps

    # the key schedule is deterministic: precompute each step's data key from the carried key
    def plans(key=state["key"], index=int(state["data_index"])):
        for _ in range(start, end):
            key, sub = jax.random.split(key)
            yield batch_plan(tc, sub, index)
            index += tc.batch_size

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=end, initial=start, desc="train", unit="step", dynamic_ncols=True)
    last = {}
    t0 = time.perf_counter()
    try:
        for batch in _prefetch(lambda plan: make_batch(tc, plan), plans()):
            key, _ = next_key(state)
            state, parts = train_step(dict(state, key=key), {k: jnp.asarray(v) for k, v in batch.items()})
            step = int(state["step"])
            row = {k: float(parts[k]) for k in METRIC_FIELDS if k in parts}  # the step's own columns
            row.update(step=step, loss=float(parts["total"]), seconds=round(time.perf_counter() - t0, 3))
            if val_seqs and (step % tc.val_every == 0 or step == end):
                row.update(validate(state["params"], cfg, tc, val_seqs))
            rows.append(row)
            last = row
            if step % tc.ckpt_every == 0 or step == end:
                _save(mgr, state)
                _write_metrics(out / "metrics.csv", rows)
                plot_losses(rows, out / "loss.png")
            if bar is not None:
                bar.set_postfix(loss=f"{row['loss']:.3f}", val=f"{row.get('val_loss', float('nan')):.3f}")
                bar.update(1)
            if on_step is not None:
                on_step(step, row)
    finally:
        if bar is not None:
            bar.close()
        _write_metrics(out / "metrics.csv", rows)
        mgr.close()
    return dict(state=state, metrics=last, config=tc, model_config=cfg)


def _read_metrics(path: Path, upto: int) -> list:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        rows = [{k: (float(v) if v not in ("", None) else None) for k, v in r.items()} for r in csv.DictReader(f)]
    rows = [{k: v for k, v in r.items() if v is not None} for r in rows]
    for r in rows:
        r["step"] = int(r["step"])
    return [r for r in rows if r["step"] <= upto]


def _write_metrics(path: Path, rows: list) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=METRIC_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in METRIC_FIELDS})
    os.replace(tmp, path)


def plot_losses(rows: list, path: Path) -> None:
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r["step"] for r in rows])
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for key in ("loss", "conf", "pose", "rgb"):
        y = np.array([r[key] for r in rows])
        k = max(1, len(y) // 50)
        smooth = np.convolve(y, np.ones(k) / k, mode="valid")
        axes[0].plot(steps[k - 1 :], smooth, label=key)
    axes[0].set_title("training loss (moving mean)")
    axes[0].set_xlabel("step")
    axes[0].legend()
    val = [r for r in rows if "val_loss" in r]
    if val:
        vs = [r["step"] for r in val]
        axes[1].plot(vs, [r["val_loss"] for r in val], "o-", label="val loss")
        axes[1].set_title("held-out loss")
        axes[1].set_xlabel("step")
        axes[2].plot(vs, [r["val_abs_rel"] for r in val], "o-", label="depth Abs Rel")
        axes[2].plot(vs, [r["val_delta"] for r in val], "o-", label="delta < 1.25")
        axes[2].plot(vs, [r["val_ate_pct"] / 100 for r in val], "o-", label="ATE / extent")
        axes[2].set_title("held-out metrics")
        axes[2].set_xlabel("step")
        axes[2].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def load_run(run_dir: os.PathLike, step: int | None = None):
    """``(train config, model config, params, step)`` of a run's latest (or given) checkpoint."""
    run_dir = Path(run_dir)
    tc = TrainConfig.from_json((run_dir / "train_config.json").read_text())
    mgr = _manager(run_dir / "checkpoints", tc)
    try:
        if mgr.latest_step() is None:
            raise FileNotFoundError(f"{run_dir} has no checkpoint yet")
        state = _restore(mgr, init_state(tc, warm_start=False), step)
    finally:
        mgr.close()
    return tc, model_preset(tc.model), state["params"], int(state["step"])
