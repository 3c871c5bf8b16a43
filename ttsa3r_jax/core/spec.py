"""The run specification: one frozen, hashable :class:`RunSpec` says *how* a sequence is reconstructed.

It holds the update rule and its settings (a tuple in any of the four gate fields makes a sweep of K settings),
the resets, the pose after a reset, the pose chaining, what a read-only view does, the revisit passes, the outputs
and the states returned, and how stacked videos or settings share one program. It checks itself once, on
construction (one :class:`~ttsa3r_jax.errors.UserError` per bad field, naming it), normalises what it holds
(sorted tuples, enum values) and derives the step's static options (:meth:`RunSpec.step_options`). Variants come
from :meth:`RunSpec.replace`. Every layer takes the spec whole: the chunk program, :func:`ttsa3r_jax.forward`,
the ``Reconstructor``, the run writer's provenance, the command line's ``RunOptions``, batch and the evaluation.

The modes are enums, each resolved by one function (:func:`~ttsa3r_jax.core.stacking.resolve_stacking` chooses
between ``vmap`` and ``lax.map`` for the backend, :func:`resolve_reset_pose` maps the pose after a reset to the
step's flag).
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import jax
import numpy as np

from ..errors import UserError
from . import gates as gates_lib
from .predictions import GATE_OUTPUTS, OUTPUTS, STATE_OUTPUTS, heads_for
from .stacking import Stacking


class PoseChaining(enum.Enum):
    """How the poses of the chunks between resets join into one world frame."""

    ANCHORED = "anchored"  # chunk k starts at the last pose of chunk k-1, its own first pose divided out
    TTT3R_DEMO = "ttt3r_demo"  # TTT3R demo.prepare_output: left-multiplied by the earlier reset views' poses


class ReadOnly(enum.Enum):
    """What a view that does not write (``write_mask`` False, or no image) does to the carry."""

    FREEZE = "freeze"  # the whole carry stays as it was
    OFFICIAL = "official"  # each rule's official code: TTSA3R's still gates the state, freezes only the memory


class ResetPose(enum.Enum):
    """The pose token of the view after a reset."""

    RULE = "rule"  # each rule's official code: cut3r/ttt3r the pose_token parameter, the TTSA3R family inquire
    TOKEN = "token"  # the pose_token parameter (TTT3R forward_recurrent_lighter)
    INQUIRE = "inquire"  # a read of the reset memory (TTSA3R forward_recurrent)


def _enum(kind: type[enum.Enum], value, name: str) -> enum.Enum:
    if isinstance(value, kind):
        return value
    try:
        return kind(value)
    except ValueError:
        names = ", ".join(repr(m.value) for m in kind)
        raise UserError(f"{name} must be one of {names}, got {value!r}") from None


def check_count(value, name: str, *, allow_none: bool = False) -> int | None:
    """The one check of a positive integer setting: an ``int`` >= 1 (``None`` where ``allow_none``)."""
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        extra = " or None" if allow_none else ""
        raise UserError(f"{name} must be an integer >= 1{extra}, got {value!r}")
    return int(value)


def check_resets(value, num_frames: int | None = None) -> tuple[int, ...]:
    """Reset frame indices, after which state and memory reset (None or empty: none); a comma-separated string is
    accepted. Returns them sorted and unique."""
    if value is None:
        return ()
    if isinstance(value, str):
        value = [r for r in value.split(",") if r.strip()]
    try:
        out = sorted({int(r) for r in value})
    except (TypeError, ValueError):
        raise UserError(f"resets must be frame indices (integers), got {value!r}") from None
    if any(r < 0 for r in out) or (num_frames is not None and any(r >= num_frames for r in out)):
        where = f"[0, {num_frames})" if num_frames is not None else ">= 0"
        raise UserError(f"reset frame indices must lie in {where}, got {out}")
    return tuple(out)


def check_outputs(outputs, return_states: bool = False) -> tuple[str, ...] | None:
    """Requested outputs as a sorted tuple (None: all of them); a comma-separated string is accepted."""
    if outputs is None:
        return None
    if isinstance(outputs, str):
        outputs = [o for o in outputs.split(",") if o]
    outputs = tuple(sorted(set(outputs)))
    allowed = tuple(OUTPUTS) + (STATE_OUTPUTS if return_states else ())
    bad = [o for o in outputs if o not in allowed]
    if bad or not outputs:
        raise UserError(f"unknown output(s) {', '.join(bad) or '(none requested)'}; choose from {', '.join(allowed)}")
    return outputs


def _check_flag(value, name: str) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise UserError(f"{name} must be True or False, got {value!r}")
    return bool(value)


GATE_FIELDS = ("update", "tau", "fusion", "abs_after_mean")


def _gate_column(value, name: str):
    """A gate field: a scalar, or a tuple of settings (a sweep; lists and 1-D arrays become tuples)."""
    if isinstance(value, list | tuple) or (not isinstance(value, str) and np.ndim(value) == 1):
        items = tuple(np.asarray(value).tolist()) if not isinstance(value, list | tuple) else tuple(value)
        if not items:
            raise UserError(f"{name}: a sweep lists at least one setting, got an empty list")
        return items
    return value


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """How a sequence is reconstructed (module docstring). Every field has the paper's and the command line's
    default: TTSA3R with tau = 1.5 and fusion ``mul``.

    ``update``: cut3r | ttt3r | ttsa3r | taum | scum. ``tau``: TAUM's threshold (a finite number >= 0).
    ``fusion``: mul | avg | max | min (TTSA3R's fusion of its temporal and spatial rates). ``abs_after_mean``:
    ``|mean(logits)|`` (official code) or ``mean(|logits|)`` (paper). Any of these four may be a tuple: a sweep
    of K settings (tuples broadcast; length 1 or a common length).
    ``reset_every=N``: reset state and memory after every N-th view; ``resets``: after these frame indices (in
    every revisit pass). ``reset_pose``: the pose token after a reset (:class:`ResetPose`). ``pose_chaining``:
    :class:`PoseChaining`. ``read_only``: :class:`ReadOnly`. ``revisit=R``: the frames R times (the official
    demo's and eval's ``--revisit``), the last pass returned; ``freeze``: the passes after the first do not
    write. ``outputs``: the names to compute and return (None: all). ``return_states``: also the per-view states
    (``STATE_OUTPUTS``). ``return_final_state``: the state after the last view as ``pred.final_state``.
    ``stacking``: :class:`Stacking`.
    """

    update: Any = gates_lib.DEFAULT_RULE
    tau: Any = gates_lib.DEFAULT_TAU
    fusion: Any = gates_lib.DEFAULT_FUSION
    abs_after_mean: Any = True
    reset_every: int | None = None
    resets: tuple[int, ...] = ()
    reset_pose: ResetPose = ResetPose.RULE
    pose_chaining: PoseChaining = PoseChaining.ANCHORED
    read_only: ReadOnly = ReadOnly.FREEZE
    revisit: int = 1
    freeze: bool = False
    outputs: tuple[str, ...] | None = None
    return_states: bool = False
    return_final_state: bool = False
    stacking: Stacking = Stacking.AUTO

    def __post_init__(self):
        put = lambda name, value: object.__setattr__(self, name, value)
        columns = {name: _gate_column(getattr(self, name), name) for name in GATE_FIELDS}
        lengths = {name: len(col) for name, col in columns.items() if isinstance(col, tuple)}
        if lengths and len(set(lengths.values()) - {1}) > 1:
            raise UserError(f"gate sweep lists must have length 1 or a common length; got lengths {lengths}")
        for name in GATE_FIELDS:
            col = columns[name]
            items = col if isinstance(col, tuple) else (col,)
            checked = tuple(_check_gate_value(name, v) for v in items)
            put(name, checked if isinstance(col, tuple) else checked[0])
        put("reset_every", check_count(self.reset_every, "reset_every", allow_none=True))
        put("resets", check_resets(self.resets))
        put("reset_pose", _enum(ResetPose, "rule" if self.reset_pose is None else self.reset_pose, "reset_pose"))
        put("pose_chaining", _enum(PoseChaining, self.pose_chaining, "pose_chaining"))
        put("read_only", _enum(ReadOnly, self.read_only, "read_only"))
        put("revisit", check_count(self.revisit, "revisit"))
        for name in ("freeze", "return_states", "return_final_state"):
            put(name, _check_flag(getattr(self, name), name))
        put("outputs", check_outputs(self.outputs, self.return_states))
        put("stacking", _enum(Stacking, "auto" if self.stacking is None else self.stacking, "stacking"))

    def replace(self, **changes) -> RunSpec:
        """A copy with ``changes`` (checked like a new spec)."""
        return dataclasses.replace(self, **changes)

    # --- the gate -----------------------------------------------------------------------------------------------
    @property
    def sweep(self) -> bool:
        """Whether the gate fields list several settings (a leading K axis on every output)."""
        return any(isinstance(getattr(self, name), tuple) for name in GATE_FIELDS)

    @property
    def num_settings(self) -> int:
        """K: the settings of a sweep (1 for a single run)."""
        return max((len(getattr(self, n)) for n in GATE_FIELDS if isinstance(getattr(self, n), tuple)), default=1)

    def settings(self) -> list[dict]:
        """The K settings of the gate, each ``{update, tau, fusion, abs_after_mean}``."""
        k = self.num_settings
        cols = {
            n: getattr(self, n) if isinstance(getattr(self, n), tuple) else (getattr(self, n),) for n in GATE_FIELDS
        }
        return [{n: (c * k if len(c) == 1 else c)[i] for n, c in cols.items()} for i in range(k)]

    def gate(self) -> gates_lib.GateConfig:
        """The gate as arrays: scalars for a single run, a leading K axis for a sweep."""
        if not self.sweep:
            return gates_lib.gate_config(self.update, self.tau, self.fusion, self.abs_after_mean)
        rows = [gates_lib.gate_config(**s) for s in self.settings()]
        return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *rows)

    def stacked_gate(self) -> gates_lib.GateConfig:
        """The gate with a leading K axis whatever the spec (K = 1 for a single run): the recurrence's layout."""
        gate = self.gate()
        return gate if self.sweep else jax.tree_util.tree_map(lambda x: x[None], gate)

    @property
    def static_rule(self) -> str | None:
        """The rule's name when every setting uses it (the program drops the other rules' signals), else None."""
        rules = set(self.update) if isinstance(self.update, tuple) else {self.update}
        return rules.pop() if len(rules) == 1 else None

    # --- the step -----------------------------------------------------------------------------------------------
    def step_options(self, *, traced_gate: bool = False, train_signals: bool = False):
        """The step's static options. ``traced_gate``: the gate is given as data (e.g. ``tau`` under ``vmap``),
        so no rule is assumed. ``train_signals``: also the pose head's quaternion norm (the trainer's)."""
        from .recurrent import StepOptions  # the model's modules load only when a program is built

        outputs = self.outputs
        return StepOptions(
            pose_param_after_reset=resolve_reset_pose(self.reset_pose),
            return_states=self.return_states,
            heads=heads_for(outputs),
            read_only=self.read_only.value,
            static_rule=None if traced_gate else self.static_rule,
            gate_outputs=outputs is None or any(o in GATE_OUTPUTS for o in outputs),
            pose_quat_norm=train_signals,
        )

    def describe(self) -> dict:
        """The settings as plain JSON values (provenance, saved streams, run_info.json)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.value if isinstance(v, enum.Enum) else list(v) if isinstance(v, tuple) else v
        return out


def _check_gate_value(name: str, value):
    if name == "update":
        gates_lib.rule_index(value)
        return value
    if name == "fusion":
        gates_lib.fusion_index(value)
        return value
    if name == "tau":
        return gates_lib.check_tau(value)
    return gates_lib.check_abs_after_mean(value)


def resolve_reset_pose(reset_pose: ResetPose) -> bool | None:
    """``StepOptions.pose_param_after_reset``: None (each rule's official path, traced per setting), True (the
    pose_token parameter) or False (inquire the reset memory)."""
    return {ResetPose.RULE: None, ResetPose.TOKEN: True, ResetPose.INQUIRE: False}[reset_pose]
