"""One prepared check of ttsa3r_jax on an accelerator: parity with the official PyTorch code there, speed, memory.

    # on a bare GPU machine (its preinstalled jax and torch; nothing is downloaded), at most ~8 minutes:
    bash benchmarks/accelerator_check.sh --official /path/to/CUT3R --out accelerator_check.json
    # the same code path on CPU at tiny sizes (the suite runs it: tests/test_accelerator_check.py), seconds:
    python benchmarks/accelerator_check.py --dry-run --out /tmp/accelerator_check.json

What it measures, in this order (each step is skipped, and says so, once ``--budget`` seconds are spent):

1. devices and versions (python, jax, jaxlib, its CUDA plugin, flax, numpy, torch), and the CPU attention kernel
   switched off (``TTSA3R_CPU_ATTENTION=0``: the check measures XLA's and the accelerator's own kernels);
2. the checkpoint: the released 512-DPT architecture with random weights, generated from
   ``tests/fixtures/full_512_dpt_manifest.json`` by ``benchmarks/random_checkpoint.py`` (needs torch), or
   ``--checkpoint``; the dry run takes the tiny fixture checkpoint;
3. the official code (``--official PATH``, a clone of CUT3R, TTT3R or TTSA3R, imported unmodified as
   ``benchmarks/compare_official.py`` does, with its arrangements), in a subprocess on the same GPU: float32 with
   TF32 off, its outputs at the first size and its seconds per frame at every size;
4. ours at each size (``--sizes``, default 512x144 and 512x384), each case a first call (compiling; its time is the
   compile time of the first call plus one run) and the best of ``--repeats`` calls, as frames per second:
   ``f32`` (matmul precision ``highest``, the parity setting) with all outputs and with depth + pose only, the same
   in ``bf16``, a batch of 4 videos against one (``B4``), a K = 4 tau sweep against one run (``sweep4``), and the
   chunk's views encoded per view against in one batched call (``encode_views``, where the model config has it);
   the GPU's peak memory after each case (the process's peak so far: ``memory_stats()["peak_bytes_in_use"]``);
5. parity: ours (the first size's ``f32`` all-outputs run) against the official outputs, every head output's max
   abs / max |official| and the worst, next to the CPU's bar (``HEAD_BAR`` of the tests, 1e-4).

It prints one table and writes one JSON (``--out``). The official code runs in its own process, so that torch and
XLA do not share a GPU allocator (ours runs with ``XLA_PYTHON_CLIENT_PREALLOCATE=false``).
"""

from __future__ import annotations

import os

# before jax is imported: no preallocated 75 % of the GPU (the official worker shares the card), and the CPU kernel
# off (it is not what runs on an accelerator, and the host's compiler is no part of the check)
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
os.environ["TTSA3R_CPU_ATTENTION"] = "0"

import argparse
import importlib.metadata
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent))

import compare_official as co  # the official code's import, arrangements, views, comparison

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

MARKER = "@@accelerator_check@@ "
MANIFEST = ROOT / "tests" / "fixtures" / "full_512_dpt_manifest.json"
TINY = ROOT / "tests" / "fixtures" / "tiny_dpt.pth"
HEAD_BAR = 1e-4  # the tests' bar for head outputs against the official code (tests/helpers.py)
DEPTH_POSE = ("depth", "camera_pose")
PARITY_KEYS = ("pts3d_in_self_view", "conf_self", "pts3d_in_other_view", "conf", "camera_pose", "rgb")


class Budget:
    """A deadline: each step runs while time is left, else it is recorded as skipped."""

    def __init__(self, seconds: float):
        self.start = time.perf_counter()
        self.seconds = seconds

    def left(self) -> float:
        return self.seconds - (time.perf_counter() - self.start)

    def run(self, record: dict, name: str, fn, need: float = 0.0):
        if self.left() <= need:
            record[name] = {"skipped": f"deadline ({self.seconds:.0f} s budget spent)"}
            return None
        try:
            record[name] = fn()
        except Exception as err:  # one failed case is a result, not the end of the check
            record[name] = {"error": f"{type(err).__name__}: {str(err)[:400]}"}
        return record[name]


def _version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def environment() -> dict:
    import jax

    from ttsa3r_jax.kernels import attention as kernel

    plugins = {
        d.metadata["Name"]: d.version
        for d in importlib.metadata.distributions()
        if d.metadata["Name"] and d.metadata["Name"].startswith(("jax-cuda", "jax_cuda", "jax-rocm", "libtpu"))
    }
    return {
        "python": platform.python_version(),
        "machine": co._machine(),
        "jax": jax.__version__,
        "jaxlib": _version("jaxlib"),
        "plugins": plugins,
        "flax": _version("flax"),
        "numpy": np.__version__,
        "torch": _version("torch"),
        "backend": jax.default_backend(),
        "devices": [f"{d} ({d.platform}, {getattr(d, 'device_kind', '')})" for d in jax.devices()],
        "cpu_kernel": {"available": kernel.available(), "reason": kernel.unavailable_reason()},
    }


