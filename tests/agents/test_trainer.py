"""agents.train.trainer.Trainer with a toy method (a linear regression fed in rounds of several steps): the loop's
schedule, clipping and AdamW step against a hand loop, checkpoints only between rounds (and kept files), resume =
the uninterrupted run, a round that crosses max_steps is finished, the evaluation hook's steps, tags only under
charts/ and losses/ (anything else refused), and the refusals (changed config, other kind, non-finite values, DDP for a one-process
method)."""
from dataclasses import dataclass, field

import pytest
import torch

from agents.checkpoint import load_checkpoint
from agents.train.common import learning_rate, param_groups
from agents.train.config import DictConfig
from agents.train.trainer import Trainer
from helpers import same_state, scalars

ROUND = 3  # steps per round


@dataclass
class ToyConfig(DictConfig):
    RUNTIME_KEYS = ("log_every",)

    run_dir: str = "run"
    lr: float = 0.05
    weight_decay: float = 0.01
    betas: list = field(default_factory=lambda: [0.9, 0.999])
    schedule: str = "cosine"
    warmup_steps: int = 2
    min_lr: float = 0.005
    grad_clip: float | None = 0.5
    log_every: int = 2
    checkpoint_every: int = 4
    rounds: int = 4
    scale: float = 1.0


class ToyMethod:
    """y = x·w + noise, batch of 8 per step drawn from a generator seeded by the step; rounds of ROUND steps."""

    kind = "toy"
    distributed = False
    eval_every = 5

    def __init__(self, cfg: ToyConfig):
        self.cfg = cfg
        self.model = torch.nn.Linear(4, 1)
        torch.nn.init.zeros_(self.model.weight)
        torch.nn.init.zeros_(self.model.bias)
        self.total_steps = cfg.rounds * ROUND
        self.counters = {"round": 0}
        self.evaluated_at: list[int] = []
        self.closed = False

    def round(self, step):
        return None if self.counters["round"] >= self.cfg.rounds else self._batches(self.counters["round"])

    def _batches(self, r):
        for u in range(ROUND):
            yield batch_of(r * ROUND + u, self.cfg.scale)
        self.counters["round"] = r + 1

    def compute_loss(self, batch, step):
        x, y = batch
        pred = self.model(x)
        return {"loss_mse": (pred - y).square().mean(), "pred_mean": pred.detach().mean()}

    def step_scalars(self, out, total, grad_norm):
        return {"losses/total": total, "losses/diag/pred_mean": out["pred_mean"], "charts/grad_norm": grad_norm}

    def log_scalars(self, step, window):
        return {"charts/rounds": float(self.counters["round"])}

    def evaluate(self):
        self.evaluated_at.append(self.counters["round"])
        return {"charts/weight_norm": float(self.model.weight.detach().norm())}

    def checkpoint_state(self, step):
        return {"model_config": {}, "counters": dict(self.counters)}

    def check_resumable(self, ckpt, path):
        pass

    def restore(self, ckpt):
        self.counters.update(ckpt["counters"])

    def summary(self, step):
        return {"rounds": self.counters["round"]}

    def close(self):
        self.closed = True


def batch_of(step, scale=1.0):
    g = torch.Generator().manual_seed(step)
    x = torch.randn(8, 4, generator=g)
    return x, scale * (x @ torch.tensor([[1.0], [-2.0], [0.5], [3.0]]) + 0.1 * torch.randn(8, 1, generator=g))


def run(tmp_path, name, resume=True, max_steps=None, **kw):
    cfg = ToyConfig(run_dir=str(tmp_path / name), **kw)
    method = ToyMethod(cfg)
    return Trainer(cfg, method, resume=resume, max_steps=max_steps, desc="toy").run(), method


def test_steps_follow_a_hand_loop(tmp_path):
    summary, method = run(tmp_path, "whole")
    assert summary["step"] == 12 and summary["rounds"] == 4 and summary["resumed_from"] is None and method.closed
    cfg = ToyConfig()
    model = torch.nn.Linear(4, 1)
    torch.nn.init.zeros_(model.weight)
    torch.nn.init.zeros_(model.bias)
    opt = torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=tuple(cfg.betas))
    for step in range(12):
        for group in opt.param_groups:
            group["lr"] = learning_rate(cfg, step, 12)
        x, y = batch_of(step)
        opt.zero_grad()
        (model(x) - y).square().mean().backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
    assert same_state(model.state_dict(), load_checkpoint(tmp_path / "whole" / "last.pt")["model"])


