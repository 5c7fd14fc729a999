"""Issue 17 items 1, 2 and 6: the data-scaling study — flow pretraining on nested subsets of one demo set (its
first N demos) at several training budgets (samples seen), every point evaluated on validation problems of its own
seeds — and, with ``variants``, the same grid for other recipes (a larger model, fewer anchors, no L_KIN), each
compared with the base recipe on the same problems.

    python scripts/data_scaling.py all      # validation, train, eval, stats, plot (CPU hours); or one step by name

The plan is ``--plan`` (configs/pretrain/scaling/scaling.yaml): ``recipe`` (the pretrain config every point
extends), ``data`` (compact demo set directories), ``sizes`` (demos; ``all`` = the whole set), ``samples``
(samples seen = steps × the recipe's batch size), ``seed``, ``validation`` {``data``: a demo set generated with
its own seed, ``num_problems``}, optionally ``variants`` {name: recipe}: every variant trains every (size, samples)
point too (point ``<name>-n<N>_s<samples>``; a base point is ``n<N>_s<samples>``). Steps and outputs under ``--out``:

1. validation: ``validation_problems.json``, the first ``num_problems`` rows of ``validation.data`` as problems
   (the training distribution, never a bundled split), refused if one shares a problem seed, scene or start /
   goal with any row of the training data (:func:`raft_gym.data.leakage.check_disjoint`).
2. train: ``runs/n<N>_s<samples>/``: ``raft-gym pretrain`` of the recipe with ``data``, ``data_limit`` N,
   ``max_steps`` = samples / batch size (the recipe's schedule over those steps), ``seed``; a killed run resumes
   from its ``last.pt``. ``timing.json`` lists each finished invocation's wall / CPU s and the steps it ran.
3. eval: ``eval/n<N>_s<samples>.json`` and its few-KB ``.outcomes.json``: ``raft-gym evaluate`` of the last
   checkpoint on the validation problems at 1x1 and Kx5 (:mod:`agents.studies`).
4. stats: ``stats.json`` / ``stats.md`` over the points trained and evaluated so far (the rest listed as
   ``pending``: a study grows across sessions): per point success with a 95 % bootstrap interval over the problems, CPU
   hours (CPU s per step of the recorded invocations × the point's steps), and paired comparisons on the same
   problems (bootstrap Δ, exact McNemar) of each base point against the same size at the next smaller budget and
   against the next smaller size at the same budget, and of each variant point against the base point of its
   size and budget.
5. plot: ``--figure``: success vs samples seen per data size (variants dashed), and vs data size per budget, at
   1x1 and Kx5.

Resumable: a finished step's output is kept and the step skipped. A point's ``runs/<tag>/timing.json`` and
``eval/<tag>.outcomes.json`` (plus ``validation_problems.json``) are all the later steps read: committed, they
let a study on a fresh machine skip that point's training and evaluation. Every error is one line. One driver
per ``--out`` at a time.
"""
from __future__ import annotations

import argparse
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import yaml

from agents.eval_stats import bootstrap_rate, compare_runs, delta_cell, mcnemar_cell, rate_cell
from agents.studies import REGIMES, OneLineParser, StudyError, evaluate, outcomes, outcomes_path, timed
from raft_gym.files import write_atomic, write_json_atomic

PLAN = "configs/pretrain/scaling/scaling.yaml"
STEPS = ("validation", "train", "eval", "stats", "plot")
PLAN_KEYS = {"recipe", "data", "sizes", "samples", "seed", "validation"}
OPTIONAL_KEYS = {"variants"}


def fail(message: str):
    raise SystemExit(f"data_scaling: error: {message}")


# ---------------------------------------------------------------------------------------------- the plan
class Point(NamedTuple):
    """One training run of the study: a recipe (None: the base ``recipe``, else a variant's name), a data size
    (int or "all") and a budget in samples seen."""

    variant: str | None
    size: int | str
    samples: int

    @property
    def tag(self) -> str:
        """Its directory name: ``n4000_s640000``, ``nall_s160000``; ``kin_off-n4000_s640000`` for a variant."""
        base = f"n{self.size}_s{self.samples}"
        return base if self.variant is None else f"{self.variant}-{base}"

    def base(self) -> "Point":
        return self._replace(variant=None)


@dataclass
class Plan:
    """The plan file, checked: recipe path, data dirs, sizes (ints or "all"), samples seen, seed, validation,
    variants (name → recipe path)."""

    recipe: Path
    data: list
    sizes: list
    samples: list
    seed: int
    validation: dict
    variants: dict = field(default_factory=dict)
    batch_sizes: dict = field(default_factory=dict)   # variant (None: base) → its recipe's batch size

    @property
    def batch_size(self) -> int:
        return self.batch_sizes[None]

    def steps(self, samples: int, variant: str | None = None) -> int:
        return samples // self.batch_sizes[variant]

    def recipe_of(self, variant: str | None) -> Path:
        return self.recipe if variant is None else self.variants[variant]

    def points(self) -> list[Point]:
        """Every point: the base recipe's then each variant's, sizes outer, all in the plan's order."""
        return [Point(v, n, s) for v in (None, *self.variants) for n in self.sizes for s in self.samples]


