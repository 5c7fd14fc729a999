"""The command line: help, the demo and a quick benchmark run end to end."""
import json

import pytest

from raft_gym.cli import build_parser, main


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "demo" in out and "bench" in out


def test_demo_prints_tables(capsys):
    assert main(["world-demo", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    assert "distinct collision-free solutions" in out
    assert "| start → IK #0" in out and "MπNets success" in out


def test_bench_quick_writes_json(tmp_path, capsys):
    path = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--threads", "1", "--json", str(path)]) == 0
    results = json.loads(path.read_text())
    for key in ("fk_configs_per_s", "jacobian_configs_per_s", "clearance_configs_per_s", "bullet_configs_per_s",
                "ik_ms_per_target"):
        assert results[key] > 0, key
    assert results["machine"]["threads"] == 1
    # The sphere model is conservative: it never reports fewer collisions than pybullet's meshes.
    assert results["spheres_collision_fraction"] >= results["bullet_collision_fraction"]
    assert "sphere clearance vs 30 primitives" in capsys.readouterr().out
