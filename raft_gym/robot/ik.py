"""Batched multi-solution inverse kinematics of the Panda's ``right_gripper`` frame.

Closed form given q7 (after He & Liu 2021, "Analytical Inverse Kinematics for Franka Emika Panda – a
Geometrical Solver for 7-DOF Manipulators with Unconventional Design"), damped Newton refinement where the
closed form loses precision, then a greedy selection of pairwise-distinct solutions. Everything is batched
over targets × q7 samples × 8 branches (no Python loop over targets).

Geometry (modified DH of pybullet_data's panda.urdf; checked in tests against ``link_poses``)::

    d1 = 0.333, d3 = 0.316, a4 = 0.0825, a5 = −0.0825, d5 = 0.384, a7 = 0.088, d_flange = 0.107

p2 = (0, 0, d1) is the shoulder (origin of link1/link2), p4 the elbow, p6 the wrist (origin of link5/link6).
Given the link8 pose (R8, p8) and q7:

* p7 = p8 − d_flange z8; link6's x axis is x6 = R8 (cos q7, −sin q7, 0); p6 = p7 − a7 x6.
* q4 from the triangle (p2, p4, p6), sides L24 = √(a4² + d3²), L46 = √(a4² + d5²), L26 = |p6 − p2|, angle θ246
  at p4 (law of cosines): q4 = θ246 + atan(d5/a4) + atan(d3/a4) − 2π, or q4 = atan(d5/a4) + atan(d3/a4) − θ246
  (the reflex elbow, inside the limits only for q4 > −0.467; He & Liu keep the first root only, which misses
  ≈ 13 % of the configuration space).
* q6 (two roots): (p2 − p6)·z5 = a4 sin q4 − d3 cos q4 − d5 and z5 = R6 (sin q6, cos q6, 0), so
  ρ sin(q6 + φ6) = a4 sin q4 − d3 cos q4 − d5 with (ρ, φ6) the polar form of (p2 − p6) in frame 6's xy plane.
* The joint-3 and joint-5 axes meet at P = p6 − (d5 − a4 tan(q4/2)) z5; z3 = (P − p2)/|P − p2| gives q1 = atan2,
  q2 = acos (and the shoulder mirror q1 + π, −q2); x3 = (cos q4 z3 − z5)/sin q4 gives q3; the link-4 offset
  direction x4 seen in frame 5 gives q5.

Angles are wrapped into [lo, lo + 2π) of each joint's limits and rejected when above hi, so these 8 branches
are all the solutions for limit intervals narrower than 2π (the Panda's are).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import torch

from raft_gym.robot.franka import JOINT_LIMITS, RIGHT_GRIPPER_FROM_LINK8, fk, jacobian
from raft_gym.validate import check_int, check_number

__all__ = ["IKResult", "solve_ik", "ik_candidates", "q7_samples", "check_limits", "analytic_ik", "refine_ik",
           "pose_error", "benchmark_ik"]

D1, D3, D5, A4, A7, D_FLANGE = 0.333, 0.316, 0.384, 0.0825, 0.088, 0.107
_LL24, _LL46 = A4**2 + D3**2, A4**2 + D5**2
_L24, _L46 = math.sqrt(_LL24), math.sqrt(_LL46)
_THETA_H46 = math.atan(D5 / A4)
_THETA_342 = math.atan(D3 / A4)
POSITION_TOLERANCE = 1e-3  # m
ORIENTATION_TOLERANCE_DEG = 1.0


@dataclass
class IKResult:
    """Up to K solutions per target, sorted by joint distance to the reference (or q7 sample order).

    q (B, K, 7); invalid slots (valid False) hold NaN in q and in both errors. position_error in metres,
    orientation_error_deg the rotation angle between achieved and target orientation, in degrees.
    """

    q: torch.Tensor
    valid: torch.Tensor
    position_error: torch.Tensor
    orientation_error_deg: torch.Tensor


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-300)


def _wrap_into(q: torch.Tensor, lo: torch.Tensor) -> torch.Tensor:
    """q shifted by a multiple of 2π into [lo, lo + 2π)."""
    return lo + torch.remainder(q - lo, 2 * math.pi)


def _kept(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(M, n) keep-mask → (row, column) indices of the kept entries."""
    idx = mask.nonzero()
    return idx[:, 0], idx[:, 1]


