"""Test doubles, tiny model configurations and checkpoints shared by the agents tests (``from helpers import …``:
pytest puts this folder, which has no __init__.py, on sys.path for its test files)."""
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import torch

from agents.models.anchor_flow import AnchorFlowModel, FlowModelConfig
from agents.checkpoint import save_checkpoint
from raft_gym.robot import JOINT_LIMITS

REPO = Path(__file__).resolve().parents[2]

# ----------------------------------------------------------------------------------- flow objectives


class TinyFlowNet(torch.nn.Module):
    """Test double with AnchorFlowModel's interface: encode (B, P, 4) -> (B, F), forward(x_t, t, feature) -> x1_hat."""

    def __init__(self, num_anchors=5, feature_dim=6, hidden=48, dropout=0.0, dtype=torch.float32, seed=0):
        super().__init__()
        torch.manual_seed(seed)
        self.cfg = type("Cfg", (), {"num_anchors": num_anchors})()
        self.enc = torch.nn.Linear(4, feature_dim, dtype=dtype)
        self.net = torch.nn.Sequential(
            torch.nn.Linear(num_anchors * 8 + feature_dim, hidden, dtype=dtype), torch.nn.Tanh(),
            torch.nn.Dropout(dropout), torch.nn.Linear(hidden, num_anchors * 7, dtype=dtype))

    def encode(self, points):
        return torch.tanh(self.enc(points)).mean(1)

    def forward(self, x_t, t, feature):
        b, n, _ = x_t.shape
        return self.net(torch.cat([x_t.reshape(b, -1), t, feature], -1)).reshape(b, n, 7)


def random_q(shape, generator, dtype=torch.float32):
    """Configurations (*shape, 7) uniform in the joint limits shrunk by 0.1 rad (drawn in float64)."""
    lim = JOINT_LIMITS
    u = torch.rand(*shape, 7, generator=generator, dtype=torch.float64)
    return (lim[:, 0] + 0.1 + u * (lim[:, 1] - lim[:, 0] - 0.2)).to(dtype)


def hand_fm(model, feature, x1, x0, t, eps=0.05):
    """Per-sample interior L_FM (B,) by an explicit loop: mean over interior anchors of ||û − u||² (summed over
    the joints)."""
    out = []
    for b in range(x1.shape[0]):
        n = x1.shape[1]
        tt = torch.ones(n, dtype=x1.dtype)
        tt[1:-1] = t[b]
        xt = x1[b].clone()
        xt[1:-1] = (1 - t[b]) * x0[b, 1:-1] + t[b] * x1[b, 1:-1]
        pred = model(xt[None], tt[None], feature[b:b + 1])[0]
        u_hat = (pred[1:-1] - xt[1:-1]) / max(1 - float(t[b]), eps)
        out.append((u_hat - (x1[b, 1:-1] - x0[b, 1:-1])).square().sum(-1).mean())
    return torch.stack(out)


def objective_config(num_anchors, dropout=0.0) -> FlowModelConfig:
    """The real network at the objectives' test size (16 robot + 16 obstacle points, :func:`labelled_points`)."""
    return FlowModelConfig(num_anchors=num_anchors, d_model=32, num_layers=3, num_heads=2, ffn_dim=64,
                           dropout=dropout, feature_dim=16, num_robot_points=16, num_obstacle_points=16,
                           sa1_centroids=16, sa1_radius=0.3, sa1_neighbours=8, sa1_mlp=(8, 8), sa2_centroids=8,
                           sa2_radius=0.6, sa2_neighbours=8, sa2_mlp=(16,), global_mlp=(32,), head_mlp=())


def labelled_points(batch):
    """(B, 32, 4) random points (seed 1, scale 0.3): 16 robot rows (label 0) then 16 obstacle rows (label 1)."""
    points = 0.3 * torch.randn(batch, 32, 4, generator=torch.Generator().manual_seed(1))
    points[..., 3] = (torch.arange(32) >= 16).float()
    return points


