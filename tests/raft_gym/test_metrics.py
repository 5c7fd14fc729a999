"""Metrics: hand-worked tables, SPARC against a direct numerical integration, Wilson intervals, I/O."""
import json
import math

import numpy as np
import pytest

from raft_gym.metrics import COLUMNS, MetricsTable, sparc, summarize, wilson_interval


# ------------------------------------------------------------------ SPARC
def min_jerk_speed(t: np.ndarray, duration: float) -> np.ndarray:
    """Speed of a minimum-jerk point-to-point move of unit length: 30 τ²(1−τ)² / T."""
    tau = t / duration
    return 30 * tau**2 * (1 - tau) ** 2 / duration


def sparc_by_integration(duration: float, fc: float = 10.0, amp_th: float = 0.05) -> float:
    """Arc length of the normalised continuous Fourier magnitude, both by direct quadrature on dense grids."""
    t = np.linspace(0, duration, 4001)
    f = np.linspace(0, fc, 4001)
    spectrum = np.abs(np.trapezoid(min_jerk_speed(t, duration) * np.exp(-2j * np.pi * f[:, None] * t), t, axis=1))
    spectrum /= spectrum[0]
    last = np.flatnonzero(spectrum >= amp_th)[-1]
    f, spectrum = f[: last + 1], spectrum[: last + 1]
    return float(-np.sqrt((np.diff(f) / f[-1]) ** 2 + np.diff(spectrum) ** 2).sum())


@pytest.mark.parametrize("duration", [2.0, 4.0, 8.0])
def test_sparc_of_min_jerk_matches_direct_integration(duration):
    fs = 12.5
    t = np.arange(0, duration + 1e-9, 1 / fs)
    reference = sparc_by_integration(duration)
    assert reference == pytest.approx(-1.406, abs=2e-3)  # the profile's value, independent of its duration
    assert sparc(min_jerk_speed(t, duration), fs) == pytest.approx(reference, abs=3e-3)


def test_sparc_docstring_gaussian_and_noise():
    t = np.arange(-1, 1, 0.01)
    assert sparc(np.exp(-5 * t**2), fs=100.0) == pytest.approx(-1.41403, abs=1e-5)  # Balasubramanian's example
    fs, duration = 12.5, 4.0
    v = min_jerk_speed(np.arange(0, duration + 1e-9, 1 / fs), duration)
    rng = np.random.default_rng(0)
    noisy = np.abs(v + rng.normal(0, 0.3 * v.max(), v.shape))
    assert sparc(noisy, fs) < sparc(v, fs) - 0.5
    assert sparc(v, fs, nyquist_limit=True) == sparc(v, fs)  # a smooth profile has nothing above 2.5 Hz


def test_sparc_edge_cases():
    assert sparc(np.zeros(10), 12.5) == 0.0 and sparc([], 12.5) == 0.0
    with pytest.raises(ValueError, match="NaN"):
        sparc([1.0, np.nan], 12.5)
    with pytest.raises(ValueError, match="fs > 0"):
        sparc([1.0, 2.0], 0.0)


# ------------------------------------------------------------------ Wilson
def test_wilson_hand_worked():
    # 8/10, z = 1.95996: centre (0.8 + 0.19207)/1.38415 = 0.71674, half 0.22659
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.49016, abs=1e-4) and hi == pytest.approx(0.94332, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.27753, abs=1e-4)
    assert wilson_interval(10, 10)[1] == 1.0
    for bad in [(3, 2), (-1, 4), (1, 0)]:
        with pytest.raises(ValueError, match="0 <= k <= n"):
            wilson_interval(*bad)


