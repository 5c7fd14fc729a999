"""Evaluation on a frozen split (``raft-gym evaluate``): the NeurRAFT planner regimes and two reference points.

    raft-gym evaluate --checkpoint runs/pretrain/last.pt --split mini --json runs/eval.json --markdown runs/eval.md
    raft-gym evaluate --split mini --num-problems 8 --references pointcloud_ompl,expert --save runs/eval.h5

**Agents.** ``--checkpoint`` gives one :class:`agents.planner.NeurRAFTPlanner` per regime (``--regimes``, the
paper's 1 IK × 1, K IK × 1, 1 IK × 5, K IK × 5 samples), named ``neurraft_<regime>``, acting through an env with
the checkpoint's N anchors. The references (``--references``) plan dense paths:

* ``pointcloud_ompl`` — a classical planner that sees only the observation (points, q_start, goal pose):
  :class:`agents.pointcloud_agent.PointCloudOMPLAgent` (OMPL on the geometry reconstructed from the observed
  points, ``--time-limit`` 1 s per problem);
* ``expert`` — PRIVILEGED: :class:`DenseExpertAgent`, the global expert on the TRUE scene (and the sampler's
  goal configuration where the problem has one), its pybullet-verified 50 waypoints;
* ``hybrid_expert`` — PRIVILEGED: :class:`DenseHybridAgent`, the hybrid expert (task-space plan + reactive
  controller) on the TRUE scene, to the goal pose, its verified 50 waypoints (the paper's "Hybrid Planner" row).

Dense paths act through an env with ``num_anchors = num_waypoints = 50``: the spline then reproduces the 50
waypoints bit-exactly, so the env scores exactly the planner's path (:mod:`agents.pointcloud_agent`). A failed
reference plan is the no-motion plan (scored as a failure) with ``plan_found`` False.

**Loop** (:func:`evaluate`). Per agent: one :class:`~raft_gym.envs.PlanningVectorEnv` over the split (its
``verify`` mode, 50 waypoints), reset with ``seed`` at the first batch, then the selected problems in order
(:func:`select_problems`: every ``stride``-th, the first ``num_problems`` of those), ``num_envs`` at a time (``problem_index`` reset option; the last batch is padded by wrapping
around and the padding dropped); ``agent.plan(obs)`` when the agent has it (else ``predict_action``) →
``env.step``. Every agent sees the same observations (same seed, same batches). Privileged agents
(:class:`agents.baselines.PrivilegedAgent`) get the env's true problems.

**Records** (one per agent × problem): the step's info (:data:`raft_gym.engine.INFO_DTYPES`), ``reward``,
``agent``, ``scene_type``, ``problem_type``, ``problem_index``, ``time`` (s per problem: the plan's own
``timings["total"]`` when it reports one, else the batch's wall time / batch size) and ``time_<step>`` for the
plan's other timings; ``arrays`` (not in the JSON) holds the ``anchors`` (N, 7) as scored (anchor 0 pinned to
the true q_start) and the scored ``trajectory`` (50, 7). Feasibility (the paper: the fraction of ALL sampled candidates that are entirely collision-free):

* a plan with ``candidates`` (M, N, 7): every candidate is pinned to q_start, splined to 50 waypoints and scored
  by the env's own scoring (:func:`raft_gym.engine.score`, the same ``verify`` mode: pybullet meshes on
  the true scene for "bullet", the sphere model for "spheres") — privileged, evaluation only; feasible ⇔ no
  scene collision, no self collision, no joint-limit violation (reaching the goal is not required). The record
  gets ``num_candidates``, ``num_feasible_candidates``, ``chosen``, ``chosen_feasible`` and, when the plan
  carries its own per-candidate ``feasible`` flags (the planner's observed-cloud filter),
  ``chosen_filter_feasible``;
* a planner plan without any IK goal (``ik_found`` False: its candidates loop back to q_start) counts as one
  infeasible candidate, with ``plan_found`` False;
* a dense reference plan is its own one candidate (feasible ⇔ a plan was found and has no violation);
* otherwise :func:`raft_gym.metrics.summarize` counts the record as one candidate.

**Summary.** :func:`summarize_records` → one :class:`~raft_gym.metrics.MetricsTable` per agent (overall, per
scene family, per problem type and per combination; rates with 95 % Wilson intervals); :func:`to_markdown`
(headline table, success and feasibility per family / type); :func:`to_json` →
``{"format": "raft_gym.evaluation", "version": 1, "split", "split_file", "num_problems", "settings",
"agents": {name: {"num_anchors", "table": MetricsTable.to_dict(), "records": [...]}}}``.

**HDF5** (``--save``, :func:`save_h5`): one row per (agent, problem): the scene in MπNets' key names
(``cuboid_centers`` / ``cuboid_dims`` (R, C, 3), ``cuboid_quaternions`` (R, C, 4) wxyz, ``cylinder_centers``
(R, Y, 3), ``cylinder_radii`` / ``cylinder_heights`` (R, Y, 1), ``cylinder_quaternions`` (R, Y, 4); float64 here,
not MπNets' float32, so a re-check sees the exact scene; zero rows are padding, zero-volume boards kept), ``q_start``
(R, 7), ``goal_pose`` (R, 7) xyz + wxyz, ``anchors`` (R, N_max, 7) zero-padded with ``num_anchors`` (R,),
``trajectory`` (R, 50, 7), ``agent`` / ``scene_type`` / ``problem_type`` / ``problem_json`` (UTF-8 strings; the
problem's JSON carries the target and negative volumes of the success rule), ``problem_index`` (R,), and
``metrics/<key>`` (R,) for every scalar of the record. File attributes: ``format`` = "raft_gym.evaluation_rows",
``version``, ``split``, ``verify``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch

from agents.baselines import PrivilegedAgent, _batched
from agents.pointcloud_agent import DENSE_WAYPOINTS, DensePlan, PointCloudOMPLAgent, dense_action
from raft_gym import engine
from raft_gym.envs import PlanningVectorEnv
from raft_gym.metrics import MetricsTable, summarize
from raft_gym.problems import PlanningProblem, load_problems
from raft_gym.scene.primitives import Cuboid, Cylinder

__all__ = ["REGIMES", "REFERENCES", "DEFAULT_REFERENCES", "DenseExpertAgent", "DenseHybridAgent", "select_problems",
           "split_problems", "score_candidates", "evaluate",
           "summarize_records", "to_markdown", "to_json", "save_h5", "build_parser", "main"]

REGIMES = ("1x1", "Kx1", "1x5", "Kx5")
REFERENCES = ("pointcloud_ompl", "expert", "hybrid_expert")
DEFAULT_REFERENCES = ("pointcloud_ompl", "expert")
FORMAT, VERSION = "raft_gym.evaluation", 1
H5_FORMAT = "raft_gym.evaluation_rows"


class _DenseReference(PrivilegedAgent):
    """A privileged planner of dense paths: ``self.expert`` an ``expert_class`` of :mod:`raft_gym.experts`
    (``planner`` within ``time_limit`` s, 50 waypoints); ``plan`` → DensePlans, ``predict_action`` their
    anchors."""

    expert_class = "GlobalExpert"

    def __init__(self, num_anchors: int = DENSE_WAYPOINTS, seed: int = 0, env=None, planner: str = "rrtconnect",
                 time_limit: float = 2.0, device: str | torch.device = "cpu"):
        super().__init__(num_anchors, seed, env)
        from raft_gym import experts

        self.expert = getattr(experts, self.expert_class)(planner=planner, time_limit=time_limit, seed=seed,
                                                          device=device, num_waypoints=DENSE_WAYPOINTS)

    def predict_action(self, obs: dict, problems: list[PlanningProblem] | None = None) -> np.ndarray:
        return np.stack([p.anchors for p in self.plan(obs, problems)])


class DenseExpertAgent(_DenseReference):
    """PRIVILEGED reference: :class:`raft_gym.experts.GlobalExpert` on the TRUE scene (RRTConnect, its verified
    trajectory of 50 waypoints, the sampler's ``q_goal`` when the problem has one, else collision-free IK on the
    true scene). Unlike :class:`agents.baselines.ExpertAgent` (the expert as an 8-anchor sequence with a
    straight-line fallback) the env scores the expert's own dense path, and a failure stays a failure."""

    name = "expert"

    def plan(self, obs: dict, problems: list[PlanningProblem] | None = None) -> list[DensePlan]:
        q_start = _batched(obs, "q_start", 7)
        out = []
        for b, problem in enumerate(self._problems(problems, q_start)):
            t = time.perf_counter()
            result = self.expert.solve(problem, seed=int(self.rng.integers(2**31)))
            traj = result.trajectory if result.success else None
            out.append(DensePlan(dense_action(traj, q_start[b], self.num_anchors), bool(result.success),
                                 {**{k: float(v) for k, v in result.timings.items()},
                                  "total": time.perf_counter() - t}, result.reason))
        return out


