"""FlowMatchingLoss: L_FM and L_KIN against a hand computation (loops, Jacobian by central differences of fk),
shared per-sample path, clipping with an oracle predictor, use_kin off, set_keys, detached diagnostics, seeded
generator / exact resume, bad input, and (with the real AnchorFlowModel) overfitting one batch."""
import time

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import LossModule

import agents.objectives.common as objectives_common
from agents.objectives import FlowMatchingLoss
from raft_gym.robot import JOINT_LIMITS, fk

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
F64 = torch.float64


class TinyFlowModel(torch.nn.Module):
    """A real (small) network with the AnchorFlowModel interface (encode + x1-prediction forward)."""

    def __init__(self, feature_dim=5, hidden=16, dtype=F64, seed=0):
        super().__init__()
        torch.manual_seed(seed)
        self.enc = torch.nn.Linear(4, feature_dim, dtype=dtype)
        self.net = torch.nn.Sequential(torch.nn.Linear(7 + 1 + feature_dim, hidden, dtype=dtype), torch.nn.Tanh(),
                                       torch.nn.Linear(hidden, 7, dtype=dtype))

    def encode(self, points):
        return self.enc(points).mean(1)

    def forward(self, x_t, t, feature):
        f = feature[:, None].expand(-1, x_t.shape[1], -1)
        return self.net(torch.cat([x_t, t[..., None], f], -1))


class OracleModel(torch.nn.Module):
    """Predicts the given normalised clean anchors whatever the input."""

    def __init__(self, x1):
        super().__init__()
        self.x1 = x1

    def encode(self, points):
        return points.mean(1)

    def forward(self, x_t, t, feature):
        return self.x1


