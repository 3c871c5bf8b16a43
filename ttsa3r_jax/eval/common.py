"""What every evaluation task shares: the settings swept, the :class:`Setup` (the benchmark's data, the checkpoint
and how the model is called), the :class:`EvalResult` a task returns, model timing and the protocol record's
common entries.

Each task lives in its own module of :mod:`ttsa3r_jax.eval.tasks` with a small frozen ``Config`` holding a
:class:`Setup`, a :class:`~ttsa3r_jax.core.spec.RunSpec` (how each sequence is reconstructed) and the task's own
fields.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

from ..core.gates import DEFAULT_TAU, RULES, check_tau
from ..core.spec import RunSpec, check_count
from ..errors import UserError
from . import dumps

TAU_RULES = ("ttsa3r", "taum")  # rules whose rate depends on tau; the others get one row whatever --tau is
DUMP_FOLDER = "predictions"  # report sub-folder of the per-sequence dumps (--dump)


# ----------------------------------------------------------------------------------------------- settings
@dataclasses.dataclass(frozen=True)
class Setting:
    """One row of a sweep: update rule, tau (None when the rule ignores it), reset interval."""

    update: str
    tau: float | None = None
    reset_every: int | None = None

    @property
    def label(self) -> str:
        text = self.update if self.tau is None else f"{self.update} (tau={self.tau:g})"
        return text if self.reset_every is None else f"{text} + reset@{self.reset_every}"

    @property
    def columns(self) -> dict:
        """The setting's columns of a result row."""
        return {
            "setting": self.label,
            "update": self.update,
            "tau": "" if self.tau is None else self.tau,
            "reset_every": "" if self.reset_every is None else self.reset_every,
        }


def expand_settings(updates: Sequence[str], taus: Sequence[float], reset_every: int | None = None) -> list[Setting]:
    """Every update rule x every tau for rules that use tau (ttsa3r, taum); one setting for the others."""
    if not updates:
        raise UserError("at least one --update rule is needed")
    taus = list(taus) or [DEFAULT_TAU]
    out: list[Setting] = []
    for u in updates:
        if u not in RULES:
            raise UserError(f"unknown update rule {u!r}; valid names: {', '.join(RULES)}")
        for tau in taus if u in TAU_RULES else [None]:
            if tau is not None:
                check_tau(tau)
            s = Setting(u, None if tau is None else float(tau), reset_every)
            if s not in out:
                out.append(s)
    return out


# ------------------------------------------------------------------------------------------------- setup
@dataclasses.dataclass(frozen=True)
class Setup:
    """The part of an evaluation every task shares.

    ``settings``: the rows of the sweep. ``max_frames``: a user cap on frames per clip (a recorded deviation from
    the protocol; recon's protocol max_frames). ``sweep=False``: one plain ``reconstruct`` per setting (same
    numbers, K times the encoder work). ``batch_sequences > 1``: video_depth, pose and monodepth run that many
    clips per call, the batch split over this process's devices (``ttsa3r_jax.sharding``, as ``ttsa3r batch``
    does; metrics equal to float32 rounding). ``dump_dir``: per-sequence prediction files in the official
    scripts' layout (:mod:`ttsa3r_jax.eval.dumps`), one folder per setting.
    """

    dataset: str
    root: str
    checkpoint: str
    settings: tuple[Setting, ...]
    size: int = 512
    max_sequences: int | None = None
    sequences: tuple[str, ...] | None = None
    max_frames: int | None = None
    sweep: bool = True
    batch_sequences: int = 1
    dump_dir: str | None = None
    progress: bool = True

    def __post_init__(self):
        object.__setattr__(self, "settings", tuple(self.settings))
        if self.sequences is not None:
            object.__setattr__(self, "sequences", tuple(self.sequences))
        object.__setattr__(self, "batch_sequences", check_count(self.batch_sequences, "batch_sequences"))

    def dump_folder(self, setting: Setting) -> Path:
        """The official ``--output_dir`` of one setting inside the dump folder."""
        return Path(self.dump_dir) / dumps.setting_slug(setting.label)


