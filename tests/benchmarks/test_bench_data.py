"""benchmarks/bench_data.py on a tiny DemoDataset written here (two shards of 3 and 2 demos), cpu_small only,
batches of 4 and 2: one row per preset with positive times, samples/s = batch / time, ratio = data / model rate,
--max-files reading the first shards only, the JSON and the table."""
import json
import math

import numpy as np
import pytest

from agents.models.anchor_flow import FlowModelConfig
from raft_gym.data import write_shard

from demo_data import demo_records

SMALL = ["--presets", "cpu_small", "--batch", "4", "--repeats", "1", "--model-batch", "2", "--model-repeats", "1",
         "--threads", "1"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    d = tmp_path_factory.mktemp("demos")
    rng = np.random.default_rng(0)
    write_shard(d / "shard_00000.h5", demo_records("tabletop", [1, 2, 3], rng))
    write_shard(d / "shard_00001.h5", demo_records("cubby", [4, 5], rng))
    return d


def check_row(row, num_demos):
    cfg = FlowModelConfig.cpu_small()
    assert row["preset"] == "cpu_small" and row["num_demos"] == num_demos
    assert row["num_points"] == cfg.num_robot_points + cfg.num_obstacle_points
    assert (row["batch"], row["model_batch"]) == (4, 2)
    for key in ("data_s", "data_samples_per_s", "model_step_s", "model_samples_per_s", "ratio"):
        assert math.isfinite(row[key]) and row[key] > 0, (row, key)
    assert row["data_samples_per_s"] == pytest.approx(row["batch"] / row["data_s"], rel=1e-12)
    assert row["model_samples_per_s"] == pytest.approx(row["model_batch"] / row["model_step_s"], rel=1e-12)
    assert row["ratio"] == pytest.approx(row["data_samples_per_s"] / row["model_samples_per_s"], rel=1e-12)


def test_both_shards_rows_json_and_table(bench, demos, tmp_path, capsys):
    out = tmp_path / "data.json"
    result = bench.main(["--data", str(demos), "--json", str(out), *SMALL])
    [row] = result["rows"]
    check_row(row, 5)
    assert result["threads"] == 1 and result["device"] == "cpu"
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    printed = capsys.readouterr().out
    assert "2 file(s) of " + str(demos) in printed
    assert f"| cpu_small | {row['num_points']} | 4 | {row['data_samples_per_s']:.0f} | 2 |" in printed


def test_max_files_reads_the_first_shards(bench, demos):
    [row] = bench.main(["--data", str(demos), "--max-files", "1", *SMALL])["rows"]
    check_row(row, 3)
