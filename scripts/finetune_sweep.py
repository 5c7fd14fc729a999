"""Issue 18 items 2-4: DPO / RWR / PPO tuned on validation problems, then methods × budgets × seeds from one base
checkpoint, evaluated on the same test problems, with paired statistics and the budget figure.

    python scripts/finetune_sweep.py all      # tune, run, eval, stats, plot (hours of CPU); or one step by name

The plan is ``--sweep`` (configs/finetune/sweep/sweep.yaml). A run fine-tunes its arm config with ``budget:
{reward_evals: R, grad_steps: R / evals_per_grad_step}``, ``seed``, ``base`` = ``--base``; dpo first builds its
pairs with ``prefs.samples`` = R / contexts, so the pass spends exactly R. Steps and outputs under ``--out``:

1. tune: ``validation_problems.json`` (the sweep's ``validation`` demo rows, disjoint from every arm's contexts);
   per grid point a run at the tune budget and seed, ``tune/<method>/<tag>/``, and its ``validation.json``;
   ``tuned.json``: per method the best validation Kx5 success, ties → 1x1, then grid order.
2. run: ``runs/<method>/<tag>/b<R>_s<seed>/`` per budget and seed (the tune run serves its own budget and seed),
   each with ``timing.json``: wall and CPU seconds (``time.process_time``) of its pairs pass and its training.
3. eval: ``eval/base.json``, ``eval/<method>/<tag>/b<R>_s<seed>.json``: ``raft-gym evaluate --json`` of the base
   and of each last checkpoint on the test problems (``--split`` / ``--stride`` / ``--num-problems``), 1x1 and
   Kx5, pybullet verification, seed 0.
4. stats: ``stats.md`` / ``stats.json`` from the per-problem records (:mod:`agents.eval_stats`): success with a
   95 % bootstrap interval over problems and seeds, paired bootstrap Δ (pooled over seeds) and exact McNemar per
   seed vs the base and of DPO vs each other method, joint-limit / self-collision rates, wall / CPU s per run,
   DPO's last ``losses/diag/likelihood_drift`` (TensorBoard).
5. plot: ``--figure``: success vs budget at 1x1 and Kx5 with the intervals, and the monitor's
   ``charts/success_rate`` over gradient steps at the largest budget (TensorBoard).

Resumable: a finished step is skipped when its output exists (a killed training resumes from its ``last.pt``,
and its timing.json counts the resumed part only); a new ``--base`` needs a new ``--out``. Every error is one
line. One driver per ``--out`` at a time.
"""
from __future__ import annotations

import argparse
import itertools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from agents.eval_stats import bootstrap_rate, compare_runs, delta_cell, mcnemar_cell, rate_cell
from agents.studies import REGIMES, VIOLATIONS, OneLineParser, StudyError, evaluate, outcomes, scalar_curve, timed
from raft_gym.files import write_atomic, write_json_atomic

SWEEP = "configs/finetune/sweep/sweep.yaml"
STEPS = ("tune", "run", "eval", "stats", "plot")
SWEEP_KEYS = {"methods", "budgets", "evals_per_grad_step", "seeds", "validation", "tune"}


def fail(message: str):
    raise SystemExit(f"finetune_sweep: error: {message}")


# ---------------------------------------------------------------------------------------------- the plan
@dataclass
class Sweep:
    """The sweep file, checked: arm config per method, budgets R, S = R / evals_per_grad_step, seeds, the
    validation rows (stride / offset) and the tuning budget, seed and grid."""

    methods: dict
    budgets: list
    evals_per_grad_step: int
    seeds: list
    validation: dict
    tune: dict

    def grad_steps(self, budget: int) -> int:
        return budget // self.evals_per_grad_step

    def grid(self, method: str) -> list[dict]:
        """The tuning grid of ``method``: the product of its key lists, in file order (one empty point if none)."""
        grid = self.tune["grid"].get(method) or {}
        return [dict(zip(grid, values)) for values in itertools.product(*grid.values())]


def tag(point: dict) -> str:
    """A directory name for a grid point: ``beta_100.0``, ``sigma_0.05-clip_epsilon_0.01``; ``default``."""
    return "-".join(f"{key.rsplit('.', 1)[-1]}_{value}" for key, value in point.items()) or "default"