class DenseHybridAgent(_DenseReference):
    """PRIVILEGED reference: :class:`raft_gym.experts.HybridExpert` on the TRUE scene (task-space plan to the
    goal pose within ``time_limit`` s (``raft-gym evaluate --hybrid-time-limit``, default 5), tracked by the batched reactive controller, retimed and verified: its
    50 waypoints; a rejected demo is the no-motion plan). One batched ``solve_batch`` call per observation
    batch; a plan's ``total`` time is the batch's wall time / batch size."""

    name = "hybrid_expert"
    expert_class = "HybridExpert"

    def plan(self, obs: dict, problems: list[PlanningProblem] | None = None) -> list[DensePlan]:
        q_start = _batched(obs, "q_start", 7)
        problems = self._problems(problems, q_start)
        t = time.perf_counter()
        results = self.expert.solve_batch(problems, [int(self.rng.integers(2**31)) for _ in problems])
        share = (time.perf_counter() - t) / len(problems)
        return [DensePlan(dense_action(r.trajectory if r.success else None, q_start[b], self.num_anchors),
                          bool(r.success), {**{k: float(v) for k, v in r.timings.items()}, "total": share}, r.reason)
                for b, r in enumerate(results)]


# ---------------------------------------------------------------------------------------------- evaluation
def select_problems(total: int, num_problems: int | None = None, stride: int = 1) -> list[int]:
    """Indices of the evaluated problems of a split of ``total``: every ``stride``-th (0, stride, 2·stride, …;
    bundled splits are ordered by family and type, so a stride samples them all), the first ``num_problems``
    of those (all when None)."""
    def bad(value) -> bool:
        return isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1

    if num_problems is not None and bad(num_problems):
        raise ValueError(f"num_problems must be an int >= 1 or None, got {num_problems!r}")
    if bad(stride):
        raise ValueError(f"stride must be an int >= 1, got {stride!r}")
    return list(range(0, total, int(stride)))[:num_problems]


