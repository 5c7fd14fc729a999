"""mpinets-json: MπNets' test-set structure in plain JSON; round trip of a bundled split, one-line errors."""
import json

import numpy as np
import pytest

from raft_gym.engine import resolve_split
from raft_gym.formats.mpinets_json import mpinets_json_dict, read_mpinets_json, write_mpinets_json
from raft_gym.problems import load_problems


@pytest.fixture(scope="module")
def mini():
    return load_problems(resolve_split("mini"))


def test_round_trip_keeps_everything_mpinets_stores(mini, tmp_path):
    tree = mpinets_json_dict(mini)["problems"]
    assert set(tree) == {p.scene_type for p in mini}
    first = tree["tabletop"]["task_oriented"][0]
    assert set(first) == {"target", "q0", "target_volume", "obstacles", "target_negative_volumes"}
    back = read_mpinets_json(write_mpinets_json(tmp_path / "m.json", mini))
    order = sorted(range(len(mini)), key=lambda i: (list(tree).index(mini[i].scene_type),
                                                    list(tree[mini[i].scene_type]).index(mini[i].problem_type)))
    for i, b in zip(order, back):
        a = mini[i]
        assert (a.scene_type, a.problem_type) == (b.scene_type, b.problem_type) and b.info["source"] == "mpinets-json"
        np.testing.assert_array_equal(a.q_start, b.q_start)
        np.testing.assert_allclose(a.goal_pose, b.goal_pose, atol=1e-15)
        assert [o.__class__ for o in a.obstacles] == [o.__class__ for o in b.obstacles]
        assert np.allclose(a.target_volume.center, b.target_volume.center) and len(a.negative_volumes) == len(b.negative_volumes)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["problems"]["tabletop"]["task_oriented"][0].pop("q0"), r"\(tabletop, task_oriented, 0\): missing field\(s\) \['q0'\]"),
    (lambda d: d["problems"]["tabletop"]["task_oriented"][1].__setitem__("target", [0, 0, 0, 2, 0, 0, 0]),
     r"\(tabletop, task_oriented, 1\): target\[3:\] is not a unit quaternion"),
    (lambda d: d["problems"].__setitem__("kitchen", {}), r"scene type 'kitchen' is not one of"),
    (lambda d: d.__setitem__("format", "other"), r"not an mpinets-json file"),
])
def test_bad_input_is_one_line(mini, tmp_path, edit, message):
    data = mpinets_json_dict(mini[:5])
    edit(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=message) as e:
        read_mpinets_json(path)
    assert "\n" not in str(e.value)
