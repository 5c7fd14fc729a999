"""The light import path: making a registered env imports neither OMPL nor the data generators, the split
builders or the experts (they load only in the jobs that need them)."""
import json
import subprocess
import sys

HEAVY = ("ompl", "raft_gym.data.generate", "raft_gym.data.shards", "raft_gym.data.split_build",
         "raft_gym.data.split_global", "raft_gym.data.split_classified", "raft_gym.data.split_work",
         "raft_gym.experts.global_expert", "raft_gym.experts.hybrid_expert")

SCRIPT = """
import json, sys
import gymnasium, raft_gym.envs
env = gymnasium.make(raft_gym.envs.ENV_ID, split="mini")
env.reset(seed=0)
print(json.dumps(sorted(sys.modules)))
"""


def test_making_a_registered_env_imports_no_planner_generator_or_split_builder():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300, check=True)
    loaded = set(json.loads(out.stdout.strip().splitlines()[-1]))
    assert "raft_gym.data.splits" in loaded  # the bundled split was read
    assert not [m for m in loaded if m in HEAVY or m.startswith("ompl.")]
