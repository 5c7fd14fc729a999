"""Classifying a planning problem by which expert solves it, for the benchmark splits (:mod:`raft_gym.data.splits`).

:func:`classify_problems` runs the hybrid expert (task-space plan + reactive controller, batched) on the
sampled problems; on success the goal is revised to the pose the demo reached (hindsight goal revision, spec
§4.2, :func:`revise_goal`) and the global expert plans to that configuration; on failure the global expert
runs on the sampled problem (or, when the caller does not need its outcome, is not run). The outcome is one
of CLASSES. The experts are given as objects or as dicts of constructor settings
(:func:`global_settings` / :func:`hybrid_settings` write every setting, :func:`make_global_expert` /
:func:`make_hybrid_expert` rebuild the experts from them), so a worker process can rebuild them and a log can
be keyed by them.
"""
from __future__ import annotations

import inspect
import json
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from raft_gym.problems import TARGET_CUBE, PlanningProblem, matrix_to_quat
from raft_gym.scene.primitives import Cuboid

__all__ = ["CLASSES", "LEGACY_CLASSES", "DEFAULT_EXPERT", "DEFAULT_HYBRID_EXPERT", "global_settings",
           "hybrid_settings", "make_global_expert", "make_hybrid_expert", "revise_goal", "Classification",
           "classify_problems"]

#: outcomes of :func:`classify_problems`: which expert solved it (hybrid first, the global expert on the revised
#: problem after a hybrid success), "neither", "hybrid_failed" (the global expert not run after a hybrid failure,
#: as builds of every definition but global_only classify) and "unsampled" (the sampler gave no problem)
CLASSES = ("global_only", "hybrid_only", "both", "neither", "hybrid_failed", "unsampled")
#: class names of logs (and definition names of registry records) written before the outcomes were renamed
LEGACY_CLASSES = {"global_solvable": "global_only", "hybrid_solvable": "hybrid_only", "both_solvable": "both"}
#: GlobalExpert settings of the bundled splits (RRT-Connect within 10 s, as upstream's solvability check)
DEFAULT_EXPERT = {"planner": "rrtconnect", "time_limit": 10.0}
#: HybridExpert settings of the paper splits (task-space RRT-Connect within 5 s, upstream's AIT* budget)
DEFAULT_HYBRID_EXPERT = {"planner": "rrtconnect", "time_limit": 5.0}


def make_global_expert(settings: dict):
    """A GlobalExpert from settings as :func:`global_settings` writes them (or GlobalExpert keyword arguments)."""
    from raft_gym.experts.global_expert import GlobalExpert

    return GlobalExpert(**settings)


def global_settings(expert) -> dict:
    """The constructor settings of a GlobalExpert (every ``__init__`` parameter but ``seed`` / ``device`` that it
    keeps as an attribute of the same name), or of the one a dict of settings makes (defaults filled in). A
    wall ``clock`` is left out: every expert before that option had one, so the work logs and registry records of
    earlier builds keep their settings (and tags)."""
    from raft_gym.experts.global_expert import GlobalExpert

    if isinstance(expert, Mapping):
        expert = make_global_expert(dict(expert))
    names = [n for n in inspect.signature(GlobalExpert.__init__).parameters if n not in ("self", "seed", "device")]
    out = {n: getattr(expert, n) for n in names if hasattr(expert, n)}
    if out.get("clock") == "wall":
        del out["clock"]
    return json.loads(json.dumps(out))


