"""Pairwise predictions for global alignment: the view sequences, the edges they give and the edges' order.

The official ``demo_ga.py`` runs the network on 2n-1 short sequences (the full sequence, then for every image i a
forward and a backward strided sequence starting at i) and turns each sequence into edges (first frame, k-th frame).
Here all sequences of two frames or more run as one batch through ``ttsa3r_jax.reconstruct`` (one compiled program,
per-sequence lengths); single-frame sequences give no edge and are not run.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .. import api
from ..core.spec import RunSpec
from ..core.stacking import Stacking

# Reading of demo_ga: pairs come from sequences with a stride of 2 (``forward_backward_permutations(n, interval=2)``).
DEFAULT_INTERVAL = 2
# The official demo's model is the TTSA3R network of its repository, i.e. the ttsa3r state update.
PAIR_OUTPUTS = ("pts3d_in_self_view", "conf_self", "pts3d_in_other_view", "conf")


def view_sequences(n: int, interval: int = DEFAULT_INTERVAL) -> list[list[int]]:
    """The official sequence list: [0..n-1], then for i = 1..n-1: i, i+s, ... (< n) and i, i-s, ... (>= 0)."""
    if n < 1 or interval < 1:
        raise ValueError(f"need n >= 1 images and interval >= 1, got n={n}, interval={interval}")
    seqs = [list(range(n))]
    for i in range(1, n):
        seqs.append(list(range(i, n, interval)))
        seqs.append(list(range(i, -1, -interval)))
    return seqs


def edge_sort_key(edge: tuple[int, int]) -> tuple[bool, int, int]:
    """Official ordering: forward edges (i < j) first, lexicographic; then backward edges by (j, i)."""
    i, j = edge
    return (i > j, min(i, j), max(i, j))


def sequence_edges(seqs: Sequence[Sequence[int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edges in creation order ``(E, 2)``, their source ``(E, 2)`` = (sequence number, position k >= 1), and the
    stable sort permutation into the official order (``edges = created[order]``)."""
    created, source = [], []
    for s, seq in enumerate(seqs):
        for k in range(1, len(seq)):
            created.append((seq[0], seq[k]))
            source.append((s, k))
    created_arr = np.asarray(created, np.int32).reshape(-1, 2)
    order = np.asarray(sorted(range(len(created)), key=lambda e: edge_sort_key(created[e])), np.int32)
    return created_arr, np.asarray(source, np.int32).reshape(-1, 2), order


def pair_edges(n: int, interval: int = DEFAULT_INTERVAL) -> np.ndarray:
    """The ``(E, 2)`` edge list (i, j) in the official order for n images."""
    created, _, order = sequence_edges(view_sequences(n, interval))
    return created[order]


def num_pairs(n: int, interval: int = DEFAULT_INTERVAL) -> int:
    """Number of edges for n images (grows as n^2: about n^2 / (2 * interval) + n)."""
    return sum(len(s) - 1 for s in view_sequences(n, interval))