def test_checkpoints_between_rounds_and_resume(tmp_path):
    """checkpoint_every 4 with rounds of 3 steps: last.pt at the first round end past 4 and 8 (steps 6, 9) and at
    the end (12); a run stopped by max_steps finishes its round; the resumed run equals the uninterrupted one."""
    run(tmp_path, "whole")
    first, _ = run(tmp_path, "split", max_steps=4)
    assert first["step"] == 6 and load_checkpoint(tmp_path / "split" / "last.pt")["step"] == 6
    rest, method = run(tmp_path, "split")
    assert rest["resumed_from"] == 6 and rest["step"] == 12 and method.counters == {"round": 4}
    a, b = (load_checkpoint(tmp_path / d / "last.pt") for d in ("whole", "split"))
    assert same_state(a["model"], b["model"]) and a["kind"] == "toy" and a["counters"] == {"round": 4}
    assert all(same_state(a["optimizer"]["state"][k], b["optimizer"]["state"][k]) for k in a["optimizer"]["state"])
    logs_a, logs_b = scalars(tmp_path / "whole"), scalars(tmp_path / "split")
    assert logs_a["losses/total"] == logs_b["losses/total"]
    assert [s for s, _ in logs_b["losses/total"]] == [2, 4, 6, 8, 10, 12]  # every log_every steps, once each


def test_kept_checkpoints(tmp_path):
    cfg = ToyConfig(run_dir=str(tmp_path / "kept"))
    Trainer(cfg, ToyMethod(cfg), keep_every=5).run()
    assert sorted(p.name for p in (tmp_path / "kept").glob("step_*.pt")) == ["step_0000006.pt", "step_0000012.pt"]


def test_tags_and_evaluation_hook(tmp_path):
    summary, method = run(tmp_path, "tags", log_every=5)
    logs = scalars(tmp_path / "tags")
    assert all(tag.split("/")[0] in ("charts", "losses") for tag in logs)
    assert [s for s, _ in logs["charts/weight_norm"]] == [0, 5, 10, 12]  # fresh run, every 5 steps, the last step
    assert method.evaluated_at == [0, 1, 3, 3]                              # rounds finished at those steps
    assert [s for s, _ in logs["losses/total"]] == [5, 10, 12]              # every log_every steps and the last
    assert [s for s, _ in logs["charts/rounds"]] == [0, 5, 10, 12]          # the record before the first step too
    assert logs["charts/grad_steps"] == [(5, 5.0), (10, 10.0), (12, 12.0)]   # written by the trainer
    lrs = [v for _, v in logs["charts/learning_rate"]]
    assert lrs == pytest.approx([learning_rate(ToyConfig(), s, 12) for s in (4, 9, 11)])  # the last step's
    assert summary["metrics"]["charts/weight_norm"] == logs["charts/weight_norm"][-1][1]


def test_refusals(tmp_path):
    run(tmp_path, "r", max_steps=3)
    with pytest.raises(ValueError, match="cannot resume, config keys \\['lr'\\]"):
        run(tmp_path, "r", lr=0.1)
    assert run(tmp_path, "r", log_every=3)[0]["resumed_from"] == 3        # a runtime key may change
    cfg = ToyConfig(run_dir=str(tmp_path / "r"))
    method = ToyMethod(cfg)
    method.kind = "other"
    with pytest.raises(ValueError, match="\\['kind'\\]"):
        Trainer(cfg, method).run()
    with pytest.raises(FloatingPointError, match="non-finite"):
        run(tmp_path, "nan", scale=float("inf"))
    method = ToyMethod(ToyConfig(run_dir=str(tmp_path / "tag")))
    method.evaluate = lambda: {"weight_norm": 0.0}
    with pytest.raises(ValueError, match="tag 'weight_norm' at step 0 is outside the namespace charts/, losses/"):
        Trainer(method.cfg, method).run()
    with pytest.raises(ValueError, match="one process"):
        Trainer(cfg, ToyMethod(cfg), world=2)
    with pytest.raises(ValueError, match="max_steps"):
        Trainer(cfg, ToyMethod(cfg), max_steps=-1)
