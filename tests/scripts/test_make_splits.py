"""scripts/make_splits.py: ``all`` builds every recipe, each mini before its full split (so the full build
reuses the mini's logged slots) except global_solvable_mini, which is cut from global_solvable's log."""
from raft_gym.data.splits import RECIPES


def test_all_builds_every_recipe_in_order(script, monkeypatch):
    assert sorted(script.BUILD_ORDER) == sorted(RECIPES)
    order = list(script.BUILD_ORDER)
    for name in ("both_solvable", "hybrid_solvable"):
        assert order.index(f"{name}_mini") < order.index(name)
    calls = []
    monkeypatch.setattr(script, "main", lambda argv: calls.append(argv) or 0)
    assert script.run(["all", "--workers", "3", "--work-dir", "/tmp/w"]) == 0
    assert [c[1] for c in calls] == order
    assert all(c[0] == "make-split" and c[2:] == ["--workers", "3", "--work-dir", "/tmp/w"] for c in calls)
    calls.clear()
    monkeypatch.setattr(script, "main", lambda argv: calls.append(argv) or 5)  # a failed build stops the rest
    assert script.run(["all"]) == 5 and len(calls) == 1
