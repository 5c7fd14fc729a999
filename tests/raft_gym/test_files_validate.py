import json
import os

import numpy as np
import pytest

from raft_gym.files import atomic_path, write_atomic, write_json_atomic
from raft_gym.validate import (check_choice, check_fraction, check_int, check_number, check_positive,
                               check_positive_numbers, check_seed)


def test_atomic_path_publishes_on_success_and_keeps_old_content_on_error(tmp_path):
    target = tmp_path / "sub" / "a.json.gz"
    write_atomic(target, b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            assert tmp.parent == target.parent and tmp.name.endswith(".json.gz") and tmp != target
            tmp.write_bytes(b"half")
            raise RuntimeError("killed")
    assert target.read_bytes() == b"old"
    assert sorted(os.listdir(target.parent)) == ["a.json.gz"]  # no temporary left behind
    write_json_atomic(target, {"x": 1})
    assert json.loads(target.read_text()) == {"x": 1}
    with pytest.raises(ValueError):
        write_json_atomic(target, {"x": float("nan")})
    assert json.loads(target.read_text()) == {"x": 1}
    with pytest.raises(TypeError, match="str or bytes"):
        write_atomic(target, 3)


def test_validators_accept_and_normalise():
    assert check_int("n", np.int64(3), 1) == 3 and type(check_int("n", np.int64(3), 1)) is int
    assert check_number("x", np.float32(0.5), 0) == 0.5 and check_positive("x", 2) == 2.0
    assert check_fraction("f", 1.0) == 1.0 and check_fraction("f", 0, open_low=False) == 0.0
    assert check_choice("mode", "a", ("a", "b")) == "a" and check_seed(np.uint32(7)) == 7
    check_positive_numbers({"a": 1, "b": 0.5})


@pytest.mark.parametrize("call, message", [
    (lambda: check_int("n", True, 1), "n must be an int >= 1, got True"),
    (lambda: check_int("n", 0, 1, 5), "n must be an int >= 1 and <= 5, got 0"),
    (lambda: check_int("n", 2.0), "n must be an int, got 2.0"),
    (lambda: check_number("x", float("inf")), "x must be a finite number, got inf"),
    (lambda: check_number("x", -1, 0), "x must be a finite number >= 0, got -1"),
    (lambda: check_positive("x", 0), "x must be a positive number, got 0"),
    (lambda: check_positive_numbers({"a": 1, "b": "2"}), "b must be a positive number, got '2'"),
    (lambda: check_fraction("f", 0), r"f must be in \(0, 1\], got 0"),
    (lambda: check_choice("mode", 1, (True, "a")), r"mode must be one of \[True, 'a'\], got 1"),
    (lambda: check_seed(-1), "seed must be a non-negative integer, got -1"),
])
def test_validators_name_the_argument(call, message):
    with pytest.raises(ValueError, match=f"^{message}$"):
        call()


def test_path_checks_name_the_option(tmp_path):
    from raft_gym.validate import check_input_directory, check_output_directory, check_output_file

    a_file = tmp_path / "notes.txt"
    a_file.write_text("x")
    assert check_output_file("--out", tmp_path / "new" / "o.json") == tmp_path / "new" / "o.json"
    assert check_output_directory("--out", tmp_path / "d") == tmp_path / "d"
    assert check_input_directory("dir", tmp_path) == tmp_path
    for call, message in ((lambda: check_output_file("--out", tmp_path), "--out .*: is a directory, not a file"),
                          (lambda: check_output_file("--out", a_file / "o.json"), "is a file, not a directory"),
                          (lambda: check_output_directory("--root", a_file), "--root .*: is a file, not a directory"),
                          (lambda: check_input_directory("dir", tmp_path / "absent"), "dir .*: no such directory")):
        with pytest.raises(ValueError, match=message):
            call()
