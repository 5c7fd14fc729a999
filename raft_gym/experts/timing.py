"""Time parametrisation of joint-space paths under per-joint velocity and acceleration limits.

Method (after Kunz & Stilman 2012, "Time-optimal trajectory generation for path following with bounded
acceleration and velocity", solved on a grid in the phase plane):

1. **Geometry.** Redundant waypoints are dropped (repeats, and interior points on the line through their
   neighbours). Each interior corner (unit directions y_in, y_out, turn angle α) becomes a circular arc
   tangent to both segments, starting ℓ = min(L_in / 2, L_out / 2, δ sin(α/2) / (1 − cos(α/2))) before the
   corner, of radius r = ℓ / tan(α/2): it stays within δ (rad, ``max_deviation``, joint-space L2) of the
   corner. The path q(s), s = joint-space arc length, is then C¹ with q'' = 0 on lines and ‖q''‖ = 1/r on
   arcs. δ = 0 (or a reversal, α = π) keeps a sharp corner, where the trajectory stops.
2. **Phase plane.** With x = ṡ² and u = s̈: q̇ = q' √x and q̈ = q' u + q'' x, so the limits are
   x ≤ v_j² / q'_j² and −a_j ≤ q'_j u + q''_j x ≤ a_j. On a grid s_0 < … < s_N (piece junctions included;
   a stage uses the one-sided q', q'' of its own piece at both ends) u is constant per stage, so
   x_{i+1} = x_i + 2 u_i Δs_i. A forward pass (x_0 = 0, the largest u_i allowed at both stage ends) and a
   backward pass (x_N = 0, the strongest deceleration allowed at both ends) give the time-optimal
   rest-to-rest profile of this discretisation: on a straight line, the synchronised trapezoid (triangle
   when v_max is not reached).
3. **Guarantee.** q̇ and q̈ are evaluated in closed form at both ends and ``checks_per_stage`` interior
   instants of every stage; the profile is then slowed uniformly by λ ≥ 1 (q̇ ∝ 1/λ, q̈ ∝ 1/λ²) so the
   limits hold at all of them (on lines exactly everywhere: q' is constant and √x monotone on a stage).

Stage time Δt_i = 2 Δs_i / (√x_i + √x_{i+1}); inside a stage s(τ) = s_i + √x_i τ + u_i τ² / 2.
Inputs may be numpy arrays or torch tensors (any device; the computation is sequential and runs on the CPU
in float64); outputs are numpy float64.
"""
from __future__ import annotations

import heapq
import math

import numpy as np
import torch

from raft_gym.robot import ACCELERATION_LIMITS, VELOCITY_LIMITS
from raft_gym.validate import check_int

__all__ = ["TimedPath", "drop_redundant", "time_parametrize", "retime"]

_BIG = 1e30  # "no bound" for joints that do not move along the path


def _as_path(path) -> np.ndarray:
    if isinstance(path, torch.Tensor):
        path = path.detach().cpu().double().numpy()
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[0] < 1 or path.shape[1] < 1:
        raise ValueError(f"path must have shape (M, D) with M ≥ 1, got {path.shape}")
    if not np.isfinite(path).all():
        raise ValueError("path contains NaN or inf")
    return path


def _as_limits(limits, name: str, dim: int) -> np.ndarray:
    if isinstance(limits, torch.Tensor):
        limits = limits.detach().cpu().double().numpy()
    limits = np.broadcast_to(np.asarray(limits, dtype=np.float64), (dim,)) if np.ndim(limits) == 0 \
        else np.asarray(limits, dtype=np.float64)
    if limits.shape != (dim,) or not np.isfinite(limits).all() or (limits <= 0).any():
        raise ValueError(f"{name} must be {dim} finite positive values, got {limits}")
    return limits


