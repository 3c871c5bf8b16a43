"""The trainer: data plan, the lean forward against the inference step, a falling loss, bit-exact resume, CLI."""

from __future__ import annotations

import csv
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsa3r_jax.synthetic import render_sequence
from ttsa3r_jax.training import recipes as R
from ttsa3r_jax.training import trainer as T

# A short recipe for the tests: the tiny architecture, no validation unless asked.
# The tiny recipe with checkpoints every 2 steps and no validation: its training step is the one the 200-step run
# below compiles (make_train_step caches on the fields the step depends on), so the suite compiles it once.
QUICK = R.train_config("tiny", ckpt_every=2, keep=2, val_sequences=0)


def test_batch_plan_is_a_function_of_key_and_position():
    tc = R.train_config("tiny", batch_size=3)
    a = T.batch_plan(tc, jax.random.PRNGKey(5), 12)
    assert a == T.batch_plan(tc, jax.random.PRNGKey(5), 12)
    assert [s for s, _, _ in a] == [12, 13, 14]
    assert all(1 <= st <= tc.max_stride and 0 <= s0 < tc.max_start for _, st, s0 in a)
    assert a != T.batch_plan(tc, jax.random.PRNGKey(6), 12)


def test_render_clip_is_the_strided_sequence():
    clip = T.render_clip(7, 3, (32, 48), stride=2, start=1)
    full = render_sequence(7, 6, size=(32, 48))
    for key in ("images", "depth", "cam_to_world", "intrinsics"):
        np.testing.assert_array_equal(clip[key], full[key][1:6:2])


def test_recipe_checks():
    with pytest.raises(ValueError, match="multiples of 16"):
        R.TrainConfig(size=(30, 32))
    with pytest.raises(ValueError, match="clip_len"):
        R.TrainConfig(clip_len=0)
    with pytest.raises(ValueError, match="unknown training config"):
        R.train_config("huge")
    tc = R.train_config("small", steps=7)
    assert R.TrainConfig.from_json(tc.to_json()) == tc
    stages = [R.train_config(n) for n in ("small-mono", "small-clips", "small-clips-gauge")]  # the default's
    assert all(t.model == "small" and not t.metric for t in stages) and [t.clip_len for t in stages] == [1, 4, 4]
    assert [t.pose_gauge for t in stages] == [False, False, True]
    probe = R.train_config("small-consecutive-gauge")  # training/README.md's probe: consecutive frames, gauge on
    assert probe.max_stride == 1 and probe.pose_gauge and probe.model == "small" and not probe.metric


@pytest.mark.slow
def test_lean_forward_equals_inference_step():
    """The training forward (no gate signals) gives the heads of the inference scan with update='cut3r'."""
    import ttsa3r_jax
    from ttsa3r_jax import Model

    cfg = R.model_preset("tiny")
    params = T.init_state(QUICK)["params"]
    images = jnp.asarray(T.render_clip(3, 3, (32, 32))["images"])
    ours = T.forward_jit(params, cfg, images)  # the validation's forward (shared compile with the run below)
    ref = ttsa3r_jax.reconstruct(Model(cfg, params), np.asarray(images), update="cut3r")
    for key in T.HEAD_KEYS:
        a, b = np.asarray(ours[key]), np.asarray(ref[key])
        assert np.max(np.abs(a - b)) <= 1e-5 * max(1.0, np.max(np.abs(b))), key


def test_pose_gauge_keeps_the_pose_and_rescales_the_quaternion():
    """``regauge_pose_quaternion`` changes no output (the quaternion is normalised) but scales the raw norm; a
    training step with ``pose_gauge`` brings a blown-up norm (x50) back to about 1."""
    cfg = R.model_preset("tiny")
    params = T.init_state(QUICK)["params"]
    images = jnp.asarray(T.render_clip(3, 3, (32, 32))["images"])
    ref = T.forward_jit(params, cfg, images)
    big = T.regauge_pose_quaternion(params, 50.0)
    out = T.forward_jit(big, cfg, images)
    np.testing.assert_allclose(np.asarray(out["pose_quat_norm"]), 50.0 * np.asarray(ref["pose_quat_norm"]), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(out["camera_pose"]), np.asarray(ref["camera_pose"]), rtol=0, atol=1e-6)
    for key in T.HEAD_KEYS:
        if key != "camera_pose":
            np.testing.assert_array_equal(np.asarray(out[key]), np.asarray(ref[key]), err_msg=key)
    with pytest.raises(ValueError, match="no pose head"):
        T.regauge_pose_quaternion({"enc": {"w": jnp.ones(3)}}, 2.0)

    tc = dataclasses.replace(QUICK, pose_gauge=True)
    state = dict(T.init_state(tc), params=big)
    batch = {k: jnp.asarray(v) for k, v in T.make_batch(tc, T.batch_plan(tc, state["key"], 0)).items()}
    new, parts = T.make_train_step(tc)(state, batch)
    assert float(parts["quat_norm"]) > 10.0  # measured before the step
    after = float(np.mean(T.forward_jit(new["params"], cfg, batch["images"][0])["pose_quat_norm"]))
    assert 0.7 < after < 1.4, after


