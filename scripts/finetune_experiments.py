"""Issue #7's experiments on the bundled cpu_small checkpoint: the DPO β sweep and DPO / RWR / PPO at equal budget.

    python scripts/finetune_experiments.py beta      # β ∈ {0, 1, 20, 40, 60, 80, 100}, pairs of cpu_small_dpo.yaml
    python scripts/finetune_experiments.py budget    # configs/finetune/cpu_small/equal_budget_{dpo,rwr,ppo}.yaml
    python scripts/finetune_experiments.py plot      # PNGs + summary.json from the evaluations written so far

Each run fine-tunes ``agents/checkpoints/cpu_small.pt`` (``raft-gym finetune``), then evaluates its last checkpoint
on the ``mini`` split (``raft-gym evaluate``: regimes 1x1 and Kx5, pybullet verification, seed 0) into
``--out``/``<name>.json``; the pretrained model's own evaluation is ``pretrained.json``. A finished step is skipped
when its output exists, so the script resumes (β = 100 is ``cpu_small_dpo.yaml`` itself: the evaluation of
``agents/checkpoints/cpu_small_dpo.pt``, ``runs/eval/mini_dpo.json``, may be copied in as ``beta_100.json``). ``plot`` writes ``beta_sweep.png`` (success and feasibility vs β),
``regimes.png`` (each regime before / after DPO) and ``methods.png`` (the equal-budget comparison), with 95 % Wilson
intervals, plus ``summary.json``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

BASE = "agents/checkpoints/cpu_small.pt"
BETAS = (0, 1, 20, 40, 60, 80, 100)
METHODS = ("dpo", "rwr", "ppo")
REGIMES = "1x1,Kx5"


def _evaluate(checkpoint: str, out: Path, regimes: str = REGIMES) -> None:
    from agents.evaluate import main as evaluate

    if not out.exists():
        evaluate(["--checkpoint", checkpoint, "--split", "mini", "--regimes", regimes, "--references", "none",
                  "--threads", "1", "--json", str(out), "--quiet"])


def _finetune(config: str, run_dir: str, *overrides: str) -> str:
    from agents.train.finetune import main as finetune

    last = Path(run_dir) / "last.pt"
    done = Path(run_dir) / "done"
    if not done.exists():
        code = finetune(["--config", config, "--set", f"run_dir={run_dir}", *(a for o in overrides for a in ("--set", o))])
        if code != 0:
            raise SystemExit(f"finetune {config} {overrides} failed with exit code {code}")
        done.touch()
    return str(last)


def run_beta(out: Path) -> None:
    _evaluate(BASE, out / "pretrained.json", "1x1,Kx1,1x5,Kx5")
    for beta in BETAS:
        if (out / f"beta_{beta:03d}.json").exists():
            continue
        run_dir = f"runs/finetune/cpu_small/beta_{beta:03d}"
        last = _finetune("configs/finetune/cpu_small_dpo.yaml", run_dir, f"dpo.beta={float(beta)}")
        _evaluate(last, out / f"beta_{beta:03d}.json", "1x1,Kx1,1x5,Kx5" if beta == 100 else REGIMES)


def run_budget(out: Path) -> None:
    from agents.train.prefs import main as prefs

    if prefs(["--config", "configs/finetune/cpu_small/equal_budget_dpo.yaml"]) != 0:
        raise SystemExit("prefs for the equal-budget DPO arm failed")
    for method in METHODS:
        run_dir = f"runs/finetune/cpu_small/equal_budget/{method}"
        if not (out / f"budget_{method}.json").exists():
            _evaluate(_finetune(f"configs/finetune/cpu_small/equal_budget_{method}.yaml", run_dir),
                      out / f"budget_{method}.json")


def _overall(path: Path) -> dict[str, dict]:
    """agent → {success, success_ci, feasibility, feasibility_ci, problems} of an evaluation JSON."""
    doc = json.loads(path.read_text())
    rows = {}
    for agent, entry in doc["agents"].items():
        g = entry["table"]["groups"]["overall"]
        rows[agent.removeprefix("neurraft_")] = {
            "success": g["success_pct"], "success_ci": g["success_pct_ci95"],
            "feasibility": g["feasibility_pct"], "feasibility_ci": g["feasibility_pct_ci95"],
            "problems": g["num_problems"]}
    return rows


def _errorbars(ax, xs, rows, key, label, fmt):
    ys = [r[key] for r in rows]
    lo = [r[key] - r[f"{key}_ci"][0] for r in rows]
    hi = [r[f"{key}_ci"][1] - r[key] for r in rows]
    ax.errorbar(xs, ys, yerr=[lo, hi], fmt=fmt, capsize=3, label=label)


def plot(out: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary: dict = {}
    if (out / "pretrained.json").exists():
        summary["pretrained"] = _overall(out / "pretrained.json")
    betas = [b for b in BETAS if (out / f"beta_{b:03d}.json").exists()]
    summary["beta_sweep"] = {b: _overall(out / f"beta_{b:03d}.json") for b in betas}
    methods = [m for m in METHODS if (out / f"budget_{m}.json").exists()]
    summary["equal_budget"] = {m: _overall(out / f"budget_{m}.json") for m in methods}
    if betas:
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for ax, regime in zip(axes, ("1x1", "Kx5")):
            rows = [summary["beta_sweep"][b][regime] for b in betas]
            _errorbars(ax, betas, rows, "success", "success", "o-")
            _errorbars(ax, betas, rows, "feasibility", "feasibility", "s--")
            if "pretrained" in summary:
                ax.axhline(summary["pretrained"][regime]["success"], color="grey", lw=0.8, label="pretrained success")
            ax.set(title=f"DPO β sweep, regime {regime} (mini, n=60)", xlabel="β", ylabel="%")
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "beta_sweep.png", dpi=110)
        plt.close(fig)
    if "pretrained" in summary and 100 in summary["beta_sweep"]:
        regimes = [r for r in ("1x1", "Kx1", "1x5", "Kx5") if r in summary["beta_sweep"][100]]
        fig, ax = plt.subplots(figsize=(7, 4))
        for k, (label, rows) in enumerate((("pretrained", summary["pretrained"]), ("DPO β=100", summary["beta_sweep"][100]))):
            xs = [i + (k - 0.5) * 0.35 for i in range(len(regimes))]
            vals = [rows[r]["success"] for r in regimes]
            err = [[rows[r]["success"] - rows[r]["success_ci"][0] for r in regimes],
                   [rows[r]["success_ci"][1] - rows[r]["success"] for r in regimes]]
            ax.bar(xs, vals, width=0.35, yerr=err, capsize=3, label=label)
        ax.set_xticks(range(len(regimes)), regimes)
        ax.set(title="Success by candidate regime before / after DPO (mini, n=60)", ylabel="success %")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "regimes.png", dpi=110)
        plt.close(fig)
    if methods:
        fig, ax = plt.subplots(figsize=(7, 4))
        for k, regime in enumerate(("1x1", "Kx5")):
            xs = [i + (k - 0.5) * 0.35 for i in range(len(methods))]
            rows = [summary["equal_budget"][m][regime] for m in methods]
            err = [[r["success"] - r["success_ci"][0] for r in rows], [r["success_ci"][1] - r["success"] for r in rows]]
            ax.bar(xs, [r["success"] for r in rows], width=0.35, yerr=err, capsize=3, label=f"success {regime}")
        ax.set_xticks(range(len(methods)), methods)
        ax.set(title="Equal budget: 4,096 reward evaluations, 128 gradient steps (mini, n=60)", ylabel="success %")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "methods.png", dpi=110)
        plt.close(fig)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("part", choices=("beta", "budget", "plot"))
    parser.add_argument("--out", type=Path, default=Path("runs/finetune_experiments"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    {"beta": run_beta, "budget": run_budget}.get(args.part, plot)(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