def _sparse_analytic_ik(link8_pose: torch.Tensor, q7: torch.Tensor,
                        lim: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form IK, pruning branches as soon as a joint leaves its limits.

    link8_pose (B, 4, 4), q7 (B, S), lim (7, 2), all one dtype. Returns the flat index into (B, S, 8) of
    every solution inside the limits, and its joints (M, 7). Branch = 4 · elbow + 2 · q6 root + mirror.
    """
    dtype, device = link8_pose.dtype, link8_pose.device
    lo, hi = lim[:, 0], lim[:, 1]
    batch, num = q7.shape
    q7 = q7.reshape(-1)
    pose = link8_pose.repeat_interleave(num, dim=0)                     # (B·S, 4, 4)
    rot, z8 = pose[:, :3, :3], pose[:, :3, 2]
    x6 = _unit(torch.cos(q7)[:, None] * rot[..., 0] - torch.sin(q7)[:, None] * rot[..., 1])
    p6 = pose[:, :3, 3] - D_FLANGE * z8 - A7 * x6
    p2 = torch.tensor([0.0, 0.0, D1], dtype=dtype, device=device)
    v26 = p6 - p2
    ll26 = (v26 * v26).sum(-1)
    l26 = ll26.sqrt()
    exists = (l26 <= _L24 + _L46) & (l26 >= abs(_L46 - _L24)) & (q7 >= lo[6]) & (q7 <= hi[6])

    # Elbow: θ246 and 2π − θ246 give the same |p6 − p2|.
    theta246 = torch.acos(((_LL24 + _LL46 - ll26) / (2 * _L24 * _L46)).clamp(-1, 1))
    q4 = _wrap_into(torch.stack([theta246 + _THETA_H46 + _THETA_342 - 2 * math.pi,
                                 _THETA_H46 + _THETA_342 - theta246], dim=-1), lo[3])
    i, elbow = _kept(exists[:, None] & (q4 <= hi[3]))
    code, q4, q7, x6, p6, v26, z8 = i * 2 + elbow, q4[i, elbow], q7[i], x6[i], p6[i], v26[i], z8[i]

    # q6: (p2 − p6)·z5 = a4 s4 − d3 c4 − d5 with z5 = R6 (sin q6, cos q6, 0)  ⇒  ρ sin(q6 + φ6) = that.
    z6 = _unit(torch.cross(z8, x6, dim=-1))
    r6 = torch.stack([x6, torch.cross(z6, x6, dim=-1), z6], dim=-1)     # columns x6, y6, z6
    v62 = (r6.transpose(-1, -2) @ (-v26)[..., None])[..., 0]            # p2 − p6 in frame 6
    phi6 = torch.atan2(v62[:, 1], v62[:, 0])
    sin_arg = (A4 * torch.sin(q4) - D3 * torch.cos(q4) - D5) / torch.hypot(v62[:, 0], v62[:, 1]).clamp_min(1e-12)
    theta6 = torch.asin(sin_arg.clamp(-1, 1))
    q6 = _wrap_into(torch.stack([math.pi - theta6 - phi6, theta6 - phi6], dim=-1), lo[5])
    i, root = _kept((sin_arg.abs() <= 1)[:, None] & (q6 <= hi[5]))
    code, q6, q4, q7, r6, p6, v26 = code[i] * 2 + root, q6[i, root], q4[i], q7[i], r6[i], p6[i], v26[i]

    # P = p6 − (d5 − a4 tan(q4/2)) z5 is where the joint-3 and joint-5 axes meet; z3 = (P − p2)/|P − p2|.
    z5 = (r6 @ torch.stack([torch.sin(q6), torch.cos(q6), torch.zeros_like(q6)], -1)[..., None])[..., 0]
    v2p = p6 - (D5 - A4 * torch.tan(q4 / 2))[:, None] * z5 - p2
    q1 = torch.atan2(v2p[:, 1], v2p[:, 0])
    q2 = torch.acos((v2p[:, 2] / v2p.norm(dim=-1).clamp_min(1e-12)).clamp(-1, 1))
    q1 = _wrap_into(torch.stack([q1, q1 + math.pi], -1), lo[0])          # shoulder mirror (q1 + π, −q2)
    q2 = _wrap_into(torch.stack([q2, -q2], -1), lo[1])
    i, mirror = _kept((q1 <= hi[0]) & (q2 <= hi[1]))
    code, q1, q2 = code[i] * 2 + mirror, q1[i, mirror], q2[i, mirror]
    q4, q6, q7, r6, p6, z5, v2p = q4[i], q6[i], q7[i], r6[i], p6[i], z5[i], v2p[i]

    # In the arm plane x3 = (c4 z3 − z5) / s4 (link-4 coordinates: z3 = (s4, c4), z5 = (0, 1), x3 = (c4, −s4)).
    z3 = _unit(v2p)
    x3 = (torch.cos(q4)[:, None] * z3 - z5) / torch.sin(q4)[:, None]
    c1, s1, c2, s2 = torch.cos(q1), torch.sin(q1), torch.cos(q2), torch.sin(q2)
    # R2 = Rz(q1) · [[c2, −s2, 0], [0, 0, 1], [−s2, −c2, 0]]; R2ᵀ x3 = (c2 u − s2 w, ·, v), (u, v, w) = Rz(q1)ᵀ x3.
    u = c1 * x3[:, 0] + s1 * x3[:, 1]
    v = -s1 * x3[:, 0] + c1 * x3[:, 1]
    q3 = torch.atan2(v, c2 * u - s2 * x3[:, 2])
    # p4 − (p6 − d5 z5) = a4 x4; with R5 = R6 · R56ᵀ, R56 = [[c6, −s6, 0], [0, 0, −1], [s6, c6, 0]], its
    # direction in frame 5 is R56 R6ᵀ (…) = (cos q5, −sin q5, 0).
    v6 = (r6.transpose(-1, -2) @ (p2 + D3 * z3 + A4 * x3 - p6 + D5 * z5)[..., None])[..., 0]
    q5 = -torch.atan2(-v6[:, 2], torch.cos(q6) * v6[:, 0] - torch.sin(q6) * v6[:, 1])
    q3, q5 = _wrap_into(q3, lo[2]), _wrap_into(q5, lo[4])
    keep = (q3 <= hi[2]) & (q5 <= hi[4])
    q = torch.stack([q1, q2, q3, q4, q5, q6, q7], dim=-1)[keep]
    return code[keep], q


def analytic_ik(link8_pose: torch.Tensor, q7: torch.Tensor,
                limits: torch.Tensor = JOINT_LIMITS) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form IK of link8 for given q7: (..., S, 8, 7) joints and (..., S, 8) bool "exists, in limits".

    link8_pose (..., 4, 4), q7 (..., S) (same leading shape). Branch order: 4 · elbow + 2 · q6 root + shoulder
    mirror (He & Liu's 4 branches are elbow 0; elbow 1, θ246 > π, only exists for q4 > atan(d5/a4) +
    atan(d3/a4) − π ≈ −0.467). Missing entries hold NaN. Computed in the inputs' dtype (use float64).
    """
    lead = q7.shape[:-1]
    poses, q7f = link8_pose.reshape(-1, 4, 4), q7.reshape(-1, q7.shape[-1])
    code, sol = _sparse_analytic_ik(poses, q7f, limits.to(dtype=poses.dtype, device=poses.device))
    q = torch.full((q7f.numel() * 8, 7), math.nan, dtype=poses.dtype, device=poses.device)
    ok = torch.zeros(q7f.numel() * 8, dtype=torch.bool, device=poses.device)
    q[code], ok[code] = sol, True
    return q.reshape(*lead, q7.shape[-1], 8, 7), ok.reshape(*lead, q7.shape[-1], 8)


def pose_error(pose: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Position error |p − p*| (m) and rotation angle of R*ᵀR (deg) between (..., 4, 4) poses."""
    pos = (pose[..., :3, 3] - target[..., :3, 3]).norm(dim=-1)
    rel = target[..., :3, :3].transpose(-1, -2) @ pose[..., :3, :3]
    skew = rel - rel.transpose(-1, -2)
    sin = 0.5 * torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1).norm(dim=-1)
    cos = 0.5 * (rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1)
    return pos, torch.rad2deg(torch.atan2(sin, cos))


def _twist_error(pose: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(..., 6) error (p* − p; log(R* Rᵀ)) in the base frame, the right-hand side of a Newton step."""
    rel = target[..., :3, :3] @ pose[..., :3, :3].transpose(-1, -2)
    skew = rel - rel.transpose(-1, -2)
    w = 0.5 * torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], -1)   # sin θ · axis
    sin = w.norm(dim=-1, keepdim=True)
    theta = torch.atan2(sin, 0.5 * (rel.diagonal(dim1=-2, dim2=-1).sum(-1, keepdim=True) - 1))
    scale = torch.where(sin > 1e-12, theta / sin.clamp_min(1e-12), torch.ones_like(sin))
    return torch.cat([target[..., :3, 3] - pose[..., :3, 3], scale * w], dim=-1)


