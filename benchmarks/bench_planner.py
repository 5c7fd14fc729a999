"""Plan latency of the NeurRAFT planner per problem, split into its stages (IK / encoder / flow / spline / filter).

    .venv/bin/python benchmarks/bench_planner.py [--preset paper|cpu_small|both] [--regime Kx5] [--threads 1]
                                                 [--num-problems 3] [--repeats 2] [--device cpu] [--json out.json]
                                                 [--euler-steps 2]
                                                 [--checkpoint agents/checkpoints/cpu_small.pt ...]

What is measured:

* problems: ``--num-problems`` problems from :func:`raft_gym.problems.sample_problem` (scene families and
  problem types in turn, seeds from ``--seed``) and their env observation (:func:`raft_gym.envs.common.observe`:
  2048 robot + 4096 obstacle points);
* model: :class:`agents.models.anchor_flow.AnchorFlowModel` of the preset with random weights (latency does not
  depend on training). A fresh DiT init has zero output / adaLN layers (x̂₁ ≡ 0, every candidate identical), so
  every weight is redrawn N(0, 0.02²) to give candidates the spread of a real model; with ``--checkpoint`` the
  trained models of those files instead (rows named by the file), whose feasible candidates let the filter's
  early exit act as it does in use;
* one problem per ``plan`` call (batch 1: its latency), ``--repeats`` calls per problem after one warm-up call;
  each stage is the median over problems × repeats of ``PlanResult.timings`` (row "wall") and
  ``PlanResult.cpu_timings`` (row "cpu": process CPU time, ≈ wall time on an idle machine with one thread and far
  less affected by other load); "total" is the whole ``plan`` call;
* "filter (all)" reruns the plan with ``early_exit=False`` (every candidate checked: the cost when no candidate
  is feasible, and what a random-weight model mostly gives); the default filter stops at the first feasible
  candidate in path-length order, so a trained model's typical filter cost lies between "checked = 1 chunk"
  and "filter (all)".

* FLOP bound (CPU only): the dense-math FLOPs of one plan call (matmuls, convolutions, attention, counted by
  ``torch.utils.flop_counter.FlopCounterMode`` on the first problem) ÷ this CPU's float32 matmul rate at the
  same threads (1024 × 1024 ``torch.mm``, best of three rounds) — the time the plan would take if every FLOP ran
  at matmul speed; the table gives the network's (encoder + flow) and the whole plan's wall latency as multiples
  of it.

Timings depend on the machine's load (the header records platform, torch threads and device); on a shared CPU use
``--threads 1`` and compare rows of one run only.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: idle OpenMP workers must not spin

import numpy as np  # noqa: E402
import torch  # noqa: E402

from agents.models.anchor_flow import AnchorFlowModel, FlowModelConfig  # noqa: E402
from agents.planner import STAGES, NeurRAFTPlanner, PlannerConfig  # noqa: E402
from raft_gym.envs.common import EnvConfig, observe  # noqa: E402
from raft_gym.problems import PROBLEM_TYPES, sample_problem  # noqa: E402
from raft_gym.scene.scenes import SCENE_TYPES  # noqa: E402

PRESETS = ("paper", "cpu_small")
GOAL_MS = {"paper": 150.0}  # the CPU goal at paper size


def make_problems(num: int, seed: int) -> list:
    """``num`` sampled problems cycling through scene families and problem types."""
    return [sample_problem(SCENE_TYPES[i % len(SCENE_TYPES)], PROBLEM_TYPES[i % len(PROBLEM_TYPES)], seed + i)
            for i in range(num)]


def observations(problems: list, seed: int) -> list[dict]:
    """One batched (B = 1) env observation per problem."""
    cfg = EnvConfig()
    points = np.zeros((len(problems), cfg.num_points, 4), np.float32)
    observe(problems, np.random.default_rng(seed), cfg, points, range(len(problems)))
    return [{"points": points[i:i + 1], "q_start": p.q_start[None].astype(np.float32),
             "goal_pose": p.goal_pose7[None].astype(np.float32)} for i, p in enumerate(problems)]


def random_model(preset: str, seed: int, device: str) -> AnchorFlowModel:
    model = AnchorFlowModel(getattr(FlowModelConfig, preset)())
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(0.02 * torch.randn(p.shape, generator=g))
    return model.to(device).eval()


def time_model(label: str, model: AnchorFlowModel, obs: list[dict], settings: dict, repeats: int, device: str,
               seed: int) -> list[dict]:
    """Two rows (wall clock, process CPU) of median stage times (ms) over problems × repeats, with and without
    early exit."""
    rows = {clock: {"preset": label, "clock": clock} for clock in ("wall", "cpu")}
    for early in (True, False):
        planner = NeurRAFTPlanner(model, PlannerConfig(**settings, early_exit=early), device, seed)
        planner.plan(obs[0])                                                  # warm-up
        got = {clock: {s: [] for s in (*STAGES, "total")} for clock in rows}
        candidates, checked = [], []
        for o in obs:
            for _ in range(repeats):
                t0, c0 = time.perf_counter(), time.process_time()
                r = planner.plan(o)[0]
                got["wall"]["total"].append(time.perf_counter() - t0)
                got["cpu"]["total"].append(time.process_time() - c0)
                for s in STAGES:
                    got["wall"][s].append(r.timings[s])
                    got["cpu"][s].append(r.cpu_timings[s])
                candidates.append(len(r.candidates))
                checked.append(int(r.checked.sum()))
        for clock, row in rows.items():
            med = {k: 1e3 * statistics.median(v) for k, v in got[clock].items()}
            if early:
                row.update({f"{k}_ms": v for k, v in med.items()})
                row["candidates"], row["checked"] = statistics.mean(candidates), statistics.mean(checked)
            else:
                row["filter_all_ms"], row["total_all_ms"] = med["filter"], med["total"]
    return list(rows.values())


def matmul_gflops(seconds: float = 0.5, n: int = 1024) -> float:
    """This CPU's dense float32 matmul rate (GFLOP/s) at the current torch threads: (n × n) @ (n × n) repeated for
    about ``seconds``, best of three rounds."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    best = 0.0
    for _ in range(3):
        reps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds / 3:
            torch.mm(a, b)
            reps += 1
        best = max(best, 2 * n ** 3 * reps / (time.perf_counter() - t0) / 1e9)
    return best