# ------------------------------------------------------------------ tables
def _records():
    base = dict(collision=False, self_collision=False, joint_limit_violation=False, collision_depth=0.0,
                success_dense=False)
    return [
        dict(base, success=True, success_dense=True, position_error=0.005, orientation_error=5.0, ee_path_length=1.0,
             joint_sparc=-1.5, ee_sparc=-1.7, scene_type="tabletop", problem_type="task_oriented",
             num_candidates=5, num_feasible_candidates=3, time=0.2),
        dict(base, success=True, success_dense=False, position_error=0.002, orientation_error=10.0, ee_path_length=2.0,
             joint_sparc=-1.8, ee_sparc=-1.9, scene_type="tabletop", problem_type="neutral_start", time=0.4),
        dict(base, success=False, collision=True, collision_depth=0.02, position_error=0.03, orientation_error=20.0,
             ee_path_length=3.0, joint_sparc=-2.0, ee_sparc=-2.0, scene_type="cubby", problem_type="task_oriented"),
        dict(base, success=False, collision=True, self_collision=True, joint_limit_violation=True,
             collision_depth=0.04, position_error=0.2, orientation_error=170.0, ee_path_length=4.0,
             joint_sparc=-1.7, ee_sparc=-1.2, scene_type="cubby", problem_type="neutral_start"),
        dict(base, success=False, collision=True, collision_depth=0.09, position_error=0.001, orientation_error=1.0,
             ee_path_length=5.0, joint_sparc=-3.0, ee_sparc=-3.0, scene_type="cubby", problem_type="task_oriented"),
    ]


def test_hand_worked_overall():
    table = summarize(_records())
    g = table.groups["overall"]
    assert g["num_problems"] == 5 and g["num_candidates"] == 9  # 5 + 1 + 1 + 1 + 1
    assert g["success_pct"] == pytest.approx(40.0)
    assert g["success_robometrics_pct"] == pytest.approx(40.0)  # r5 is within 1 cm but collides
    assert g["success_dense_pct"] == pytest.approx(20.0)  # r2 collides between its waypoints
    older = summarize([{k: v for k, v in r.items() if k != "success_dense"} for r in _records()])
    assert "success_dense_pct" not in older.groups["overall"]  # rows saved before the dense column
    assert g["feasibility_pct"] == pytest.approx(100 * 4 / 9)  # 3 of r1's 5 + r2
    assert g["env_collision_pct"] == pytest.approx(60.0)
    assert g["self_collision_pct"] == pytest.approx(20.0) and g["joint_limit_violation_pct"] == pytest.approx(20.0)
    assert g["physical_violation_pct"] == pytest.approx(60.0)
    assert g["collision_depth_mean_cm"] == pytest.approx(5.0) and g["collision_depth_median_cm"] == pytest.approx(4.0)
    assert g["within_1cm_pct"] == pytest.approx(60.0) and g["within_5cm_pct"] == pytest.approx(80.0)
    assert g["within_15deg_pct"] == pytest.approx(60.0) and g["within_30deg_pct"] == pytest.approx(80.0)
    assert g["beyond_165deg_pct"] == pytest.approx(20.0)
    assert g["position_error_mean_cm"] == pytest.approx((0.5 + 0.2 + 3 + 20 + 0.1) / 5)
    assert g["orientation_error_mean_deg"] == pytest.approx(206 / 5)
    assert g["ee_path_length_mean_m"] == pytest.approx(1.5) and g["ee_path_length_std_m"] == pytest.approx(0.5)
    assert g["time_mean_s"] == pytest.approx(0.3) and g["time_std_s"] == pytest.approx(0.1)
    assert g["joint_sparc_mean"] == pytest.approx(-10.0 / 5) and g["ee_sparc_mean"] == pytest.approx(-9.8 / 5)
    assert g["smooth_pct"] == pytest.approx(60.0)  # r2, r3, r5 have both < −1.6
    lo, hi = wilson_interval(2, 5)
    assert g["success_pct_ci95"] == pytest.approx([100 * lo, 100 * hi])
    assert g["orientation_path_length_mean_deg"] is None  # no record carries it


