"""raft_gym.formats: every format detected by content (not by name) and written back; bad files one line."""
import shutil
from pathlib import Path

import pytest

from raft_gym.engine import resolve_split
from raft_gym.formats import READ_FORMATS, detect_format, read_problem_file, write_problem_file
from raft_gym.problems import load_problems

PICKLE = Path(__file__).with_name("data") / "mpinets_problems.pkl"


@pytest.fixture(scope="module")
def mini():
    return load_problems(resolve_split("mini"))[:12]


@pytest.mark.parametrize("fmt, name, detected", [
    ("raft-gym", "p.json", "raft-gym"), ("raft-gym", "p.json.gz", "raft-gym"), ("robometrics", "p.yaml", "robometrics"),
    ("robometrics-extras", "p.yaml", "robometrics"), ("mpinets-json", "p.json", "mpinets-json"),
    ("mpinets-pickle", "p.pkl", "mpinets-pickle")])
def test_written_files_are_detected_by_content_whatever_their_name(mini, tmp_path, fmt, name, detected):
    path = write_problem_file(tmp_path / name, mini, fmt)
    renamed = tmp_path / "no_suffix"
    shutil.copy(path, renamed)
    assert detect_format(renamed) == detected and detected in READ_FORMATS
    back = read_problem_file(renamed)
    assert len(back) == len(mini)
    if fmt in ("raft-gym", "robometrics-extras"):
        assert back == mini


def test_mpinets_pickle_is_detected(tmp_path):
    copy = tmp_path / "problems.yaml"  # a misleading name
    shutil.copy(PICKLE, copy)
    assert detect_format(copy) == "mpinets-pickle"
    assert len(read_problem_file(copy)) > 0


@pytest.mark.parametrize("content, message", [(b"", "not a readable problems file"),
                                              (b"a: [unclosed", "not a readable problems file .*YAML"),
                                              (b"\x1f\x8bnot really gzip", "cannot be decompressed"),
                                              (b"{\"format\": \"raft_gym.problems\"", "not a readable problems file")])
def test_bad_files_give_one_line(tmp_path, content, message):
    path = tmp_path / "bad"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=message) as e:
        read_problem_file(path)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="cannot be read"):
        read_problem_file(tmp_path / "missing")
    with pytest.raises(ValueError, match="format must be one of"):
        write_problem_file(tmp_path / "x", [], "pickle")