def drop_redundant(path, tolerance: float = 1e-9) -> np.ndarray:
    """Waypoints (K, D) of ``path`` (M, D) without repeats and without interior points on the line through
    their kept neighbours (distance ≤ ``tolerance``); the first and last waypoints are kept exactly."""
    path = _as_path(path)
    kept = [path[0]]
    for p in path[1:]:
        if np.linalg.norm(p - kept[-1]) > tolerance:
            kept.append(p)
    if len(kept) > 1:
        kept[-1] = path[-1]  # the goal itself, exactly (it may have been dropped as a near-duplicate)
    elif len(path) > 1:
        kept.append(path[-1])
    out = [kept[0]]
    for i in range(1, len(kept) - 1):
        a, b, c = out[-1], kept[i], kept[i + 1]
        d = c - a
        t = np.clip(np.dot(b - a, d) / max(np.dot(d, d), 1e-300), 0.0, 1.0)
        if np.linalg.norm(a + t * d - b) > tolerance or np.dot(b - a, c - b) < 0:
            out.append(b)
    out.append(kept[-1])
    return np.stack(out)


class _Geometry:
    """Lines and circular blends of a polyline, parametrised by arc length (see the module docstring)."""

    def __init__(self, points: np.ndarray, max_deviation: float):
        seg = np.diff(points, axis=0)
        length = np.linalg.norm(seg, axis=1)
        direction = seg / length[:, None]
        n = len(seg)
        cut = np.zeros(n + 1)  # distance cut off each side of each vertex by its blend
        arcs = {}
        for k in range(1, n):
            cos_a = float(np.clip(np.dot(direction[k - 1], direction[k]), -1.0, 1.0))
            alpha = math.acos(cos_a)
            if max_deviation <= 0 or alpha < 1e-12 or math.pi - alpha < 1e-6:
                continue
            half = alpha / 2
            ell = min(length[k - 1] / 2, length[k] / 2, max_deviation * math.sin(half) / (1 - math.cos(half)))
            radius = ell / math.tan(half)
            if radius < 1e-9:
                continue
            bis = direction[k] - direction[k - 1]
            center = points[k] + bis / np.linalg.norm(bis) * radius / math.cos(half)
            start = points[k] - ell * direction[k - 1]
            arcs[k] = (center, (start - center) / radius, direction[k - 1], radius, alpha)
            cut[k] = ell
        # pieces: kind 0 line (a = start, y = direction), 1 arc (a = centre, x, y unit, r, angle)
        kinds, a, xs, ys, r, lengths, corner_after = [], [], [], [], [], [], []
        for k in range(n):
            line = length[k] - cut[k] - cut[k + 1]
            if line > 1e-12:
                kinds.append(0), a.append(points[k] + cut[k] * direction[k]), xs.append(np.zeros_like(seg[k]))
                ys.append(direction[k]), r.append(1.0), lengths.append(line), corner_after.append(False)
            if k + 1 < n:
                if k + 1 in arcs:
                    c, x, y, rad, ang = arcs[k + 1]
                    kinds.append(1), a.append(c), xs.append(x), ys.append(y), r.append(rad)
                    lengths.append(rad * ang), corner_after.append(False)
                else:
                    corner_after[-1] = True  # sharp corner: the velocity must vanish here
        self.kind = np.array(kinds)
        self.a, self.x, self.y = np.stack(a), np.stack(xs), np.stack(ys)
        self.r, self.length = np.array(r), np.array(lengths)
        self.start = np.concatenate([[0.0], np.cumsum(self.length)[:-1]])
        self.total = float(self.length.sum())
        self.corner_after = np.array(corner_after)

    def piece_of(self, s: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self.start, s, side="right") - 1, 0, len(self.length) - 1)

    def evaluate(self, s: np.ndarray, piece: np.ndarray | None = None):
        """q, q', q'' (..., D) at arc lengths s (...,), on the given pieces (default: the piece containing s)."""
        piece = self.piece_of(s) if piece is None else piece
        sigma = np.clip(s - self.start[piece], 0.0, self.length[piece])[..., None]
        arc = (self.kind[piece] == 1)[..., None]
        r = self.r[piece][..., None]
        theta = sigma / r
        a, x, y = self.a[piece], self.x[piece], self.y[piece]
        cos, sin = np.cos(theta), np.sin(theta)
        q = np.where(arc, a + r * (x * cos + y * sin), a + y * sigma)
        dq = np.where(arc, y * cos - x * sin, y)
        ddq = np.where(arc, -(x * cos + y * sin) / r, 0.0)
        return q, dq, ddq