def load_plan(path: Path) -> Plan:
    """The checked plan; one line naming the key otherwise (``recipe`` relative to the plan file, the data
    directories to the working directory, as in pretrain configs)."""
    from agents.train.pretrain import load_config

    def need(ok, what: str) -> None:
        if not ok:
            raise StudyError(f"--plan {path}: {what}")

    try:
        raw = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise StudyError(f"--plan {path}: cannot read it ({e})") from None
    need(isinstance(raw, dict) and PLAN_KEYS <= set(raw) <= PLAN_KEYS | OPTIONAL_KEYS,
         f"needs exactly the keys {sorted(PLAN_KEYS)} (optionally {sorted(OPTIONAL_KEYS)})")
    p = Plan(**raw)
    need(isinstance(p.variants, dict) and all(isinstance(k, str) and re.fullmatch(r"[a-z][a-z0-9_]*", k)
                                              and isinstance(v, str) for k, v in p.variants.items()),
         "'variants' must map names (lower case, digits, _) to recipe paths")
    p.recipe = (path.parent / str(p.recipe)).resolve()
    p.variants = {k: (path.parent / v).resolve() for k, v in p.variants.items()}
    for recipe in (p.recipe, *p.variants.values()):
        need(recipe.is_file(), f"recipe {recipe} does not exist")
    need(isinstance(p.data, list) and p.data and all(isinstance(d, str) for d in p.data),
         "'data' must be a non-empty list of demo set directories")
    listed = isinstance(p.sizes, list) and bool(p.sizes)
    ints = p.sizes[:-1] if listed and p.sizes[-1] == "all" else p.sizes
    need(listed and all(type(n) is int and n >= 1 for n in ints) and ints == sorted(set(ints)),
         "'sizes' must be increasing ints >= 1, optionally ending in 'all'")
    need(isinstance(p.samples, list) and p.samples and all(type(s) is int and s >= 1 for s in p.samples)
         and p.samples == sorted(set(p.samples)), "'samples' must be increasing ints >= 1")
    need(isinstance(p.seed, int) and p.seed >= 0, "'seed' must be an int >= 0")
    v = p.validation
    need(isinstance(v, dict) and set(v) == {"data", "num_problems"} and isinstance(v["data"], str)
         and isinstance(v["num_problems"], int) and v["num_problems"] >= 1,
         "'validation' needs exactly data (a demo set directory) and num_problems (an int >= 1)")
    for variant in (None, *p.variants):
        try:
            p.batch_sizes[variant] = load_config(p.recipe_of(variant)).batch_size
        except ValueError as e:
            raise StudyError(f"recipe {p.recipe_of(variant)}: {e}") from None
        short = [s for s in p.samples if s < p.batch_sizes[variant]]
        need(not short, f"samples {short} are below one batch ({p.batch_sizes[variant]}) of {p.recipe_of(variant)}")
    return p


def point_config(plan: Plan, point: Point, out: Path):
    """The checked PretrainConfig of one point."""
    from agents.train.pretrain import load_config

    overrides = [f"data={json.dumps(plan.data)}", f"data_limit={'null' if point.size == 'all' else point.size}",
                 f"max_steps={plan.steps(point.samples, point.variant)}", "epochs=null", f"seed={plan.seed}",
                 f"run_dir={out / 'runs' / point.tag}"]
    try:
        return load_config(plan.recipe_of(point.variant), overrides)
    except ValueError as e:
        raise StudyError(f"{point.tag}: {e}") from None


# ---------------------------------------------------------------------------------------------- steps
def step_validation(args, plan: Plan) -> Path:
    from agents.data import DemoDataset
    from agents.train.rewards import DatasetProblems
    from raft_gym.data.leakage import check_disjoint
    from raft_gym.formats import write_problem_file

    path = args.out / "validation_problems.json"
    if path.exists():
        return path
    n = plan.validation["num_problems"]
    try:
        dataset = DemoDataset(plan.validation["data"], limit=n)
    except ValueError as e:
        raise StudyError(f"validation.data: {e}") from None
    if len(dataset) < n:
        raise StudyError(f"validation.data holds {len(dataset)} demos, the plan asks for {n} validation problems")
    tmp = args.out / "validation_problems.check.json"
    write_problem_file(tmp, DatasetProblems(dataset).get(np.arange(n)))
    try:
        check_disjoint(plan.data, [tmp])
    except ValueError as e:
        raise StudyError(f"validation problems vs training data: {e}") from None
    tmp.replace(path)
    return path


