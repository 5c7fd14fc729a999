"""benchmarks/bench_models.py for the cpu_small preset at its smallest (3 repeats, training batch 2): every
documented row with positive timings, parameter counts and transformer FLOPs equal to hand counts from the
config (the FLOPs include the attention N² term, so the CPU SDPA registration counts), the JSON and the tables."""
import json
import math

import pytest
import torch

from agents.models import AnchorFlowModel, FlowModelConfig
from agents.models.transformer import FREQUENCY_DIM

ANCHORS = (4, 8, 16, 50)


@pytest.fixture(scope="module")
def run(bench, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "models.json"
    return bench.main(["--presets", "cpu_small", "--repeats", "3", "--train-batch", "2", "--threads", "1",
                       "--json", str(out)]), out


def transformer_flops(cfg: FlowModelConfig, batch: int, n: int) -> int:
    """Matmul FLOPs (2 per multiply-add) of one forward, two distinct flow times per sample (interior, ends)."""
    d, layers, ffn = cfg.d_model, cfg.num_layers, cfg.ffn_dim
    conditions = 2 * batch
    per_condition = 2 * (FREQUENCY_DIM * d + d * d) + layers * 2 * d * 6 * d + 2 * d * 2 * d  # time MLP, adaLN
    per_token = (2 * 7 * d + layers * (2 * d * 3 * d + 2 * d * d + 2 * 2 * d * ffn)  # input, qkv, proj, FFN
                 + (layers // 2) * 2 * 2 * d * d + 2 * d * 7)                        # long skips, output
    attention = layers * 2 * 2 * n * n * d                                          # QKᵀ and AV per sample
    return 2 * batch * cfg.feature_dim * d + conditions * per_condition + batch * (n * per_token + attention)


def transformer_parameters(cfg: FlowModelConfig) -> int:
    """Everything but the encoder: projections, positional and time embeddings, blocks, skips, final layer."""
    d, layers, ffn = cfg.d_model, cfg.num_layers, cfg.ffn_dim
    block = (3 * d * d + 3 * d) + (d * d + d) + (d * ffn + ffn + ffn * d + d) + (6 * d * d + 6 * d)
    return ((7 * d + d) + cfg.num_anchors * d + (cfg.feature_dim * d + d) + (FREQUENCY_DIM * d + d + d * d + d)
            + layers * block + (layers // 2) * (2 * d * d + d) + (2 * d * d + 2 * d) + (7 * d + 7))


def positive(timing):
    return all(math.isfinite(timing[k]) and timing[k] > 0 for k in ("wall_ms", "cpu_ms"))


def test_parameter_rows_match_hand_counts(run):
    res, _ = run
    cfg = FlowModelConfig.cpu_small()
    model = AnchorFlowModel(cfg)
    [row] = res["parameters"]
    assert row == {"preset": "cpu_small", "total": sum(p.numel() for p in model.parameters()),
                   "encoder": sum(p.numel() for p in model.encoder.parameters()),
                   "transformer": transformer_parameters(cfg)}
    assert row["encoder"] + row["transformer"] == row["total"]


def test_encoder_rows(run):
    res, _ = run
    assert [(r["preset"], r["points"], r["batch"]) for r in res["encoder"]] == [("cpu_small", 6144, 1),
                                                                                 ("cpu_small", 1536, 1)]
    for r in res["encoder"]:
        assert positive(r["fps"]) and positive(r["encode"]), r
        assert r["fps"]["wall_ms"] < r["encode"]["wall_ms"], r  # encode runs that FPS and much more


def test_transformer_flops_grow_with_n_and_match_the_hand_count(run):
    res, _ = run
    rows = res["transformer"]
    assert [(r["preset"], r["batch"], r["N"]) for r in rows] == [("cpu_small", 40, n) for n in ANCHORS]
    flops = [r["gflops"] for r in rows]
    assert all(a < b for a, b in zip(flops, flops[1:])), flops
    for r in rows:
        assert positive(r["forward"]), r
        expected = transformer_flops(FlowModelConfig.cpu_small(), r["batch"], r["N"]) / 1e9
        assert r["gflops"] == pytest.approx(expected, rel=1e-9), r


def test_train_row_and_json(run):
    res, out = run
    cfg = FlowModelConfig.cpu_small()
    [row] = res["train"]  # the paper preset trains only on CUDA, and is not selected
    assert (row["preset"], row["batch"], row["points"]) == ("cpu_small", 2,
                                                           cfg.num_robot_points + cfg.num_obstacle_points)
    assert positive(row["step"])
    assert res["threads"] == 1 and res["device"] == "cpu" and len(res["load_average"]) == 3
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))


def test_markdown_lists_every_row(bench, run):
    res, _ = run
    text = bench.markdown(res, torch.device("cpu"))
    assert f"| cpu_small | {res['parameters'][0]['total']:,} |" in text
    for n in ANCHORS:
        assert f"| cpu_small | 40 | {n} |" in text
    assert "| cpu_small | 6144 | 1 |" in text and "| cpu_small | 2 | 1536 |" in text
    assert "paper" not in text.split("\n", 1)[1]


def test_bad_arguments_rejected(bench):
    with pytest.raises(SystemExit):
        bench.main(["--presets", "huge"])
    with pytest.raises(SystemExit):
        bench.main(["--repeats", "0"])