def _grid(geo: _Geometry, step: float, arc_step: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid points s (N+1,) and the piece of each stage (N,)."""
    parts, owner = [], []
    for k, (kind, length) in enumerate(zip(geo.kind, geo.length)):
        n = max(1, math.ceil(length / step))
        if kind == 1:
            n = max(n, math.ceil(length / geo.r[k] / arc_step))
        parts.append(geo.start[k] + length * np.arange(n) / n)
        owner.append(np.full(n, k))
    return np.concatenate(parts + [[geo.total]]), np.concatenate(owner)


def _affine_bounds(dq: np.ndarray, ddq: np.ndarray, acc: np.ndarray):
    """Per joint: u ≤ hi0 + k x and u ≥ −hi0 + k x (|q'| > 0), plus x ≤ a / |q''| for joints with q' ≈ 0."""
    moving = np.abs(dq) > 1e-12
    safe = np.where(moving, dq, 1.0)
    hi0 = np.where(moving, acc / np.abs(safe), _BIG)
    k = np.where(moving, -ddq / safe, 0.0)
    still = ~moving & (np.abs(ddq) > 1e-12)
    x_cap = np.where(still, acc / np.where(still, np.abs(ddq), 1.0), np.inf).min(-1)
    return hi0, k, x_cap


def _mvc(hi0: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Largest x (...,) with max_m(−hi0_m + k_m x) ≤ min_n(hi0_n + k_n x), i.e. some u is feasible."""
    dk = k[..., :, None] - k[..., None, :]  # m, n
    gap = hi0[..., None, :] + hi0[..., :, None]
    ratio = np.where(dk > 1e-300, gap / np.where(dk > 1e-300, dk, 1.0), np.inf)
    return ratio.reshape(*ratio.shape[:-2], -1).min(-1)


class TimedPath:
    """A rest-to-rest trajectory q(t), t ∈ [0, ``duration``], from :func:`time_parametrize`.

    ``waypoints`` (K, D) the reduced polyline; ``scale`` the uniform slow-down λ ≥ 1 of step 3;
    ``stop_times`` the instants where the trajectory is at rest (start, sharp corners, goal) and
    ``stop_points`` (…, D) the waypoints there.
    """

    def __init__(self, geo: _Geometry | None, waypoints: np.ndarray, s: np.ndarray | None = None,
                 owner: np.ndarray | None = None, x: np.ndarray | None = None, stops: np.ndarray | None = None,
                 scale: float = 1.0):
        self.waypoints, self.scale = waypoints, scale
        self._geo, self._s, self._owner, self._stops = geo, s, owner, stops
        if geo is None:
            self.duration, self._t = 0.0, None
            self.stop_times, self.stop_points = np.zeros(1), waypoints[:1]
            return
        at = geo.evaluate(s[stops])[0]
        self.stop_points = waypoints[np.linalg.norm(at[:, None] - waypoints[None], axis=-1).argmin(1)]
        self._set_profile(x)

    def _set_profile(self, x: np.ndarray) -> None:
        self._x = np.maximum(x, 0.0)
        ds = np.diff(self._s)
        root = np.sqrt(self._x)
        self._u = (self._x[1:] - self._x[:-1]) / (2 * ds)
        self._t = np.concatenate([[0.0], np.cumsum(2 * ds / (root[:-1] + root[1:]))])
        self.duration = float(self._t[-1])
        self.stop_times = self._t[self._stops]

    def _slow_down(self, lam: float) -> None:
        self.scale *= lam
        self._set_profile(self._x / lam**2)

    def aligned(self, num_intervals: int) -> "TimedPath":
        """A copy slowed section by section (a section runs from one stop to the next) so that every stop
        falls on a multiple of duration / ``num_intervals``. Sampled at num_intervals + 1 equal times it then
        passes exactly through every sharp corner, so with no blends the samples' polyline *is* the path.
        A section's profile is scaled in time by n_i Δt / D_i ≥ 1 (limits still hold; rest at both ends),
        with n_i intervals given greedily to the section of largest D_i / n_i. Returned unchanged without
        interior stops or with more sections than intervals."""
        check_int("num_intervals", num_intervals, 1)
        if self._geo is None or len(self._stops) <= 2 or len(self._stops) - 1 > num_intervals:
            return self
        spans = np.diff(self.stop_times)
        counts = np.ones(len(spans), dtype=int)
        heap = [(-d, i) for i, d in enumerate(spans)]
        heapq.heapify(heap)
        for _ in range(int(num_intervals) - len(spans)):
            _, i = heapq.heappop(heap)
            counts[i] += 1
            heapq.heappush(heap, (-spans[i] / counts[i], i))
        dt = float((spans / counts).max())
        lam = counts * dt / spans
        x = self._x.copy()
        for (a, b), factor in zip(zip(self._stops[:-1], self._stops[1:]), lam):
            x[a:b + 1] = self._x[a:b + 1] / factor**2  # stops have x = 0: sections stay independent
        return TimedPath(self._geo, self.waypoints, self._s, self._owner, x, self._stops, self.scale)

    def sample(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q, q̇, q̈ (T, D) at times t (T,) (clipped to [0, duration])."""
        t = np.asarray(t, dtype=np.float64).reshape(-1)
        if not np.isfinite(t).all():
            raise ValueError("sample times contain NaN or inf")
        if self._geo is None:
            q = np.repeat(self.waypoints[:1], len(t), 0)
            return q, np.zeros_like(q), np.zeros_like(q)
        t = np.clip(t, 0.0, self.duration)
        i = np.clip(np.searchsorted(self._t, t, side="right") - 1, 0, len(self._u) - 1)
        return self._stage_state(i, t - self._t[i])

    def _stage_state(self, i: np.ndarray, tau: np.ndarray):
        v0, u = np.sqrt(self._x[i]), self._u[i]
        s = np.clip(self._s[i] + v0 * tau + 0.5 * u * tau**2, self._s[i], self._s[i + 1])
        q, dq, ddq = self._geo.evaluate(s, self._owner[i])
        sdot = np.maximum(v0 + u * tau, 0.0)[:, None]
        return q, dq * sdot, dq * u[:, None] + ddq * sdot**2

    def resample(self, num_waypoints: int = 50) -> tuple[np.ndarray, np.ndarray]:
        """(trajectory (H, D), times (H,)): H configurations equally spaced in time, ends exact (and any
        stop that falls on a sample time, e.g. after :meth:`aligned`, exactly its waypoint)."""
        check_int("num_waypoints", num_waypoints, 2)
        times = np.linspace(0.0, self.duration, int(num_waypoints))
        traj = self.sample(times)[0]
        if self.duration > 0:  # a sample at a stop (see aligned) is the stop's waypoint, exactly
            k = np.rint(self.stop_times / self.duration * (num_waypoints - 1)).astype(int)
            on = np.abs(times[k] - self.stop_times) <= 1e-9 * self.duration
            traj[k[on]] = self.stop_points[on]
        traj[0], traj[-1] = self.waypoints[0], self.waypoints[-1]
        return traj, times


def time_parametrize(path, velocity_limits=VELOCITY_LIMITS, acceleration_limits=ACCELERATION_LIMITS,
                     max_deviation: float = 0.1, grid_step: float | None = None, arc_step: float = 0.03,
                     checks_per_stage: int = 3) -> TimedPath:
    """Time-optimal-ish rest-to-rest trajectory along ``path`` (M, D) (module docstring, steps 1–3).

    ``max_deviation`` δ (rad) of the corner blends; ``grid_step`` the phase-plane grid spacing in arc length
    (default min(0.01, length / 100) rad); ``arc_step`` the largest turn (rad) of a stage on a blend;
    ``checks_per_stage`` interior instants per stage at which the limits are verified (step 3).
    """
    path = _as_path(path)
    dim = path.shape[1]
    vel = _as_limits(velocity_limits, "velocity_limits", dim)
    acc = _as_limits(acceleration_limits, "acceleration_limits", dim)
    for name, value in (("max_deviation", max_deviation), ("arc_step", arc_step)):
        if not (math.isfinite(value) and value >= (0 if name == "max_deviation" else 1e-6)):
            raise ValueError(f"{name} must be a finite number ≥ 0 (arc_step > 0), got {value!r}")
    check_int("checks_per_stage", checks_per_stage, 0)
    points = drop_redundant(path)
    if len(points) == 1 or (len(points) == 2 and np.linalg.norm(points[-1] - points[0]) <= 1e-9):  # stay put
        return TimedPath(None, points[[0, -1]])
    geo = _Geometry(points, max_deviation)
    step = min(0.01, geo.total / 100) if grid_step is None else float(grid_step)
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"grid_step must be a positive number, got {grid_step!r}")
    s, owner = _grid(geo, step, arc_step)
    ds = np.diff(s)
    # one-sided geometry of each stage at its left (A) and right (B) end
    _, dqa, ddqa = geo.evaluate(s[:-1], owner)
    _, dqb, ddqb = geo.evaluate(s[1:], owner)
    ha, ka, capa = _affine_bounds(dqa, ddqa, acc)
    hb, kb, capb = _affine_bounds(dqb, ddqb, acc)
    vcap = lambda dq: (vel**2 / np.maximum(dq**2, 1e-300)).min(-1)  # noqa: E731
    side_a = np.minimum.reduce([vcap(dqa), capa, _mvc(ha, ka)])
    side_b = np.minimum.reduce([vcap(dqb), capb, _mvc(hb, kb)])
    xmax = np.minimum(np.concatenate([side_a, [0.0]]), np.concatenate([[0.0], side_b]))
    stop = np.zeros(len(s), bool)
    stop[[0, -1]] = True
    piece_end = np.flatnonzero(np.diff(owner)) + 1  # grid index where a new piece starts
    stop[piece_end[geo.corner_after[owner[piece_end - 1]]]] = True
    xmax[stop] = 0.0
    # forward: x_{i+1} ≤ x_i + 2Δ(ha + ka x_i) and x_{i+1}(1 − 2Δ kb) ≤ x_i + 2Δ hb (when 1 − 2Δ kb > 0)
    two = 2 * ds[:, None]
    den = 1 - two * kb
    f_alpha = np.concatenate([two * ha, np.where(den > 0, two * hb / np.where(den > 0, den, 1), _BIG)], 1)
    f_beta = np.concatenate([1 + two * ka, np.where(den > 0, 1 / np.where(den > 0, den, 1), 0.0)], 1)
    # backward: x_i ≤ x_{i+1} − 2Δ(−hb + kb x_{i+1}) and x_i(1 + 2Δ ka) ≤ x_{i+1} + 2Δ ha (when > 0)
    den = 1 + two * ka
    b_alpha = np.concatenate([two * hb, np.where(den > 0, two * ha / np.where(den > 0, den, 1), _BIG)], 1)
    b_beta = np.concatenate([1 - two * kb, np.where(den > 0, 1 / np.where(den > 0, den, 1), 0.0)], 1)
    x = np.zeros(len(s))
    xm = xmax.tolist()
    for i in range(len(ds)):
        x[i + 1] = max(0.0, min(xm[i + 1], float((f_alpha[i] + f_beta[i] * x[i]).min())))
    for i in range(len(ds) - 1, -1, -1):
        x[i] = max(0.0, min(x[i], float((b_alpha[i] + b_beta[i] * x[i + 1]).min())))
    timed = TimedPath(geo, points, s, owner, x, np.flatnonzero(stop))
    fractions = np.concatenate([[0.0, 1.0], (np.arange(checks_per_stage) + 1) / (checks_per_stage + 1)])
    stage = np.repeat(np.arange(len(ds)), len(fractions))
    tau = np.tile(fractions, len(ds)) * np.diff(timed._t)[stage]
    _, qd, qdd = timed._stage_state(stage, tau)
    lam = max(1.0, float((np.abs(qd) / vel).max()), math.sqrt(float((np.abs(qdd) / acc).max())))
    if lam > 1.0:
        timed._slow_down(lam * (1 + 1e-9))
    return timed


def retime(path, num_waypoints: int = 50, velocity_limits=VELOCITY_LIMITS,
           acceleration_limits=ACCELERATION_LIMITS, max_deviation: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """(trajectory (num_waypoints, D), times (num_waypoints,)): :func:`time_parametrize`, its sharp corners
    aligned to sample times (:meth:`TimedPath.aligned`), sampled equally in time; trajectory[0] = path[0]
    and trajectory[−1] = path[−1] exactly, times[0] = 0."""
    check_int("num_waypoints", num_waypoints, 2)
    timed = time_parametrize(path, velocity_limits, acceleration_limits, max_deviation)
    return timed.aligned(num_waypoints - 1).resample(num_waypoints)