def split_problems(split: str | os.PathLike, num_problems: int | None = None, stride: int = 1
                   ) -> tuple[Path, list[PlanningProblem]]:
    """(problems file, the problems :func:`select_problems` picks from it) of a bundled split name or file; with
    a ``stride`` > 1 item i is NOT the split's problem i (a record's ``problem_index`` is)."""
    path = engine.resolve_split(split)
    problems = load_problems(path)
    return path, [problems[i] for i in select_problems(len(problems), num_problems, stride)]


def score_candidates(candidates, problem: PlanningProblem, verify: str = "bullet",
                     verifier: engine.SceneVerifier | None = None, num_waypoints: int = DENSE_WAYPOINTS,
                     device: str | torch.device = "cpu") -> np.ndarray:
    """(M,) bool ``feasible`` of candidate anchor sequences (M, N, 7) of one problem, each pinned to q_start and
    splined to ``num_waypoints``: no scene collision, self collision or joint-limit violation — MπNets' rule
    at the waypoints (``verify="bullet"``, early exit at the first violation) or the env's sphere scores
    (``"spheres"``). PRIVILEGED (true scene)."""
    cands = engine.check_actions(candidates, np.shape(candidates))
    if cands.ndim != 3 or cands.shape[0] < 1 or cands.shape[2] != 7:
        raise ValueError(f"candidates must have shape (M, N, 7), M >= 1, got {cands.shape}")
    batch = engine.ProblemBatch(len(cands), device)
    for i in range(len(cands)):
        batch.set(i, problem)
    traj, _ = engine.trajectories(cands, batch.tensors()["q_start"], num_waypoints)
    if verify == "bullet":
        rule = (verifier or engine.SceneVerifier()).get(problem)
        return np.array([rule.all_valid(t) for t in traj.cpu().numpy()])
    out = engine.score(traj, batch, verify)
    return ~(out["collision"] | out["self_collision"] | out["joint_limit_violation"])


