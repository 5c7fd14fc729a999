"""benchmarks/bench_expert_tail.py on a few problems: the tail counts are consistent (monotone in the cut, solved ≤
problems, one row a problem) and written as JSON; the self-band probe counts what the checker vouched for,
restores the verifier, and finds no high-detail self contact there; bad arguments are one line."""
import json

import numpy as np
import pytest

from raft_gym.sim import BulletVerifier


def test_tail_counts(bench, tmp_path):
    out = tmp_path / "tail.json"
    result = bench.main(["tail", "--family", "tabletop", "--problems", "3", "--time-limit", "2", "--json", str(out)])
    within = list(result["solved_within"].values())
    assert within == sorted(within) and within[-1] == result["solved"] <= result["problems"] == len(result["rows"])
    assert result["solved"] + result["unsolved"] == result["problems"] >= 1
    cpu = [r["cpu_s"] for r in result["rows"] if r["solved"]]
    assert result["solved_within"]["0.25"] == int((np.array(cpu) <= 0.25).sum())
    assert json.loads(out.read_text())["rows"] == result["rows"]


def test_self_band_counts(bench):
    plain = BulletVerifier.generator_valid
    result = bench.main(["self-band", "--problems", "2"])
    assert BulletVerifier.generator_valid is plain
    assert 0 < result["self_far"] <= result["configurations"]
    assert result["self_far_high_detail_self_contact"] == 0


@pytest.mark.parametrize("argv, message", [(["tail", "--problems", "0"], "problems"),
                                           (["tail", "--family", "kitchen"], "family"),
                                           (["tail", "--time-limit", "-1"], "time_limit")])
def test_bad_arguments(bench, argv, message, capsys):
    with pytest.raises(SystemExit):
        bench.main(argv)
    assert message in capsys.readouterr().err
