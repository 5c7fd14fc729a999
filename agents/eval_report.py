"""Reports of ``raft-gym evaluate``'s records (:func:`agents.evaluate.evaluate`): tables, JSON and HDF5 rows.

**Summary.** :func:`summarize_records` → one :class:`~raft_gym.metrics.MetricsTable` per agent (overall, per
scene family, per problem type and per combination; rates with 95 % Wilson intervals); :func:`to_markdown`
(headline table, success and feasibility per family / type); :func:`to_json` →
``{"format": "raft_gym.evaluation", "version": 1, "split", "split_file", "num_problems", "settings",
"agents": {name: {"num_anchors", "table": MetricsTable.to_dict(), "records": [...]}}}``.

**HDF5** (``--save``, :func:`save_h5`): one row per (agent, problem): the scene in MπNets' key names
(``cuboid_centers`` / ``cuboid_dims`` (R, C, 3), ``cuboid_quaternions`` (R, C, 4) wxyz, ``cylinder_centers``
(R, Y, 3), ``cylinder_radii`` / ``cylinder_heights`` (R, Y, 1), ``cylinder_quaternions`` (R, Y, 4); float64 here,
not MπNets' float32, so a re-check sees the exact scene; zero rows are padding, zero-volume boards kept), ``q_start``
(R, 7), ``goal_pose`` (R, 7) xyz + wxyz, ``anchors`` (R, N_max, 7) zero-padded with ``num_anchors`` (R,),
``trajectory`` (R, 50, 7), ``agent`` / ``scene_type`` / ``problem_type`` / ``problem_json`` (UTF-8 strings; the
problem's JSON carries the target and negative volumes of the success rule), ``problem_index`` (R,), and
``metrics/<key>`` (R,) for every scalar of the record. File attributes: ``format`` = "raft_gym.evaluation_rows",
``version``, ``split``, ``verify``.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from raft_gym.data.hdf5_write import obstacle_columns
from raft_gym.files import atomic_path
from raft_gym.metrics import MetricsTable, summarize
from raft_gym.problems import PlanningProblem

__all__ = ["FORMAT", "VERSION", "H5_FORMAT", "summarize_records", "to_markdown", "to_json", "save_h5"]

FORMAT, VERSION = "raft_gym.evaluation", 1
H5_FORMAT = "raft_gym.evaluation_rows"


def _by_agent(records: Sequence[Mapping]) -> dict[str, list[Mapping]]:
    out: dict[str, list[Mapping]] = {}
    for r in records:
        out.setdefault(r["agent"], []).append(r)
    return out


def summarize_records(records: Sequence[Mapping]) -> dict[str, MetricsTable]:
    """agent → :func:`raft_gym.metrics.summarize` of its records by scene family and problem type."""
    if not records:
        raise ValueError("summarize_records needs at least one record")
    return {name: summarize(recs) for name, recs in _by_agent(records).items()}


def _cell(group: Mapping | None, key: str) -> str:
    if group is None or group.get(key) is None:
        return "–"
    lo, hi = group[key + "_ci95"]
    return f"{group[key]:.1f} [{lo:.1f}, {hi:.1f}]"


def _group(table: MetricsTable, field: str, value: str) -> Mapping | None:
    return next((table.groups[g] for g, sel in table.filters.items() if sel == {field: value}), None)


def to_markdown(records: Sequence[Mapping], title: str = "Evaluation") -> str:
    """Headline table (one row per agent) and success / feasibility % [95 % CI] per scene family and per
    problem type (columns in the order first seen in the records)."""
    tables = summarize_records(records)
    by_agent = _by_agent(records)
    lines = [f"# {title}", "", "## Overall", "",
             "| agent | problems | success % [95 % CI] | success (dense) % [95 % CI] | feasibility % [95 % CI] | "
             "candidates | success (robometrics) % | env collision % | self collision % | joint-limit % "
             "| position error mean (cm) | time / problem (ms) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, table in tables.items():
        g = table.groups["overall"]
        ms = 1e3 * float(np.mean([r["time"] for r in by_agent[name]]))
        lines.append(f"| {name} | {g['num_problems']} | {_cell(g, 'success_pct')} | {_cell(g, 'success_dense_pct')} | "
                     f"{_cell(g, 'feasibility_pct')} | "
                     f"{g['num_candidates']} | {g['success_robometrics_pct']:.1f} | {g['env_collision_pct']:.1f} | "
                     f"{g['self_collision_pct']:.1f} | {g['joint_limit_violation_pct']:.1f} | "
                     f"{g['position_error_mean_cm']:.2f} | {ms:.1f} |")
    columns = [(f, v) for f in ("scene_type", "problem_type")
               for v in dict.fromkeys(str(r[f]) for r in records)]
    for key, label in (("success_pct", "Success"), ("feasibility_pct", "Feasibility")):
        lines += ["", f"## {label} % [95 % CI] by scene family and problem type", "",
                  "| agent | " + " | ".join(f"{v} (n)" for _, v in columns) + " |",
                  "|---|" + "---|" * len(columns)]
        for name, table in tables.items():
            cells = []
            for f, v in columns:
                g = _group(table, f, v)
                cells.append("–" if g is None else f"{_cell(g, key)} ({g['num_problems']})")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _scalars(record: Mapping) -> dict:
    return {k: v for k, v in record.items() if k != "arrays"}


def to_json(records: Sequence[Mapping], split: str, split_file: str | os.PathLike, settings: Mapping) -> dict:
    """The JSON document of the module doc (plain Python values)."""
    tables = summarize_records(records)
    by_agent = _by_agent(records)
    return {"format": FORMAT, "version": VERSION, "split": str(split), "split_file": str(split_file),
            "num_problems": len({r["problem_index"] for r in records}), "settings": dict(settings),
            "agents": {name: {"num_anchors": int(len(by_agent[name][0]["arrays"]["anchors"])),
                              "table": table.to_dict(), "records": [_scalars(r) for r in by_agent[name]]}
                       for name, table in tables.items()}}


def _scene_columns(problems: Sequence[PlanningProblem]) -> dict[str, np.ndarray]:
    """MπNets primitive columns (R, C|Y, d) float64 of the problems' obstacles, zero-padded (width ≥ 1)."""
    return obstacle_columns([p.obstacles for p in problems], min_width=1, dtype=np.float64)


