"""Evaluation on a frozen split (``raft-gym evaluate``): the NeurRAFT planner regimes and two reference points.

    raft-gym evaluate --checkpoint runs/pretrain/last.pt --split mini --json runs/eval.json --markdown runs/eval.md
    raft-gym evaluate --split mini --num-problems 8 --references pointcloud_ompl,expert --save runs/eval.h5

**Agents.** ``--checkpoint`` gives one :class:`agents.planner.NeurRAFTPlanner` per regime (``--regimes``: 1xS or
KxS, S samples per goal — by default the paper's 1 IK × 1, K IK × 1, 1 IK × 5, K IK × 5 — and e.g. Kx10 for a
test-time compute table), named ``neurraft_<regime>``, acting through an env with
the checkpoint's N anchors; ``--euler-steps`` 2,4,8 adds the flow's Euler steps as a second axis
(``neurraft_<regime>_e<steps>`` for other than the paper's 2); ``--cloud-margin`` sets the planner's cloud
margin for the run, ``--endpoint-radius`` its endpoint relaxation (``none``: one floor for the whole path). The
references (``--references``) plan dense paths:

* ``pointcloud_ompl`` — a classical planner that sees only the observation (points, q_start, goal pose):
  :class:`agents.references.PointCloudOMPLAgent` (OMPL on the geometry reconstructed from the observed
  points, ``--time-limit`` 1 s per problem);
* ``expert`` — PRIVILEGED: :class:`agents.references.DenseExpertAgent`, the global expert on the TRUE scene (and the sampler's
  goal configuration where the problem has one), its pybullet-verified 50 waypoints;
* ``hybrid_expert`` — PRIVILEGED: :class:`agents.references.DenseHybridAgent`, the hybrid expert (task-space plan + reactive
  controller) on the TRUE scene, to the goal pose, its verified 50 waypoints (the paper's "Hybrid Planner" row).

Dense paths act through an env with ``num_anchors = num_waypoints = 50``: the spline then reproduces the 50
waypoints bit-exactly, so the env scores exactly the planner's path (:mod:`agents.references`). A failed
reference plan is the no-motion plan (scored as a failure) with ``plan_found`` False.

**Loop** (:func:`evaluate`). The split is read once. Per agent: one :class:`~raft_gym.envs.PlanningVectorEnv`
(its ``verify`` mode, 50 waypoints), reset with ``seed`` at the first batch, then the selected problems in order
(:func:`select_problems`: every ``stride``-th, the first ``num_problems`` of those), ``num_envs`` at a time (the
``problems`` reset option; the last batch is padded by wrapping around and the padding dropped); ``agent.plan(obs)`` when the agent has it (else ``predict_action``) →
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
* otherwise — and for every plan with ``--candidates skip`` (``candidates=False``: the studies, which read
  success and violations only; 1×1 + K×5 on every 30th global_solvable problem: 32.9 s of CPU in
  place of 41.4, start-up included) — :func:`raft_gym.metrics.summarize` counts
  the record as one candidate.

**Reports** (:mod:`agents.eval_report`): the Markdown tables, the JSON document and the HDF5 rows of the
records.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch

from agents.baselines import PrivilegedAgent
from agents.cli_files import fail
from agents.eval_report import save_h5, to_json, to_markdown
from agents.planner import REGIME_PATTERN
from agents.references import DENSE_WAYPOINTS, DenseExpertAgent, DenseHybridAgent, PointCloudOMPLAgent
from raft_gym import engine
from raft_gym.envs import PlanningVectorEnv, check_problem
from raft_gym.files import write_atomic
from raft_gym.formats import read_problem_file
from raft_gym.problems import PlanningProblem
from raft_gym.validate import check_number, check_output_file, check_positive

__all__ = ["REGIMES", "REFERENCES", "DEFAULT_REFERENCES", "select_problems", "split_problems", "score_candidates",
           "evaluate", "build_parser", "build_agents", "main"]

REGIMES = ("1x1", "Kx1", "1x5", "Kx5")
REFERENCES = ("pointcloud_ompl", "expert", "hybrid_expert")
DEFAULT_REFERENCES = ("pointcloud_ompl", "expert")
#: the paper's flow Euler steps (the planner's default); other counts get an ``_e<steps>`` suffix in agent names
PAPER_EULER_STEPS = 2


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
    problems = read_problem_file(path)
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
    if verify != "bullet":
        return engine.feasible(engine.score_anchors([problem] * len(cands), cands, verify, num_waypoints,
                                                    device=device))
    q_start = torch.as_tensor(np.repeat(problem.q_start[None], len(cands), 0), device=torch.device(device))
    traj, _ = engine.trajectories(cands, q_start, num_waypoints)
    own = verifier is None
    verifier = engine.SceneVerifier() if own else verifier
    try:
        rule = verifier.get(problem)
        return np.array([rule.all_valid(t) for t in traj.cpu().numpy()])
    finally:
        if own:
            verifier.close()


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
                 num_waypoints: int, check_candidates: bool = True) -> dict:
    """Candidate counts, plan_found, chosen index and timings of one plan (module doc); without
    ``check_candidates`` a planner plan's candidates are not scored (no candidate fields)."""
    out = {}
    timings = getattr(plan, "timings", None) or {}
    out.update({f"time_{k}": float(v) for k, v in timings.items() if k != "total"})
    if "total" in timings:
        out["time"] = float(timings["total"])
    candidates = getattr(plan, "candidates", None)
    if candidates is not None and getattr(plan, "ik_found", True) is False:
        # no IK goal: the planner's candidates loop back to q_start; the problem counts as one infeasible candidate
        out.update(plan_found=False, num_candidates=1, num_feasible_candidates=0)
    elif candidates is not None and check_candidates:
        feasible = score_candidates(_numpy(candidates), problem, verify, verifier, num_waypoints, device)
        out.update(num_candidates=len(feasible), num_feasible_candidates=int(feasible.sum()))
        chosen = getattr(plan, "chosen", None)
        if chosen is not None:
            out.update(chosen=int(chosen), chosen_feasible=bool(feasible[int(chosen)]))
            if getattr(plan, "feasible", None) is not None:   # the planner's own (observed-cloud) verdict
                out["chosen_filter_feasible"] = bool(_numpy(plan.feasible)[int(chosen)])
    elif candidates is None and hasattr(plan, "found"):
        out.update(plan_found=bool(plan.found), num_candidates=1,
                   num_feasible_candidates=int(bool(plan.found) and not violation))
    return out