def _numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _num_anchors(agent, default: int) -> int:
    """The agent's anchor count: ``agent.num_anchors``, else its model config's, else ``default``."""
    n = getattr(agent, "num_anchors", None)
    if n is None:
        for owner in (getattr(agent, "config", None), getattr(getattr(agent, "model", None), "cfg", None),
                      getattr(getattr(agent, "model", None), "config", None)):
            n = getattr(owner, "num_anchors", None)
            if n is not None:
                break
    return int(default if n is None else n)


def _act(agent, obs: dict, env: PlanningVectorEnv) -> tuple[np.ndarray, list | None, float]:
    """(actions (B, N, 7), the plans or None, wall time (s)) of one batch."""
    kwargs = {"problems": env.problems} if isinstance(agent, PrivilegedAgent) else {}
    t = time.perf_counter()
    if hasattr(agent, "plan"):
        plans = list(agent.plan(obs, **kwargs))
        actions = np.stack([_numpy(p.anchors) for p in plans]).astype(np.float64)
    else:
        plans, actions = None, _numpy(agent.predict_action(obs, **kwargs))
    return actions, plans, time.perf_counter() - t


def _plan_fields(plan, problem: PlanningProblem, violation: bool, verify: str, verifier, device,
                 num_waypoints: int) -> dict:
    """Candidate counts, plan_found, chosen index and timings of one plan (module doc)."""
    out = {}
    timings = getattr(plan, "timings", None) or {}
    out.update({f"time_{k}": float(v) for k, v in timings.items() if k != "total"})
    if "total" in timings:
        out["time"] = float(timings["total"])
    candidates = getattr(plan, "candidates", None)
    if candidates is not None and getattr(plan, "ik_found", True) is False:
        # no IK goal: the planner's candidates loop back to q_start; the problem counts as one infeasible candidate
        out.update(plan_found=False, num_candidates=1, num_feasible_candidates=0)
    elif candidates is not None:
        feasible = score_candidates(_numpy(candidates), problem, verify, verifier, num_waypoints, device)
        out.update(num_candidates=len(feasible), num_feasible_candidates=int(feasible.sum()))
        chosen = getattr(plan, "chosen", None)
        if chosen is not None:
            out.update(chosen=int(chosen), chosen_feasible=bool(feasible[int(chosen)]))
            if getattr(plan, "feasible", None) is not None:   # the planner's own (observed-cloud) verdict
                out["chosen_filter_feasible"] = bool(_numpy(plan.feasible)[int(chosen)])
    elif hasattr(plan, "found"):
        out.update(plan_found=bool(plan.found), num_candidates=1,
                   num_feasible_candidates=int(bool(plan.found) and not violation))
    return out


