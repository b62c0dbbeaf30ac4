"""Collision shapes as trimesh meshes (drawing) and python-fcl objects (distance queries).

Shapes are centred on their origin with the axis along local z; a capsule's `length` is the
distance between its hemisphere centres (URDF <capsule>, fcl.Capsule and trimesh agree).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import trimesh

if TYPE_CHECKING:  # annotations only: robots.robot imports this module where a Robot draws itself
    from .robot import CollisionShape, Robot


def shape_mesh(shape: CollisionShape, sections: int = 24) -> trimesh.Trimesh:
    """Mesh of one shape in its own frame (centred, axis z)."""
    if shape.kind == "cylinder":
        return trimesh.creation.cylinder(radius=shape.radius, height=shape.length, sections=sections)
    if shape.kind == "capsule":
        return trimesh.creation.capsule(height=shape.length, radius=shape.radius, count=[sections, sections])
    raise ValueError(f"shape.kind must be 'cylinder' or 'capsule', got {shape.kind!r}")


def shape_geometry(shape: CollisionShape):
    """The python-fcl geometry of one shape (shared by every pose of it)."""
    import fcl

    if shape.kind == "cylinder":
        return fcl.Cylinder(shape.radius, shape.length)
    if shape.kind == "capsule":
        return fcl.Capsule(shape.radius, shape.length)
    raise ValueError(f"shape.kind must be 'cylinder' or 'capsule', got {shape.kind!r}")


def _poses(robot: Robot, q) -> np.ndarray:
    """[S, 4, 4]: shape poses in the body frames (q None) or in the base frame at q [n]."""
    if q is None:
        return robot.shape_offsets
    T = robot.shape_poses(q)
    if T.ndim != 3:
        raise ValueError(f"q must be a single configuration of shape [{robot.n_joints}], got a batch")
    return T.detach().cpu().numpy().astype(np.float64)


def collision_meshes(robot: Robot, q=None, sections: int = 24) -> list[trimesh.Trimesh]:
    meshes = []
    for shape, T in zip(robot.collision_shapes, _poses(robot, q)):
        m = shape_mesh(shape, sections)
        m.apply_transform(T)
        meshes.append(m)
    return meshes


def fcl_objects(robot: Robot, q=None) -> list:
    import fcl

    return [
        fcl.CollisionObject(shape_geometry(s), fcl.Transform(T[:3, :3].copy(), T[:3, 3].copy()))
        for s, T in zip(robot.collision_shapes, _poses(robot, q))
    ]