def train(cfg) -> None:
    """Pretrain one point unless its run finished (``last.pt`` at the final step); append this invocation's
    timing (wall / CPU s, steps from → to) to its timing.json."""
    from agents.train.pretrain import pretrain

    run = Path(cfg.run_dir)
    timing_path = run / "timing.json"
    runs = json.loads(timing_path.read_text()) if timing_path.exists() else []
    if runs and runs[-1]["to_step"] == cfg.max_steps:
        return
    summary = {}

    def fit(c):
        summary.update(pretrain(c))

    t = timed(fit, cfg)
    start = summary["resumed_from"] or 0
    write_json_atomic(timing_path, [*runs, {**t, "from_step": start, "to_step": summary["step"],
                                            "num_demos": summary["num_demos"]}])


def step_train(args, plan: Plan) -> None:
    for point in plan.points():
        train(point_config(plan, point, args.out))


def step_eval(args, plan: Plan) -> None:
    problems = str(args.out / "validation_problems.json")
    if not Path(problems).exists():
        raise StudyError(f"{problems} does not exist: run the validation step first")
    for point in plan.points():
        run = args.out / "runs" / point.tag
        if not (run / "timing.json").exists():
            raise StudyError(f"{run} has not finished training: run the train step first")
        evaluate(run / "last.pt", args.out / "eval" / f"{point.tag}.json", problems)


def cpu_hours(runs: list[dict], steps: int) -> float:
    """CPU s per step of the recorded invocations (a timing.json) × the point's steps, in hours."""
    done = sum(r["to_step"] - r["from_step"] for r in runs)
    return sum(r["cpu_s"] for r in runs) / max(done, 1) * steps / 3600


def baselines(plan: Plan, point: Point) -> dict[str, Point]:
    """The points a point is compared with: a base point with the same size at the next smaller budget and the
    next smaller size at the same budget, a variant point with the base point of its size and budget."""
    if point.variant is not None:
        return {"vs_base": point.base()}
    i, j = plan.sizes.index(point.size), plan.samples.index(point.samples)
    return {**({"vs_fewer_samples": point._replace(samples=plan.samples[j - 1])} if j else {}),
            **({"vs_fewer_demos": point._replace(size=plan.sizes[i - 1])} if i else {})}


def finished(out: Path, point: Point) -> bool:
    """Whether a point was trained and evaluated: its timing.json and its evaluation (or outcomes file) exist."""
    evaluation = out / "eval" / f"{point.tag}.json"
    return (out / "runs" / point.tag / "timing.json").exists() and \
        (evaluation.exists() or outcomes_path(evaluation).exists())


def step_stats(args, plan: Plan) -> dict:
    """The statistics of the finished points (a study grows across sessions; the others are listed as pending)."""
    done = [p for p in plan.points() if finished(args.out, p)]
    if not done:
        raise StudyError(f"no point of the plan is trained and evaluated under {args.out}: run train and eval first")
    points, success = {}, {}
    for point in done:
        key, steps = point.tag, plan.steps(point.samples, point.variant)
        result = outcomes(args.out / "eval" / f"{key}.json")
        runs = json.loads((args.out / "runs" / key / "timing.json").read_text())
        demos = runs[-1]["num_demos"]
        success[key] = {r: result[r]["success"][None] for r in REGIMES}
        points[key] = {"variant": point.variant, "size": point.size, "demos": demos, "samples": point.samples,
                       "steps": steps, "epochs": steps * plan.batch_sizes[point.variant] / demos, "cpu_h": cpu_hours(runs, steps),
                       **{r: {"success": bootstrap_rate(success[key][r])} for r in REGIMES}}
    for point in done:
        for name, other in baselines(plan, point).items():
            if other not in done:
                continue
            for r in REGIMES:
                points[point.tag][r][name] = compare_runs(success[point.tag][r], success[other.tag][r])
    problems = len(next(iter(success.values()))["1x1"][0])
    stats = {"problems": problems, "batch_size": plan.batch_size,
             "variants": {k: _shown(v) for k, v in plan.variants.items()}, "points": points,
             "pending": [p.tag for p in plan.points() if p not in done]}
    write_json_atomic(args.out / "stats.json", stats)
    markdown = stats_markdown(stats)
    write_atomic(args.out / "stats.md", markdown)
    print(markdown)
    return stats


