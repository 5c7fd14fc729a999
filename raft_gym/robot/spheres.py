"""Collision spheres of the Panda: scene clearance geometry and MπNets' sphere self-collision checker.

* ``data/collision_spheres.json`` (scene set, :func:`load_collision_spheres`): our own fit
  (``scripts/fit_collision_spheres.py``, link name → [[x, y, z, r], ...] in the link frame) to pybullet's
  collision shape of ``panda.urdf`` (one convex hull per link plus bullet's 1 mm margin, fingers at
  FINGER_OPENING). It is conservative: every point of that shape lies inside a sphere of its link, so spheres
  free ⇒ pybullet free. It gives the reward's signed clearance and the fast screens; it decides nothing.
* ``data/mpinets_self_collision_spheres.json`` (self set, :func:`load_self_collision_spheres`): the 56 spheres
  of MπNets' self-collision checker (benchmark spec §7.2; robofin ``SELF_COLLISION_SPHERES``, from NVlabs
  STORM's ``franka_real_robot.yml``), part of MπNets' validity rule (:mod:`raft_gym.sim.verifier`).

Self collision (spec §7.2): links are ordered link0..link7, hand (the fingers belong with the hand; link8 has
no geometry, so link7–hand count as adjacent); pairs of spheres on the same or adjacent links are skipped, and
a configuration self-collides iff some other pair has ‖c_i − c_j‖ < r_i + r_j.
"""
from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from raft_gym.robot.franka import FINGER_OPENING, LINK_NAMES, check_q, joint_table

__all__ = ["SphereModel", "load_collision_spheres", "load_self_collision_spheres", "self_collision",
           "SPHERES_PATH", "SELF_SPHERES_PATH", "SELF_COLLISION_ORDER"]

SPHERES_PATH = Path(__file__).with_name("data") / "collision_spheres.json"
SELF_SPHERES_PATH = Path(__file__).with_name("data") / "mpinets_self_collision_spheres.json"
BASE_LINK = "panda_link0"
#: Self-collision order of the links; a link absent here (fingers) takes the index of the hand.
SELF_COLLISION_ORDER = ("panda_link0", "panda_link1", "panda_link2", "panda_link3", "panda_link4",
                        "panda_link5", "panda_link6", "panda_link7", "panda_hand")
_SELF_GROUP = {**{n: i for i, n in enumerate(SELF_COLLISION_ORDER)},
               "panda_leftfinger": 8, "panda_rightfinger": 8}


