"""Exact, vectorised ray casting of :class:`~ttsa3r_jax.synthetic.scenes.Scene` in numpy (float64).

Rays are ``o + t d`` with ``d = R K^{-1} [u, v, 1]`` (pixel u = column, v = row, integer coordinates; principal
point ``(W // 2, H // 2)`` as the model assumes), so the ray parameter ``t`` of a hit IS its depth (camera z).
Intersections are closed form (planes, slabs, quadrics), not marched: depth is exact to float64 rounding.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from . import scenes as scenes_lib
from . import trajectories as traj_lib

EPS = 1e-9


def _room_exit(scene, o, d):
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(d > 0, scene.room_hi, scene.room_lo)
        t_axis = np.where(d != 0, (bound - o) / d, np.inf)
    axis = np.argmin(t_axis, axis=-1)
    t = np.take_along_axis(t_axis, axis[:, None], axis=-1)[:, 0]
    positive = np.take_along_axis(d, axis[:, None], axis=-1)[:, 0] > 0
    surface = 2 * axis + positive.astype(np.int64)  # 0 x-, 1 x+, 2 floor, 3 ceiling, 4 z-, 5 z+
    normal = np.zeros_like(o)
    np.put_along_axis(normal, axis[:, None], np.where(positive, -1.0, 1.0)[:, None], axis=-1)  # facing inward
    return t, surface, normal


def _yaw_matrix(yaw):
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _box(center, half, yaw, o, d):
    rot = _yaw_matrix(yaw)  # box -> world
    lo_, ld = (o - center) @ rot, d @ rot
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - lo_) / ld
        t2 = (half - lo_) / ld
    tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
    axis = np.argmax(tmin, axis=-1)
    tnear = np.take_along_axis(tmin, axis[:, None], axis=-1)[:, 0]
    tfar = np.min(tmax, axis=-1)
    hit = (tnear <= tfar) & (tnear > EPS)
    n_local = np.zeros_like(o)
    sign = -np.sign(np.take_along_axis(ld, axis[:, None], axis=-1)[:, 0])
    np.put_along_axis(n_local, axis[:, None], sign[:, None], axis=-1)
    return np.where(hit, tnear, np.inf), n_local @ rot.T


def _sphere(center, radius, o, d):
    oc = o - center
    a = np.einsum("ij,ij->i", d, d)
    b = np.einsum("ij,ij->i", oc, d)
    c = np.einsum("ij,ij->i", oc, oc) - radius * radius
    disc = b * b - a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / a
    t = np.where((disc >= 0) & (t > EPS), t, np.inf)
    p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    return t, (p - center) / radius


def _cylinder(center_xz, y_range, radius, o, d):
    ox, oz = o[:, 0] - center_xz[0], o[:, 2] - center_xz[1]
    dx, dz = d[:, 0], d[:, 2]
    a = dx * dx + dz * dz
    b = ox * dx + oz * dz
    c = ox * ox + oz * oz - radius * radius
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / a
    y_side = o[:, 1] + t_side * d[:, 1]
    side_ok = (disc >= 0) & (a > 0) & (t_side > EPS) & (y_side >= y_range[0]) & (y_side <= y_range[1])
    t_side = np.where(side_ok, t_side, np.inf)
    best_t, best_n = t_side, np.stack([ox + t_side * dx, 0 * ox, oz + t_side * dz], axis=-1) / radius
    for y_cap, ny in ((y_range[1], 1.0), (y_range[0], -1.0)):
        with np.errstate(invalid="ignore", divide="ignore"):
            t_cap = (y_cap - o[:, 1]) / d[:, 1]
        px, pz = ox + t_cap * dx, oz + t_cap * dz
        cap_ok = (t_cap > EPS) & (px * px + pz * pz <= radius * radius) & np.isfinite(t_cap)
        closer = cap_ok & (t_cap < best_t)
        best_t = np.where(closer, t_cap, best_t)
        best_n = np.where(closer[:, None], np.array([0.0, ny, 0.0]), best_n)
    best_n = np.where(np.isfinite(best_t)[:, None], best_n, 0.0)
    return best_t, best_n


def cast_rays(scene: scenes_lib.Scene, origins, directions):
    """Nearest hit of each ray ``o + t d`` (t > 0; the origins must lie inside the room).

    Returns ``t (N,)`` (in units of |d|), surface id ``(N,)`` and the unit normal facing the ray ``(N, 3)``.
    """
    o = np.asarray(origins, np.float64).reshape(-1, 3)
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    o = np.broadcast_to(o, d.shape)
    t, surface, normal = _room_exit(scene, o, d)
    b0, s0, c0 = scene.object_offsets
    candidates = (
        [
            (b0 + i, _box, (scene.box_center[i], scene.box_half[i], scene.box_yaw[i]))
            for i in range(len(scene.box_center))
        ]
        + [(s0 + i, _sphere, (scene.sphere_center[i], scene.sphere_radius[i])) for i in range(len(scene.sphere_center))]
        + [
            (c0 + i, _cylinder, (scene.cyl_center[i], scene.cyl_y[i], scene.cyl_radius[i]))
            for i in range(len(scene.cyl_center))
        ]
    )
    for sid, fn, args in candidates:
        with np.errstate(invalid="ignore", divide="ignore"):  # misses: inf * 0 and 0 / 0, masked below
            t_obj, n_obj = fn(*args, o, d)
        closer = t_obj < t
        t = np.where(closer, t_obj, t)
        surface = np.where(closer, sid, surface)
        normal = np.where(closer[:, None], n_obj, normal)
    facing = np.einsum("ij,ij->i", normal, d) > 0
    normal = np.where(facing[:, None], -normal, normal)
    return t, surface, normal


def albedo(scene: scenes_lib.Scene, points, surface, normal):
    """Procedural surface colour ``(N, 3)`` in [0, 1] at world points (a solid texture: view-independent)."""
    out = np.empty_like(points)
    order = np.argsort(surface, kind="stable")
    ids, starts = np.unique(surface[order], return_index=True)
    for sid, lo, hi in zip(ids, starts, list(starts[1:]) + [len(order)]):
        idx = order[lo:hi]
        p = points[idx]
        kind = scene.pattern[sid]
        q = scene.frequency[sid] * p + 0.137
        if kind == scenes_lib.CHECKER:
            mix = np.floor(q).sum(axis=-1) % 2
        elif kind == scenes_lib.STRIPES:
            w = np.sin(p @ scene.wave_k[sid, 0] + scene.wave_phase[sid, 0])
            mix = (w > 0) * 0.8 + 0.1 * (1 + w)
        elif kind == scenes_lib.WAVES:
            mix = 0.5 + 0.5 * np.sin(p @ scene.wave_k[sid].T + scene.wave_phase[sid]).mean(axis=-1)
        else:  # tiles: grout lines along the two in-plane axes
            dist_line = np.abs(q - np.floor(q) - 0.5)
            np.put_along_axis(dist_line, np.argmax(np.abs(normal[idx]), axis=-1)[:, None], 0.0, axis=-1)
            mix = (np.max(dist_line, axis=-1) > 0.44).astype(np.float64)
        col = scene.color_a[sid] * (1 - mix[:, None]) + scene.color_b[sid] * mix[:, None]
        detail = np.sin(p @ scene.detail_k[sid].T + scene.detail_phase[sid]).mean(axis=-1)
        out[idx] = col * (1.0 + 0.25 * detail[:, None])
    return np.clip(out, 0.0, 1.0)


def shade(scene: scenes_lib.Scene, points, surface, normal):
    """Lambertian shading under the scene's point lights (inverse-square falloff) plus ambient: RGB in [0, 1]."""
    light = np.full(points.shape[0], scene.ambient)
    for pos, power in zip(scene.light_pos, scene.light_power):
        to_light = pos - points
        dist2 = np.einsum("ij,ij->i", to_light, to_light)
        cos = np.einsum("ij,ij->i", normal, to_light) / np.sqrt(dist2)
        light = light + power * np.maximum(cos, 0.0) / (1.0 + dist2)
    return np.clip(albedo(scene, points, surface, normal) * light[:, None], 0.0, 1.0)