def hybrid_settings(hybrid) -> dict:
    """The constructor settings of a HybridExpert (as :func:`global_settings`; ``bounds`` as lists, ``dtype``
    by name, ``controller`` the FabricController's settings), or of the one a dict of settings makes."""
    from raft_gym.experts.fabric_controller import FabricController
    from raft_gym.experts.hybrid_expert import HybridExpert

    if isinstance(hybrid, Mapping):
        hybrid = make_hybrid_expert(dict(hybrid))
    skip = ("self", "seed", "device", "controller", "dtype")
    names = [n for n in inspect.signature(HybridExpert.__init__).parameters if n not in skip]
    out = {n: np.asarray(getattr(hybrid, n)).tolist() if n == "bounds" else getattr(hybrid, n)
           for n in names if hasattr(hybrid, n)}
    if hasattr(hybrid, "dtype"):
        out["dtype"] = str(hybrid.dtype).removeprefix("torch.")
    controller = getattr(hybrid, "controller", None)
    if isinstance(controller, FabricController):
        cnames = [n for n in inspect.signature(FabricController.__init__).parameters if n not in ("self", "spheres")]
        out["controller"] = {n: getattr(controller, n) for n in cnames}
    return json.loads(json.dumps(out))


def make_hybrid_expert(settings: dict):
    """A HybridExpert from settings as :func:`hybrid_settings` writes them (or HybridExpert keyword arguments)."""
    import torch

    from raft_gym.experts.fabric_controller import FabricController
    from raft_gym.experts.hybrid_expert import HybridExpert

    kwargs = dict(settings)
    if isinstance(kwargs.get("controller"), Mapping):
        kwargs["controller"] = FabricController(**kwargs["controller"])
    if isinstance(kwargs.get("dtype"), str):
        kwargs["dtype"] = getattr(torch, kwargs["dtype"])
    return HybridExpert(**kwargs)


def revise_goal(problem: PlanningProblem, q_reached) -> PlanningProblem | None:
    """Hindsight goal revision (spec §4.2): ``problem`` with goal_pose := FK(q_reached) (right_gripper) and
    q_goal := q_reached; a 5 cm target cube centred on the old goal is recentred on the new one (its
    orientation), a pocket / drawer target volume is kept and must contain the new goal position (None if it
    does not: the demo missed the target region). Negative volumes are kept (the evaluator exempts a negative
    volume that contains the target, so the region rule holds at the revised goal). ``info["hindsight"]``
    records the goal's shift: ``position_shift`` (m) and ``orientation_shift_deg``."""
    import torch

    from raft_gym.robot import fk
    from raft_gym.sim.verifier import orientation_error_deg

    if not isinstance(problem, PlanningProblem):
        raise ValueError(f"revise_goal needs a PlanningProblem, got {type(problem).__name__}")
    q = np.asarray(q_reached, dtype=np.float64)
    if q.shape != (7,) or not np.isfinite(q).all():
        raise ValueError(f"q_reached must be a finite (7,) configuration, got shape {q.shape}")
    pose = fk(torch.as_tensor(q)).numpy()
    pose[3] = (0.0, 0.0, 0.0, 1.0)
    old, volume = problem.goal_pose, problem.target_volume
    if (isinstance(volume, Cuboid) and np.allclose(volume.dims, TARGET_CUBE, rtol=0, atol=1e-12)
            and np.allclose(volume.center, old[:3, 3], rtol=0, atol=1e-9)):
        volume = Cuboid(pose[:3, 3], [TARGET_CUBE] * 3, matrix_to_quat(pose[:3, :3]))
    elif volume.sdf(pose[:3, 3]) > 0:
        return None
    shift = {"position_shift": float(np.linalg.norm(pose[:3, 3] - old[:3, 3])),
             "orientation_shift_deg": float(orientation_error_deg(pose[:3, :3], old[:3, :3]))}
    return PlanningProblem(scene_type=problem.scene_type, problem_type=problem.problem_type, seed=problem.seed,
                           obstacles=problem.obstacles, q_start=problem.q_start, goal_pose=pose,
                           target_volume=volume, negative_volumes=problem.negative_volumes, q_goal=q,
                           scene=problem.scene, info={**problem.info, "hindsight": shift})