def _params_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


@pytest.mark.slow
def test_resume_is_bit_exact(tmp_path):
    """4 steps in one go == 2 steps, stop, resume from the checkpoint, 2 more (params, optimizer state, key,
    data position and the logged losses all identical, bit for bit)."""
    assert T.make_train_step(QUICK) is T.make_train_step(R.train_config("tiny", val_every=100, val_sequences=1))
    full = T.train(QUICK, tmp_path / "full", stop_at=4, progress=False)
    part = T.train(QUICK, tmp_path / "part", stop_at=2, progress=False)
    assert int(part["state"]["step"]) == 2
    resumed = T.train(QUICK, tmp_path / "part", resume=True, stop_at=4, progress=False)
    assert int(resumed["state"]["step"]) == 4 == int(full["state"]["step"])
    for key in ("params", "opt_state", "key", "data_index"):
        assert _params_equal(full["state"][key], resumed["state"][key]), key
    with open(tmp_path / "full" / "metrics.csv") as f:
        a = [r["loss"] for r in csv.DictReader(f)]
    with open(tmp_path / "part" / "metrics.csv") as f:
        b = [r["loss"] for r in csv.DictReader(f)]
    assert a == b and len(a) == 4
    # keep-last-K: only the 2 newest checkpoints remain
    steps = sorted(int(p.name) for p in (tmp_path / "full" / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [2, 4]


@pytest.mark.slow
def test_warm_start_from_another_run(tmp_path):
    """``init_from`` starts a new run from another run's parameters (latest or a given step) with a fresh
    optimizer, step and data position; a bad source fails before anything is written."""
    T.train(QUICK, tmp_path / "src", stop_at=4, progress=False)
    _, _, src2, _ = T.load_run(tmp_path / "src", 2)
    _, _, src4, _ = T.load_run(tmp_path / "src")
    random = T.init_state(QUICK)["params"]
    assert not _params_equal(src2, src4) and not _params_equal(src4, random)
    warm = dataclasses.replace(QUICK, init_from=f"{tmp_path / 'src'}@2")
    state = T.init_state(warm)
    assert _params_equal(state["params"], src2) and int(state["step"]) == 0 and int(state["data_index"]) == 0
    assert _params_equal(state["opt_state"], T.init_state(QUICK)["opt_state"])
    assert _params_equal(T.init_state(dataclasses.replace(QUICK, init_from=str(tmp_path / "src")))["params"], src4)
    assert T.make_train_step(warm) is T.make_train_step(QUICK)  # the same compiled step
    run = T.train(warm, tmp_path / "warm", stop_at=1, progress=False)
    assert int(run["state"]["step"]) == 1
    # resuming the warm run restores its own checkpoint (the source is not read again)
    (tmp_path / "src").rename(tmp_path / "moved")
    resumed = T.train(warm, tmp_path / "warm", resume=True, stop_at=1, progress=False)
    assert _params_equal(resumed["state"]["params"], run["state"]["params"])
    (tmp_path / "moved").rename(tmp_path / "src")
    from ttsa3r_jax.training.default_model import run_lineage  # what bundling records of the stages

    warm_recipe, _, _, warm_step = T.load_run(tmp_path / "warm")
    lineage = run_lineage(tmp_path / "warm", warm_recipe, warm_step)
    assert [(d, t.init_from, k) for d, t, k in lineage] == [
        (tmp_path / "warm", warm.init_from, 1),
        (tmp_path / "src", "", 2),
    ]
    for spec, match in ((str(tmp_path / "nothing"), "holds no training run"), (f"{tmp_path / 'src'}@x", "DIR@STEP")):
        with pytest.raises(ValueError, match=match):
            T.train(dataclasses.replace(QUICK, init_from=spec), tmp_path / "bad", progress=False)
        assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="trained model 'tiny'"):
        T.warm_start_params(str(tmp_path / "src"), "small", random)


@pytest.mark.slow
def test_warm_start_from_a_model_directory(tmp_path):
    """``init_from`` also takes a model (a .pth such as the bundled default, or a converted directory): its
    weights, checked against the recipe's architecture; such a run cannot be bundled with its lineage (no runs
    behind it)."""
    import ttsa3r_jax
    from ttsa3r_jax.assets import DEFAULT_MODEL
    from ttsa3r_jax.training.default_model import export, run_lineage

    src = T.init_state(dataclasses.replace(QUICK, seed=3))["params"]
    export(src, R.model_preset("tiny"), tmp_path / "bundle", meta={"steps": 7})
    model = tmp_path / "bundle" / DEFAULT_MODEL.name  # the one bundled layout: the official .pth
    assert T.is_model_dir(model) and not T.is_model_dir(tmp_path)
    warm = dataclasses.replace(QUICK, init_from=str(model))
    state = T.init_state(warm)
    assert _params_equal(state["params"], src) and not _params_equal(src, T.init_state(QUICK)["params"])
    assert int(state["step"]) == 0 and _params_equal(state["opt_state"], T.init_state(QUICK)["opt_state"])
    with pytest.raises(ValueError, match="has no steps"):
        T.init_state(dataclasses.replace(QUICK, init_from=f"{model}@5"))
    with pytest.raises(ValueError, match="not the 'tiny' architecture"):
        T.init_state(dataclasses.replace(QUICK, init_from=str(DEFAULT_MODEL)))
    assert ttsa3r_jax.load_default_model().cfg == R.model_preset("small")  # so the default can start a 'small' run
    with pytest.raises(ValueError, match="no training run .* and no model"):
        T.init_state(dataclasses.replace(QUICK, init_from=str(tmp_path / "nothing")))
    with pytest.raises(ValueError, match="cannot be bundled"):
        run_lineage(tmp_path / "run", warm, 1)


@pytest.mark.slow
def test_tiny_run_loss_falls(tmp_path):
    """200 steps of the tiny recipe with validation: the loss falls and every artefact is written."""
    tc = R.train_config("tiny", val_every=100, val_sequences=1, val_len=3)
    result = T.train(tc, tmp_path / "run", progress=False)
    with open(tmp_path / "run" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 200
    loss = np.array([float(r["loss"]) for r in rows])
    assert np.all(np.isfinite(loss))
    assert loss[-20:].mean() < 0.6 * loss[:20].mean(), (loss[:20].mean(), loss[-20:].mean())
    val = [r for r in rows if r["val_loss"]]
    assert [int(r["step"]) for r in val] == [100, 200]
    assert (tmp_path / "run" / "loss.png").stat().st_size > 0
    assert result["metrics"]["step"] == 200
    # the diagnostics run on it (same frame count and size as the validation: no new compile)
    from ttsa3r_jax.training.diagnose import diagnose

    d = diagnose(tmp_path / "run", sequences=2, frames=3, prior_sequences=2)
    assert d["step"] == 200 and set(d["weight_change"]) == {"encoder", "decoders", "pose retriever", "heads"}
    assert all(0 < v < 10 for v in d["weight_change"].values()), d["weight_change"]
    assert d["spread_gt"] > 0 and all(
        np.isfinite(d[k]) for k in ("spread_pred", "corr_first_view", "model_abs_rel", "prior_abs_rel")
    )


def test_diagnostics_on_known_cases():
    from ttsa3r_jax.training.diagnose import image_dependence, weight_change

    params = {
        "enc_blocks_0": {"w": np.ones((2, 2))},
        "downstream_head": {"w": np.full((3,), 2.0)},
        "patch_embed_ray_map": {"w": np.ones(2)},
    }
    moved = {
        "enc_blocks_0": {"w": 1.1 * np.ones((2, 2))},
        "downstream_head": {"w": np.full((3,), 2.0)},
        "patch_embed_ray_map": {"w": 5 * np.ones(2)},
    }  # the unused ray-map encoder is left out
    change = weight_change(moved, params)
    assert change == pytest.approx({"encoder": 0.1, "heads": 0.0})
    rng = np.random.default_rng(0)
    gt = np.exp(rng.normal(0, 0.3, (3, 4, 8, 8)))
    same = image_dependence(gt * 2.0, gt)  # a global scale changes nothing after the median normalisation
    assert same["corr_first_view"] == pytest.approx(1.0) and same["corr_later_views"] == pytest.approx(1.0)
    assert same["spread_pred"] == pytest.approx(same["spread_gt"])
    fixed = image_dependence(np.broadcast_to(gt[0, 0], gt.shape), gt)  # one image for every view
    assert fixed["spread_pred"] == pytest.approx(0.0, abs=1e-12) and fixed["corr_all"] == 0.0


def test_pose_diagnostics_on_known_cases():
    """Exact poses score 0; a camera standing still scores the baselines; the first view's frame does not matter."""
    from ttsa3r_jax.training.diagnose import pose_dependence

    def yaw(deg, centre):
        a = np.radians(deg)
        m = np.eye(4)
        m[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        m[:3, 3] = centre
        return m

    gt = np.stack([[yaw(10.0 * t, [0.3 * t, 0.0, 0.1 * t * t]) for t in range(6)]])  # (1, 6, 4, 4)
    exact = pose_dependence(gt, gt)
    assert exact["rot_err_deg"] == pytest.approx(0.0, abs=1e-5) and exact["ate_pct"] == pytest.approx(0.0, abs=1e-9)
    assert exact["rot_err_static_deg"] == pytest.approx(np.mean([10.0 * t for t in range(1, 6)]))
    shifted = pose_dependence(np.stack([[yaw(30.0, [1, 2, 3]) @ p for p in gt[0]]]), gt)  # another world frame
    assert shifted["rot_err_deg"] == pytest.approx(0.0, abs=1e-5) and shifted["ate_pct"] == pytest.approx(0.0, abs=1e-6)
    centres = gt[0, :, :3, 3] - gt[0, 0, :3, 3]
    extent = max(np.linalg.norm(a - b) for a in centres for b in centres)
    rms = np.sqrt(np.mean(np.sum((centres - centres.mean(0)) ** 2, -1)))
    still = np.tile(np.eye(4), (1, 6, 1, 1))
    still[..., :3, 3] += np.random.default_rng(0).normal(0, 1e-7, (1, 6, 3))  # (equal centres: no Sim(3))
    r = pose_dependence(still, gt)
    assert r["rot_err_deg"] == pytest.approx(r["rot_err_static_deg"])
    assert r["ate_static_pct"] == pytest.approx(100 * rms / extent)


def test_training_programs_compile_without_ynnpack_on_cpu(monkeypatch):
    """The training programs take :mod:`xla_options` (CPU: no YNNPACK fusions); other backends get no options, and
    a changed setting builds a new program."""
    from ttsa3r_jax.training import xla_options

    f = lambda a, b: jax.nn.gelu(a @ b)
    a, b = jnp.ones((128, 64)), jnp.ones((64, 256))
    assert "ynn_fusion" in jax.jit(f).lower(a, b).compile().as_text()  # XLA's default hands this product to YNNPACK
    assert "ynn_fusion" not in xla_options.jit(f).lower(a, b).compile().as_text()
    assert xla_options.compiler_options("cpu") == {"xla_cpu_experimental_ynn_fusion_type": ""}
    assert xla_options.compiler_options("gpu") is None and xla_options.compiler_options("tpu") is None
    assert not xla_options._accepted((("xla_cpu_no_such_option", ""),))
    with monkeypatch.context() as m:  # a jaxlib without the option: no options, and the programs still compile
        m.setattr(xla_options, "_accepted", lambda options: False)
        assert xla_options.compiler_options("cpu") is None
        assert "ynn_fusion" in xla_options.jit(f).lower(a, b).compile().as_text()
    step = T.make_train_step(QUICK)
    built = []
    monkeypatch.setattr(xla_options, "jit", lambda fn, **kw: built.append(kw) or jax.jit(fn, **kw))
    g = xla_options.lazy_jit(lambda x: x + 1)
    assert float(g(1.0)) == 2.0 and float(g(2.0)) == 3.0 and len(built) == 1
    monkeypatch.setattr(xla_options, "TRAINING_CPU_YNN_FUSION", None)
    assert xla_options.compiler_options("cpu") is None
    assert float(g(1.0)) == 2.0 and len(built) == 2
    assert T.make_train_step(QUICK) is not step and T.make_train_step(QUICK) is T.make_train_step(QUICK)


def test_cli_errors(tmp_path, capsys):
    from ttsa3r_jax.app.cli import main

    assert main(["train", "--config", "tiny", "--out", str(tmp_path / "none"), "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ttsa3r: error:") and "resume" in err[0]
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("x")
    assert main(["train", "--config", "tiny", "--out", str(tmp_path / "busy"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not empty" in err[0]
    assert (
        main(
            [
                "train",
                "--config",
                "tiny",
                "--out",
                str(tmp_path / "w"),
                "--init-from",
                str(tmp_path / "none"),
                "--quiet",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds no training run" in err[0] and not (tmp_path / "w").exists()
    assert (
        main(
            [
                "train",
                "--config",
                "tiny",
                "--out",
                str(tmp_path / "busy"),
                "--resume",
                "--init-from",
                str(tmp_path / "none"),
            ]
        )
        == 2
    )
    assert "cannot be combined with --resume" in capsys.readouterr().err
    assert main(["train", "--config", "tiny", "--out", str(tmp_path / "s"), "--stop-at", "0"]) == 2
    assert "--stop-at" in capsys.readouterr().err and not (tmp_path / "s").exists()
    assert main(["train", "--config", "tiny", "--out", str(tmp_path / "s"), "--stop-at", "2", "--quiet"]) == 0
    assert "step 2:" in capsys.readouterr().out and T.load_run(tmp_path / "s")[3] == 2
    assert main(["train", "--config", "nope", "--out", str(tmp_path / "z")]) == 2
