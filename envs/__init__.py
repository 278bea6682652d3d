"""Gymnasium environments for the FMPC-CBF shield: the Ackermann car among barriers.

``AckermannBarrierEnv`` (``envs.ackermann_env``) and its scene generator (``envs.scenes``).
The Gymnasium ids are registered by ``fmpc_shield.registration``.
"""

from envs.ackermann_env import (
    AckermannBarrierEnv,
    halfplane_polygon,
    position_slice,
    ray_distances,
)
from envs.scenes import Scene, SceneConfig, distance_to_ellipse, generate_scene, segment_distance

__all__ = [
    "AckermannBarrierEnv",
    "Scene",
    "SceneConfig",
    "distance_to_ellipse",
    "generate_scene",
    "halfplane_polygon",
    "position_slice",
    "ray_distances",
    "segment_distance",
]
