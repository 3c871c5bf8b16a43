"""Per-component profile of one frame: seconds and XLA cost-analysis GFLOP for every part of the step.

    python benchmarks/profile_components.py --model cut3r_512_dpt --hw 144x512     # released size, random weights
    python benchmarks/profile_components.py --model tiny_dpt --hw 288x512

Each part is jitted alone with its own parameter subtree as an argument, on inputs of the shapes the real step
feeds it; the time is the best of ``--repeats`` calls after the first. Prints a markdown table (part, ms/frame,
GFLOP, GFLOP/s) and the sum of the parts next to the whole step.

With ``--official-repo PATH --checkpoint PTH`` the official modules are timed in a subprocess in the same run
(``profile_official.py``; ``--official-pythonpath DIR`` for transformers/accelerate/einops) and a torch ms column is
added: encoder, the two decoders, pose memory read/write, all heads. The official model loads ``PTH``; for the
released size build it with ``benchmarks/random_checkpoint.py`` from ``tests/fixtures/full_512_dpt_manifest.json``
(then pass ``--model from-checkpoint`` so ours uses the same weights).
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ttsa3r_jax import geometry
from ttsa3r_jax.core import gates as gates_lib
from ttsa3r_jax.model.config import PRESETS
from ttsa3r_jax.model.dpt_head import DPTAdapter
from ttsa3r_jax.model.layers import ConditionModulationBlock
from ttsa3r_jax.model.network import CUT3RNet, random_params
from ttsa3r_jax.model.pose_head import PoseDecoder
from ttsa3r_jax.model.postprocess import pts_conf

ROOT = Path(__file__).resolve().parent.parent
IN_ALL_HEADS = (
    "pose head",
    "DPT self-view head (pts3d_in_self_view, conf_self)",
    "DPT rgb head",
    "pose-conditioned blocks + DPT cross head (pts3d_in_other_view, conf)",
)


def timed(fn, *args, repeats: int):
    """(best seconds, GFLOP) of ``jax.jit(fn)(*args)``."""
    jfn = jax.jit(fn)
    compiled = jfn.lower(*args).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    jax.block_until_ready(compiled(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return best, float(cost.get("flops", 0.0)) / 1e9


def build(name, checkpoint=None):
    if name == "from-checkpoint":
        import ttsa3r_jax

        m = ttsa3r_jax.load_model(checkpoint)
        return m.cfg, m.params
    if name in ("tiny_dpt", "tiny_linear"):
        import ttsa3r_jax

        m = ttsa3r_jax.load_model(ROOT / "tests" / "fixtures" / f"{name}.pth")
        return m.cfg, m.params
    cfg = PRESETS[name]()
    return cfg, random_params(cfg)


# our part -> the official module timed by profile_official.py
TORCH_PART = {
    "encoder (patch embed + blocks + norm)": "encoder",
    "state + image decoders": "decoders",
    "pose memory read (inquire)": "pose memory read",
    "pose memory write (update)": "pose memory write",
    "all heads in one program (as in the step)": "all heads",
}


def official_times(args, h: int, w: int) -> dict:
    """ms per official module, from ``profile_official.py`` in its own process (torch never enters this one)."""
    import json
    import os
    import subprocess
    import sys

    if not args.checkpoint:
        raise SystemExit("--official-repo needs --checkpoint (an official-layout .pth)")
    env = dict(os.environ)
    if args.official_pythonpath:
        env["PYTHONPATH"] = os.pathsep.join(p for p in (args.official_pythonpath, env.get("PYTHONPATH")) if p)
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "profile_official.py"),
        "--official-repo",
        args.official_repo,
        "--checkpoint",
        args.checkpoint,
        "--hw",
        f"{h}x{w}",
        "--repeats",
        str(args.repeats),
    ]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"official profile failed:\n{out.stderr[-3000:]}")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"# official: {result['repo']}, torch {result['torch']}, {result['threads']} threads")
    return result["ms"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="tiny_dpt", choices=["tiny_dpt", "tiny_linear", "from-checkpoint", *PRESETS])
    p.add_argument("--hw", default="144x512", help="HxW of the frame")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--official-repo", help="an official clone: add the torch module times (same run)")
    p.add_argument("--checkpoint", help="official-layout .pth for the official side (and for --model from-checkpoint)")
    p.add_argument("--official-pythonpath", default="", help="folder prepended to the official worker's PYTHONPATH")
    args = p.parse_args()
    jax.config.update("jax_default_matmul_precision", "highest")
    h, w = (int(v) for v in args.hw.split("x"))
    cfg, params = build(args.model, args.checkpoint)
    torch_ms = official_times(args, h, w) if args.official_repo else {}
    if cfg.head_type != "dpt":
        raise SystemExit("the per-head rows are written for the DPT head; use a dpt model")
    net = CUT3RNet(cfg)
    rng = np.random.default_rng(0)
    image = jnp.asarray(rng.uniform(-1, 1, (h, w, 3)).astype(np.float32))
    hw = (h, w)
    pp = cfg.patch_size
    n = (h // pp) * (w // pp)
    apply = lambda method, *a: net.apply({"params": params}, *a, method=method)

    feat, pos = jax.jit(lambda im: apply(CUT3RNet.encode, im))(image)
    state, mem = apply(CUT3RNet.initial_state)
    state = state + 0.1 * jnp.asarray(rng.normal(size=state.shape).astype(np.float32))
    pose_tok = params["pose_token"][0, 0]
    cand, dec, dec_state, lm, am = jax.jit(
        lambda s, f, ps: net.apply({"params": params}, s, f, pos, ps, method=CUT3RNet.decode_tokens)
    )(state, feat, pose_tok)
    hooks = cfg.head_hooks
    head_in = [dec[0], dec[hooks[1]][1:], dec[hooks[2]][1:], dec[hooks[3]]]
    dh = params["downstream_head"]
    tokens, ptok = head_in[3][1:], head_in[3][0]
    plain = [head_in[0], head_in[1], head_in[2], tokens]

    def cross_head(ph, plain, ptok):
        cross = plain[3]
        for i in range(2):
            cross = ConditionModulationBlock(cfg.dec_num_heads, 4.0, cfg.rope_freq).apply(
                {"params": ph[f"final_transform_{i}"]}, cross, ptok, pos
            )
        return pts_conf(DPTAdapter(4, pp).apply({"params": ph["dpt_cross"]}, plain[:3] + [cross], hw), cfg.conf_mode)

    # CUT3RNet methods need the whole tree (setup declares every parameter); unused leaves cost nothing.
    gate = gates_lib.gate_config("ttsa3r")
    head_pts = jax.jit(lambda ph, x: DPTAdapter(4, pp).apply({"params": ph}, x, hw))(dh["dpt_self"], plain)
    self_pts, _ = pts_conf(head_pts, cfg.conf_mode)
    parts = {
        "encoder (patch embed + blocks + norm)": (
            lambda pr, im: net.apply({"params": pr}, im, method=CUT3RNet.encode),
            params,
            image,
        ),
        # need_abs=False: the mean of |logits| is computed only for the paper's variant of TTSA3R
        "state + image decoders": (
            lambda pr, s, f, pt: (lambda o: (o[0], o[3]))(
                net.apply({"params": pr}, s, f, pos, pt, False, method=CUT3RNet.decode_tokens)
            ),
            params,
            state,
            feat,
            pose_tok,
        ),
        "pose memory read (inquire)": (
            lambda pr, g, m: net.apply({"params": pr}, g, m, method=CUT3RNet.inquire),
            params,
            jnp.mean(feat, 0),
            mem,
        ),
        "pose memory write (update)": (
            lambda pr, g, m, po: net.apply({"params": pr}, m, g, po, method=CUT3RNet.update_memory),
            params,
            jnp.mean(feat, 0),
            mem,
            ptok,
        ),
        "pose head": (lambda ph, t: PoseDecoder(cfg.dec_embed_dim).apply({"params": ph}, t), dh["pose_head"], ptok),
        "DPT self-view head (pts3d_in_self_view, conf_self)": (
            lambda ph, x: pts_conf(DPTAdapter(4, pp).apply({"params": ph}, x, hw), cfg.conf_mode),
            dh["dpt_self"],
            plain,
        ),
        "DPT rgb head": (lambda ph, x: DPTAdapter(3, pp).apply({"params": ph}, x, hw), dh["dpt_rgb"], plain),
        "pose-conditioned blocks + DPT cross head (pts3d_in_other_view, conf)": (cross_head, dh, plain, ptok),
        "all heads in one program (as in the step)": (
            lambda pr, hi: net.apply({"params": pr}, hi, pos, hw, method=CUT3RNet.head),
            params,
            head_in,
        ),
        "gates (ttsa3r update rate + state update)": (
            lambda c, pc, f, pf, lm, am, s: gates_lib.apply_update(
                gates_lib.update_rate(
                    gate,
                    gates_lib.GateInputs(
                        cand=c,
                        prev_cand=pc,
                        feat=f,
                        prev_feat=pf,
                        logit_mean=lm,
                        abs_logit_mean=am,
                        first=jnp.array(False),
                    ),
                )["update_rate"],
                c,
                s,
            ),
            cand,
            state,
            feat,
            feat * 0.9,
            lm,
            am,
            state,
        ),
        "post-processing (c2w, depth, focal, intrinsics)": (
            lambda pts, cam: (
                geometry.pose_encoding_to_c2w(cam),
                geometry.depth_from_pts3d(pts),
                geometry.intrinsics_from_focal(geometry.estimate_focal_weiszfeld(pts), h, w),
            ),
            self_pts,
            jnp.zeros((7,)).at[3].set(1.0),
        ),
    }
    print(
        f"# {args.model}, one frame {h}x{w} ({n} tokens), {platform.machine()} {platform.processor()}, "
        f"{jax.devices()}, jax {jax.__version__}; best of {args.repeats}"
    )
    torch_col = bool(torch_ms)
    print("| part | ms/frame | GFLOP | GFLOP/s |" + (" torch ms/frame |" if torch_col else ""))
    print("|---|---|---|---|" + ("---|" if torch_col else ""))
    total_t = total_f = 0.0
    for name, (fn, *a) in parts.items():
        t, f = timed(fn, *a, repeats=args.repeats)
        if name in IN_ALL_HEADS:
            name = f"  {name} (alone; in the row below)"
        else:
            total_t += t
            total_f += f
        ref = torch_ms.get(TORCH_PART.get(name.strip().split(" (alone")[0], ""))
        extra = (f" {ref:.1f} |" if ref is not None else " |") if torch_col else ""
        print(f"| {name} | {t * 1e3:.1f} | {f:.1f} | {f / t if t else 0:.0f} |{extra}", flush=True)
    extra = f" {sum(torch_ms.values()):.1f} |" if torch_col else ""
    print(
        f"| sum of parts (heads counted once) | {total_t * 1e3:.1f} | {total_f:.1f} | {total_f / total_t:.0f} |{extra}"
    )


if __name__ == "__main__":
    main()
