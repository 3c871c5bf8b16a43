"""The run specification (``ttsa3r_jax.core.spec.RunSpec``): it checks itself once, naming the bad field; it is
frozen and hashable; it derives the step's options; and every entry point runs its defaults, the paper's rule."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import ttsa3r_jax
from ttsa3r_jax import api
from ttsa3r_jax.app import cli
from ttsa3r_jax.app.options import RunOptions, run_options
from ttsa3r_jax.core import gates, sequence
from ttsa3r_jax.core.spec import PoseChaining, ReadOnly, ResetPose, RunSpec
from ttsa3r_jax.core.stacking import Stacking, resolve_stacking
from ttsa3r_jax.errors import UserError
from ttsa3r_jax.streaming import Reconstructor


def test_the_defaults_are_the_papers_rule():
    spec = RunSpec()
    assert (spec.update, spec.tau, spec.fusion) == ("ttsa3r", 1.5, "mul")
    assert (spec.update, spec.tau, spec.fusion) == (gates.DEFAULT_RULE, gates.DEFAULT_TAU, gates.DEFAULT_FUSION)
    assert spec.reset_pose is ResetPose.RULE and spec.pose_chaining is PoseChaining.ANCHORED
    assert spec.read_only is ReadOnly.FREEZE and spec.stacking is Stacking.AUTO


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("update", "ttt4r", "unknown update rule"),
        ("tau", -1.0, "tau must be >= 0"),
        ("tau", float("nan"), "tau must be finite"),
        ("fusion", "sum", "unknown fusion"),
        ("abs_after_mean", 1, "abs_after_mean must be True or False"),
        ("reset_every", 0, "reset_every must be an integer >= 1"),
        ("reset_every", True, "reset_every must be an integer >= 1"),
        ("resets", [-1], "reset frame indices"),
        ("resets", ["a"], "resets must be frame indices"),
        ("reset_pose", "sometimes", "reset_pose must be one of"),
        ("pose_chaining", "chained", "pose_chaining must be one of"),
        ("read_only", "skip", "read_only must be one of"),
        ("revisit", 0, "revisit must be an integer >= 1"),
        ("freeze", "yes", "freeze must be True or False"),
        ("outputs", ("depht",), "unknown output"),
        ("outputs", ("state_in",), "unknown output"),  # a state output needs return_states
        ("stacking", "loop", "stacking must be one of"),
        ("tau", [1.0, 2.0, 3.0], None),  # fine alone ...
    ],
)
def test_each_bad_field_is_named_once(field, value, message):
    if message is None:
        RunSpec(**{field: value})
        with pytest.raises(UserError, match="common length"):
            RunSpec(tau=value, fusion=["mul", "avg"])
        return
    with pytest.raises(UserError, match=message):
        RunSpec(**{field: value})


def test_normalised_frozen_hashable_and_replace():
    spec = RunSpec(resets=[5, 2, 2], outputs="depth,cam_to_world", reset_pose="token", read_only="official")
    assert spec.resets == (2, 5) and spec.outputs == ("cam_to_world", "depth")
    assert spec.reset_pose is ResetPose.TOKEN and spec.read_only is ReadOnly.OFFICIAL
    assert hash(spec) == hash(
        RunSpec(resets=(2, 5), outputs=("depth", "cam_to_world"), reset_pose="token", read_only="official")
    )
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.tau = 2.0
    other = spec.replace(tau=2.0)
    assert other.tau == 2.0 and other.resets == spec.resets and spec.tau == 1.5
    with pytest.raises(UserError, match="revisit"):
        spec.replace(revisit=-1)
    assert spec.describe()["reset_pose"] == "token" and spec.describe()["resets"] == [2, 5]


def test_sweeps_and_their_gate():
    single = RunSpec()
    assert not single.sweep and single.num_settings == 1 and np.ndim(single.gate().tau) == 0
    sweep = RunSpec(tau=[0.5, 1.5], update="ttsa3r")
    assert sweep.sweep and sweep.num_settings == 2 and sweep.tau == (0.5, 1.5)
    gate = sweep.gate()
    np.testing.assert_array_equal(np.asarray(gate.tau), [0.5, 1.5])
    np.testing.assert_array_equal(np.asarray(gate.rule), [gates.RULES.index("ttsa3r")] * 2)
    assert RunSpec(tau=[1.5]).sweep  # a list of one is a sweep of one
    assert RunSpec(update=["cut3r", "ttt3r"]).static_rule is None and single.static_rule == "ttsa3r"


def test_step_options_are_derived_from_the_spec():
    opts = RunSpec(update="cut3r", outputs=("depth",), reset_pose="inquire").step_options()
    assert opts.static_rule == "cut3r" and not opts.gate_outputs and opts.heads == ("self",)
    assert opts.pose_param_after_reset is False and opts.read_only == "freeze" and not opts.pose_quat_norm
    assert RunSpec().step_options(traced_gate=True).static_rule is None
    assert RunSpec().step_options(train_signals=True).pose_quat_norm
    assert RunSpec(reset_pose="token").step_options().pose_param_after_reset is True
    assert RunSpec().step_options().pose_param_after_reset is None


def test_stacking_is_resolved_in_one_place():
    assert resolve_stacking(Stacking.AUTO, backend="cpu") is Stacking.MAP
    assert resolve_stacking(Stacking.AUTO, backend="gpu") is Stacking.VMAP
    assert resolve_stacking(Stacking.AUTO, mesh=True, backend="cpu") is Stacking.VMAP
    assert resolve_stacking(Stacking.MAP, backend="gpu") is Stacking.MAP


def test_run_spec_of_the_keywords():
    assert api.run_spec() == RunSpec()
    assert api.run_spec("ttt3r") == RunSpec(update="ttt3r")
    assert api.run_spec(RunSpec(tau=2.0), reset_every=3) == RunSpec(tau=2.0, reset_every=3)
    with pytest.raises(TypeError, match="unknown setting"):
        api.run_spec(update="ttsa3r", taus=[1.0])
    with pytest.raises(TypeError, match="RunSpec"):
        api.run_spec(3)


class _Stop(Exception):
    pass


def test_every_entry_point_runs_the_same_default_spec(tiny_dpt, monkeypatch):
    """reconstruct, reconstruct_sweep, forward, the Reconstructor, the run and batch command lines and RunOptions
    all run RunSpec()'s rule and settings (the sweep: the same settings, stacked)."""
    seen = []

    def spy_schedule(model, spec, *a, **k):
        seen.append(spec)
        raise _Stop

    monkeypatch.setattr(api, "run_schedule", spy_schedule)
    images = np.zeros((2, 32, 32, 3), np.float32)
    for call in (
        lambda: ttsa3r_jax.reconstruct(tiny_dpt, images),
        lambda: ttsa3r_jax.reconstruct_sweep(tiny_dpt, images),
        lambda: Reconstructor(tiny_dpt).push_chunk(images),
    ):
        with pytest.raises(_Stop):
            call()
    single, swept, streamed = seen
    assert single == streamed == RunSpec()
    assert [swept.settings()[0][k] for k in ("update", "tau", "fusion", "abs_after_mean")] == [
        getattr(single, k) for k in ("update", "tau", "fusion", "abs_after_mean")
    ]

    def spy_sequence(params, cfg, images, spec, *a):
        seen.append(spec)
        raise _Stop

    monkeypatch.setattr(sequence, "_sequence", spy_sequence)
    with pytest.raises(_Stop):
        ttsa3r_jax.forward(tiny_dpt.params, tiny_dpt.cfg, images)
    assert seen[-1] == RunSpec()

    parser = cli.build_parser()
    run_args = parser.parse_args(["run", "in.mp4", "--checkpoint", "c.pth", "--out", "o"])
    batch_args = parser.parse_args(["batch", "in.mp4", "--checkpoint", "c.pth", "--out", "o"])
    assert run_options(run_args).spec == run_options(batch_args).spec == RunOptions().spec == RunSpec()


def test_every_evaluation_task_runs_the_default_spec():
    """Each task's options hold how its sequences are reconstructed: RunSpec() unless the task says otherwise."""
    import dataclasses as dc

    from ttsa3r_jax.eval import tasks

    for name, module in tasks.MODULES.items():
        field = {f.name: f for f in dc.fields(module.Config)}["spec"]
        assert field.default == RunSpec(), name
