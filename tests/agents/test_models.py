"""agents.models: FPS and ball query against numpy brute force, the ragged set abstraction against the reference
padded formulation, encoder permutation invariance, adaLN-Zero identity, long skips (gradient through the skip
alone), config validation and round trip, input checks, determinism, dtype / device."""
import math

import numpy as np
import pytest
import torch

from agents.models import (AdaLNBlock, AnchorFlowModel, FlowModelConfig, LongSkipTransformer, SetAbstraction,
                           ball_pairs, ball_query, farthest_point_sample, gather_points, timestep_embedding)

TINY = FlowModelConfig(num_anchors=6, d_model=32, num_layers=5, num_heads=4, ffn_dim=48, dropout=0.0,
                       feature_dim=24, num_robot_points=48, num_obstacle_points=80, sa1_centroids=24,
                       sa1_radius=0.2, sa1_neighbours=16, sa1_mlp=(16, 16), sa2_centroids=8, sa2_radius=0.5,
                       sa2_neighbours=8, sa2_mlp=(32,), global_mlp=(32, 48), head_mlp=(32,))


def cloud(B: int, P: int, seed: int = 0, dtype=torch.float32) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xyz = torch.rand(B, P, 3, generator=g, dtype=dtype)
    label = torch.randint(0, 3, (B, P, 1), generator=g).to(dtype)
    return torch.cat([xyz, label], dim=-1)


def fps_numpy(x: np.ndarray, m: int, start: int = 0) -> list[int]:
    """Textbook FPS in float64 with exact squared distances; ties → lowest index (np.argmax)."""
    idx, dist = [start], np.full(len(x), np.inf)
    for _ in range(m - 1):
        dist = np.minimum(dist, ((x - x[idx[-1]]) ** 2).sum(-1))
        idx.append(int(np.argmax(dist)))
    return idx


def ball_numpy(x: np.ndarray, c: np.ndarray, r: float, k: int) -> np.ndarray:
    hits = np.nonzero(((x - c) ** 2).sum(-1) < r * r)[0][:k]
    out = np.full(k, hits[0] if len(hits) else 0)
    out[:len(hits)] = hits
    return out


def randomise(module: torch.nn.Module, seed: int = 0, scale: float = 0.3) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))


# ---------------------------------------------------------------- sampling and grouping

@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fps_matches_brute_force(dtype):
    xyz = cloud(3, 150, seed=1, dtype=dtype)[..., :3]
    got = farthest_point_sample(xyz, 20)
    assert got.shape == (3, 20) and got.dtype == torch.long
    for b in range(3):
        assert got[b].tolist() == fps_numpy(xyz[b].double().numpy(), 20)


