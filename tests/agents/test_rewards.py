"""agents.train.rewards.RewardScorer: the env's reward in both modes (engine.reward), counted evaluations."""
import numpy as np
import pytest

from agents.train.rewards import RewardScorer
from raft_gym.engine import RULE_PENALTY, resolve_split
from raft_gym.problems import load_problems


def test_scorer_reward_follows_the_mode():
    problems = load_problems(resolve_split("mini"))[:4]
    anchors = np.stack([np.linspace(p.q_start, p.q_goal, 6) for p in problems])
    anchors[1::2, 2, 0] = 3.2  # past joint 1's limit
    plain, rule = RewardScorer(), RewardScorer(reward="rule")
    a, b = plain.score(anchors, problems), rule.score(anchors, problems)
    bad = b["joint_limit_violation"] | b["self_collision"]
    assert bad[1::2].all() and plain.evaluations == rule.evaluations == 4
    np.testing.assert_array_equal(a["reward"], a["min_clearance"].astype(np.float64))
    np.testing.assert_array_equal(b["reward"], b["min_clearance"].astype(np.float64) - RULE_PENALTY * bad)
    with pytest.raises(ValueError, match="reward must be one of"):
        RewardScorer(reward="success")
    plain.close()
    rule.close()
