"""MπNets' validity rule: THE one place that decides whether a Franka configuration or trajectory is valid.

:class:`BulletVerifier` states the rule of MπNets' evaluator (benchmark spec §6.2–§6.3, ``mpinets/metrics.py``)
and nothing else in the project decides validity. Per configuration q:

* **scene collision** ⇔ the low-detail bullet Franka (pybullet_data ``panda.urdf``, one hull per link) AND the
  high-detail one (:mod:`raft_gym.robot.hd_model`, a convex decomposition) both penetrate an obstacle (only
  penetration counts; the fixed base never touches static primitives) — :class:`raft_gym.scene.bullet_world.BulletWorld`;
* **self collision** ⇔ high-detail bullet self contacts (the §6.2 link filter) OR the 56-sphere checker of
  §7.2 (:func:`raft_gym.robot.spheres.self_collision`: same or adjacent links skipped, collision iff
  ‖c_i − c_j‖ < r_i + r_j);
* **joint-limit violation** ⇔ outside the published limits ± 1e−5 (:func:`raft_gym.robot.within_limits`).

A trajectory has a physical violation if any stored waypoint has one of the three. **success** = position
error < 1 cm AND orientation error < 15° AND the region check (final position inside the target volume, not
inside a negative volume that does not itself contain the target position) AND no physical violation — at
the stored waypoints, as MπNets scores. **success_dense** adds the same rule between waypoints: the motion
between consecutive waypoints is the straight joint-space segment (what a position controller tracking the
waypoints does), checked at every ``DENSE_RESOLUTION`` rad of the largest joint step (0.01 rad moves no point
of the arm more than ≈ 1 cm, the robot's reach times the step, and is 5× finer than the 3° MπNets' own
expert smoothing checks at).

MπNets' *generator* is stricter than its evaluator: a sampled start / goal and every expert waypoint has no
low-detail bullet contact at all (scene or filtered self), and no sphere self collision (spec §2.2, §3.1).
:meth:`BulletVerifier.generator_valid` is that rule AND the evaluator's (so nothing generated is invalid
under the rule it is judged by); :attr:`TrajectoryCheck.generator_violation` is its trajectory form.

Cheap checks come first with early exit: limits (vectorised), the spheres (a compiled float64 pass,
:func:`raft_gym.geometry.sphere_kernel.self_collision`, with the torch pass of
:func:`raft_gym.robot.spheres.self_collision` deciding every configuration whose gap is within 2e-5 m of 0:
the same verdicts), the low-detail model, and the high-detail model only where it can change the answer (it
is needed for self contacts unless the spheres already flag one, and for the scene only where the low-detail
model penetrates; the generator's rule never needs it after a low-detail contact). Self contacts alone are
asked of a second high-detail world that holds no obstacles: the same robot–robot pairs (no mismatch on 52,051
configurations of the global expert's pybullet bands) at a fifth of the cost in cluttered scenes (0.024 vs
0.110 ms a configuration), since bullet then has no robot–obstacle pairs to test.
``collision_depth`` is the high-detail penetration depth where a configuration is in scene collision (the
evaluator's depth); ``min_clearance`` the low-detail ``getClosestPoints`` distance (bullet's 1 mm hull margin
makes it ≈ the true gap − 1 mm).

``collision`` counts robot–scene collisions only (MπNets' env-collision also counted filtered bullet self
contacts; physical violation and success are the same either way). Lula's fabric collision test, the third
AND-term of the evaluator when Isaac Sim is importable, is not available (spec §6.2: without it the
evaluator uses the two bullet checks, as here).
"""
from __future__ import annotations

import hashlib
from typing import Sequence

import numpy as np
import torch

from raft_gym.geometry.sphere_kernel import self_collision as screened_self_collision
from raft_gym.metrics import sparc
from raft_gym.robot import URDF_PATH, fk, within_limits
from raft_gym.robot.hd_model import require_hd_model
from raft_gym.robot.spheres import SELF_SPHERES_PATH
from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives
from raft_gym.scene.bullet_world import BulletWorld, scene_obstacles
from raft_gym.sim.verdicts import ConfigFlags, TrajectoryCheck, as_configs, target_matrix
from raft_gym.validate import check_positive

__all__ = ["BulletVerifier", "DENSE_RESOLUTION", "RULE_NAME", "rule_fingerprint", "primitive_sdf",
           "orientation_error_deg", "interpolate_segments"]

DENSE_RESOLUTION = 0.01  # rad: max joint step of the dense check between waypoints
RULE_NAME = "mpinets-evaluator"  # recorded with every split built under this rule


