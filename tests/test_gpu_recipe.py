"""``benchmarks/gpu_recipe.py``: the accelerator recipe for the bundled architecture, dry-run on CPU (2 steps at
32x32 through the same code path: train, export the .pth, score it held out), and the recipe's size."""

import json
import os
import subprocess
import sys

import pytest
from helpers import FIXTURES

from ttsa3r_jax.training import recipes as R

SCRIPT = FIXTURES.parent.parent / "benchmarks" / "gpu_recipe.py"


def test_the_recipe_is_the_bundled_architecture_at_50x_its_cpu_views():
    tc = R.train_config("small-gpu")
    card = json.loads((FIXTURES.parent.parent / "ttsa3r_jax/examples/default_model/model_card.json").read_text())
    assert R.model_preset(tc.model) == R.model_preset(card["recipe"]["model"])
    cpu_views = 0
    for stage in card["stages"]:
        cpu_views += stage["steps"] * stage["recipe"]["batch_size"] * stage["recipe"]["clip_len"]
    assert tc.steps * tc.batch_size * tc.clip_len >= 50 * cpu_views


@pytest.mark.slow  # compiles the small model's training step on CPU
def test_dry_run_trains_exports_and_scores(tmp_path):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--out", str(tmp_path / "run"), "--dry-run"],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert result["steps"] == 2 and result["stopped"] == "all steps"
    assert 0 < result["checkpoint_mib"] <= 16
    assert "depth_abs_rel" in " ".join(result["held_out"]) or result["held_out"]