def load_sweep(path: Path) -> Sweep:
    """The checked sweep file; one line naming the key otherwise."""
    def need(ok, what: str) -> None:
        if not ok:
            fail(f"--sweep {path}: {what}")

    def ints(values, lo: int) -> bool:
        return isinstance(values, list) and bool(values) and all(isinstance(v, int) and v >= lo for v in values)

    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        fail(f"--sweep {path}: cannot read it ({e})")
    need(isinstance(raw, dict) and set(raw) == SWEEP_KEYS, f"needs exactly the keys {sorted(SWEEP_KEYS)}")
    s = Sweep(**raw)
    need(isinstance(s.methods, dict) and s.methods and all((path.parent / c).is_file() for c in s.methods.values()),
         "'methods' must map method names to existing config files")
    s.methods = {m: (path.parent / c).resolve() for m, c in s.methods.items()}
    need(ints(s.seeds, 0), "'seeds' must be a non-empty list of ints >= 0")
    need(ints(s.budgets, 1) and ints([s.evals_per_grad_step], 1) and not any(b % s.evals_per_grad_step
                                                                            for b in s.budgets),
         "'budgets' must be positive multiples of the int evals_per_grad_step")
    need(isinstance(s.validation, dict) and {"stride", "offset"} <= set(s.validation) <= {"stride", "offset", "limit"}
         and ints([s.validation.get("limit", 1)], 1), "'validation' needs stride and offset (and may have a limit >= 1)")
    need(isinstance(s.tune, dict) and set(s.tune) == {"budget", "seed", "grid"} and isinstance(s.tune["grid"], dict),
         "'tune' needs exactly budget, seed and grid (a mapping)")
    need(s.tune["budget"] in s.budgets and s.tune["seed"] in s.seeds, "the tune budget and seed must be among the "
         "budgets and seeds")
    for method, grid in s.tune["grid"].items():
        need(method in s.methods and isinstance(grid, dict) and all(isinstance(v, list) and v for v in grid.values()),
             f"tune.grid.{method} must be a method's mapping of config keys to non-empty lists")
    return s


def arm_config(sweep: Sweep, method: str, budget: int, seed: int, point: dict, run_dir: Path, out: Path, base: str):
    """The checked FinetuneConfig of one run (SystemExit naming the key otherwise)."""
    from agents.train.finetune import load_config

    overrides = [f"base={base}", f"seed={seed}", f"run_dir={run_dir}", f"budget.reward_evals={budget}",
                 f"budget.grad_steps={sweep.grad_steps(budget)}", *(f"{k}={v}" for k, v in point.items())]
    try:
        cfg = load_config(sweep.methods[method], overrides)
        contexts = cfg.problems["limit"]
        if cfg.method == "dpo":
            if not contexts or budget % contexts or budget // contexts < 2:
                fail(f"{method}: budget {budget} must be >= 2 x problems.limit ({contexts}) and a multiple of it")
            cfg = load_config(sweep.methods[method], [*overrides, f"prefs.samples={budget // contexts}",
                                                      f"prefs.dir={out / 'prefs' / f'b{budget}_s{seed}'}"])
            if cfg.prefs["source"] != "demo_goal":
                fail(f"{method}: prefs.source must be demo_goal (its pass then costs contexts x samples)")
        elif budget % (cfg.batch_size * cfg.group_size):
            fail(f"{method}: budget {budget} is not a multiple of batch_size x group_size")
    except ValueError as e:
        fail(f"{sweep.methods[method]}: {e}")
    return cfg


def run_dir(out: Path, sweep: Sweep, method: str, point: dict, budget: int, seed: int) -> Path:
    """Where a run trains: the tune run for the tune budget and seed, else runs/<method>/<tag>/b<R>_s<seed>."""
    if (budget, seed) == (sweep.tune["budget"], sweep.tune["seed"]):
        return out / "tune" / method / tag(point)
    return out / "runs" / method / tag(point) / f"b{budget}_s{seed}"


# ---------------------------------------------------------------------------------------------- children
def train(cfg) -> None:
    """The pairs pass (dpo; shared by the runs of one budget and seed) and the training of one run, skipped when
    the run's timing.json exists."""
    from agents.train.finetune import finetune
    from agents.train.pairs import PrefsConfig, build_preferences

    run = Path(cfg.run_dir)
    if (run / "timing.json").exists():
        return
    timing = {}
    if cfg.method == "dpo":
        prefs_timing = Path(cfg.prefs["dir"]) / "timing.json"
        if not prefs_timing.exists():
            t = timed(build_preferences, PrefsConfig.from_finetune(cfg))
            write_json_atomic(prefs_timing, t)
        timing["prefs"] = json.loads(prefs_timing.read_text())
    timing["finetune"] = timed(finetune, cfg)
    write_json_atomic(run / "timing.json", timing)


