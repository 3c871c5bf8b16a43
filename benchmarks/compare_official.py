"""Side by side: the official PyTorch CUT3R / TTT3R / TTSA3R code and ttsa3r_jax on the same checkpoint and frames.

    # tiny model, all three official clones, outputs compared
    python benchmarks/random_checkpoint.py --manifest tests/fixtures/tiny_dpt_weights_manifest.json --out /tmp/tiny.pth
    python benchmarks/compare_official.py --checkpoint /tmp/tiny.pth \\
        --official-repo /path/CUT3R --official-repo /path/TTT3R --official-repo /path/ttsa3r \\
        --sizes 96x48 --rules cut3r,ttt3r,ttsa3r --frames 3 --repeats 1 --check

    # released 512 DPT architecture with random weights (generated from the manifest on the fly)
    python benchmarks/compare_official.py --manifest tests/fixtures/full_512_dpt_manifest.json \\
        --official-repo ... --sizes 512x144,512x384 --rules cut3r,ttt3r,ttsa3r --frames 4 --repeats 2

Sizes are W x H (multiples of 16). Each ``--official-repo`` is a work tree (a clone) of one of the official repos
``CUT3R/CUT3R``, ``Inception3D/TTT3R``, ``anonus2357/ttsa3r``; which is which is read from its
``src/dust3r/model.py``. The official code is imported from that clone at run time, unmodified; it needs torch,
transformers, accelerate and einops importable (``--official-pythonpath DIR`` prepends a folder of such packages,
``--official-python`` picks another interpreter). Nothing of it is copied here.

Which official code runs which rule (``--official-entry``):

    repo    rules                          stream (default)                  forward
    CUT3R   cut3r                          model.forward_recurrent           model(views, ret_state=True)
    TTT3R   cut3r, ttt3r (update type)     model.forward_recurrent_lighter   model(views, ret_state=True)
    TTSA3R  ttsa3r                         model.forward_recurrent           model(views, ret_state=True)

``stream`` is the per-frame streaming loop (what TTT3R's and TTSA3R's demo.py call; TTT3R's plain
``forward_recurrent`` ignores ``model_update_type``, hence its ``_lighter`` variant). ``forward`` is ``_forward_impl``
(all frames encoded in one batch first; what CUT3R's demo.py calls through ``inference()``). ``demo`` is what each
repo's demo.py calls. All give the same numbers (the fixture README's cross-checks); speed and memory differ.
TTT3R's rule is ``model.config.model_update_type``, set after loading as its demo.py does (a freshly loaded model's
config has no such attribute, so TTT3R's code raises AttributeError unless it is set).

Arrangements around the official code on a CPU (tests/fixtures/OFFICIAL_README.md, "Things that had to be
arranged"; no official file is edited): ``models.croco.RoPE2D`` is replaced, before the model is built, by a float32
emulation of the curope kernel (the pure-PyTorch fallback fails on the pose token's position -1 and the compiled
kernel's CPU branch rejects float16); ``torchvision._meta_registrations`` is stubbed; ``argparse.Namespace`` is
allowed for ``torch.load``; ``viser_utils`` is stubbed; ``inference()`` is bypassed (TTSA3R's calls
``torch.cuda.synchronize``). ``torch.set_num_threads(--threads)``, ``torch.inference_mode()``, ``model.eval()``.
Ours: ``ttsa3r_jax.load_model(pth)``, ``ttsa3r_jax.reconstruct(model, images, update=rule)`` with matmul precision
``highest`` and ``jax.block_until_ready`` on every output. Both workers are pinned to ``--threads`` cores when the
machine has more.

Each implementation runs in its own subprocess per size (per rule too with ``--isolate-rules``), one after the
other; a worker prints one JSON line: load seconds, per rule the first call's seconds (a warm-up, timed on its
own; for us it includes compiling) and the best of ``--repeats`` further calls in seconds per frame, and peak RSS
from the OS
(``getrusage(RUSAGE_SELF).ru_maxrss`` and ``/proc/self/status`` VmHWM; the process's peak over loading and all
its rules). Inputs: ``--frames`` deterministic uniform random frames in [-1, 1] (``--seed``), (T, H, W, 3) for us,
the official demo's per-view dicts ((1, 3, H, W) ``img``, ``true_shape``, ``idx``, ``instance``, ``img_mask``,
``ray_mask``, ``update``, ``reset``, NaN ``ray_map``) for the official code.

``--check`` saves every worker's first-call outputs as npz and compares ours with each official run: max abs and
max rel (max abs / max |official|) of pts3d_in_self_view, conf_self, conf, camera_pose, pts3d_in_other_view, rgb
(depth = pts3d_in_self_view z when ours returns only depth). The official image encoder rounds q and k to float16
around RoPE (ours too by default), so ~1e-4 relative on encoder-driven outputs is normal.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
MARKER = "@@compare_official@@ "
RULES = ("cut3r", "ttt3r", "ttsa3r")
REPO_NAMES = {"cut3r": "CUT3R", "ttt3r": "TTT3R", "ttsa3r": "TTSA3R"}
REPO_RULES = {"cut3r": ("cut3r",), "ttt3r": ("cut3r", "ttt3r"), "ttsa3r": ("ttsa3r",)}
ENTRIES = {
    "stream": {"cut3r": "forward_recurrent", "ttt3r": "forward_recurrent_lighter", "ttsa3r": "forward_recurrent"},
    "forward": {"cut3r": "forward", "ttt3r": "forward", "ttsa3r": "forward"},
    "demo": {"cut3r": "forward", "ttt3r": "forward_recurrent_lighter", "ttsa3r": "forward_recurrent"},
}
CHECK_KEYS = ("pts3d_in_self_view", "conf_self", "conf", "camera_pose", "pts3d_in_other_view", "rgb")


class RepoError(ValueError):
    """The given path is not a work tree of one of the three official repos."""


# ------------------------------------------------------------------------------------------------ repo detection
def identify_repo(path: str | os.PathLike) -> dict:
    """``{"kind": cut3r|ttt3r|ttsa3r, "name", "path", "src", "commit"}`` from the clone's ``src/dust3r/model.py``."""
    root = Path(path).expanduser().resolve()
    expected = "a clone (work tree) of CUT3R/CUT3R, Inception3D/TTT3R or anonus2357/ttsa3r"
    if not root.is_dir():
        raise RepoError(f"--official-repo {path}: no such directory (expected {expected})")
    model_py = root / "src" / "dust3r" / "model.py"
    if not model_py.is_file():
        hint = " (this looks like a bare git directory; check out a work tree)" if (root / "objects").is_dir() else ""
        raise RepoError(f"--official-repo {path}: no src/dust3r/model.py, so not {expected}{hint}")
    text = model_py.read_text(errors="replace")
    if "class ARCroco3DStereo" not in text or "def load_model" not in text:
        raise RepoError(
            f"--official-repo {path}: src/dust3r/model.py defines no ARCroco3DStereo/load_model, so not {expected}"
        )
    if "def forward_recurrent_lighter" in text and "model_update_type" in text:
        kind = "ttt3r"
    elif "temporal_mask" in text and "spatial_mask" in text and "prev_new_state_feat" in text:
        kind = "ttsa3r"
    elif "def forward_recurrent" in text and "model_update_type" not in text:
        kind = "cut3r"
    else:
        raise RepoError(
            f"--official-repo {path}: a CUT3R-family model.py, but neither CUT3R's, TTT3R's nor "
            f"TTSA3R's (expected {expected})"
        )
    for needed in ("src/croco/models/croco.py", "src/croco/models/pos_embed.py"):
        if not (root / needed).is_file():
            raise RepoError(f"--official-repo {path}: {needed} is missing (incomplete clone)")
    commit = None
    try:  # only when the clone itself is a git work tree (not a folder inside some other repository)
        top, head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--show-toplevel", "HEAD"], capture_output=True, text=True, timeout=10
        ).stdout.split()[:2]
        commit = head if Path(top).resolve() == root else None
    except (OSError, subprocess.SubprocessError, ValueError):
        pass
    return {"kind": kind, "name": REPO_NAMES[kind], "path": str(root), "src": str(root / "src"), "commit": commit}


