"""``raft-gym demo`` (what ``make demo`` runs): the bundled NeurRAFT checkpoints planning the bundled ``mini`` split.

    raft-gym demo              # pretrained cpu_small vs its DPO-fine-tuned sibling, mini split, regimes 1x1 and Kx5
    raft-gym demo --regimes 1x1,Kx1,1x5,Kx5 --references pointcloud_ompl,expert --out runs/demo
    raft-gym demo --checkpoint my.pt --compare none

Steps: load the checkpoints (``weights_only``), plan every problem of the split with each regime of each checkpoint
(agents ``pretrained_<regime>`` and ``finetuned_<regime>``) through the
vector env (:func:`agents.evaluate.evaluate`, success verified with pybullet meshes on the true scene), print the
Markdown table, and write under ``--out``:

* ``results.md`` / ``metrics.json`` — the table and the per-problem records (:func:`agents.eval_report.to_json`);
* ``trajectory.png`` — the first agent's plan of the first problem it solved (else of the first problem),
  rendered as an overlay of the dense trajectory in the scene with the goal pose;
* ``tensorboard/`` — one scalar per agent under the fixed tags ``charts/success_rate``,
  ``charts/feasible_fraction`` and ``charts/plan_time_s`` (TensorBoard's run selector splits them by agent).

The world-side table (FK, IK, spline and clearance of a sample problem) is ``raft-gym world-demo``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from raft_gym.files import write_atomic

BUNDLED_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "cpu_small.pt"
BUNDLED_FINETUNED = Path(__file__).resolve().parent / "checkpoints" / "cpu_small_dpo.pt"


def build_parser() -> argparse.ArgumentParser:
    from agents.evaluate import REFERENCES, REGIMES

    parser = argparse.ArgumentParser(prog="raft-gym demo", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--checkpoint", default=str(BUNDLED_CHECKPOINT), help="NeurRAFT checkpoint (pretrained_*)")
    parser.add_argument("--compare", default=str(BUNDLED_FINETUNED),
                        help="a second checkpoint planned side by side (finetuned_*), or 'none'")
    parser.add_argument("--split", default="mini", help="bundled split name or problems file")
    parser.add_argument("--regimes", default="1x1,Kx5", help=f"comma-separated, from {','.join(REGIMES)}")
    parser.add_argument("--references", default="none", help=f"'none' or from {','.join(REFERENCES)}")
    parser.add_argument("--num-problems", type=int, default=None, help="the split's first N problems (default all)")
    parser.add_argument("--out", default="runs/demo", help="output directory")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def _png(records: list[dict], problems, path: Path) -> dict:
    """Render the first agent's first success (else its first problem); returns that record."""
    from raft_gym import engine
    from raft_gym.sim.render import save_png

    first_agent = records[0]["agent"]
    mine = [r for r in records if r["agent"] == first_agent]
    record = next((r for r in mine if r["success"]), mine[0])
    verifier = engine.SceneVerifier()
    try:
        image = engine.render_image(verifier, problems[record["problem_index"]], record["arrays"]["trajectory"])
    finally:
        verifier.close()
    save_png(image, path)
    return record


def _tensorboard(records: list[dict], directory: Path) -> None:
    from torch.utils.tensorboard import SummaryWriter

    from agents.eval_report import summarize_records

    for name, table in summarize_records(records).items():
        overall = table.groups["overall"]
        with SummaryWriter(str(directory / name)) as writer:
            writer.add_scalar("charts/success_rate", overall["success_pct"] / 100.0, 0)
            writer.add_scalar("charts/feasible_fraction", overall["feasibility_pct"] / 100.0, 0)
            times = [r["time"] for r in records if r["agent"] == name]
            writer.add_scalar("charts/plan_time_s", sum(times) / len(times), 0)


def main(argv: list[str] | None = None) -> int:
    from agents.cli_files import fail
    from raft_gym.validate import check_output_directory
    from agents.eval_report import to_json, to_markdown
    from agents.evaluate import build_agents, evaluate, split_problems
    from agents.evaluate import build_parser as build_eval_parser

    parser = build_parser()
    args = parser.parse_args(argv)
    checkpoints = {"pretrained": args.checkpoint, **({} if args.compare == "none" else {"finetuned": args.compare})}
    for checkpoint in checkpoints.values():
        if not Path(checkpoint).is_file():
            what = "is a directory, not a checkpoint file" if Path(checkpoint).is_dir() else "not found"
            fail(parser, f"checkpoint {checkpoint} {what} (the bundled ones are {BUNDLED_CHECKPOINT.name} and "
                         f"{BUNDLED_FINETUNED.name} in {BUNDLED_CHECKPOINT.parent})")
    try:
        path, problems = split_problems(args.split, args.num_problems)
        out = check_output_directory("--out", args.out)
    except ValueError as e:
        fail(parser, e)
    if args.threads:
        torch.set_num_threads(args.threads)
    # `raft-gym evaluate`'s own defaults (Euler steps, reference time limits), with the demo's choices on top
    defaults = {**vars(build_eval_parser().parse_args([])), "regimes": args.regimes, "device": args.device,
                "seed": args.seed}
    agents = {}
    for label, checkpoint in checkpoints.items():
        planners = build_agents(argparse.Namespace(**{**defaults, "checkpoint": checkpoint, "references": "none"}),
                                parser)
        agents.update({name.replace("neurraft", label): planner for name, planner in planners.items()})
    if args.references != "none":
        agents.update(build_agents(argparse.Namespace(**{**defaults, "checkpoint": None,
                                                         "references": args.references}), parser))
    records = evaluate(agents, args.split, device=args.device, seed=args.seed, progress=not args.quiet,
                       num_problems=args.num_problems)
    names = " vs ".join(Path(p).name for p in checkpoints.values())
    title = f"NeurRAFT demo: {names} on split {args.split} ({len(problems)} problems)"
    markdown = to_markdown(records, title)
    print(markdown)
    settings = {k: v for k, v in vars(args).items() if k not in ("out", "quiet")}
    try:
        write_atomic(out / "results.md", markdown)
        write_atomic(out / "metrics.json", json.dumps(to_json(records, args.split, path, settings), indent=2,
                                                      ensure_ascii=False))
    except OSError as e:  # what the check of --out cannot foresee (a full disk)
        fail(parser, f"--out {out}: cannot write in it ({e.strerror or e})")
    shown = _png(records, problems, out / "trajectory.png")
    _tensorboard(records, out / "tensorboard")
    print(f"wrote {out / 'results.md'}, {out / 'metrics.json'}, {out / 'trajectory.png'} ({shown['agent']} on "
          f"problem {shown['problem_index']}, {shown['scene_type']}, success={bool(shown['success'])}) and "
          f"TensorBoard logs in {out / 'tensorboard'} (tensorboard --logdir {out / 'tensorboard'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
