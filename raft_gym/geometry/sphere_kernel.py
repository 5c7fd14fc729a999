"""Compiled (numba) sphere screens: robot sphere centres by the fused joint chain of
:meth:`raft_gym.robot.spheres.SphereModel.centers`, their signed distance to a primitive scene (the formula of
:func:`raft_gym.geometry.sdf.scene_sdf`: the union's SDF is the minimum of the primitives') and the gaps of
sphere pairs, per configuration, in float64.

They serve as *screens* in front of the torch passes: per call they cost microseconds where torch's per-op
overhead costs ≈ 1–3 ms at planner batch sizes. Only comparisons with thresholds matter to their callers, so
values above ``cap`` are not computed exactly (a link's spheres are skipped for a primitive, or a pair of
links for the gaps, when a lower bound from a sphere around the link puts them above ``cap`` or above the
smallest value found so far; the value is then reported as +inf or as some value ≥ cap), and below it they differ from the float32 torch passes' only by float32
rounding (measured ≤ 2e-7 m, tests/raft_gym/test_sphere_kernel.py). A comparison is decided here only when
the value is more than :data:`SCREEN_EPS` away from its threshold; the callers recompute the few
configurations nearer than that with the torch pass, which keeps every verdict exactly the torch pass's.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
from numba import njit

from raft_gym.geometry.sdf import PreparedScene
from raft_gym.robot.spheres import SphereModel, load_self_collision_spheres

__all__ = ["SCREEN_EPS", "ScenePlanes", "SphereScreen", "scene_planes", "near", "posed_min_sdf", "self_collision"]

#: m: values nearer a threshold than this are left to the torch pass (100× the largest difference measured)
SCREEN_EPS = 2e-5
_SLACK = 1e-9  # m: a bound must beat the cut by this much to skip (float rounding of the bound itself)


class ScenePlanes:
    """A one-scene :class:`PreparedScene` as float64 arrays: ``w`` (K, 3, 4) rows of [Rᵀ | −Rᵀc], ``half``
    (K, 3) cuboid half sides / (0, 0, H/2), ``radius`` (K,) cylinder radii, ``is_cyl`` (K,); ignored
    primitives dropped."""

    def __init__(self, w, half, radius, is_cyl):
        self.w, self.half, self.radius, self.is_cyl = w, half, radius, is_cyl


def scene_planes(prepared: PreparedScene) -> ScenePlanes:
    """The float64 arrays of a one-scene ``prepared`` (batch shape ()) for :meth:`SphereScreen.clearance`."""
    if len(prepared.batch_shape) != 0:
        raise ValueError(f"scene_planes needs one scene, got batch shape {tuple(prepared.batch_shape)}")
    C, Y = prepared.num_cuboids, prepared.num_cylinders
    w = prepared.w[0].double().numpy().reshape(C + Y, 3, 4)
    off = prepared.offset[:, 0, 0].double().numpy().reshape(C + Y, 3)
    rad = np.zeros(C + Y)
    rad[C:] = prepared.radius[:, 0, 0].double().numpy()
    keep = np.concatenate([(off[:C] >= 0).all(1), rad[C:] >= 0]) if C + Y else np.zeros(0, bool)
    is_cyl = np.arange(C + Y) >= C
    return ScenePlanes(np.ascontiguousarray(w[keep]), np.ascontiguousarray(off[keep]), rad[keep],
                       is_cyl[keep].copy())


# ---------------------------------------------------------------------------------------------- kernels
@njit(cache=True)
def _centers(q, a0, a1, a2, at, parents, points, frames, round32):
    """Centres (N, S, 3) at configurations q (N, 7) (q rounded to float32 first if ``round32``)."""
    out = np.empty((q.shape[0], points.shape[0], 3))
    rot = np.empty((7, 3, 3))
    tr = np.empty((7, 3))
    loc = np.empty((3, 3))
    for n in range(q.shape[0]):
        for i in range(7):
            qi = np.float64(np.float32(q[n, i])) if round32 else q[n, i]
            s, c = np.sin(qi), 1.0 - np.cos(qi)
            for r in range(3):
                for k in range(3):
                    loc[r, k] = a0[i, r, k] + s * a1[i, r, k] + c * a2[i, r, k]
            p = parents[i]
            if p < 0:
                rot[i] = loc
                tr[i] = at[i]
            else:
                for r in range(3):
                    tr[i, r] = tr[p, r] + rot[p, r, 0] * at[i, 0] + rot[p, r, 1] * at[i, 1] + rot[p, r, 2] * at[i, 2]
                    for k in range(3):
                        rot[i, r, k] = rot[p, r, 0] * loc[0, k] + rot[p, r, 1] * loc[1, k] + rot[p, r, 2] * loc[2, k]
        for m in range(points.shape[0]):
            f = frames[m]
            for r in range(3):
                if f < 0:
                    out[n, m, r] = points[m, r]
                else:
                    out[n, m, r] = (tr[f, r] + rot[f, r, 0] * points[m, 0] + rot[f, r, 1] * points[m, 1]
                                    + rot[f, r, 2] * points[m, 2])
    return out


@njit(cache=True)
def _prim_sdf(x, y, z, k, w, half, radius, is_cyl):
    """Signed distance of one point to primitive k (``scene_sdf``'s per-primitive formula)."""
    lx = abs(w[k, 0, 0] * x + w[k, 0, 1] * y + w[k, 0, 2] * z + w[k, 0, 3])
    ly = abs(w[k, 1, 0] * x + w[k, 1, 1] * y + w[k, 1, 2] * z + w[k, 1, 3])
    lz = abs(w[k, 2, 0] * x + w[k, 2, 1] * y + w[k, 2, 2] * z + w[k, 2, 3]) - half[k, 2]
    if is_cyl[k]:
        dr = np.sqrt(lx * lx + ly * ly) - radius[k]
        er, ez = max(dr, 0.0), max(lz, 0.0)
        return min(max(dr, lz), 0.0) + np.sqrt(er * er + ez * ez)
    qx, qy = lx - half[k, 0], ly - half[k, 1]
    rx, ry, rz = max(qx, 0.0), max(qy, 0.0), max(lz, 0.0)
    return min(max(qx, max(qy, lz)), 0.0) + np.sqrt(rx * rx + ry * ry + rz * rz)


@njit(cache=True)
def _dist(a, b):
    dx, dy, dz = a[0] - b[0], a[1] - b[1], a[2] - b[2]
    return np.sqrt(dx * dx + dy * dy + dz * dz)


@njit(cache=True)
def _clear_one(c, idx, radii, group_start, group_bound, bound_radius, w, half, radius, is_cyl, cap):
    """Min over spheres idx of SDF − radius at one configuration's centres c (S, 3), exact below cap. Spheres
    are grouped by link (group g = idx[group_start[g]:group_start[g + 1]]), each group within bound_radius[g]
    of the point c[group_bound[g]] (radii included), so a primitive's SDF there minus bound_radius[g] bounds
    the group's values from below (an SDF is 1-Lipschitz)."""
    best = np.inf
    for g in range(group_bound.shape[0]):
        b = c[group_bound[g]]
        for k in range(w.shape[0]):
            if _prim_sdf(b[0], b[1], b[2], k, w, half, radius, is_cyl) - bound_radius[g] > min(best, cap) + _SLACK:
                continue
            for m in range(group_start[g], group_start[g + 1]):
                p = c[idx[m]]
                best = min(best, _prim_sdf(p[0], p[1], p[2], k, w, half, radius, is_cyl) - radii[m])
    return best


@njit(cache=True)
def _clearance(c, idx, radii, group_start, group_bound, bound_radius, w, half, radius, is_cyl, cap):
    out = np.empty(c.shape[0])
    for s in range(c.shape[0]):
        out[s] = _clear_one(c[s], idx, radii, group_start, group_bound, bound_radius, w, half, radius, is_cyl, cap)
    return out


@njit(cache=True)
def _gaps_one(c, i, j, offset, band, group_start, group_a, group_b, bound_radius, group_band, cap):
    """(min over the pairs p of ‖c_i − c_j‖ − offset[p], the same over the pairs with band[p]) at one
    configuration's centres c (S, 3), exact below cap; pair group g = [group_start[g], group_start[g + 1]) is
    bounded by the spheres of centres c[group_a[g]], c[group_b[g]] and radii bound_radius[2g],
    bound_radius[2g + 1] (group_band[g]: it has band pairs)."""
    gap, gap_band = np.inf, np.inf
    for g in range(group_a.shape[0]):
        lower = _dist(c[group_a[g]], c[group_b[g]]) - bound_radius[2 * g] - bound_radius[2 * g + 1]
        if lower > min(gap_band if group_band[g] else gap, cap) + _SLACK:
            continue
        for p in range(group_start[g], group_start[g + 1]):
            # the pair matters only below its cut (band pairs: the band's, which is ≥ the gap's)
            cut = offset[p] + min(gap_band if band[p] else gap, cap) + _SLACK
            a, b = c[i[p]], c[j[p]]
            dx, dy, dz = a[0] - b[0], a[1] - b[1], a[2] - b[2]
            d2 = dx * dx + dy * dy + dz * dz
            if cut < 0.0 or d2 > cut * cut:
                continue
            d = np.sqrt(d2) - offset[p]
            gap = min(gap, d)
            if band[p]:
                gap_band = min(gap_band, d)
    return gap, gap_band


@njit(cache=True)
def _gaps(c, i, j, offset, band, group_start, group_a, group_b, bound_radius, group_band, cap):
    gap, gap_band = np.empty(c.shape[0]), np.empty(c.shape[0])
    for s in range(c.shape[0]):
        gap[s], gap_band[s] = _gaps_one(c[s], i, j, offset, band, group_start, group_a, group_b, bound_radius,
                                        group_band, cap)
    return gap, gap_band


@njit(cache=True)
def _near(v, t, eps):
    return abs(v - t) <= eps


@njit(cache=True)
def _checker_verdicts(c, scene, pairs, planes, thresholds, eps, early_exit):
    """(hit, unsure, self_near, close) (N,) of ConfigChecker's rule (:meth:`SphereScreen.checker_verdicts`)."""
    margin, scene_band, self_margin, self_band = thresholds
    n = c.shape[0]
    hit, unsure, close = np.zeros(n, np.bool_), np.zeros(n, np.bool_), np.zeros(n, np.bool_)
    self_near = np.zeros(n, np.bool_)
    for s in range(n):
        clear = _clear_one(c[s], scene[0], scene[1], scene[2], scene[3], scene[4], planes[0], planes[1], planes[2],
                           planes[3], max(margin, 0.0) + 0.01)
        gap, band = _gaps_one(c[s], pairs[0], pairs[1], pairs[2], pairs[3], pairs[4], pairs[5], pairs[6], pairs[7],
                              pairs[8], max(self_margin, 0.0) + 0.01)
        hit[s] = clear < -scene_band or gap < -self_band
        self_near[s] = band < self_margin or gap < 0.0
        unsure[s] = not hit[s] and (clear < margin or self_near[s])
        close[s] = (_near(clear, -scene_band, eps) or _near(clear, margin, eps) or _near(gap, -self_band, eps)
                    or _near(gap, 0.0, eps) or _near(band, self_margin, eps))
        if early_exit and hit[s] and not close[s]:
            close[:] = False
            self_near[s + 1:] = True  # not evaluated: nothing vouched for
            break
    return hit, unsure, self_near, close


@njit(cache=True)
def _posed_min_sdf(poses, local, centre, reach, w, half, radius, is_cyl, cap):
    """(N,) min SDF of the points local (M, 3) posed by poses (N, 4, 4), exact below cap (all points lie within
    ``reach`` of ``centre``)."""
    out = np.empty(poses.shape[0])
    for n in range(poses.shape[0]):
        r = poses[n]
        best = np.inf
        g = np.empty(3)
        for a in range(3):
            g[a] = r[a, 0] * centre[0] + r[a, 1] * centre[1] + r[a, 2] * centre[2] + r[a, 3]
        for k in range(w.shape[0]):
            if _prim_sdf(g[0], g[1], g[2], k, w, half, radius, is_cyl) - reach > min(best, cap) + _SLACK:
                continue
            for m in range(local.shape[0]):
                x = r[0, 0] * local[m, 0] + r[0, 1] * local[m, 1] + r[0, 2] * local[m, 2] + r[0, 3]
                y = r[1, 0] * local[m, 0] + r[1, 1] * local[m, 1] + r[1, 2] * local[m, 2] + r[1, 3]
                z = r[2, 0] * local[m, 0] + r[2, 1] * local[m, 1] + r[2, 2] * local[m, 2] + r[2, 3]
                best = min(best, _prim_sdf(x, y, z, k, w, half, radius, is_cyl))
        out[n] = best
    return out


def posed_min_sdf(poses: np.ndarray, local: np.ndarray, planes: ScenePlanes, cap: float) -> np.ndarray:
    """(N,) min over the points ``local`` (M, 3), posed by ``poses`` (N, 4, 4), of the scene SDF (+inf without
    obstacles), exact below ``cap``."""
    local = np.ascontiguousarray(local, dtype=np.float64)
    centre = local.mean(0)
    reach = float(np.linalg.norm(local - centre, axis=1).max()) * (1 + 1e-9) + _SLACK
    return _posed_min_sdf(np.ascontiguousarray(poses, dtype=np.float64), local, centre, reach, planes.w,
                          planes.half, planes.radius, planes.is_cyl, float(cap))


# ---------------------------------------------------------------------------------------------- screens
class SphereScreen:
    """The compiled passes of one :class:`SphereModel`: ``scene`` (indices of the spheres whose clearance
    counts; ``subtract_radii`` False: the centres' SDF) and sphere ``pairs`` (i (Q,), j (Q,), offset (Q,),
    band (Q,) bool) whose gaps count; ``round32``: q rounded to float32 first (what a float32 torch pass sees).
    Bounding spheres: one per link (in its joint frame) around that link's spheres."""

    def __init__(self, model: SphereModel, scene=(), pairs=None, round32: bool = True, subtract_radii: bool = True):
        self.chain, self.round32 = model.chain_arrays(), bool(round32)
        pts, r, link = self.chain["points"], model.radii.numpy(), model.link_index.numpy()
        links = np.unique(link)
        if any(len(np.unique(self.chain["frames"][link == k])) != 1 for k in links):
            raise ValueError("the spheres of a link must share its joint frame")
        centre = np.stack([pts[link == k].mean(0) for k in links])
        reach = np.array([(np.linalg.norm(pts[link == k] - centre[n], axis=1) + r[link == k]).max()
                          for n, k in enumerate(links)]) * (1 + 1e-9) + _SLACK
        first = len(pts)  # the bounding centres ride along as extra chain points
        self.chain["points"] = np.concatenate([pts, centre])
        self.chain["frames"] = np.concatenate([self.chain["frames"], [self.chain["frames"][link == k][0]
                                                                      for k in links]])
        slot = {k: first + n for n, k in enumerate(links)}
        scene = np.asarray(scene, dtype=np.int64)
        scene = scene[np.argsort(link[scene], kind="stable")]
        groups = np.unique(link[scene])
        self.scene = (scene, r[scene] * subtract_radii, np.searchsorted(link[scene], np.append(groups, np.inf)).astype(np.int64),
                      np.array([slot[k] for k in groups], dtype=np.int64),
                      np.array([reach[np.searchsorted(links, k)] for k in groups]))
        self.pairs = None
        if pairs is not None:
            i, j, offset, band = (np.asarray(x) for x in pairs)
            key = link[i] * (len(links) + 1) + link[j]
            order = np.argsort(key, kind="stable")
            i, j, offset, band, key = i[order], j[order], offset[order], band[order], key[order]
            starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
            a, b = link[i[starts]], link[j[starts]]
            self.pairs = (i.astype(np.int64), j.astype(np.int64), offset.astype(np.float64), band.astype(np.bool_),
                          np.append(starts, len(i)).astype(np.int64), np.array([slot[k] for k in a], dtype=np.int64),
                          np.array([slot[k] for k in b], dtype=np.int64),
                          np.stack([reach[np.searchsorted(links, a)], reach[np.searchsorted(links, b)]], 1).ravel(),
                          np.logical_or.reduceat(band, starts).astype(np.bool_))

    def centers(self, q: np.ndarray) -> np.ndarray:
        """Centres (N, S + links, 3) at configurations q (N, 7): the model's spheres, then the bounds."""
        ch = self.chain
        return _centers(np.ascontiguousarray(q, dtype=np.float64), ch["a0"], ch["a1"], ch["a2"], ch["at"],
                        ch["parents"], ch["points"], ch["frames"], self.round32)

    def clearance(self, centers: np.ndarray, planes: ScenePlanes, cap: float) -> np.ndarray:
        """(N,) min over the scene spheres of SDF − radius (+inf without obstacles), exact below ``cap``."""
        return _clearance(centers, *self.scene, planes.w, planes.half, planes.radius, planes.is_cyl, float(cap))

    def gaps(self, centers: np.ndarray, cap: float) -> tuple[np.ndarray, np.ndarray]:
        """((N,), (N,)) min gap over the pairs and over the band pairs, exact below ``cap``."""
        return _gaps(centers, *self.pairs, float(cap))

    def checker_verdicts(self, q: np.ndarray, planes: ScenePlanes, margin: float, scene_band: float,
                         self_margin: float, self_band: float, early_exit: bool):
        """(hit, unsure, self_near, close), each (N,) bool, at configurations q (N, 7), from c = scene
        clearance, g = gap, b = band gap: hit = c < −scene_band or g < −self_band, self_near = b < self_margin
        or g < 0, unsure = not hit and (c < margin or self_near), close = one of those values within SCREEN_EPS
        of its threshold (its verdicts are not decided here). With ``early_exit`` the pass stops at the first
        hit that is not close (the later configurations are then left False, self_near True) and no
        configuration is reported close."""
        return _checker_verdicts(self.centers(q), self.scene, self.pairs, (planes.w, planes.half, planes.radius,
                                                                              planes.is_cyl),
                                 (float(margin), float(scene_band), float(self_margin), float(self_band)),
                                 SCREEN_EPS, bool(early_exit))


def near(values: np.ndarray, thresholds) -> np.ndarray:
    """(N,) bool: the value is within SCREEN_EPS of one of ``thresholds`` (its comparisons left to torch)."""
    out = np.zeros(len(values), bool)
    for t in thresholds:
        out |= np.abs(values - t) <= SCREEN_EPS
    return out


@lru_cache(maxsize=1)
def _self_screen() -> tuple[SphereModel, SphereScreen]:
    model = load_self_collision_spheres()
    i, j = model.self_pairs.unbind(1)
    pairs = (i.numpy(), j.numpy(), (model.radii[i] + model.radii[j]).numpy(), np.zeros(len(i), bool))
    return model, SphereScreen(model, pairs=pairs, round32=False)


def self_collision(q: np.ndarray) -> np.ndarray:
    """(N,) bool: MπNets' self-collision spheres overlap at q (N, 7) float64 — the verdicts of
    :func:`raft_gym.robot.spheres.self_collision`, which decides the configurations whose smallest gap is
    within SCREEN_EPS of 0."""
    model, screen = _self_screen()
    q = np.ascontiguousarray(q, dtype=np.float64)
    gap = screen.gaps(screen.centers(q), 10 * SCREEN_EPS)[0]
    out = gap < 0
    close = near(gap, (0.0,))
    if close.any():
        out[close] = model.self_collision(torch.from_numpy(q[close])).numpy()
    return out