# ---------------------------------------------------------------------------------------------- steps
def validation_problems(sweep: Sweep, out: Path, limit: int | None) -> Path:
    """The validation problems file (module docstring, step 1), written once."""
    from agents.data import DemoDataset
    from agents.train.finetune import load_config
    from agents.train.rewards import DatasetProblems, context_indices
    from raft_gym.formats import write_problem_file

    path = out / "validation_problems.json"
    if path.exists():
        return path
    cfgs = [load_config(c) for c in sweep.methods.values()]
    if any((c.data, c.expert) != (cfgs[0].data, cfgs[0].expert) for c in cfgs):
        fail("the arm configs must share data and expert (the validation rows are rows of one dataset)")
    dataset = DemoDataset(cfgs[0].data, expert=cfgs[0].expert)
    rows = context_indices(len(dataset), sweep.validation["stride"], sweep.validation["offset"], limit)
    for c in cfgs:
        seen = set(context_indices(len(dataset), c.problems["stride"], c.problems["offset"], c.problems["limit"]))
        if seen & set(rows.tolist()):
            fail(f"validation rows overlap the contexts of {c.method} (problems {c.problems})")
    write_problem_file(path, DatasetProblems(dataset).get(rows))
    return path


def step_tune(args, sweep: Sweep) -> dict:
    problems = validation_problems(sweep, args.out, args.val_problems or sweep.validation.get("limit"))
    tuned = {}
    for method in sweep.methods:
        scores = {}
        for point in sweep.grid(method):
            cfg = arm_config(sweep, method, sweep.tune["budget"], sweep.tune["seed"], point,
                             args.out / "tune" / method / tag(point), args.out, args.base)
            train(cfg)
            val = Path(cfg.run_dir) / "validation.json"
            evaluate(Path(cfg.run_dir) / "last.pt", val, str(problems), 1, None)
            scores[tag(point)] = {"setting": point, **{r: float(v["success"].mean())
                                                       for r, v in outcomes(val).items()}}
        best = max(scores.values(), key=lambda s: (s["Kx5"], s["1x1"]))   # max keeps the first of equal keys
        tuned[method] = {"setting": best["setting"], "tag": tag(best["setting"]), "validation": scores}
    write_json_atomic(args.out / "tuned.json", tuned)
    return tuned


def runs(args, sweep: Sweep):
    """(method, picked setting, budget, seed, run dir, evaluation JSON) of every run of the sweep, in order."""
    path = args.out / "tuned.json"
    tuned = json.loads(path.read_text()) if path.exists() else fail(f"{path} does not exist: run the tune step first")
    if any(m not in tuned for m in sweep.methods):
        fail(f"{path} has no pick for some of {list(sweep.methods)}: run the tune step again")
    for method, budget, seed in itertools.product(sweep.methods, sweep.budgets, sweep.seeds):
        point = tuned[method]["setting"]
        yield (method, point, budget, seed, run_dir(args.out, sweep, method, point, budget, seed),
               args.out / "eval" / method / tag(point) / f"b{budget}_s{seed}.json")


def step_run(args, sweep: Sweep) -> None:
    for method, point, budget, seed, run, _ in runs(args, sweep):
        train(arm_config(sweep, method, budget, seed, point, run, args.out, args.base))


def step_eval(args, sweep: Sweep) -> None:
    evaluate(args.base, args.out / "eval" / "base.json", args.split, args.stride, args.num_problems)
    for *_, run, result in runs(args, sweep):
        evaluate(run / "last.pt", result, args.split, args.stride, args.num_problems)


def test_problems(args) -> tuple:
    """(split, stride, num_problems) of the requested test problems."""
    return args.split, args.stride, args.num_problems


def arm_tables(args, sweep: Sweep) -> dict:
    """(method, budget) → {"seeds", "runs", regime → {key → (S, P) array}} of every run's evaluation."""
    arms: dict = {}
    for method, point, budget, seed, run, result in runs(args, sweep):
        arm = arms.setdefault((method, budget), {"tag": tag(point), "seeds": [], "runs": []})
        arm["seeds"].append(seed)
        arm["runs"].append(run)
        for regime, values in outcomes(result, test_problems(args)).items():
            for key, v in values.items():
                arm.setdefault(regime, {}).setdefault(key, []).append(v)
    return {k: {**a, **{r: {key: np.stack(v) for key, v in a[r].items()} for r in REGIMES}} for k, a in arms.items()}