def evaluate(agents: Mapping[str, object], split: str | os.PathLike = "mini", num_envs: int = 8,
             device: str | torch.device = "cpu", seed: int = 0, verify: str = "bullet", num_anchors: int = 8,
             progress: bool = True, num_problems: int | None = None, num_waypoints: int = DENSE_WAYPOINTS,
             stride: int = 1) -> list[dict]:
    """Records (module doc) of every agent on the split's problems that :func:`select_problems` picks
    (``problem_index``: the index in the split), agents in the mapping's order. ``num_anchors`` is the env's for agents that do not tell theirs (``agent.num_anchors`` or
    their model's config); ``num_waypoints`` of the env's spline (and of the candidates' scoring; dense paths
    are reproduced exactly only with their own 50)."""
    from tqdm import tqdm

    if not agents:
        raise ValueError("evaluate needs at least one agent")
    if verify not in engine.VERIFY_MODES:
        raise ValueError(f"verify must be one of {engine.VERIFY_MODES}, got {verify!r}")
    if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
    path = engine.resolve_split(split)
    problems = load_problems(path)
    selected = select_problems(len(problems), num_problems, stride)
    n, width = len(selected), min(int(num_envs), len(selected))
    verifier = engine.SceneVerifier()
    records = []
    try:
        for name, agent in agents.items():
            count = _num_anchors(agent, num_anchors)
            env = PlanningVectorEnv(width, device, split=path, verify=verify, num_anchors=count,
                                    num_waypoints=num_waypoints)
            agent.reset(seed)
            try:
                for start in tqdm(range(0, n, width), desc=name, leave=False, file=sys.stderr, disable=not progress):
                    indices = [selected[(start + k) % n] for k in range(width)]
                    obs, _ = env.reset(seed=seed if start == 0 else None, options={"problem_index": indices})
                    actions, plans, elapsed = _act(agent, obs, env)
                    if actions.shape != (width, count, 7):
                        raise ValueError(f"agent {name!r} returned actions of shape {actions.shape}, expected "
                                         f"{(width, count, 7)} (num_anchors {count})")
                    _, rewards, _, _, info = env.step(actions)
                    trajectories = env.trajectories
                    for k in range(min(width, n - start)):
                        problem = problems[indices[k]]
                        record = {key: info[key][k].item() for key in engine.INFO_DTYPES}
                        record.update(agent=name, reward=float(rewards[k]), scene_type=problem.scene_type,
                                      problem_type=problem.problem_type, problem_index=indices[k],
                                      time=elapsed / width)
                        if plans is not None:
                            violation = record["collision"] or record["self_collision"] or \
                                record["joint_limit_violation"]
                            record.update(_plan_fields(plans[k], problem, violation, verify, verifier, device,
                                                       num_waypoints))
                        anchors = actions[k].astype(np.float64)
                        anchors[0] = problem.q_start                          # as the env pinned it
                        record["arrays"] = {"anchors": anchors, "trajectory": trajectories[k]}
                        records.append(record)
            finally:
                env.close()
    finally:
        verifier.close()
    return records


# ---------------------------------------------------------------------------------------------- reports
def _by_agent(records: Sequence[Mapping]) -> dict[str, list[Mapping]]:
    out: dict[str, list[Mapping]] = {}
    for r in records:
        out.setdefault(r["agent"], []).append(r)
    return out


def summarize_records(records: Sequence[Mapping]) -> dict[str, MetricsTable]:
    """agent → :func:`raft_gym.metrics.summarize` of its records by scene family and problem type."""
    if not records:
        raise ValueError("summarize_records needs at least one record")
    return {name: summarize(recs) for name, recs in _by_agent(records).items()}


def _cell(group: Mapping | None, key: str) -> str:
    if group is None or group.get(key) is None:
        return "–"
    lo, hi = group[key + "_ci95"]
    return f"{group[key]:.1f} [{lo:.1f}, {hi:.1f}]"


