"""Benchmark metrics: per-trajectory records → MπNets / robometrics tables, SPARC, Wilson intervals.

A record is a mapping, typically :meth:`raft_gym.sim.BulletVerifier.evaluate`'s dict plus ``scene_type`` and
``problem_type``. Required keys: ``success``, ``collision``, ``self_collision``, ``joint_limit_violation``,
``position_error`` (m), ``orientation_error`` (deg). Optional keys (each statistic uses the records that carry
it): ``physical_violation``, ``success_dense``, ``success_robometrics``, ``collision_depth`` (m), ``ee_path_length`` (m),
``orientation_path_length`` (deg), ``joint_sparc``, ``ee_sparc``, ``time`` (s), ``num_candidates`` /
``num_feasible_candidates``.

Definitions (benchmark spec §6.3; the MπNets evaluator unless said otherwise):

* rates are % of problems, each with a 95 % Wilson interval;
* feasibility = % of *candidates* free of physical violation: Σ num_feasible_candidates / Σ num_candidates,
  a record without those keys counting as one candidate, feasible iff it has no physical violation;
* collision depth mean / median (cm) over the colliding problems' max penetration depth (MπNets pooled every
  contact depth of every colliding step; the verifier keeps the per-trajectory maximum);
* within 1 cm / 5 cm / 15° / 30° use strict <, "beyond 165°" uses >;
* EE path lengths and time: mean ± population std over successes only; SPARC means over all problems;
* "smooth" ⇔ joint SPARC < −1.6 AND EE SPARC < −1.6, exactly as the benchmark defines it (note that a
  *larger*, closer-to-zero SPARC means smoother, so the benchmark's threshold direction looks inverted;
  it is kept for comparability with published numbers).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

__all__ = ["sparc", "wilson_interval", "summarize", "MetricsTable", "DT", "SMOOTH_THRESHOLD", "REQUIRED_KEYS"]

DT = 0.08  # s per step of a rollout (spec §6.1): fs = 12.5 Hz
SMOOTH_THRESHOLD = -1.6
REQUIRED_KEYS = ("success", "collision", "self_collision", "joint_limit_violation", "position_error",
                 "orientation_error")


def sparc(speed, fs: float = 1.0 / DT, padlevel: int = 4, fc: float = 10.0, amp_th: float = 0.05,
          nyquist_limit: bool = False) -> float:
    """Spectral arc length (Balasubramanian et al. 2015) of a speed profile sampled at ``fs`` Hz.

    V̂(f) = |DFT(v, N_fft)| / max, N_fft = 2^(⌈log₂ N⌉ + padlevel) (zero padding). The band is
    f ∈ [0, f_c'] where f_c' is the last frequency ≤ ``fc`` with V̂ ≥ ``amp_th`` (the selection starts
    at the first such frequency, DC for a speed profile), and

        SPARC = −Σ_k sqrt((Δf_k / (f_c' − f_0))² + (ΔV̂_k)²)        (arc length of the normalised spectrum).

    The frequency axis spans [0, fs) as in the benchmark's code, so with fc = 10 Hz > fs/2 = 6.25 Hz the
    mirrored half of the spectrum can enter the band; ``nyquist_limit=True`` caps the band at fs/2 (the
    paper's one-sided spectrum). A zero (or empty) profile returns 0, as the benchmark does.
    """
    v = np.asarray(speed, dtype=np.float64).reshape(-1)
    if not np.isfinite(v).all():
        raise ValueError("speed profile contains NaN or inf")
    if not (fs > 0 and fc > 0 and 0 < amp_th < 1 and padlevel >= 0):
        raise ValueError(f"need fs > 0, fc > 0, 0 < amp_th < 1, padlevel >= 0; got {fs}, {fc}, {amp_th}, {padlevel}")
    if v.size == 0 or np.allclose(v, 0):
        return 0.0
    nfft = int(2 ** (math.ceil(math.log2(v.size)) + padlevel))
    freq = np.arange(nfft) * (fs / nfft)
    mag = np.abs(np.fft.fft(v, nfft))
    mag = mag / mag.max()
    band = freq <= (min(fc, fs / 2) if nyquist_limit else fc)
    freq, mag = freq[band], mag[band]
    above = np.flatnonzero(mag >= amp_th)
    freq, mag = freq[above[0]:above[-1] + 1], mag[above[0]:above[-1] + 1]
    if freq.size < 2:
        return 0.0
    return float(-np.sqrt((np.diff(freq) / (freq[-1] - freq[0])) ** 2 + np.diff(mag) ** 2).sum())


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n, as fractions in [0, 1].

    centre = (p̂ + z²/2n) / (1 + z²/n), half-width = z·sqrt(p̂(1−p̂)/n + z²/4n²) / (1 + z²/n).
    """
    if not (isinstance(n, (int, np.integer)) and isinstance(k, (int, np.integer))) or n <= 0 or not 0 <= k <= n:
        raise ValueError(f"wilson_interval needs integers 0 <= k <= n, n >= 1; got k={k}, n={n}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = k / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if k == 0 else max(0.0, centre - half)  # exact ends: centre = half when k = 0 (and mirrored)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


# ---------------------------------------------------------------------------------------------- tables
# (key, markdown label, format); rates carry a "<key>_ci95" entry too.
_RATES = [
    ("success_pct", "success %"), ("success_dense_pct", "success (dense) %"),
    ("success_robometrics_pct", "success (robometrics) %"),
    ("feasibility_pct", "feasibility %"), ("env_collision_pct", "env collision %"),
    ("self_collision_pct", "self collision %"), ("joint_limit_violation_pct", "joint-limit violation %"),
    ("physical_violation_pct", "physical violation %"), ("within_1cm_pct", "within 1 cm %"),
    ("within_5cm_pct", "within 5 cm %"), ("within_15deg_pct", "within 15° %"), ("within_30deg_pct", "within 30° %"),
    ("beyond_165deg_pct", "beyond 165° %"), ("smooth_pct", "smooth %"),
]
_VALUES = [
    ("num_problems", "problems", "{:d}"), ("num_candidates", "candidates", "{:d}"),
    ("collision_depth_mean_cm", "collision depth mean (cm)", "{:.3f}"),
    ("collision_depth_median_cm", "collision depth median (cm)", "{:.3f}"),
    ("position_error_mean_cm", "position error mean (cm)", "{:.3f}"),
    ("orientation_error_mean_deg", "orientation error mean (°)", "{:.3f}"),
    ("ee_path_length_mean_m", "EE path length mean (m, successes)", "{:.4f}"),
    ("ee_path_length_std_m", "EE path length std (m, successes)", "{:.4f}"),
    ("orientation_path_length_mean_deg", "EE orientation path mean (°, successes)", "{:.2f}"),
    ("orientation_path_length_std_deg", "EE orientation path std (°, successes)", "{:.2f}"),
    ("joint_sparc_mean", "joint SPARC mean", "{:.4f}"), ("ee_sparc_mean", "EE SPARC mean", "{:.4f}"),
    ("time_mean_s", "time mean (s, successes)", "{:.4f}"), ("time_std_s", "time std (s, successes)", "{:.4f}"),
]
COLUMNS = tuple(k for k, *_ in _VALUES[:2]) + tuple(k for k, _ in _RATES) + tuple(k for k, *_ in _VALUES[2:])


@dataclass
class MetricsTable:
    """Metrics per group: ``groups[label]`` → {metric key: value}; labels "overall", then one per value of
    each grouping field, then one per combination ("cubby/task_oriented"). ``filters[label]`` gives the
    field values that define the group. Undefined statistics (no collisions, no successes…) are None."""

    groups: dict[str, dict[str, Any]]
    filters: dict[str, dict[str, str]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"columns": list(COLUMNS), "groups": self.groups, "filters": self.filters}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "MetricsTable":
        if "groups" not in data:
            raise ValueError("a metrics dict needs a 'groups' entry")
        return cls({k: dict(v) for k, v in data["groups"].items()},
                   {k: dict(v) for k, v in data.get("filters", {}).items()})

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent, ensure_ascii=False)

    @classmethod
    def from_json(cls, text: str) -> "MetricsTable":
        return cls.from_dict(json.loads(text))

    def to_markdown(self, groups: Sequence[str] | None = None) -> str:
        """A Markdown table: one row per metric, one column per group; rates as "value [CI low, high]"."""
        labels = list(self.groups) if groups is None else list(groups)
        unknown = [g for g in labels if g not in self.groups]
        if unknown:
            raise ValueError(f"unknown groups {unknown}; have {list(self.groups)}")
        lines = ["| metric | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
        rows = [(k, lab, fmt) for k, lab, fmt in _VALUES[:2]] + [(k, lab, None) for k, lab in _RATES] + \
            [(k, lab, fmt) for k, lab, fmt in _VALUES[2:]]
        for key, label, fmt in rows:
            cells = []
            for g in labels:
                value = self.groups[g].get(key)
                if value is None:
                    cells.append("–")
                elif fmt is None:
                    lo, hi = self.groups[g][key + "_ci95"]
                    cells.append(f"{value:.2f} [{lo:.1f}, {hi:.1f}]")
                else:
                    cells.append(fmt.format(value))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"


def _flag(record: Mapping[str, Any], key: str, index: int) -> bool:
    value = record[key]
    if isinstance(value, (float, np.floating)) and not np.isfinite(value):
        raise ValueError(f"record {index}: {key} is not finite")
    return bool(value)


def _number(record: Mapping[str, Any], key: str, index: int) -> float:
    value = float(record[key])
    if not math.isfinite(value):
        raise ValueError(f"record {index}: {key} = {value} is not finite")
    return value


def _rate(out: dict, key: str, flags: Iterable[bool] | None, k: int | None = None, n: int | None = None) -> None:
    if flags is not None:
        flags = list(flags)
        k, n = int(sum(flags)), len(flags)
    if not n:
        out[key], out[key + "_ci95"] = None, None
        return
    lo, hi = wilson_interval(k, n)
    out[key], out[key + "_ci95"] = 100.0 * k / n, [100.0 * lo, 100.0 * hi]


def _stat(values: list[float], fn) -> float | None:
    return float(fn(np.asarray(values))) if values else None


def _group_metrics(recs: list[tuple[int, Mapping[str, Any]]]) -> dict[str, Any]:
    n = len(recs)
    success = [_flag(r, "success", i) for i, r in recs]
    collision = [_flag(r, "collision", i) for i, r in recs]
    selfc = [_flag(r, "self_collision", i) for i, r in recs]
    joint = [_flag(r, "joint_limit_violation", i) for i, r in recs]
    violation = [_flag(r, "physical_violation", i) if "physical_violation" in r else (c or s or j)
                 for (i, r), c, s, j in zip(recs, collision, selfc, joint)]
    pos_cm = [100.0 * _number(r, "position_error", i) for i, r in recs]
    ori = [_number(r, "orientation_error", i) for i, r in recs]
    robometrics = [_flag(r, "success_robometrics", i) if "success_robometrics" in r else (p < 1.0 and not v)
                   for (i, r), p, v in zip(recs, pos_cm, violation)]
    cand = feas = 0
    for (i, r), v in zip(recs, violation):
        if ("num_candidates" in r) != ("num_feasible_candidates" in r):
            raise ValueError(f"record {i}: give both num_candidates and num_feasible_candidates, or neither")
        if "num_candidates" in r:
            c, f = int(r["num_candidates"]), int(r["num_feasible_candidates"])
            if c < 1 or not 0 <= f <= c:
                raise ValueError(f"record {i}: need num_candidates >= 1 and 0 <= num_feasible_candidates <= it")
            cand, feas = cand + c, feas + f
        else:
            cand, feas = cand + 1, feas + (not v)

    def optional(key: str, where: Sequence[bool] | None = None) -> list[float]:
        keep = [True] * n if where is None else where
        return [_number(r, key, i) for (i, r), w in zip(recs, keep) if w and key in r]

    depths_cm = [100.0 * d for d in optional("collision_depth", collision)]
    path = optional("ee_path_length", success)
    opath = optional("orientation_path_length", success)
    times = optional("time", success)
    sparc_pairs = [(_number(r, "joint_sparc", i), _number(r, "ee_sparc", i)) for i, r in recs
                   if "joint_sparc" in r and "ee_sparc" in r]
    out: dict[str, Any] = {"num_problems": n, "num_candidates": cand}
    _rate(out, "success_pct", success)
    if all("success_dense" in r for _, r in recs):
        _rate(out, "success_dense_pct", [_flag(r, "success_dense", i) for i, r in recs])
    _rate(out, "success_robometrics_pct", robometrics)
    _rate(out, "feasibility_pct", None, feas, cand)
    _rate(out, "env_collision_pct", collision)
    _rate(out, "self_collision_pct", selfc)
    _rate(out, "joint_limit_violation_pct", joint)
    _rate(out, "physical_violation_pct", violation)
    _rate(out, "within_1cm_pct", [p < 1.0 for p in pos_cm])
    _rate(out, "within_5cm_pct", [p < 5.0 for p in pos_cm])
    _rate(out, "within_15deg_pct", [o < 15.0 for o in ori])
    _rate(out, "within_30deg_pct", [o < 30.0 for o in ori])
    _rate(out, "beyond_165deg_pct", [o > 165.0 for o in ori])
    _rate(out, "smooth_pct", [j < SMOOTH_THRESHOLD and e < SMOOTH_THRESHOLD for j, e in sparc_pairs])
    out.update({
        "collision_depth_mean_cm": _stat(depths_cm, np.mean),
        "collision_depth_median_cm": _stat(depths_cm, np.median),
        "position_error_mean_cm": float(np.mean(pos_cm)),
        "orientation_error_mean_deg": float(np.mean(ori)),
        "ee_path_length_mean_m": _stat(path, np.mean), "ee_path_length_std_m": _stat(path, np.std),
        "orientation_path_length_mean_deg": _stat(opath, np.mean),
        "orientation_path_length_std_deg": _stat(opath, np.std),
        "joint_sparc_mean": _stat([j for j, _ in sparc_pairs], np.mean),
        "ee_sparc_mean": _stat([e for _, e in sparc_pairs], np.mean),
        "time_mean_s": _stat(times, np.mean), "time_std_s": _stat(times, np.std),
    })
    return out


def summarize(records: Sequence[Mapping[str, Any]],
              group_by: Sequence[str] = ("scene_type", "problem_type")) -> MetricsTable:
    """Tables for all records ("overall"), per value of each field in ``group_by`` and per combination.

    Records lacking a grouping field only enter "overall" (and the groups of the fields they have).
    """
    records = list(records)
    if not records:
        raise ValueError("summarize needs at least one record")
    for i, r in enumerate(records):
        if not isinstance(r, Mapping):
            raise ValueError(f"record {i} is a {type(r).__name__}, expected a mapping")
        missing = [k for k in REQUIRED_KEYS if k not in r]
        if missing:
            raise ValueError(f"record {i} lacks required keys {missing}")
    indexed = list(enumerate(records))
    selections: list[dict[str, str]] = [{}]
    for key in group_by:
        selections += [{key: v} for v in sorted({str(r[key]) for r in records if key in r})]
    if len(group_by) > 1:
        combos = {tuple(str(r[k]) for k in group_by) for r in records if all(k in r for k in group_by)}
        selections += [dict(zip(group_by, c)) for c in sorted(combos)]
    values = [v for s in selections if len(s) == 1 for v in s.values()]
    groups, filters = {}, {}
    for sel in selections:
        if not sel:
            label = "overall"
        elif len(sel) == 1:
            (k, v), = sel.items()
            label = v if values.count(v) == 1 and v != "overall" else f"{k}={v}"
        else:
            label = "/".join(sel.values())
        members = [(i, r) for i, r in indexed if all(k in r and str(r[k]) == v for k, v in sel.items())]
        groups[label], filters[label] = _group_metrics(members), sel
    return MetricsTable(groups, filters)