def step_stats(args, sweep: Sweep) -> dict:
    base = outcomes(args.out / "eval" / "base.json", test_problems(args))
    base = {r: {k: v[None] for k, v in base[r].items()} for r in REGIMES}
    stats = {"split": args.split, "stride": args.stride, "problems": int(base["1x1"]["success"].shape[1]),
             "base": {r: {"success": bootstrap_rate(b["success"]), **{k: float(b[k].mean()) for k in VIOLATIONS}}
                      for r, b in base.items()}, "arms": {}, "dpo_vs": {}}
    arms = arm_tables(args, sweep)
    for (method, budget), arm in arms.items():
        for regime in REGIMES:
            if not (arm[regime]["problem_index"] == base[regime]["problem_index"]).all():
                fail(f"{method} budget {budget}: its evaluations are not on the base's problems")
        timing = [json.loads((run / "timing.json").read_text()).values() for run in arm["runs"]]
        drift = [scalar_curve(run, "losses/diag/likelihood_drift")[-1:] for run in arm["runs"]]
        entry = {"tag": arm["tag"], "seeds": arm["seeds"], "likelihood_drift": float(np.mean([d[0][1] for d in drift]))
                 if all(drift) else None, **{k: float(np.mean([sum(part[k] for part in t) for t in timing]))
                                           for k in ("wall_s", "cpu_s")}}
        for regime in REGIMES:
            a = arm[regime]
            entry[regime] = {"success": bootstrap_rate(a["success"]), **{k: float(a[k].mean()) for k in VIOLATIONS},
                             "vs_base": compare_runs(a["success"], base[regime]["success"])}
        stats["arms"].setdefault(method, {})[str(budget)] = entry
        if method != "dpo" and ("dpo", budget) in arms:
            stats["dpo_vs"].setdefault(method, {})[str(budget)] = {
                r: compare_runs(arms[("dpo", budget)][r]["success"], arm[r]["success"]) for r in REGIMES}
    write_json_atomic(args.out / "stats.json", stats)
    markdown = stats_markdown(stats, sweep)
    write_atomic(args.out / "stats.md", markdown)
    print(markdown)
    return stats


def stats_markdown(stats: dict, sweep: Sweep) -> str:
    lines = [f"# Fine-tuning sweep: {stats['split']} every {stats['stride']} ({stats['problems']} problems)", "",
             "Success % with a 95 % two-level bootstrap interval (problems and seeds resampled); Δ in points, the "
             "paired bootstrap over the same problems pooled over seeds, two-sided bootstrap p; McNemar: exact, per "
             "seed (problems gained / lost, p). Rates of the chosen plan; wall / CPU s per run incl. DPO's pairs pass."]
    for budget in sweep.budgets:
        rows = {m: b[str(budget)] for m, b in stats["arms"].items() if str(budget) in b}
        lines += ["", f"## {budget} reward evaluations ({sweep.grad_steps(budget)} gradient steps)", "",
                  "| arm | " + " | ".join(f"{r} success % | {r} Δ vs base | {r} McNemar vs base" for r in REGIMES)
                  + " |", "|---|" + "---|---|---|" * len(REGIMES),
                  "| base | " + " | ".join(f"{rate_cell(stats['base'][r]['success'])} | – | –" for r in REGIMES)
                  + " |"]
        lines += [f"| {m} ({e['tag']}, seeds {e['seeds']}) | " + " | ".join(
            f"{rate_cell(e[r]['success'])} | {delta_cell(e[r]['vs_base'])} | {mcnemar_cell(e[r]['vs_base'])}"
            for r in REGIMES) + " |" for m, e in rows.items()]
        lines += ["", "| arm | " + " | ".join(f"{r} joint-limit % | {r} self-collision %" for r in REGIMES)
                  + " | wall s / run | CPU s / run | likelihood_drift (end) |", "|---|" + "---|---|" * len(REGIMES)
                  + "---|---|---|"]
        for m, e in [("base", stats["base"]), *rows.items()]:
            cells = [f"{100 * e[r][k]:.1f}" for r in REGIMES for k in VIOLATIONS]
            cells += ["–" if e.get(k) is None else f"{e[k]:{f}}" for k, f in (("wall_s", ".0f"), ("cpu_s", ".0f"),
                                                                            ("likelihood_drift", ".2f"))]
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        versus = {m: v[str(budget)] for m, v in stats["dpo_vs"].items() if str(budget) in v}
        if versus:
            lines += ["", "| DPO vs | " + " | ".join(f"{r} Δ | {r} McNemar per seed" for r in REGIMES) + " |",
                      "|---|" + "---|---|" * len(REGIMES)]
            lines += [f"| {m} | " + " | ".join(f"{delta_cell(v[r])} | {mcnemar_cell(v[r])}" for r in REGIMES) + " |"
                      for m, v in versus.items()]
    return "\n".join(lines) + "\n"


