"""Independent re-check of raft-gym verdicts with the MπNets authors' own libraries (robofin 0.0.4.4, geometrout 0.1.3).

Nothing from ``raft_gym`` or ``agents`` is imported: the robot models, FK, collision checks and primitives all come
from robofin / geometrout, so this is a second opinion on our validity rule (benchmark spec §6.2–§6.3):

* scene collision  ⇔ robofin's low-detail bullet Franka (``panda.urdf``) AND its high-detail one (``hd_panda.urdf``)
  both penetrate an obstacle (``BulletFranka.in_collision``: ``getClosestPoints`` at distance 0, base link ignored,
  zero-volume obstacles skipped by ``Bullet.load_primitives``);
* self collision   ⇔ high-detail bullet self contacts (robofin's link filter) OR ``FrankaCollisionSpheres.
  has_self_collision`` (fingers at 0.025 m);
* joint limits     ⇔ ``FrankaRobot.within_limits`` (published limits ± 1e-5) fails;
* success          ⇔ position error < 1 cm AND orientation error < 15° (right_gripper, robofin's numba FK) AND the
  region check (geometrout SDFs: final position inside the target volume, not inside a negative volume that does
  not itself contain the target position) AND no violation at any stored waypoint.

Run it with the oracle venv (it has robofin, geometrout, pybullet, h5py; IK is stubbed out and never called):

    /work/oracle/bin/python scripts/oracle_recheck.py rows runs/eval.h5 [--limit N] [--json OUT]
    /work/oracle/bin/python scripts/oracle_recheck.py splits mini both_solvable [--every K] [--json OUT]

``rows`` reads the HDF5 of ``raft-gym evaluate --save`` and prints the agreement of ``success`` (Wilson 95 %
interval), the ours × oracle confusion table, per-flag agreement and the disagreeing rows; exit 1 when the success
agreement is below ``--min-agreement`` (default 0.97). ``splits`` checks the start and goal configuration of every
K-th problem of bundled splits (by name) or problems files (by path); exit 1 if any is flagged by the sphere
checker or invalid under the rule. Exit 2 on bad input.
"""
import argparse
import gzip
import json
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
import numpy as np  # noqa: E402
import torch  # noqa: E402  (robofin.collision imports it; keep it to one thread)
from geometrout import Cuboid, Cylinder, SE3, SO3  # noqa: E402
from robofin.bullet import Bullet  # noqa: E402
from robofin.collision import FrankaCollisionSpheres  # noqa: E402
from robofin.kinematics.numba import franka_arm_link_fk  # noqa: E402
from robofin.robot_constants import FrankaConstants  # noqa: E402
from robofin.robots import FrankaRobot  # noqa: E402

torch.set_num_threads(1)

SPLITS_DIR = Path(__file__).resolve().parents[1] / "raft_gym" / "data" / "splits"
ROWS_FORMAT = "raft_gym.evaluation_rows"
PROBLEMS_FORMAT = "raft_gym.problems"
PRISMATIC = 0.025  # m, finger opening everywhere in MπNets
POSITION_TOL, ORIENTATION_TOL = 0.01, 15.0  # m, deg
RIGHT_GRIPPER = int(FrankaConstants.ARM_LINKS.right_gripper)  # index into franka_arm_link_fk's poses
FLAGS = ["success", "collision", "self_collision", "joint_limit_violation", "in_target_volume", "in_negative_volume"]
ERROR_TOLS = {"position_error": 1e-4, "orientation_error": 0.1}  # m, deg: differences beyond these are listed


class InputError(Exception):
    """Bad input: reported as one line, no traceback."""


# ---------------------------------------------------------------------------------------------- primitives
def primitive_from_json(d):
    """A raft-gym primitive dict ({"primitive": "cuboid"|"cylinder", center, dims | radius+height, quat wxyz})."""
    try:
        if d["primitive"] == "cuboid":
            return Cuboid(np.asarray(d["center"], float), np.asarray(d["dims"], float), np.asarray(d["quat"], float))
        if d["primitive"] == "cylinder":
            return Cylinder(np.asarray(d["center"], float), float(d["radius"]), float(d["height"]),
                            np.asarray(d["quat"], float))
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"bad primitive {d!r}: {e}") from None
    raise InputError(f"unknown primitive kind in {d!r}")