def evaluate(agents: Mapping[str, object], split: str | os.PathLike = "mini", num_envs: int = 8,
             device: str | torch.device = "cpu", seed: int = 0, verify: str = "bullet", num_anchors: int = 8,
             progress: bool = True, num_problems: int | None = None, num_waypoints: int = DENSE_WAYPOINTS,
             stride: int = 1, candidates: bool = True) -> list[dict]:
    """Records (module doc) of every agent on the split's problems that :func:`select_problems` picks
    (``problem_index``: the index in the split), agents in the mapping's order. ``num_anchors`` is the env's for agents that do not tell theirs (``agent.num_anchors`` or
    their model's config); ``num_waypoints`` of the env's spline (and of the candidates' scoring; dense paths
    are reproduced exactly only with their own 50). ``candidates=False`` skips scoring every candidate of a
    planner plan (no ``num_candidates`` fields: feasibility then counts the executed plan; success is the same)."""
    from tqdm import tqdm

    if not agents:
        raise ValueError("evaluate needs at least one agent")
    if verify not in engine.VERIFY_MODES:
        raise ValueError(f"verify must be one of {engine.VERIFY_MODES}, got {verify!r}")
    if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
        raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
    path = engine.resolve_split(split)
    problems = read_problem_file(path)
    selected = select_problems(len(problems), num_problems, stride)
    n, width = len(selected), min(int(num_envs), len(selected))
    verifier = engine.SceneVerifier()
    records = []
    try:
        for name, agent in agents.items():
            count = _num_anchors(agent, num_anchors)
            env = PlanningVectorEnv(width, device, verify=verify, num_anchors=count, num_waypoints=num_waypoints)
            agent.reset(seed)
            try:
                for start in tqdm(range(0, n, width), desc=name, leave=False, file=sys.stderr, disable=not progress):
                    indices = [selected[(start + k) % n] for k in range(width)]
                    obs, _ = env.reset(seed=seed if start == 0 else None,   # the problems read once, not per env
                                       options={"problems": [problems[i] for i in indices]})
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
                                                       num_waypoints, candidates))
                        anchors = actions[k].astype(np.float64)
                        anchors[0] = problem.q_start                          # as the env pinned it
                        record["arrays"] = {"anchors": anchors, "trajectory": trajectories[k]}
                        records.append(record)
            finally:
                env.close()
    finally:
        verifier.close()
    return records


# ---------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="raft-gym evaluate", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--checkpoint", help="NeurRAFT checkpoint; without it only the references run")
    parser.add_argument("--split", "--problems", dest="split", default="mini",
                        help="bundled split name or problems file in any format of raft_gym.formats (ours, "
                             "robometrics / cuRobo YAML, mpinets-json, MπNets' test pickles; detected by content)")
    parser.add_argument("--regimes", default=",".join(REGIMES),
                        help="planner regimes, goals x samples: 1xS (the nearest feasible IK goal) or KxS (every "
                             "goal found), S samples each, e.g. Kx10 (the paper's: 1x1, Kx1, 1x5, Kx5)")
    parser.add_argument("--euler-steps", default="2",
                        help="flow Euler steps of the planner, comma-separated for a test-time compute sweep "
                             "(e.g. 2,4,8); agents with other than the paper's 2 are named neurraft_<regime>_e<steps>")
    parser.add_argument("--cloud-margin", type=float,
                        help="planner: the margin (m) its candidate filter keeps from the observed points (None: "
                             "PlannerConfig's 5 mm); one value a run, recorded in the JSON's settings")
    parser.add_argument("--endpoint-radius",
                        help="planner: the joint-space radius (rad) within which an endpoint's negative cloud "
                             "reading excuses a configuration (default: PlannerConfig's 0.3), or 'none' for one "
                             "floor along the whole path (the rule before 0.3); recorded in the JSON's settings")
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
    parser.add_argument("--candidates", default="verify", choices=("verify", "skip"),
                        help="verify: check every candidate of a planner plan (the feasibility column, the "
                             "paper's); skip: do not (feasibility then counts each executed plan once; success "
                             "is the same; faster at K x 5)")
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