def _peak_gib() -> float | None:
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**30


# ------------------------------------------------------------------------------------------------ ours
def _cases(model, encode_views: bool) -> list[tuple[str, object, dict, int]]:
    """(name, model, reconstruct keywords, videos) per case; the first is the parity run."""
    import ttsa3r_jax
    from ttsa3r_jax.loading import Model

    bf16 = ttsa3r_jax.with_dtype(model, "bfloat16")
    cases = [
        ("f32 all", model, {}, 1),
        ("f32 depth+pose", model, {"outputs": DEPTH_POSE}, 1),
        ("bf16 all", bf16, {}, 1),
        ("bf16 depth+pose", bf16, {"outputs": DEPTH_POSE}, 1),
        ("f32 all B4", model, {}, 4),
        ("f32 all sweep4", model, {"tau": (0.5, 1.0, 1.5, 2.0)}, 1),
    ]
    if encode_views:
        for mode in ("per_view", "batched"):
            cases.append((f"f32 all encode {mode}", Model(model.cfg.replace(encode_views=mode), model.params), {}, 1))
    return cases


def _call(model, frames: np.ndarray, kwargs: dict, videos: int):
    import jax

    import ttsa3r_jax

    if videos > 1:
        images = np.broadcast_to(frames, (videos, *frames.shape))
        pred = ttsa3r_jax.reconstruct(model, images, update="ttsa3r", lengths=[len(frames)] * videos, **kwargs)
    else:
        pred = ttsa3r_jax.reconstruct(model, frames, update="ttsa3r", **kwargs)
    return jax.block_until_ready(dict(pred))


def time_case(model, frames: np.ndarray, kwargs: dict, videos: int, repeats: int, budget: Budget) -> dict:
    t0 = time.perf_counter()
    first_out = _call(model, frames, kwargs, videos)
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        if times and budget.left() <= 0:
            break
        t0 = time.perf_counter()
        _call(model, frames, kwargs, videos)
        times.append(time.perf_counter() - t0)
    best = min(times) if times else None
    n = len(frames) * videos
    return {
        "first_call_s": first,
        "best_s": best,
        "repeats": len(times),
        "fps": n / best if best else None,
        "frames": n,
        "peak_gpu_gib": _peak_gib(),
        "_outputs": first_out,
    }


# ------------------------------------------------------------------------------------------------ the official code
def official_worker(args) -> dict:
    """In its own process: the official model on the accelerator (float32, TF32 off), outputs at the first size."""
    repo = co.identify_repo(args.official)
    torch = co._install_official_arrangements(repo["src"])
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    torch.set_float32_matmul_precision("highest")
    import dust3r.model as official_model
    import models.croco as croco_module
    import models.pos_embed as pos_embed_module

    rope = co._curope_emulation(torch)  # the CUDA extension is not built in a bare clone
    croco_module.RoPE2D = pos_embed_module.RoPE2D = rope
    device = "cuda" if torch.cuda.is_available() else "cpu"
    rule = co.REPO_RULES[repo["kind"]][-1]
    entry = co.ENTRIES["stream"][repo["kind"]]
    result = {"repo": repo, "rule": rule, "entry": entry, "device": device, "torch": torch.__version__, "sizes": {}}
    with torch.inference_mode():
        t0 = time.perf_counter()
        model = official_model.load_model(args.checkpoint, device=device, verbose=False)
        model.eval()
        result["load_s"] = time.perf_counter() - t0
        if repo["kind"] == "ttt3r":
            model.config.model_update_type = rule

        def views(frames):
            out = co._official_views(torch, frames)
            return [{k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in view.items()} for view in out]

        def call(v):
            ress = getattr(model, entry)(v, device, ret_state=True)[0]
            if device == "cuda":
                torch.cuda.synchronize()
            return ress

        for i, (w, h) in enumerate(args.sizes):
            frames = co.make_frames(args.frames, w, h, args.seed)
            if device == "cuda":
                torch.cuda.reset_peak_memory_stats()
            t0 = time.perf_counter()
            ress = call(views(frames))
            first = time.perf_counter() - t0
            if i == 0 and args.npz:
                arrays = {
                    k: torch.cat([r[k] for r in ress], 0).float().cpu().numpy() for k in PARITY_KEYS if k in ress[0]
                }
                np.savez(args.npz, **arrays)
            del ress
            best = co._best_of(call, args.repeats, prepare=lambda frames=frames: views(frames))
            result["sizes"][f"{w}x{h}"] = {
                "first_call_s": first,
                "best_s": best,
                "fps": args.frames / best if np.isfinite(best) else None,
                "peak_gpu_gib": torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else None,
            }
    return result