def make_batch(batch=2, n=3, points=10, seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    lim = JOINT_LIMITS
    u = torch.rand(batch, n, 7, generator=g, dtype=F64)
    anchors = (lim[:, 0] + 0.2 + u * (lim[:, 1] - lim[:, 0] - 0.4)).to(dtype)
    pts = torch.randn(batch, points, 4, generator=g, dtype=dtype)
    return TensorDict(points=pts, anchors=anchors, batch_size=[batch])


def normalise_by_hand(q):
    lo, hi = JOINT_LIMITS[:, 0].to(q.dtype), JOINT_LIMITS[:, 1].to(q.dtype)
    return 2 * (q - lo) / (hi - lo) - 1


def fd_jacobian(q, h=1e-6):
    """(6, 7) from central differences of fk: v = dp/dq_j, ω = vee(dR/dq_j Rᵀ)."""
    q = q.to(F64)
    r = fk(q)[:3, :3]
    cols = []
    for j in range(7):
        d = torch.zeros(7, dtype=F64)
        d[j] = h
        tp, tm = fk(q + d), fk(q - d)
        v = (tp[:3, 3] - tm[:3, 3]) / (2 * h)
        w = (tp[:3, :3] - tm[:3, :3]) / (2 * h) @ r.T
        cols.append(torch.cat([v, torch.stack([w[2, 1], w[0, 2], w[1, 0]])]))
    return torch.stack(cols, dim=1)


def hand_losses(model, feature, anchors, x0, t, eps=0.05):
    """Per-anchor ||e||² and ||J D e||² (B, N) by explicit loops over samples and anchors."""
    batch, n, _ = anchors.shape
    x1 = normalise_by_hand(anchors)
    half = (JOINT_LIMITS[:, 1] - JOINT_LIMITS[:, 0]).to(F64) / 2
    x_t = torch.empty_like(x1)
    t_all = torch.empty(batch, n, dtype=x1.dtype)
    for b in range(batch):
        for i in range(n):
            end = i in (0, n - 1)
            t_all[b, i] = 1.0 if end else t[b]
            x_t[b, i] = x1[b, i] if end else (1 - t[b]) * x0[b, i] + t[b] * x1[b, i]
    with torch.no_grad():
        x1_hat = model(x_t, t_all, feature)
    fm, kin = torch.zeros(batch, n, dtype=F64), torch.zeros(batch, n, dtype=F64)
    for b in range(batch):
        for i in range(n):
            end = i in (0, n - 1)
            u_hat = (x1_hat[b, i] - x_t[b, i]) / max(1 - t_all[b, i].item(), eps)
            u = torch.zeros(7, dtype=x1.dtype) if end else x1[b, i] - x0[b, i]
            e = (u_hat - u).to(F64)
            fm[b, i] = (e ** 2).sum()
            kin[b, i] = ((fd_jacobian(anchors[b, i]) @ (half * e)) ** 2).sum()
    return fm, kin


def draws(seed, batch, n, dtype=F64):
    """x0 then t, in the order the loss draws them from its generator."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, n, 7, generator=g, dtype=dtype), torch.rand(batch, generator=g, dtype=dtype)


# ---------------------------------------------------------------- values

def test_forward_matches_hand_computation():
    model, td = TinyFlowModel(), make_batch(batch=2, n=3)
    loss = FlowMatchingLoss(model, kin_weight=0.7, seed=11)
    out = loss(td)
    x0, t = draws(11, 2, 3)
    fm, kin = hand_losses(model, model.encode(td["points"]).detach(), td["anchors"], x0, t)
    torch.testing.assert_close(out["loss_fm"], fm.mean(), rtol=1e-9, atol=0)
    torch.testing.assert_close(out["kin"], kin.mean(), rtol=1e-7, atol=0)  # finite-difference Jacobian
    torch.testing.assert_close(out["loss_kin"], 0.7 * kin.mean(), rtol=1e-7, atol=0)
    torch.testing.assert_close(out["anchor_error"], fm.mean(0), rtol=1e-9, atol=0)
    torch.testing.assert_close(out["t_mean"], t.mean())
    assert out.batch_size == torch.Size([]) and out["anchor_error"].shape == (3,)


def test_per_sample_losses_match_hand_computation_with_masks():
    model, td = TinyFlowModel(), make_batch(batch=2, n=4, seed=1)
    loss = FlowMatchingLoss(model)
    x1 = normalise_by_hand(td["anchors"])
    x0 = torch.randn(2, 4, 7, generator=torch.Generator().manual_seed(2), dtype=F64)
    t = torch.tensor([0.3, 0.97], dtype=F64)  # the second is clipped: 1 − t < ε
    feature = model.encode(td["points"])
    fm, kin = hand_losses(model, feature.detach(), td["anchors"], x0, t)
    torch.testing.assert_close(loss.per_sample_losses(x1=x1, x0=x0, t=t, feature=feature), fm.mean(1))
    torch.testing.assert_close(loss.per_sample_losses(x1=x1, x0=x0, t=t, points=td["points"]), fm.mean(1))
    interior = torch.tensor([False, True, True, False])
    torch.testing.assert_close(loss.per_sample_losses(x1=x1, x0=x0, t=t, feature=feature, anchor_mask=interior),
                               fm[:, 1:3].mean(1))
    per_row = torch.tensor([[True, False, False, False], [False, True, True, True]])
    torch.testing.assert_close(loss.per_sample_losses(x1=x1, x0=x0, t=t, feature=feature, anchor_mask=per_row),
                               torch.stack([fm[0, 0], fm[1, 1:].mean()]))
    with_kin = loss.per_sample_losses(x1=x1, x0=x0, t=t, feature=feature, anchor_mask=interior, kin=True)
    torch.testing.assert_close(with_kin, fm[:, 1:3].mean(1) + kin[:, 1:3].mean(1), rtol=1e-7, atol=0)


def test_forward_is_the_mean_of_per_sample_losses():
    model, td = TinyFlowModel(), make_batch(batch=3, n=5, seed=4)
    loss = FlowMatchingLoss(model, seed=9)
    out = loss(td)
    x0, t = draws(9, 3, 5)
    per = loss.per_sample_losses(x1=normalise_by_hand(td["anchors"]), x0=x0, t=t, points=td["points"])
    torch.testing.assert_close(out["loss_fm"], per.mean())


def test_oracle_predictor_has_zero_loss_until_the_clip():
    td = make_batch(batch=2, n=5, seed=3)
    x1 = normalise_by_hand(td["anchors"])
    loss = FlowMatchingLoss(OracleModel(x1), eps=0.05)
    x0 = torch.randn(2, 5, 7, generator=torch.Generator().manual_seed(0), dtype=F64)
    low = loss.per_sample_losses(x1=x1, x0=x0, t=torch.tensor([0.0, 0.9], dtype=F64), points=td["points"], kin=True)
    assert low.abs().max() < 1e-20
    t = torch.tensor([0.96, 0.99], dtype=F64)
    got = loss.per_sample_losses(x1=x1, x0=x0, t=t, points=td["points"])
    # û = (1 − t)(x1 − x0)/ε, so e = ((1 − t)/ε − 1) u on the interior and 0 at the endpoints
    ref = [(((1 - t[b]) / 0.05 - 1) ** 2 * ((x1[b, 1:-1] - x0[b, 1:-1]) ** 2).sum(-1)).sum() / 5 for b in range(2)]
    torch.testing.assert_close(got, torch.stack(ref))


def test_endpoint_error_is_supervised_towards_the_clean_endpoints():
    td = make_batch(batch=1, n=3, seed=5)
    x1 = normalise_by_hand(td["anchors"])
    shifted = x1.clone()
    shifted[:, 0] += 0.01
    loss = FlowMatchingLoss(OracleModel(shifted))
    x0 = torch.zeros_like(x1)
    got = loss.per_sample_losses(x1=x1, x0=x0, t=torch.tensor([0.5], dtype=F64), points=td["points"])
    torch.testing.assert_close(got, torch.tensor([7 * (0.01 / 0.05) ** 2 / 3], dtype=F64))


# ---------------------------------------------------------------- switches and keys

def test_use_kin_off_skips_the_jacobian(monkeypatch):
    model, td = TinyFlowModel(), make_batch()
    on = FlowMatchingLoss(model, use_kin=True, seed=1)(td)

    def no_jacobian(q):
        raise AssertionError("jacobian evaluated with use_kin=False")

    monkeypatch.setattr(objectives_common, "jacobian", no_jacobian)
    off = FlowMatchingLoss(model, use_kin=False, seed=1)(td)
    assert torch.equal(off["loss_kin"], torch.zeros((), dtype=F64)) and not off["loss_kin"].requires_grad
    assert torch.equal(off["kin"], torch.zeros((), dtype=F64))
    torch.testing.assert_close(off["loss_fm"], on["loss_fm"])
    assert on["kin"] > 0


def test_kin_weight_scales_only_loss_kin():
    model, td = TinyFlowModel(), make_batch()
    a, b = FlowMatchingLoss(model, kin_weight=1.0, seed=2)(td), FlowMatchingLoss(model, kin_weight=3.0, seed=2)(td)
    torch.testing.assert_close(b["loss_kin"], 3 * a["loss_kin"])
    torch.testing.assert_close(b["kin"], a["kin"])


def test_set_keys_remaps_inputs():
    model, td = TinyFlowModel(), make_batch()
    ref = FlowMatchingLoss(model, seed=3)(td)
    loss = FlowMatchingLoss(model, seed=3)
    loss.set_keys(points=("observation", "cloud"), anchors="expert_anchors")
    assert loss.in_keys == [("observation", "cloud"), "expert_anchors"]
    other = TensorDict({("observation", "cloud"): td["points"], "expert_anchors": td["anchors"]}, batch_size=[2])
    out = loss(other)
    torch.testing.assert_close(out["loss_fm"], ref["loss_fm"])
    with pytest.raises(KeyError, match="cloud"):
        loss(td)
    with pytest.raises(ValueError, match="not an accepted"):
        loss.set_keys(action="a")
    loss.set_keys(anchors=None)  # back to the default
    assert loss.tensor_keys.anchors == "anchors"


def test_diagnostics_are_detached_and_losses_backpropagate():
    model, td = TinyFlowModel(), make_batch()
    loss = FlowMatchingLoss(model)
    assert isinstance(loss, LossModule)
    assert {n for n, _ in loss.named_parameters()} == {"model." + n for n, _ in model.named_parameters()}
    out = loss(td)
    for key in ("fm", "kin", "anchor_error", "t_mean"):
        assert not out[key].requires_grad, key
    assert out["loss_fm"].requires_grad and out["loss_kin"].requires_grad
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())


# ---------------------------------------------------------------- randomness

def test_seeded_generator_and_exact_resume():
    model, td = TinyFlowModel(), make_batch()
    a, b = FlowMatchingLoss(model, seed=5), FlowMatchingLoss(model, seed=5)
    torch.testing.assert_close(a(td)["loss_fm"], b(td)["loss_fm"])
    state = a.generator.get_state()
    nxt = a(td)["loss_fm"]
    resumed = FlowMatchingLoss(model, seed=0)
    resumed.generator.set_state(state)
    assert torch.equal(resumed(td)["loss_fm"], nxt)
    assert not torch.equal(FlowMatchingLoss(model, seed=6)(td)["loss_fm"], nxt)
    g = torch.Generator().manual_seed(5)
    assert torch.equal(FlowMatchingLoss(model, generator=g)(td)["loss_fm"], FlowMatchingLoss(model, seed=5)(td)["loss_fm"])
    with pytest.raises(ValueError, match="generator"):
        a.set_generator(5)


def test_logit_normal_times():
    model, td = TinyFlowModel(), make_batch(batch=256, n=3, points=4)
    out = FlowMatchingLoss(model, time_distribution="logit_normal", seed=0)(td)
    # t = sigmoid(N(−0.8, 0.8²)) has mean ≈ 0.32 (numerical integral); uniform would give 0.5
    assert abs(out["t_mean"].item() - 0.32) < 0.05


# ---------------------------------------------------------------- bad input

@pytest.mark.parametrize("field, value, match", [
    ("anchors", torch.zeros(2, 3, 6, dtype=F64), "anchors"),
    ("anchors", torch.zeros(2, 7, dtype=F64), "anchors"),
    ("anchors", torch.zeros(2, 1, 7, dtype=F64), "anchors"),
    ("anchors", torch.full((2, 3, 7), float("nan"), dtype=F64), "anchors"),
    ("points", torch.zeros(2, 10, 3, dtype=F64), "points"),
    ("points", torch.full((2, 10, 4), float("nan"), dtype=F64), "points"),
    ("points", torch.zeros(3, 10, 4, dtype=F64), "points"),
])
def test_bad_input_raises_value_error_naming_it(field, value, match):
    td = make_batch()
    data = {"points": td["points"], "anchors": td["anchors"], field: value}
    with pytest.raises(ValueError, match=match):
        FlowMatchingLoss(TinyFlowModel())(TensorDict(data, batch_size=[]))


@pytest.mark.parametrize("kwargs, match", [
    (dict(time_distribution="beta"), "time_distribution"), (dict(eps=0.0), "eps"), (dict(kin_weight=-1.0), "kin_weight"),
])
def test_bad_constructor_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FlowMatchingLoss(TinyFlowModel(), **kwargs)


def test_per_sample_losses_bad_arguments():
    model, td = TinyFlowModel(), make_batch(batch=2, n=3)
    loss = FlowMatchingLoss(model)
    x1 = normalise_by_hand(td["anchors"])
    x0, t = torch.zeros_like(x1), torch.tensor([0.2, 0.4], dtype=F64)
    feature = model.encode(td["points"])
    with pytest.raises(ValueError, match="exactly one"):
        loss.per_sample_losses(x1=x1, x0=x0, t=t)
    with pytest.raises(ValueError, match="exactly one"):
        loss.per_sample_losses(x1=x1, x0=x0, t=t, feature=feature, points=td["points"])
    with pytest.raises(ValueError, match="anchor_mask"):
        loss.per_sample_losses(x1=x1, x0=x0, t=t, feature=feature, anchor_mask=torch.ones(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="anchor_mask"):
        loss.per_sample_losses(x1=x1, x0=x0, t=t, feature=feature, anchor_mask=torch.zeros(3, dtype=torch.bool))
    with pytest.raises(ValueError, match="feature"):
        loss.per_sample_losses(x1=x1, x0=x0, t=t, feature=feature[:1])
    with pytest.raises(ValueError, match="t_interior"):
        loss.per_sample_losses(x1=x1, x0=x0, t=torch.tensor([0.2, 1.2], dtype=F64), feature=feature)


@pytest.mark.parametrize("device", DEVICES)
def test_float32_and_device(device):
    model = TinyFlowModel(dtype=torch.float32).to(device)
    td = make_batch(dtype=torch.float32).to(device)
    out = FlowMatchingLoss(model, seed=1).to(device)(td)
    assert out["loss_fm"].dtype == torch.float32 and out["loss_fm"].device.type == device
    assert torch.isfinite(out["loss_kin"])
    if device == "cuda":
        cpu = FlowMatchingLoss(model.cpu(), seed=1)(td.cpu())
        torch.testing.assert_close(out["loss_fm"].cpu(), cpu["loss_fm"], rtol=1e-4, atol=0)


# ---------------------------------------------------------------- with the real network

def test_real_model_overfits_one_batch_with_fresh_noise():
    """Fixed data, fresh x0 and t every step: the expected total loss (16 held-out draws) falls ≥ 10×, the interior
    anchors' error ≥ 3× (not only the endpoints), within 200 Adam steps of a tiny AnchorFlowModel."""
    from agents.flow import sample_anchors
    from agents.models import AnchorFlowModel, FlowModelConfig

    cfg = FlowModelConfig(num_anchors=6, d_model=32, num_layers=3, num_heads=2, ffn_dim=64, dropout=0.0,
                          feature_dim=16, num_robot_points=32, num_obstacle_points=32, sa1_centroids=16,
                          sa1_radius=0.3, sa1_neighbours=8, sa1_mlp=(8, 8), sa2_centroids=8, sa2_radius=0.6,
                          sa2_neighbours=8, sa2_mlp=(16,), global_mlp=(32,), head_mlp=())
    g = torch.Generator().manual_seed(0)
    model = AnchorFlowModel(cfg, generator=g)
    td = make_batch(batch=4, n=6, points=64, dtype=torch.float32)
    td["points"][..., 3] = (torch.arange(64) >= 32).float()  # labels: robot, obstacle

    def expected():
        held_out = FlowMatchingLoss(model, seed=123)
        with torch.no_grad():
            outs = [held_out(td) for _ in range(16)]
        return (sum((o["loss_fm"] + o["loss_kin"]).item() for o in outs) / 16,
                sum(o["anchor_error"][1:-1].mean().item() for o in outs) / 16)

    loss = FlowMatchingLoss(model, seed=1)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    (total0, interior0), start = expected(), time.perf_counter()
    for _ in range(200):
        out = loss(td)
        opt.zero_grad()
        (out["loss_fm"] + out["loss_kin"]).backward()
        opt.step()
    elapsed = time.perf_counter() - start
    total1, interior1 = expected()
    assert total1 < total0 / 10, (total0, total1)
    assert interior1 < interior0 / 3, (interior0, interior1)
    assert elapsed < 30, elapsed

    model.eval()
    q_s, q_g = td["anchors"][:, 0], td["anchors"][:, -1]
    feature = model.encode(td["points"]).detach()
    a = sample_anchors(model, feature, q_s, q_g, generator=torch.Generator().manual_seed(5))
    b = sample_anchors(model, feature, q_s, q_g, generator=torch.Generator().manual_seed(5))
    assert a.shape == (4, 6, 7) and torch.equal(a, b)
    assert torch.equal(a[:, 0], q_s) and torch.equal(a[:, -1], q_g)
