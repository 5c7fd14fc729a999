"""Problem files in the formats the field uses, read by content and written by name.

=================  ==========================================  =====================================================
format             read                                        write
=================  ==========================================  =====================================================
``raft-gym``       :func:`raft_gym.problems.load_problems`     :func:`raft_gym.problems.save_problems` (``.gz``: gzip)
``robometrics``    :func:`.robometrics.read_robometrics`       :func:`.robometrics.write_robometrics`
``mpinets-json``   :func:`.mpinets_json.read_mpinets_json`     :func:`.mpinets_json.write_mpinets_json`
``mpinets-pickle`` :func:`.mpinets_pickle.read_mpinets_pickle` :func:`.mpinets_pickle.write_mpinets_pickle`
=================  ==========================================  =====================================================

:func:`read_problem_file` looks at the bytes, not the name: gzip or a JSON object with our ``format`` tag →
ours; a JSON object tagged ``mpinets-json`` → that; a pickle stream (protocol ≥ 2 header) → MπNets' pickle,
through the restricted unpickler (written opcode by opcode: nothing is ever pickled); anything else is parsed
as YAML (safe loader) and must have robometrics' layout, or it is not a problems file. Every reader raises one
ValueError line naming the file, the problem and the field.
"""
from __future__ import annotations

import gzip
import os
from pathlib import Path
from typing import Sequence

import yaml

from raft_gym.files import atomic_path
from raft_gym.formats.mpinets_json import FORMAT_NAME as MPINETS_JSON, read_mpinets_json, write_mpinets_json
from raft_gym.formats.mpinets_pickle import read_mpinets_pickle, write_mpinets_pickle
from raft_gym.formats.robometrics import GOAL_FRAMES, looks_like_robometrics, robometrics_problems, write_robometrics
from raft_gym.problems import PlanningProblem, load_problems, save_problems
from raft_gym.validate import check_choice

__all__ = ["READ_FORMATS", "WRITE_FORMATS", "detect_format", "read_problem_file", "write_problem_file"]

READ_FORMATS = ("raft-gym", "robometrics", "mpinets-json", "mpinets-pickle")
WRITE_FORMATS = ("raft-gym", "robometrics", "robometrics-extras", "mpinets-json", "mpinets-pickle")
_HEAD = 4096  # bytes looked at to tell the formats apart


def _json_format(head: bytes) -> str | None:
    text = head.lstrip()
    if not text.startswith(b"{"):
        return None
    tags = (f'"format": "{MPINETS_JSON}"'.encode(), f'"format":"{MPINETS_JSON}"'.encode())
    return MPINETS_JSON if any(tag in text for tag in tags) else "raft-gym"


def _head_format(path: Path) -> str | None:
    """The format the first bytes of ``path`` show (gzip, pickle, JSON), or None: text to parse as YAML."""
    try:
        with open(path, "rb") as f:
            head = f.read(_HEAD)
    except OSError as e:
        raise ValueError(f"{path}: cannot be read ({e.strerror or type(e).__name__})") from None
    if head[:2] == b"\x1f\x8b":
        try:
            with gzip.open(path, "rb") as f:
                head = f.read(_HEAD)
        except (OSError, EOFError) as e:
            raise ValueError(f"{path}: a gzip file that cannot be decompressed ({e})") from None
        return _json_format(head) or "raft-gym"
    if head[:1] == b"\x80" and head[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05"):
        return "mpinets-pickle"
    return _json_format(head)


def _robometrics_data(path: Path) -> dict:
    """The parsed YAML of ``path`` if it has robometrics' layout; else ValueError: not a problems file at all."""
    why = "its YAML has another layout"
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, yaml.YAMLError) as e:
        data, why = None, f"{type(e).__name__}: {' '.join(str(e).split())}"
    if not looks_like_robometrics(data):
        raise ValueError(f"{path}: not a readable problems file (not raft-gym JSON, mpinets-json, an MπNets pickle "
                         f"or robometrics YAML; {why})")
    return data


def detect_format(path: str | os.PathLike) -> str:
    """The format of the file at ``path`` (one of :data:`READ_FORMATS`), from its first bytes (text: its YAML)."""
    path = Path(path)
    fmt = _head_format(path)
    if fmt is None:
        _robometrics_data(path)
        fmt = "robometrics"
    return fmt


def read_problem_file(path: str | os.PathLike, goal_frame: str = "auto") -> list[PlanningProblem]:
    """Every problem of a problem file of any :data:`READ_FORMATS` (detected by content, the file parsed once);
    ``goal_frame`` is the frame of a robometrics file's goal poses (:data:`.robometrics.GOAL_FRAMES`)."""
    check_choice("goal_frame", goal_frame, GOAL_FRAMES)
    path = Path(path)
    fmt = _head_format(path)
    if fmt is None:
        return robometrics_problems(_robometrics_data(path), path, goal_frame)
    if fmt == MPINETS_JSON:
        return read_mpinets_json(path)
    if fmt == "mpinets-pickle":
        return read_mpinets_pickle(path)
    return load_problems(path)


def write_problem_file(path: str | os.PathLike, problems: Sequence[PlanningProblem], fmt: str = "raft-gym",
                       goal_frame: str = "panda_hand") -> Path:
    """Write ``problems`` in ``fmt`` (:data:`WRITE_FORMATS`; ``robometrics-extras`` = robometrics plus our
    region rule, seeds and info, an exact round trip), atomically. ``goal_frame`` for the robometrics ones."""
    check_choice("format", fmt, WRITE_FORMATS)
    if fmt.startswith("robometrics"):
        return write_robometrics(path, problems, goal_frame=goal_frame, extras=fmt == "robometrics-extras")
    if fmt == MPINETS_JSON:
        return write_mpinets_json(path, problems)
    if fmt == "mpinets-pickle":
        return write_mpinets_pickle(path, problems)
    with atomic_path(path) as tmp:
        save_problems(tmp, problems)
    return Path(path)
