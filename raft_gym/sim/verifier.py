"""The physics verifier: pybullet collision checks of Franka trajectories and the MπNets success rule.

One :class:`BulletVerifier` owns one pybullet DIRECT client (no GUI, nothing shared between instances). It
loads pybullet_data's ``franka_panda/panda.urdf`` with a fixed base, its collision meshes (bullet makes a
convex hull of each link's mesh, with bullet's 1 mm hull margin) and the fingers held at 0.025 m, plus the
scene's cuboids (GEOM_BOX) and cylinders (GEOM_CYLINDER, axis = local z) as static bodies.

Semantics (benchmark spec §6.2, robofin v0.0.1 ``BulletRobot.in_collision``):

* scene collision: a contact point between a robot link and an obstacle with contact distance < 0
  (penetration only; bullet reports points up to its contact threshold, positive ones are gaps). The robot's
  hulls carry the 1 mm margin, so a true gap under 1 mm already reads as contact (measured: +2 mm → free,
  −4 mm → 5 mm deep). The fixed base ``panda_link0`` never counts (a static–static pair in bullet; filtered
  here as well).
* self collision: robot–robot contacts with distance < 0 after the filter: ignore pairs whose pybullet link
  indices differ by ≤ 1, the pair (link7, hand) = (6, 8), and any index > 8 (fingers, grasp frame).
  Link indices are pybullet's joint indices (base = −1, link1 = 0 … link7 = 6, link8 = 7, hand = 8,
  fingers = 9, 10, grasptarget = 11). ``panda_link8`` is a massless fixed frame with no geometry that still
  takes index 7, so link7 and the hand differ by 2 and would not be skipped as neighbours; they always
  touch, hence the explicit (6, 8) pair. This is exactly robofin's indexing, so the filter matches the
  benchmark. (Dropping link8 from the numbering would change no other decision.) Bullet's
  URDF_USE_SELF_COLLISION already skips parent–child pairs; the |Δindex| ≤ 1 rule is kept for fidelity.
* joint limits: the *published* limits ± 1e−5 (``raft_gym.robot.within_limits``).
* clearance: ``getClosestPoints`` signed distance between the robot (base excluded) and each obstacle,
  min over obstacles and configurations, capped at ``clearance_cap`` (1 m by default; the value reported
  when nothing is nearer, or the scene is empty). Bullet's hull margin makes it ≈ the true gap − 1 mm.

Deviations from the MπNets evaluator (documented choices): one bullet model (pybullet_data's meshes)
instead of the AND of the low- and high-detail robofin models and Lula; self collision is the bullet check
only (not OR-ed with the sphere checker of spec §7.2); ``collision`` counts robot–scene contacts only
(MπNets' env-collision also counted filtered bullet self contacts; physical violation and success are the
same either way).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from raft_gym.metrics import sparc
from raft_gym.robot import FINGER_OPENING, URDF_PATH, fk, within_limits
from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives
from raft_gym.scene.primitives import quat_to_rotation as quat_wxyz_to_matrix

__all__ = ["BulletVerifier", "TrajectoryCheck", "primitive_sdf", "orientation_error_deg", "quat_wxyz_to_matrix"]

_BASE_LINK = -1
_LINK7, _HAND = 6, 8
_MAX_ARM_LINK = 8  # hand; larger indices are fingers and frames
_ARM_JOINTS = list(range(7))
_FINGER_JOINTS = (9, 10)
_MAX_CREATED_BODIES = 20_000  # bullet keeps ~5 KB per removed body + shape (measured); rebuild past this


@dataclass(frozen=True)
class TrajectoryCheck:
    """Per-configuration collision flags of a trajectory of H waypoints.

    ``scene_collision``, ``self_collision``, ``joint_limit_violation`` (H,) bool and ``collision_depth`` (H,)
    metres (max penetration, 0 when free). When a ``resolution`` was given, the ``segment_*`` arrays (H−1,)
    report the configurations interpolated strictly between waypoints h and h+1 (linear in joint space,
    max joint step ≤ resolution); otherwise they are None. Joint limits need no segment check: the
    limits are a box, so segments between valid waypoints stay valid.
    """

    scene_collision: np.ndarray
    self_collision: np.ndarray
    joint_limit_violation: np.ndarray
    collision_depth: np.ndarray
    resolution: float | None = None
    segment_scene_collision: np.ndarray | None = None
    segment_self_collision: np.ndarray | None = None
    segment_collision_depth: np.ndarray | None = None

    def _any(self, waypoints: np.ndarray, segments: np.ndarray | None) -> bool:
        return bool(waypoints.any() or (segments is not None and segments.any()))

    @property
    def in_collision(self) -> bool:
        return self._any(self.scene_collision, self.segment_scene_collision)

    @property
    def in_self_collision(self) -> bool:
        return self._any(self.self_collision, self.segment_self_collision)

    @property
    def violates_joint_limits(self) -> bool:
        return bool(self.joint_limit_violation.any())

    @property
    def physical_violation(self) -> bool:
        return self.in_collision or self.in_self_collision or self.violates_joint_limits

    @property
    def max_collision_depth(self) -> float:
        depth = float(self.collision_depth.max(initial=0.0))
        if self.segment_collision_depth is not None:
            depth = max(depth, float(self.segment_collision_depth.max(initial=0.0)))
        return depth


def _as_configs(q, name: str = "q") -> np.ndarray:
    """(7,) or (H, 7) numpy / torch → (H, 7) float64, validated."""
    if isinstance(q, torch.Tensor):
        q = q.detach().cpu().double().numpy()
    q = np.asarray(q, dtype=np.float64)
    if q.ndim == 1:
        q = q[None]
    if q.ndim != 2 or q.shape[-1] != 7 or q.shape[0] == 0:
        raise ValueError(f"{name} must have shape (7,) or (H, 7) with H >= 1, got {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError(f"{name} contains NaN or inf")
    return q


def primitive_sdf(primitive: Cuboid | Cylinder, point) -> float:
    """Signed distance (m, negative inside) from a 3-D point to a cuboid or a cylinder."""
    if not isinstance(primitive, (Cuboid, Cylinder)):
        raise ValueError(f"volumes must be Cuboid or Cylinder, got {type(primitive).__name__}")
    return primitive.sdf(point)


def orientation_error_deg(rot_a: np.ndarray, rot_b: np.ndarray) -> np.ndarray:
    """Angle (deg, in [0, 180]) of rot_a · rot_bᵀ for (..., 3, 3) rotations.

    θ = atan2(‖vee(R − Rᵀ)‖ / 2, (tr R − 1) / 2): accurate near 0 and π, and the same for a quaternion
    and its negative (rotation matrices have no double cover).
    """
    r = rot_a @ np.swapaxes(rot_b, -1, -2)
    vee = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    cos = (np.trace(r, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arctan2(np.linalg.norm(vee, axis=-1) / 2, cos))


def _target_matrix(target_pose) -> np.ndarray:
    """(4, 4) homogeneous matrix, or (position (3,), quaternion wxyz (4,)) → (4, 4) float64."""
    if isinstance(target_pose, (tuple, list)) and len(target_pose) == 2:
        pos = np.asarray(torch.as_tensor(target_pose[0]).cpu(), dtype=np.float64).reshape(-1)
        quat = np.asarray(torch.as_tensor(target_pose[1]).cpu(), dtype=np.float64).reshape(-1)
        if pos.shape != (3,) or quat.shape != (4,):
            raise ValueError(f"target (position, quaternion) needs shapes (3,), (4,), got {pos.shape}, {quat.shape}")
        if not (np.isfinite(pos).all() and np.isfinite(quat).all()) or np.linalg.norm(quat) < 1e-12:
            raise ValueError("target position / quaternion must be finite and the quaternion non-zero")
        mat = np.eye(4)
        mat[:3, :3], mat[:3, 3] = quat_wxyz_to_matrix(quat), pos
        return mat
    mat = np.asarray(torch.as_tensor(target_pose).cpu(), dtype=np.float64)
    if mat.shape != (4, 4) or not np.isfinite(mat).all():
        raise ValueError(f"target_pose must be a finite (4, 4) matrix or (position, quaternion), got {mat.shape}")
    if not np.allclose(mat[:3, :3] @ mat[:3, :3].T, np.eye(3), atol=1e-4) or not np.allclose(mat[3], [0, 0, 0, 1]):
        raise ValueError("target_pose is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return mat


def _interpolate_segments(q: np.ndarray, resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """Configurations strictly inside each segment (max joint step ≤ resolution) and their segment index."""
    steps = np.ceil(np.abs(np.diff(q, axis=0)).max(axis=1) / resolution).astype(int)
    configs, owner = [], []
    for h, n in enumerate(steps):
        if n > 1:
            t = np.arange(1, n)[:, None] / n
            configs.append(q[h] + t * (q[h + 1] - q[h]))
            owner.append(np.full(n - 1, h))
    if not configs:
        return np.zeros((0, 7)), np.zeros(0, dtype=int)
    return np.concatenate(configs), np.concatenate(owner)


class BulletVerifier:
    """pybullet collision verifier of Franka trajectories against a static primitive scene.

    >>> with BulletVerifier() as v:
    ...     v.set_scene([Cuboid([0.5, 0, 0.2], [0.1, 0.1, 0.4])])
    ...     info = v.evaluate(trajectory, target_pose)
    """

    def __init__(self, obstacles: Sequence[Cuboid | Cylinder] | Primitives = ()):
        import pybullet

        self._p = pybullet
        self._client = pybullet.connect(pybullet.DIRECT)
        self._obstacles: list[Cuboid | Cylinder] = []
        self._bodies: list[tuple[tuple, int]] = []  # (shape key, body id), aligned with self._obstacles
        self._load_world()
        self.set_scene(obstacles)

    # ------------------------------------------------------------------ lifetime
    def _load_world(self) -> None:
        p, c = self._p, self._client
        p.resetSimulation(physicsClientId=c)
        self._robot = p.loadURDF(str(URDF_PATH), useFixedBase=True, flags=p.URDF_USE_SELF_COLLISION,
                                 physicsClientId=c)
        for j in _FINGER_JOINTS:
            p.resetJointState(self._robot, j, FINGER_OPENING, physicsClientId=c)
        self._created = 0

    def close(self) -> None:
        """Disconnect the pybullet client (idempotent)."""
        if getattr(self, "_client", None) is not None:
            try:
                self._p.disconnect(physicsClientId=self._client)
            except Exception:  # noqa: BLE001  (already gone at interpreter shutdown)
                pass
            self._client = None

    def __enter__(self) -> "BulletVerifier":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        self.close()

    def _require_open(self) -> None:
        if self._client is None:
            raise ValueError("this BulletVerifier is closed")

    @property
    def client_id(self) -> int:
        """The pybullet physics client of this verifier (for read-only use, e.g. rendering)."""
        self._require_open()
        return self._client

    @property
    def robot_id(self) -> int:
        return self._robot

    # ------------------------------------------------------------------ scene
    @property
    def obstacles(self) -> list[Cuboid | Cylinder]:
        """The current scene's non-zero-volume primitives, in the order given."""
        return list(self._obstacles)

    @property
    def body_ids(self) -> list[int]:
        """pybullet body ids of the current obstacles (aligned with :attr:`obstacles`)."""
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
        self._require_open()
        if isinstance(obstacles, Primitives):
            if obstacles.batch_ndim != 0:
                raise ValueError(f"set_scene needs one scene, got Primitives of batch shape "
                                 f"{tuple(obstacles.batch_shape)}; index the batch first")
            obstacles = obstacles.to_obstacles()
        bad = [type(o).__name__ for o in obstacles if not isinstance(o, (Cuboid, Cylinder))]
        if bad:
            raise ValueError(f"obstacles must be Cuboid or Cylinder, got {sorted(set(bad))}")
        new = [o for o in obstacles if not o.is_zero_volume]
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
    def _set_q(self, q: np.ndarray) -> None:
        self._p.resetJointStatesMultiDof(self._robot, _ARM_JOINTS, [[x] for x in q.tolist()],
                                         physicsClientId=self._client)

    def _contacts(self, q: np.ndarray) -> tuple[float, bool, set[tuple[int, int]]]:
        """(max scene penetration depth m, any scene penetration, raw self-contact link pairs) at q."""
        p, c = self._p, self._client
        self._set_q(q)
        p.performCollisionDetection(physicsClientId=c)
        depth, hit, self_pairs = 0.0, False, set()
        for pt in p.getContactPoints(bodyA=self._robot, physicsClientId=c):
            dist = pt[8]
            if dist >= 0:
                continue
            if pt[2] == self._robot:
                self_pairs.add((min(pt[3], pt[4]), max(pt[3], pt[4])))
            elif pt[3] != _BASE_LINK:
                hit, depth = True, max(depth, -dist)
        return depth, hit, self_pairs

    @staticmethod
    def _filter_self(pairs: set[tuple[int, int]]) -> set[tuple[int, int]]:
        return {(a, b) for a, b in pairs
                if b - a > 1 and (a, b) != (_LINK7, _HAND) and b <= _MAX_ARM_LINK}

    def _link_name(self, index: int) -> str:
        if index == _BASE_LINK:
            return self._p.getBodyInfo(self._robot, physicsClientId=self._client)[0].decode()
        return self._p.getJointInfo(self._robot, index, physicsClientId=self._client)[12].decode()

    def self_contact_pairs(self, q, filtered: bool = True) -> set[tuple[str, str]]:
        """Link-name pairs in penetrating self contact at one configuration (7,), before or after the filter."""
        self._require_open()
        qs = _as_configs(q)
        if qs.shape[0] != 1:
            raise ValueError(f"self_contact_pairs takes one configuration (7,), got {qs.shape[0]}")
        pairs = self._contacts(qs[0])[2]
        if filtered:
            pairs = self._filter_self(pairs)
        return {(self._link_name(a), self._link_name(b)) for a, b in sorted(pairs)}

    def _flags(self, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(scene collision (N,), self collision (N,), depth (N,)) for configurations (N, 7)."""
        scene = np.zeros(len(qs), dtype=bool)
        selfc = np.zeros(len(qs), dtype=bool)
        depth = np.zeros(len(qs))
        for i, q in enumerate(qs):
            depth[i], scene[i], pairs = self._contacts(q)
            selfc[i] = bool(self._filter_self(pairs))
        return scene, selfc, depth

    def scene_collision(self, q) -> bool:
        """True if any configuration of q (7,) / (H, 7) penetrates an obstacle (base link excluded)."""
        self._require_open()
        return any(self._contacts(x)[1] for x in _as_configs(q))

    def self_collision(self, q) -> bool:
        """True if any configuration of q (7,) / (H, 7) has a filtered penetrating self contact."""
        self._require_open()
        return any(self._filter_self(self._contacts(x)[2]) for x in _as_configs(q))

    def collision_depth(self, q) -> float:
        """Max robot–obstacle penetration depth (m) over the configurations of q; 0 if none."""
        self._require_open()
        return max(self._contacts(x)[0] for x in _as_configs(q))

    def min_clearance(self, q, cap: float = 1.0) -> float:
        """Min signed distance (m) robot (base excluded) ↔ obstacles over configurations, capped at ``cap``."""
        self._require_open()
        if not cap > 0:
            raise ValueError(f"clearance cap must be > 0, got {cap}")
        p, c = self._p, self._client
        best = float(cap)
        for x in _as_configs(q):
            self._set_q(x)
            for body in self.body_ids:
                # only pairs nearer than the best so far can lower it: bullet prunes the rest by AABB
                for pt in p.getClosestPoints(self._robot, body, max(best, 0.0), physicsClientId=c):
                    if pt[3] != _BASE_LINK:
                        best = min(best, pt[8])
        return best

    # ------------------------------------------------------------------ trajectories
    def check_trajectory(self, traj, resolution: float | None = None) -> TrajectoryCheck:
        """Per-waypoint flags of traj (H, 7); with ``resolution`` (rad) also the interpolated segments."""
        self._require_open()
        q = _as_configs(traj, "traj")
        scene, selfc, depth = self._flags(q)
        limits = ~within_limits(torch.as_tensor(q)).numpy()
        if resolution is None:
            return TrajectoryCheck(scene, selfc, limits, depth)
        if not (np.isfinite(resolution) and resolution > 0):
            raise ValueError(f"resolution must be a positive number of radians, got {resolution}")
        inner, owner = _interpolate_segments(q, float(resolution))
        s_scene, s_self, s_depth = self._flags(inner)
        n_seg = len(q) - 1
        seg_scene, seg_self, seg_depth = np.zeros(n_seg, bool), np.zeros(n_seg, bool), np.zeros(n_seg)
        np.logical_or.at(seg_scene, owner, s_scene)
        np.logical_or.at(seg_self, owner, s_self)
        np.maximum.at(seg_depth, owner, s_depth)
        return TrajectoryCheck(scene, selfc, limits, depth, float(resolution), seg_scene, seg_self, seg_depth)

    def evaluate(self, traj, target_pose, target_volume: Cuboid | Cylinder | None = None,
                 negative_volumes: Sequence[Cuboid | Cylinder] = (), *, resolution: float | None = None,
                 dt: float = 0.08, clearance_cap: float = 1.0) -> dict[str, np.generic]:
        """Score a trajectory (H, 7) against a target pose of ``right_gripper`` (benchmark spec §6.3).

        Returns numpy scalars: ``success`` (position < 1 cm AND orientation < 15° AND region check AND no
        physical violation), ``success_robometrics`` (position < 1 cm AND no physical violation),
        ``collision``, ``self_collision``, ``joint_limit_violation``, ``physical_violation``,
        ``collision_depth`` (m), ``min_clearance`` (m, over waypoints and, with ``resolution``, the
        interpolated configurations), ``position_error`` (m), ``orientation_error`` (deg, [0, 180]),
        ``in_target_volume`` (True without a target volume), ``in_negative_volume`` (final position inside a
        negative volume that does not itself contain the target position), ``ee_path_length`` (m, Σ‖Δp‖),
        ``orientation_path_length`` (deg, Σ angle between consecutive orientations), ``joint_sparc`` and
        ``ee_sparc`` (SPARC of ‖Δq‖/dt and ‖Δp‖/dt at fs = 1/dt), ``num_waypoints``.
        """
        self._require_open()
        q = _as_configs(traj, "traj")
        target = _target_matrix(target_pose)
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be > 0 seconds, got {dt}")
        volumes = [] if target_volume is None else [target_volume]
        for v in [*volumes, *negative_volumes]:
            if not isinstance(v, (Cuboid, Cylinder)):
                raise ValueError(f"target / negative volumes must be Cuboid or Cylinder, got {type(v).__name__}")
        check = self.check_trajectory(q, resolution)
        clearance_configs = q if resolution is None else np.concatenate([q, _interpolate_segments(q, resolution)[0]])
        poses = fk(torch.as_tensor(q)).numpy()
        pos, rot = poses[:, :3, 3], poses[:, :3, :3]
        position_error = float(np.linalg.norm(pos[-1] - target[:3, 3]))
        orientation_error = float(orientation_error_deg(rot[-1], target[:3, :3]))
        in_target = target_volume is None or primitive_sdf(target_volume, pos[-1]) <= 0
        in_negative = any(primitive_sdf(v, pos[-1]) <= 0 for v in negative_volumes
                          if primitive_sdf(v, target[:3, 3]) > 0)
        violation = check.physical_violation
        close = position_error < 0.01
        joint_speed = np.linalg.norm(np.diff(q, axis=0), axis=1) / dt
        ee_steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        rot_steps = orientation_error_deg(rot[1:], rot[:-1]) if len(q) > 1 else np.zeros(0)
        return {
            "success": np.bool_(close and orientation_error < 15.0 and in_target and not in_negative
                                and not violation),
            "success_robometrics": np.bool_(close and not violation),
            "collision": np.bool_(check.in_collision),
            "self_collision": np.bool_(check.in_self_collision),
            "joint_limit_violation": np.bool_(check.violates_joint_limits),
            "physical_violation": np.bool_(violation),
            "collision_depth": np.float64(check.max_collision_depth),
            "min_clearance": np.float64(self.min_clearance(clearance_configs, clearance_cap)),
            "position_error": np.float64(position_error),
            "orientation_error": np.float64(orientation_error),
            "in_target_volume": np.bool_(in_target),
            "in_negative_volume": np.bool_(in_negative),
            "ee_path_length": np.float64(ee_steps.sum()),
            "orientation_path_length": np.float64(rot_steps.sum()),
            "joint_sparc": np.float64(sparc(joint_speed, 1.0 / dt)),
            "ee_sparc": np.float64(sparc(ee_steps / dt, 1.0 / dt)),
            "num_waypoints": np.int64(len(q)),
        }