def check_dataset(task: str, dataset: str, datasets: Sequence[str]) -> None:
    if dataset not in datasets:
        raise UserError(f"dataset {dataset!r} is not a {task} benchmark; expected one of {', '.join(datasets)}")


def sequence_batches(seqs: list, setup: Setup) -> list:
    """The sequences in consecutive groups of ``setup.batch_sequences`` (one per group by default)."""
    n = setup.batch_sequences
    return [seqs[i : i + n] for i in range(0, len(seqs), n)]


# ------------------------------------------------------------------------------------------------ result
@dataclasses.dataclass
class EvalResult:
    """Summary rows (one per setting, or per setting and length), per-sequence rows and the protocol record."""

    task: str
    dataset: str
    metric_keys: list[str]
    rows: list[dict]
    per_sequence: list[dict]
    protocol: dict
    timing: dict
    primary: list[str] = dataclasses.field(default_factory=list)  # metrics plotted/tabulated for `long`
    lengths: list[int] = dataclasses.field(default_factory=list)


class Timer:
    """Accumulates model wall time and frame counts; the first call (it includes compilation) is kept apart."""

    def __init__(self):
        self.calls: list[tuple[float, int, int]] = []  # (seconds, frames, settings)

    def add(self, seconds: float, frames: int, settings: int):
        self.calls.append((seconds, frames, settings))

    def summary(self) -> dict:
        secs = sum(c[0] for c in self.calls)
        frames = sum(c[1] for c in self.calls)
        setting_frames = sum(c[1] * c[2] for c in self.calls)
        out = {
            "model_calls": len(self.calls),
            "model_seconds": secs,
            "frames": frames,
            "setting_frames": setting_frames,
            "fps": frames / secs if secs > 0 else float("nan"),
            "setting_fps": setting_frames / secs if secs > 0 else float("nan"),
            "first_call_seconds": self.calls[0][0] if self.calls else float("nan"),
        }
        warm = self.calls[1:]
        wsecs = sum(c[0] for c in warm)
        out["fps_after_first_call"] = sum(c[1] for c in warm) / wsecs if warm and wsecs > 0 else float("nan")
        return out


def progress(iterable, enabled: bool, **kw):
    """``iterable`` with a tqdm progress bar where ``enabled``."""
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, **kw)


def base_protocol(task: str, setup: Setup, spec: RunSpec, settings: Sequence[Setting] | None = None) -> dict:
    """The protocol record's entries every task writes (``settings``: the rows run, by default the setup's)."""
    settings = setup.settings if settings is None else settings
    resets = sorted({s.reset_every for s in settings if s.reset_every is not None})
    execution = (
        "reconstruct_sweep (encoder shared by all settings)" if setup.sweep else "one reconstruct call per setting"
    )
    if setup.batch_sequences > 1:
        execution += f"; {setup.batch_sequences} sequences per call (video_depth/pose), batch split over the devices"
    revisit = 1
    if spec.revisit > 1:
        revisit = f"each clip fed {spec.revisit} times, the last pass scored"
        revisit += "; state frozen after the first pass" if spec.freeze else ""
    return {
        "task": task,
        "dataset": setup.dataset,
        "root": str(setup.root),
        "image_size": setup.size,
        "settings": [s.label for s in settings],
        "execution": execution,
        "reset_every": resets[0] if len(resets) == 1 else (resets or None),
        "reset_pose_after_reset": (
            "each rule's official path (cut3r/ttt3r: pose_token parameter; "
            "ttsa3r/taum/scum: read from the reset memory)"
        )
        if resets
        else "n/a (no resets)",
        "max_sequences": setup.max_sequences,
        "sequences_requested": list(setup.sequences) if setup.sequences else None,
        "max_frames_cap": setup.max_frames,
        "revisit": revisit,
        "prediction_dumps": (
            f"{DUMP_FOLDER}/<setting>/ in the official scripts' layout (eval/README.md)"
            if setup.dump_dir is not None
            else None
        ),
    }
