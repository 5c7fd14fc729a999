"""Speed and size of the NeurRAFT network (agents.models) for the paper and cpu_small presets.

    .venv/bin/python benchmarks/bench_models.py [--threads 1] [--device cpu|cuda] [--json out.json] [--repeats 5]
                                                [--presets paper cpu_small]

What is measured (median of ``--repeats`` calls after one warm-up; wall time, and on CPU also this process's
CPU time, which is less sensitive to other jobs on a shared machine):

* parameters: total, encoder (PointNet++) and the rest (transformer, embeddings, output layer);
* encoder at batch 1 for both presets on 6144 and 1536 points (robot : obstacle = 1 : 2, a generated cubby scene
  with the robot at NEUTRAL): the first layer's farthest-point sampling alone, then the whole ``encode``;
* transformer forward (``model(x_t, t, feature)``, feature given, eval, no grad) at batch 40 = K × S = 8 × 5
  candidates, N = 8 anchors, with the flow times of training and sampling (one t per sample, 1 at the ends:
  the model computes the adaLN modulations once per distinct (sample, t));
* FLOPs (``torch.utils.flop_counter.FlopCounterMode``; the CPU SDPA kernel is registered with the standard
  attention count) and latency of that forward for N ∈ {4, 8, 16, 50} (one model per N: the positional
  embedding fixes N);
* one training step (encode + forward + MSE + backward + AdamW) at ``--train-batch`` (64) for cpu_small, and for
  the paper preset too on CUDA.

Timings depend on the machine's load: the header records platform, load average, torch threads and device.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: idle OpenMP workers must not spin

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.utils import flop_counter  # noqa: E402

from agents.models import AnchorFlowModel, FlowModelConfig, farthest_point_sample  # noqa: E402
from raft_gym.robot import NEUTRAL  # noqa: E402
from raft_gym.scene.pointcloud import observation_points  # noqa: E402
from raft_gym.scene.scenes import generate_scene  # noqa: E402

PRESETS = {"paper": FlowModelConfig.paper, "cpu_small": FlowModelConfig.cpu_small}
_CPU_SDPA = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu
if _CPU_SDPA not in flop_counter.flop_registry and _CPU_SDPA.default not in flop_counter.flop_registry:
    @flop_counter.register_flop_formula(_CPU_SDPA)
    def _cpu_sdpa_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs):
        return flop_counter.sdpa_flop_count(query_shape, key_shape, value_shape)


def timed(fn, device: torch.device, repeats: int) -> dict:
    """Median wall and CPU milliseconds of ``fn()`` over ``repeats`` calls after one warm-up."""
    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)
    fn()
    sync()
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        sync()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return {"wall_ms": 1e3 * statistics.median(wall), "cpu_ms": 1e3 * statistics.median(cpu)}


def scene_points(total: int, batch: int, device: torch.device) -> torch.Tensor:
    """(batch, total, 4) labelled clouds of generated scenes, robot at NEUTRAL, a third robot points."""
    kinds = ("cubby", "tabletop", "dresser", "merged_cubby")
    clouds = [observation_points(generate_scene(kinds[i % 4], i).obstacles, NEUTRAL, num_robot=total // 3,
                                 num_obstacle=total - total // 3, rng=i) for i in range(batch)]
    return torch.as_tensor(np.stack(clouds), device=device)


def flow_times(batch: int, n: int, generator: torch.Generator) -> torch.Tensor:
    """Per-anchor times as in training and sampling: one t per sample inside, 1 at the pinned endpoints."""
    t = torch.rand(batch, 1, generator=generator).expand(batch, n).clone()
    t[:, [0, -1]] = 1.0
    return t


def build(cfg: FlowModelConfig, device: torch.device, trained_output: bool = True) -> AnchorFlowModel:
    model = AnchorFlowModel(cfg, generator=torch.Generator().manual_seed(0)).to(device)
    if trained_output:  # a fresh output layer is zero; give the backward pass a real path
        torch.nn.init.normal_(model.final.linear.weight, std=0.02)
    return model


def parameter_rows(presets: dict = PRESETS) -> list[dict]:
    rows = []
    for name, make in presets.items():
        with torch.device("meta"):
            model = AnchorFlowModel(make())
        total = sum(p.numel() for p in model.parameters())
        encoder = sum(p.numel() for p in model.encoder.parameters())
        rows.append({"preset": name, "total": total, "encoder": encoder, "transformer": total - encoder})
    return rows


def encoder_rows(device, repeats, presets: dict = PRESETS) -> list[dict]:
    rows = []
    for total in (6144, 1536):
        points = scene_points(total, 1, device)
        for name, make in presets.items():
            model = build(make(), device).eval()
            with torch.no_grad():
                fps = timed(lambda: farthest_point_sample(points[..., :3], model.cfg.sa1_centroids), device, repeats)
                enc = timed(lambda: model.encode(points), device, repeats)
            rows.append({"preset": name, "points": total, "batch": 1, "fps": fps, "encode": enc})
    return rows


def transformer_rows(device, repeats, batch: int = 40, presets: dict = PRESETS) -> list[dict]:
    rows = []
    for name, make in presets.items():
        for n in (4, 8, 16, 50):
            cfg = dataclasses.replace(make(), num_anchors=n)
            model = build(cfg, device).eval()
            g = torch.Generator().manual_seed(n)
            x = torch.randn(batch, n, 7, generator=g).to(device)
            t = flow_times(batch, n, g).to(device)
            feature = torch.randn(batch, cfg.feature_dim, generator=g).to(device)
            with torch.no_grad():
                with flop_counter.FlopCounterMode(display=False) as counter:
                    model(x, t, feature)
                latency = timed(lambda: model(x, t, feature), device, repeats)
            rows.append({"preset": name, "batch": batch, "N": n, "gflops": counter.get_total_flops() / 1e9,
                         "forward": latency})
    return rows


def train_rows(device, repeats, batch: int, presets: dict = PRESETS) -> list[dict]:
    rows = []
    for name, make in presets.items():
        if name == "paper" and device.type != "cuda":
            continue
        cfg = make()
        model = build(cfg, device).train()
        points = scene_points(cfg.num_robot_points + cfg.num_obstacle_points, batch, device)
        g = torch.Generator().manual_seed(1)
        x = torch.randn(batch, cfg.num_anchors, 7, generator=g).to(device)
        t = flow_times(batch, cfg.num_anchors, g).to(device)
        target = torch.randn(batch, cfg.num_anchors, 7, generator=g).to(device)
        optimiser = torch.optim.AdamW(model.parameters(), lr=1e-4)

        def step():
            loss = (model(x, t, model.encode(points)) - target).square().mean()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
        rows.append({"preset": name, "batch": batch, "points": points.shape[1], "step": timed(step, device, repeats)})
    return rows


def ms(d: dict, device) -> str:
    return f"{d['wall_ms']:.1f}" + ("" if device.type == "cuda" else f" ({d['cpu_ms']:.1f})")


def markdown(res: dict, device) -> str:
    unit = "wall ms" + ("" if device.type == "cuda" else " (CPU ms)")
    out = [f"# agents.models on {res['platform']} — torch {res['torch']}, {res['threads']} thread(s), "
           f"device {res['device']}, load average {res['load_average']}", "",
           "| preset | parameters | encoder | transformer + embeddings |", "|---|---:|---:|---:|"]
    out += [f"| {r['preset']} | {r['total']:,} | {r['encoder']:,} | {r['transformer']:,} |" for r in res["parameters"]]
    out += ["", f"| preset | points | batch | FPS of SA1, {unit} | encode, {unit} |", "|---|---:|---:|---:|---:|"]
    out += [f"| {r['preset']} | {r['points']} | {r['batch']} | {ms(r['fps'], device)} | {ms(r['encode'], device)} |"
            for r in res["encoder"]]
    out += ["", f"| preset | batch | N | GFLOPs | forward, {unit} |", "|---|---:|---:|---:|---:|"]
    out += [f"| {r['preset']} | {r['batch']} | {r['N']} | {r['gflops']:.3f} | {ms(r['forward'], device)} |"
            for r in res["transformer"]]
    out += ["", f"| preset | batch | points | train step (encode + forward + backward + AdamW), {unit} |",
            "|---|---:|---:|---:|"]
    out += [f"| {r['preset']} | {r['batch']} | {r['points']} | {ms(r['step'], device)} |" for r in res["train"]]
    return "\n".join(out)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per measurement (median)")
    ap.add_argument("--train-batch", type=int, default=64, help="batch of the training-step row")
    ap.add_argument("--presets", nargs="+", choices=tuple(PRESETS), default=list(PRESETS),
                    help="model presets to measure (default both)")
    ap.add_argument("--json", help="also write the results to this JSON file")
    args = ap.parse_args(argv)
    if args.threads < 1 or args.repeats < 1 or args.train_batch < 1:
        ap.error("--threads, --repeats and --train-batch must be positive")
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    presets = {name: PRESETS[name] for name in args.presets}
    res = {"platform": platform.platform(), "torch": torch.__version__, "threads": args.threads,
           "device": str(device) if device.type == "cpu" else torch.cuda.get_device_name(device),
           "load_average": [round(x, 2) for x in os.getloadavg()],
           "parameters": parameter_rows(presets), "encoder": encoder_rows(device, args.repeats, presets),
           "transformer": transformer_rows(device, args.repeats, presets=presets),
           "train": train_rows(device, args.repeats, args.train_batch, presets)}
    print(markdown(res, device))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return res


if __name__ == "__main__":
    main()