def run_official(args, checkpoint: str, npz: Path, budget: Budget) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--official-worker", "--official", args.official]
    cmd += ["--checkpoint", checkpoint, "--npz", str(npz), "--frames", str(args.frames), "--seed", str(args.seed)]
    cmd += ["--repeats", str(args.repeats), "--sizes", ",".join(f"{w}x{h}" for w, h in args.sizes)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=max(10.0, budget.left()))
    except subprocess.TimeoutExpired:
        return {"error": "the official worker ran past the budget"}
    for line in proc.stdout.splitlines():
        if line.startswith(MARKER):
            return json.loads(line[len(MARKER) :])
    return {"error": f"official worker exit {proc.returncode}: {proc.stderr.strip()[-1500:]}"}


# ------------------------------------------------------------------------------------------------ parent
def make_checkpoint(args, tmp: Path) -> tuple[str, dict]:
    if args.checkpoint:
        return args.checkpoint, {"checkpoint": args.checkpoint}
    if args.dry_run:
        return str(TINY), {"checkpoint": str(TINY), "architecture": "tiny_dpt fixture"}
    import random_checkpoint

    t0 = time.perf_counter()
    summary = random_checkpoint.write_checkpoint(random_checkpoint.load_manifest(MANIFEST), tmp / "full_512.pth")
    summary["generate_s"] = time.perf_counter() - t0
    summary["architecture"] = "released 512-DPT, random weights (seed 0)"
    return summary["out"], summary


def parity(ours: dict, official_npz: Path) -> dict:
    with np.load(official_npz) as f:
        official = {k: f[k] for k in f.files}
    got = co.compare_arrays(official, {k: np.asarray(v) for k, v in ours.items()})
    got = {k: v for k, v in got.items() if k in PARITY_KEYS}
    rels = [v["max_rel"] for v in got.values() if "max_rel" in v]
    worst = max(rels) if rels else None
    return {
        "outputs": got,
        "worst_max_rel": worst,
        "cpu_bar": HEAD_BAR,
        "within_cpu_bar": worst is not None and worst <= HEAD_BAR,
    }


def check(args) -> dict:
    import jax

    import ttsa3r_jax

    budget = Budget(args.budget)
    report: dict = {"started": time.strftime("%Y-%m-%d %H:%M:%S"), "budget_s": args.budget, "dry_run": args.dry_run}
    report["environment"] = environment()
    try:
        report["commit"] = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        report["commit"] = None
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        ck = budget.run(report, "checkpoint", lambda: make_checkpoint(args, tmp)[1])
        checkpoint = (ck or {}).get("out") or (ck or {}).get("checkpoint")
        npz = tmp / "official.npz"
        if not args.official:
            report["official"] = {"skipped": "no --official PATH given"}
        elif checkpoint:
            budget.run(report, "official", lambda: run_official(args, checkpoint, npz, budget))
        report["ours"] = {}
        model = None
        if checkpoint:
            t0 = time.perf_counter()
            model = ttsa3r_jax.load_model(checkpoint)
            jax.block_until_ready(model.params)
            report["load_s"] = time.perf_counter() - t0
        has_encode = model is not None and hasattr(model.cfg, "encode_views")
        report["encode_views"] = model.cfg.encode_views if has_encode else "not available (no ModelConfig.encode_views)"
        jax.config.update("jax_default_matmul_precision", "highest")
        for i, (w, h) in enumerate(args.sizes):
            frames = co.make_frames(args.frames, w, h, args.seed)
            per_size = report["ours"].setdefault(f"{w}x{h}", {})
            for name, m, kwargs, videos in _cases(model, has_encode) if model is not None else []:
                got = budget.run(
                    per_size,
                    name,
                    lambda m=m, kwargs=kwargs, videos=videos, frames=frames: time_case(
                        m, frames, kwargs, videos, args.repeats, budget
                    ),
                )
                outputs = got.pop("_outputs", None) if isinstance(got, dict) else None
                if i == 0 and name == "f32 all" and outputs is not None and npz.is_file():
                    report["parity"] = parity(outputs, npz)
        if "parity" not in report:
            report["parity"] = {"skipped": "no official outputs" if args.official else "no --official PATH given"}
    report["elapsed_s"] = time.perf_counter() - budget.start
    return report


