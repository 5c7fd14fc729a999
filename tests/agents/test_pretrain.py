"""agents.train.pretrain with a tiny model on a tiny synthetic dataset: resume reproduces the uninterrupted run bit
for bit (in-process and after SIGKILL of a CLI run), TensorBoard holds the fixed tags once per step, the
checkpoint loads as a model, and configs (the shipped YAML files included) are validated."""
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml

from agents.checkpoint import load_checkpoint, load_model
from agents.train.common import learning_rate
from agents.train.pretrain import TAGS, PretrainConfig, load_config, main, pretrain
from helpers import REPO, same_state, scalars, sigkill_mid_run
from raft_gym.data import DemoRecord, write_shard
from raft_gym.robot import JOINT_LIMITS, fk
from raft_gym.scene.scenes import generate_scene

LO, HI = JOINT_LIMITS[:, 0].numpy(), JOINT_LIMITS[:, 1].numpy()
TINY_MODEL = {"preset": "cpu_small", "d_model": 16, "num_layers": 3, "num_heads": 2, "ffn_dim": 32, "feature_dim": 16,
              "num_robot_points": 24, "num_obstacle_points": 40, "sa1_centroids": 12, "sa1_neighbours": 6,
              "sa1_mlp": [8], "sa2_centroids": 6, "sa2_neighbours": 6, "sa2_mlp": [8], "global_mlp": [16],
              "head_mlp": [], "num_anchors": 6}


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("demos")
    rng = np.random.default_rng(0)
    records = []
    for i in range(10):
        a, b = rng.uniform(LO * 0.8, HI * 0.8), rng.uniform(LO * 0.8, HI * 0.8)
        traj = a + np.linspace(0, 1, 50)[:, None] * (b - a)
        records.append(DemoRecord(global_solution=traj, obstacles=generate_scene("tabletop", i % 3).obstacles,
                                  scene_type="tabletop", problem_type="task_oriented", seed=i, q_start=traj[0],
                                  goal_pose=fk(torch.as_tensor(traj[-1])).numpy(), expert="rrtconnect",
                                  planning_time=0.1))
    write_shard(d / "shard_00000.h5", records)
    return d


def tiny(demo_dir, run_dir, **kw) -> PretrainConfig:
    base = dict(data=[str(demo_dir)], run_dir=str(run_dir), model=dict(TINY_MODEL), batch_size=4, epochs=None,
                max_steps=6, lr=1e-3, schedule="cosine", warmup_steps=2, min_lr=1e-4, log_every=1,
                checkpoint_every=3, device="cpu", seed=3)
    return PretrainConfig(**{**base, **kw})



def test_resume_reproduces_the_uninterrupted_run(demo_dir, tmp_path):
    whole = pretrain(tiny(demo_dir, tmp_path / "whole"))
    assert whole["step"] == 6 and whole["resumed_from"] is None and whole["num_demos"] == 10
    first = pretrain(tiny(demo_dir, tmp_path / "split"), max_steps=4)  # checkpoints at 3 and at its end, 4
    assert first["step"] == 4 and load_checkpoint(tmp_path / "split" / "last.pt")["step"] == 4
    rest = pretrain(tiny(demo_dir, tmp_path / "split"))  # everything rebuilt from the file
    assert rest["resumed_from"] == 4 and rest["step"] == 6
    a, b = (load_checkpoint(tmp_path / d / "last.pt") for d in ("whole", "split"))
    assert same_state(a["model"], b["model"])
    assert a["optimizer"]["state"].keys() == b["optimizer"]["state"].keys()
    assert all(same_state(a["optimizer"]["state"][k], b["optimizer"]["state"][k]) for k in a["optimizer"]["state"])
    assert a["metrics"] == {k: v for k, v in b["metrics"].items() if k != "charts/samples_per_s"} | \
        {k: v for k, v in a["metrics"].items() if k in ("charts/samples_per_s", "charts/data_time_fraction")}
    fresh = load_checkpoint(tmp_path / "whole" / "last.pt")
    assert not same_state(fresh["model"], {k: torch.zeros_like(v) for k, v in fresh["model"].items()})
    # a different seed trains differently (the equality above is not vacuous)
    other = pretrain(tiny(demo_dir, tmp_path / "other", seed=4), max_steps=2)
    assert other["step"] == 2 and not same_state(load_checkpoint(tmp_path / "other" / "last.pt")["model"], a["model"])


