"""Training recipes: the architectures this machine can train (:func:`model_preset`), the hyperparameters of a run
(:class:`TrainConfig`, saved as ``train_config.json``) and the named presets (:data:`TRAIN_PRESETS`,
:func:`train_config`)."""

from __future__ import annotations

import dataclasses
import json

from ..errors import UserError
from ..model.config import ModelConfig


def model_preset(name: str) -> ModelConfig:
    """Architectures of the official family that this CPU can train (linear head, RGB and pose heads)."""
    common = dict(
        freeze="none",
        pos_embed="RoPE100",
        rgb_head=True,
        pose_head=True,
        head_type="linear",
        output_mode="pts3d+pose",
        landscape_only=False,
        state_pe="2d",
        patch_size=16,
        encoder_fp16_rope=False,
    )
    if name == "tiny":  # tests: a few seconds per step
        cfg = ModelConfig(
            **common,
            enc_embed_dim=64,
            enc_depth=1,
            enc_num_heads=4,
            dec_embed_dim=32,
            dec_depth=2,
            dec_num_heads=2,
            state_dec_num_heads=2,
            state_size=16,
            local_mem_size=8,
            ray_enc_depth=0,
            img_size=(32, 32),
        )
    elif name == "small":  # the bundled default: 3.6 M parameters
        cfg = ModelConfig(
            **common,
            enc_embed_dim=128,
            enc_depth=4,
            enc_num_heads=4,
            dec_embed_dim=64,
            dec_depth=4,
            dec_num_heads=4,
            state_dec_num_heads=4,
            state_size=64,
            local_mem_size=64,
            ray_enc_depth=0,
            img_size=(128, 128),
        )
    elif name == "base":  # a mid-size model (42.7 M parameters; too big to bundle)
        cfg = ModelConfig(
            **common,
            enc_embed_dim=256,
            enc_depth=6,
            enc_num_heads=8,
            dec_embed_dim=256,
            dec_depth=6,
            dec_num_heads=8,
            state_dec_num_heads=8,
            state_size=64,
            local_mem_size=64,
            ray_enc_depth=0,
            img_size=(128, 128),
        )
    else:
        raise UserError(f"unknown training config {name!r}; expected one of {', '.join(TRAIN_PRESETS)}")
    cfg.validate()
    return cfg


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyperparameters of a run (saved as ``train_config.json`` in the output directory)."""

    model: str = "small"
    size: tuple = (128, 128)
    clip_len: int = 4  # views per training clip (the scan is truncated here)
    batch_size: int = 2
    steps: int = 2000
    lr: float = 3e-4
    min_lr: float = 1e-5
    warmup: int = 100
    weight_decay: float = 0.05
    clip_norm: float = 1.0
    b2: float = 0.95
    seed: int = 0
    max_stride: int = 3  # frames between consecutive views of a clip: 1..max_stride
    max_start: int = 48  # clips start at a random frame of the path, below this
    metric: bool = True  # synthetic depth is metric: '?avg_dis' keeps the prediction's scale
    ckpt_every: int = 50
    keep: int = 3
    val_every: int = 100
    val_sequences: int = 4  # 0: no validation
    val_len: int = 8
    log_every: int = 1
    init_from: str = ""  # warm start: a run directory (its latest checkpoint) or "DIR@STEP"; "" = random
    pose_gauge: bool = False  # keep the pose head's raw quaternion norm near 1 (see regauge_pose_quaternion)

    def __post_init__(self):
        object.__setattr__(self, "size", tuple(int(v) for v in self.size))
        for name in (
            "clip_len",
            "batch_size",
            "steps",
            "ckpt_every",
            "keep",
            "val_every",
            "max_stride",
            "val_len",
            "log_every",
            "max_start",
        ):
            if int(getattr(self, name)) < 1:
                raise UserError(f"{name} must be >= 1, got {getattr(self, name)}")
        if any(s % 16 or s < 16 for s in self.size):
            raise UserError(f"image size must be multiples of 16, got {self.size}")

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)

    @classmethod
    def from_json(cls, text: str) -> TrainConfig:
        return cls(**json.loads(text))


TRAIN_PRESETS = {
    "tiny": TrainConfig(
        model="tiny",
        size=(32, 32),
        clip_len=3,
        batch_size=1,
        steps=200,
        lr=1e-3,
        warmup=10,
        ckpt_every=20,
        val_every=50,
        val_sequences=2,
        val_len=3,
        max_start=16,
    ),
    "small": TrainConfig(model="small"),
    # the bundled default's two stages (training/README.md): single views (stopped at step 5200), then clips
    # warm-started from them (--init-from); and a third-stage probe with the pose quaternion kept in gauge (not
    # in the bundle)
    "small-mono": TrainConfig(
        model="small", clip_len=1, batch_size=8, lr=1e-3, steps=6000, metric=False, val_every=200
    ),
    "small-clips": TrainConfig(model="small", lr=5e-4, steps=12000, metric=False, val_every=200),
    "small-clips-gauge": TrainConfig(model="small", lr=5e-4, steps=10000, metric=False, val_every=200, pose_gauge=True),
    # a probe from the bundled default (--init-from ttsa3r_jax/examples/default_model/cut3r_small_synthetic.pth):
    # consecutive frames only, the quaternion in gauge (training/README.md; not bundled)
    "small-consecutive-gauge": TrainConfig(
        model="small",
        lr=3e-4,
        steps=9000,
        metric=False,
        val_every=500,
        ckpt_every=500,
        keep=20,
        max_stride=1,
        pose_gauge=True,
    ),
    "base": TrainConfig(model="base", lr=2e-4),
    # one accelerator run of the bundled architecture (benchmarks/gpu_recipe.py, ~8 minutes, time-boxed there):
    # 13,500 steps of 128 clips of 4 views = 6.9M views, 50x the bundled default's CPU stages (5,200 x 8 single
    # views + 12,000 x 2 x 4 = 137,600 views); not yet run on an accelerator
    "small-gpu": TrainConfig(
        model="small", batch_size=128, lr=1e-3, warmup=300, steps=13500, metric=False, val_every=500, ckpt_every=500
    ),
}


def train_config(name: str, **overrides) -> TrainConfig:
    if name not in TRAIN_PRESETS:
        raise UserError(f"unknown training config {name!r}; expected one of {', '.join(TRAIN_PRESETS)}")
    return dataclasses.replace(TRAIN_PRESETS[name], **overrides)