def plan_flops(model: AnchorFlowModel, obs: dict, settings: dict, device: str, seed: int) -> float:
    """Dense-math FLOPs (matmuls, convolutions, attention: torch's FlopCounterMode) of one plan call."""
    from torch.utils.flop_counter import FlopCounterMode

    planner = NeurRAFTPlanner(model, PlannerConfig(**settings), device, seed)
    with FlopCounterMode(display=False) as counter:
        planner.plan(obs)
    return float(counter.get_total_flops())


def flop_bound_rows(rows: list[dict], models: dict, obs: list[dict], settings: dict, device: str, seed: int
                    ) -> list[dict]:
    """Per model (label → model): FLOPs of one plan (first problem), the matmul rate, the bound = FLOPs / rate,
    and the wall clock's network (encoder + flow) and total latency as multiples of it."""
    rate = matmul_gflops()
    out = []
    for r in rows:
        if r["clock"] != "wall":
            continue
        gflop = plan_flops(models[r["preset"]], obs[0], settings, device, seed) / 1e9
        bound = gflop / rate * 1e3
        out.append({"preset": r["preset"], "gflop": gflop, "matmul_gflops": rate, "bound_ms": bound,
                    "network_x": (r["encoder_ms"] + r["flow_ms"]) / bound, "total_x": r["total_ms"] / bound})
    return out


def flop_table(rows: list[dict]) -> str:
    lines = ["| preset | GFLOP per plan | matmul GFLOP/s | FLOP bound ms | encoder + flow / bound | total / bound |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r['preset']} | {r['gflop']:.2f} | {r['matmul_gflops']:.0f} | {r['bound_ms']:.1f} | "
              f"{r['network_x']:.2f}× | {r['total_x']:.2f}× |" for r in rows]
    return "\n".join(lines)


def table(rows: list[dict], header: str) -> str:
    cols = ["preset", "clock", *STAGES, "total", "filter (all)", "total (all)", "M", "checked", "goal"]
    lines = [header, "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        goal = GOAL_MS.get(r["preset"])
        verdict = "-" if goal is None else f"≤ {goal:.0f} ms: {'met' if r['total_ms'] <= goal else 'missed'}"
        cells = [r["preset"], r["clock"], *(f"{r[f'{s}_ms']:.1f}" for s in STAGES), f"{r['total_ms']:.0f}",
                 f"{r['filter_all_ms']:.1f}", f"{r['total_all_ms']:.0f}", f"{r['candidates']:.1f}",
                 f"{r['checked']:.1f}", verdict]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--preset", choices=(*PRESETS, "both"), default="both")
    ap.add_argument("--regime", choices=("1x1", "1x5", "Kx1", "Kx5", "Kx10"), default="Kx5")
    ap.add_argument("--euler-steps", type=int, default=2, help="flow Euler steps (the paper's 2)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (restored afterwards)")
    ap.add_argument("--num-problems", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="write the rows and the header as JSON here")
    ap.add_argument("--checkpoint", type=Path, nargs="+", help="time these trained checkpoints instead of the "
                    "random-weight presets")
    args = ap.parse_args(argv)
    if min(args.threads, args.num_problems, args.repeats, args.euler_steps) < 1:
        ap.error("--threads, --num-problems, --repeats and --euler-steps must be >= 1")
    settings = {"regime": args.regime, "num_steps": args.euler_steps}
    for path in args.checkpoint or ():
        if not path.is_file():
            ap.error(f"--checkpoint {path}: no such file")
    previous = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    try:
        obs = observations(make_problems(args.num_problems, args.seed), args.seed)
        if args.checkpoint:
            models = {p.stem: NeurRAFTPlanner.from_checkpoint(p, args.device).model.eval() for p in args.checkpoint}
        else:
            models = {p: random_model(p, args.seed, args.device)
                      for p in (PRESETS if args.preset == "both" else (args.preset,))}
        rows = [row for label, model in models.items()
                for row in time_model(label, model, obs, settings, args.repeats, args.device, args.seed)]
        bounds = flop_bound_rows(rows, models, obs, settings, args.device, args.seed) if args.device == "cpu" else []
    finally:
        torch.set_num_threads(previous)
    header = (f"NeurRAFT plan latency per problem, regime {args.regime}, {args.euler_steps} Euler steps, ms (median of {args.num_problems} problems "
              f"× {args.repeats}); {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
              f"torch {torch.__version__}, {args.threads} thread(s), device {args.device}")
    print(table(rows, header))
    if bounds:
        print("\nFLOP bound (CPU): dense-math FLOPs of one plan ÷ this CPU's float32 matmul rate at these threads\n")
        print(flop_table(bounds))
    result = {"header": header, "regime": args.regime, "euler_steps": args.euler_steps, "threads": args.threads, "device": args.device, "rows": rows,
              "flop_bound": bounds}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
