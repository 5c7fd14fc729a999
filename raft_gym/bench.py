"""Speed of the foundation kernels, measured in one run (``raft-gym bench``, ``benchmarks/bench_foundation.py``).

Every kernel sees the same random configurations (inside the real joint limits) and, for the collision
kernels, the same random scene of 25 cuboids + 5 cylinders placed in the robot's workspace. Throughput is
configurations per second after one warm-up call; the median of ``repeats`` timed calls is reported.
"""
from __future__ import annotations

import platform
import statistics
import time
from typing import Callable

import numpy as np
import torch

from raft_gym import robot
from raft_gym.scene.primitives import Cuboid, Cylinder, Primitives


def random_configs(n: int, seed: int, dtype=torch.float32, device="cpu") -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot.JOINT_LIMITS[:, 0], robot.JOINT_LIMITS[:, 1]
    return (lo + (hi - lo) * torch.rand(n, 7, generator=g, dtype=torch.float64)).to(dtype=dtype, device=device)


def random_workspace_scene(num_cuboids: int = 25, num_cylinders: int = 5, seed: int = 0) -> list[Cuboid | Cylinder]:
    """Boxes (5–20 cm sides) and cylinders at random orientations, centred 0.35–0.9 m from the base axis
    at heights 0–1 m: about a third of random configurations collide with it."""
    rng = np.random.default_rng(seed)

    def centre():
        r, a = rng.uniform(0.35, 0.9), rng.uniform(-np.pi, np.pi)
        return [r * np.cos(a), r * np.sin(a), rng.uniform(0.0, 1.0)]

    def quat():
        q = rng.normal(size=4)
        return q / np.linalg.norm(q)

    obstacles: list[Cuboid | Cylinder] = [Cuboid(centre(), rng.uniform(0.05, 0.2, 3), quat()) for _ in range(num_cuboids)]
    obstacles += [Cylinder(centre(), rng.uniform(0.03, 0.1), rng.uniform(0.05, 0.2), quat()) for _ in range(num_cylinders)]
    return obstacles


def _throughput(fn: Callable[[], object], n_items: int, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return n_items / statistics.median(times)


def _bullet_configs_per_s(obstacles, q: torch.Tensor) -> tuple[float, float]:
    """pybullet contact check (robot meshes vs the scene) per configuration; also the collision fraction."""
    from raft_gym.sim.verifier import BulletVerifier

    qs = q.double().cpu().numpy()
    with BulletVerifier() as verifier:
        verifier.set_scene(obstacles)
        verifier.scene_collision(qs[0])
        t0 = time.perf_counter()
        hits = sum(bool(verifier.scene_collision(x)) for x in qs)
        elapsed = time.perf_counter() - t0
    return len(qs) / elapsed, hits / len(qs)


def run_benchmarks(device: str = "cpu", quick: bool = False, seed: int = 0, threads: int | None = None,
                   compare_ik: bool = False) -> dict:
    """Measure every kernel with ``threads`` torch threads (default: torch's own); returns a JSON-safe dict.

    ``compare_ik`` also times pytorch-kinematics' PseudoInverseIK on the same IK targets (tens of seconds)."""
    previous = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        return _run(device, quick, seed, compare_ik)
    finally:
        torch.set_num_threads(previous)


def _run(device: str, quick: bool, seed: int, compare_ik: bool) -> dict:
    from raft_gym.geometry.clearance import config_clearance
    from raft_gym.robot.ik import benchmark_ik

    n = 512 if quick else 4096
    repeats = 3 if quick else 7
    q = random_configs(n, seed, device=device)
    obstacles = random_workspace_scene(seed=seed)
    prims = Primitives.from_scene(obstacles, dtype=torch.float32, device=device)
    sync = torch.cuda.synchronize if str(device).startswith("cuda") else (lambda: None)

    def timed(fn):
        return lambda: (fn(), sync())

    results = {
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "torch": torch.__version__, "threads": torch.get_num_threads(), "device": str(device)},
        "batch": n,
        "fk_configs_per_s": _throughput(timed(lambda: robot.fk(q)), n, repeats),
        "jacobian_configs_per_s": _throughput(timed(lambda: robot.jacobian(q)), n, repeats),
        "link_poses_configs_per_s": _throughput(timed(lambda: robot.link_poses(q)), n, repeats),
        "clearance_configs_per_s": _throughput(timed(lambda: config_clearance(q, prims)), n, repeats),
        "num_primitives": len(obstacles),
    }
    n_bullet = 300 if quick else 2000
    bullet_rate, bullet_hits = _bullet_configs_per_s(obstacles, q[:n_bullet])
    spheres_hit = (config_clearance(q[:n_bullet], prims) < 0).float().mean().item()
    results.update({
        "bullet_configs_per_s": bullet_rate,
        "clearance_over_bullet": results["clearance_configs_per_s"] / bullet_rate,
        "bullet_collision_fraction": bullet_hits,
        "spheres_collision_fraction": spheres_hit,
    })
    ik = benchmark_ik(num_targets=32 if quick else 256, seed=seed, compare_pytorch_kinematics=compare_ik)
    results.update({f"ik_{k}": v for k, v in ik.items()})
    return results


def format_results(results: dict) -> str:
    """A Markdown table of the measurements."""
    rows = [("FK (right_gripper)", f"{results['fk_configs_per_s']:,.0f} configs/s"),
            ("all link poses", f"{results['link_poses_configs_per_s']:,.0f} configs/s"),
            ("Jacobian", f"{results['jacobian_configs_per_s']:,.0f} configs/s"),
            (f"sphere clearance vs {results['num_primitives']} primitives",
             f"{results['clearance_configs_per_s']:,.0f} configs/s"),
            ("pybullet contact check (same scene)", f"{results['bullet_configs_per_s']:,.0f} configs/s"),
            ("clearance / pybullet", f"{results['clearance_over_bullet']:.1f}×"),
            ("collision fraction spheres / pybullet",
             f"{results['spheres_collision_fraction']:.3f} / {results['bullet_collision_fraction']:.3f}")]
    rows += [(f"IK {k[3:]}", f"{v:.3f}" if isinstance(v, float) else str(v))
             for k, v in results.items() if k.startswith("ik_")]
    m = results["machine"]
    head = (f"batch {results['batch']}, device {m['device']}, torch {m['torch']}, {m['threads']} threads, "
            f"{m['processor']}")
    lines = [head, "", "| kernel | measured |", "|---|---|"] + [f"| {a} | {b} |" for a, b in rows]
    return "\n".join(lines)
