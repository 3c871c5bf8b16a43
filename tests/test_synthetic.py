"""Synthetic scenes: determinism, exact depth, consistent poses and intrinsics, and the rendering speed."""

from __future__ import annotations

import time

import numpy as np
import pytest

from ttsa3r_jax.synthetic import (
    TRAJECTORY_KINDS,
    cast_rays,
    empty_room,
    intrinsics_for,
    make_sequence,
    pixel_rays,
    render_sequence,
    render_views,
)
from ttsa3r_jax.synthetic.scenes import with_objects
from ttsa3r_jax.synthetic.trajectories import look_at


def _unproject(depth, K, c2w):
    H, W = depth.shape
    o, d = pixel_rays(c2w, K, H, W)
    return o + depth.reshape(-1, 1).astype(np.float64) * d


def test_shapes_ranges_and_determinism():
    a = render_sequence(11, 3, size=(24, 40))
    b = render_sequence(11, 3, size=(24, 40))
    assert a["images"].shape == (3, 24, 40, 3) and a["images"].dtype == np.float32
    assert a["depth"].shape == (3, 24, 40) and a["cam_to_world"].shape == (3, 4, 4)
    assert a["intrinsics"].shape == (3, 3, 3)
    assert a["images"].min() >= -1.0 and a["images"].max() <= 1.0
    assert np.all(a["depth"] > 0) and np.all(np.isfinite(a["depth"]))
    for key in ("images", "depth", "cam_to_world", "intrinsics"):
        np.testing.assert_array_equal(a[key], b[key])
    c = render_sequence(12, 3, size=(24, 40))
    assert not np.array_equal(a["images"], c["images"])
    # a longer sequence of the same seed starts with the same frames (same scene and path)
    longer = render_sequence(11, 5, size=(24, 40))
    for key in ("images", "depth", "cam_to_world"):
        np.testing.assert_array_equal(longer[key][:3], a[key])
    # the intrinsics put the principal point where the model assumes it
    np.testing.assert_array_equal(a["intrinsics"][:, :2, 2], np.broadcast_to([20, 12], (3, 2)))


@pytest.mark.parametrize("kind", TRAJECTORY_KINDS)
def test_trajectories_are_rigid_and_clear_of_objects(kind):
    for seed in range(3):
        scene, c2w, _, got = make_sequence(seed, 64, kind)
        assert got == kind
        rot = c2w[:, :3, :3]
        np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
        pos = c2w[:, :3, 3]
        assert np.all(pos > scene.room_lo + 0.3) and np.all(pos < scene.room_hi - 0.3)
        # nothing within 0.2 m of any camera: rays in 26 directions from every camera travel at least that far
        dirs = np.array([[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1) if x or y or z], float)
        dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
        for p in pos[::4]:
            t, _, _ = cast_rays(scene, p, dirs)
            assert t.min() > 0.2


