"""A reactive joint-space controller that tracks a task-space path, batched in torch (hybrid expert, spec §3.2).

This is an **open re-implementation in the spirit of** geometric fabrics / RMPflow, *not* NVIDIA Lula (whose
fabrics are closed Isaac Sim code). It resolves a few task-space "policies" (desired acceleration a_i and
metric M_i of a task map x_i(q) with Jacobian J_i) into one joint acceleration, as RMPflow does:

    q̈ = (Σ_i J_iᵀ M_i J_i + λ I)⁻¹ (Σ_i J_iᵀ M_i a_i + λ a_reg)            (curvature terms J̇q̇ dropped)

* **attractor** (x = right_gripper pose, J the geometric Jacobian): a velocity reference towards the target,
  ẋ_ref = e · min(k, v_max / ‖e‖) per part (position e_p = p* − p, orientation e_r = log(R* Rᵀ)), tracked as
  a = c (ẋ_ref − ẋ) with c = 4k (critically damped near the target); metric diag(w_p I, w_r I), raised by
  ``goal_boost`` · exp(−‖e_p‖ / ``goal_radius``) on the final target so that it wins against repulsion there;
* **obstacle repulsion**, one 1-D task per collision sphere: x_i = d_i(q) − m with d_i = sdf(c_i(q)) − r_i and
  a safety margin m = ``scene_margin`` (the spheres follow the meshes only to ≈ 1 cm), J_i = ∇sdf(c_i)ᵀ ∂c_i/∂q
  (central differences of the scene SDF at the centre, the sphere's geometric Jacobian),
  a_i = k_rep exp(−x_i / ℓ) − c_rep ẋ_i, metric w_rep (1 − x_i / d_inf)₊² / max(x_i, d_floor);
* **self-collision repulsion**, the same law on the ``self_pairs`` closest non-adjacent sphere pairs
  (x = ‖c_i − c_j‖ − r_i − r_j, J = n̂ᵀ (∂c_i/∂q − ∂c_j/∂q));
* **joint-limit barrier**, the same law on x = q_j − lo_j and hi_j − q_j (real limits shrunk by ``limit_margin``);
* **posture and damping** (the λ term): a_reg = k_post (q_neutral − q) − c_reg q̇ (Lula's fabrics have such a
  configuration-space attractor too; it acts mostly in the attractor's null space).

q̈ is scaled down uniformly to the acceleration limits, then Euler steps of ``dt`` (q += dt q̇, q̇ += dt q̈, as
upstream), q̇ scaled to ``speed_fraction`` of the velocity limits, q clamped inside the real limits.

Tracking (upstream's schedule, spec §3.2 and quirk 11.9): the target is the first waypoint after the current one
that is farther than ``lookahead`` from the gripper (a waypoint is also passed after ``waypoint_timeout`` s on
it); on the last waypoint the controller runs until the gripper is within ``goal_tolerance`` m and
``orientation_tolerance`` rad of it and the joints have slowed below ``settle_speed`` rad/s, or
``final_timeout`` s have passed. A problem also ends, not reached, when it stalls before the last waypoint: the
waypoint nearest the gripper (its progress along the path, a running maximum) has not advanced in
``stall_timeout`` s (0 turns this off). A stuck arm otherwise runs to ``max_duration`` (30 s of control) while the
look-ahead target moves on by timeouts. Measured with ``benchmarks/bench_experts.py --hybrid-only --seed 300
--per-type 6`` (72 tuning problems, never a split's; commit d56564c, the shared 2-core dev machine, two runs at
once): 35 solved in 148 s of expert wall time with the stall rule, 36 in 309 s with ``--controller
'{"stall_timeout": 0}'`` (the one lost is a cubby problem; tabletop 81 → 15 s, cubby 110 → 24 s, dresser 97 → 87 s,
whose time is mostly task-space planning). Every problem of a batch runs at once; finished
ones are frozen. Deterministic: no random numbers.

Default gains: tuned on 84 sampled problems (seeds 100–102 and 200–203 of every family and type; never the
bench's seeds 0–1) for the hybrid expert's solve rate under the validity rule of that time (one low-detail
bullet Franka, our own sphere fit), 61 % → 90 %; under MπNets' rule they solve 35 of the 72 problems above: stronger and wider repulsion
(k_rep 2 → 10, ℓ 0.01 → 0.02, w_rep 0.01 → 0.05, d_inf 0.05 → 0.1), a 2 cm scene margin (pybullet contacts
at positive sphere clearance were the commonest failure) and a 5× stronger posture / damping term λ (stalls at
joint limits were the next). docs/RESULTS.md has the sweep.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from raft_gym.geometry.sdf import PreparedScene, prepare_scene, scene_sdf
from raft_gym.robot import ACCELERATION_LIMITS, FINGER_OPENING, JOINT_LIMITS, RIGHT_GRIPPER_FROM_LINK8, VELOCITY_LIMITS
from raft_gym.robot import NEUTRAL, check_q
from raft_gym.robot.franka import joint_table
from raft_gym.robot.spheres import SphereModel, load_self_collision_spheres
from raft_gym.scene.primitives import Primitives

__all__ = ["FabricController", "TrackingResult", "pose_twist_error"]

_FD_STEP = 1e-3  # m, central differences of the scene SDF
_FAR = 10.0  # m, clearance reported where a scene has no primitive


def pose_twist_error(pose: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(..., 6) error (p* − p; log(R* Rᵀ)) in the base frame between (..., 4, 4) poses."""
    rel = target[..., :3, :3] @ pose[..., :3, :3].transpose(-1, -2)
    skew = rel - rel.transpose(-1, -2)
    w = 0.5 * torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1)  # sin θ · axis
    sin = w.norm(dim=-1, keepdim=True)
    cos = 0.5 * (rel.diagonal(dim1=-2, dim2=-1).sum(-1, keepdim=True) - 1)
    theta = torch.atan2(sin, cos)
    scale = torch.where(sin > 1e-9, theta / sin.clamp_min(1e-9), torch.ones_like(sin))
    axis_pi = torch.where(theta > math.pi - 1e-3, _axis_at_pi(rel), torch.zeros_like(w))  # sin θ ≈ 0 at θ = π
    return torch.cat([target[..., :3, 3] - pose[..., :3, 3], torch.where(sin > 1e-6, scale * w, axis_pi)], -1)


