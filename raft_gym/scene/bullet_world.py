"""One pybullet world: a Franka model (fixed base, fingers at 0.025 m) and a static primitive scene.

:class:`BulletWorld` owns one pybullet DIRECT client (no GUI, nothing shared between instances) with one robot
URDF — the low-detail ``panda.urdf`` of pybullet_data or the high-detail decomposition of
:mod:`raft_gym.robot.hd_model` — plus the scene's cuboids (GEOM_BOX) and cylinders (GEOM_CYLINDER, axis =
local z) as static bodies. It answers per-configuration contact queries with the semantics of robofin v0.0.1
``BulletRobot.in_collision`` (benchmark spec §6.2):

* scene contact: a contact point between a robot link and an obstacle with distance < 0 (penetration only;
  bullet reports points up to its contact breaking threshold, set near zero so that a query reports only the
  points it computes itself, never ones kept from earlier queries; positive ones are gaps). Convex hulls carry
  bullet's 1 mm margin, so a true gap under 1 mm already reads as contact (measured on the low-detail model:
  +2 mm → free, −4 mm → 5 mm deep). The fixed base ``panda_link0`` never counts (a static–static pair in
  bullet).
* self contact: robot–robot contacts with distance < 0 after the filter: ignore pairs whose pybullet link
  indices differ by ≤ 1, the pair (link7, hand) = (6, 8), and any index > 8 (fingers, grasp frame). Indices
  are pybullet's joint indices (base −1, link1 0 … link7 6, link8 7, hand 8, fingers 9, 10, grasptarget 11),
  robofin's indexing, so the filter matches the benchmark; both models share it. The filtered pairs are
  also switched off in bullet (``setCollisionFilterPair``), which only saves narrow-phase work.
* clearance: ``getClosestPoints`` signed distance robot (base excluded) ↔ obstacles, min over obstacles.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from raft_gym.robot import FINGER_OPENING
from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives

__all__ = ["BulletWorld", "BASE_LINK", "filter_self_pairs", "scene_obstacles"]

BASE_LINK = -1
_LINK7, _HAND = 6, 8
_MAX_ARM_LINK = 8  # hand; larger indices are fingers and frames
_ARM_JOINTS = list(range(7))
_FINGER_JOINTS = (9, 10)
_MAX_CREATED_BODIES = 20_000  # bullet keeps ~5 KB per removed body + shape (measured); rebuild past this
#: m: bullet keeps a pair's contact points from one collision pass to the next while they stay within its contact
#: breaking threshold (default 2 cm), so the points reported at a configuration depended on the configurations
#: queried before it (5 of 800 near-obstacle dresser configurations changed their depth with the query order).
#: Near zero, every point the current pass does not recompute is dropped; only penetrations (distance < 0) count,
#: and they are recomputed, so no verdict changed (3,200 configurations, tests/raft_gym/test_bullet_world.py).
_CONTACT_BREAKING_THRESHOLD = 1e-7


def filter_self_pairs(pairs: set[tuple[int, int]]) -> set[tuple[int, int]]:
    """The self-contact link-index pairs (a < b) that count (spec §6.2 filter)."""
    return {(a, b) for a, b in pairs if b - a > 1 and (a, b) != (_LINK7, _HAND) and b <= _MAX_ARM_LINK}


def scene_obstacles(obstacles: Sequence[Cuboid | Cylinder] | Primitives) -> list[Cuboid | Cylinder]:
    """The non-zero-volume primitives of one scene, in order; ValueError for anything else."""
    if isinstance(obstacles, Primitives):
        if obstacles.batch_ndim != 0:
            raise ValueError(f"set_scene needs one scene, got Primitives of batch shape "
                             f"{tuple(obstacles.batch_shape)}; index the batch first")
        obstacles = obstacles.to_obstacles()
    bad = [type(o).__name__ for o in obstacles if not isinstance(o, (Cuboid, Cylinder))]
    if bad:
        raise ValueError(f"obstacles must be Cuboid or Cylinder, got {sorted(set(bad))}")
    return [o for o in obstacles if not o.is_zero_volume]


class BulletWorld:
    """A pybullet client holding one Franka model and a static scene (see the module docstring)."""

    def __init__(self, urdf: str | Path):
        import pybullet

        self._p = pybullet
        self._urdf = str(urdf)
        self._client = pybullet.connect(pybullet.DIRECT)
        self._obstacles: list[Cuboid | Cylinder] = []
        self._bodies: list[tuple[tuple, int]] = []  # (shape key, body id), aligned with self._obstacles
        self._load_world()

    # ------------------------------------------------------------------ lifetime
    def _load_world(self) -> None:
        p, c = self._p, self._client
        p.resetSimulation(physicsClientId=c)
        p.setPhysicsEngineParameter(contactBreakingThreshold=_CONTACT_BREAKING_THRESHOLD, physicsClientId=c)
        self.robot = p.loadURDF(self._urdf, useFixedBase=True, flags=p.URDF_USE_SELF_COLLISION, physicsClientId=c)
        for j in _FINGER_JOINTS:
            p.resetJointState(self.robot, j, FINGER_OPENING, physicsClientId=c)
        links = range(-1, p.getNumJoints(self.robot, physicsClientId=c))
        counted = filter_self_pairs({(a, b) for a in links for b in links if a < b})
        for a in links:
            for b in links:
                if a < b and (a, b) not in counted:
                    p.setCollisionFilterPair(self.robot, self.robot, a, b, 0, physicsClientId=c)
        self._created = 0

    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        if getattr(self, "_client", None) is not None:
            try:
                self._p.disconnect(physicsClientId=self._client)
            except Exception:  # noqa: BLE001  (already gone at interpreter shutdown)
                pass
            self._client = None

    def __del__(self):
        self.close()

    @property
    def client(self) -> int | None:
        """The pybullet physics client id (None once closed)."""
        return self._client

    # ------------------------------------------------------------------ scene
    @property
    def obstacles(self) -> list[Cuboid | Cylinder]:
        return list(self._obstacles)

    @property
    def body_ids(self) -> list[int]:
        return [b for _, b in self._bodies]

    @staticmethod
    def _shape_key(o: Cuboid | Cylinder) -> tuple:
        if isinstance(o, Cuboid):
            return ("box", *np.round(o.dims, 12).tolist())
        return ("cylinder", round(o.radius, 12), round(o.height, 12))

    def _create_body(self, o: Cuboid | Cylinder) -> int:
        p, c = self._p, self._client
        if isinstance(o, Cuboid):
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=(o.dims / 2).tolist(), physicsClientId=c)
        else:
            shape = p.createCollisionShape(p.GEOM_CYLINDER, radius=o.radius, height=o.height, physicsClientId=c)
        self._created += 1
        return p.createMultiBody(baseMass=0, baseCollisionShapeIndex=shape, physicsClientId=c)

    def set_scene(self, obstacles: Sequence[Cuboid | Cylinder] | Primitives) -> None:
        """Replace the scene. Zero-volume primitives are skipped.

        Bodies of the previous scene whose shape (box dims / cylinder radius and height) recurs are moved
        instead of rebuilt; the rest are removed. Bullet keeps removed bodies' memory, so after
        ``_MAX_CREATED_BODIES`` creations the world is rebuilt (robot reloaded) to bound it.
        """
        new = scene_obstacles(obstacles)
        p, c = self._p, self._client
        free: dict[tuple, list[int]] = {}
        for key, body in self._bodies:
            free.setdefault(key, []).append(body)
        missing = sum(1 for o in new if not free.get(self._shape_key(o)))
        if self._created + missing > _MAX_CREATED_BODIES:
            self._load_world()
            free = {}
        bodies = []
        for o in new:
            key = self._shape_key(o)
            pool = free.get(key)
            body = pool.pop() if pool else self._create_body(o)
            w, x, y, z = o.quat
            p.resetBasePositionAndOrientation(body, o.center.tolist(), [x, y, z, w], physicsClientId=c)
            bodies.append((key, body))
        for pool in free.values():
            for body in pool:
                p.removeBody(body, physicsClientId=c)
        self._obstacles, self._bodies = new, bodies

    # ------------------------------------------------------------------ per-configuration queries
    def set_q(self, q: np.ndarray) -> None:
        self._p.resetJointStatesMultiDof(self.robot, _ARM_JOINTS, [[x] for x in q.tolist()],
                                         physicsClientId=self._client)

    def contacts(self, q: np.ndarray) -> tuple[float, bool, set[tuple[int, int]]]:
        """(max scene penetration depth m, any scene penetration, filtered self-contact link pairs) at q (7,)."""
        p, c = self._p, self._client
        self.set_q(q)
        p.performCollisionDetection(physicsClientId=c)
        depth, hit, self_pairs = 0.0, False, set()
        for pt in p.getContactPoints(bodyA=self.robot, physicsClientId=c):
            dist = pt[8]
            if dist >= 0:
                continue
            if pt[2] == self.robot:
                self_pairs.add((min(pt[3], pt[4]), max(pt[3], pt[4])))
            elif pt[3] != BASE_LINK:
                hit, depth = True, max(depth, -dist)
        return depth, hit, filter_self_pairs(self_pairs)

    def link_name(self, index: int) -> str:
        if index == BASE_LINK:
            return self._p.getBodyInfo(self.robot, physicsClientId=self._client)[0].decode()
        return self._p.getJointInfo(self.robot, index, physicsClientId=self._client)[12].decode()

    def min_clearance(self, qs: np.ndarray, cap: float) -> float:
        """Min signed distance (m) robot (base excluded) ↔ obstacles over configurations (N, 7), capped."""
        p, c = self._p, self._client
        best = float(cap)
        for x in qs:
            self.set_q(x)
            for body in self.body_ids:
                # only pairs nearer than the best so far can lower it: bullet prunes the rest by AABB
                for pt in p.getClosestPoints(self.robot, body, max(best, 0.0), physicsClientId=c):
                    if pt[3] != BASE_LINK:
                        best = min(best, pt[8])
        return best