def test_hand_worked_groups():
    table = summarize(_records())
    assert list(table.groups) == ["overall", "cubby", "tabletop", "neutral_start", "task_oriented",
                                  "cubby/neutral_start", "cubby/task_oriented", "tabletop/neutral_start",
                                  "tabletop/task_oriented"]
    assert table.filters["cubby/task_oriented"] == {"scene_type": "cubby", "problem_type": "task_oriented"}
    assert table.groups["tabletop"]["success_pct"] == 100.0 and table.groups["cubby"]["success_pct"] == 0.0
    assert table.groups["cubby"]["collision_depth_median_cm"] == pytest.approx(4.0)
    assert table.groups["cubby"]["ee_path_length_mean_m"] is None  # no successes
    assert table.groups["task_oriented"]["num_problems"] == 3
    assert table.groups["task_oriented"]["feasibility_pct"] == pytest.approx(100 * 3 / 7)
    assert table.groups["cubby/task_oriented"]["collision_depth_mean_cm"] == pytest.approx(5.5)
    assert table.groups["tabletop"]["collision_depth_mean_cm"] is None


def test_feasibility_defaults_and_derived_fields():
    recs = [dict(success=False, collision=False, self_collision=False, joint_limit_violation=True,
                 position_error=0.004, orientation_error=3.0),
            dict(success=True, collision=False, self_collision=False, joint_limit_violation=False,
                 position_error=0.004, orientation_error=3.0)]
    g = summarize(recs).groups["overall"]
    assert list(summarize(recs).groups) == ["overall"]
    assert g["feasibility_pct"] == 50.0 and g["physical_violation_pct"] == 50.0
    assert g["success_robometrics_pct"] == 50.0 and g["smooth_pct"] is None


def test_bad_records():
    with pytest.raises(ValueError, match="at least one"):
        summarize([])
    with pytest.raises(ValueError, match="lacks required keys"):
        summarize([{"success": True}])
    rec = _records()[1]
    with pytest.raises(ValueError, match="position_error"):
        summarize([dict(rec, position_error=float("nan"))])
    with pytest.raises(ValueError, match="num_feasible_candidates"):
        summarize([dict(rec, num_candidates=3)])
    with pytest.raises(ValueError, match="num_candidates >= 1"):
        summarize([dict(rec, num_candidates=2, num_feasible_candidates=3)])


def test_json_round_trip():
    table = summarize(_records())
    text = table.to_json()
    assert "NaN" not in text and json.loads(text)["columns"] == list(COLUMNS)
    assert MetricsTable.from_json(text) == table
    assert set(COLUMNS) <= set(table.groups["overall"])


def test_markdown_lists_every_value():
    table = summarize(_records())
    lines = table.to_markdown().strip().splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert header == ["metric", *table.groups]
    rows = {cells[0]: cells[1:] for cells in
            ([c.strip() for c in line.strip("|").split("|")] for line in lines[2:])}
    assert len(rows) == len(COLUMNS)
    overall = dict(zip(header[1:], zip(*rows.values())))["overall"]
    by_label = dict(zip(rows, overall))
    g = table.groups["overall"]
    lo, hi = g["success_pct_ci95"]
    assert by_label["success %"] == f"{g['success_pct']:.2f} [{lo:.1f}, {hi:.1f}]"
    assert float(by_label["collision depth median (cm)"]) == pytest.approx(4.0)
    assert by_label["problems"] == "5" and by_label["EE orientation path mean (°, successes)"] == "–"
    assert math.isclose(float(by_label["joint SPARC mean"]), -2.0)
    with pytest.raises(ValueError, match="unknown groups"):
        table.to_markdown(groups=["nope"])


def test_verifier_records_summarize():
    from raft_gym.robot import NEUTRAL, fk
    from raft_gym.sim import BulletVerifier

    q = NEUTRAL.numpy()
    offset = np.array([0.3, 0.3, 0.3, 0.3, 0.3, 0.0, 0.0])  # a free start (spheres, bullet) 0.3 rad away
    traj = np.stack([q + offset * (1 - s) for s in np.linspace(0, 1, 30)])
    with BulletVerifier() as verifier:
        info = verifier.evaluate(traj, fk(NEUTRAL).numpy())
    table = summarize([dict(info, scene_type="dresser", problem_type="neutral_goal")])
    g = table.groups["dresser/neutral_goal"]
    assert g["success_pct"] == 100.0 and g["joint_sparc_mean"] == pytest.approx(float(info["joint_sparc"]))
    assert g["ee_path_length_mean_m"] == pytest.approx(float(info["ee_path_length"]))