def pair_predictions(
    model, images, spec: RunSpec | None = None, *, interval: int = DEFAULT_INTERVAL, mesh=None
) -> dict:
    """Run the official pair sequences through the network and collect the per-edge arrays.

    ``images (n, H, W, 3)`` in [-1, 1] (as ``load_images`` returns); ``spec``: how each sequence is
    reconstructed (default ``RunSpec()``; its outputs are the pairs' own). Every sequence starts from a fresh state (a
    batch of videos, one per sequence, each with its own length). Returns a dict with ``edges (E, 2)`` in the
    official order and the four aligner inputs: ``pred1_pts3d_in_self_view (E, H, W, 3)`` and ``pred1_conf_self
    (E, H, W)`` (output of the sequence's first view), ``pred2_pts3d_in_other_view (E, H, W, 3)`` and ``pred2_conf
    (E, H, W)`` (output of the edge's second view, in the first view's camera frame); plus ``sequences`` (list of
    lists) and ``edge_source (E, 2)`` (sequence number, position) for bookkeeping.
    """

    imgs = np.asarray(images)
    if imgs.ndim != 4:
        raise ValueError(f"images must have shape (n, H, W, 3), got {imgs.shape}")
    n = imgs.shape[0]
    if n < 2:
        raise ValueError(f"global alignment needs at least 2 images, got {n}")
    seqs = view_sequences(n, interval)
    created, source, order = sequence_edges(seqs)
    run = [s for s, seq in enumerate(seqs) if len(seq) >= 2]  # single-frame sequences make no edge
    slot = {s: b for b, s in enumerate(run)}
    batch = np.zeros((len(run), n) + imgs.shape[1:], np.float32)
    lengths = np.zeros(len(run), np.int64)
    for b, s in enumerate(run):
        batch[b, : len(seqs[s])] = imgs[seqs[s]]
        batch[b, len(seqs[s]) :] = imgs[seqs[s][0]]  # padding frames (masked out; any valid image)
        lengths[b] = len(seqs[s])
    # The batch stays vmapped unless asked otherwise (the path the aligner's tests were validated on): the
    # pair predictions of stacking="map" differ from it by ~2e-5 (both within the model parity bar of the
    # official outputs), and on the tiny random-weight test model the aligner amplifies that into a 0.44 change of
    # its loss, as the official aligner does under changes of this size (README "Sensitivity").
    spec = RunSpec() if spec is None else spec
    if spec.stacking is Stacking.AUTO:
        spec = spec.replace(stacking=Stacking.VMAP)
    pred = api.reconstruct(model, batch, spec.replace(outputs=PAIR_OUTPUTS), lengths=lengths, mesh=mesh)
    src = source[order]
    b_idx = np.asarray([slot[s] for s in src[:, 0]], np.int64)
    k_idx = src[:, 1].astype(np.int64)
    return {
        "edges": created[order],
        "pred1_pts3d_in_self_view": pred["pts3d_in_self_view"][b_idx, 0],
        "pred1_conf_self": pred["conf_self"][b_idx, 0],
        "pred2_pts3d_in_other_view": pred["pts3d_in_other_view"][b_idx, k_idx],
        "pred2_conf": pred["conf"][b_idx, k_idx],
        "sequences": seqs,
        "edge_source": src,
    }


def image_colors(images) -> np.ndarray:
    """Per-image colours as the aligner keeps them: (img * 0.5 + 0.5) clipped to [0, 1], ``(n, H, W, 3)``."""
    return np.clip(np.asarray(images, np.float32) * 0.5 + 0.5, 0.0, 1.0)


def check_inputs(edges, pts_i, conf_i, pts_j, conf_j) -> tuple[np.ndarray, ...]:
    """Validated numpy copies; the images must be numbered exactly 0..n-1."""
    edges = np.asarray(edges)
    if edges.ndim != 2 or edges.shape[1] != 2 or edges.shape[0] == 0 or not np.issubdtype(edges.dtype, np.integer):
        raise ValueError(f"edges must be an integer array (E, 2) with E >= 1, got shape {edges.shape}")
    e = edges.shape[0]
    pts_i, pts_j = (np.asarray(a, np.float32) for a in (pts_i, pts_j))
    conf_i, conf_j = (np.asarray(a, np.float32) for a in (conf_i, conf_j))
    if pts_i.ndim != 4 or pts_i.shape[0] != e or pts_i.shape[-1] != 3:
        raise ValueError(f"pts_i must be (E={e}, H, W, 3), got {pts_i.shape}")
    hw = pts_i.shape[1:3]
    for name, a, want in (
        ("pts_j", pts_j, (e,) + hw + (3,)),
        ("conf_i", conf_i, (e,) + hw),
        ("conf_j", conf_j, (e,) + hw),
    ):
        if a.shape != want:
            raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    ids = np.unique(edges)
    if ids[0] != 0 or not np.array_equal(ids, np.arange(ids.size)):
        raise ValueError(f"image indices in edges must be exactly 0..n-1, got {ids.tolist()}")
    if (edges[:, 0] == edges[:, 1]).any():
        raise ValueError("edges must join two different images")
    for name, a in (("pts_i", pts_i), ("pts_j", pts_j), ("conf_i", conf_i), ("conf_j", conf_j)):
        if not np.isfinite(a).all():
            raise ValueError(f"{name} holds non-finite values")
    if (conf_i <= 0).any() or (conf_j <= 0).any():
        raise ValueError("confidences must be > 0 (the loss weights are their logarithms)")
    return edges.astype(np.int64), pts_i, conf_i, pts_j, conf_j