def test_tensorboard_tags_and_values(demo_dir, tmp_path):
    cfg = tiny(demo_dir, tmp_path / "tb", checkpoint_every=2)
    pretrain(cfg, max_steps=3)
    pretrain(cfg)  # resumed at 3: purge_step 4
    got = scalars(tmp_path / "tb")
    expected = set(TAGS) | {f"losses/anchor_error/{i}" for i in range(TINY_MODEL["num_anchors"])}
    assert expected <= set(got)
    for tag in expected:
        assert [s for s, _ in got[tag]] == [1, 2, 3, 4, 5, 6], tag
    total, fm, kin = (np.array([v for _, v in got[t]]) for t in ("losses/total", "losses/fm", "losses/kin"))
    np.testing.assert_allclose(total, fm + kin, rtol=1e-5)
    assert (kin > 0).all()
    lrs = [v for _, v in got["charts/learning_rate"]]
    np.testing.assert_allclose(lrs, [learning_rate(cfg, s, 6) for s in range(6)], rtol=1e-6)
    assert lrs[0] == pytest.approx(5e-4) and lrs[1] == pytest.approx(1e-3) and lrs[-1] < lrs[2]
    errors = np.array([[v for _, v in got[f"losses/anchor_error/{i}"]] for i in range(TINY_MODEL["num_anchors"])])
    np.testing.assert_allclose(errors.mean(0), fm, rtol=1e-5)  # per-anchor errors average to L_FM
    np.testing.assert_allclose([v for _, v in got["charts/epoch"]], np.arange(1, 7) / 2, rtol=1e-6)  # 10 // 4 steps


def test_data_limit_trains_on_the_first_demos(demo_dir, tmp_path):
    """data_limit N: the summary, the checkpoint's data record and the resolved config count N demos."""
    summary = pretrain(tiny(demo_dir, tmp_path / "r", data_limit=7, max_steps=2))
    assert summary["num_demos"] == 7
    assert yaml.safe_load((tmp_path / "r" / "config.yaml").read_text())["data_limit"] == 7


def test_checkpoint_loads_as_model(demo_dir, tmp_path):
    pretrain(tiny(demo_dir, tmp_path / "m", use_kin=False), max_steps=2)
    model, ckpt = load_model(tmp_path / "m" / "last.pt")
    assert not model.training and model.cfg.num_anchors == 6 and ckpt["train_config"]["use_kin"] is False
    assert same_state(model.state_dict(), ckpt["model"])
    feature = model.encode(torch.zeros(2, 64, 4))
    out = model(torch.zeros(2, 6, 7), torch.ones(2, 6), feature)
    assert out.shape == (2, 6, 7) and torch.isfinite(out).all()
    assert load_checkpoint(tmp_path / "m" / "last.pt")["metrics"]["losses/kin"] == 0.0
    with pytest.raises(ValueError, match="cannot resume, config keys \\['lr'\\]"):
        pretrain(tiny(demo_dir, tmp_path / "m", use_kin=False, lr=2e-3))
    assert pretrain(tiny(demo_dir, tmp_path / "m", use_kin=False, lr=2e-3), resume=False, max_steps=1)["step"] == 1