def _fmt(x, spec=".1f") -> str:
    return "-" if x is None else format(x, spec)


def table(report: dict) -> str:
    env = report["environment"]
    lines = [
        f"ttsa3r_jax accelerator check: {', '.join(env['devices'])}",
        f"python {env['python']}, jax {env['jax']}, jaxlib {env['jaxlib']} {env['plugins'] or ''}, "
        f"flax {env['flax']}, torch {env['torch']}; CPU kernel: {env['cpu_kernel']['reason']}",
        f"encode_views: {report.get('encode_views')}",
        "",
        f"{'size':<9} {'case':<26} {'fps':>8} {'best s':>8} {'first call s':>13} {'peak GPU GiB':>13}",
    ]
    for size, cases in report.get("ours", {}).items():
        for name, r in cases.items():
            if "fps" in r:
                lines.append(
                    f"{size:<9} {name:<26} {_fmt(r['fps']):>8} {_fmt(r['best_s'], '.3f'):>8} "
                    f"{_fmt(r['first_call_s']):>13} {_fmt(r['peak_gpu_gib'], '.2f'):>13}"
                )
            else:
                lines.append(f"{size:<9} {name:<26} {r.get('skipped') or r.get('error')}")
        one, b4, sweep = (cases.get(k, {}) for k in ("f32 all", "f32 all B4", "f32 all sweep4"))
        if one.get("fps") and b4.get("fps"):
            lines.append(f"{size:<9} {'B4 / B1 throughput':<26} {b4['fps'] / one['fps']:>8.2f}")
        if one.get("best_s") and sweep.get("best_s"):
            lines.append(f"{size:<9} {'sweep4 / one run time':<26} {sweep['best_s'] / one['best_s']:>8.2f}")
    off = report.get("official", {})
    for size, r in off.get("sizes", {}).items():
        lines.append(
            f"{size:<9} {'official ' + off['rule'] + ' f32':<26} {_fmt(r['fps']):>8} {_fmt(r['best_s'], '.3f'):>8} "
            f"{_fmt(r['first_call_s']):>13} {_fmt(r['peak_gpu_gib'], '.2f'):>13}"
        )
    if "sizes" not in off:
        lines.append(f"official: {off.get('skipped') or off.get('error')}")
    par = report.get("parity", {})
    if "outputs" in par:
        lines.append("")
        for key, r in par["outputs"].items():
            lines.append(f"parity {key:<22} max rel {_fmt(r.get('max_rel'), '.3g')}")
        lines.append(f"parity worst max rel {_fmt(par['worst_max_rel'], '.3g')} (CPU bar {par['cpu_bar']:g})")
    else:
        lines.append(f"parity: {par.get('skipped')}")
    lines.append(f"elapsed {report['elapsed_s']:.0f} s of a {report['budget_s']:.0f} s budget")
    return "\n".join(lines)


def _size_list(text: str) -> list[tuple[int, int]]:
    return [co.parse_size(s) for s in text.split(",") if s.strip()]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--official", help="a clone of CUT3R, TTT3R or TTSA3R (its work tree), for parity and its speed")
    p.add_argument("--checkpoint", help="a .pth to use instead of the generated 512-DPT random-weight one")
    p.add_argument("--sizes", type=_size_list, default=None, help="W x H list (default 512x144,512x384)")
    p.add_argument("--frames", type=int, default=None, help="frames per video (default 8; dry run 2)")
    p.add_argument("--repeats", type=int, default=None, help="timed calls after the first (default 2; dry run 1)")
    p.add_argument("--budget", type=float, default=420.0, help="seconds after which what is left is skipped")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="accelerator_check.json", help="the JSON report")
    p.add_argument("--dry-run", action="store_true", help="CPU, the tiny fixture checkpoint, 64x32, 2 frames")
    p.add_argument("--official-worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--npz", help=argparse.SUPPRESS)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.dry_run:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    args.sizes = args.sizes or ([(64, 32)] if args.dry_run else [(512, 144), (512, 384)])
    args.frames = args.frames or (2 if args.dry_run else 8)
    args.repeats = args.repeats if args.repeats is not None else (1 if args.dry_run else 2)
    if args.official_worker:
        print(MARKER + json.dumps(official_worker(args)), flush=True)
        return 0
    if args.official:
        try:
            co.identify_repo(args.official)
        except co.RepoError as err:
            print(f"accelerator_check: error: {err}", file=sys.stderr)
            return 2
    report = check(args)
    print(table(report), flush=True)
    Path(args.out).write_text(json.dumps(report, indent=1, default=str) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
