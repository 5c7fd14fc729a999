"""Paired statistics of evaluations on the same problems (``scripts/finetune_sweep.py``'s tables).

Inputs are success matrices (S, P) of 0/1: S runs (seeds) of one arm × the same P problems in the same order.

- :func:`mcnemar_exact`: the exact (binomial) McNemar test of two runs on the same problems: the discordant
  problems b = treated only, c = control only, p = min(1, 2 · P[X ≤ min(b, c)]) with X ~ Bin(b + c, 1/2).
- :func:`bootstrap_rate`: the mean success with a 95 % two-level percentile bootstrap interval that resamples the
  problems and, independently, the seeds (with one seed: the problems only; per-run Wilson intervals are
  :func:`raft_gym.metrics.wilson_interval`).
- :func:`paired_bootstrap`: the difference of two arms' mean success on the same problems with a paired bootstrap
  (the SAME problem resample for both arms, seeds resampled within each arm), its 95 % interval and the two-sided
  bootstrap p-value 2 · min(P*[Δ ≤ 0], P*[Δ ≥ 0]) (capped at 1).

- :func:`compare_runs`: both tests of two arms; :func:`rate_cell`, :func:`delta_cell`, :func:`mcnemar_cell`: their
  Markdown cells (percent / points).

Every bootstrap draws from ``numpy.random.default_rng(seed)``, so a table is reproducible.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["BOOTSTRAP_REPS", "mcnemar_exact", "bootstrap_rate", "paired_bootstrap", "compare_runs", "rate_cell",
           "delta_cell", "mcnemar_cell"]

#: bootstrap resamples per interval
BOOTSTRAP_REPS = 4000


def _matrix(success, name: str) -> np.ndarray:
    m = np.asarray(success, dtype=np.float64)
    m = m[None] if m.ndim == 1 else m
    if m.ndim != 2 or m.size == 0 or not np.isin(m, (0.0, 1.0)).all():
        raise ValueError(f"{name} must be a non-empty (runs, problems) array of 0/1, got shape {np.shape(success)}")
    return m


def mcnemar_exact(treated, control) -> tuple[int, int, float]:
    """(b, c, p): problems only ``treated`` solves, only ``control`` solves, and the exact two-sided p-value."""
    t, c = _matrix(treated, "treated"), _matrix(control, "control")
    if t.shape != c.shape or t.shape[0] != 1:
        raise ValueError(f"mcnemar_exact needs two runs on the same problems, got shapes {t.shape} and {c.shape}")
    b, k = int(((t == 1) & (c == 0)).sum()), int(((t == 0) & (c == 1)).sum())
    n = b + k
    tail = sum(math.comb(n, i) for i in range(min(b, k) + 1)) / 2 ** n
    return b, k, min(1.0, 2 * tail)


def _resampled_means(m: np.ndarray, problems: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(R,) mean success of ``m`` (S, P) under R problem resamples ``problems`` (R, P) and fresh seed resamples."""
    seeds = rng.integers(m.shape[0], size=(len(problems), m.shape[0]))
    per_problem = m[seeds].mean(1)                                  # (R, P): seed-resampled mean per problem
    return np.take_along_axis(per_problem, problems, 1).mean(1)


def bootstrap_rate(success, reps: int = BOOTSTRAP_REPS, seed: int = 0) -> tuple[float, float, float]:
    """(mean, lo, hi) success of a (S, P) matrix, 95 % two-level bootstrap interval (module docstring)."""
    m = _matrix(success, "success")
    rng = np.random.default_rng(seed)
    means = _resampled_means(m, rng.integers(m.shape[1], size=(reps, m.shape[1])), rng)
    lo, hi = np.quantile(means, [0.025, 0.975])
    return float(m.mean()), float(lo), float(hi)


def paired_bootstrap(treated, control, reps: int = BOOTSTRAP_REPS, seed: int = 0
                     ) -> tuple[float, float, float, float]:
    """(Δ, lo, hi, p) of mean success ``treated`` − ``control`` (each (S, P), same P problems), paired bootstrap."""
    t, c = _matrix(treated, "treated"), _matrix(control, "control")
    if t.shape[1] != c.shape[1]:
        raise ValueError(f"paired_bootstrap needs the same problems, got {t.shape[1]} and {c.shape[1]}")
    rng = np.random.default_rng(seed)
    problems = rng.integers(t.shape[1], size=(reps, t.shape[1]))
    delta = _resampled_means(t, problems, rng) - _resampled_means(c, problems, rng)
    lo, hi = np.quantile(delta, [0.025, 0.975])
    p = min(1.0, 2 * min(float((delta <= 0).mean()), float((delta >= 0).mean())))
    return float(t.mean() - c.mean()), float(lo), float(hi), p


def compare_runs(treated, control) -> dict:
    """``{"delta": paired_bootstrap(treated, control), "mcnemar": [mcnemar_exact per seed index]}`` of two (S, P)
    arms (a control with fewer runs, e.g. a base evaluated once, pairs its last run with the rest)."""
    t, c = _matrix(treated, "treated"), _matrix(control, "control")
    return {"delta": paired_bootstrap(t, c), "mcnemar": [mcnemar_exact(t[i], c[min(i, len(c) - 1)])
                                                         for i in range(len(t))]}


def rate_cell(rate) -> str:
    """``mean [lo, hi]`` of a (mean, lo, hi) fraction, in percent."""
    return f"{100 * rate[0]:.1f} [{100 * rate[1]:.1f}, {100 * rate[2]:.1f}]"


def delta_cell(comparison: dict) -> str:
    """``Δ [lo, hi], p`` of :func:`compare_runs`, in points."""
    d, lo, hi, p = comparison["delta"]
    return f"{100 * d:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}], p = {p:.3f}"


def mcnemar_cell(comparison: dict) -> str:
    """``+b/−c p = …`` per seed of :func:`compare_runs`."""
    return "; ".join(f"+{b}/−{c} p = {p:.3f}" for b, c, p in comparison["mcnemar"])