def pixel_rays(c2w, intrinsics, H: int, W: int):
    """World ray origins ``(3,)`` and directions ``(H*W, 3)`` with camera z component 1 (t = depth)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    K = np.asarray(intrinsics, np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3)
    c2w = np.asarray(c2w, np.float64)
    return c2w[:3, 3], cam @ c2w[:3, :3].T


def render_views(scene: scenes_lib.Scene, cam_to_world, intrinsics, size: Sequence[int]):
    """Render ``(T, 4, 4)`` cameras with ``(T, 3, 3)`` intrinsics: ``(images (T, H, W, 3) in [0, 1], depth)``."""
    H, W = int(size[0]), int(size[1])
    T = len(cam_to_world)
    images = np.empty((T, H, W, 3), np.float64)
    depth = np.empty((T, H, W), np.float64)
    for i in range(T):
        o, d = pixel_rays(cam_to_world[i], intrinsics[i], H, W)
        t, surface, normal = cast_rays(scene, o, d)
        points = o + t[:, None] * d
        images[i] = shade(scene, points, surface, normal).reshape(H, W, 3)
        depth[i] = t.reshape(H, W)
    return images, depth


def intrinsics_for(fov_x_deg: float, H: int, W: int) -> np.ndarray:
    """Pinhole intrinsics (square pixels) with a horizontal field of view and principal point (W//2, H//2)."""
    f = (W / 2.0) / np.tan(np.radians(fov_x_deg) / 2.0)
    return np.array([[f, 0.0, W // 2], [0.0, f, H // 2], [0.0, 0.0, 1.0]])


def make_sequence(seed: int, num_frames: int, trajectory: str | None = None):
    """The scene, camera path and field of view a seed stands for: ``(scene, cam_to_world, fov_x, kind)``."""
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    if trajectory is not None and trajectory not in traj_lib.TRAJECTORIES:
        raise ValueError(f"unknown trajectory {trajectory!r}; expected one of {', '.join(traj_lib.KINDS)}")
    root = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 0x5C3E])
    seq_room, seq_kind, seq_traj, seq_scene = root.spawn(4)
    room = scenes_lib.random_room(np.random.default_rng(seq_room))
    rng_kind = np.random.default_rng(seq_kind)
    kind = trajectory or traj_lib.KINDS[int(rng_kind.integers(len(traj_lib.KINDS)))]
    fov = float(rng_kind.uniform(55.0, 75.0))
    path = traj_lib.TRAJECTORIES[kind]
    c2w = path(np.random.default_rng(seq_traj), room, num_frames)
    # Objects are kept clear of the first max(T, 512) frames of the path (the path's draws do not depend on its
    # length), so a seed gives the same scene, and the same first frames, at every sequence length.
    clear = path(np.random.default_rng(seq_traj), room, max(num_frames, 512))[:, :3, 3]
    scene = scenes_lib.random_scene(np.random.default_rng(seq_scene), room, clear)
    return scene, c2w, fov, kind


def render_sequence(seed: int, num_frames: int, size=(128, 128), trajectory: str | None = None) -> dict:
    """Render a procedural sequence: one room, one camera path, ``num_frames`` frames, deterministic per seed.

    ``trajectory``: ``walk``, ``orbit``, ``pan``, ``loop`` or None (chosen by the seed). Returns ``images
    (T, H, W, 3)`` float32 in [-1, 1], ``depth (T, H, W)`` float32 (camera z, metres), ``cam_to_world (T, 4, 4)``
    (OpenCV camera axes, world y up), ``intrinsics (T, 3, 3)`` and ``kind`` (the trajectory name).
    """
    H, W = int(size[0]), int(size[1])
    if H < 1 or W < 1:
        raise ValueError(f"size must be positive, got {size}")
    scene, c2w, fov, kind = make_sequence(seed, num_frames, trajectory)
    K = np.broadcast_to(intrinsics_for(fov, H, W), (num_frames, 3, 3))
    images, depth = render_views(scene, c2w, K, (H, W))
    return dict(
        images=(images * 2.0 - 1.0).astype(np.float32),
        depth=depth.astype(np.float32),
        cam_to_world=c2w.astype(np.float32),
        intrinsics=np.array(K, np.float32),
        kind=kind,
    )