def test_fps_generator_start_and_determinism():
    xyz = cloud(4, 60, seed=2)[..., :3]
    a = farthest_point_sample(xyz, 10, generator=torch.Generator().manual_seed(5))
    b = farthest_point_sample(xyz, 10, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
    for i in range(4):
        assert a[i].tolist() == fps_numpy(xyz[i].double().numpy(), 10, start=int(a[i, 0]))
    assert len(set(a[:, 0].tolist())) > 1                            # the starts are drawn, not all 0
    assert (farthest_point_sample(xyz, 10)[:, 0] == 0).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("ties", [False, True])
def test_fps_compiled_cpu_loop_equals_torch_loop(dtype, ties):
    """The CPU path (numba) and the torch path (CUDA's) give the same indices and ball masks bit for bit,
    duplicate points and grid-rounded clouds (exact ties) included."""
    from agents.models.pointnet2 import _fps_cpu, _fps_torch
    g = torch.Generator().manual_seed(7)
    for B, P, M, r in ((1, 300, 64, 0.1), (5, 120, 32, 0.3), (3, 200, 200, None)):
        xyz = torch.rand(B, P, 3, generator=g, dtype=torch.float64).to(dtype)
        if ties:
            xyz = torch.round(xyz * 8) / 8
            xyz[:, P // 2:] = xyz[:, :P - P // 2]
        far = torch.randint(P, (B, 1), generator=g)
        (a, mask_a), (b, mask_b) = _fps_cpu(xyz, far.clone(), M, r), _fps_torch(xyz, far.clone(), M, r)
        assert torch.equal(a, b)
        assert (mask_a is None and mask_b is None) or torch.equal(mask_a, mask_b)
        assert a.shape == (B, M) and (a[:, 0] == far[:, 0]).all()


def test_fps_takes_every_point_once_when_m_equals_p():
    xyz = cloud(2, 30, seed=3)[..., :3]
    idx = farthest_point_sample(xyz, 30)
    assert all(sorted(row.tolist()) == list(range(30)) for row in idx)


@pytest.mark.parametrize("k", [4, 64])
def test_ball_query_matches_brute_force(k):
    xyz = cloud(2, 120, seed=4)[..., :3]
    centroids = torch.cat([xyz[:, :10], torch.full((2, 1, 3), 5.0)], dim=1)    # last one: no hit at all
    got = ball_query(xyz, centroids, 0.25, k)
    assert got.shape == (2, 11, k)
    for b in range(2):
        for m in range(11):
            ref = ball_numpy(xyz[b].double().numpy(), centroids[b, m].double().numpy(), 0.25, k)
            assert got[b, m].tolist() == ref.tolist()
    assert (got[:, -1] == 0).all()
    row, col, rank = ball_pairs(xyz, centroids, 0.25, k)              # the same hits, unpadded
    assert torch.equal(got.view(-1, k)[row, rank], col)
    assert len(row) == sum(min(k, int((((xyz[b] - centroids[b, m]) ** 2).sum(-1) < 0.0625).sum()))
                           for b in range(2) for m in range(11))


def test_gather_points():
    values = torch.arange(2 * 5 * 3.0).view(2, 5, 3)
    idx = torch.tensor([[[4, 0]], [[1, 1]]])
    assert torch.equal(gather_points(values, idx), torch.stack([values[0, [[4, 0]]], values[1, [[1, 1]]]]))


@pytest.mark.parametrize("k", [3, 200])
def test_set_abstraction_equals_padded_reference(k):
    """The ragged segment-max layer equals the reference: padded ball query, grouped ((p − c)/r, f), MLP, max."""
    torch.manual_seed(0)
    sa = SetAbstraction(in_channels=3, num_centroids=16, radius=0.3, num_neighbours=k, mlp=(8, 12))
    points = cloud(3, 100, seed=5)
    xyz, feats = points[..., :3].contiguous(), torch.nn.functional.one_hot(points[..., 3].long(), 3).float()
    centroids, out = sa(xyz, feats)
    ref_centroids = gather_points(xyz, farthest_point_sample(xyz, 16))
    idx = ball_query(xyz, ref_centroids, 0.3, k)
    grouped = torch.cat([(gather_points(xyz, idx) - ref_centroids.unsqueeze(2)) / 0.3, gather_points(feats, idx)], -1)
    assert torch.equal(centroids, ref_centroids)
    torch.testing.assert_close(out, sa.mlp(grouped).amax(dim=2), rtol=1e-6, atol=1e-6)


# ---------------------------------------------------------------- encoder

def test_encoder_shapes_and_label_sensitivity():
    model = AnchorFlowModel(TINY, generator=torch.Generator().manual_seed(0)).eval()
    points = cloud(3, 128, seed=6)
    feature = model.encode(points)
    assert feature.shape == (3, TINY.feature_dim) and torch.isfinite(feature).all()
    relabelled = points.clone()
    relabelled[..., 3] = (relabelled[..., 3] + 1) % 3
    assert not torch.allclose(model.encode(relabelled), feature)     # the label is an input feature


def test_encoder_invariant_to_order_with_first_point_kept():
    """FPS from index 0 picks the same centroids whatever the order of the other points, and max-pooling ignores
    order, so the feature is invariant as long as no ball holds more than k points (k ≥ P here). With k < P the
    first-k rule depends on the order, and a different first point changes the FPS start: neither is invariant."""
    cfg = TINY.__class__(**{**TINY.to_dict(), "sa1_neighbours": 128, "sa2_neighbours": 24})
    model = AnchorFlowModel(cfg, generator=torch.Generator().manual_seed(1)).eval()
    points = cloud(2, 128, seed=7)
    rest = 1 + torch.randperm(127, generator=torch.Generator().manual_seed(0))
    perm = torch.cat([torch.zeros(1, dtype=torch.long), rest])
    with torch.no_grad():
        torch.testing.assert_close(model.encode(points[:, perm]), model.encode(points), rtol=1e-5, atol=1e-6)
        moved_start = model.encode(points[:, torch.roll(torch.arange(128), 1)])
    assert not torch.allclose(moved_start, model.encode(points), atol=1e-6)


# ---------------------------------------------------------------- transformer

def test_timestep_embedding_values():
    t = torch.tensor([0.0, 0.25, 1.0], dtype=torch.float64)
    emb = timestep_embedding(t, 8)
    k = np.arange(4)
    freqs = np.exp(-math.log(10000.0) * k / 4)
    ref = np.concatenate([np.cos(1000 * t.numpy()[:, None] * freqs), np.sin(1000 * t.numpy()[:, None] * freqs)], -1)
    np.testing.assert_allclose(emb.numpy(), ref, rtol=1e-12, atol=1e-12)


def test_fresh_adaln_block_is_identity():
    block = AdaLNBlock(32, 4, 64, dropout=0.2).train()
    x, c = torch.randn(3, 5, 32), torch.randn(3, 5, 32)
    assert torch.equal(block(x, c), x)                                # gates α = 0 ⇒ h + 0 (even with dropout)
    with torch.no_grad():
        block.modulation[1].bias.fill_(0.5)                          # open the gates: no longer the identity
    assert not torch.allclose(block.eval()(x, c), x)


def test_fresh_model_predicts_zero():
    model = AnchorFlowModel(TINY).eval()
    out = model(torch.randn(2, 6, 7), torch.rand(2, 6), torch.randn(2, TINY.feature_dim))
    assert torch.equal(out, torch.zeros(2, 6, 7))


def test_conditioning_is_per_anchor():
    """Changing one anchor's flow time changes the output of that anchor even without attention."""
    model = AnchorFlowModel(TINY)
    randomise(model)
    model.eval()
    x, t, f = torch.randn(1, 6, 7), torch.full((1, 6), 0.3), torch.randn(1, TINY.feature_dim)
    t2 = t.clone()
    t2[0, 2] = 0.9
    assert not torch.allclose(model(x, t, f)[0, 2], model(x, t2, f)[0, 2])


@pytest.mark.parametrize("shared", [True, False])
def test_shared_conditions_equal_per_token_conditions(shared):
    """The model computes the modulations once per distinct (sample, t); per-token conditions give the same."""
    model = AnchorFlowModel(TINY).double()                          # float64: no rounding noise to amplify
    randomise(model)
    model.eval()
    x, f = torch.randn(3, 6, 7, dtype=torch.float64), torch.randn(3, TINY.feature_dim, dtype=torch.float64)
    t = torch.rand(3, 6, dtype=torch.float64)
    if shared:                                                        # the training / sampling pattern
        t[:, 1:-1], t[:, [0, -1]] = torch.rand(3, 1), 1.0
    c, index = model.conditions(t, f)
    assert c.shape[0] == (3 * 2 if shared else 18) and index.shape == (3, 6)
    per_token = model.feature_proj(f).unsqueeze(1) + model.time_embed(t)
    h = model.input_proj(x) + model.pos_embed
    reference = model.final(model.backbone(h, per_token), per_token)
    torch.testing.assert_close(model(x, t, f), reference, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("layers,sizes", [(1, (0, 1, 0)), (2, (1, 0, 1)), (4, (2, 0, 2)), (5, (2, 1, 2))])
def test_long_skip_layout(layers, sizes):
    net = LongSkipTransformer(16, layers, 2, 32, 0.0)
    assert (len(net.shallow), len(net.middle), len(net.deep), len(net.skips)) == (*sizes, sizes[0])


@pytest.mark.parametrize("layers", [3, 4, 5])
def test_gradient_reaches_layer_one_through_the_skip(layers):
    """Zero the output of block 2 (so the main path from block 1 is cut): the output still depends on block 1's
    output, through the long skip into the last block; cutting the skip's input columns removes it."""
    torch.manual_seed(0)
    net = LongSkipTransformer(16, layers, 2, 32, 0.0).eval()
    randomise(net)
    blocks = net.blocks
    x, c = torch.randn(2, 4, 16), torch.randn(2, 4, 16)

    def grad_to_layer1():
        captured = {}

        def keep(_, __, out):
            out.retain_grad()
            captured["h1"] = out

        hooks = [blocks[0].register_forward_hook(keep), blocks[1].register_forward_hook(lambda *a: a[2] * 0)]
        net(x, c).square().sum().backward()
        for h in hooks:
            h.remove()
        return captured["h1"].grad

    assert grad_to_layer1().abs().max() > 1e-3
    with torch.no_grad():
        net.skips[-1].weight[:, 16:] = 0                             # the last deep block's skip input
    assert torch.equal(grad_to_layer1(), torch.zeros(2, 4, 16))


def test_gradients_reach_the_encoder():
    model = AnchorFlowModel(TINY)
    randomise(model.final)
    out = model(torch.randn(2, 6, 7), torch.rand(2, 6), model.encode(cloud(2, 128, seed=8)))
    out.square().sum().backward()
    assert model.encoder.sa1.mlp[0].weight.grad.abs().sum() > 0
    assert model.pos_embed.grad.abs().sum() > 0


# ---------------------------------------------------------------- config

def test_presets():
    paper = FlowModelConfig.paper()
    assert (paper.d_model, paper.num_layers, paper.num_heads, paper.ffn_dim, paper.dropout, paper.feature_dim,
            paper.num_robot_points, paper.num_obstacle_points) == (512, 5, 8, 1024, 0.2, 2048, 2048, 4096)
    assert paper == FlowModelConfig()
    small = FlowModelConfig.cpu_small()
    assert small.num_robot_points + small.num_obstacle_points == 1536 and small.num_layers == 5


@pytest.mark.parametrize("field,value", [
    ("num_anchors", 1), ("d_model", 0), ("d_model", 33.0), ("num_layers", True), ("num_heads", 5),
    ("ffn_dim", -1), ("dropout", 1.0), ("dropout", float("nan")), ("feature_dim", "8"), ("num_robot_points", 0),
    ("sa1_centroids", 1000), ("sa1_radius", 0.0), ("sa1_radius", float("inf")), ("sa1_neighbours", 0),
    ("sa1_mlp", ()), ("sa1_mlp", (8, 0)), ("sa2_centroids", 100), ("sa2_radius", -0.1), ("sa2_mlp", "64"),
    ("global_mlp", [8, 2.5]), ("head_mlp", (24,))])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field if field != "num_heads" else "num_heads"):
        FlowModelConfig(**{**TINY.to_dict(), field: value})


def test_config_round_trip(tmp_path):
    d = TINY.to_dict()
    assert FlowModelConfig.from_dict(d) == TINY
    assert all(isinstance(v, (int, float, list)) for v in d.values())
    model = AnchorFlowModel(TINY, generator=torch.Generator().manual_seed(2))
    torch.save({"model_config": d, "model": model.state_dict()}, tmp_path / "ckpt.pt")
    ckpt = torch.load(tmp_path / "ckpt.pt", weights_only=True)
    restored = AnchorFlowModel(FlowModelConfig.from_dict(ckpt["model_config"]))
    restored.load_state_dict(ckpt["model"])
    points = cloud(1, 128, seed=9)
    assert torch.equal(restored.encode(points), model.encode(points))
    assert FlowModelConfig.from_dict({"d_model": 64}).d_model == 64          # missing keys: defaults
    with pytest.raises(ValueError, match="unknown FlowModelConfig keys"):
        FlowModelConfig.from_dict({**d, "width": 3})
    with pytest.raises(ValueError, match="mapping"):
        FlowModelConfig.from_dict([("d_model", 64)])


# ---------------------------------------------------------------- model inputs, determinism, dtype, device

def test_input_validation():
    model = AnchorFlowModel(TINY)
    x, t, f = torch.randn(2, 6, 7), torch.rand(2, 6), torch.randn(2, TINY.feature_dim)
    for args, name in [((torch.randn(2, 5, 7), t, f), "x_t"), ((x, torch.rand(2, 5), f), "t"),
                       ((x, t, torch.randn(2, 3)), "feature"), ((x, t[:1], f), "t")]:
        with pytest.raises(ValueError, match=name):
            model(*args)
    bad = x.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="x_t holds NaN"):
        model(bad, t, f)
    with pytest.raises(ValueError, match=r"t must lie in \[0, 1\]"):
        model(x, t + 1, f)
    points = cloud(1, 128)
    with pytest.raises(ValueError, match="points"):
        model.encode(points[..., :3])
    with pytest.raises(ValueError, match="at least sa1_centroids"):
        model.encode(points[:, :10])
    nan_points, bad_label = points.clone(), points.clone()
    nan_points[0, 3, 1], bad_label[0, 5, 3] = float("nan"), 3.0
    with pytest.raises(ValueError, match="NaN"):
        model.encode(nan_points)
    with pytest.raises(ValueError, match="label"):
        model.encode(bad_label)
    with pytest.raises(ValueError, match="num_samples"):
        farthest_point_sample(points[..., :3], 200)
    with pytest.raises(ValueError, match="radius"):
        ball_query(points[..., :3], points[:, :2, :3], 0.0, 4)
    with pytest.raises(ValueError, match="cfg"):
        AnchorFlowModel(TINY.to_dict())


def test_same_seed_same_model_and_output():
    make = lambda s: AnchorFlowModel(TINY, generator=torch.Generator().manual_seed(s))  # noqa: E731
    a, b, c = make(3), make(3), make(4)
    for m in (a, b, c):
        randomise(m.final, seed=1)                                   # a fresh output layer is zero
        m.eval()
    points, x, t = cloud(2, 128, seed=10), torch.randn(2, 6, 7), torch.rand(2, 6)
    out = lambda m: m(x, t, m.encode(points))  # noqa: E731
    assert torch.equal(out(a), out(b))
    assert not torch.allclose(out(a), out(c))
    torch.manual_seed(7)
    d = AnchorFlowModel(TINY)
    torch.manual_seed(7)
    e = AnchorFlowModel(TINY)
    assert all(torch.equal(p, q) for p, q in zip(d.parameters(), e.parameters()))


def test_float64_model_casts_inputs():
    model = AnchorFlowModel(TINY, generator=torch.Generator().manual_seed(0)).double()
    randomise(model)
    model.eval()
    feature = model.encode(cloud(2, 128, seed=11))                   # float32 points → float64
    out = model(torch.randn(2, 6, 7), torch.rand(2, 6), feature)
    assert feature.dtype == out.dtype == torch.float64
    ref = AnchorFlowModel(TINY).eval()
    ref.load_state_dict({k: v.float() for k, v in model.state_dict().items()})
    torch.testing.assert_close(ref.encode(cloud(2, 128, seed=11)), feature.float(), rtol=1e-4, atol=1e-4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    model = AnchorFlowModel(TINY, generator=torch.Generator().manual_seed(0))
    randomise(model)
    model.eval()
    points, x, t = cloud(3, 128, seed=12), torch.randn(3, 6, 7), torch.rand(3, 6)
    cpu = model(x, t, model.encode(points))
    gpu_model = model.cuda()
    feature = gpu_model.encode(points.cuda())
    assert feature.device.type == "cuda"
    gpu = gpu_model(x.cuda(), t.cuda(), feature)
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-3, atol=1e-3)
    xyz = points[..., :3]
    assert torch.equal(farthest_point_sample(xyz.cuda(), 20).cpu(), farthest_point_sample(xyz, 20))
