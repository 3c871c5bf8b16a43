"""The recurrence before and after the one-``lax.scan`` rewrite, in one process: per-frame time, skipped padding,
compile time, compiles for new lengths, and the training step.

    python benchmarks/recurrence_ab.py --baseline 5f6b992            # the last commit with the fori_loop scan

The baseline's code is read from git at run time (``git show BASELINE:...``) and imported beside the current
package; nothing of it is kept in the repository. Released 512-DPT architecture with random weights.

1. Per-frame time at --hw (default 144x512), ttsa3r, all outputs: the baseline's ``reconstruct`` (a
   ``lax.fori_loop`` over a power-of-two bucket replaying a ``make_jaxpr`` trace, then the derived outputs, host
   transfer included) against today's (the chunk program of ``api.CHUNK_VIEWS`` views), both compiled first, then
   called alternately (best of --repeats), --frames frames; and their largest output difference.
2. Skipped padding: the new chunk program with 5 real views of 8 against 8 real views (time ratio; 5/8 = 0.625
   if padding costs nothing).
3. Compile time of the new chunk program at --compile-hw (default 384x512), from jax.monitoring's events.
4. Backend compiles after a 6-frame call for lengths 9, 4, 13, 1 (baseline: one per power-of-two bucket).
5. The training step (value and gradient of the CUT3R loss, the bundled recipe's ``small`` model at 128x128,
   batch 2 x 4 views): the baseline ``forward_clip`` (its own scan) against ``ttsa3r_jax.forward``.
"""

from __future__ import annotations

import argparse
import ast
import importlib.util
import platform
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import ttsa3r_jax
from ttsa3r_jax import api, gates
from ttsa3r_jax.core.checks import pad_axis
from ttsa3r_jax.core.sequence import gather_views, schedule, start_state, step_options
from ttsa3r_jax.model.config import PRESETS
from ttsa3r_jax.model.network import random_params

ROOT = Path(__file__).resolve().parent.parent
EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "xla",
}
SECONDS: dict = {}
COMPILES = [0]


def _on_event(event, duration, **_):
    if event in EVENTS:
        SECONDS[EVENTS[event]] = SECONDS.get(EVENTS[event], 0.0) + duration
    if event == "/jax/core/compile/backend_compile_duration":
        COMPILES[0] += 1


jax.monitoring.register_event_duration_secs_listener(_on_event)


def _git_show(commit: str, path: str) -> str:
    return subprocess.run(
        ["git", "show", f"{commit}:{path}"], cwd=ROOT, check=True, capture_output=True, text=True
    ).stdout