# ------------------------------------------------------------------------------------------------ shared helpers
def parse_size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"size {text!r} is not WxH (e.g. 512x144)")
    w, h = int(m.group(1)), int(m.group(2))
    if w % 16 or h % 16 or not w or not h:
        raise argparse.ArgumentTypeError(f"size {text}: W and H must be positive multiples of 16")
    return w, h


def make_frames(frames: int, w: int, h: int, seed: int) -> np.ndarray:
    """Deterministic (T, H, W, 3) float32 frames, uniform in [-1, 1]."""
    return np.random.default_rng([seed, w, h, frames]).uniform(-1.0, 1.0, (frames, h, w, 3)).astype(np.float32)


def _pin_threads(threads: int) -> list[int]:
    cores = sorted(os.sched_getaffinity(0))
    if 0 < threads < len(cores):
        os.sched_setaffinity(0, cores[:threads])
    return sorted(os.sched_getaffinity(0))


def _memory() -> dict:
    """Peak and current memory of this process in GiB, as the OS reports them."""
    out = {"ru_maxrss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}  # KiB on Linux
    try:
        with open("/proc/self/status") as f:
            for line in f:
                name, _, value = line.partition(":")
                if name in ("VmHWM", "VmRSS"):
                    out[f"{name}_gib"] = int(value.split()[0]) / 2**20  # kB
    except OSError:
        pass
    return out


def _emit(result: dict) -> None:
    sys.stdout.flush()
    print(MARKER + json.dumps(result), flush=True)


def _npz_path(outdir: str, impl: str, size: tuple[int, int], rule: str) -> Path:
    return Path(outdir) / f"{impl}_{size[0]}x{size[1]}_{rule}.npz"


# ------------------------------------------------------------------------------------------------ official worker
def _install_official_arrangements(src: str):
    """sys.path and stubs for importing the official ``dust3r`` package on a CPU-only machine; returns torch."""
    if src not in sys.path:
        sys.path.insert(0, src)
    # A PyPI torchvision wheel (CUDA build) cannot register its meta kernels against CPU torch; transformers
    # imports it when present. Nothing here uses torchvision ops.
    sys.modules.setdefault("torchvision._meta_registrations", types.ModuleType("torchvision._meta_registrations"))
    if "viser_utils" not in sys.modules:  # TTT3R demo.prepare_output imports it and never calls it
        stub = types.ModuleType("viser_utils")
        stub.convert_scene_output_to_glb = stub.PointCloudViewer = None
        sys.modules["viser_utils"] = stub
    import torch

    torch.serialization.add_safe_globals([argparse.Namespace])  # ckpt["args"] under weights_only torch.load
    return torch


def _curope_emulation(torch):
    """A float32 pure-PyTorch emulation of the curope ``rope_2d`` kernel (drop-in for ``models.croco.RoPE2D``).

    Tokens (B, heads, N, D), positions (B, N, 2) as (y, x). Per head the first half of the channels is rotated by
    y, the second by x; inside a half, channel d (d < D/4) pairs with d + D/4, angle = pos / base**(d / (D/4)).
    Arithmetic in float32, result cast back to the input dtype (the CUDA kernel does the same for half).
    """

    class CuRoPE2DEmulation(torch.nn.Module):
        def __init__(self, freq=100.0, F0=1.0):
            super().__init__()
            self.base = float(freq)
            self.F0 = float(F0)

        def forward(self, tokens, positions):
            if tokens.shape[-1] % 4:
                raise RuntimeError(f"RoPE2D needs head_dim % 4 == 0, got {tokens.shape[-1]}")
            dtype = tokens.dtype
            t = tokens.float()
            q = t.shape[-1] // 4
            denom = torch.pow(
                torch.tensor(self.base, dtype=torch.float32), torch.arange(q, dtype=torch.float32) / float(q)
            )
            parts = []
            for axis in (0, 1):
                angle = (self.F0 * positions[..., axis].float())[:, None, :, None] / denom  # (B, 1, N, q)
                c, s = torch.cos(angle), torch.sin(angle)
                u = t[..., 2 * q * axis : 2 * q * axis + q]
                v = t[..., 2 * q * axis + q : 2 * q * (axis + 1)]
                parts += [u * c - v * s, v * c + u * s]
            return torch.cat(parts, dim=-1).to(dtype)

    return CuRoPE2DEmulation


def _official_views(torch, frames: np.ndarray) -> list[dict]:
    """The official demo.prepare_input layout for image-only views (batch 1, no reset, no revisit)."""
    views = []
    t, h, w, _ = frames.shape
    for i in range(t):
        img = torch.from_numpy(np.ascontiguousarray(frames[i].transpose(2, 0, 1)[None]))
        views.append(
            {
                "img": img,
                "ray_map": torch.full((1, 6, h, w), torch.nan),
                "true_shape": torch.from_numpy(np.int32([[h, w]])),
                "idx": i,
                "instance": str(i),
                "camera_pose": torch.from_numpy(np.eye(4, dtype=np.float32)).unsqueeze(0),
                "img_mask": torch.tensor(True).unsqueeze(0),
                "ray_mask": torch.tensor(False).unsqueeze(0),
                "update": torch.tensor(True).unsqueeze(0),
                "reset": torch.tensor(False).unsqueeze(0),
            }
        )
    return views


def _official_call(model, entry: str, views):
    if entry == "forward":
        output, _ = model(views, ret_state=True)
        return output.ress
    if entry == "forward_recurrent":
        ress, _, _ = model.forward_recurrent(views, "cpu", ret_state=True)
        return ress
    if entry == "forward_recurrent_lighter":
        ress, _, _ = model.forward_recurrent_lighter(views, "cpu", ret_state=True)
        return ress
    raise ValueError(entry)


def official_worker(args) -> dict:
    repo = identify_repo(args.repo)
    cores = _pin_threads(args.threads)
    torch = _install_official_arrangements(repo["src"])
    torch.set_num_threads(args.threads)
    try:
        import dust3r.model as official_model  # from the clone (its src/ is first on sys.path)
        import models.croco as croco_module
        import models.pos_embed as pos_embed_module
    except ImportError as err:
        raise RepoError(
            f"cannot import the official code from {repo['src']}: {err}. It needs torch, transformers, "
            "accelerate and einops (e.g. pip install --no-deps --target DIR transformers accelerate "
            "einops huggingface_hub tokenizers safetensors regex, then --official-pythonpath DIR)"
        ) from err
    if not official_model.__file__.startswith(repo["src"]):
        raise RepoError(
            f"imported dust3r from {official_model.__file__}, not from {repo['src']}; "
            "another dust3r package shadows the clone"
        )
    rope_cls = _curope_emulation(torch)
    croco_module.RoPE2D = rope_cls  # looked up by CroCoNet.__init__ when the model is built
    pos_embed_module.RoPE2D = rope_cls
    entry = ENTRIES[args.official_entry][repo["kind"]]
    w, h = args.size
    frames = make_frames(args.frames, w, h, args.seed)
    result = {
        "impl": "official",
        "repo": repo,
        "entry": entry,
        "size": [w, h],
        "frames": args.frames,
        "threads": args.threads,
        "cores": cores,
        "torch": torch.__version__,
        "rules": {},
    }
    with torch.inference_mode():
        t0 = time.perf_counter()
        model = official_model.load_model(args.checkpoint, device="cpu", verbose=False)
        model.eval()
        result["load_s"] = time.perf_counter() - t0
        result["after_load"] = _memory()
        for rule in args.rules:
            if rule not in REPO_RULES[repo["kind"]]:
                raise RepoError(f"{repo['name']} has no {rule!r} update rule")
            if repo["kind"] == "ttt3r":
                model.config.model_update_type = rule  # as TTT3R demo.py does after loading
            views = _official_views(torch, frames)
            t0 = time.perf_counter()
            ress = _official_call(model, entry, views)
            first = time.perf_counter() - t0
            if args.outdir:
                arrays = {
                    k: torch.cat([r[k] for r in ress], 0).float().numpy()
                    for k in ress[0]
                    if isinstance(ress[0][k], torch.Tensor)
                }
                np.savez(_npz_path(args.outdir, f"official-{repo['kind']}", args.size, rule), **arrays)
            del ress
            best = _best_of(
                lambda views: _official_call(model, entry, views),
                args.repeats,
                prepare=lambda: _official_views(torch, frames),
            )
            result["rules"][rule] = _rule_result(first, best, args)
    result["memory"] = _memory()
    return result


def _best_of(call, repeats: int, prepare=lambda: None) -> float:
    """Seconds of the fastest of ``repeats`` timed ``call(prepare())`` (``prepare`` is not timed); inf if none."""
    best = float("inf")
    for _ in range(repeats):
        arg = prepare()
        t0 = time.perf_counter()
        out = call(arg)
        best = min(best, time.perf_counter() - t0)
        del out
    return best


def _rule_result(first: float, best: float, args) -> dict:
    return {"first_s": first, "s_per_frame": best / args.frames if args.repeats else None, "memory": _memory()}


# ------------------------------------------------------------------------------------------------ our worker
def ours_worker(args) -> dict:
    import inspect

    cores = _pin_threads(args.threads)
    import jax

    jax.config.update("jax_default_matmul_precision", "highest")
    import ttsa3r_jax

    w, h = args.size
    images = make_frames(args.frames, w, h, args.seed)
    kwargs = {}
    outputs_note = "all"
    if args.outputs:
        if "outputs" in inspect.signature(ttsa3r_jax.reconstruct).parameters:
            kwargs["outputs"] = tuple(args.outputs)
            outputs_note = ",".join(args.outputs)
        else:
            outputs_note = "all (this ttsa3r_jax.reconstruct has no outputs= keyword; --outputs ignored)"
    result = {
        "impl": "ours",
        "size": [w, h],
        "frames": args.frames,
        "threads": args.threads,
        "cores": cores,
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "outputs": outputs_note,
        "rules": {},
    }
    t0 = time.perf_counter()
    model = ttsa3r_jax.load_model(args.checkpoint)
    jax.block_until_ready(model.params)
    result["load_s"] = time.perf_counter() - t0
    result["after_load"] = _memory()
    for rule in args.rules:
        t0 = time.perf_counter()
        pred = jax.block_until_ready(dict(ttsa3r_jax.reconstruct(model, images, update=rule, **kwargs)))
        first = time.perf_counter() - t0
        if args.outdir:
            np.savez(
                _npz_path(args.outdir, "ours", args.size, rule),
                **{k: np.asarray(v) for k, v in pred.items() if k in CHECK_KEYS or k == "depth"},
            )
        del pred

        def timed(_, rule=rule):
            return jax.block_until_ready(dict(ttsa3r_jax.reconstruct(model, images, update=rule, **kwargs)))

        best = _best_of(timed, args.repeats)
        result["rules"][rule] = _rule_result(first, best, args)
    result["memory"] = _memory()
    return result


# ------------------------------------------------------------------------------------------------ parent
def _run_worker(cmd: list[str], env: dict, label: str, timeout: float | None) -> dict:
    print(f"# running {label} ...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s"}
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(MARKER)]
    if proc.returncode != 0 or not lines:
        tail = "\n".join((proc.stdout + "\n" + proc.stderr).strip().splitlines()[-15:])
        print(f"# {label} failed (exit {proc.returncode}):\n{tail}", file=sys.stderr, flush=True)
        last = tail.strip().splitlines()[-1] if tail.strip() else f"exit {proc.returncode}"
        return {"error": last}
    result = json.loads(lines[-1][len(MARKER) :])
    print(f"# {label} done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    return result


def _worker_cmd(python: str, impl: str, checkpoint: str, size, rules, args, outdir, repo=None) -> list[str]:
    cmd = [
        python,
        str(Path(__file__).resolve()),
        "--worker",
        impl,
        "--checkpoint",
        checkpoint,
        "--size",
        f"{size[0]}x{size[1]}",
        "--rules",
        ",".join(rules),
        "--frames",
        str(args.frames),
        "--repeats",
        str(args.repeats),
        "--seed",
        str(args.seed),
        "--threads",
        str(args.threads),
        "--official-entry",
        args.official_entry,
    ]
    if repo:
        cmd += ["--repo", repo]
    if outdir:
        cmd += ["--outdir", outdir]
    if args.outputs and impl == "ours":
        cmd += ["--outputs", ",".join(args.outputs)]
    return cmd


def _gib(result: dict, key: str = "memory") -> str:
    mem = (result or {}).get(key) or {}
    value = mem.get("VmHWM_gib", mem.get("ru_maxrss_gib"))
    return "—" if value is None else f"{value:.2f} GiB"


def _fmt_s(x) -> str:
    if x is None:
        return "—"
    return f"{x:.3g}" if x < 100 else f"{x:.0f}"


def _entry_label(entry: str) -> str:
    return "model(views, ret_state=True)" if entry == "forward" else f"model.{entry}"


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        if names:
            cpu = names[0]
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores ({len(os.sched_getaffinity(0))} usable), {platform.machine()}"


def compare_arrays(official: dict, ours: dict) -> dict:
    """Per key: max abs difference, max rel (max abs / max |official|), max |official|."""
    out = {}
    off = dict(official)
    if "pts3d_in_self_view" in off:
        off.setdefault("depth", off["pts3d_in_self_view"][..., 2])
    for key in CHECK_KEYS + ("depth",):
        if key not in off or key not in ours:
            continue
        a, b = np.asarray(ours[key], np.float64), np.asarray(off[key], np.float64)
        if a.shape != b.shape:
            out[key] = {"error": f"shape {a.shape} vs official {b.shape}"}
            continue
        diff = np.abs(a - b)
        scale = float(np.max(np.abs(b))) if b.size else 0.0
        max_abs = float(np.max(diff)) if diff.size else 0.0
        out[key] = {
            "max_abs": max_abs,
            "max_rel": max_abs / scale if scale else max_abs,
            "max_official": scale,
            "finite": bool(np.isfinite(a).all() and np.isfinite(b).all()),
        }
    return out


def _print_tables(args, results, checks) -> None:
    ours_label = "ours" + (f" (outputs {','.join(args.outputs)})" if args.outputs else "")
    print()
    versions = sorted({f"{k} {r[k]}" for r in results for k in ("jax", "torch") if r.get(k)})
    print(f"Machine: {_machine()}; {args.threads} threads per worker; {', '.join(versions)}")
    clones = {
        (r["repo"]["name"], r["repo"]["path"], r["repo"].get("commit") or "commit unknown (not a git work tree)")
        for r in results
        if r.get("impl") == "official" and "repo" in r
    }
    for name, path, commit in sorted(clones):
        print(f"Official {name}: {path} @ {commit}")
    print(
        f"Checkpoint: {args.checkpoint} ({Path(args.checkpoint).stat().st_size / 2**20:.1f} MiB); "
        f"{args.frames} frames per run, best of {args.repeats}; official entry '{args.official_entry}'"
    )
    if any(r.get("impl") == "ours" and r.get("outputs", "all") != "all" for r in results):
        print("Our outputs: " + "; ".join(sorted({r["outputs"] for r in results if r.get("impl") == "ours"})))
    print()
    print(
        f"| size (WxH) | rule | official code | official s/frame | {ours_label} s/frame | speed ratio "
        "(official/ours) | official peak RSS | ours peak RSS | our first call (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for size in args.sizes:
        sz = f"{size[0]}x{size[1]}"
        for rule in args.rules:
            ours = next(
                (
                    r
                    for r in results
                    if r.get("impl") == "ours" and tuple(r["size"]) == size and rule in r.get("rules", {})
                ),
                None,
            )
            ours_err = next(
                (
                    r
                    for r in results
                    if r.get("impl") == "ours"
                    and tuple(r.get("size", ())) == size
                    and "error" in r
                    and rule in r.get("want_rules", ())
                ),
                None,
            )
            offs = [
                r
                for r in results
                if r.get("impl") == "official"
                and tuple(r.get("size", ())) == size
                and rule in r.get("want_rules", r.get("rules", {}))
            ]
            o_rule = (ours or {}).get("rules", {}).get(rule, {})
            o_s = o_rule.get("s_per_frame")
            o_cell = _fmt_s(o_s) if ours else f"failed: {(ours_err or {}).get('error', '?')}"
            o_mem = _gib(o_rule) if args.isolate_rules else _gib(ours)
            if not offs:
                print(
                    f"| {sz} | {rule} | (no official repo given) | — | {o_cell} | — | — | {o_mem} | "
                    f"{_fmt_s(o_rule.get('first_s'))} |"
                )
            for off in offs:
                name = f"{off['repo_name']} `{_entry_label(ENTRIES[args.official_entry][off['repo_kind']])}`"
                if "error" in off:
                    print(
                        f"| {sz} | {rule} | {name} | failed: {off['error']} | {o_cell} | — | — | {o_mem} | "
                        f"{_fmt_s(o_rule.get('first_s'))} |"
                    )
                    continue
                f_rule = off["rules"].get(rule, {})
                f_s = f_rule.get("s_per_frame")
                ratio = f"{f_s / o_s:.2f}x" if f_s and o_s else "—"
                f_mem = _gib(f_rule) if args.isolate_rules else _gib(off)
                print(
                    f"| {sz} | {rule} | {name} | {_fmt_s(f_s)} | {o_cell} | {ratio} | {f_mem} | {o_mem} | "
                    f"{_fmt_s(o_rule.get('first_s'))} |"
                )
    print()
    print("Per process (peak RSS: VmHWM over loading and every rule the process ran; ru_maxrss is in --json):")
    print()
    print("| size (WxH) | implementation | rules | load (s) | RSS after load | peak RSS | first call (s) per rule |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        if "error" in r:
            continue
        who = "ours" if r["impl"] == "ours" else f"official {r['repo']['name']}"
        firsts = ", ".join(f"{k} {_fmt_s(v['first_s'])}" for k, v in r["rules"].items())
        after = r.get("after_load", {}).get("VmRSS_gib")
        print(
            f"| {r['size'][0]}x{r['size'][1]} | {who} | {','.join(r['rules'])} | {r['load_s']:.2f} | "
            f"{'—' if after is None else f'{after:.2f} GiB'} | {_gib(r)} | {firsts} |"
        )
    if checks:
        print()
        print("Output check, ours vs official on the same inputs: max abs (max rel = max abs / max |official|)")
        print()
        keys = [k for k in CHECK_KEYS + ("depth",) if any(k in c["keys"] for c in checks)]
        print("| size (WxH) | rule | official code | " + " | ".join(keys) + " |")
        print("|---|---|---|" + "---|" * len(keys))
        for c in checks:
            cells = []
            for k in keys:
                v = c["keys"].get(k)
                if v is None:
                    cells.append("—")
                elif "error" in v:
                    cells.append(v["error"])
                else:
                    cells.append(f"{v['max_abs']:.2g} ({v['max_rel']:.2g})" + ("" if v["finite"] else " NaN/inf"))
            print(f"| {c['size']} | {c['rule']} | {c['official']} | " + " | ".join(cells) + " |")
        worst = max((v["max_rel"] for c in checks for v in c["keys"].values() if "max_rel" in v), default=None)
        if worst is not None:
            print(f"\nWorst max rel over all outputs: {worst:.2g} (tolerance {args.check_tol:g})")


def parent(args) -> int:
    try:
        repos = [identify_repo(p) for p in args.official_repo]
    except RepoError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    kinds = [r["kind"] for r in repos]
    dup = sorted({k for k in kinds if kinds.count(k) > 1})
    if dup:
        print(f"error: {', '.join(REPO_NAMES[k] for k in dup)} given twice (--official-repo)", file=sys.stderr)
        return 2
    for r in repos:
        print(f"# {r['path']}: {r['name']}" + (f" @ {r['commit'][:12]}" if r["commit"] else ""), file=sys.stderr)
    missing = [rule for rule in args.rules if not any(rule in REPO_RULES[k] for k in kinds)]
    if missing:
        print(
            f"# no official repo given for rule(s) {', '.join(missing)}: only ours is timed for them", file=sys.stderr
        )
    scratch = tempfile.mkdtemp(prefix="compare_official-")
    try:
        if not args.checkpoint:
            # In a child process: the parent stays small (a vfork-started worker's ru_maxrss can include the
            # parent's peak; VmHWM cannot) and never imports torch.
            args.checkpoint = str(Path(scratch) / "random_checkpoint.pth")
            gen = subprocess.run(
                [
                    sys.executable,
                    str(HERE / "random_checkpoint.py"),
                    "--manifest",
                    args.manifest,
                    "--out",
                    args.checkpoint,
                    "--seed",
                    str(args.seed),
                ],
                capture_output=True,
                text=True,
            )
            if gen.returncode != 0:
                print(
                    f"error: generating a checkpoint from {args.manifest} failed:\n{gen.stderr.strip()}",
                    file=sys.stderr,
                )
                return 2
            print(f"# {gen.stdout.strip()}", file=sys.stderr)
        elif not Path(args.checkpoint).is_file():
            print(f"error: no checkpoint at {args.checkpoint}", file=sys.stderr)
            return 2
        outdir = None
        if args.check:
            outdir = args.keep_outputs or str(Path(scratch) / "outputs")
            Path(outdir).mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1")
        off_env = dict(env)
        if args.official_pythonpath:
            off_env["PYTHONPATH"] = os.pathsep.join([*args.official_pythonpath, env.get("PYTHONPATH", "")]).strip(
                os.pathsep
            )
        ours_env = dict(env, PYTHONPATH=os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).strip(os.pathsep))
        groups = (lambda rules: [[r] for r in rules]) if args.isolate_rules else (lambda rules: [list(rules)])
        results = []
        for size in args.sizes:
            sz = f"{size[0]}x{size[1]}"
            for repo in repos:
                rules = [r for r in args.rules if r in REPO_RULES[repo["kind"]]]
                for group in groups(rules) if rules else []:
                    res = _run_worker(
                        _worker_cmd(
                            args.official_python, "official", args.checkpoint, size, group, args, outdir, repo["path"]
                        ),
                        off_env,
                        f"official {repo['name']} {sz} {','.join(group)}",
                        args.timeout,
                    )
                    res.update(
                        size=list(size),
                        impl="official",
                        repo_name=repo["name"],
                        repo_kind=repo["kind"],
                        want_rules=group,
                    )
                    results.append(res)
            for group in groups(args.rules):
                res = _run_worker(
                    _worker_cmd(sys.executable, "ours", args.checkpoint, size, group, args, outdir),
                    ours_env,
                    f"ours {sz} {','.join(group)}",
                    args.timeout,
                )
                res.update(size=list(size), impl="ours", want_rules=group)
                results.append(res)
        checks = []
        if args.check:
            for size in args.sizes:
                for repo in repos:
                    for rule in args.rules:
                        f_off = _npz_path(outdir, f"official-{repo['kind']}", size, rule)
                        f_ours = _npz_path(outdir, "ours", size, rule)
                        if rule in REPO_RULES[repo["kind"]] and f_off.is_file() and f_ours.is_file():
                            with np.load(f_off) as a, np.load(f_ours) as b:
                                checks.append(
                                    {
                                        "size": f"{size[0]}x{size[1]}",
                                        "rule": rule,
                                        "official": repo["name"],
                                        "keys": compare_arrays(dict(a), dict(b)),
                                    }
                                )
        _print_tables(args, results, checks)
        if args.json:
            Path(args.json).write_text(json.dumps({"results": results, "checks": checks}, indent=1))
        failed = any("error" in r for r in results)
        bad_check = any(
            v.get("max_rel", 0) > args.check_tol or not v.get("finite", True) or "error" in v
            for c in checks
            for v in c["keys"].values()
        )
        if args.check and not checks:
            print(
                "\nerror: --check compared nothing (no official run for the requested rules succeeded)", file=sys.stderr
            )
            return 1
        return 1 if failed or bad_check else 0
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--official-repo",
        action="append",
        default=[],
        metavar="PATH",
        help="work tree of CUT3R/CUT3R, Inception3D/TTT3R or anonus2357/ttsa3r (repeatable)",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--checkpoint", help="official-layout .pth (e.g. from benchmarks/random_checkpoint.py)")
    src.add_argument("--manifest", help="generate a random checkpoint from this manifest first (into a temp dir)")
    p.add_argument("--sizes", default="512x144", help="comma-separated WxH list (default 512x144)")
    p.add_argument("--rules", default="cut3r,ttt3r,ttsa3r", help="comma-separated update rules")
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--repeats", type=int, default=2, help="timed calls after the first; best one is reported")
    p.add_argument("--seed", type=int, default=0, help="seed of the frames (and of a generated checkpoint)")
    p.add_argument("--threads", type=int, default=2, help="torch threads; both workers pinned to this many cores")
    p.add_argument(
        "--outputs", default=None, help="comma-separated outputs= for our reconstruct (only if it accepts that keyword)"
    )
    p.add_argument(
        "--official-entry",
        choices=sorted(ENTRIES),
        default="stream",
        help="which official call runs (see the table above; default stream)",
    )
    p.add_argument(
        "--isolate-rules",
        action="store_true",
        help="one process per rule (per-rule peak RSS; costs a model load per rule)",
    )
    p.add_argument("--check", action="store_true", help="compare our outputs with the official ones")
    p.add_argument("--check-tol", type=float, default=1e-3, help="max rel above which --check fails (exit 1)")
    p.add_argument("--keep-outputs", metavar="DIR", help="with --check: keep the npz files here")
    p.add_argument("--official-python", default=sys.executable, help="interpreter for the official workers")
    p.add_argument(
        "--official-pythonpath",
        action="append",
        default=[],
        metavar="DIR",
        help="prepended to PYTHONPATH of the official workers (e.g. a --target dir with transformers, "
        "accelerate, einops)",
    )
    p.add_argument("--timeout", type=float, default=None, help="seconds per worker process")
    p.add_argument("--json", help="also write all raw results here")
    # internal: worker mode
    p.add_argument("--worker", choices=["ours", "official"], help=argparse.SUPPRESS)
    p.add_argument("--repo", help=argparse.SUPPRESS)
    p.add_argument("--size", help=argparse.SUPPRESS)
    p.add_argument("--outdir", help=argparse.SUPPRESS)
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    args.rules = [r.strip() for r in args.rules.split(",") if r.strip()]
    bad = [r for r in args.rules if r not in RULES]
    if bad or not args.rules:
        p.error(f"--rules: unknown rule(s) {', '.join(bad)} (choose from {', '.join(RULES)})")
    args.outputs = [o.strip() for o in args.outputs.split(",") if o.strip()] if args.outputs else None
    if args.frames < 1 or args.repeats < 0 or args.threads < 1:
        p.error("--frames and --threads must be >= 1, --repeats >= 0")
    if args.worker:
        args.size = parse_size(args.size)
        try:
            result = official_worker(args) if args.worker == "official" else ours_worker(args)
        except RepoError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        _emit(result)
        return 0
    try:
        args.sizes = [parse_size(s) for s in args.sizes.split(",") if s.strip()]
    except argparse.ArgumentTypeError as err:
        p.error(str(err))
    if not args.checkpoint and not args.manifest:
        p.error("give --checkpoint X.pth or --manifest M.json")
    if not args.official_repo:
        print("# no --official-repo given: only ours is timed", file=sys.stderr)
    return parent(args)


if __name__ == "__main__":
    sys.exit(main())
