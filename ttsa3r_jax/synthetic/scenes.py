"""Procedural indoor-like scenes: a room (floor, ceiling, four walls) furnished with boxes, spheres and cylinders.

Everything is plain numpy data (:class:`Scene`), drawn from a ``numpy.random.Generator`` so that a seed fixes the
scene exactly. World frame: y up, the floor is the plane y = 0, the room spans ``[lo, hi]`` (axis-aligned).

Every surface has a material: two colours mixed by a solid (3D) procedural pattern (checker, stripes, a sum of
sinusoids, or tiles) plus a fine sinusoidal detail layer, so that every surface carries photometric texture that
is the same from every viewpoint (the shading is Lambertian, view-independent).
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Pattern kinds of a material.
CHECKER, STRIPES, WAVES, TILES = range(4)
N_WAVES = 3  # sinusoids of the WAVES pattern and of the detail layer


@dataclasses.dataclass(frozen=True)
class Scene:
    """A room and its objects. Surfaces are numbered: 0..5 room faces (x-, x+, y- floor, y+ ceiling, z-, z+),
    then the boxes, the spheres and the cylinders in that order; material arrays are indexed by surface."""

    room_lo: np.ndarray  # (3,)
    room_hi: np.ndarray  # (3,)
    box_center: np.ndarray  # (B, 3)
    box_half: np.ndarray  # (B, 3) half extents in the box frame
    box_yaw: np.ndarray  # (B,) rotation about the world y axis
    sphere_center: np.ndarray  # (S, 3)
    sphere_radius: np.ndarray  # (S,)
    cyl_center: np.ndarray  # (C, 2) axis position (x, z); vertical axis
    cyl_y: np.ndarray  # (C, 2) bottom and top heights
    cyl_radius: np.ndarray  # (C,)
    color_a: np.ndarray  # (M, 3) in [0, 1]
    color_b: np.ndarray  # (M, 3)
    pattern: np.ndarray  # (M,) int pattern kind
    frequency: np.ndarray  # (M,) cycles per metre of the main pattern
    wave_k: np.ndarray  # (M, N_WAVES, 3) wave vectors (radians per metre) of WAVES / stripes direction
    wave_phase: np.ndarray  # (M, N_WAVES)
    detail_k: np.ndarray  # (M, N_WAVES, 3) wave vectors of the detail layer
    detail_phase: np.ndarray  # (M, N_WAVES)
    light_pos: np.ndarray  # (L, 3) point lights
    light_power: np.ndarray  # (L,)
    ambient: float

    @property
    def num_surfaces(self) -> int:
        return 6 + len(self.box_center) + len(self.sphere_center) + len(self.cyl_center)

    @property
    def object_offsets(self) -> tuple[int, int, int]:
        """First surface id of the boxes, the spheres and the cylinders."""
        b = 6
        s = b + len(self.box_center)
        return b, s, s + len(self.sphere_center)


def random_room(rng: np.random.Generator):
    """Room extent ``(lo, hi)``: 4-8 m by 4-8 m, 2.5-3.2 m high, centred on the origin in x and z."""
    half_x, half_z = rng.uniform(2.0, 4.0, size=2)
    height = rng.uniform(2.5, 3.2)
    return np.array([-half_x, 0.0, -half_z]), np.array([half_x, height, half_z])


def _materials(rng: np.random.Generator, n: int):
    hue_base = rng.uniform(0, 1, size=n)

    def colour(h, s, v):
        # HSV -> RGB, vectorised
        h6 = (h % 1.0) * 6.0
        c = v * s
        x = c * (1 - np.abs(h6 % 2 - 1))
        m = v - c
        sector = np.floor(h6).astype(int) % 6
        r = np.choose(sector, [c, x, 0 * c, 0 * c, x, c])
        g = np.choose(sector, [x, c, c, x, 0 * c, 0 * c])
        b = np.choose(sector, [0 * c, 0 * c, x, c, c, x])
        return np.stack([r + m, g + m, b + m], axis=-1)

    color_a = colour(hue_base, rng.uniform(0.2, 0.9, n), rng.uniform(0.55, 0.95, n))
    color_b = colour(hue_base + rng.uniform(0.1, 0.5, n), rng.uniform(0.2, 0.9, n), rng.uniform(0.1, 0.5, n))
    pattern = rng.integers(0, 4, size=n)
    frequency = rng.uniform(0.8, 3.0, size=n)
    dirs = rng.normal(size=(n, N_WAVES, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    wave_k = dirs * rng.uniform(2.0, 9.0, size=(n, N_WAVES, 1))
    wave_phase = rng.uniform(0, 2 * np.pi, size=(n, N_WAVES))
    ddirs = rng.normal(size=(n, N_WAVES, 3))
    ddirs /= np.linalg.norm(ddirs, axis=-1, keepdims=True)
    detail_k = ddirs * rng.uniform(12.0, 25.0, size=(n, N_WAVES, 1))
    detail_phase = rng.uniform(0, 2 * np.pi, size=(n, N_WAVES))
    return dict(
        color_a=color_a,
        color_b=color_b,
        pattern=pattern,
        frequency=frequency,
        wave_k=wave_k,
        wave_phase=wave_phase,
        detail_k=detail_k,
        detail_phase=detail_phase,
    )


def random_scene(
    rng: np.random.Generator, room, keep_clear: np.ndarray, clearance: float = 0.45, max_objects: int = 10
) -> Scene:
    """Furnish ``room`` with up to ``max_objects`` objects that stay ``clearance`` metres (plus their size) away
    from every point of ``keep_clear`` (N, 3) (the camera path), so no camera is ever inside or touching one."""
    lo, hi = room
    keep_xz = np.asarray(keep_clear, np.float64)[:, [0, 2]]
    boxes, spheres, cyls = [], [], []
    n_target = int(rng.integers(max(3, max_objects // 2), max_objects + 1))
    for _ in range(n_target * 8):
        if len(boxes) + len(spheres) + len(cyls) >= n_target:
            break
        kind = rng.choice(3, p=[0.45, 0.3, 0.25])
        if kind == 0:
            half = rng.uniform([0.15, 0.1, 0.15], [0.7, 0.9, 0.7])
            yaw = rng.uniform(0, np.pi)
            radius_xz = float(np.hypot(half[0], half[2]))
            on_floor = rng.uniform() < 0.8
            y = half[1] if on_floor else rng.uniform(half[1] + 0.3, hi[1] - half[1] - 0.1)
        elif kind == 1:
            r = rng.uniform(0.15, 0.6)
            radius_xz = r
            y = r if rng.uniform() < 0.6 else rng.uniform(r + 0.2, hi[1] - r - 0.1)
        else:
            r = rng.uniform(0.1, 0.45)
            radius_xz = r
            top = rng.uniform(0.4, hi[1] - 0.05)
        margin = radius_xz + 0.05
        if hi[0] - lo[0] < 2 * margin or hi[2] - lo[2] < 2 * margin:
            continue
        cx = rng.uniform(lo[0] + margin, hi[0] - margin)
        cz = rng.uniform(lo[2] + margin, hi[2] - margin)
        if len(keep_xz) and np.min(np.hypot(keep_xz[:, 0] - cx, keep_xz[:, 1] - cz)) < radius_xz + clearance:
            continue
        if kind == 0:
            boxes.append((np.array([cx, y, cz]), half, yaw))
        elif kind == 1:
            spheres.append((np.array([cx, y, cz]), r))
        else:
            cyls.append((np.array([cx, cz]), np.array([0.0, top]), r))
    n_mat = 6 + len(boxes) + len(spheres) + len(cyls)
    mats = _materials(rng, n_mat)
    n_lights = int(rng.integers(1, 3))
    light_pos = np.stack([rng.uniform(lo + [0.5, 0, 0.5], hi - [0.5, 0, 0.5]) for _ in range(n_lights)])
    light_pos[:, 1] = hi[1] - 0.15
    light_power = rng.uniform(3.0, 7.0, size=n_lights) / n_lights

    def stack(items, idx, shape):
        return np.array([it[idx] for it in items], np.float64).reshape((len(items),) + shape)

    return Scene(
        room_lo=np.asarray(lo, np.float64),
        room_hi=np.asarray(hi, np.float64),
        box_center=stack(boxes, 0, (3,)),
        box_half=stack(boxes, 1, (3,)),
        box_yaw=stack(boxes, 2, ()),
        sphere_center=stack(spheres, 0, (3,)),
        sphere_radius=stack(spheres, 1, ()),
        cyl_center=stack(cyls, 0, (2,)),
        cyl_y=stack(cyls, 1, (2,)),
        cyl_radius=stack(cyls, 2, ()),
        light_pos=light_pos,
        light_power=light_power,
        ambient=float(rng.uniform(0.25, 0.4)),
        **mats,
    )


def empty_room(lo=(-2.0, 0.0, -2.0), hi=(2.0, 3.0, 2.0), seed: int = 0) -> Scene:
    """A room with no objects (tests: every hit is on a known plane)."""
    rng = np.random.default_rng(seed)
    z3 = np.zeros((0, 3))
    return Scene(
        room_lo=np.asarray(lo, np.float64),
        room_hi=np.asarray(hi, np.float64),
        box_center=z3,
        box_half=z3,
        box_yaw=np.zeros(0),
        sphere_center=z3,
        sphere_radius=np.zeros(0),
        cyl_center=np.zeros((0, 2)),
        cyl_y=np.zeros((0, 2)),
        cyl_radius=np.zeros(0),
        light_pos=np.array([[0.0, hi[1] - 0.2, 0.0]]),
        light_power=np.array([5.0]),
        ambient=0.3,
        **_materials(rng, 6),
    )


def with_objects(scene: Scene, **arrays) -> Scene:
    """Copy of ``scene`` with some object arrays replaced (materials are regenerated to match the count)."""
    new = dataclasses.replace(scene, **{k: np.asarray(v, np.float64) for k, v in arrays.items()})
    mats = _materials(np.random.default_rng(1), new.num_surfaces)
    return dataclasses.replace(new, **mats)