def test_sigkill_then_resume(demo_dir, tmp_path):
    """A CLI run killed with SIGKILL after its first checkpoint resumes to the same weights as a run never killed,
    and its TensorBoard record holds every step exactly once."""
    cfg = tiny(demo_dir, tmp_path / "killed", max_steps=10, checkpoint_every=2)
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(cfg.to_dict()))
    last = tmp_path / "killed" / "last.pt"
    sigkill_mid_run("agents.train.pretrain", config, """
        import agents.data
        batch = agents.data.DemoDataset.batch  # each batch 0.3 s slower
        agents.data.DemoDataset.batch = lambda self, *a, **k: (time.sleep(0.3), batch(self, *a, **k))[1]
    """, last)
    killed_at = load_checkpoint(last)["step"]
    assert 2 <= killed_at < 10
    assert main(["--config", str(config), "--no-progress"]) == 0
    pretrain(tiny(demo_dir, tmp_path / "never", max_steps=10, checkpoint_every=2))
    a, b = (load_checkpoint(tmp_path / d / "last.pt") for d in ("killed", "never"))
    assert a["step"] == b["step"] == 10 and same_state(a["model"], b["model"])
    assert [s for s, _ in scalars(tmp_path / "killed")["losses/total"]] == list(range(1, 11))


def test_shipped_configs():
    paper = load_config(REPO / "configs/pretrain/paper.yaml")
    assert (paper.batch_size, paper.lr, paper.epochs, paper.max_steps) == (128, 1e-4, 10, None)
    assert paper.model == {"preset": "paper", "num_anchors": 8} and paper.use_kin and paper.kin_weight == 1.0
    mc = paper.model_config()
    assert (mc.d_model, mc.num_layers, mc.num_heads, mc.ffn_dim, mc.dropout, mc.feature_dim) == (512, 5, 8, 1024, 0.2, 2048)
    assert (mc.num_robot_points, mc.num_obstacle_points) == (2048, 4096)
    for n in (4, 8, 16, 50):
        cfg = load_config(REPO / f"configs/pretrain/ablations/anchors_{n}.yaml")
        assert cfg.model_config().num_anchors == n and cfg.run_dir == f"runs/pretrain/ablations/anchors_{n}"
        assert {k: v for k, v in cfg.to_dict().items() if k not in ("model", "run_dir")} == \
            {k: v for k, v in paper.to_dict().items() if k not in ("model", "run_dir")}
    kin_off = load_config(REPO / "configs/pretrain/ablations/kin_off.yaml")
    assert kin_off.use_kin is False and kin_off.model_config() == mc
    small = load_config(REPO / "configs/pretrain/cpu_small.yaml", ["model.num_anchors=4", "lr=3e-4"])
    assert small.model["preset"] == "cpu_small" and small.model_config().num_anchors == 4 and small.lr == 3e-4
    assert small.max_steps is not None and small.run_dir == "runs/pretrain/cpu_small"
    v2 = load_config(REPO / "configs/pretrain/cpu_small_v2.yaml")  # the data-scaling point n16000_s640000
    assert (v2.data, v2.data_limit, v2.max_steps, v2.batch_size) == (["demos/v1"], 16000, 10000, 64)
    same = ("model", "lr", "schedule", "warmup_steps", "min_lr", "use_kin", "seed")
    assert all(getattr(v2, k) == getattr(load_config(REPO / "configs/pretrain/cpu_small.yaml"), k) for k in same)