def primitives_from_columns(f, i):
    """Row i's scene from the MπNets-named columns; all-zero rows (centre, size and quaternion) are padding."""
    out = []
    for c, d, q in zip(f["cuboid_centers"][i], f["cuboid_dims"][i], f["cuboid_quaternions"][i]):
        if np.any(c) or np.any(d) or np.any(q):
            out.append(Cuboid(c, d, q))
    for c, r, h, q in zip(f["cylinder_centers"][i], f["cylinder_radii"][i], f["cylinder_heights"][i],
                          f["cylinder_quaternions"][i]):
        if np.any(c) or np.any(r) or np.any(h) or np.any(q):
            out.append(Cylinder(c, float(r[0]), float(h[0]), q))
    return out


# ---------------------------------------------------------------------------------------------- the oracle
class Oracle:
    """Two robofin bullet worlds (low / high detail Franka) sharing one scene, plus the sphere self checker."""

    def __init__(self):
        self.sims = [Bullet(gui=False), Bullet(gui=False)]
        self.ld = self.sims[0].load_robot(FrankaRobot, hd=False, default_prismatic_value=PRISMATIC)
        self.hd = self.sims[1].load_robot(FrankaRobot, hd=True, default_prismatic_value=PRISMATIC)
        self.spheres = FrankaCollisionSpheres()

    def set_scene(self, primitives):
        for sim in self.sims:
            sim.clear_all_obstacles()
            sim.load_primitives(primitives)  # skips zero-volume primitives, as MπNets' evaluator does

    def config(self, q):
        """Verdicts of one configuration (7,) in the current scene."""
        self.ld.marionette(q)
        self.hd.marionette(q)
        ld_scene = self.ld.in_collision(self.sims[0].obstacle_ids, check_self=False)
        hd_scene = self.hd.in_collision(self.sims[1].obstacle_ids, check_self=False)
        hd_self = self.hd.in_collision([], check_self=True)
        sphere_self = bool(self.spheres.has_self_collision(q, PRISMATIC))
        flags = {"ld_scene": bool(ld_scene), "hd_scene": bool(hd_scene), "collision": bool(ld_scene and hd_scene),
                 "hd_self": bool(hd_self), "sphere_self": sphere_self, "self_collision": bool(hd_self or sphere_self),
                 "joint_limit_violation": not FrankaRobot.within_limits(q)}
        flags["valid"] = not (flags["collision"] or flags["self_collision"] or flags["joint_limit_violation"])
        return flags


def right_gripper(q):
    """SE3 of right_gripper (= link8 · Trans(0, 0, 0.1) · Rz(3π/4)) at q, robofin's numba FK."""
    return SE3.from_matrix(franka_arm_link_fk(np.asarray(q, float), PRISMATIC, np.eye(4))[RIGHT_GRIPPER])


def score_trajectory(oracle, traj, goal7, target_volume, negative_volumes):
    """The oracle's verdicts on a trajectory (H, 7) to a goal pose (xyz + wxyz), in the current scene."""
    per = [oracle.config(q) for q in traj]
    out = {k: any(p[k] for p in per) for k in ("collision", "self_collision", "joint_limit_violation",
                                                 "hd_self", "sphere_self", "ld_scene", "hd_scene")}
    final, target = right_gripper(traj[-1]), SE3(np.asarray(goal7[:3], float), np.asarray(goal7[3:], float))
    out["position_error"] = float(np.linalg.norm(final.pos - target.pos))
    out["orientation_error"] = float(abs((final.so3 * target.so3.inverse).degrees))
    out["in_target_volume"] = target_volume is None or bool(target_volume.sdf(final.pos) <= 0)
    out["in_negative_volume"] = any(v.sdf(final.pos) <= 0 for v in negative_volumes if v.sdf(target.pos) > 0)
    violation = out["collision"] or out["self_collision"] or out["joint_limit_violation"]
    out["success"] = bool(out["position_error"] < POSITION_TOL and out["orientation_error"] < ORIENTATION_TOL
                          and out["in_target_volume"] and not out["in_negative_volume"] and not violation)
    return out