def _axis_at_pi(rel: torch.Tensor) -> torch.Tensor:
    """π · axis of a rotation by π: the column of (R + I)/2 of largest norm, normalised."""
    m = 0.5 * (rel + torch.eye(3, dtype=rel.dtype, device=rel.device))
    k = m.norm(dim=-2).argmax(-1)
    col = torch.gather(m, -1, k[..., None, None].expand(*m.shape[:-1], 1))[..., 0]
    return math.pi * col / col.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _barrier(x, xd, k, length, c, w, d_inf, d_floor):
    """(acceleration, metric) of the 1-D repulsion law of the module docstring, elementwise."""
    acc = k * torch.exp(-x / length) - c * xd
    metric = w * (1 - x / d_inf).clamp_min(0) ** 2 / x.clamp_min(d_floor)
    return acc, metric


@dataclass
class TrackingResult:
    """Per problem b: ``paths[b]`` (T_b, 7) the joint configuration at every control step (q_start first);
    ``reached`` gripper within tolerance of the final waypoint; ``position_error`` (m) / ``orientation_error``
    (rad) to it at the end; ``steps`` T_b − 1; ``min_clearance`` the least scene clearance of the controller's
    spheres along the path (m); ``min_self_distance`` the least self-pair gap."""

    paths: list
    reached: torch.Tensor
    position_error: torch.Tensor
    orientation_error: torch.Tensor
    steps: torch.Tensor
    min_clearance: torch.Tensor
    min_self_distance: torch.Tensor


