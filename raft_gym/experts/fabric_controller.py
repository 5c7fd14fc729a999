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
whose time is mostly task-space planning). Every problem of a batch runs at once and leaves the batch the step it
ends (so it costs nothing afterwards); a problem's path is bit for bit what running every problem to the end
gave (CPU float64, MKL: tests/raft_gym/test_hybrid_exact.py). Deterministic: no random numbers.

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
_TILE = 1 << 16  # values of a temporary of the controller's SDF tile (512 kB in float64)


def pose_twist_error(pose: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(..., 6) error (p* − p; log(R* Rᵀ)) in the base frame between (..., 4, 4) poses."""
    rel = target[..., :3, :3] @ pose[..., :3, :3].transpose(-1, -2)
    skew = rel - rel.transpose(-1, -2)
    w = 0.5 * torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1)  # sin θ · axis
    sin = w.norm(dim=-1, keepdim=True)
    cos = 0.5 * (rel.diagonal(dim1=-2, dim2=-1).sum(-1, keepdim=True) - 1)
    theta = torch.atan2(sin, cos)
    scale = torch.where(sin > 1e-9, theta / sin.clamp_min(1e-9), torch.ones_like(sin))
    near_pi = theta > math.pi - 1e-3
    axis_pi = torch.where(near_pi, _axis_at_pi(rel), 0.0) if bool(near_pi.any()) else torch.zeros_like(w)  # sin θ ≈ 0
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
            origins = as_t([origin[n] for n in names[1:8]])
            self._chain_cache[key] = dict(
                origin_rot=origins[:, :3, :3], origin_t=list(origins[:, :3, 3:]), frame=frame_t + 1,
                local=as_t(local), mask=as_t([[j <= f for j in range(7)] for f in frame]), ee_rot=as_t(ee)[:3, :3],
                ee_t=as_t(ee)[:3, 3:], eye=torch.eye(3, dtype=dtype, device=device))
        return self._chain_cache[key]

    def _kinematics(self, q: torch.Tensor):
        """EE pose (B,4,4), EE Jacobian (B,6,7), sphere centres (B,S,3) and their Jacobians (B,S,3,7)."""
        k = self._chain(q.dtype, q.device)
        B = q.shape[0]
        c, s = torch.cos(q), torch.sin(q)
        rz = torch.zeros(B, 7, 3, 3, dtype=q.dtype, device=q.device)
        rz[..., 0, 0], rz[..., 0, 1], rz[..., 1, 0], rz[..., 1, 1], rz[..., 2, 2] = c, -s, s, c, 1.0
        local_rot = (k["origin_rot"] @ rz).unbind(1)  # 7 × (B, 3, 3)
        rots = [k["eye"].expand(B, 3, 3)]
        trans = [q.new_zeros(B, 3)]
        for origin_t, rot in zip(k["origin_t"], local_rot):
            trans.append(trans[-1] + (rots[-1] @ origin_t)[..., 0])
            rots.append(rots[-1] @ rot)
        R, t = torch.stack(rots, 1), torch.stack(trans, 1)  # (B, 8, 3, 3), (B, 8, 3): base, link1..link7
        z, p = R[:, 1:, :, 2], t[:, 1:]
        ee = torch.zeros(B, 4, 4, dtype=q.dtype, device=q.device)
        ee[:, :3, :3] = R[:, 7] @ k["ee_rot"]
        ee[:, :3, 3] = t[:, 7] + (R[:, 7] @ k["ee_t"])[..., 0]
        ee[:, 3, 3] = 1.0
        lin = torch.cross(z, ee[:, None, :3, 3] - p, dim=-1)
        jac = torch.cat([lin, z], -1).transpose(-1, -2)
        centers = (R[:, k["frame"]] @ k["local"][..., None])[..., 0] + t[:, k["frame"]]  # (B, S, 3)
        arm = torch.cross(z[:, None].expand(-1, centers.shape[1], -1, -1), centers[:, :, None] - p[:, None], dim=-1)
        cjac = (arm * k["mask"][None, :, :, None]).transpose(-1, -2)  # (B, S, 3, 7)
        return ee, jac, centers, cjac

    def _scene_terms(self, centers, cjac, qd, scene: PreparedScene, radii, non_base, fd_eye=None):
        """Scene clearance (B, S') of the non-base spheres and their (acc, metric, J (B, S', 7)); the SDF in tiles
        of whole rows within _TILE values (one dresser row: 8 outgrew the cache of the busy 2-core machine)."""
        c = centers[:, non_base]
        B, S = c.shape[:2]
        eye = torch.eye(3, dtype=c.dtype, device=c.device) * _FD_STEP if fd_eye is None else fd_eye
        shifted = torch.cat([c[:, None], c[:, None] + eye[None, :, None], c[:, None] - eye[None, :, None]], 1)
        chunk = None  # one scene for all rows: scene_sdf's default tiles; a scene per row: rows within _TILE
        if len(scene.batch_shape):
            chunk = 7 * S * max(1, _TILE // max(1, 3 * (scene.num_cuboids + scene.num_cylinders) * 7 * S))
        sdf = scene_sdf(shifted.reshape(B, 7 * S, 3), scene, chunk_size=chunk).reshape(B, 7, S)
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

    def _self_terms(self, centers, cjac, qd, radii, pairs=None):
        """Least self-pair gap (B,) and the repulsion terms of the ``self_pairs`` closest pairs (or None);
        ``pairs`` the model's (i, j) index vectors if already on the device."""
        i, j = self.spheres.self_pairs.to(centers.device).unbind(1) if pairs is None else pairs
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
    def _constants(self, dtype, device) -> dict:
        """Per-call constants of :meth:`acceleration` (built once per :meth:`track`)."""
        lim = JOINT_LIMITS.to(dtype=dtype, device=device)
        return dict(radii=self.spheres.radii.to(dtype=dtype, device=device),
                    non_base=(~self.spheres.is_base).nonzero()[:, 0].to(device),
                    pairs=self.spheres.self_pairs.to(device).unbind(1), lim=lim,
                    lo=lim[:, 0] + self.limit_margin, hi=lim[:, 1] - self.limit_margin,
                    neutral=NEUTRAL.to(dtype=dtype, device=device),
                    reg_eye=self.regularization * torch.eye(7, dtype=dtype, device=device),
                    fd_eye=torch.eye(3, dtype=dtype, device=device) * _FD_STEP)

    def acceleration(self, q, qd, target, scene: PreparedScene, final: torch.Tensor, kinematics=None,
                     constants: dict | None = None, layout: tuple[int, torch.Tensor] | None = None):
        """Joint acceleration (B, 7) at (q, q̇) towards target poses (B, 4, 4); ``final`` (B,) bool marks the
        last waypoint (the goal boost of the attractor). Also returns (clearance (B,), self gap (B,),
        position error (B,), orientation error (B,)). ``kinematics``: ``_kinematics(q)`` if already known;
        ``constants``: ``_constants`` of q's dtype / device. ``layout`` (n, rows): the rows are rows ``rows`` of a
        batch of n (:meth:`track` drops finished problems): the one product whose bits depend on a matrix's place
        in a batched MKL call (Σ Jᵀ M J of the scene spheres) is taken at those places, so the result does not
        depend on which problems are still running."""
        ee, jac, centers, cjac = self._kinematics(q) if kinematics is None else kinematics
        k = self._constants(q.dtype, q.device) if constants is None else constants
        err = pose_twist_error(ee, target)
        xd = (jac @ qd[..., None])[..., 0]
        acc_x = torch.empty_like(err)
        for part, (gain, vmax) in enumerate(((self.gain, self.max_speed), (self.gain, self.max_angular_speed))):
            e = err[:, 3 * part:3 * part + 3]
            norm = e.norm(dim=-1, keepdim=True)
            ref = e * torch.minimum(torch.full_like(norm, gain), vmax / norm.clamp_min(1e-12))
            acc_x[:, 3 * part:3 * part + 3] = 4 * gain * (ref - xd[:, 3 * part:3 * part + 3])
        pos_err, rot_err = err[:, :3].norm(dim=-1), err[:, 3:].norm(dim=-1)
        boost = 1 + final.to(q.dtype) * self.goal_boost * torch.exp(-pos_err / self.goal_radius)
        w = torch.cat([torch.full_like(err[:, :3], self.position_weight),
                       torch.full_like(err[:, 3:], self.orientation_weight)], -1) * boost[:, None]
        jt = jac.transpose(-1, -2)
        A = jt @ (w[..., None] * jac)
        b = (jt @ (w * acc_x)[..., None])[..., 0]
        radii = k["radii"]
        clear, acc, metric, sj = self._scene_terms(centers, cjac, qd, scene, radii, k["non_base"], k["fd_eye"])
        weighted = metric[..., None] * sj
        if layout is None or len(layout[1]) == layout[0]:
            A = A + sj.transpose(-1, -2) @ weighted
        else:
            n, rows = layout
            at, mj = sj.new_zeros(n, *sj.shape[1:]), sj.new_zeros(n, *sj.shape[1:])
            at[rows], mj[rows] = sj, weighted
            A = A + (at.transpose(-1, -2) @ mj)[rows]
        b = b + (sj * (metric * acc)[..., None]).sum(1)
        gap, self_terms = self._self_terms(centers, cjac, qd, radii, k["pairs"])
        if self_terms is not None:
            acc, metric, pj = self_terms
            A = A + pj.transpose(-1, -2) @ (metric[..., None] * pj)
            b = b + (pj * (metric * acc)[..., None]).sum(1)
        for x, xdot, sign in ((q - k["lo"], qd, 1.0), (k["hi"] - q, -qd, -1.0)):
            acc, metric = _barrier(x, xdot, self.limit_gain, 0.05, 2 * math.sqrt(self.limit_gain), self.limit_weight,
                                   self.limit_influence, self.floor)
            A = A + torch.diag_embed(metric)
            b = b + sign * metric * acc
        A = A + k["reg_eye"]
        b = b + self.regularization * (self.posture_gain * (k["neutral"] - q) - self.damping * qd)
        qdd = torch.linalg.solve(A, b[..., None])[..., 0]
        return qdd, (clear.amin(1), gap, pos_err, rot_err)

    # ------------------------------------------------------------------ tracking
    def track(self, q_start: torch.Tensor, waypoints: torch.Tensor, obstacles) -> TrackingResult:
        """Track right_gripper paths ``waypoints`` (B, W, 4, 4) from ``q_start`` (B, 7) among ``obstacles``
        (a Primitives of batch shape (B,) or a list of B obstacle lists). dtype / device follow q_start.
        A problem leaves the batch the step it ends, so it costs nothing afterwards; every operation acts on each
        row alone (or at the row's place in the full batch, :meth:`acceleration`), so the results are those of
        running all B to the end."""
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
        consts = self._constants(dtype, device)
        lim = consts["lim"]
        if ((q_start < lim[:, 0] - 1e-6) | (q_start > lim[:, 1] + 1e-6)).any():
            raise ValueError("q_start is outside the joint limits")
        with torch.no_grad():
            return self._run(q_start, waypoints.to(q_start), self._prepare(obstacles, B, dtype, device), consts)

    def _run(self, q_start, wp, scene: PreparedScene, consts: dict) -> TrackingResult:
        """The control loop of :meth:`track` on the rows still running (``rows``: their places in the batch)."""
        B, W = wp.shape[:2]
        dtype, device = q_start.dtype, q_start.device
        vel = VELOCITY_LIMITS.to(q_start) * self.speed_fraction
        accl = ACCELERATION_LIMITS.to(q_start)
        lim = consts["lim"]
        out = TrackingResult([None] * B, torch.zeros(B, dtype=torch.bool, device=device),
                             *(torch.full((B,), math.inf, dtype=dtype, device=device) for _ in range(2)),
                             torch.zeros(B, dtype=torch.long, device=device),
                             *(torch.full((B,), math.inf, dtype=dtype, device=device) for _ in range(2)))
        rows = torch.arange(B, device=device)
        zero = torch.zeros(B, dtype=dtype, device=device)
        s = dict(q=q_start.clone(), qd=torch.full_like(q_start, 0.01),  # upstream starts every joint at 0.01 rad/s
                 index=rows * 0, on_waypoint=zero, final_time=zero.clone(), reached=out.reached.clone(),
                 steps=rows * 0, min_clear=out.min_clearance.clone(), min_gap=out.min_self_distance.clone(),
                 pos_err=out.position_error.clone(), rot_err=out.orientation_error.clone(),
                 progress=rows * 0, checkpoint=rows * 0, wp=wp)  # progress: farthest waypoint nearest the gripper
        pieces, history = [[] for _ in range(B)], [s["q"]]
        arange = torch.arange(W, device=device)
        max_steps = int(math.ceil(self.max_duration / self.dt))
        stall_steps = max(1, int(round(self.stall_timeout / self.dt)))
        for step in range(max_steps):
            n = len(rows)
            # advance: the first waypoint after the current one farther than the look-ahead radius
            kinematics = self._kinematics(s["q"])
            ee, index = kinematics[0], s["index"]
            dist = (s["wp"][:, :, :3, 3] - ee[:, None, :3, 3]).norm(dim=-1)  # (n, W)
            far = (dist > self.lookahead) & (arange[None] >= index[:, None])
            first_far = torch.where(far.any(1), far.float().argmax(1), W - 1)
            timed_out = s["on_waypoint"] >= self.waypoint_timeout
            new_index = torch.maximum(torch.maximum(first_far, torch.clamp(index + timed_out.long(), max=W - 1)), index)
            s["on_waypoint"] = torch.where(new_index != index, torch.zeros_like(s["on_waypoint"]), s["on_waypoint"])
            s["index"] = index = new_index
            final = index == W - 1
            target = s["wp"][torch.arange(n, device=device), index]
            qdd, (clear, gap, perr, rerr) = self.acceleration(s["q"], s["qd"], target, scene, final, kinematics,
                                                              consts, (B, rows))
            s["min_clear"], s["min_gap"] = torch.minimum(s["min_clear"], clear), torch.minimum(s["min_gap"], gap)
            s["pos_err"], s["rot_err"] = perr, rerr
            near = (perr < self.goal_tolerance) & (rerr < self.orientation_tolerance)
            done = final & near & (s["qd"].abs().amax(1) < self.settle_speed)
            done |= final & (s["final_time"] >= self.final_timeout)
            s["progress"] = torch.maximum(s["progress"], dist.argmin(1))
            if step and step % stall_steps == 0 and self.stall_timeout > 0:
                done |= ~final & (s["progress"] <= s["checkpoint"])
                s["checkpoint"] = s["progress"].clone()
            s["reached"] = s["reached"] | (final & near)
            if bool(done.any()):
                self._flush(history, rows, pieces)
                history = []
                self._finish_rows(out, s, rows, done)
                keep = (~done).nonzero()[:, 0]
                if len(keep) == 0:
                    break
                rows, final, qdd = rows[keep], final[keep], qdd[keep]
                s = {name: value[keep] for name, value in s.items()}
                if len(scene.batch_shape):  # a scene per row (else one for all)
                    scene = scene._replace(w=scene.w[keep], offset=scene.offset[:, keep],
                                           radius=scene.radius[:, keep], valid=scene.valid[keep],
                                           batch_shape=torch.Size([len(keep)]))
            q, qd = s["q"], s["qd"]
            scale = (qdd.abs() / accl).amax(1, keepdim=True).clamp_min(1.0)
            qdd = qdd / scale
            s["q"] = (q + self.dt * qd).clamp(lim[:, 0], lim[:, 1])
            qd_next = qd + self.dt * qdd
            s["qd"] = qd_next / (qd_next.abs() / vel).amax(1, keepdim=True).clamp_min(1.0)
            s["steps"] = s["steps"] + 1
            s["on_waypoint"] = s["on_waypoint"] + self.dt * (~final).to(dtype)
            s["final_time"] = s["final_time"] + self.dt * final.to(dtype)
            history.append(s["q"])
        else:
            self._flush(history, rows, pieces)
            self._finish_rows(out, s, rows, torch.ones(len(rows), dtype=torch.bool, device=device))
        out.paths = [torch.cat(p) if len(p) > 1 else p[0] for p in pieces]
        return out

    @staticmethod
    def _flush(history: list, rows: torch.Tensor, pieces: list) -> None:
        if history:
            stacked = torch.stack(history, 1)
            for k, b in enumerate(rows.tolist()):
                pieces[b].append(stacked[k])

    @staticmethod
    def _finish_rows(out: TrackingResult, s: dict, rows: torch.Tensor, done: torch.Tensor) -> None:
        for field, name in (("reached", "reached"), ("position_error", "pos_err"), ("orientation_error", "rot_err"),
                            ("steps", "steps"), ("min_clearance", "min_clear"), ("min_self_distance", "min_gap")):
            getattr(out, field)[rows[done]] = s[name][done]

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