def save_h5(path: str | os.PathLike, records: Sequence[Mapping], problems: Sequence[PlanningProblem],
            attrs: Mapping | None = None) -> Path:
    """Write the rows of the module doc (``problems[record["problem_index"]]`` is each record's problem);
    atomic (:func:`raft_gym.files.atomic_path`). Returns the path."""
    import h5py

    if not records:
        raise ValueError("save_h5 needs at least one record")
    rows = [problems[r["problem_index"]] for r in records]
    n_max = max(len(r["arrays"]["anchors"]) for r in records)
    anchors = np.zeros((len(records), n_max, 7))
    for i, r in enumerate(records):
        anchors[i, :len(r["arrays"]["anchors"])] = r["arrays"]["anchors"]
    strings = h5py.string_dtype("utf-8")
    columns = {**_scene_columns(rows), "q_start": np.stack([p.q_start for p in rows]),
               "goal_pose": np.stack([p.goal_pose7 for p in rows]), "anchors": anchors,
               "num_anchors": np.array([len(r["arrays"]["anchors"]) for r in records], np.int64),
               "trajectory": np.stack([r["arrays"]["trajectory"] for r in records]),
               "problem_index": np.array([r["problem_index"] for r in records], np.int64)}
    text = {"agent": [r["agent"] for r in records], "scene_type": [p.scene_type for p in rows],
            "problem_type": [p.problem_type for p in rows],
            "problem_json": [json.dumps(p.to_dict(), allow_nan=False) for p in rows]}
    skip = set(columns) | set(text) | {"arrays"}
    metric_keys = list(dict.fromkeys(k for r in records for k in r if k not in skip))
    path = Path(path)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs.update({"format": H5_FORMAT, "version": VERSION, **(attrs or {})})
        for key, value in columns.items():
            f.create_dataset(key, data=value)
        for key, value in text.items():
            f.create_dataset(key, data=np.array(value, dtype=object), dtype=strings)
        group = f.create_group("metrics")
        for key in metric_keys:
            values = [r.get(key) for r in records]
            if all(isinstance(v, (bool, np.bool_)) for v in values):
                group.create_dataset(key, data=np.array(values, bool))
            elif all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool) for v in values):
                group.create_dataset(key, data=np.array(values, np.float64))
            else:  # keys only some rows carry (candidate counts, plan timings): NaN where absent
                group.create_dataset(key, data=np.array([np.nan if v is None else float(v) for v in values]))
    return path