class FabricController:
    """Batched tracker of right_gripper paths (module docstring). Gains are keyword arguments; ``spheres`` the
    sphere model used for scene and self repulsion (default: the two-sided self-collision fit, which follows
    the meshes closer than the conservative scene set)."""

    def __init__(self, dt: float = 0.005, lookahead: float = 0.15, waypoint_timeout: float = 0.5,
                 final_timeout: float = 4.0, goal_tolerance: float = 0.005, orientation_tolerance: float = 0.02,
                 settle_speed: float = 0.05, max_duration: float = 30.0,
                 gain: float = 5.0, max_speed: float = 0.5, max_angular_speed: float = 1.0,
                 position_weight: float = 1.0, orientation_weight: float = 0.1, goal_boost: float = 30.0,
                 goal_radius: float = 0.05,
                 repulsion_gain: float = 10.0, repulsion_length: float = 0.02, repulsion_damping: float = 20.0,
                 repulsion_weight: float = 0.05, influence: float = 0.1, floor: float = 0.002,
                 scene_margin: float = 0.02,
                 self_pairs: int = 8, self_influence: float = 0.04,
                 limit_margin: float = 0.02, limit_influence: float = 0.15, limit_gain: float = 5.0,
                 damping: float = 2.0, regularization: float = 0.1, posture_gain: float = 1.0,
                 limit_weight: float = 0.1, speed_fraction: float = 0.9,
                 stall_timeout: float = 2.0,
                 spheres: SphereModel | None = None):
        values = dict(locals())
        for name in ("dt", "lookahead", "waypoint_timeout", "final_timeout", "goal_tolerance",
                     "orientation_tolerance", "settle_speed", "max_duration", "gain", "max_speed",
                     "max_angular_speed", "position_weight", "goal_radius", "repulsion_length", "influence",
                     "floor", "self_influence", "limit_influence", "regularization", "speed_fraction"):
            v = values[name]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        for name in ("orientation_weight", "goal_boost", "repulsion_gain", "repulsion_damping", "repulsion_weight",
                     "limit_margin", "limit_gain", "limit_weight", "damping", "posture_gain", "scene_margin",
                     "stall_timeout"):
            v = values[name]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if isinstance(self_pairs, bool) or not isinstance(self_pairs, int) or self_pairs < 0:
            raise ValueError(f"self_pairs must be an int >= 0, got {self_pairs!r}")
        if not speed_fraction <= 1:
            raise ValueError(f"speed_fraction must be in (0, 1], got {speed_fraction!r}")
        for k, v in values.items():
            if k not in ("self", "spheres"):
                setattr(self, k, float(v) if k != "self_pairs" else v)
        self.spheres = load_self_collision_spheres() if spheres is None else spheres
        self._chain_cache: dict = {}

    # ------------------------------------------------------------------ kinematics
    def _chain(self, dtype, device) -> dict:
        """Constants of the serial chain link0 → link7 (joint i turns link i+1 about its z axis; link8, the
        hand and the fingers are rigid on link7): joint origins, sphere frames and local centres, EE offset."""
        key = (dtype, device)
        if key not in self._chain_cache:
            table = joint_table()
            names = [row[1] for row in table]
            origin = {name: np.asarray(row[2], dtype=np.float64) for row, name in zip(table, names)}
            to_link7 = {"panda_link7": np.eye(4)}
            for row, name in zip(table, names):
                if row[0] >= 7 or name == "panda_link8":  # rigid on link7 (fingers at FINGER_OPENING)
                    slide = np.eye(4)
                    if row[3] == "prismatic":
                        slide[:3, 3] = np.asarray(row[4]) * FINGER_OPENING
                    to_link7[name] = to_link7[names[row[0]]] @ origin[name] @ slide
            frame, local = [], []
            for li, c in zip(self.spheres.link_index.tolist(), self.spheres.local_centers.numpy()):
                name = self.spheres.link_names[li]
                f = names.index(name) - 1 if name in names[:8] else 6  # -1: base, i: link i+1
                t = to_link7.get(name, np.eye(4)) if f == 6 else np.eye(4)
                frame.append(f)
                local.append(t[:3, :3] @ c + t[:3, 3])
            as_t = lambda a: torch.as_tensor(np.asarray(a), dtype=dtype, device=device)  # noqa: E731
            ee = to_link7["panda_link8"] @ RIGHT_GRIPPER_FROM_LINK8.numpy()
            frame_t = torch.tensor(frame, device=device)
            self._chain_cache[key] = dict(
                origins=as_t([origin[n] for n in names[1:8]]), frame=frame_t + 1, local=as_t(local),
                mask=as_t([[j <= f for j in range(7)] for f in frame]), ee=as_t(ee))
        return self._chain_cache[key]

    def _kinematics(self, q: torch.Tensor):
        """EE pose (B,4,4), EE Jacobian (B,6,7), sphere centres (B,S,3) and their Jacobians (B,S,3,7)."""
        k = self._chain(q.dtype, q.device)
        B = q.shape[0]
        c, s = torch.cos(q), torch.sin(q)
        rz = torch.zeros(B, 7, 3, 3, dtype=q.dtype, device=q.device)
        rz[..., 0, 0], rz[..., 0, 1], rz[..., 1, 0], rz[..., 1, 1], rz[..., 2, 2] = c, -s, s, c, 1.0
        local_rot = k["origins"][:, :3, :3] @ rz  # (B, 7, 3, 3)
        rots = [torch.eye(3, dtype=q.dtype, device=q.device).expand(B, 3, 3)]
        trans = [q.new_zeros(B, 3)]
        for i in range(7):
            trans.append(trans[-1] + (rots[-1] @ k["origins"][i, :3, 3:])[..., 0])
            rots.append(rots[-1] @ local_rot[:, i])
        R, t = torch.stack(rots, 1), torch.stack(trans, 1)  # (B, 8, 3, 3), (B, 8, 3): base, link1..link7
        z, p = R[:, 1:, :, 2], t[:, 1:]
        ee = torch.zeros(B, 4, 4, dtype=q.dtype, device=q.device)
        ee[:, :3, :3] = R[:, 7] @ k["ee"][:3, :3]
        ee[:, :3, 3] = t[:, 7] + (R[:, 7] @ k["ee"][:3, 3:])[..., 0]
        ee[:, 3, 3] = 1.0
        lin = torch.cross(z, ee[:, None, :3, 3] - p, dim=-1)
        jac = torch.cat([lin, z], -1).transpose(-1, -2)
        centers = (R[:, k["frame"]] @ k["local"][..., None])[..., 0] + t[:, k["frame"]]  # (B, S, 3)
        arm = torch.cross(z[:, None].expand(-1, centers.shape[1], -1, -1), centers[:, :, None] - p[:, None], dim=-1)
        cjac = (arm * k["mask"][None, :, :, None]).transpose(-1, -2)  # (B, S, 3, 7)
        return ee, jac, centers, cjac

    def _scene_terms(self, centers, cjac, qd, scene: PreparedScene, radii, non_base):
        """Scene clearance (B, S') of the non-base spheres and their (acc, metric, J (B, S', 7))."""
        c = centers[:, non_base]
        B, S = c.shape[:2]
        eye = torch.eye(3, dtype=c.dtype, device=c.device) * _FD_STEP
        shifted = torch.cat([c[:, None], c[:, None] + eye[None, :, None], c[:, None] - eye[None, :, None]], 1)
        sdf = scene_sdf(shifted.reshape(B, 7 * S, 3), scene).reshape(B, 7, S)
        finite = torch.isfinite(sdf).all(1)
        sdf = torch.where(torch.isfinite(sdf), sdf, torch.full_like(sdf, _FAR))
        grad = ((sdf[:, 1:4] - sdf[:, 4:7]) / (2 * _FD_STEP)).transpose(1, 2)  # (B, S, 3)
        grad = torch.where(finite[..., None], grad, torch.zeros_like(grad))
        dist = sdf[:, 0] - radii[non_base]
        jac = (grad[..., None, :] @ cjac[:, non_base])[..., 0, :]  # (B, S, 7)
        rate = (jac * qd[:, None]).sum(-1)
        acc, metric = _barrier(dist - self.scene_margin, rate, self.repulsion_gain, self.repulsion_length, self.repulsion_damping,
                               self.repulsion_weight, self.influence, self.floor)
        return dist, acc, metric, jac

    def _self_terms(self, centers, cjac, qd, radii):
        """Least self-pair gap (B,) and the repulsion terms of the ``self_pairs`` closest pairs (or None)."""
        pairs = self.spheres.self_pairs.to(centers.device)
        i, j = pairs.unbind(1)
        gap = (centers[:, i] - centers[:, j]).norm(dim=-1) - radii[i] - radii[j]  # (B, Q)
        k = min(self.self_pairs, gap.shape[1])
        if k == 0:
            return gap.amin(1), None
        gap_k, idx = gap.topk(k, dim=1, largest=False)
        bi = torch.arange(centers.shape[0], device=centers.device)[:, None]
        si, sj = i[idx], j[idx]  # (B, k) sphere indices
        diff = centers[bi, si] - centers[bi, sj]
        n = diff / diff.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        jac = (n[..., None, :] @ (cjac[bi, si] - cjac[bi, sj]))[..., 0, :]  # (B, k, 7)
        rate = (jac * qd[:, None]).sum(-1)
        acc, metric = _barrier(gap_k, rate, self.repulsion_gain, self.repulsion_length, self.repulsion_damping,
                               self.repulsion_weight, self.self_influence, self.floor)
        return gap.amin(1), (acc, metric, jac)

    # ------------------------------------------------------------------ one control step
    def acceleration(self, q, qd, target, scene: PreparedScene, final: torch.Tensor, kinematics=None):
        """Joint acceleration (B, 7) at (q, q̇) towards target poses (B, 4, 4); ``final`` (B,) bool marks the
        last waypoint (the goal boost of the attractor). Also returns (clearance (B,), self gap (B,),
        position error (B,), orientation error (B,)). ``kinematics``: ``_kinematics(q)`` if already known."""
        ee, jac, centers, cjac = self._kinematics(q) if kinematics is None else kinematics
        err = pose_twist_error(ee, target)
        xd = (jac @ qd[..., None])[..., 0]
        acc_x = torch.empty_like(err)
        for part, (k, vmax) in enumerate(((self.gain, self.max_speed), (self.gain, self.max_angular_speed))):
            e = err[:, 3 * part:3 * part + 3]
            norm = e.norm(dim=-1, keepdim=True)
            ref = e * torch.minimum(torch.full_like(norm, k), vmax / norm.clamp_min(1e-12))
            acc_x[:, 3 * part:3 * part + 3] = 4 * k * (ref - xd[:, 3 * part:3 * part + 3])
        pos_err, rot_err = err[:, :3].norm(dim=-1), err[:, 3:].norm(dim=-1)
        boost = 1 + final.to(q.dtype) * self.goal_boost * torch.exp(-pos_err / self.goal_radius)
        w = torch.cat([torch.full_like(err[:, :3], self.position_weight),
                       torch.full_like(err[:, 3:], self.orientation_weight)], -1) * boost[:, None]
        jt = jac.transpose(-1, -2)
        A = jt @ (w[..., None] * jac)
        b = (jt @ (w * acc_x)[..., None])[..., 0]
        radii = self.spheres.radii.to(q)
        non_base = (~self.spheres.is_base).nonzero()[:, 0].to(q.device)
        clear, acc, metric, sj = self._scene_terms(centers, cjac, qd, scene, radii, non_base)
        A = A + sj.transpose(-1, -2) @ (metric[..., None] * sj)
        b = b + (sj * (metric * acc)[..., None]).sum(1)
        gap, self_terms = self._self_terms(centers, cjac, qd, radii)
        if self_terms is not None:
            acc, metric, pj = self_terms
            A = A + pj.transpose(-1, -2) @ (metric[..., None] * pj)
            b = b + (pj * (metric * acc)[..., None]).sum(1)
        lim = JOINT_LIMITS.to(q)
        lo, hi = lim[:, 0] + self.limit_margin, lim[:, 1] - self.limit_margin
        for x, xdot, sign in ((q - lo, qd, 1.0), (hi - q, -qd, -1.0)):
            acc, metric = _barrier(x, xdot, self.limit_gain, 0.05, 2 * math.sqrt(self.limit_gain), self.limit_weight,
                                   self.limit_influence, self.floor)
            A = A + torch.diag_embed(metric)
            b = b + sign * metric * acc
        A = A + self.regularization * torch.eye(7, dtype=q.dtype, device=q.device)
        b = b + self.regularization * (self.posture_gain * (NEUTRAL.to(q) - q) - self.damping * qd)
        qdd = torch.linalg.solve(A, b[..., None])[..., 0]
        return qdd, (clear.amin(1), gap, pos_err, rot_err)

    # ------------------------------------------------------------------ tracking
    def track(self, q_start: torch.Tensor, waypoints: torch.Tensor, obstacles) -> TrackingResult:
        """Track right_gripper paths ``waypoints`` (B, W, 4, 4) from ``q_start`` (B, 7) among ``obstacles``
        (a Primitives of batch shape (B,) or a list of B obstacle lists). dtype / device follow q_start."""
        check_q(q_start, "q_start")
        if q_start.ndim != 2:
            raise ValueError(f"q_start must have shape (B, 7), got {tuple(q_start.shape)}")
        B = q_start.shape[0]
        if not isinstance(waypoints, torch.Tensor) or waypoints.shape[0] != B or waypoints.ndim != 4 \
                or waypoints.shape[2:] != (4, 4) or waypoints.shape[1] < 1:
            raise ValueError(f"waypoints must be a (B = {B}, W >= 1, 4, 4) tensor of poses, "
                             f"got {getattr(waypoints, 'shape', type(waypoints).__name__)}")
        if not torch.isfinite(waypoints).all():
            raise ValueError("waypoints contain NaN or inf")
        dtype, device = q_start.dtype, q_start.device
        lim = JOINT_LIMITS.to(q_start)
        if ((q_start < lim[:, 0] - 1e-6) | (q_start > lim[:, 1] + 1e-6)).any():
            raise ValueError("q_start is outside the joint limits")
        scene = self._prepare(obstacles, B, dtype, device)
        wp = waypoints.to(q_start)
        W = wp.shape[1]
        vel = VELOCITY_LIMITS.to(q_start) * self.speed_fraction
        accl = ACCELERATION_LIMITS.to(q_start)
        q = q_start.clone()
        qd = torch.full_like(q, 0.01)  # upstream starts every joint at 0.01 rad/s
        index = torch.zeros(B, dtype=torch.long, device=device)
        on_waypoint = torch.zeros(B, dtype=dtype, device=device)
        final_time = torch.zeros(B, dtype=dtype, device=device)
        active = torch.ones(B, dtype=torch.bool, device=device)
        reached = torch.zeros(B, dtype=torch.bool, device=device)
        steps = torch.zeros(B, dtype=torch.long, device=device)
        min_clear = torch.full((B,), math.inf, dtype=dtype, device=device)
        min_gap = torch.full((B,), math.inf, dtype=dtype, device=device)
        pos_err = torch.full((B,), math.inf, dtype=dtype, device=device)
        rot_err = torch.full((B,), math.inf, dtype=dtype, device=device)
        history = [q.clone()]
        arange = torch.arange(W, device=device)
        max_steps = int(math.ceil(self.max_duration / self.dt))
        stall_steps = max(1, int(round(self.stall_timeout / self.dt)))
        progress = torch.zeros(B, dtype=torch.long, device=device)  # farthest waypoint nearest to the gripper
        checkpoint = progress.clone()
        for step in range(max_steps):
            if not bool(active.any()):
                break
            # advance: the first waypoint after the current one farther than the look-ahead radius
            kinematics = self._kinematics(q)
            ee = kinematics[0]
            dist = (wp[:, :, :3, 3] - ee[:, None, :3, 3]).norm(dim=-1)  # (B, W)
            far = (dist > self.lookahead) & (arange[None] >= index[:, None])
            first_far = torch.where(far.any(1), far.float().argmax(1), torch.full_like(index, W - 1))
            timed_out = on_waypoint >= self.waypoint_timeout
            new_index = torch.maximum(first_far, torch.clamp(index + timed_out.long(), max=W - 1))
            new_index = torch.where(active, torch.maximum(new_index, index), index)
            on_waypoint = torch.where(new_index != index, torch.zeros_like(on_waypoint), on_waypoint)
            index = new_index
            final = index == W - 1
            target = wp[torch.arange(B, device=device), index]
            qdd, (clear, gap, perr, rerr) = self.acceleration(q, qd, target, scene, final, kinematics)
            min_clear = torch.where(active, torch.minimum(min_clear, clear), min_clear)
            min_gap = torch.where(active, torch.minimum(min_gap, gap), min_gap)
            pos_err, rot_err = torch.where(active, perr, pos_err), torch.where(active, rerr, rot_err)
            done = final & (perr < self.goal_tolerance) & (rerr < self.orientation_tolerance) & \
                (qd.abs().amax(1) < self.settle_speed)
            done |= final & (final_time >= self.final_timeout)
            progress = torch.maximum(progress, dist.argmin(1))
            if step and step % stall_steps == 0 and self.stall_timeout > 0:
                done |= ~final & (progress <= checkpoint)
                checkpoint = progress.clone()
            reached |= active & final & (perr < self.goal_tolerance) & (rerr < self.orientation_tolerance)
            active &= ~done
            if not bool(active.any()):
                break
            scale = (qdd.abs() / accl).amax(1, keepdim=True).clamp_min(1.0)
            qdd = qdd / scale
            q_next = (q + self.dt * qd).clamp(lim[:, 0], lim[:, 1])
            qd_next = qd + self.dt * qdd
            qd_next = qd_next / (qd_next.abs() / vel).amax(1, keepdim=True).clamp_min(1.0)
            a = active[:, None]
            q, qd = torch.where(a, q_next, q), torch.where(a, qd_next, qd)
            steps += active.long()
            on_waypoint = on_waypoint + self.dt * (active & ~final).to(dtype)
            final_time = final_time + self.dt * (active & final).to(dtype)
            history.append(q.clone())
        stacked = torch.stack(history, 1)
        paths = [stacked[b, :int(steps[b]) + 1] for b in range(B)]
        return TrackingResult(paths, reached, pos_err, rot_err, steps, min_clear, min_gap)

    @staticmethod
    def _prepare(obstacles, B: int, dtype, device) -> PreparedScene:
        if isinstance(obstacles, PreparedScene):
            return obstacles.to(device, dtype)
        if isinstance(obstacles, Primitives):
            prims = obstacles
        elif isinstance(obstacles, (list, tuple)) and len(obstacles) == B:
            prims = Primitives.stack([Primitives.from_scene(list(o), dtype=dtype) for o in obstacles])
        else:
            raise ValueError(f"obstacles must be a Primitives of batch shape ({B},) or a list of {B} obstacle lists")
        if tuple(prims.batch_shape) != (B,):
            raise ValueError(f"obstacles must have batch shape ({B},), got {tuple(prims.batch_shape)}")
        return prepare_scene(prims, dtype, device)
