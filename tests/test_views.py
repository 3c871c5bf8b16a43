"""CUT3R's view model against the official code on ``tiny_dpt`` (``tests/fixtures/views/``, README inside):
images, ray maps, both, views that do not write, revisit passes, and virtual-camera queries, for the three rules'
official paths. Every per-view head output, the state and the memory after every view, and every query, at the
parity bars (max abs error / max |golden|).

Also the semantics that have no golden: ``read_only="freeze"`` (a non-writing view leaves the whole carry as it
was), ``revisit`` equals the explicit tiling, resets at listed frames, ray maps from ``ray_map``, and the checks.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import FREE_STATE_BAR, HEAD_BAR, HEAD_KEYS, assert_rel, golden

import ttsa3r_jax
from ttsa3r_jax.errors import UserError

RULES = ("cut3r", "ttt3r", "ttsa3r")


def _case(name: str, rule: str) -> dict:
    return golden(f"views/tiny_dpt_views_{name}_{rule}.npz")


def _inputs(g: dict):
    """Per-view arrays of a golden case: images (NaN where the view has none), ray maps, masks."""
    imgs = g["img"].transpose(0, 2, 3, 1)
    kind, frame = g["view_kind"], g["view_frame"]
    images = np.stack([imgs[f] if f >= 0 else np.full(imgs.shape[1:], np.nan, np.float32) for f in frame])
    image_mask = frame >= 0
    ray_mask = np.array([k in ("both", "ray") for k in kind])
    rays = np.where(ray_mask[:, None, None, None], np.nan_to_num(g["view_ray_map"]), 0).astype(np.float32)
    write = np.asarray(g["view_update"]) | ~image_mask  # the official flag, which a view without an image ignores
    return images, rays, image_mask, ray_mask, write


def _run(model, g, rule, read_only="official", **kw):
    images, rays, image_mask, ray_mask, write = _inputs(g)
    return ttsa3r_jax.reconstruct(
        model,
        images,
        rule,
        ray_maps=rays,
        image_mask=image_mask,
        ray_mask=ray_mask,
        write_mask=write,
        read_only=read_only,
        return_states=True,
        return_final_state=True,
        **kw,
    )


@pytest.fixture(scope="module")
def runs(tiny_dpt):
    out = {}
    for name in ("mixed", "revisit"):
        for rule in RULES:
            g = _case(name, rule)
            out[name, rule] = (g, _run(tiny_dpt, g, rule))
    return out


@pytest.mark.slow  # tiny_dpt runs of every rule (~25 s each on 2 cores)
@pytest.mark.parametrize("name", ["mixed", "revisit"])
@pytest.mark.parametrize("rule", RULES)
def test_views_match_official(runs, name, rule):
    g, pred = runs[name, rule]
    for v in range(g["view_kind"].shape[0]):
        what = f"{name}/{rule} view {v} ({g['view_kind'][v]})"
        for key in HEAD_KEYS:
            assert_rel(pred[key][v], g[key][v], HEAD_BAR, f"{key} {what}")
        assert_rel(pred["state_out"][v], g["state_out"][v], FREE_STATE_BAR, f"state {what}")
        assert_rel(pred["mem_out"][v], g["mem_out"][v], FREE_STATE_BAR, f"memory {what}")


@pytest.mark.slow  # tiny_dpt runs of every rule (~25 s each on 2 cores)
@pytest.mark.parametrize("name", ["mixed", "revisit"])
@pytest.mark.parametrize("rule", RULES)
def test_queries_match_official(tiny_dpt, runs, name, rule):
    g, pred = runs[name, rule]
    q = ttsa3r_jax.query(tiny_dpt, pred.final_state, g["query_ray_map"])
    assert q["pts3d_in_self_view"].shape[0] == g["query_ray_map"].shape[0]
    for key in HEAD_KEYS:
        assert_rel(q[key], g[f"query_{key}"], HEAD_BAR, f"query {key} {name}/{rule}")
    # the state is not changed by a query: asking again gives the same, and each camera is decoded on its own
    again = ttsa3r_jax.query(tiny_dpt, pred.final_state, g["query_ray_map"])
    np.testing.assert_array_equal(again["pts3d_in_self_view"], q["pts3d_in_self_view"])
    alone = ttsa3r_jax.query(tiny_dpt, pred.final_state, g["query_ray_map"][-1:])
    assert_rel(alone["pts3d_in_self_view"][0], g["query_pts3d_in_self_view"][-1], HEAD_BAR, "one camera alone")


@pytest.mark.slow  # tiny_dpt runs of every rule (~25 s each on 2 cores)
def test_official_ttsa3r_writes_the_state_on_read_only_views(runs):
    """The golden's sanity facts: cut3r/ttt3r leave state and memory alone on non-writing views; the official
    TTSA3R path freezes only the memory."""
    for rule in RULES:
        g, pred = runs["mixed", rule]
        frozen = np.flatnonzero(~g["view_update"])
        for v in frozen:
            np.testing.assert_array_equal(pred["mem_out"][v], pred["mem_out"][v - 1])
            same = np.array_equal(pred["state_out"][v], pred["state_out"][v - 1])
            assert same == (rule != "ttsa3r"), (rule, v)


def test_ray_map_is_cuts_construction():
    g = _case("mixed", "cut3r")
    k = g["K"]
    h, w = g["view_ray_map"].shape[1:3]
    c2w = g["query_c2w"]
    ours = np.asarray(ttsa3r_jax.ray_map(c2w, k, h, w))
    assert ours.shape == (2, h, w, 6)
    assert_rel(ours, g["query_ray_map"], 1e-6, "ray_map vs the official get_ray_map")
    # the direction includes the translation: not a pure rotation of K^-1 [u, v, 1] (for a camera that moved)
    i = int(np.argmax(np.linalg.norm(c2w[:, :3, 3], axis=-1)))
    assert np.linalg.norm(c2w[i, :3, 3]) > 0.05
    d = np.linalg.inv(k) @ np.array([0.0, 0.0, 1.0])
    rot = c2w[i, :3, :3] @ d
    assert not np.allclose(ours[i, 0, 0, 3:], rot / np.linalg.norm(rot), atol=1e-3)
    np.testing.assert_allclose(ours[i, ..., :3], np.broadcast_to(c2w[i, :3, 3], (h, w, 3)), atol=1e-7)


@pytest.mark.slow  # tiny_dpt runs of every rule (~25 s each on 2 cores)
@pytest.mark.parametrize("rule", RULES)
def test_freeze_mode_acts_as_if_the_view_was_not_there(tiny_dpt, rule):
    """Views 4 and 5 of a 6-view sequence whose views 2 and 3 do not write equal views 2 and 3 of the 4-view
    sequence without them."""
    imgs = golden("tiny_dpt_inputs.npz")["img"].transpose(0, 2, 3, 1)
    write = np.array([True, True, False, False, True, True])
    full = ttsa3r_jax.reconstruct(tiny_dpt, imgs, rule, write_mask=write, return_states=True)
    short = ttsa3r_jax.reconstruct(tiny_dpt, imgs[[0, 1, 4, 5]], rule, return_states=True)
    for a, b in ((4, 2), (5, 3)):
        for key in HEAD_KEYS + ("state_out", "mem_out", "update_rate"):
            err = np.max(np.abs(full[key][a] - short[key][b]))
            assert err <= 1e-6, (rule, key, a, err)
    # the non-writing views were decoded from the state
    assert np.isfinite(full["pts3d_in_self_view"][2:4]).all()
    np.testing.assert_array_equal(full["state_out"][3], full["state_out"][1])


@pytest.mark.slow  # tiny_dpt runs of every rule (~25 s each on 2 cores)
def test_revisit_equals_explicit_tiling(tiny_dpt):
    imgs = golden("tiny_dpt_inputs.npz")["img"].transpose(0, 2, 3, 1)[:4]
    for freeze in (False, True):
        got = ttsa3r_jax.reconstruct(tiny_dpt, imgs, "ttsa3r", revisit=2, freeze=freeze)
        tiled = ttsa3r_jax.reconstruct(
            tiny_dpt, np.concatenate([imgs, imgs]), "ttsa3r", write_mask=np.array([True] * 4 + [not freeze] * 4)
        )
        assert got["depth"].shape[0] == 4
        for key in HEAD_KEYS:
            assert np.max(np.abs(got[key] - tiled[key][4:])) <= 1e-6, (freeze, key)


def test_resets_at_frames_match_reset_every(tiny_dpt):
    imgs = golden("tiny_dpt_inputs.npz")["img"].transpose(0, 2, 3, 1)
    a = ttsa3r_jax.reconstruct(tiny_dpt, imgs, "ttt3r", reset_every=3)
    b = ttsa3r_jax.reconstruct(tiny_dpt, imgs, "ttt3r", resets=[2, 5])
    for key in HEAD_KEYS + ("cam_to_world",):
        np.testing.assert_array_equal(a[key], b[key])
    c = ttsa3r_jax.reconstruct(tiny_dpt, imgs, "ttt3r", resets=[1])
    plain = ttsa3r_jax.reconstruct(tiny_dpt, imgs, "ttt3r")
    np.testing.assert_array_equal(c["depth"][:2], plain["depth"][:2])
    assert np.max(np.abs(c["depth"][2:] - plain["depth"][2:])) > 1e-4


def test_view_argument_errors(tiny_dpt):
    imgs = golden("tiny_dpt_inputs.npz")["img"].transpose(0, 2, 3, 1)[:3]
    nan = imgs.copy()
    nan[1] = np.nan
    with pytest.raises(UserError, match="non-finite"):
        ttsa3r_jax.reconstruct(tiny_dpt, nan)
    with pytest.raises(UserError, match="neither an image"):
        ttsa3r_jax.reconstruct(tiny_dpt, nan, image_mask=np.array([True, False, True]))
    with pytest.raises(UserError, match="ray_maps must have shape"):
        ttsa3r_jax.reconstruct(tiny_dpt, imgs, ray_maps=np.zeros((3, 48, 96, 3), np.float32))
    with pytest.raises(UserError, match="write_mask"):
        ttsa3r_jax.reconstruct(tiny_dpt, imgs, write_mask=np.ones(2, bool))
    with pytest.raises(UserError, match="read_only"):
        ttsa3r_jax.reconstruct(tiny_dpt, imgs, read_only="never")
    with pytest.raises(UserError, match="revisit"):
        ttsa3r_jax.reconstruct(tiny_dpt, imgs, revisit=0)
    with pytest.raises(UserError, match="reset frame"):
        ttsa3r_jax.reconstruct(tiny_dpt, imgs, resets=[7])


@pytest.mark.slow  # streams the mixed case, saves, restores and queries (~40 s)
def test_streaming_views_save_restore_and_query(tiny_dpt, tmp_path):
    """The Reconstructor pushes the mixed case's views (in chunks of other sizes) through the same program as
    reconstruct; its saved state, restored into a new Reconstructor, answers the same queries as
    reconstruct(..., return_final_state=True).final_state."""
    from ttsa3r_jax.streaming import Reconstructor

    g = _case("mixed", "ttt3r")
    images, rays, image_mask, ray_mask, write = _inputs(g)
    ref = ttsa3r_jax.reconstruct(
        tiny_dpt,
        images,
        "ttt3r",
        ray_maps=rays,
        image_mask=image_mask,
        ray_mask=ray_mask,
        write_mask=write,
        return_final_state=True,
    )
    rec = Reconstructor(tiny_dpt, "ttt3r")
    parts = []
    for lo, hi in ((0, 3), (3, 4), (4, 7)):
        parts.append(
            rec.push_chunk(
                images[lo:hi],
                rays[lo:hi],
                image_mask=image_mask[lo:hi],
                ray_mask=ray_mask[lo:hi],
                write_mask=write[lo:hi],
            )
        )
    for key in HEAD_KEYS:
        np.testing.assert_array_equal(np.concatenate([p[key] for p in parts]), ref[key])
    # poses chained across pushes: the chain's matrix products round differently (1 ulp)
    np.testing.assert_allclose(np.concatenate([p["cam_to_world"] for p in parts]), ref["cam_to_world"], atol=1e-6)
    rec.save(tmp_path / "stream")
    back = Reconstructor(tiny_dpt, "ttt3r").restore(tmp_path / "stream")
    got = back.query(g["query_ray_map"])
    want = ttsa3r_jax.query(tiny_dpt, ref.final_state, g["query_ray_map"])
    for key in HEAD_KEYS:
        np.testing.assert_array_equal(got[key], want[key])
    np.testing.assert_allclose(got["cam_to_world"], want["cam_to_world"], atol=1e-6)  # through the chain's anchor
    with pytest.raises(UserError, match="nothing to query"):
        Reconstructor(tiny_dpt, "ttt3r").query(g["query_ray_map"])