class SphereModel:
    """Spheres of the robot, S in all, ordered by link (LINK_NAMES order).

    Attributes (float64 / long, CPU; per-device copies are cached on use):
    ``link_names`` (L,) links owning spheres; ``local_centers`` (S, 3) in the link frames; ``radii`` (S,);
    ``link_index`` (S,) into ``link_names``; ``is_base`` (S,) bool; ``self_pairs`` (Q, 2) sphere index pairs
    that the self-collision check tests (precomputed once).
    """

    def __init__(self, spheres: dict[str, list[list[float]]]):
        unknown = set(spheres) - set(LINK_NAMES)
        if unknown:
            raise ValueError(f"unknown link names in sphere data: {sorted(unknown)}")
        self.link_names = tuple(n for n in LINK_NAMES if spheres.get(n))
        if not self.link_names:
            raise ValueError("sphere data holds no spheres")
        rows, owner = [], []
        for li, name in enumerate(self.link_names):
            data = torch.as_tensor(spheres[name], dtype=torch.float64)
            if data.ndim != 2 or data.shape[1] != 4 or not torch.isfinite(data).all() or (data[:, 3] <= 0).any():
                raise ValueError(f"spheres of {name} must be rows [x, y, z, r > 0], got shape {tuple(data.shape)}")
            rows.append(data)
            owner += [li] * len(data)
        data = torch.cat(rows)
        self.local_centers, self.radii = data[:, :3].contiguous(), data[:, 3].contiguous()
        self.link_index = torch.tensor(owner, dtype=torch.long)
        self.is_base = torch.tensor([self.link_names[i] == BASE_LINK for i in owner])
        group = torch.tensor([_SELF_GROUP[self.link_names[i]] for i in owner])
        i, j = torch.triu_indices(len(owner), len(owner), offset=1)
        far = (group[i] - group[j]).abs() > 1
        self.self_pairs = torch.stack([i[far], j[far]], 1)
        self._cache: dict = {}

    @property
    def num_spheres(self) -> int:
        return len(self.radii)

    def _tensors(self, dtype: torch.dtype, device: torch.device) -> dict:
        key = (dtype, device)
        if key not in self._cache:
            self._cache[key] = _device_constants(self, dtype, device)
        return self._cache[key]

    def radii_like(self, ref: torch.Tensor, include_base: bool = True) -> torch.Tensor:
        """Radii (S,) (or without the base spheres) in ``ref``'s dtype and device."""
        t = self._tensors(ref.dtype, ref.device)
        return t["radii"] if include_base else t["radii"][t["non_base"]]

    def centers(self, q: torch.Tensor, include_base: bool = True) -> torch.Tensor:
        """Sphere centres (..., S, 3) in the base frame at joint configurations q (..., 7).

        Same values as ``link_poses(q)[link] · local centre`` (tested), by a fused chain with few, batched
        ops (for one configuration link_poses costs ~0.7 ms, this ~0.2 ms; 2× faster in batches): every sphere is re-expressed
        once in the frame of the last revolute joint before it (hand and finger spheres in link7's frame),
        the seven joint rotations are built at once by Rodrigues, ``Aᵢ Rot(qᵢ) = A₀ᵢ + sin qᵢ A₁ᵢ +
        (1 − cos qᵢ) A₂ᵢ``, chained by 7 products, and applied to all spheres at once.
        ``include_base=False`` drops the base (link0) spheres: the base is fixed and never collides with
        static primitives in bullet. Results do not depend on how a batch is tiled.
        """
        check_q(q)
        t = self._tensors(q.dtype, q.device)
        lead, qf = q.shape[:-1], q.reshape(-1, 7)
        s, c = torch.sin(qf)[..., None, None], (1 - torch.cos(qf))[..., None, None]
        local = t["a0"] + s * t["a1"] + c * t["a2"]  # (n, 7, 3, 3): joint origin rotation · Rot(q_i)
        rots, trans, parts = [], [], []
        for i, parent in enumerate(t["parents"]):
            if parent < 0:
                rots.append(local[:, i])
                trans.append(t["at"][i].expand(qf.shape[0], 3))
            else:
                rots.append(rots[parent] @ local[:, i])
                trans.append(trans[parent] + rots[parent] @ t["at"][i])
            if t["frame_local"][i].shape[0]:
                parts.append(t["frame_local"][i] @ rots[i].transpose(-1, -2) + trans[i][:, None])
        out = torch.cat(parts, 1)
        if include_base:
            out = torch.cat([t["base_centers"].expand(qf.shape[0], -1, 3), out], 1)
        return out.reshape(*lead, out.shape[-2], 3)

    def chain_arrays(self) -> dict:
        """The fused chain of :meth:`centers` as float64 numpy arrays (for the compiled passes of
        :mod:`raft_gym.geometry.sphere_kernel`): joint constants ``a0``, ``a1``, ``a2`` (7, 3, 3), ``at`` (7, 3),
        ``parents`` (7,); per sphere, in this model's order, its centre ``points`` (S, 3) in its joint frame and
        ``frames`` (S,) (−1: the fixed base)."""
        t = self._tensors(torch.float64, torch.device("cpu"))
        frames = [-1] * len(t["base_centers"]) + [f for f, x in enumerate(t["frame_local"]) for _ in range(len(x))]
        return {**{k: t[k].numpy().copy() for k in ("a0", "a1", "a2", "at")},
                "parents": np.array(t["parents"], dtype=np.int64),
                "points": torch.cat([t["base_centers"], *t["frame_local"]]).numpy().copy(),
                "frames": np.array(frames, dtype=np.int64)}

    def self_distance(self, q: torch.Tensor, chunk_size: int = 2048) -> torch.Tensor:
        """(...,) min over non-adjacent sphere pairs of ‖c_i − c_j‖ − r_i − r_j (< 0 ⇔ self collision).

        Tiled over ``chunk_size`` configurations (a tile holds chunk_size · S² distances).
        """
        t = self._tensors(q.dtype, q.device)
        flat = q.reshape(-1, 7)
        if len(t["pairs"]) == 0:
            return q.new_full(q.shape[:-1], float("inf"))
        out = q.new_empty(flat.shape[0])
        for s in range(0, flat.shape[0], chunk_size):
            c = self.centers(flat[s:s + chunk_size])
            # All S×S centre distances at once (exact, no matmul trick), unchecked pairs pushed to +inf:
            # 2× faster than gathering the checked pairs.
            dist = torch.cdist(c, c, compute_mode="donot_use_mm_for_euclid_dist")
            out[s:s + chunk_size] = (dist - t["pair_offset"]).flatten(1).amin(-1)
        return out.reshape(q.shape[:-1])

    def self_collision(self, q: torch.Tensor) -> torch.Tensor:
        """(...,) bool: some sphere pair on non-adjacent links overlaps (‖c_i − c_j‖ < r_i + r_j)."""
        return self.self_distance(q) < 0