def _group(table: MetricsTable, field: str, value: str) -> Mapping | None:
    return next((table.groups[g] for g, sel in table.filters.items() if sel == {field: value}), None)


def to_markdown(records: Sequence[Mapping], title: str = "Evaluation") -> str:
    """Headline table (one row per agent) and success / feasibility % [95 % CI] per scene family and per
    problem type (columns in the order first seen in the records)."""
    tables = summarize_records(records)
    by_agent = _by_agent(records)
    lines = [f"# {title}", "", "## Overall", "",
             "| agent | problems | success % [95 % CI] | success (dense) % [95 % CI] | feasibility % [95 % CI] | "
             "candidates | success (robometrics) % | env collision % | self collision % | joint-limit % "
             "| position error mean (cm) | time / problem (ms) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, table in tables.items():
        g = table.groups["overall"]
        ms = 1e3 * float(np.mean([r["time"] for r in by_agent[name]]))
        lines.append(f"| {name} | {g['num_problems']} | {_cell(g, 'success_pct')} | {_cell(g, 'success_dense_pct')} | "
                     f"{_cell(g, 'feasibility_pct')} | "
                     f"{g['num_candidates']} | {g['success_robometrics_pct']:.1f} | {g['env_collision_pct']:.1f} | "
                     f"{g['self_collision_pct']:.1f} | {g['joint_limit_violation_pct']:.1f} | "
                     f"{g['position_error_mean_cm']:.2f} | {ms:.1f} |")
    columns = [(f, v) for f in ("scene_type", "problem_type")
               for v in dict.fromkeys(str(r[f]) for r in records)]
    for key, label in (("success_pct", "Success"), ("feasibility_pct", "Feasibility")):
        lines += ["", f"## {label} % [95 % CI] by scene family and problem type", "",
                  "| agent | " + " | ".join(f"{v} (n)" for _, v in columns) + " |",
                  "|---|" + "---|" * len(columns)]
        for name, table in tables.items():
            cells = []
            for f, v in columns:
                g = _group(table, f, v)
                cells.append("–" if g is None else f"{_cell(g, key)} ({g['num_problems']})")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _scalars(record: Mapping) -> dict:
    return {k: v for k, v in record.items() if k != "arrays"}


def to_json(records: Sequence[Mapping], split: str, split_file: str | os.PathLike, settings: Mapping) -> dict:
    """The JSON document of the module doc (plain Python values)."""
    tables = summarize_records(records)
    by_agent = _by_agent(records)
    return {"format": FORMAT, "version": VERSION, "split": str(split), "split_file": str(split_file),
            "num_problems": len({r["problem_index"] for r in records}), "settings": dict(settings),
            "agents": {name: {"num_anchors": int(len(by_agent[name][0]["arrays"]["anchors"])),
                              "table": table.to_dict(), "records": [_scalars(r) for r in by_agent[name]]}
                       for name, table in tables.items()}}


def _scene_columns(problems: Sequence[PlanningProblem]) -> dict[str, np.ndarray]:
    """MπNets primitive columns (R, C|Y, d) float64 of the problems' obstacles, zero-padded."""
    cubs = [[o for o in p.obstacles if isinstance(o, Cuboid)] for p in problems]
    cyls = [[o for o in p.obstacles if isinstance(o, Cylinder)] for p in problems]
    C, Y, R = max(1, *map(len, cubs)), max(1, *map(len, cyls)), len(problems)
    out = {"cuboid_centers": np.zeros((R, C, 3)), "cuboid_dims": np.zeros((R, C, 3)),
           "cuboid_quaternions": np.zeros((R, C, 4)), "cylinder_centers": np.zeros((R, Y, 3)),
           "cylinder_radii": np.zeros((R, Y, 1)), "cylinder_heights": np.zeros((R, Y, 1)),
           "cylinder_quaternions": np.zeros((R, Y, 4))}
    for i in range(R):
        for j, c in enumerate(cubs[i]):
            out["cuboid_centers"][i, j], out["cuboid_dims"][i, j], out["cuboid_quaternions"][i, j] = \
                c.center, c.dims, c.quat
        for j, c in enumerate(cyls[i]):
            out["cylinder_centers"][i, j], out["cylinder_quaternions"][i, j] = c.center, c.quat
            out["cylinder_radii"][i, j], out["cylinder_heights"][i, j] = c.radius, c.height
    return out


def save_h5(path: str | os.PathLike, records: Sequence[Mapping], problems: Sequence[PlanningProblem],
            attrs: Mapping | None = None) -> Path:
    """Write the rows of the module doc (``problems[record["problem_index"]]`` is each record's problem);
    atomic (``<path>.tmp`` renamed). Returns the path."""
    import h5py

    if not records:
        raise ValueError("save_h5 needs at least one record")
    rows = [problems[r["problem_index"]] for r in records]
    n_max = max(len(r["arrays"]["anchors"]) for r in records)
    anchors = np.zeros((len(records), n_max, 7))
    for i, r in enumerate(records):
        anchors[i, :len(r["arrays"]["anchors"])] = r["arrays"]["anchors"]
    strings = h5py.string_dtype("utf-8")
    columns = {**_scene_columns(rows), "q_start": np.stack([p.q_start for p in rows]),
               "goal_pose": np.stack([p.goal_pose7 for p in rows]), "anchors": anchors,
               "num_anchors": np.array([len(r["arrays"]["anchors"]) for r in records], np.int64),
               "trajectory": np.stack([r["arrays"]["trajectory"] for r in records]),
               "problem_index": np.array([r["problem_index"] for r in records], np.int64)}
    text = {"agent": [r["agent"] for r in records], "scene_type": [p.scene_type for p in rows],
            "problem_type": [p.problem_type for p in rows],
            "problem_json": [json.dumps(p.to_dict(), allow_nan=False) for p in rows]}
    skip = set(columns) | set(text) | {"arrays"}
    metric_keys = list(dict.fromkeys(k for r in records for k in r if k not in skip))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        f.attrs.update({"format": H5_FORMAT, "version": VERSION, **(attrs or {})})
        for key, value in columns.items():
            f.create_dataset(key, data=value)
        for key, value in text.items():
            f.create_dataset(key, data=np.array(value, dtype=object), dtype=strings)
        group = f.create_group("metrics")
        for key in metric_keys:
            values = [r.get(key) for r in records]
            if all(isinstance(v, (bool, np.bool_)) for v in values):
                group.create_dataset(key, data=np.array(values, bool))
            elif all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool) for v in values):
                group.create_dataset(key, data=np.array(values, np.float64))
            else:  # keys only some rows carry (candidate counts, plan timings): NaN where absent
                group.create_dataset(key, data=np.array([np.nan if v is None else float(v) for v in values]))
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="raft-gym evaluate", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--checkpoint", help="NeurRAFT checkpoint; without it only the references run")
    parser.add_argument("--split", default="mini", help="bundled split name or problems file")
    parser.add_argument("--regimes", default=",".join(REGIMES), help="planner regimes (goals x samples)")
    parser.add_argument("--references", default=",".join(DEFAULT_REFERENCES),
                        help=f"reference planners ({', '.join(REFERENCES)}), or 'none'")
    parser.add_argument("--num-problems", type=int,
                        help="evaluate the first N selected problems (None: all; bundled splits are ordered by "
                             "family, so use --stride for a sample of every family)")
    parser.add_argument("--stride", type=int, default=1, help="select every K-th problem of the split")
    parser.add_argument("--json", help="write the metrics and per-problem records as JSON")
    parser.add_argument("--markdown", help="write the Markdown report (it is printed either way)")
    parser.add_argument("--save", help="write per-problem scenes, plans and metrics as HDF5 (FILE.h5)")
    parser.add_argument("--png", help="render the first agent's trajectory of the first problem as PNG")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0, help="env observations and every agent's stream")
    parser.add_argument("--num-envs", type=int, default=8, help="problems per batch")
    parser.add_argument("--verify", default="bullet", choices=engine.VERIFY_MODES,
                        help="the env's success check (and the candidates' feasibility check)")
    parser.add_argument("--time-limit", type=float, default=1.0, help="pointcloud_ompl: OMPL seconds per problem")
    parser.add_argument("--expert-time-limit", type=float, default=2.0, help="expert: OMPL seconds per problem")
    parser.add_argument("--hybrid-time-limit", type=float, default=5.0,
                        help="hybrid_expert: task-space OMPL seconds per problem")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def _names(text: str, allowed: Sequence[str], option: str, parser) -> list[str]:
    names = [] if text.strip() == "none" else [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in allowed]
    if bad:
        parser.error(f"{option}: unknown {bad}; choose from {list(allowed)} (comma-separated) or 'none'")
    return names