def _radius(text: str) -> float | None:
    """``--endpoint-radius``: a number > 0 (rad) or 'none'."""
    if text.strip().lower() == "none":
        return None
    try:
        return check_positive("--endpoint-radius", float(text))
    except ValueError:
        raise ValueError(f"--endpoint-radius must be a number > 0 (rad) or 'none', got {text!r}") from None


def build_agents(args: argparse.Namespace, parser: argparse.ArgumentParser | None = None) -> dict[str, object]:
    """name → agent for parsed arguments: the checkpoint's regimes, then the references."""
    parser = parser or build_parser()
    agents: dict[str, object] = {}
    regimes = [t.strip() for t in args.regimes.split(",") if t.strip()]
    bad = [r for r in regimes if not re.fullmatch(REGIME_PATTERN, r)]
    if bad or not regimes:
        parser.error(f"--regimes: {bad or args.regimes!r} not of the form 1xS or KxS (S >= 1 samples a goal), "
                     "comma-separated")
    steps = [t.strip() for t in args.euler_steps.split(",") if t.strip()]
    if not steps or not all(t.isdigit() and int(t) >= 1 for t in steps) or len(set(steps)) < len(steps):
        parser.error(f"--euler-steps: {args.euler_steps!r} is not a comma-separated list of distinct integers >= 1")
    if args.checkpoint:
        from agents.planner import NeurRAFTPlanner

        try:
            margin = {} if args.cloud_margin is None else {
                "margin": check_number("--cloud-margin", args.cloud_margin, 0)}
            if args.endpoint_radius is not None:
                margin["endpoint_radius"] = _radius(args.endpoint_radius)
        except ValueError as e:
            fail(parser, e)
        for n in map(int, steps):
            for regime in regimes:
                name = f"neurraft_{regime}" if n == PAPER_EULER_STEPS else f"neurraft_{regime}_e{n}"
                try:
                    agents[name] = NeurRAFTPlanner.from_checkpoint(args.checkpoint, device=args.device,
                                                                   regime=regime, num_steps=n, **margin)
                except (ValueError, OSError) as e:  # an unusable file: agents.checkpoint names it and what is wrong
                    fail(parser, e)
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


#: output options of ``raft-gym evaluate``, in the order written (each checked before the evaluation starts)
OUTPUT_OPTIONS = ("markdown", "json", "save", "png")


def _save_png(path: str, record: dict, problems: Sequence[PlanningProblem]) -> None:
    """Render ``record``'s scored trajectory in its problem's scene (:func:`raft_gym.engine.render_image`)."""
    from raft_gym.sim.render import save_png

    verifier = engine.SceneVerifier()
    try:
        save_png(engine.render_image(verifier, problems[record["problem_index"]], record["arrays"]["trajectory"]),
                 path)
    finally:
        verifier.close()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("num_envs", "threads", "num_problems", "stride"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    try:
        path = engine.resolve_split(args.split)
        problems = read_problem_file(path)  # record["problem_index"] indexes the whole split
        for i, problem in enumerate(problems):  # the env's checks, before any work
            check_problem(problem, f"split {str(args.split)!r} problem {i}")
        for name in OUTPUT_OPTIONS:
            if getattr(args, name):
                check_output_file(f"--{name}", getattr(args, name))
    except ValueError as e:
        fail(parser, e)
    if args.threads:
        torch.set_num_threads(args.threads)
    agents = build_agents(args, parser)
    selected = select_problems(len(problems), args.num_problems, args.stride)
    records = evaluate(agents, args.split, args.num_envs, args.device, args.seed, args.verify,
                       progress=not args.quiet, num_problems=args.num_problems, stride=args.stride,
                       candidates=args.candidates == "verify")
    settings = {k: v for k, v in vars(args).items() if k not in (*OUTPUT_OPTIONS, "quiet")}
    title = f"Evaluation: split {args.split} ({len(selected)} problems, verify={args.verify}, seed {args.seed})"
    if args.candidates == "skip":
        title += "; candidates not checked: feasibility counts each executed plan"
    markdown = to_markdown(records, title)
    print(markdown)
    writers = {"markdown": lambda out: write_atomic(out, markdown),
               "json": lambda out: write_atomic(out, json.dumps(to_json(records, args.split, path, settings), indent=2,
                                                                ensure_ascii=False)),
               "save": lambda out: save_h5(out, records, problems, {"split": str(args.split), "verify": args.verify}),
               "png": lambda out: _save_png(out, records[0], problems)}
    for name in OUTPUT_OPTIONS:
        if getattr(args, name):
            try:
                writers[name](getattr(args, name))
            except OSError as e:  # what the check before the evaluation cannot foresee (a full disk, /proc)
                fail(parser, f"--{name} {getattr(args, name)}: cannot write it ({e.strerror or e})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