def baseline_recurrent(commit: str):
    """The baseline's ``recurrent.py`` as the module ``ttsa3r_jax._baseline_recurrent`` (its relative imports
    resolve to today's network, gates and config, which the rewrite did not change)."""
    name = "ttsa3r_jax._baseline_recurrent"
    spec = importlib.util.spec_from_loader(name, loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "ttsa3r_jax"
    sys.modules[name] = mod
    exec(compile(_git_show(commit, "ttsa3r_jax/recurrent.py"), f"{commit}:recurrent.py", "exec"), mod.__dict__)
    return mod


def baseline_api(commit: str):
    """The baseline's whole ``reconstruct`` (its ``api.py`` over its ``recurrent.py`` and ``predictions.py``: the
    bucketed program with the derived outputs and the host transfer), as ``ttsa3r_jax._baseline_api``. Three
    names of today's package are mapped: its recurrent and predictions modules to the baseline's, and the
    trace-settings cache key (module globals then, config fields now) to ``()``."""
    baseline_recurrent(commit)
    _exec_module("ttsa3r_jax._baseline_predictions", _git_show(commit, "ttsa3r_jax/predictions.py"))
    src = _git_show(commit, "ttsa3r_jax/api.py")
    src = src.replace("from .recurrent import", "from ._baseline_recurrent import")
    src = src.replace("from .predictions import", "from ._baseline_predictions import")
    src = src.replace("from .model import layers\n", "").replace("layers.trace_settings()", "()")
    return _exec_module("ttsa3r_jax._baseline_api", src)


def _exec_module(name: str, src: str):
    spec = importlib.util.spec_from_loader(name, loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "ttsa3r_jax"
    sys.modules[name] = mod
    exec(compile(src, name, "exec"), mod.__dict__)
    return mod


def baseline_forward_clip(commit: str):
    """The baseline trainer's ``forward_clip`` (its own ``lax.scan``), taken from its source by name."""
    src = _git_show(commit, "ttsa3r_jax/training/trainer.py")
    tree = ast.parse(src)
    fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "forward_clip")
    from ttsa3r_jax.model.network import CUT3RNet
    from ttsa3r_jax.training.trainer import HEAD_KEYS

    ns = {"jax": jax, "jnp": jnp, "CUT3RNet": CUT3RNet, "HEAD_KEYS": HEAD_KEYS, "ModelConfig": object}
    exec(compile(ast.Module([fn], []), f"{commit}:trainer.py", "exec"), ns)
    return ns["forward_clip"]


def alternate(fns: dict, repeats: int) -> dict:
    best = {k: float("inf") for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            best[k] = min(best[k], time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default="5f6b992", help="commit of the baseline (default: %(default)s)")
    ap.add_argument("--hw", default="144x512")
    ap.add_argument("--compile-hw", default="384x512")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip", default="", help="comma-separated parts to skip: step,padding,compile,lengths,train")
    args = ap.parse_args()
    skip = set(args.skip.split(","))
    jax.config.update("jax_default_matmul_precision", "highest")
    print(
        f"# {platform.processor() or platform.machine()}, {jax.devices()[0].device_kind}, jax {jax.__version__}, "
        f"baseline {args.baseline}, now {subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=ROOT, capture_output=True, text=True).stdout.strip()}",
        flush=True,
    )
    cfg = PRESETS["cut3r_512_dpt"]()
    params = random_params(cfg)
    model = ttsa3r_jax.Model(cfg, params)
    gate = gates.gate_config("ttsa3r")
    h, w = (int(v) for v in args.hw.split("x"))
    rng = np.random.default_rng(0)
    t = args.frames
    images = rng.uniform(-1, 1, (t, h, w, 3)).astype(np.float32)

    if "step" not in skip:
        old = baseline_api(args.baseline)
        runs = {
            "baseline": lambda: dict(old.reconstruct(model, images, "ttsa3r")),
            "new": lambda: dict(ttsa3r_jax.reconstruct(model, images, "ttsa3r")),
        }
        first = {}
        for k, fn in runs.items():
            SECONDS.clear()
            t0 = time.perf_counter()
            first[k] = fn()
            print(
                f"{k} first call {time.perf_counter() - t0:.1f} s ("
                + ", ".join(f"{n} {v:.1f} s" for n, v in SECONDS.items())
                + ")",
                flush=True,
            )
        a, b = first["baseline"], first["new"]
        worst = max(float(np.abs(a[k] - b[k]).max() / max(np.abs(a[k]).max(), 1e-30)) for k in a if k != "focal")
        best = alternate(runs, args.repeats)
        print(
            f"| {h}x{w}, ttsa3r, all outputs, {t} frames | baseline {best['baseline'] / t:.3f} s/frame | new "
            f"{best['new'] / t:.3f} s/frame | new / baseline {best['new'] / best['baseline']:.3f} | outputs max rel "
            f"{worst:.2g} |",
            flush=True,
        )

    if "padding" not in skip:
        opts = step_options(None, None)
        program = api.chunk_program(cfg, opts, False, False)
        state = start_state(params, cfg, (h, w))
        views = gather_views(np, schedule(8), np.resize(images, (8, h, w, 3)))
        five = jax.tree_util.tree_map(lambda x: pad_axis(np.asarray(x)[:5], 8), views)
        program(params, gate, state, views)
        best = alternate(
            {
                "8 of 8": lambda: program(params, gate, state, views)[1],
                "5 of 8": lambda: program(params, gate, state, five)[1],
            },
            args.repeats,
        )
        print(
            f"| padding | 8 real views {best['8 of 8']:.2f} s | 5 real views of 8 {best['5 of 8']:.2f} s | "
            f"ratio {best['5 of 8'] / best['8 of 8']:.3f} (5/8 = 0.625) |",
            flush=True,
        )

    if "compile" not in skip:
        ch, cw = (int(v) for v in args.compile_hw.split("x"))
        big = rng.uniform(-1, 1, (2, ch, cw, 3)).astype(np.float32)
        SECONDS.clear()
        t0 = time.perf_counter()
        ttsa3r_jax.reconstruct(model, big, "ttsa3r")
        total = time.perf_counter() - t0
        parts = ", ".join(f"{k} {v:.1f} s" for k, v in SECONDS.items())
        print(f"| first call at {ch}x{cw} (2 frames) | {total:.1f} s | compile: {parts} |", flush=True)

    if "lengths" not in skip:
        small = rng.uniform(-1, 1, (13, 64, 64, 3)).astype(np.float32)
        tiny = ttsa3r_jax.load_model(ROOT / "tests" / "fixtures" / "tiny_dpt.pth")
        ttsa3r_jax.reconstruct(tiny, small[:6], "ttsa3r")
        before = COMPILES[0]
        for n in (9, 4, 13, 1):
            ttsa3r_jax.reconstruct(tiny, small[:n], "ttsa3r")
        print(f"| backend compiles for lengths 9, 4, 13, 1 after 6 (tiny_dpt) | {COMPILES[0] - before} |", flush=True)

    if "train" not in skip:
        from ttsa3r_jax.training import losses, trainer

        tc = trainer.TrainConfig()
        tcfg = trainer.model_preset(tc.model)
        tparams = random_params(tcfg, hw=tuple(tc.size))
        batch = trainer.make_batch(tc, [(i, 1, 0) for i in range(tc.batch_size)])
        batch = {k: jnp.asarray(v) for k, v in batch.items()}
        forwards = {"baseline": baseline_forward_clip(args.baseline), "new": trainer.forward_clip}

        def loss_with(fwd):
            def loss(p):
                def one(images, depth, c2w, k):
                    pred = fwd(p, tcfg, images)
                    return losses.cut3r_loss(
                        pred, dict(images=images, depth=depth, cam_to_world=c2w, intrinsics=k), metric=tc.metric
                    )[0]

                return jnp.mean(
                    jax.vmap(one)(batch["images"], batch["depth"], batch["cam_to_world"], batch["intrinsics"])
                )

            return jax.jit(jax.value_and_grad(loss))

        steps = {k: loss_with(f) for k, f in forwards.items()}
        for k, fn in steps.items():
            SECONDS.clear()
            t0 = time.perf_counter()
            val, _ = fn(tparams)
            print(f"training step {k}: first call {time.perf_counter() - t0:.1f} s, loss {float(val):.6f}", flush=True)
        best = alternate({k: (lambda fn=fn: fn(tparams)) for k, fn in steps.items()}, args.repeats)
        print(
            f"| training step (value and grad, {tc.model}, {tc.size[0]}x{tc.size[1]}, {tc.batch_size}x"
            f"{tc.clip_len} views) | baseline {best['baseline']:.3f} s | new {best['new']:.3f} s | new / baseline "
            f"{best['new'] / best['baseline']:.3f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
