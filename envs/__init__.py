"""The MJX door world: scene, pure reset/step, in-jit camera and scripted expert."""
from envs.camera import CameraConfig, render
from envs.door import (
    DOOR_TYPES,
    DoorConfig,
    DoorEnv,
    State,
    batched_rollout_actions,
    door_type_index,
    rollout_actions,
)
from envs.physics import PhysicsConfig

__all__ = ["CameraConfig", "render", "DOOR_TYPES", "DoorConfig", "DoorEnv", "PhysicsConfig",
           "State", "batched_rollout_actions", "door_type_index", "rollout_actions"]