def wilson(k, n, z=1.96):
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    centre, half = (p + z * z / (2 * n)) / (1 + z * z / n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


# ---------------------------------------------------------------------------------------------- rows mode
def read_rows(path, limit):
    try:
        import h5py
    except ImportError:
        raise InputError("h5py is missing: /work/oracle/bin/pip install h5py") from None

    if not Path(path).is_file():
        raise InputError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise InputError(f"{path}: not an HDF5 file ({e})") from None
    if f.attrs.get("format") != ROWS_FORMAT:
        raise InputError(f"{path}: attribute format is {f.attrs.get('format')!r}, expected {ROWS_FORMAT!r}")
    need = ["cuboid_centers", "cuboid_dims", "cuboid_quaternions", "cylinder_centers", "cylinder_radii",
            "cylinder_heights", "cylinder_quaternions", "goal_pose", "trajectory", "agent", "problem_index",
            "problem_json", "metrics/success"]
    missing = [k for k in need if k not in f]
    if missing:
        raise InputError(f"{path}: missing datasets {missing}")
    traj = f["trajectory"]
    if traj.ndim != 3 or traj.shape[2] != 7 or traj.shape[0] == 0 or f["goal_pose"].shape != (traj.shape[0], 7):
        raise InputError(f"{path}: expected trajectory (R, H, 7) with R >= 1 and goal_pose (R, 7), got "
                         f"{traj.shape} and {f['goal_pose'].shape}")
    return f, traj.shape[0] if limit is None else min(limit, traj.shape[0])


def run_rows(args):
    f, n = read_rows(args.file, args.limit)
    verify = f.attrs.get("verify")
    print(f"{args.file}: {n} rows (of {len(f['trajectory'])}), split {f.attrs.get('split')!r}, verify {verify!r}")
    if verify not in (None, "bullet"):
        print(f"  note: our verdicts came from verify={verify!r}, not the bullet rule")
    agents, problem_json = f["agent"].asstr()[:n], f["problem_json"].asstr()[:n]
    ours = {k: f[f"metrics/{k}"][:n] for k in [*FLAGS, *ERROR_TOLS] if f"metrics/{k}" in f}
    oracle, rows = Oracle(), []
    for i in range(n):
        problem = json.loads(problem_json[i])
        target = problem.get("target_volume")
        target = None if target is None else primitive_from_json(target)
        negatives = [primitive_from_json(v) for v in problem.get("negative_volumes") or []]
        oracle.set_scene(primitives_from_columns(f, i))
        verdict = score_trajectory(oracle, f["trajectory"][i], f["goal_pose"][i], target, negatives)
        diff = [k for k in FLAGS if k in ours and bool(ours[k][i]) != verdict[k]]
        diff += [k for k, tol in ERROR_TOLS.items() if k in ours and abs(float(ours[k][i]) - verdict[k]) > tol]
        rows.append({"row": i, "agent": agents[i], "problem_index": int(f["problem_index"][i]),
                     "ours": {k: (bool(v[i]) if k in FLAGS else float(v[i])) for k, v in ours.items()},
                     "oracle": verdict, "differs": diff})
        if not args.quiet and (i + 1) % 25 == 0:
            print(f"  {i + 1}/{n} rows checked", flush=True)

    # agreement of success, confusion table, per-flag agreement
    agree = sum(r["ours"]["success"] == r["oracle"]["success"] for r in rows)
    lo, hi = wilson(agree, n)
    table = {(a, b): sum(r["ours"]["success"] == a and r["oracle"]["success"] == b for r in rows)
             for a in (True, False) for b in (True, False)}
    print(f"\nsuccess agreement: {agree}/{n} = {agree / max(n, 1):.1%}  (Wilson 95 % [{lo:.1%}, {hi:.1%}])")
    print("                 oracle success  oracle failure")
    print(f"  ours success   {table[True, True]:>14}  {table[True, False]:>14}")
    print(f"  ours failure   {table[False, True]:>14}  {table[False, False]:>14}")
    per_agent = {}
    for name in dict.fromkeys(r["agent"] for r in rows):
        mine = [r for r in rows if r["agent"] == name]
        per_agent[name] = {"agree": sum(r["ours"]["success"] == r["oracle"]["success"] for r in mine), "n": len(mine),
                           "ours_success": sum(r["ours"]["success"] for r in mine),
                           "oracle_success": sum(r["oracle"]["success"] for r in mine)}
        a = per_agent[name]
        print(f"  {name:<24} agree {a['agree']:>4}/{a['n']:<4} success ours {a['ours_success']:>4}, "
              f"oracle {a['oracle_success']:>4}")
    flags = {}
    for k in [*FLAGS, *ERROR_TOLS]:
        if k in ours:
            same = sum(k not in r["differs"] for r in rows)
            flags[k] = {"agree": same, "n": n, "ours_true": None if k in ERROR_TOLS else int(sum(ours[k][:n])),
                        "oracle_true": None if k in ERROR_TOLS else sum(r["oracle"][k] for r in rows)}
            counts = "" if k in ERROR_TOLS else f"   ours {flags[k]['ours_true']:>4} true, oracle {flags[k]['oracle_true']:>4}"
            tol = f" (|Δ| ≤ {ERROR_TOLS[k]})" if k in ERROR_TOLS else ""
            print(f"  {k + tol:<32} agree {same:>5}/{n}{counts}")
    sub = {k: sum(r["oracle"][k] for r in rows) for k in ("ld_scene", "hd_scene", "hd_self", "sphere_self")}
    print("  oracle terms (rows with any waypoint): " + ", ".join(f"{k} {v}" for k, v in sub.items()))
    bad = [r for r in rows if r["differs"]]
    print(f"\n{len(bad)} rows differ:" if bad else "\nno row differs")
    for r in bad:
        terms = ", ".join(f"{k} ours={r['ours'][k]:.4g} oracle={r['oracle'][k]:.4g}" if k in ERROR_TOLS
                          else f"{k} ours={r['ours'][k]} oracle={r['oracle'][k]}" for k in r["differs"])
        print(f"  row {r['row']:>4}  {r['agent']:<24} problem {r['problem_index']:>5}: {terms}")
    summary = {"mode": "rows", "file": str(args.file), "rows": n, "verify": None if verify is None else str(verify),
               "success_agreement": agree / max(n, 1), "wilson95": [lo, hi],
               "confusion": {f"ours_{'success' if a else 'failure'}__oracle_{'success' if b else 'failure'}": v
                             for (a, b), v in table.items()},
               "per_agent": per_agent, "flags": flags, "oracle_terms": sub, "disagreements": bad}
    ok = agree / max(n, 1) >= args.min_agreement
    print(f"\n{'PASS' if ok else 'FAIL'}: success agreement {agree / max(n, 1):.1%} "
          f"{'≥' if ok else '<'} {args.min_agreement:.0%}")
    return summary, 0 if ok else 1


# ---------------------------------------------------------------------------------------------- splits mode
def load_split(name_or_path):
    path = Path(name_or_path)
    if not path.is_file():
        path = SPLITS_DIR / f"{name_or_path}.json.gz"
        index = SPLITS_DIR / "index.json"
        if index.is_file():
            entry = json.loads(index.read_text()).get("splits", {}).get(str(name_or_path))
            if entry:
                path = SPLITS_DIR / entry["file"]
    if not path.is_file():
        raise InputError(f"{name_or_path}: neither a file nor a bundled split in {SPLITS_DIR}")
    try:
        raw = path.read_bytes()
        data = json.loads(gzip.decompress(raw) if raw[:2] == b"\x1f\x8b" else raw)
    except (OSError, EOFError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: not a readable problems file ({type(e).__name__}: {e})") from None
    if isinstance(data, dict):
        if data.get("format") != PROBLEMS_FORMAT or not isinstance(data.get("problems"), list):
            raise InputError(f"{path}: not a {PROBLEMS_FORMAT} file")
        data = data["problems"]
    if not isinstance(data, list) or not all(isinstance(p, dict) and "q_start" in p and "obstacles" in p for p in data):
        raise InputError(f"{path}: expected a list of problems with q_start and obstacles")
    return path, data


def run_splits(args):
    oracle, summary, failed = Oracle(), {"mode": "splits", "every": args.every, "splits": {}}, False
    for name in args.splits:
        path, problems = load_split(name)
        counts = {k: 0 for k in ("configs", "goals_unavailable", "sphere_self", "hd_self", "collision",
                                 "ld_scene", "hd_scene", "joint_limit_violation", "invalid", "flagged")}
        flagged, flagged_problems = [], set()
        for i in range(0, len(problems), args.every):
            p = problems[i]
            oracle.set_scene([primitive_from_json(o) for o in p["obstacles"]])
            configs = {"start": p["q_start"], "goal": p.get("q_goal")}
            if configs["goal"] is None:
                counts["goals_unavailable"] += 1
                del configs["goal"]
            for which, q in configs.items():
                v = oracle.config(np.asarray(q, float))
                counts["configs"] += 1
                for k in ("sphere_self", "hd_self", "collision", "ld_scene", "hd_scene", "joint_limit_violation"):
                    counts[k] += v[k]
                counts["invalid"] += not v["valid"]
                if v["sphere_self"] or not v["valid"]:
                    counts["flagged"] += 1
                    flagged_problems.add(i)
                    flagged.append({"problem": i, "which": which, "scene_type": p.get("scene_type"),
                                    "problem_type": p.get("problem_type"),
                                    "terms": [k for k in ("sphere_self", "hd_self", "collision",
                                                          "joint_limit_violation") if v[k]]})
        checked, counts["problems_flagged"] = len(range(0, len(problems), args.every)), len(flagged_problems)
        print(f"{name} ({path.name}): {checked} of {len(problems)} problems, {counts['configs']} configurations "
              f"({counts['goals_unavailable']} goals unavailable)")
        print(f"  sphere self {counts['sphere_self']}, HD self {counts['hd_self']}, scene collision "
              f"{counts['collision']} (LD {counts['ld_scene']}, HD {counts['hd_scene']}), joint limits "
              f"{counts['joint_limit_violation']}; invalid under the rule {counts['invalid']}; "
              f"flagged {counts['flagged']} ({counts['flagged'] / max(counts['configs'], 1):.1%}); problems with a "
              f"flagged start or goal {len(flagged_problems)} ({len(flagged_problems) / max(checked, 1):.1%})")
        for x in flagged[:args.show]:
            print(f"    problem {x['problem']:>5} {x['which']:<5} {x['scene_type']}/{x['problem_type']}: "
                  f"{', '.join(x['terms'])}")
        if len(flagged) > args.show:
            print(f"    ... {len(flagged) - args.show} more")
        summary["splits"][str(name)] = {"file": str(path), "problems": len(problems), "checked": checked,
                                        "counts": counts, "flagged": flagged}
        failed |= counts["flagged"] > 0
    print("FAIL: some start/goal is flagged" if failed else "PASS: no start/goal flagged")
    return summary, 1 if failed else 0


# ---------------------------------------------------------------------------------------------- CLI
def main(argv=None):
    parser = argparse.ArgumentParser(prog="oracle_recheck.py", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="mode", required=True)
    rows = sub.add_parser("rows", help="re-check rows saved by `raft-gym evaluate --save`")
    rows.add_argument("file")
    rows.add_argument("--limit", type=int, help="only the first N rows")
    rows.add_argument("--min-agreement", type=float, default=0.97, help="exit 1 below this success agreement")
    rows.add_argument("--quiet", action="store_true", help="no progress lines")
    splits = sub.add_parser("splits", help="check the starts and goals of splits")
    splits.add_argument("splits", nargs="+", metavar="NAME_OR_PATH")
    splits.add_argument("--every", type=int, default=1, help="check every K-th problem (default 1)")
    splits.add_argument("--show", type=int, default=10, help="list at most this many flagged configurations")
    for p in (rows, splits):
        p.add_argument("--json", metavar="OUT", help="write the summary as JSON")
    args = parser.parse_args(argv)
    for name in ("limit", "every"):
        if getattr(args, name, None) is not None and getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1")
    try:
        summary, status = run_rows(args) if args.mode == "rows" else run_splits(args)
    except InputError as e:
        print(f"oracle_recheck.py: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=2, default=float))
    return status


if __name__ == "__main__":
    sys.exit(main())