def refine_ik(q: torch.Tensor, target: torch.Tensor, steps: int = 3, damping: float = 1e-4) -> torch.Tensor:
    """Damped Newton (Levenberg–Marquardt) on right_gripper: q ← q + Jᵀ (J Jᵀ + λ² I)⁻¹ e, ``steps`` times.

    q (N, 7), target (N, 4, 4), same dtype (float64 recommended).
    """
    eye = torch.eye(6, dtype=q.dtype, device=q.device)
    for _ in range(steps):
        jac = jacobian(q)
        err = _twist_error(fk(q), target)
        jt = jac.transpose(-1, -2)
        q = q + (jt @ torch.linalg.solve(jac @ jt + damping**2 * eye, err[..., None]))[..., 0]
    return q


def _check_target(target: torch.Tensor) -> torch.Tensor:
    if not isinstance(target, torch.Tensor):
        raise ValueError(f"target must be a torch.Tensor pose, got {type(target).__name__}")
    if target.ndim not in (2, 3) or tuple(target.shape[-2:]) != (4, 4):
        raise ValueError(f"target must have shape (4, 4) or (B, 4, 4), got {tuple(target.shape)}")
    if not target.is_floating_point():
        raise ValueError(f"target must be a floating tensor, got dtype {target.dtype}")
    if not torch.isfinite(target).all():
        raise ValueError("target contains NaN or inf")
    t = target.double()
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64, device=t.device)
    if (t[..., 3, :] - bottom).abs().max() > 1e-6:
        raise ValueError("target is not a rigid transform: its last row must be (0, 0, 0, 1)")
    rot = t[..., :3, :3]
    orth = (rot.transpose(-1, -2) @ rot - torch.eye(3, dtype=t.dtype, device=t.device)).abs().max()
    if orth > 1e-4 or (torch.linalg.det(rot) <= 0).any():
        raise ValueError(f"target rotation is not a proper rotation (max |RᵀR − I| = {float(orth):.2g} "
                         "or det ≤ 0)")
    return target


