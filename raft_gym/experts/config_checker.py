"""Collision validity of configurations and straight joint-space motions for the global expert
(:class:`ConfigChecker`: sphere models where they are sure, pybullet for the rest), and the motion sampling
helpers that the point-cloud expert's checker shares (:func:`interpolate_motion`, :func:`densify_path`,
:func:`segments_around`, :func:`check_configs`).
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch

from raft_gym.geometry import sphere_kernel
from raft_gym.geometry.sdf import PreparedScene, prepare_scene, scene_sdf
from raft_gym.robot import LINK_NAMES
from raft_gym.robot.spheres import SphereModel, load_collision_spheres, load_self_collision_spheres
from raft_gym.scene.primitives import Primitives
from raft_gym.sim.verifier import BulletVerifier
from raft_gym.validate import check_number, check_positive

__all__ = ["ConfigChecker", "RIGID_SELF_PAIR", "SceneAndSelfSpheres", "VOUCHED_SELF_GAP", "check_configs",
           "densify_path", "interpolate_motion", "segments_around"]


#: The self-sphere pair of links whose relative pose depends on q7 alone and that bullet never finds in contact:
#: MπNets' spheres of link6 and the hand are always < 6.2 mm apart (median 1.9 mm; overlapping for 38 % of the q7
#: range, a rule violation), while pybullet's low-detail hulls stay 27.9–28.2 mm apart over the whole q7 range and
#: neither model reports a link6–hand contact at 0.5 mrad steps (tests/raft_gym/test_expert_cost.py). So this
#: pair is decided by the spheres' sign alone, and it is left out of the self band that sends a configuration to
#: pybullet: before, it put every configuration in the band (bullet ran on ≈ 90 % of the sampled states).
RIGID_SELF_PAIR = ("panda_link6", "panda_hand")

#: m: where MπNets' self spheres (RIGID_SELF_PAIR left out) are at least this far apart, the high-detail bullet
#: model was found to have no self contact (none on the 57,555 such configurations among the 61,076 that the
#: expert asked pybullet about while planning 40 problems, ``benchmarks/bench_expert_tail.py self-band``), so
#: the checker vouches for it there — only while its own ``self_margin`` is at least this (a smaller margin
#: vouches for nothing)
VOUCHED_SELF_GAP = 0.02


def interpolate_motion(a: np.ndarray, b: np.ndarray, resolution: float, include_start: bool = False) -> np.ndarray:
    """Configurations along a → b with max joint step ≤ resolution (b included; a only if asked)."""
    n = max(1, math.ceil(float(np.abs(b - a).max()) / resolution))
    t = np.arange(0 if include_start else 1, n + 1)[:, None] / n
    return a + t * (b - a)


def check_configs(q) -> np.ndarray:
    """Configurations q as a contiguous float64 (N ≥ 1, 7) array; ValueError unless finite of that shape."""
    q = np.ascontiguousarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[0] < 1 or q.shape[1] != 7 or not np.isfinite(q).all():
        raise ValueError(f"configurations must be a finite (N >= 1, 7) array, got shape {q.shape}")
    return q


def densify_path(path: np.ndarray, resolution: float) -> np.ndarray:
    """path (K, 7) with every segment interpolated at ``resolution`` (all K points kept)."""
    return np.concatenate([path[:1]] + [interpolate_motion(a, b, resolution) for a, b in zip(path[:-1], path[1:])])


def segments_around(flagged: np.ndarray, first: int, count: int) -> np.ndarray:
    """Indices k (1 ≤ k < count) of the segments full[k − 1] → full[k] of a densified path of ``count``
    samples that touch a flagged sample (``flagged[i]`` is about sample first + i)."""
    around = np.flatnonzero(flagged) + first
    ends = np.unique(np.concatenate([around, around + 1]))
    return ends[(ends >= 1) & (ends < count)]



class SceneAndSelfSpheres:
    """The scene set (base spheres dropped) and the self set of spheres as one :class:`SphereModel`, so that
    one pass of its fused joint chain — the main per-call cost at planner batch sizes — serves both checks.
    ``clearance_and_self(q)`` gives the same values as ``config_clearance`` and ``self_distance``."""

    def __init__(self, scene: PreparedScene, dtype: torch.dtype, device: torch.device):
        scene_model, self_model = load_collision_spheres(), load_self_collision_spheres()
        rows, scene_idx, self_idx = {}, [], []
        for name in LINK_NAMES:  # SphereModel keeps the link order and the order within a link
            for model, sink in ((scene_model, scene_idx), (self_model, self_idx)):
                if name not in model.link_names:
                    continue
                mask = model.link_index == model.link_names.index(name)
                if model is scene_model:
                    mask &= ~model.is_base  # bullet never reports the fixed base against the scene
                start = sum(len(r) for r in rows.values())
                rows.setdefault(name, []).extend(
                    torch.cat([model.local_centers[mask], model.radii[mask, None]], 1).tolist())
                sink.extend(range(start, start + int(mask.sum())))
        self.model, self.scene = SphereModel(rows), scene
        as_t = lambda x: x.to(device=device, dtype=dtype)  # noqa: E731
        self.scene_idx, self.self_idx = torch.tensor(scene_idx, device=device), torch.tensor(self_idx, device=device)
        self.scene_radii = as_t(scene_model.radii[~scene_model.is_base])
        i, j = self_model.self_pairs.unbind(1)
        offset = torch.full((self_model.num_spheres,) * 2, -torch.inf, dtype=torch.float64)
        offset[i, j] = self_model.radii[i] + self_model.radii[j]
        self.pair_offset = as_t(offset)  # ‖c_i − c_j‖ − offset: the pair's gap, +inf for unchecked pairs
        link = [self_model.link_names[k] for k in self_model.link_index.tolist()]
        rigid = torch.tensor([{link[a], link[b]} == set(RIGID_SELF_PAIR) for a, b in zip(i.tolist(), j.tolist())],
                             dtype=torch.bool)
        band = offset.clone()
        band[i[rigid], j[rigid]] = -torch.inf
        self.band_offset = as_t(band)  # the same without the RIGID_SELF_PAIR pairs
        own = np.asarray(self_idx, dtype=np.int64)
        self.fast = sphere_kernel.SphereScreen(self.model, scene_idx, (own[i.numpy()], own[j.numpy()],
                                                                      offset[i, j].numpy(), ~rigid.numpy()))

    def screen(self, q: np.ndarray, planes: "sphere_kernel.ScenePlanes", cap: float, self_cap: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`clearance_self_and_band` by the compiled float64 screen (:mod:`raft_gym.geometry.sphere_kernel`)
        at configurations q (N, 7) float64 against the scene ``planes`` (float64 arrays of the same scene):
        the torch values to float32 rounding where they are below ``cap`` (clearance) / ``self_cap`` (self
        distances), values ≥ the cap elsewhere."""
        c = self.fast.centers(q)
        return (self.fast.clearance(c, planes, cap), *self.fast.gaps(c, self_cap))

    def clearance_and_self(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(scene clearance (N,), self distance (N,)) at configurations q (N, 7)."""
        return self.clearance_self_and_band(q)[:2]

    def clearance_self_and_band(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(scene clearance, self distance, self distance without the RIGID_SELF_PAIR pairs), each (N,), at
        configurations q (N, 7)."""
        c = self.model.centers(q)
        sc = c[:, self.scene_idx]
        clear = (scene_sdf(sc.reshape(1, -1, 3), self.scene).reshape(sc.shape[:2]) - self.scene_radii).amin(1)
        own = c[:, self.self_idx]
        dist = torch.cdist(own, own, compute_mode="donot_use_mm_for_euclid_dist").flatten(1)
        return clear, (dist - self.pair_offset.flatten()).amin(1), (dist - self.band_offset.flatten()).amin(1)


class ConfigChecker:
    """Collision validity of Panda configurations and straight joint-space motions in one scene.

    The sphere models decide where they are sure and pybullet (robot meshes, ``verifier``) decides the rest:

    * scene: the conservative sphere set (clearance ≥ 0 ⇒ pybullet free) — clearance ≥ 0 is free,
      clearance < −``scene_band`` a collision, in between pybullet decides (the spheres over-cover the meshes
      by up to ~3 cm, and the problems' pybullet-free start / goal configurations often sit there);
    * self: MπNets' self-collision spheres (spec §7.2, part of the rule) — distance < −``self_band`` (0: the
      rule itself) is a collision; the distance without the :data:`RIGID_SELF_PAIR` pairs (which bullet never
      finds in contact) ≥ ``self_margin`` is free, below it pybullet decides (the rule's bullet self contacts
      and the generator's low-detail contacts). Where the spheres are that far apart the checker also vouches
      that the high-detail model has no self contact (:data:`VOUCHED_SELF_GAP`), so a configuration in the
      scene band skips that pybullet query (the low-detail one, which also sees self contacts, still runs).

    Without a ``verifier`` the pybullet band counts as collision — and since some pair of MπNets' spheres is
    always within a few mm (the largest gap over 2,000 uniform configurations is 6 mm), that rejects nearly
    every configuration: pass one. A motion (:meth:`path_valid`) is sampled at
    ``resolution`` (max joint step, rad) and checked in one batched sphere pass. Between two samples the
    clearance can dip (measured on random 0.05 rad steps near obstacles: ≤ 4 mm for 99.9 %, 7 mm seen; 0.02
    rad steps: ≤ 0.6 mm), and pybullet decides a sample with no margin at all, so around every sample with
    scene clearance below ``margin`` (m), self distance below ``self_margin`` or in a pybullet band, the motion
    is re-sampled at ``band_resolution`` and those samples are decided as single configurations (pybullet in
    chunks of 16 with an early exit). The sphere values come from a compiled float64 screen
    (:mod:`raft_gym.geometry.sphere_kernel`, microseconds a call), the float32 torch pass deciding only the
    configurations with a value within ``SCREEN_EPS`` of a threshold — the same verdicts as the torch pass
    alone. ``stats()`` counts calls, configurations (``torch_configs``: those the torch pass decided) and time
    per part.
    """

    def __init__(self, obstacles, verifier: BulletVerifier | None = None, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32, resolution: float = 0.05, band_resolution: float = 0.01,
                 margin: float = 0.01, scene_band: float = 0.03, self_margin: float = 0.02, self_band: float = 0.0):
        for name, value in (("resolution", resolution), ("band_resolution", band_resolution)):
            check_positive(name, value)
        for name, value in (("margin", margin), ("scene_band", scene_band), ("self_margin", self_margin),
                            ("self_band", self_band)):
            check_number(name, value, minimum=0)
        self.device, self.dtype = torch.device(device), dtype
        prims = obstacles if isinstance(obstacles, Primitives) else Primitives.from_scene(list(obstacles))
        self.spheres = SceneAndSelfSpheres(prepare_scene(prims.to(self.device, dtype), dtype, self.device), dtype,
                                   self.device)
        self.spheres.clearance_self_and_band(torch.zeros(1, 7, dtype=dtype, device=self.device))  # normal constants
        self.planes = sphere_kernel.scene_planes(prepare_scene(prims.to("cpu", torch.float64), torch.float64))
        self.verifier = verifier
        self.resolution, self.band_resolution = float(resolution), float(band_resolution)
        self.margin, self.scene_band, self.self_margin, self.self_band = margin, scene_band, self_margin, self_band
        self._counts = dict(calls=0, configs=0, torch_configs=0, bullet_configs=0)
        self._times = dict(spheres=0.0, bullet=0.0)

    def _spheres(self, q: np.ndarray, margin: float, early_exit: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(collision, unsure, self_near), each (N,), by the spheres; self_near = the self distance without the
        RIGID_SELF_PAIR pairs < self_margin (or any self-sphere overlap; everywhere if self_margin <
        VOUCHED_SELF_GAP), unsure = scene clearance < ``margin`` or that distance < self_margin or an overlap,
        and not a collision. The compiled screen decides every comparison that is farther than
        :data:`raft_gym.geometry.sphere_kernel.SCREEN_EPS` from its threshold, the torch pass the others (so
        the verdicts are the torch pass's)."""
        t = time.perf_counter()
        self._counts["configs"] += len(q)
        hit, unsure, near, close = self.spheres.fast.checker_verdicts(q, self.planes, margin, self.scene_band,
                                                                      self.self_margin, self.self_band, early_exit)
        if close.any():
            self._counts["torch_configs"] += int(close.sum())
            with torch.inference_mode():  # ≈ 25 % less per-call overhead (the model's constants exist already)
                qt = torch.from_numpy(q[close]).to(self.device, self.dtype)
                exact = self._verdicts(*self.spheres.clearance_self_and_band(qt), margin)
            hit[close], unsure[close], near[close] = (x.cpu().numpy() for x in exact)
        if early_exit and hit.any():
            hit, unsure, near = np.ones(len(q), bool), np.zeros(len(q), bool), np.ones(len(q), bool)
        if self.self_margin < VOUCHED_SELF_GAP:
            near = np.ones(len(q), bool)
        self._times["spheres"] += time.perf_counter() - t
        return hit, unsure, near

    def _verdicts(self, clear, gap, band, margin: float):
        """(collision, unsure, self_near) from the sphere values (torch or numpy, elementwise)."""
        hit = (clear < -self.scene_band) | (gap < -self.self_band)
        near = (band < self.self_margin) | (gap < 0)
        return hit, ~hit & ((clear < margin) | near), near

    def _bullet(self, q: np.ndarray, early_exit: bool, self_near: np.ndarray) -> np.ndarray:
        """(N,) bool: configurations q (N, 7) that violate MπNets' generator rule (the verifier's); where
        ``self_near`` (N,) is False the self spheres vouch for the high-detail model's self contacts (class
        docstring), so the verifier skips that query there."""
        out = np.ones(len(q), bool)
        if self.verifier is None:
            return out
        t = time.perf_counter()
        for s in range(0, len(q), 16):
            out[s:s + 16] = ~self.verifier.generator_valid(q[s:s + 16], self_clear=~self_near[s:s + 16])
            self._counts["bullet_configs"] += len(q[s:s + 16])
            if early_exit and out[s:s + 16].any():
                break
        self._times["bullet"] += time.perf_counter() - t
        return out

    def _decide(self, q: np.ndarray, early_exit: bool) -> np.ndarray:
        """(N,) bool validity of single configurations: spheres, then pybullet for the bands."""
        hit, unsure, near = self._spheres(q, 0.0, early_exit)
        if unsure.any() and not (early_exit and hit.any()):
            hit[unsure] = self._bullet(q[unsure], early_exit, near[unsure])
        return ~hit

    def valid(self, q) -> np.ndarray:
        """(N,) bool: configuration q[n] of q (N, 7) is collision-free (scene and self)."""
        self._counts["calls"] += 1
        return self._decide(check_configs(q), early_exit=False)

    def all_valid(self, q) -> bool:
        """Every configuration of q (N, 7) is collision-free (stops at the first collision found)."""
        self._counts["calls"] += 1
        return bool(self._decide(check_configs(q), early_exit=True).all())

    def self_clear(self, q) -> np.ndarray:
        """(N,) bool: MπNets' self spheres at q (N, 7) are ≥ ``self_margin`` ≥ VOUCHED_SELF_GAP apart (the
        RIGID_SELF_PAIR pairs left out) and do not overlap — where the checker vouches that the high-detail
        model has no self contact. Counted in :meth:`stats` like any sphere pass."""
        return ~self._spheres(check_configs(q), 0.0, early_exit=False)[2]

    def path_valid(self, path, include_start: bool = False) -> bool:
        """The piecewise-linear joint path (K, 7) is collision-free (see the class docstring). The first
        waypoint is checked only if ``include_start`` (OMPL's convention: a motion's start is valid)."""
        self._counts["calls"] += 1
        full = densify_path(check_configs(path), self.resolution)
        first = 0 if include_start else 1
        if len(full) <= 1:
            return len(full) == first or bool(self._decide(full, early_exit=True).all())
        hit, unsure, _ = self._spheres(full[first:], self.margin, early_exit=True)
        if hit.any():
            return False
        if not unsure.any():
            return True
        ends = segments_around(unsure, first, len(full))
        fine = np.concatenate([interpolate_motion(full[k - 1], full[k], self.band_resolution,
                                            include_start=k - 1 >= first) for k in ends])
        return bool(self._decide(fine, early_exit=True).all())

    def stats(self) -> dict:
        return {**self._counts, **{f"{k}_time": v for k, v in self._times.items()}}

