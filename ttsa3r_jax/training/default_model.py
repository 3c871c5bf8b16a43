"""The bundled default model: a small CUT3R trained here on synthetic scenes (see ``training/README.md``).

``ttsa3r_jax/examples/default_model/`` holds it once, as ``cut3r_small_synthetic.pth`` in the official CUT3R
checkpoint layout (``{"model": state_dict, "args": Namespace(model=<constructor string>)}``), written through the
round-trip converter (``ttsa3r_convert.converter.params_to_state_dict``) and the torch-free
``ttsa3r_convert.pth_writer``: the official PyTorch code loads it, :func:`ttsa3r_jax.load_model` reads it directly,
and ``ttsa3r convert`` writes our converted directory (``config.json`` + orbax ``params/``) from it on demand.
``model_card.json`` beside it records how it was trained (recipe, steps, stages).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..assets import DEFAULT_MODEL, DEFAULT_MODEL_CARD, DEFAULT_MODEL_DIR
from ..loading import load_model


def load_default_model(dtype: str = "float32"):
    """The bundled synthetic-trained model (128x128 inputs, linear head) as a :class:`ttsa3r_jax.Model`."""
    if not DEFAULT_MODEL.is_file():
        raise FileNotFoundError(f"the default model is missing from this installation ({DEFAULT_MODEL})")
    # trained without the official float16 rounding of q/k around RoPE (model_card.json), which a .pth does not
    # record (read_official assumes the official encoder)
    return load_model(DEFAULT_MODEL, encoder_fp16_rope=False, dtype=dtype)


def official_key_order(params, manifest: Path) -> list[str]:
    """Official state-dict keys of ``params`` in the order of ``manifest``, a released checkpoint's key list (e.g.
    ``tests/fixtures/full_224_linear_manifest.json``); every parameter must have a key. (The export needs no
    manifest: :func:`ttsa3r_convert.converter.params_to_state_dict` names each leaf in the params tree's order.)"""
    from flax.traverse_util import flatten_dict

    from ttsa3r_convert.key_table import alias_target, classify

    flat = flatten_dict(params)
    keys = []
    for key in json.loads(Path(manifest).read_text())["keys"]:
        if alias_target(key) is not None:
            continue
        path, _ = classify(key)
        if path in flat:
            keys.append(key)
    covered = {classify(k)[0] for k in keys}
    missing = ["/".join(p) for p in flat if p not in covered]
    if missing:
        raise ValueError(f"parameters with no official key: {', '.join(missing[:5])}")
    return keys


def export(params, cfg, dst: Path = DEFAULT_MODEL_DIR, meta: dict | None = None, overwrite: bool = True) -> dict:
    """Write ``dst/cut3r_small_synthetic.pth`` (official layout, written without torch by
    :mod:`ttsa3r_convert.pth_writer`) and ``dst/model_card.json`` (``meta`` and the config string), then read the
    .pth back through the converter and check that it gives the same parameters bit for bit."""
    import jax
    from flax.traverse_util import flatten_dict

    from ttsa3r_convert.converter import params_to_state_dict, read_official, state_dict_to_params
    from ttsa3r_convert.pth_writer import write_checkpoint

    from ..model.config import config_to_string

    dst = Path(dst)
    pth, card = dst / DEFAULT_MODEL.name, dst / DEFAULT_MODEL_CARD.name
    if not overwrite and (pth.exists() or card.exists()):
        raise FileExistsError(f"{dst} already holds a bundled model (pass overwrite=True)")
    dst.mkdir(parents=True, exist_ok=True)
    sd = params_to_state_dict(jax.tree_util.tree_map(np.asarray, params))
    write_checkpoint(
        pth, sd, config_to_string(cfg), exp_name="ttsa3r_jax synthetic default", epoch=int((meta or {}).get("steps", 0))
    )
    card.write_text(
        json.dumps(
            dict(
                checkpoint=pth.name,
                model_config=config_to_string(cfg),
                encoder_fp16_rope=cfg.encoder_fp16_rope,
                **(meta or {}),
            ),
            indent=2,
        )
        + "\n"
    )
    cfg2, sd2, _ = read_official(pth)
    back, unused = state_dict_to_params(sd2, cfg2)
    a, b = flatten_dict(jax.tree_util.tree_map(np.asarray, params)), flatten_dict(back)
    if a.keys() != b.keys() or not all(np.array_equal(a[k], b[k]) for k in a):
        raise AssertionError("the .pth does not round-trip to the same parameters")
    return dict(n_keys=len(sd), n_parameters=int(sum(v.size for v in a.values())), unused=unused)


def run_lineage(run_dir, recipe, step: int) -> list:
    """A run and, for a warm start (``init_from``), the runs it started from: ``[(run_dir, recipe, step)]``, the
    given run first (its ``recipe`` and checkpoint ``step``, already loaded), then each source at the step taken."""
    from ..errors import UserError
    from .trainer import is_model_dir, load_run, parse_init_from

    lineage, seen = [(Path(run_dir), recipe, step)], {Path(run_dir).resolve()}
    while recipe.init_from:
        src, at = parse_init_from(recipe.init_from)
        if is_model_dir(src):
            raise UserError(
                f"{lineage[-1][0]} was warm-started from the model directory {src}, not from a run: "
                "the recipes and curves of the stages before it are not runs here, so it cannot be "
                "bundled with its lineage (bundle a run whose stages are all runs)"
            )
        if Path(src).resolve() in seen:
            raise ValueError(f"warm starts loop through {src}")
        seen.add(Path(src).resolve())
        recipe, _, _, step = load_run(src, at)
        lineage.append((Path(src), recipe, step))
    return lineage


def main(argv=None) -> int:
    """``python -m ttsa3r_jax.training.default_model RUN_DIR``: bundle a run's latest checkpoint as the default.

    A warm-started run brings its sources along: ``config.json`` records each stage's recipe and step
    (``stages``, the first stage first), and each earlier stage's ``metrics.csv`` / ``loss.png`` is copied beside
    the run's own as ``metrics_stage1.csv`` / ``loss_stage1.png``, ...
    """
    import argparse
    import shutil

    from .trainer import load_run

    ap = argparse.ArgumentParser(description=main.__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--step", type=int, default=None)
    args = ap.parse_args(argv)
    tc, cfg, params, step = load_run(args.run_dir, args.step)
    stages = run_lineage(args.run_dir, tc, step)[::-1]
    meta = {"source": "ttsa3r_jax synthetic training", "recipe": json.loads(tc.to_json()), "steps": step}
    if len(stages) > 1:
        meta["stages"] = [{"recipe": json.loads(t.to_json()), "steps": k} for _, t, k in stages]
    info = export(params, cfg, DEFAULT_MODEL_DIR, meta=meta)
    here = Path(__file__).resolve().parent
    copies = [(Path(args.run_dir) / name, here / name) for name in ("metrics.csv", "loss.png")]
    for i, (src_dir, _, _) in enumerate(stages[:-1], start=1):
        copies += [
            (src_dir / "metrics.csv", here / f"metrics_stage{i}.csv"),
            (src_dir / "loss.png", here / f"loss_stage{i}.png"),
        ]
    for src, dst in copies:
        if src.is_file():
            shutil.copyfile(src, dst)
    print(
        f"step {step}: {info['n_parameters']} parameters, {info['n_keys']} official keys -> {DEFAULT_MODEL}"
        + (f" ({len(stages)} stages)" if len(stages) > 1 else "")
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
