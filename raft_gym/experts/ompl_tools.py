"""OMPL helpers shared by the global and the hybrid expert: the planner names, a seeded and silenced OMPL,
state-space bounds and planner set-up (stopped at the first exact solution or ``time_limit`` s of wall-clock or
CPU time).

OMPL itself is imported on first use (:func:`ompl_modules`), so importing this module (for PLANNERS, say) is
cheap. Binding quirks (DESIGN.md): ``SimpleSetup.setup()`` before ``setPlanner()`` segfaults; BIT* needs
``setStopOnSolnImprovement(True)`` to stop at a solution.
"""
from __future__ import annotations

import contextlib
import time

import numpy as np

__all__ = ["PLANNERS", "CLOCKS", "ompl_modules", "seeded_ompl", "set_bounds", "setup_planner"]

PLANNERS = ("rrtconnect", "bitstar", "aorrtc")
CLOCKS = ("wall", "cpu")


def ompl_modules():
    """OMPL's (base, geometric, util) modules, imported on first use (heavy: only the planning jobs need them)."""
    from ompl import base as ob, geometric as og, util as ou  # noqa: PLC0415  (heavy; only when planning)

    return ob, og, ou


@contextlib.contextmanager
def seeded_ompl(seed: int):
    """OMPL's (base, geometric) modules, its generator seeded from ``seed`` (OMPL ignores seed 0) and its log
    silenced for the block (it logs "Random number generation already started", see the module doc)."""
    ob, og, ou = ompl_modules()
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)
    try:
        ou.RNG.setSeed(seed % (2**31 - 2) + 1)
        yield ob, og
    finally:
        ou.setLogLevel(level)


def set_bounds(space, lo: np.ndarray, hi: np.ndarray) -> None:
    """Bound the real-vector part of an OMPL state space to [lo, hi] (one entry per dimension)."""
    bounds = ompl_modules()[0].RealVectorBounds(len(lo))
    for i in range(len(lo)):
        bounds.setLow(i, float(lo[i]))
        bounds.setHigh(i, float(hi[i]))
    space.setBounds(bounds)


def setup_planner(ss, planner: str, time_limit: float, planner_range: float | None = None, clock: str = "wall"):
    """Give the OMPL SimpleSetup ``ss`` the planner named in PLANNERS (``planner_range``: the RRTConnect / AORRTC
    extension length) and set it up; returns the termination condition: the first exact solution or
    ``time_limit`` s on ``clock`` (CLOCKS: "wall", OMPL's timer; "cpu", this process's CPU time from now, polled
    by OMPL between planner iterations — the same work however loaded the machine is)."""
    ob, og, _ = ompl_modules()
    algorithm = {"rrtconnect": og.RRTConnect, "bitstar": og.BITstar, "aorrtc": og.AORRTC}[planner](
        ss.getSpaceInformation())
    if planner == "bitstar":
        algorithm.setStopOnSolnImprovement(True)  # else BIT* keeps improving until the time limit
    elif planner_range is not None:
        algorithm.setRange(planner_range)
    ss.setPlanner(algorithm)  # before setup(): the other order segfaults in these bindings
    ss.setup()
    if clock == "wall":
        timer = ob.timedPlannerTerminationCondition(time_limit)
    else:
        deadline = time.process_time() + time_limit
        timer = ob.PlannerTerminationCondition(lambda: time.process_time() >= deadline)
    return ob.plannerOrTerminationCondition(timer, ob.exactSolnPlannerTerminationCondition(ss.getProblemDefinition()))

