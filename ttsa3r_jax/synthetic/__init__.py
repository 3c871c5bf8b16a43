"""Procedural synthetic scenes with exact ground truth (depth, poses, intrinsics) for training and evaluation."""

from .render import cast_rays, intrinsics_for, make_sequence, pixel_rays, render_sequence, render_views
from .scenes import Scene, empty_room, random_scene
from .trajectories import KINDS as TRAJECTORY_KINDS

__all__ = [
    "render_sequence",
    "render_views",
    "make_sequence",
    "cast_rays",
    "pixel_rays",
    "intrinsics_for",
    "Scene",
    "empty_room",
    "random_scene",
    "TRAJECTORY_KINDS",
]