def _shown(path: Path) -> str:
    """A recipe path as the records print it: relative to the working directory when inside it (no machine paths)."""
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def stats_markdown(stats: dict) -> str:
    lines = [f"# Data scaling: {stats['problems']} validation problems", "",
             "Success % with a 95 % bootstrap interval over the problems; Δ in points vs the same data at the next "
             "smaller budget (samples) and vs the next smaller data size at the same budget: paired bootstrap over "
             "the same problems, exact McNemar (problems gained / lost, p). CPU h: CPU s per step × steps.", "",
             "| demos | samples seen | epochs | CPU h | " + " | ".join(
                 f"{r} success % | {r} Δ vs fewer samples | {r} Δ vs fewer demos" for r in REGIMES) + " |",
             "|---|---|---|---|" + "---|---|---|" * len(REGIMES)]
    lines += [_row(e, ("vs_fewer_samples", "vs_fewer_demos")) for e in stats["points"].values() if e["variant"] is None]
    if stats["pending"]:
        lines += ["", f"Not yet trained and evaluated ({len(stats['pending'])}): {', '.join(stats['pending'])}."]
    if stats["variants"]:
        lines += ["", "Variants (recipes: " + ", ".join(f"{k} = {v}" for k, v in stats["variants"].items())
                  + "); Δ vs the base recipe at the same demos and samples, same problems:", "",
                  "| variant | demos | samples seen | epochs | CPU h | "
                  + " | ".join(f"{r} success % | {r} Δ vs base" for r in REGIMES) + " |",
                  "|---|---|---|---|---|" + "---|---|" * len(REGIMES)]
        lines += [f"| {e['variant']} " + _row(e, ("vs_base",)) for e in stats["points"].values() if e["variant"]]
    return "\n".join(lines) + "\n"


def _row(e: dict, comparisons: tuple) -> str:
    cells = []
    for r in REGIMES:
        cells.append(rate_cell(e[r]["success"]))
        for name in comparisons:
            c = e[r].get(name)
            cells.append("–" if c is None else f"{delta_cell(c)}; {mcnemar_cell(c)}")
    return f"| {e['demos']} | {e['samples']:,} | {e['epochs']:.1f} | {e['cpu_h']:.2f} | " + " | ".join(cells) + " |"


def step_plot(args, plan: Plan) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = args.out / "stats.json"
    if not path.exists():
        raise StudyError(f"{path} does not exist: run the stats step first")
    points = json.loads(path.read_text())["points"]
    fig, axes = plt.subplots(2, 2, figsize=(12, 8.5))
    for row, regime in enumerate(REGIMES):
        for variant in (None, *plan.variants):
            for size in plan.sizes:
                e = [points[t] for t in (Point(variant, size, s).tag for s in plan.samples) if t in points]
                if e:
                        _curve(axes[row, 0], [x["samples"] for x in e], e, regime,
                           f"{variant + ', ' if variant else ''}{e[0]['demos']} demos", "o--" if variant else "o-")
        for samples in plan.samples:
            e = [points[t] for t in (Point(None, n, samples).tag for n in plan.sizes) if t in points]
            if e:
                _curve(axes[row, 1], [x["demos"] for x in e], e, regime, f"{samples:,} samples")
        axes[row, 0].set(xlabel="samples seen (log)", title=f"{regime}: success vs training budget, per data size")
        axes[row, 1].set(xlabel="demos (log)", title=f"{regime}: success vs data size, per training budget")
    fig.tight_layout()
    args.figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.figure, dpi=110)
    plt.close(fig)
    return args.figure


def _curve(ax, x, entries, regime: str, label: str, fmt: str = "o-") -> None:
    s = np.array([e[regime]["success"] for e in entries]) * 100
    ax.errorbar(x, s[:, 0], yerr=[s[:, 0] - s[:, 1], s[:, 2] - s[:, 0]], fmt=fmt, capsize=3, label=label)
    ax.set(xscale="log", ylabel="validation success % (95 % CI)", ylim=(0, 100))
    ax.legend(fontsize=8)


# ---------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="data_scaling.py", description=__doc__.split("\n\n")[0])
    p.add_argument("step", choices=(*STEPS, "all"))
    p.add_argument("--plan", type=Path, default=Path(PLAN), help="the plan file (recipe, data, sizes, samples)")
    p.add_argument("--out", type=Path, default=Path("runs/data_scaling"))
    p.add_argument("--figure", type=Path, default=Path("docs/figures/data_scaling.png"))
    return p


def main(argv: list[str] | None = None) -> dict:
    """Run the requested step(s); returns what each step returned, by step name."""
    args = build_parser().parse_args(argv)
    steps = STEPS if args.step == "all" else (args.step,)
    handlers = {"validation": step_validation, "train": step_train, "eval": step_eval, "stats": step_stats,
                "plot": step_plot}
    try:
        plan = load_plan(args.plan)
        if "train" in steps:   # every point's config checked before hours of work
            for point in plan.points():
                point_config(plan, point, args.out)
        args.out.mkdir(parents=True, exist_ok=True)
        return {step: handlers[step](args, plan) for step in steps}
    except StudyError as e:
        fail(str(e))


if __name__ == "__main__":
    main()