def _device_constants(model: SphereModel, dtype: torch.dtype, device: torch.device) -> dict:
    """Per (dtype, device): radii, self pairs and the fused-chain constants of :meth:`SphereModel.centers`."""
    table = joint_table()
    names = [row[1] for row in table]
    frame_of, offset = {}, {}  # link → (revolute frame index or -1 for the base, 4×4 frame→link transform)
    joints = []  # per revolute joint: (parent frame, A = parent offset · origin, axis)
    for parent, name, origin, kind, axis, jidx in table:
        if parent < 0:
            frame_of[name], offset[name] = -1, origin
            continue
        pname = names[parent]
        a = offset[pname] @ origin
        if kind == "revolute":
            if jidx != len(joints):
                raise ValueError(f"joint of {name} is not the next arm joint")
            joints.append((frame_of[pname], a, np.asarray(axis, dtype=np.float64)))
            frame_of[name], offset[name] = len(joints) - 1, np.eye(4)
        else:  # fixed, or a finger at its fixed opening
            slide = np.eye(4)
            if kind == "prismatic":
                slide[:3, 3] = np.asarray(axis) * FINGER_OPENING
            frame_of[name], offset[name] = frame_of[pname], a @ slide
    a0, a1, a2 = [], [], []
    for _, a, axis in joints:
        k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
        a0.append(a[:3, :3]), a1.append(a[:3, :3] @ k), a2.append(a[:3, :3] @ k @ k)
    local = model.local_centers.numpy()
    owner = [model.link_names[i] for i in model.link_index.tolist()]
    expressed = np.stack([offset[n][:3, :3] @ c + offset[n][:3, 3] for n, c in zip(owner, local)])
    frames = np.array([frame_of[n] for n in owner])
    if (np.diff(frames) < 0).any():
        raise ValueError("spheres must be ordered by their joint frame (base first)")
    frame_local = [expressed[frames == f] for f in range(len(joints))]
    as_t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64).to(dtype=dtype, device=device)  # noqa: E731
    radii, pairs = as_t(model.radii), model.self_pairs.to(device)
    return dict(a0=as_t(a0), a1=as_t(a1), a2=as_t(a2), at=as_t([a[:3, 3] for _, a, _ in joints]),
                parents=[p for p, _, _ in joints], frame_local=[as_t(x).reshape(-1, 3) for x in frame_local],
                base_centers=as_t(expressed[frames < 0]).reshape(-1, 3),
                radii=radii, non_base=(~model.is_base).nonzero().flatten().to(device), pairs=pairs,
                pair_offset=_pair_offset(radii, pairs))


def _pair_offset(radii: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
    """(S, S): r_i + r_j for a checked pair (i, j), −inf elsewhere, so ‖c_i − c_j‖ − offset is +inf there."""
    offset = torch.full((len(radii), len(radii)), -torch.inf, dtype=radii.dtype, device=radii.device)
    offset[pairs[:, 0], pairs[:, 1]] = radii[pairs[:, 0]] + radii[pairs[:, 1]]
    return offset


@lru_cache(maxsize=4)
def load_collision_spheres(path: str | Path = SPHERES_PATH) -> SphereModel:
    """The SphereModel of ``path`` (default: the bundled fit), parsed once and cached."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"collision sphere file not found: {path}")
    return SphereModel(json.loads(path.read_text()))


def load_self_collision_spheres() -> SphereModel:
    """MπNets' self-collision SphereModel (spec §7.2), parsed once and cached."""
    return load_collision_spheres(SELF_SPHERES_PATH)


def self_collision(q: torch.Tensor, spheres: SphereModel | None = None) -> torch.Tensor:
    """(...,) bool: MπNets' self-collision spheres (or ``spheres``) overlap on non-adjacent links at q (..., 7)."""
    return (load_self_collision_spheres() if spheres is None else spheres).self_collision(q)