def rule_fingerprint() -> str:
    """16 hex digits identifying the rule's geometry: the high-detail model's manifest and the self spheres.
    Split builds key their work logs and records by it, so nothing judged under other geometry is reused."""
    digest = hashlib.sha256(RULE_NAME.encode())
    for path in (require_hd_model().with_name("manifest.json"), SELF_SPHERES_PATH):
        digest.update(path.read_bytes())
    return digest.hexdigest()[:16]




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



def interpolate_segments(q: np.ndarray, resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """Configurations strictly inside each segment of q (H, 7) (max joint step ≤ resolution) and their segment
    index h (the segment q[h] → q[h + 1])."""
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
    """MπNets' validity rule (module docstring) for Franka configurations and trajectories in one scene.

    Holds two pybullet worlds (low- and high-detail Franka; each gets the scene when a query first needs it)
    and an obstacle-free high-detail world for self contacts. A missing or corrupt
    high-detail model raises :class:`raft_gym.robot.hd_model.HighDetailModelError` (one line saying how to
    rebuild it).

    >>> with BulletVerifier() as v:
    ...     v.set_scene([Cuboid([0.5, 0, 0.2], [0.1, 0.1, 0.4])])
    ...     info = v.evaluate(trajectory, target_pose)
    """

    def __init__(self, obstacles: Sequence[Cuboid | Cylinder] | Primitives = ()):
        hd_urdf = require_hd_model()
        self._worlds = {"low": BulletWorld(URDF_PATH), "high": BulletWorld(hd_urdf)}
        self._high_self = BulletWorld(hd_urdf)   # never given a scene: self contacts only (module docstring)
        self._open = True
        self.set_scene(obstacles)

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Disconnect the pybullet clients (idempotent)."""
        for world in [*getattr(self, "_worlds", {}).values(), getattr(self, "_high_self", None)]:
            if world is not None:
                world.close()
        self._open = False

    def __enter__(self) -> "BulletVerifier":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        self.close()

    def _require_open(self) -> None:
        if not self._open:
            raise ValueError("this BulletVerifier is closed")

    @property
    def client_id(self) -> int:
        """The low-detail world's pybullet client (for read-only use, e.g. rendering), holding the current
        scene — read it again after :meth:`set_scene` (the scene is built into the world on that read)."""
        self._require_open()
        return self._low.client

    @property
    def robot_id(self) -> int:
        """The low-detail robot's body id in :attr:`client_id`."""
        return self._low.robot

    # ------------------------------------------------------------------ scene
    @property
    def obstacles(self) -> list[Cuboid | Cylinder]:
        """The current scene's non-zero-volume primitives, in the order given."""
        return list(self._scene)

    @property
    def body_ids(self) -> list[int]:
        """pybullet body ids of the current obstacles in :attr:`client_id` (aligned with :attr:`obstacles`)."""
        return self._low.body_ids

    def set_scene(self, obstacles: Sequence[Cuboid | Cylinder] | Primitives) -> None:
        """Replace the scene of both worlds. Zero-volume primitives are skipped. The obstacles are checked now
        and built into a world when a query first needs that world (the generator's rule never asks the
        high-detail scene, and a trajectory without a low-detail contact does not either)."""
        self._require_open()
        self._scene, self._stale = scene_obstacles(obstacles), set(self._worlds)

    def _world(self, name: str) -> BulletWorld:
        """The "low" / "high" detail world, holding the current scene."""
        self._require_open()
        world = self._worlds[name]
        if name in self._stale:
            world.set_scene(self._scene)
            self._stale.discard(name)
        return world

    @property
    def _low(self) -> BulletWorld:
        return self._world("low")

    @property
    def _high(self) -> BulletWorld:
        return self._world("high")

    # ------------------------------------------------------------------ per-configuration rule
    def config_flags(self, q, early_exit: bool = False, generator: bool = False) -> ConfigFlags:
        """The rule's verdicts for configurations q (7,) / (N, 7) (:class:`ConfigFlags`).

        With ``early_exit`` the pass stops at a violation of the rule (with ``generator``: the generator's
        rule), cheapest checks first — limits and spheres over all configurations, then bullet one by one —
        so only "some configuration violates" is exact; the flags are partial (``all_valid`` uses this).
        """
        self._require_open()
        qs = as_configs(q)
        n = len(qs)
        limits = ~within_limits(torch.as_tensor(qs)).numpy()
        spheres = screened_self_collision(qs)
        scene, selfc, low = np.zeros(n, bool), spheres.copy(), np.zeros(n, bool)
        depth = np.zeros(n)
        if early_exit and (limits.any() or spheres.any()):
            first = int(np.flatnonzero(limits | spheres)[0])
            keep = np.arange(n) <= first
            return ConfigFlags(scene, selfc & keep, limits & keep, depth, low)
        low_world = self._low
        for i, x in enumerate(qs):
            _, low_hit, low_self = low_world.contacts(x)
            low[i] = low_hit or bool(low_self)
            if early_exit and generator and low[i]:
                break
            if low_hit:
                high_depth, high_hit, high_self = self._high.contacts(x)
                scene[i] = high_hit
                depth[i] = high_depth if high_hit else 0.0
                selfc[i] = spheres[i] or bool(high_self)
            elif not spheres[i]:
                selfc[i] = bool(self._high_self.contacts(x)[2])
            if early_exit and (scene[i] or selfc[i]):
                break
        return ConfigFlags(scene, selfc, limits, depth, low)

    def valid(self, q, generator: bool = False) -> np.ndarray:
        """(N,) bool: configuration n of q (7,) / (N, 7) is valid under the rule (or the generator's rule)."""
        if generator:
            return ~self._generator_violation(q)
        return ~self.config_flags(q).violation

    def _generator_violation(self, q, self_clear=None) -> np.ndarray:
        """(N,) bool: the generator's rule rejects configuration n — ``violation | low_contact`` of
        :meth:`config_flags`, without the checks that cannot change it: no bullet after a limit or sphere
        violation, and no high-detail model after a low-detail contact (then only its self contacts could
        matter, and the configuration is rejected already). Where ``self_clear`` (N,) is True the caller
        vouches that the high-detail model has no self contact, and it is not asked."""
        self._require_open()
        qs = as_configs(q)
        bad = ~within_limits(torch.as_tensor(qs)).numpy() | screened_self_collision(qs)
        ask_self = np.ones(len(qs), bool) if self_clear is None else ~np.asarray(self_clear, bool)
        if ask_self.shape != bad.shape:
            raise ValueError(f"self_clear must have one entry per configuration ({len(qs)}), got {ask_self.shape}")
        low_world = self._low if (~bad).any() else None
        for i in np.flatnonzero(~bad):
            _, low_hit, low_self = low_world.contacts(qs[i])
            bad[i] = low_hit or bool(low_self) or (ask_self[i] and bool(self._high_self.contacts(qs[i])[2]))
        return bad

    def all_valid(self, q, generator: bool = False) -> bool:
        """Every configuration of q is valid (stops at the first that is not)."""
        flags = self.config_flags(q, early_exit=True, generator=generator)
        bad = flags.violation | flags.low_contact if generator else flags.violation
        return not bad.any()

    def generator_valid(self, q, self_clear=None) -> np.ndarray:
        """(N,) bool: valid under the evaluator's rule AND free of any low-detail bullet contact (spec §2.2).

        ``self_clear`` (N,) bool array (also for one configuration), optional: True where the caller vouches
        that the high-detail model has no self contact, so that query is skipped there — the global expert's
        checker passes it where MπNets' self spheres are far apart
        (:data:`raft_gym.experts.config_checker.VOUCHED_SELF_GAP`)."""
        return ~self._generator_violation(q, self_clear)

    def scene_collision(self, q) -> bool:
        """True if any configuration of q (7,) / (H, 7) is in scene collision under the rule."""
        return bool(self.config_flags(q).scene.any())

    def self_collision(self, q) -> bool:
        """True if any configuration of q (7,) / (H, 7) self-collides under the rule."""
        return bool(self.config_flags(q).self.any())

    def collision_depth(self, q) -> float:
        """Max high-detail penetration depth (m) over the configurations of q in scene collision; 0 if none."""
        return float(self.config_flags(q).depth.max(initial=0.0))

    def self_contact_pairs(self, q, model: str = "low") -> set[tuple[str, str]]:
        """Link-name pairs in filtered penetrating self contact of the ``"low"`` / ``"high"`` detail model at
        one configuration (7,)."""
        self._require_open()
        qs = as_configs(q)
        if qs.shape[0] != 1:
            raise ValueError(f"self_contact_pairs takes one configuration (7,), got {qs.shape[0]}")
        if model not in ("low", "high"):
            raise ValueError(f"model must be 'low' or 'high', got {model!r}")
        world = self._low if model == "low" else self._high
        return {(world.link_name(a), world.link_name(b)) for a, b in sorted(world.contacts(qs[0])[2])}

    def min_clearance(self, q, cap: float = 1.0) -> float:
        """Min signed distance (m) robot (base excluded) ↔ obstacles over configurations, capped at ``cap``
        (low-detail model)."""
        self._require_open()
        if not cap > 0:
            raise ValueError(f"clearance cap must be > 0, got {cap}")
        return self._low.min_clearance(as_configs(q), float(cap))

    # ------------------------------------------------------------------ trajectories
    def check_trajectory(self, traj, resolution: float | None = None) -> TrajectoryCheck:
        """Per-waypoint verdicts of traj (H, 7); with ``resolution`` (rad) also the interpolated segments."""
        q = as_configs(traj, "traj")
        w = self.config_flags(q)
        if resolution is None:
            return TrajectoryCheck(w.scene, w.self, w.limits, w.depth, w.low_contact)
        inner, owner = interpolate_segments(q, check_positive("resolution", resolution))
        s = self.config_flags(inner)
        n_seg = len(q) - 1
        seg_scene, seg_self, seg_low, seg_depth = (np.zeros(n_seg, bool), np.zeros(n_seg, bool),
                                                   np.zeros(n_seg, bool), np.zeros(n_seg))
        np.logical_or.at(seg_scene, owner, s.scene)
        np.logical_or.at(seg_self, owner, s.self)
        np.logical_or.at(seg_low, owner, s.low_contact)
        np.maximum.at(seg_depth, owner, s.depth)
        return TrajectoryCheck(w.scene, w.self, w.limits, w.depth, w.low_contact, float(resolution),
                               seg_scene, seg_self, seg_depth, seg_low)

    def dense_valid(self, traj, resolution: float = DENSE_RESOLUTION) -> bool:
        """No rule violation at the waypoints of traj (H, 7) nor between them at ``resolution`` (early exit)."""
        q = as_configs(traj, "traj")
        inner, _ = interpolate_segments(q, check_positive("resolution", resolution))
        return self.all_valid(q) and (len(inner) == 0 or self.all_valid(inner))

    def evaluate(self, traj, target_pose, target_volume: Cuboid | Cylinder | None = None,
                 negative_volumes: Sequence[Cuboid | Cylinder] = (), *,
                 dense_resolution: float = DENSE_RESOLUTION, dt: float = 0.08,
                 clearance_cap: float = 1.0) -> dict[str, np.generic]:
        """Score a trajectory (H, 7) against a target pose of ``right_gripper`` (benchmark spec §6.3).

        Returns numpy scalars: ``success`` (position < 1 cm AND orientation < 15° AND region check AND no
        physical violation at the waypoints), ``success_dense`` (``success`` AND no violation between the
        waypoints at ``dense_resolution`` rad), ``success_robometrics`` (position < 1 cm AND no physical
        violation), ``collision``, ``self_collision``, ``joint_limit_violation``, ``physical_violation``,
        ``collision_depth`` (m), ``min_clearance`` (m, over the waypoints), ``position_error`` (m),
        ``orientation_error`` (deg, [0, 180]), ``in_target_volume`` (True without a target volume),
        ``in_negative_volume`` (final position inside a negative volume that does not itself contain the
        target position), ``ee_path_length`` (m, Σ‖Δp‖), ``orientation_path_length`` (deg, Σ angle between
        consecutive orientations), ``joint_sparc`` and ``ee_sparc`` (SPARC of ‖Δq‖/dt and ‖Δp‖/dt at
        fs = 1/dt), ``num_waypoints``.
        """
        self._require_open()
        q = as_configs(traj, "traj")
        target = target_matrix(target_pose)
        check_positive("dense_resolution", dense_resolution)
        check_positive("dt", dt)
        volumes = [] if target_volume is None else [target_volume]
        for v in [*volumes, *negative_volumes]:
            if not isinstance(v, (Cuboid, Cylinder)):
                raise ValueError(f"target / negative volumes must be Cuboid or Cylinder, got {type(v).__name__}")
        check = self.check_trajectory(q)
        poses = fk(torch.as_tensor(q)).numpy()
        pos, rot = poses[:, :3, 3], poses[:, :3, :3]
        position_error = float(np.linalg.norm(pos[-1] - target[:3, 3]))
        orientation_error = float(orientation_error_deg(rot[-1], target[:3, :3]))
        in_target = target_volume is None or primitive_sdf(target_volume, pos[-1]) <= 0
        in_negative = any(primitive_sdf(v, pos[-1]) <= 0 for v in negative_volumes
                          if primitive_sdf(v, target[:3, 3]) > 0)
        violation = check.physical_violation
        close = position_error < 0.01
        success = close and orientation_error < 15.0 and in_target and not in_negative and not violation
        inner, _ = interpolate_segments(q, dense_resolution)
        dense = success and (len(inner) == 0 or self.all_valid(inner))
        joint_speed = np.linalg.norm(np.diff(q, axis=0), axis=1) / dt
        ee_steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        rot_steps = orientation_error_deg(rot[1:], rot[:-1]) if len(q) > 1 else np.zeros(0)
        return {
            "success": np.bool_(success),
            "success_dense": np.bool_(dense),
            "success_robometrics": np.bool_(close and not violation),
            "collision": np.bool_(check.in_collision),
            "self_collision": np.bool_(check.in_self_collision),
            "joint_limit_violation": np.bool_(check.violates_joint_limits),
            "physical_violation": np.bool_(violation),
            "collision_depth": np.float64(check.max_collision_depth),
            "min_clearance": np.float64(self.min_clearance(q, clearance_cap)),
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