def build_agents(args: argparse.Namespace, parser: argparse.ArgumentParser | None = None) -> dict[str, object]:
    """name → agent for parsed arguments: the checkpoint's regimes, then the references."""
    parser = parser or build_parser()
    agents: dict[str, object] = {}
    regimes = _names(args.regimes, REGIMES, "--regimes", parser)
    if args.checkpoint:
        from agents.planner import NeurRAFTPlanner

        for regime in regimes:
            agents[f"neurraft_{regime}"] = NeurRAFTPlanner.from_checkpoint(args.checkpoint, device=args.device,
                                                                           regime=regime)
    for ref in _names(args.references, REFERENCES, "--references", parser):
        if ref == "pointcloud_ompl":
            agents[ref] = PointCloudOMPLAgent(seed=args.seed, time_limit=args.time_limit, device=args.device)
        elif ref == "expert":
            agents[ref] = DenseExpertAgent(seed=args.seed, time_limit=args.expert_time_limit, device=args.device)
        else:
            agents[ref] = DenseHybridAgent(seed=args.seed, time_limit=args.hybrid_time_limit, device=args.device)
    if not agents:
        parser.error("nothing to evaluate: give --checkpoint and/or --references")
    return agents


def _write(path: str, text: str) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(text, encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("num_envs", "threads", "num_problems", "stride"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    try:
        path = engine.resolve_split(args.split)
    except ValueError as e:
        parser.error(str(e))
    if args.threads:
        torch.set_num_threads(args.threads)
    agents = build_agents(args, parser)
    problems = load_problems(path)  # record["problem_index"] indexes the whole split
    selected = select_problems(len(problems), args.num_problems, args.stride)
    records = evaluate(agents, args.split, args.num_envs, args.device, args.seed, args.verify,
                       progress=not args.quiet, num_problems=args.num_problems, stride=args.stride)
    settings = {k: v for k, v in vars(args).items() if k not in ("json", "markdown", "save", "png", "quiet")}
    title = f"Evaluation: split {args.split} ({len(selected)} problems, verify={args.verify}, seed {args.seed})"
    markdown = to_markdown(records, title)
    print(markdown)
    if args.markdown:
        _write(args.markdown, markdown)
    if args.json:
        _write(args.json, json.dumps(to_json(records, args.split, path, settings), indent=2, ensure_ascii=False))
    if args.save:
        save_h5(args.save, records, problems, {"split": str(args.split), "verify": args.verify})
    if args.png:
        from raft_gym.sim.render import save_png

        first = records[0]
        verifier = engine.SceneVerifier()
        try:
            save_png(engine.render_image(verifier, problems[first["problem_index"]], first["arrays"]["trajectory"]),
                     args.png)
        finally:
            verifier.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
