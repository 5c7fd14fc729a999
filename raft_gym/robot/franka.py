"""Franka Panda kinematics: constants, batched forward kinematics and the geometric Jacobian.

The robot is pybullet_data's ``franka_panda/panda.urdf``, parsed once by pytorch-kinematics. Its joint
origins and axes are copied into a small table of float64 transforms, and FK is composed here with
batched matmuls (faster than walking the chain per call, and dtype/device follow the input ``q``).

Frames (benchmark spec §2.1, robofin v0.0.1 ``EFF_T_LIST``)::

    panda_link8   = link7 · Trans(0, 0, 0.107)
    panda_hand    = link8 · Rz(−π/4)
    right_gripper = link8 · Trans(0, 0, 0.1) · Rz(3π/4)      (every target, metric and IK uses this)

pybullet_data's URDF agrees with robofin's on link8 and the hand (``panda_joint8`` xyz 0 0 0.107,
``panda_hand_joint`` rpy 0 0 −0.785398). It has no ``right_gripper`` link, so that frame is applied
here as a fixed offset of link8; its ``panda_grasptarget`` (hand · Trans(0, 0, 0.105)) is not used.
Its ``<limit>`` tags are wider than the published limits (e.g. j1 ±2.9671); the published limits are
the URDF's ``safety_controller`` soft limits, which are what we use.
"""
from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "URDF_PATH", "JOINT_NAMES", "LINK_NAMES", "ARM_LINK_NAMES", "JOINT_LIMITS", "PUBLISHED_JOINT_LIMITS",
    "VELOCITY_LIMITS", "ACCELERATION_LIMITS", "JERK_LIMITS", "NEUTRAL", "FINGER_OPENING", "RIGHT_GRIPPER_FROM_LINK8",
    "fk", "link_poses", "jacobian", "normalize_joints", "unnormalize_joints", "within_limits", "check_q",
    "joint_table",
]


def _urdf_path() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"


URDF_PATH: Path = _urdf_path()
JOINT_NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
ARM_LINK_NAMES = tuple(f"panda_link{i}" for i in range(9)) + ("panda_hand",)
LINK_NAMES = ARM_LINK_NAMES + ("panda_leftfinger", "panda_rightfinger")

# "Real" limits (robofin v0.0.1 FrankaRealRobot): data generation, IK, planner bounds, normalisation.
JOINT_LIMITS = torch.tensor(
    [[-2.8973, 2.8973], [-1.7628, 1.7628], [-2.8973, 2.8973], [-3.0718, -0.0698],
     [-2.8973, 2.8973], [0.05, 3.75], [-2.8973, 2.8973]], dtype=torch.float64)
# Published limits (Franka datasheet; the URDF soft limits): what the evaluator checks (spec §6.2).
PUBLISHED_JOINT_LIMITS = torch.tensor(
    [[-2.8973, 2.8973], [-1.7628, 1.7628], [-2.8973, 2.8973], [-3.0718, -0.0698],
     [-2.8973, 2.8973], [-0.0175, 3.7525], [-2.8973, 2.8973]], dtype=torch.float64)
VELOCITY_LIMITS = torch.tensor([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61], dtype=torch.float64)
ACCELERATION_LIMITS = torch.tensor([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0], dtype=torch.float64)
JERK_LIMITS = torch.tensor([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0], dtype=torch.float64)
NEUTRAL = torch.tensor([-0.017792, -0.760124, 0.019783, -2.342050, 0.029841, 1.541194, 0.753449],
                       dtype=torch.float64)
FINGER_OPENING = 0.025  # metres, each finger; fixed everywhere in the benchmark