# ----------------------------------------------------------------------------------- tiny checkpoints


def planner_config(num_anchors) -> FlowModelConfig:
    """Tiny model for the planner, evaluate and demo tests (64 robot + 128 obstacle points)."""
    return FlowModelConfig(num_anchors=num_anchors, d_model=16, num_layers=2, num_heads=2, ffn_dim=32, dropout=0.0,
                           feature_dim=16, num_robot_points=64, num_obstacle_points=128, sa1_centroids=32,
                           sa1_radius=0.1, sa1_neighbours=8, sa1_mlp=(8,), sa2_centroids=8, sa2_radius=0.3,
                           sa2_neighbours=8, sa2_mlp=(16,), global_mlp=(32,), head_mlp=())


#: tiny model of the prefs / finetune tests (24 robot + 40 obstacle points)
TRAIN_TINY = FlowModelConfig(num_anchors=6, d_model=16, num_layers=3, num_heads=2, ffn_dim=32, dropout=0.0,
                             feature_dim=16, num_robot_points=24, num_obstacle_points=40, sa1_centroids=12,
                             sa1_radius=0.1, sa1_neighbours=6, sa1_mlp=(8,), sa2_centroids=6, sa2_radius=0.3,
                             sa2_neighbours=6, sa2_mlp=(16,), global_mlp=(16,), head_mlp=())


def save_model(path, model: AnchorFlowModel, **extra) -> Path:
    """A checkpoint of ``model`` (its config and weights) at step 0; ``extra`` entries (e.g. ``kind``) come first."""
    return save_checkpoint(path, {**extra, "model_config": model.cfg.to_dict(), "model": model.state_dict(),
                                  "step": 0})


def write_base(path, seed=0) -> AnchorFlowModel:
    """A tiny pretrain checkpoint (TRAIN_TINY) with perturbed weights (a fresh DiT init predicts x̂₁ ≡ 0: every
    sample would coincide); returns the model in eval mode."""
    model = AnchorFlowModel(TRAIN_TINY, generator=torch.Generator().manual_seed(seed))
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g))
    save_model(path, model, kind="pretrain")
    return model.eval()


# ----------------------------------------------------------------------------------- training runs


def same_state(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def scalars(run_dir) -> dict:
    """TensorBoard scalars of ``run_dir``: tag → [(step, value), …].

    TensorBoard reads a directory's event files in name order, and torch names them
    ``events.out.tfevents.<unix s>.<host>.<pid>.<writer counter>``: two writers of one test process within one
    second whose counters cross a digit (9 → 10) sort in the wrong order. The files are read through copies named
    in (second, counter) order, which is the order they were written."""
    import shutil
    import tempfile

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = sorted(Path(run_dir).glob("events.out.tfevents.*"),
                   key=lambda f: (int(f.name.split(".")[3]), int(f.name.split(".")[-1])))
    with tempfile.TemporaryDirectory() as tmp:
        for i, f in enumerate(files):
            shutil.copy(f, Path(tmp) / f"events.out.tfevents.{f.name.split('.')[3]}.ordered.{i:06d}")
        acc = EventAccumulator(tmp)
        acc.Reload()
        return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def sigkill_mid_run(module: str, config, slow_down: str, last: Path) -> None:
    """Run ``module``.main(["--config", config, "--no-progress"]) in a child interpreter (one torch thread) after
    the statements ``slow_down`` (which slow it down so that the kill lands mid-run), wait until the checkpoint
    ``last`` exists (60 s at most), let it run 0.4 s more, then SIGKILL it; fails unless the kill ended it."""
    child = "import sys, time\nimport torch\ntorch.set_num_threads(1)\n" + textwrap.dedent(slow_down) + \
        f"from {module} import main\nsys.exit(main(['--config', {str(config)!r}, '--no-progress']))\n"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_WAIT_POLICY": "PASSIVE"}
    proc = subprocess.Popen([sys.executable, "-c", child], env=env, cwd=REPO, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    while not last.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.4)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:]
