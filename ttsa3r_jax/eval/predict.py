"""Running the model on the evaluated clips: the one place of the evaluation that calls ``ttsa3r_jax.reconstruct``.

Each task hands over its :class:`~ttsa3r_jax.core.spec.RunSpec` (how every sequence is reconstructed: revisit
passes, freeze, ...) and its settings; the settings that share a reset interval become one spec whose gate
fields list them all (a sweep: the encoder runs once for the K settings), or, with ``sweep=False`` and for a
group of one, one spec per setting. Only the outputs a task scores are computed.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from .. import sharding
from ..api import reconstruct
from ..core.gates import DEFAULT_TAU
from ..core.spec import RunSpec
from .common import Setting, Setup, Timer


def setting_groups(spec: RunSpec, settings: Sequence[Setting], keys: Sequence[str], sweep: bool = True):
    """``(indices, spec)`` pairs covering ``settings``: one spec per reset interval listing its settings (one per
    setting where ``sweep`` is False), each asking for the outputs ``keys``."""
    groups: dict = {}
    for i, s in enumerate(settings):
        groups.setdefault(s.reset_every, []).append(i)
    out = []
    for reset_every, idx in groups.items():
        for chunk in [idx] if sweep else [[i] for i in idx]:
            rules = tuple(settings[i].update for i in chunk)
            taus = tuple(DEFAULT_TAU if settings[i].tau is None else settings[i].tau for i in chunk)
            gate = {"update": rules, "tau": taus} if len(chunk) > 1 else {"update": rules[0], "tau": taus[0]}
            out.append((chunk, spec.replace(**gate, reset_every=reset_every, outputs=tuple(keys))))
    return out


def predict(
    model,
    images: np.ndarray,
    spec: RunSpec,
    settings: Sequence[Setting],
    keys: Sequence[str],
    timer: Timer,
    sweep: bool = True,
) -> list[dict]:
    """Run every setting on one clip; returns one {key: numpy array} per setting, in ``settings`` order."""
    out: list[dict | None] = [None] * len(settings)
    t = int(images.shape[0])
    for chunk, group in setting_groups(spec, settings, keys, sweep):
        start = time.perf_counter()
        pred = reconstruct(model, images, group)
        if group.sweep:
            arrays = {k: np.asarray(pred[k]) for k in keys}
            per = [{k: v[j] for k, v in arrays.items()} for j in range(len(chunk))]
        else:
            per = [{k: np.asarray(pred[k]) for k in keys}]
        timer.add(time.perf_counter() - start, t, len(chunk))
        del pred
        for i, p in zip(chunk, per):
            out[i] = p
    return out  # type: ignore[return-value]


def predict_many(
    model,
    clips: Sequence[np.ndarray],
    spec: RunSpec,
    settings: Sequence[Setting],
    keys: Sequence[str],
    timer: Timer,
    sweep: bool = True,
    mesh=None,
) -> list[list[dict]]:
    """`predict` for several clips at once: clips of one frame size go through one batched call per setting
    group (padded to the longest, ``lengths`` per clip), the batch split over ``mesh`` (default: every device of
    this process). Returns, per clip, one {key: array} per setting."""
    mesh = sharding.make_mesh() if mesh is None else mesh
    out: list = [None] * len(clips)
    by_shape: dict = {}
    for c, images in enumerate(clips):
        by_shape.setdefault(tuple(images.shape[1:]), []).append(c)
    groups = setting_groups(spec, settings, keys, sweep)
    for members in by_shape.values():
        lengths = [int(clips[c].shape[0]) for c in members]
        batch = np.zeros((len(members), max(lengths)) + clips[members[0]].shape[1:], np.float32)
        for b, c in enumerate(members):
            batch[b, : lengths[b]] = clips[c]
        per_clip: list[list] = [[None] * len(settings) for _ in members]
        for chunk, group in groups:
            start = time.perf_counter()
            pred = reconstruct(model, batch, group, lengths=lengths, mesh=mesh)
            if group.sweep:
                arrays = {k: np.asarray(pred[k]) for k in keys}  # (K, B, T, ...)
            else:
                arrays = {k: np.asarray(pred[k])[None] for k in keys}
            timer.add(time.perf_counter() - start, sum(lengths), len(chunk))
            del pred
            for j, i in enumerate(chunk):
                for b in range(len(members)):
                    per_clip[b][i] = {k: v[j, b, : lengths[b]] for k, v in arrays.items()}
        for b, c in enumerate(members):
            out[c] = per_clip[b]
    return out


def predict_group(model, clips: list, setup: Setup, spec: RunSpec, keys: Sequence[str], timer: Timer) -> list:
    """Every setting of ``setup`` on each clip: one call per clip, or batched calls with ``batch_sequences > 1``."""
    if setup.batch_sequences == 1:
        return [predict(model, im, spec, setup.settings, keys, timer, setup.sweep) for im in clips]
    return predict_many(model, clips, spec, setup.settings, keys, timer, setup.sweep)