def _rz(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    return m


_trans_z = np.eye(4)
_trans_z[2, 3] = 0.1
RIGHT_GRIPPER_FROM_LINK8 = torch.tensor(_trans_z @ _rz(3 * math.pi / 4), dtype=torch.float64)


@lru_cache(maxsize=1)
def joint_table():
    """(parent index, child name, origin 4×4, kind, axis, joint index) per link, in topological order.

    Parsed once from the URDF by pytorch-kinematics. kind ∈ {"fixed", "revolute", "prismatic"};
    joint index is 0..6 for arm joints, -1 for fixed joints and the fingers (held at FINGER_OPENING).
    """
    import pytorch_kinematics as pk
    from pytorch_kinematics.urdf_parser_py.xml_reflection import core as urdf_xml

    # pybullet's URDF carries <material> inside <collision> and <contact> tags, which the parser
    # reports on stderr as unknown; they carry no kinematics, so those reports are silenced.
    report, urdf_xml.on_error = urdf_xml.on_error, lambda message: None
    try:
        chain = pk.build_chain_from_urdf(URDF_PATH.read_bytes())
    finally:
        urdf_xml.on_error = report
    rows, names = [], []

    def visit(frame, parent_idx):
        if frame.link.name in LINK_NAMES:
            joint = frame.joint
            origin = np.eye(4) if joint.offset is None else joint.offset.get_matrix()[0].double().numpy()
            kind = "fixed" if parent_idx < 0 else joint.joint_type
            jidx = JOINT_NAMES.index(joint.name) if joint.name in JOINT_NAMES else -1
            rows.append((parent_idx, frame.link.name, origin, kind, joint.axis.double().numpy(), jidx))
            names.append(frame.link.name)
            parent_idx = len(rows) - 1
        for child in frame.children:
            visit(child, parent_idx)

    visit(chain._root, -1)
    assert tuple(names) == LINK_NAMES, names
    return tuple(rows)


def check_q(q: torch.Tensor, name: str = "q") -> torch.Tensor:
    """Validate a (..., 7) joint tensor: floating dtype, last dim 7, all finite."""
    if not isinstance(q, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(q).__name__}")
    if q.ndim == 0 or q.shape[-1] != 7:
        raise ValueError(f"{name} must have shape (..., 7), got {tuple(q.shape)}")
    if not q.is_floating_point():
        raise ValueError(f"{name} must be a floating tensor, got dtype {q.dtype}")
    if not torch.isfinite(q).all():
        raise ValueError(f"{name} contains NaN or inf")
    return q


def _axis_motion(kind: str, axis: np.ndarray, value: torch.Tensor) -> torch.Tensor:
    """4×4 transform of a joint at ``value`` (..., ) about/along the unit ``axis``."""
    shape = value.shape
    out = torch.zeros(*shape, 4, 4, dtype=value.dtype, device=value.device)
    out[..., 3, 3] = 1.0
    a = torch.as_tensor(axis, dtype=value.dtype, device=value.device)
    if kind == "prismatic":
        out[..., 0, 0] = out[..., 1, 1] = out[..., 2, 2] = 1.0
        out[..., :3, 3] = value[..., None] * a
        return out
    # Rodrigues: R = I + sin θ K + (1 − cos θ) K².
    k = torch.zeros(3, 3, dtype=value.dtype, device=value.device)
    k[0, 1], k[0, 2], k[1, 0], k[1, 2], k[2, 0], k[2, 1] = -a[2], a[1], a[2], -a[0], -a[1], a[0]
    s, c = torch.sin(value)[..., None, None], torch.cos(value)[..., None, None]
    eye = torch.eye(3, dtype=value.dtype, device=value.device)
    out[..., :3, :3] = eye + s * k + (1 - c) * (k @ k)
    return out


def link_poses(q: torch.Tensor) -> dict[str, torch.Tensor]:
    """Poses of every link in LINK_NAMES in the base frame, each (..., 4, 4); fingers at FINGER_OPENING."""
    check_q(q)
    table = joint_table()
    poses: list[torch.Tensor] = []
    for parent, _, origin, kind, axis, jidx in table:
        origin_t = torch.as_tensor(origin, dtype=q.dtype, device=q.device)
        if parent < 0:
            pose = origin_t.expand(*q.shape[:-1], 4, 4)
        else:
            pose = poses[parent] @ origin_t
            if kind != "fixed":
                value = q[..., jidx] if jidx >= 0 else torch.full_like(q[..., 0], FINGER_OPENING)
                pose = pose @ _axis_motion(kind, axis, value)
        poses.append(pose)
    return dict(zip(LINK_NAMES, poses))


def _arm_chain(q: torch.Tensor) -> list[torch.Tensor]:
    """Poses of link1..link7 (the frames whose z axes are the joint axes) and link8, fast path for fk."""
    table = joint_table()
    pose = None
    frames = []
    for parent, name, origin, kind, axis, jidx in table[1:9]:  # link1 .. link8
        origin_t = torch.as_tensor(origin, dtype=q.dtype, device=q.device)
        step = origin_t if kind == "fixed" else origin_t @ _axis_motion(kind, axis, q[..., jidx])
        pose = step.expand(*q.shape[:-1], 4, 4) if pose is None else pose @ step
        frames.append(pose)
    return frames


def fk(q: torch.Tensor, frame: str = "right_gripper") -> torch.Tensor:
    """Pose (..., 4, 4) of ``frame`` ∈ {"right_gripper", "panda_link8", "panda_hand"} or any link name."""
    check_q(q)
    if frame in ("right_gripper", "panda_link8"):
        link8 = _arm_chain(q)[-1]
        if frame == "panda_link8":
            return link8
        return link8 @ RIGHT_GRIPPER_FROM_LINK8.to(dtype=q.dtype, device=q.device)
    poses = link_poses(q)
    if frame not in poses:
        raise ValueError(f"unknown frame {frame!r}; valid: right_gripper, {', '.join(LINK_NAMES)}")
    return poses[frame]


def jacobian(q: torch.Tensor) -> torch.Tensor:
    """Geometric Jacobian (..., 6, 7) of ``right_gripper`` in the base frame, rows (v; ω).

    Column i is (z_i × (p_ee − p_i); z_i), with z_i, p_i the axis and origin of joint i.
    """
    check_q(q)
    frames = _arm_chain(q)
    ee = (frames[-1] @ RIGHT_GRIPPER_FROM_LINK8.to(dtype=q.dtype, device=q.device))[..., :3, 3]
    joints = torch.stack(frames[:7], dim=-3)  # (..., 7, 4, 4): joint i rotates about z of link i+1
    z = joints[..., :3, 2]
    p = joints[..., :3, 3]
    lin = torch.cross(z, ee[..., None, :] - p, dim=-1)
    return torch.cat([lin, z], dim=-1).transpose(-1, -2)


def _limits_like(q: torch.Tensor, limits: torch.Tensor) -> torch.Tensor:
    return limits.to(dtype=q.dtype, device=q.device)


def normalize_joints(q: torch.Tensor, limits: torch.Tensor = JOINT_LIMITS) -> torch.Tensor:
    """q_norm = 2 (q − lo) / (hi − lo) − 1, with the real limits by default (spec §5.3)."""
    lim = _limits_like(check_q(q), limits)
    return 2 * (q - lim[:, 0]) / (lim[:, 1] - lim[:, 0]) - 1


def unnormalize_joints(q_norm: torch.Tensor, limits: torch.Tensor = JOINT_LIMITS) -> torch.Tensor:
    """Inverse of :func:`normalize_joints`."""
    lim = _limits_like(check_q(q_norm, "q_norm"), limits)
    return (q_norm + 1) / 2 * (lim[:, 1] - lim[:, 0]) + lim[:, 0]


def within_limits(q: torch.Tensor, limits: torch.Tensor = PUBLISHED_JOINT_LIMITS, tol: float = 1e-5) -> torch.Tensor:
    """(...,) bool: every joint inside ``limits`` ± tol (the evaluator uses published limits, spec §6.2)."""
    lim = _limits_like(check_q(q), limits)
    return ((q >= lim[:, 0] - tol) & (q <= lim[:, 1] + tol)).all(dim=-1)