def test_config_errors(tmp_path, demo_dir):
    ok = tiny(demo_dir, tmp_path / "r").to_dict()
    cases = [({"batchsize": 4}, "unknown config keys \\['batchsize'\\]"),
             ({"batch_size": "4"}, "'batch_size'"),
             ({"epochs": 2}, "exactly one of epochs / max_steps"),
             ({"expert": "oracle"}, "'expert'"),
             ({"lr": -1.0}, "'lr'"),
             ({"betas": [0.9]}, "'betas'"),
             ({"schedule": "linear"}, "'schedule'"),
             ({"model": {"preset": "huge"}}, "'model'"),
             ({"model": {**TINY_MODEL, "widht": 3}}, "unknown FlowModelConfig fields \\['widht'\\]"),
             ({"model": {**TINY_MODEL, "d_model": 15}}, "divisible"),
             ({"device": "tpu"}, "'device'"),
             ({"time_distribution": "beta"}, "'time_distribution'"),
             ({"data": []}, "'data'"),
             ({"data_limit": 0}, "'data_limit'")]
    for change, match in cases:
        with pytest.raises(ValueError, match=match):
            PretrainConfig.from_dict({**ok, **change})
    (tmp_path / "a.yaml").write_text("extends: b.yaml\nlr: 1.0e-3\n")
    (tmp_path / "b.yaml").write_text("extends: a.yaml\n")
    with pytest.raises(ValueError, match="cycle"):
        load_config(tmp_path / "a.yaml")
    with pytest.raises(ValueError, match="no such config file"):
        load_config(tmp_path / "missing.yaml")
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(ok))
    with pytest.raises(ValueError, match="key=value"):
        load_config(tmp_path / "c.yaml", ["lr"])
    assert load_config(tmp_path / "c.yaml", ["lr=1e-2", "model.d_model=32"]).model["d_model"] == 32
    assert main(["--config", str(tmp_path / "c.yaml"), "--set", "bogus=1"]) == 2


@pytest.mark.skipif(os.environ.get("RAFT_GYM_DDP_TEST") != "1",
                    reason="opt-in (RAFT_GYM_DDP_TEST=1): two torchrun ranks take 22-44 s on the shared 2-core machine")
def test_ddp_two_gloo_ranks_average_their_slices(demo_dir, tmp_path):
    """torchrun with 2 CPU ranks (gloo) equals an in-process emulation: rank r's slice of each global batch with
    rank r's seeds, gradients averaged over the ranks, one AdamW step."""
    from agents.data import BatchSchedule, DemoDataset, derive_seed
    from agents.models.anchor_flow import AnchorFlowModel
    from agents.objectives.flow_matching import FlowMatchingLoss
    from agents.train.common import param_groups

    cfg = tiny(demo_dir, tmp_path / "ddp", max_steps=2)
    config = tmp_path / "ddp.yaml"
    config.write_text(yaml.safe_dump(cfg.to_dict()))
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                             "-m", "agents.train.pretrain", "--config", str(config), "--no-progress"],
                            env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:  # a hung run: end the launcher and both ranks
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, err[-3000:]
    got = load_checkpoint(tmp_path / "ddp" / "last.pt")
    assert got["step"] == 2

    mcfg = cfg.model_config()
    ds = DemoDataset(cfg.data, mcfg.num_anchors, num_robot_points=mcfg.num_robot_points,
                     num_obstacle_points=mcfg.num_obstacle_points)
    model = AnchorFlowModel(mcfg, generator=torch.Generator().manual_seed(derive_seed(cfg.seed, 0x1417)))
    loss = FlowMatchingLoss(model, use_kin=cfg.use_kin, kin_weight=cfg.kin_weight, eps=cfg.eps)
    opt = torch.optim.AdamW(param_groups(model, cfg.weight_decay), betas=tuple(cfg.betas))
    sched = BatchSchedule(len(ds), cfg.batch_size, cfg.seed)
    model.train()
    for step in range(2):
        grads = []
        for rank in range(2):
            idx = sched.indices(step)[rank * 2:(rank + 1) * 2]
            td = ds.batch(idx, torch.Generator().manual_seed(derive_seed(cfg.seed, step, rank, 1)))
            loss.generator.manual_seed(derive_seed(cfg.seed, step, rank, 2))
            torch.manual_seed(derive_seed(cfg.seed, step, rank, 3))
            out = loss(td)
            model.zero_grad()
            (out["loss_fm"] + out["loss_kin"]).backward()
            grads.append([p.grad.clone() for p in model.parameters()])
        for p, g0, g1 in zip(model.parameters(), *grads):
            p.grad = (g0 + g1) / 2
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        for group in opt.param_groups:
            group["lr"] = learning_rate(cfg, step, 2)
        opt.step()
    for k, v in model.state_dict().items():
        torch.testing.assert_close(got["model"][k], v, rtol=1e-5, atol=1e-7, msg=k)