def step_plot(args, sweep: Sweep) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = args.out / "stats.json"
    stats = json.loads(path.read_text()) if path.exists() else fail(f"{path} does not exist: run the stats step first")
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, regime in zip(axes, REGIMES):
        base = stats["base"][regime]["success"]
        ax.axhspan(100 * base[1], 100 * base[2], color="grey", alpha=0.2)
        ax.axhline(100 * base[0], color="grey", lw=1, label="base")
        for k, (method, by_budget) in enumerate(stats["arms"].items()):   # each method a little apart on x
            budgets = sorted(int(b) for b in by_budget)
            s = np.array([by_budget[str(b)][regime]["success"] for b in budgets]) * 100
            ax.errorbar([b * 1.08 ** (k - 1) for b in budgets], s[:, 0], yerr=[s[:, 0] - s[:, 1], s[:, 2] - s[:, 0]], fmt="o-", capsize=3,
                        label=method)
        ax.set(xscale="log", xlabel="reward evaluations (env steps)", ylabel="success %", ylim=(0, 100),
               xlim=(min(sweep.budgets) / 2, max(sweep.budgets) * 2),
               title=f"{regime} success, {stats['problems']} test problems (95 % bootstrap CI)")
        ax.set_xticks(sweep.budgets, [str(b) for b in sweep.budgets])
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        ax.legend(fontsize=8)
    largest, curves = max(sweep.budgets), {}
    for method, _, budget, _, run, _ in runs(args, sweep):
        if budget == largest:
            curves.setdefault(method, []).append(scalar_curve(run, "charts/success_rate"))
    for method, seeds in curves.items():
        n = min(map(len, seeds))
        if n:
            values = np.mean([[v for _, v in c[:n]] for c in seeds], 0)
            axes[2].plot([s for s, _ in seeds[0][:n]], 100 * values, label=method)
    axes[2].set(xlabel="gradient step", ylabel="monitor success %",
                title=f"monitor during training, {largest} evaluations (seed mean)")
    axes[2].legend(fontsize=8)
    fig.tight_layout()
    args.figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.figure, dpi=110)
    plt.close(fig)
    return args.figure


# ---------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="finetune_sweep.py", description=__doc__.split("\n\n")[0])
    p.add_argument("step", choices=(*STEPS, "all"))
    p.add_argument("--sweep", type=Path, default=Path(SWEEP), help="the sweep file (arms, budgets, seeds, grid)")
    p.add_argument("--out", type=Path, default=Path("runs/finetune_sweep"))
    p.add_argument("--base", default="agents/checkpoints/cpu_small.pt", help="the pretrained checkpoint of every run")
    p.add_argument("--split", default="global_solvable", help="test problems: bundled split or problems file")
    p.add_argument("--stride", type=int, default=3, help="every K-th test problem")
    p.add_argument("--num-problems", type=int, help="the first N of those (default all)")
    p.add_argument("--val-problems", type=int, help="the first N validation rows (default the sweep's "
                   "validation.limit, else all)")
    p.add_argument("--figure", type=Path, default=Path("docs/figures/finetune_budget.png"))
    return p


def main(argv: list[str] | None = None) -> dict:
    """Run the requested step(s); returns what each step returned, by step name."""
    args = build_parser().parse_args(argv)
    for name in ("stride", "num_problems", "val_problems"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            fail(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not Path(args.base).is_file():
        fail(f"--base {args.base}: no such checkpoint")
    sweep = load_sweep(args.sweep)
    steps = STEPS if args.step == "all" else (args.step,)
    if {"tune", "run"} & set(steps):   # every run's config checked before hours of work
        for method, budget in itertools.product(sweep.methods, sweep.budgets):
            for point in sweep.grid(method):
                arm_config(sweep, method, budget, sweep.tune["seed"], point, args.out / "check", args.out, args.base)
    args.out.mkdir(parents=True, exist_ok=True)
    handlers = {"tune": step_tune, "run": step_run, "eval": step_eval, "stats": step_stats, "plot": step_plot}
    try:
        return {step: handlers[step](args, sweep) for step in steps}
    except StudyError as e:
        fail(str(e))


if __name__ == "__main__":
    main()
