"""The goal-pose draws of the problem sampler (:mod:`raft_gym.problems.sampling`, spec §2.2): cubby pockets,
dresser drawers and task-table tops, ``n`` poses each from a numpy generator.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from raft_gym.geometry.sdf import cuboid_sdf, cylinder_sdf
from raft_gym.scene.primitives import Cuboid
from raft_gym.scene.scenes import Scene

__all__ = ["POSES_PER_CANDIDATE", "pocket_poses", "drawer_poses", "tabletop_poses"]

POSES_PER_CANDIDATE = 100  # spec §2.2
ON_OBJECT_SDF = 0.01
TABLETOP_HEIGHT = (0.01, 0.12)


def _rotation(quat: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a quaternion (w, x, y, z)."""
    return Rotation.from_quat(np.roll(np.asarray(quat, dtype=np.float64), -1)).as_matrix()



def _frames(x: np.ndarray, z: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses with rotation columns x, y = z × x, z."""
    poses = np.tile(np.eye(4), (len(origin), 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2], poses[:, :3, 3] = x, np.cross(z, x), z, origin
    return poses


def _in_cuboid(rng: np.random.Generator, box: Cuboid, n: int) -> np.ndarray:
    """(n, 3) points uniform in an oriented box."""
    local = (rng.random((n, 3)) - 0.5) * box.dims
    return local @ _rotation(box.quat).T + box.center


def pocket_poses(rng: np.random.Generator, pocket: Cuboid, n: int = POSES_PER_CANDIDATE) -> np.ndarray:
    """Cubby poses: uniform in the pocket, approach z = (cos θ, sin θ, 0), x = −z_world (spec §2.2)."""
    p = _in_cuboid(rng, pocket, n)
    theta = rng.uniform(-math.pi / 4, math.pi / 4, n)
    z = np.stack([np.cos(theta), np.sin(theta), np.zeros(n)], -1)
    return _frames(np.tile([0.0, 0.0, -1.0], (n, 1)), z, p)


def drawer_poses(rng: np.random.Generator, volume: Cuboid, n: int = POSES_PER_CANDIDATE) -> np.ndarray:
    """Dresser poses: uniform in the drawer volume, top-down z = (0, 0, −1), x = (cos θ, sin θ, 0)."""
    p = _in_cuboid(rng, volume, n)
    theta = rng.uniform(-math.pi / 4, math.pi / 4, n)
    x = np.stack([np.cos(theta), np.sin(theta), np.zeros(n)], -1)
    return _frames(x, np.tile([0.0, 0.0, -1.0], (n, 1)), p)


def _rpy(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(N, 3, 3) Rz(yaw) · Ry(pitch) · Rx(roll)."""
    return Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], -1)).as_matrix()


def _object_tops(objects: list, points: np.ndarray) -> np.ndarray:
    """Per point, the top z of the last object within ON_OBJECT_SDF of it (upstream loop order), else NaN."""
    pts = torch.as_tensor(points)
    tops = np.full(len(points), np.nan)
    for o in objects:
        c = torch.as_tensor(o.center)[None]
        q = torch.as_tensor(o.quat)[None]
        if isinstance(o, Cuboid):
            sdf, top = cuboid_sdf(pts, c, torch.as_tensor(o.dims)[None], q)[:, 0], o.center[2] + o.dims[2] / 2
        else:
            sdf = cylinder_sdf(pts, c, torch.tensor([o.radius]), torch.tensor([o.height]), q)[:, 0]
            top = o.center[2] + o.height / 2
        tops[(sdf <= ON_OBJECT_SDF).numpy()] = top
    return tops


def tabletop_poses(rng: np.random.Generator, scene: Scene, n: int = POSES_PER_CANDIDATE) -> np.ndarray:
    """Tabletop poses (spec §2.2): on the task tables or on top of an object, near top-down."""
    tables = [scene.obstacles[i] for i in scene.metadata["task_tables"]]
    areas = np.array([t.dims[0] * t.dims[1] for t in tables])
    choice = rng.choice(len(tables), size=n, p=areas / areas.sum())
    lo = np.array([t.center - t.dims / 2 for t in tables])[choice]
    hi = np.array([t.center + t.dims / 2 for t in tables])[choice]
    p = rng.uniform(lo, hi)
    p[:, 2] = hi[:, 2]
    tops = _object_tops([scene.obstacles[i] for i in scene.metadata["objects"]], p)
    p[:, 2] = np.where(np.isnan(tops), p[:, 2], tops)
    low, high = TABLETOP_HEIGHT
    p[:, 2] += low + (high - low) * (1 - np.sqrt(rng.random(n)))
    rot = _rpy(rng.uniform(3 * math.pi / 4, 5 * math.pi / 4, n), rng.uniform(-math.pi / 8, math.pi / 8, n),
               rng.uniform(-math.pi / 2, math.pi / 2, n))
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = rot, p
    return poses

