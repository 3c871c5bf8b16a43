"""Camera trajectories inside a room: walk-through, orbit, pan and loops that revisit earlier views.

Each function maps ``(rng, room, num_frames)`` to camera-to-world matrices ``(T, 4, 4)`` (OpenCV camera axes:
x right, y down, z forward; world y up). The camera moves at a fixed speed per frame, so longer sequences cover
more ground (an orbit or a loop goes round again and revisits its earlier views).
"""

from __future__ import annotations

import numpy as np

KINDS = ("walk", "orbit", "pan", "loop")
WORLD_UP = np.array([0.0, 1.0, 0.0])


def look_at(position, target, roll=0.0) -> np.ndarray:
    """``(T, 3)`` positions looking at ``(T, 3)`` targets -> ``(T, 4, 4)`` camera-to-world (OpenCV axes)."""
    position = np.atleast_2d(np.asarray(position, np.float64))
    target = np.atleast_2d(np.asarray(target, np.float64))
    fwd = target - position
    fwd /= np.linalg.norm(fwd, axis=-1, keepdims=True)
    right = np.cross(fwd, WORLD_UP)
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(fwd, right)
    roll = np.broadcast_to(np.asarray(roll, np.float64), (len(position),))
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right, down = c * right + s * down, -s * right + c * down
    c2w = np.tile(np.eye(4), (len(position), 1, 1))
    c2w[:, :3, 0], c2w[:, :3, 1], c2w[:, :3, 2], c2w[:, :3, 3] = right, down, fwd, position
    return c2w


def _heights(rng, room, t, amplitude=0.15):
    lo, hi = room
    base = rng.uniform(1.0, min(1.8, hi[1] - 0.6))
    return base + amplitude * np.sin(rng.uniform(0.05, 0.2) * t + rng.uniform(0, 2 * np.pi))


def orbit(rng, room, num_frames: int) -> np.ndarray:
    """Circle around a point of the room looking at it (a few degrees per frame, so long runs revisit)."""
    lo, hi = room
    t = np.arange(num_frames, dtype=np.float64)
    half = (hi - lo)[[0, 2]] / 2
    radius = rng.uniform(0.45, 0.7) * min(half)
    centre = np.array([0.0, 0.0, 0.0]) + np.array(
        [rng.uniform(-0.2, 0.2) * half[0], 0.0, rng.uniform(-0.2, 0.2) * half[1]]
    )
    step = np.radians(rng.uniform(3.0, 6.0)) * rng.choice([-1, 1])
    angle = rng.uniform(0, 2 * np.pi) + step * t
    pos = np.stack(
        [centre[0] + radius * np.cos(angle), _heights(rng, room, t), centre[2] + radius * np.sin(angle)], axis=-1
    )
    target = np.stack(
        [np.full_like(t, centre[0]), np.full_like(t, rng.uniform(0.4, 1.2)), np.full_like(t, centre[2])], axis=-1
    )
    target = target + 0.3 * np.stack([np.sin(0.07 * t), 0 * t, np.cos(0.05 * t)], axis=-1)
    return look_at(pos, target, roll=np.radians(3.0) * np.sin(0.1 * t))


def loop(rng, room, num_frames: int) -> np.ndarray:
    """A closed lissajous-like loop through the room, looking along the path with a sideways glance; one lap
    takes 24-40 frames, so longer sequences revisit the same views."""
    lo, hi = room
    t = np.arange(num_frames, dtype=np.float64)
    half = (hi - lo)[[0, 2]] / 2
    lap = rng.uniform(24, 40)
    phase = 2 * np.pi * t / lap * rng.choice([-1, 1]) + rng.uniform(0, 2 * np.pi)
    ax, az = rng.uniform(0.35, 0.6, size=2) * half
    pos = np.stack([ax * np.cos(phase), _heights(rng, room, t, 0.1), az * np.sin(phase)], axis=-1)
    tangent = np.stack([-ax * np.sin(phase), 0 * t, az * np.cos(phase)], axis=-1)
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    outward = np.stack([np.cos(phase), 0 * t, np.sin(phase)], axis=-1)
    glance = rng.uniform(-0.8, 0.8)
    look = tangent + glance * outward + np.array([0.0, rng.uniform(-0.3, 0.1), 0.0])
    return look_at(pos, pos + look, roll=np.radians(2.0) * np.sin(0.13 * t))


def walk(rng, room, num_frames: int) -> np.ndarray:
    """A smooth wandering walk (sum of slow sinusoids, kept inside the room) looking roughly ahead."""
    lo, hi = room
    t = np.arange(num_frames, dtype=np.float64)
    half = (hi - lo)[[0, 2]] / 2
    speed = rng.uniform(0.012, 0.025)  # fraction of a sinusoid period per frame
    freqs = rng.uniform(0.5, 1.5, size=(2, 2)) * 2 * np.pi * speed
    phases = rng.uniform(0, 2 * np.pi, size=(2, 2))
    amp = 0.55 * half
    x = amp[0] * 0.5 * (np.sin(freqs[0, 0] * t + phases[0, 0]) + np.sin(freqs[0, 1] * t + phases[0, 1]))
    z = amp[1] * 0.5 * (np.sin(freqs[1, 0] * t + phases[1, 0]) + np.sin(freqs[1, 1] * t + phases[1, 1]))
    pos = np.stack([x, _heights(rng, room, t, 0.08), z], axis=-1)
    vel = np.gradient(pos, axis=0) if num_frames > 1 else np.array([[1.0, 0.0, 0.0]])
    vel[:, 1] = 0.0
    norm = np.linalg.norm(vel, axis=-1, keepdims=True)
    fallback = np.array([np.cos(phases[0, 0]), 0.0, np.sin(phases[0, 0])])
    heading = np.where(norm > 1e-6, vel / np.maximum(norm, 1e-12), fallback)
    # smooth heading and add a slow sideways look
    yaw = np.arctan2(heading[:, 2], heading[:, 0]) + 0.5 * np.sin(rng.uniform(0.03, 0.08) * t + phases[1, 1])
    look = np.stack([np.cos(yaw), rng.uniform(-0.25, 0.05) + 0 * t, np.sin(yaw)], axis=-1)
    return look_at(pos, pos + look)


def pan(rng, room, num_frames: int) -> np.ndarray:
    """Stand near one spot and pan the view back and forth (small translation), tilting slightly."""
    lo, hi = room
    t = np.arange(num_frames, dtype=np.float64)
    half = (hi - lo)[[0, 2]] / 2
    base = np.array([rng.uniform(-0.3, 0.3) * half[0], 0.0, rng.uniform(-0.3, 0.3) * half[1]])
    drift = 0.25 * np.stack([np.sin(0.05 * t), 0 * t, np.cos(0.04 * t) - 1], axis=-1)
    pos = base + drift
    pos[:, 1] = _heights(rng, room, t, 0.05)
    yaw0 = rng.uniform(0, 2 * np.pi)
    sweep = np.radians(rng.uniform(50, 120))
    yaw = yaw0 + sweep * np.sin(2 * np.pi * t / rng.uniform(40, 70))
    pitch = np.radians(8.0) * np.sin(0.09 * t) - np.radians(rng.uniform(0, 12))
    look = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(pitch), np.sin(yaw) * np.cos(pitch)], axis=-1)
    return look_at(pos, pos + look)


TRAJECTORIES = {"walk": walk, "orbit": orbit, "pan": pan, "loop": loop}