@dataclass
class Classification:
    """Outcome of :func:`classify_problems` for one problem: ``outcome`` in CLASSES; ``problem`` the problem a
    split stores (the revised one after a hybrid success, else the given one);
    ``q_reached`` the hybrid demo's last configuration (None when it failed); ``hybrid_reason`` /
    ``global_reason`` why each expert failed (None: it succeeded; global: on ``problem``); ``seconds`` of CPU."""

    outcome: str
    problem: PlanningProblem
    q_reached: np.ndarray | None
    hybrid_reason: str | None
    global_reason: str | None
    seconds: float


def classify_problems(problems: Sequence[PlanningProblem], global_expert=None, hybrid_expert=None,
                      seeds: Sequence[int] | None = None, global_after_failure: bool = True,
                      hybrid_failures: Sequence[str | None] | None = None) -> list[Classification]:
    """Classify problems into CLASSES (module docstring): the hybrid expert on all problems in one
    ``solve_batch`` call, then per problem the global expert on the revised problem (hybrid success) or on the
    problem itself (hybrid failure; with ``global_after_failure`` False it is not run and the outcome is
    "hybrid_failed", enough for every definition but ``global_only``). ``global_expert`` / ``hybrid_expert``:
    objects with GlobalExpert's ``plan`` + ``last_result`` and HybridExpert's ``solve_batch``, dicts of their
    settings, or None (the defaults DEFAULT_EXPERT / DEFAULT_HYBRID_EXPERT). ``seeds``: the experts' seeds
    (default: each problem's seed). ``hybrid_failures``: per problem the reason of a hybrid failure already
    known (from a "hybrid_failed" log entry; the hybrid expert is not run again), or None."""
    problems = list(problems)
    bad = [i for i, p in enumerate(problems) if not isinstance(p, PlanningProblem)]
    if bad:
        raise ValueError(f"classify_problems needs PlanningProblem items; items {bad[:5]} are not")
    if not problems:
        return []
    seeds = [p.seed for p in problems] if seeds is None else [int(s) for s in seeds]
    known = [None] * len(problems) if hybrid_failures is None else list(hybrid_failures)
    if len(seeds) != len(problems) or len(known) != len(problems):
        raise ValueError(f"got {len(seeds)} seeds and {len(known)} hybrid failures for {len(problems)} problems")
    glob, hyb = global_expert, hybrid_expert
    if glob is None or isinstance(glob, Mapping):
        glob = make_global_expert(dict(DEFAULT_EXPERT if glob is None else glob))
    if hyb is None or isinstance(hyb, Mapping):
        hyb = make_hybrid_expert(dict(DEFAULT_HYBRID_EXPERT if hyb is None else hyb))
    todo, results, share = [i for i, reason in enumerate(known) if reason is None], [None] * len(problems), 0.0
    if todo:
        t = time.process_time()
        for i, h in zip(todo, hyb.solve_batch([problems[i] for i in todo], [seeds[i] for i in todo])):
            results[i] = h
        share = (time.process_time() - t) / len(todo)
    out = []
    for problem, seed, h, reason in zip(problems, seeds, results, known):
        t = time.process_time()
        revised, hybrid_reason = None, None
        if h is None:
            hybrid_reason = reason
        elif not h.success:
            hybrid_reason = h.reason or "failed"
        else:
            revised = revise_goal(problem, h.trajectory[-1])
            if revised is None:
                hybrid_reason = "the reached pose is outside the target volume"
        if revised is None and not global_after_failure:
            out.append(Classification("hybrid_failed", problem, None, hybrid_reason, None,
                                      share + time.process_time() - t))
            continue
        target = problem if revised is None else revised
        solved = glob.plan(target, seed=seed) is not None
        global_reason = None if solved else (glob.last_result.reason or "failed")
        if revised is None:
            outcome = "global_only" if solved else "neither"
        else:
            outcome = "both" if solved else "hybrid_only"
        out.append(Classification(outcome, target, None if revised is None else np.array(h.trajectory[-1]),
                                  hybrid_reason, global_reason, (0.0 if h is None else share) + time.process_time() - t))
    return out
