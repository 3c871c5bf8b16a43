"""The evaluation tasks, one module each: ``video_depth``, ``monodepth``, ``pose``, ``recon``, ``long``.

Each module has its ``DATASETS``, a frozen ``Config`` (a :class:`~ttsa3r_jax.eval.common.Setup`, a
:class:`~ttsa3r_jax.core.spec.RunSpec` for how each sequence is reconstructed, and the task's own fields, checked
on construction), ``load(cfg)`` (the sequence lists, read before any model work) and ``run(cfg, model=None)``
returning an :class:`~ttsa3r_jax.eval.common.EvalResult`.
"""

from __future__ import annotations

from ..common import EvalResult
from . import long, monodepth, pose, recon, video_depth

MODULES = {m.Config.task: m for m in (video_depth, monodepth, pose, recon, long)}
TASKS = tuple(MODULES)
TASK_DATASETS = {name: m.DATASETS for name, m in MODULES.items()}


def run(cfg, model=None) -> EvalResult:
    """Run the task of ``cfg`` (a task module's ``Config``): its sequence lists load before the model."""
    return MODULES[cfg.task].run(cfg, model)