def check_limits(limits: torch.Tensor) -> torch.Tensor:
    if not isinstance(limits, torch.Tensor) or tuple(limits.shape) != (7, 2):
        raise ValueError(f"limits must be a (7, 2) tensor, got {getattr(limits, 'shape', type(limits).__name__)}")
    lim = limits.double()
    if not torch.isfinite(lim).all() or (lim[:, 1] <= lim[:, 0]).any() or (lim[:, 1] - lim[:, 0] > 2 * math.pi).any():
        raise ValueError("limits must be finite with lo < hi and hi − lo ≤ 2π for every joint")
    return lim


def q7_samples(batch: int, num: int, lo: float, hi: float, generator: torch.Generator) -> torch.Tensor:
    """(batch, num) q7 values, one uniform draw in each of ``num`` equal bins of [lo, hi], in random order."""
    dev = generator.device
    jitter = torch.rand(batch, num, generator=generator, dtype=torch.float64, device=dev)
    order = torch.rand(batch, num, generator=generator, dtype=torch.float64, device=dev).argsort(dim=-1)
    return lo + (order + jitter) * ((hi - lo) / max(num, 1))


def _greedy_distinct(q: torch.Tensor, ok: torch.Tensor, k: int,
                     min_distance: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per row, walk candidates (B, N, 7) in order and keep each ok one farther than min_distance from all kept.

    Returns indices (B, k) into N and their validity (B, k). Vectorised over B; k iterations.
    """
    rows = torch.arange(q.shape[0], device=q.device)
    avail = ok.clone()
    picks, found = [], []
    for _ in range(k):
        has = avail.any(dim=1)
        idx = avail.to(torch.uint8).argmax(dim=1)  # first available candidate
        picks.append(idx)
        found.append(has)
        near = (q - q[rows, idx][:, None]).norm(dim=-1) < min_distance
        avail = avail & ~near
        avail[rows, idx] = False
    return torch.stack(picks, 1), torch.stack(found, 1)


def ik_candidates(poses: torch.Tensor, q7: torch.Tensor, lim: torch.Tensor, refine_steps: int = 3):
    """The candidates of :func:`solve_ik` before its collision test, for right_gripper poses (B, 4, 4) and q7
    (B, S), float64: flat indices ``code`` (M,) into (B, S·8), ascending, joints (M, 7), position / orientation
    errors (M,) and ``good`` (M,) (inside ``lim`` (7, 2), within 1 mm and 1°)."""
    offset = RIGHT_GRIPPER_FROM_LINK8.to(poses.device)
    inv = torch.eye(4, dtype=torch.float64, device=poses.device)        # (link8 → right_gripper)⁻¹, rigid
    inv[:3, :3] = offset[:3, :3].T
    inv[:3, 3] = -offset[:3, :3].T @ offset[:3, 3]
    code, cand = _sparse_analytic_ik(poses @ inv, q7, lim)
    goal = poses[code // (8 * q7.shape[1])]
    pos, ang = pose_error(fk(cand), goal)
    loose = (pos > 1e-5) | (ang > 1e-3)                                 # near singularities
    if refine_steps and loose.any():
        cand[loose] = refine_ik(cand[loose], goal[loose], refine_steps)
        pos[loose], ang[loose] = pose_error(fk(cand[loose]), goal[loose])
    good = (pos <= POSITION_TOLERANCE) & (ang <= ORIENTATION_TOLERANCE_DEG)
    good &= ((cand >= lim[:, 0]) & (cand <= lim[:, 1])).all(-1)
    return code, cand, pos, ang, good


def _candidates(poses: torch.Tensor, q7: torch.Tensor, lim: torch.Tensor, refine_steps: int,
                collision_fn: Callable[[torch.Tensor], torch.Tensor] | None, out_dtype: torch.dtype):
    """Dense (B, N = S·8) candidates for right_gripper poses (B, 4, 4) and q7 (B, S), float64.

    Returns q (B, N, 7) (NaN where missing), accepted (B, N), position error (B, N), orientation error (B, N).
    """
    batch, num = q7.shape
    device = poses.device
    code, cand, pos, ang, good = ik_candidates(poses, q7, lim, refine_steps)
    if collision_fn is not None and good.any():
        hit = collision_fn(cand[good].to(out_dtype))
        if not isinstance(hit, torch.Tensor) or tuple(hit.shape) != (int(good.sum()),):
            raise ValueError(f"collision_fn must map (N, 7) to an (N,) bool tensor, got {getattr(hit, 'shape', hit)!r}")
        good[good.clone()] = ~hit.to(device=device, dtype=torch.bool)
    code, cand, pos, ang = code[good], cand[good], pos[good], ang[good]
    size = batch * num * 8
    q = torch.full((size, 7), math.nan, dtype=torch.float64, device=device)
    accepted = torch.zeros(size, dtype=torch.bool, device=device)
    pos_all = torch.full((size,), math.nan, dtype=torch.float64, device=device)
    ang_all = pos_all.clone()
    q[code], accepted[code], pos_all[code], ang_all[code] = cand, True, pos, ang
    return q.view(batch, -1, 7), accepted.view(batch, -1), pos_all.view(batch, -1), ang_all.view(batch, -1)


def _select(q, accepted, pos, ang, ref, k: int, min_distance: float):
    """Sort candidates by distance to ref (if any), pick k pairwise-distinct ones; NaN-fill missing slots."""
    if ref is not None:
        key = torch.where(accepted, (q - ref[:, None]).norm(dim=-1), math.inf)
        order = key.argsort(dim=1, stable=True)
        q = q.gather(1, order[..., None].expand_as(q))
        accepted, pos, ang = accepted.gather(1, order), pos.gather(1, order), ang.gather(1, order)
    idx, found = _greedy_distinct(q, accepted, k, min_distance)
    rows = torch.arange(q.shape[0], device=q.device)[:, None]
    return (torch.where(found[..., None], q[rows, idx], math.nan), found,
            torch.where(found, pos[rows, idx], math.nan), torch.where(found, ang[rows, idx], math.nan))


def solve_ik(target: torch.Tensor, num_solutions: int = 8, reference: torch.Tensor | None = None,
             collision_fn: Callable[[torch.Tensor], torch.Tensor] | None = None, min_distance: float = 0.1,
             num_q7_samples: int = 32, seed: int | torch.Generator | None = None,
             limits: torch.Tensor = JOINT_LIMITS, device: torch.device | str | None = None,
             retry_q7_samples: int = 256, refine_steps: int = 3) -> IKResult:
    """Up to ``num_solutions`` distinct IK solutions per right_gripper target pose.

    target (B, 4, 4) or (4, 4). For each target, q7 takes ``num_q7_samples`` stratified random values in its
    limits (the first is the reference's q7 when a reference is given); each gives up to 8 closed-form
    solutions (:func:`analytic_ik`). Targets left with fewer than ``num_solutions`` are solved again with
    ``retry_q7_samples`` more samples (0 disables; this rescues targets whose feasible q7 range is narrow).
    Solutions off by more than 1e-5 m / 1e-3° (near singularities) get ``refine_steps`` damped Newton steps.
    Accepted: inside ``limits``, within 1 mm and 1° (float64 FK), and not flagged by ``collision_fn``
    ((N, 7) tensor → (N,) bool, True = in collision). Accepted candidates are sorted by joint-space L2 distance
    to ``reference`` ((7,) or (B, 7)), or kept in q7-sample order without one, and picked greedily so that
    returned solutions are pairwise ≥ ``min_distance`` apart (radians, L2). Unreachable targets give valid
    all False. ``seed`` None means seed 0 (deterministic by default). Output dtype is the target's; a (4, 4)
    target gives a batch of 1.
    """
    _check_target(target)
    for name, value, low in (("num_solutions", num_solutions, 1), ("num_q7_samples", num_q7_samples, 1),
                             ("retry_q7_samples", retry_q7_samples, 0), ("refine_steps", refine_steps, 0)):
        check_int(name, value, low)
    check_number("min_distance", min_distance, minimum=0)
    if collision_fn is not None and not callable(collision_fn):
        raise ValueError("collision_fn must be callable (N, 7) tensor → (N,) bool tensor")
    device = torch.device(device) if device is not None else target.device
    lim = check_limits(limits).to(device)
    out_dtype = target.dtype
    poses = target.to(device=device, dtype=torch.float64).reshape(-1, 4, 4)
    batch = poses.shape[0]
    ref = None
    if reference is not None:
        if not isinstance(reference, torch.Tensor) or not reference.is_floating_point():
            raise ValueError("reference must be a floating torch.Tensor of shape (7,) or (B, 7)")
        if tuple(reference.shape) not in ((7,), (batch, 7)):
            raise ValueError(f"reference must have shape (7,) or ({batch}, 7), got {tuple(reference.shape)}")
        if not torch.isfinite(reference).all():
            raise ValueError("reference contains NaN or inf")
        ref = reference.to(device=device, dtype=torch.float64).expand(batch, 7)
    if isinstance(seed, torch.Generator):
        generator = seed
    else:
        generator = torch.Generator().manual_seed(0 if seed is None else int(seed))

    lo7, hi7 = float(lim[6, 0]), float(lim[6, 1])
    q7 = q7_samples(batch, num_q7_samples - (ref is not None), lo7, hi7, generator).to(device)
    if ref is not None:
        q7 = torch.cat([ref[:, 6:].clamp(lo7, hi7), q7], dim=1)
    cands = _candidates(poses, q7, lim, refine_steps, collision_fn, out_dtype)
    q, found, pos, ang = _select(*cands, ref, num_solutions, min_distance)

    retry = (found.sum(1) < num_solutions).nonzero()[:, 0]
    if retry_q7_samples and len(retry):
        q7 = q7_samples(len(retry), retry_q7_samples, lo7, hi7, generator).to(device)
        more = _candidates(poses[retry], q7, lim, refine_steps, collision_fn, out_dtype)
        merged = (torch.cat([a[retry], b], dim=1) for a, b in zip(cands, more))
        q[retry], found[retry], pos[retry], ang[retry] = _select(
            *merged, None if ref is None else ref[retry], num_solutions, min_distance)
    return IKResult(q=q.to(out_dtype), valid=found, position_error=pos.to(out_dtype),
                    orientation_error_deg=ang.to(out_dtype))


def _random_reachable_targets(num: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(num, 7) configs uniform in JOINT_LIMITS and their right_gripper poses (num, 4, 4), float64."""
    gen = torch.Generator().manual_seed(seed)
    lo, hi = JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1]
    q = lo + (hi - lo) * torch.rand(num, 7, generator=gen, dtype=torch.float64)
    return q, fk(q)


def _pytorch_kinematics_ik(targets: torch.Tensor, num_solutions: int, num_retries: int, seed: int,
                           min_distance: float = 0.1) -> tuple[float, torch.Tensor]:
    """pytorch-kinematics PseudoInverseIK on link8 poses (float32, real limits): seconds, distinct count (B,)."""
    import logging

    import pytorch_kinematics as pk

    from raft_gym.robot.franka import URDF_PATH

    logging.getLogger("pytorch_kinematics").setLevel(logging.ERROR)
    chain = pk.build_serial_chain_from_urdf(URDF_PATH.read_bytes(), "panda_link8")
    link8 = targets @ torch.linalg.inv(RIGHT_GRIPPER_FROM_LINK8)
    torch.manual_seed(seed)  # PseudoInverseIK samples its retry configs from the global generator
    solver = pk.PseudoInverseIK(chain, num_retries=num_retries, joint_limits=JOINT_LIMITS.float(),
                                pos_tolerance=POSITION_TOLERANCE, rot_tolerance=math.radians(ORIENTATION_TOLERANCE_DEG))
    start = time.perf_counter()
    sol = solver.solve(pk.Transform3d(matrix=link8.float()))
    seconds = time.perf_counter() - start
    q = sol.solutions.double()                                           # (B, R, 7)
    pos, ang = pose_error(fk(q), targets[:, None])
    ok = (pos <= POSITION_TOLERANCE) & (ang <= ORIENTATION_TOLERANCE_DEG)
    ok &= ((q >= JOINT_LIMITS[:, 0]) & (q <= JOINT_LIMITS[:, 1])).all(-1)
    _, found = _greedy_distinct(q, ok, num_solutions, min_distance)
    return seconds, found.sum(1)


def benchmark_ik(num_targets: int = 256, num_solutions: int = 8, seed: int = 0,
                 compare_pytorch_kinematics: bool = False, pk_retries: int = 64) -> dict:
    """Time :func:`solve_ik` on one batch of random reachable targets (fk of configs uniform in the limits).

    Returns ms_per_target (wall clock of one batched call after a warm-up, median of 3), frac_with_k (fraction
    of targets with ``num_solutions`` distinct valid solutions), mean_solutions. With
    ``compare_pytorch_kinematics``, also pk_ms_per_target / pk_frac_with_k / pk_mean_solutions for
    pytorch-kinematics' PseudoInverseIK (``pk_retries`` random starts per target, same acceptance rules).
    """
    check_int("num_targets", num_targets, 1)
    _, targets = _random_reachable_targets(num_targets, seed)
    solve_ik(targets[: min(8, num_targets)], num_solutions=num_solutions, seed=seed)
    times = []
    for _ in range(3):
        start = time.perf_counter()
        result = solve_ik(targets, num_solutions=num_solutions, seed=seed)
        times.append(time.perf_counter() - start)
    count = result.valid.sum(1)
    out = {"num_targets": num_targets, "num_solutions": num_solutions,
           "ms_per_target": 1e3 * sorted(times)[1] / num_targets,
           "frac_with_k": float((count >= num_solutions).double().mean()),
           "mean_solutions": float(count.double().mean())}
    if compare_pytorch_kinematics:
        seconds, pk_count = _pytorch_kinematics_ik(targets, num_solutions, pk_retries, seed)
        out.update(pk_ms_per_target=1e3 * seconds / num_targets,
                   pk_frac_with_k=float((pk_count >= num_solutions).double().mean()),
                   pk_mean_solutions=float(pk_count.double().mean()), pk_retries=pk_retries)
    return out
