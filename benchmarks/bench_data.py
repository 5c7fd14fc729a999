"""Speed of the pretraining data path: samples/s of ``DemoDataset.batch`` (anchors gathered, point clouds drawn in
torch) for the point counts of both model presets, next to the model's training step on the same batch.

    .venv/bin/python benchmarks/bench_data.py [--data data/demos] [--max-files 2] [--threads 1] [--device cpu]
                                               [--json out.json]

What is measured, per preset (``FlowModelConfig.paper()``: 2048 robot + 4096 obstacle points; ``cpu_small()``):

* data: wall time of ``dataset.batch(indices, generator)`` for ``--batch`` random rows (CUDA synchronised),
  median over ``--repeats`` calls after one warm-up; samples/s = batch / median time. Loading the files is not
  timed (it happens once per run);
* model: wall time of one training step (FlowMatchingLoss forward + backward + AdamW step) of that preset's model
  on a ``--model-batch``-row batch from the same dataset (smaller on CPU: the paper-size model is slow there),
  median over ``--model-repeats`` steps after one warm-up; samples/s = model batch / median time;
* ratio = data samples/s / model samples/s: > 1 means the data path is not the bottleneck.

Only ``--max-files`` shards of ``--data`` are read (the lead's generation may still be writing the others).
Timings depend on the machine's load: the header records the platform, torch threads and device.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: idle OpenMP workers must not spin

import torch  # noqa: E402

from agents.data import DemoDataset, resolve_paths  # noqa: E402


def _timed(fn, device: torch.device, repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls after one warm-up."""
    fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_preset(name: str, paths, args, device: torch.device) -> dict:
    from agents.models.anchor_flow import AnchorFlowModel, FlowModelConfig
    from agents.objectives.flow_matching import FlowMatchingLoss

    mcfg = getattr(FlowModelConfig, name)()
    ds = DemoDataset(paths, mcfg.num_anchors, num_robot_points=mcfg.num_robot_points,
                     num_obstacle_points=mcfg.num_obstacle_points, device=device)
    gen = torch.Generator(device=device).manual_seed(0)
    pick = torch.Generator().manual_seed(1)

    def data_batch(b):
        return ds.batch(torch.randint(len(ds), (b,), generator=pick), gen)

    data_s = _timed(lambda: data_batch(args.batch), device, args.repeats)
    torch.manual_seed(0)
    model = AnchorFlowModel(mcfg).to(device).train()
    loss = FlowMatchingLoss(model).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    td = data_batch(args.model_batch)

    def train_step():
        out = loss(td)
        opt.zero_grad(set_to_none=True)
        (out["loss_fm"] + out["loss_kin"]).backward()
        opt.step()

    model_s = _timed(train_step, device, args.model_repeats)
    row = {"preset": name, "num_points": ds.num_points, "num_demos": len(ds), "batch": args.batch,
           "data_s": data_s, "data_samples_per_s": args.batch / data_s, "model_batch": args.model_batch,
           "model_step_s": model_s, "model_samples_per_s": args.model_batch / model_s}
    row["ratio"] = row["data_samples_per_s"] / row["model_samples_per_s"]
    return row


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default="data/demos")
    p.add_argument("--max-files", type=int, default=2)
    p.add_argument("--presets", nargs="+", default=["cpu_small", "paper"])
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--model-batch", type=int, default=8)
    p.add_argument("--model-repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    paths = resolve_paths(args.data)[:args.max_files]
    rows = [bench_preset(name, paths, args, device) for name in args.presets]
    print(f"# bench_data: {platform.platform()}, torch {torch.__version__}, {torch.get_num_threads()} thread(s), "
          f"device {device}, {len(paths)} file(s) of {args.data}")
    print("| preset | P | data batch | data samples/s | model batch | model step s | model samples/s | data / model |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['preset']} | {r['num_points']} | {r['batch']} | {r['data_samples_per_s']:.0f} | {r['model_batch']} "
              f"| {r['model_step_s']:.3f} | {r['model_samples_per_s']:.1f} | {r['ratio']:.1f} |")
    result = {"platform": platform.platform(), "threads": torch.get_num_threads(), "device": str(device), "rows": rows}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    return result


if __name__ == "__main__":
    main()