def test_depth_exact_on_known_planes_and_sphere():
    room = empty_room(lo=(-2.0, 0.0, -3.0), hi=(2.5, 3.0, 4.0))
    H, W = 33, 41
    K = intrinsics_for(60.0, H, W)
    eye = np.array([0.3, 1.2, -0.5])
    c2w = look_at(eye[None], (eye + [0.0, 0.0, 1.0])[None])  # looking along +z, camera y = world -y
    _, depth = render_views(room, c2w, K[None], (H, W))
    # the principal-point pixel looks straight at the wall z = 4: depth 4.5 exactly
    assert depth[0, H // 2, W // 2] == pytest.approx(4.5, abs=1e-12)
    # every unprojected pixel lies on one of the six planes of the room
    pts = _unproject(depth[0], K, c2w[0])
    plane_dist = np.min(np.abs(np.concatenate([pts - room.room_lo, pts - room.room_hi], axis=-1)), axis=-1)
    assert plane_dist.max() < 1e-9
    # the floor pixel of row v at the central column: depth = camera height * f / (v - cy) for a level camera
    v = H - 1
    expect = 1.2 * K[1, 1] / (v - K[1, 2])
    if expect < 4.5:  # hits the floor before the far wall
        assert depth[0, v, W // 2] == pytest.approx(expect, rel=1e-12)
    # a sphere of radius 0.5 centred 2 m in front: the central ray meets it at 1.5 m
    ball = with_objects(room, sphere_center=[[0.3, 1.2, 1.5]], sphere_radius=[0.5])
    _, depth_ball = render_views(ball, c2w, K[None], (H, W))
    assert depth_ball[0, H // 2, W // 2] == pytest.approx(1.5, abs=1e-12)
    pts = _unproject(depth_ball[0], K, c2w[0])
    on_ball = np.abs(np.linalg.norm(pts - [0.3, 1.2, 1.5], axis=-1) - 0.5) < 1e-9
    assert 0.05 < on_ball.mean() < 0.9  # the sphere covers part of the view, exactly on its surface


def test_depth_exact_on_rotated_box_and_cylinder():
    room = empty_room()
    scene = with_objects(
        room,
        box_center=[[0.0, 0.5, 1.0]],
        box_half=[[0.5, 0.5, 0.25]],
        box_yaw=[np.pi / 2],
        cyl_center=[[-1.0, -1.0]],
        cyl_y=[[0.0, 1.5]],
        cyl_radius=[0.3],
    )
    o = np.array([0.0, 0.5, -1.0])
    # box rotated by 90 deg: its x half-extent 0.5 now lies along z, face at z = 0.5
    t, sid, normal = cast_rays(scene, o, np.array([[0.0, 0.0, 1.0]]))
    assert t[0] == pytest.approx(1.5, abs=1e-12) and sid[0] == 6
    np.testing.assert_allclose(normal[0], [0.0, 0.0, -1.0], atol=1e-12)
    # cylinder at (x, z) = (-1, -1) seen from (0, 0.5, -1) along -x: side at x = -0.7
    t, sid, normal = cast_rays(scene, o, np.array([[-1.0, 0.0, 0.0]]))
    assert t[0] == pytest.approx(0.7, abs=1e-12) and sid[0] == 7
    np.testing.assert_allclose(normal[0], [1.0, 0.0, 0.0], atol=1e-12)
    # straight down onto the cylinder's top cap from above it
    t, _, normal = cast_rays(scene, np.array([-1.0, 2.5, -1.0]), np.array([[0.0, -1.0, 0.0]]))
    assert t[0] == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(normal[0], [0.0, 1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("kind", TRAJECTORY_KINDS)
def test_poses_and_intrinsics_agree_across_frames(kind):
    """Points unprojected from frame 0 (depth, K, pose) are where frame 3's camera sees the scene: a ray from
    camera 3 towards each point is never stopped AFTER it (the point is on a surface) and, where the point is
    not hidden from camera 3, stops exactly at it."""
    seq = render_sequence(5, 4, size=(32, 32), trajectory=kind)
    scene, c2w, _, _ = make_sequence(5, 4, kind)
    np.testing.assert_allclose(seq["cam_to_world"], c2w, atol=1e-6)
    K, depth = seq["intrinsics"][0].astype(np.float64), render_views(scene, c2w, make_K(seq), (32, 32))[1]
    np.testing.assert_allclose(seq["depth"], depth, rtol=1e-6)  # float32 output of the float64 render
    pts = _unproject(depth[0], K, c2w[0])
    c3 = c2w[3, :3, 3]
    dist = np.linalg.norm(pts - c3, axis=-1)
    t, _, _ = cast_rays(scene, c3, (pts - c3) / dist[:, None])
    assert np.all(t <= dist * (1 + 1e-9) + 1e-9)
    visible = np.abs(t - dist) <= 1e-8 * dist
    assert visible.mean() > 0.3
    # and the same points, projected with frame 3's pose and K, land inside its image where visible
    w2c = np.linalg.inv(c2w[3])
    cam = pts @ w2c[:3, :3].T + w2c[:3, 3]
    uv = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    inside = (cam[:, 2] > 0) & np.all((uv > -0.5) & (uv < 31.5), axis=-1)
    seen = visible & inside
    if seen.any():  # depth of frame 3 at the nearest pixel is within one pixel's footprint of the point's z
        iu, iv = np.rint(uv[seen]).astype(int).T
        rel = np.abs(depth[3][iv, iu] - cam[seen, 2]) / cam[seen, 2]
        assert np.median(rel) < 0.02


def make_K(seq):
    return seq["intrinsics"].astype(np.float64)


def test_errors():
    with pytest.raises(ValueError, match="trajectory"):
        render_sequence(0, 2, trajectory="spiral")
    with pytest.raises(ValueError, match="num_frames"):
        render_sequence(0, 0)


def test_render_speed_printed(capsys):
    """Speed at 128x128 (printed, not asserted: the CPU is shared). Run with -s to see it."""
    render_sequence(1, 1)
    t0, c0 = time.perf_counter(), time.process_time()
    n = 32
    render_sequence(2, n, size=(128, 128))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    with capsys.disabled():
        print(
            f"\nsynthetic render 128x128: {n / wall * 60:.0f} frames/min wall, {n / cpu * 60:.0f} frames/min "
            f"per CPU-second of this process"
        )
    assert wall > 0
