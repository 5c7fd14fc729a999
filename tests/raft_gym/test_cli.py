"""The command line: help, the demo and a quick benchmark run end to end."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from raft_gym.cli import build_parser, main

REPO = Path(__file__).resolve().parents[2]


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


# ---------------------------------------------------------------------------------------------- bad files
def _fails_in_one_line(capsys, argv, *words) -> str:
    """``main(argv)`` exits with status 2 and one stderr line naming the command and containing ``words``."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"raft-gym {argv[0]}: error: "), err
    for word in words:
        assert str(word) in err, (word, err)
    return err


def test_bad_output_paths_fail_before_the_work(tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    _fails_in_one_line(capsys, ["bench", "--quick", "--json", str(tmp_path)], "--json", tmp_path, "is a directory")
    _fails_in_one_line(capsys, ["bench", "--quick", "--json", str(a_file / "b.json")], a_file, "is a file")
    _fails_in_one_line(capsys, ["generate", "--out", str(a_file), "--num-demos", "1"], "--out", a_file,
                       "is a file, not a directory")
    _fails_in_one_line(capsys, ["make-split", "x", "--counts", "tabletop=1", "--work-dir", str(a_file)],
                       "--work-dir", a_file)
    _fails_in_one_line(capsys, ["make-split", "x", "--counts", "tabletop=1", "--root", str(a_file)], "--root", a_file)


def test_corrupt_inputs_are_named(tmp_path, capsys):
    run = tmp_path / "run"
    _fails_in_one_line(capsys, ["merge", str(run), "--out", str(tmp_path / "m.h5")], run, "no such directory")
    run.mkdir()
    _fails_in_one_line(capsys, ["merge", str(run), "--out", str(tmp_path / "m.h5")], run, "manifest.json")
    (run / "manifest.json").write_text("[1, 2")
    _fails_in_one_line(capsys, ["merge", str(run), "--out", str(tmp_path / "m.h5")], "manifest.json")
    (run / "manifest.json").write_text("{}")
    _fails_in_one_line(capsys, ["merge", str(run), "--out", str(tmp_path / "m.h5")], "manifest.json",
                       "not a raft-gym generate manifest")
    (run / "manifest.json").write_text(json.dumps({"shards": [{"index": 0, "file": "shard_00000.npz", "slots": 1}],
                                                   "settings": {}}))
    _fails_in_one_line(capsys, ["merge", str(run), "--out", str(tmp_path / "m.h5")], "1 shard(s) not finished",
                       "shard_00000.npz")
    (run / "manifest.json").write_text(json.dumps({"shards": [{"index": 0, "file": "shard_00000.npz", "slots": 1,
                                                               "status": "done"}], "settings": {}}))
    (run / "shard_00000.npz").write_bytes(b"not a zip")
    _fails_in_one_line(capsys, ["merge", str(run), "--out", str(tmp_path / "m.h5")], "shard_00000.npz",
                       "not a readable raft_gym.compact_demos shard")
    _fails_in_one_line(capsys, ["merge", str(run), "--out", str(run)], "--out", run, "is a directory")
    _fails_in_one_line(capsys, ["upgrade-shards", str(run)], "shard_00000.npz",
                       "not a readable raft_gym.compact_demos shard")
    _fails_in_one_line(capsys, ["upgrade-shards", str(tmp_path / "nope")], tmp_path / "nope", "no such directory")
    out = tmp_path / "gen"
    out.mkdir()
    (out / "shard_00000.npz").write_bytes(b"PK\x03\x04 truncated")
    _fails_in_one_line(capsys, ["generate", "--out", str(out), "--num-demos", "1", "--no-progress"],
                       "shard_00000.npz", "not a finished raft-gym generate shard")
    root = tmp_path / "root"
    root.mkdir()
    (root / "index.json").write_text("{not json")
    _fails_in_one_line(capsys, ["make-split", "x", "--counts", "tabletop=1", "--root", str(root)], "index.json",
                       "unreadable split registry")


def test_a_bad_file_prints_no_traceback(tmp_path):
    out = subprocess.run([sys.executable, "-m", "raft_gym.cli", "merge", str(tmp_path / "nope"), "--out",
                          str(tmp_path / "m.h5")], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr and out.stderr.strip().endswith("no such directory"), out.stderr


def test_export_writes_every_format_and_reads_any_back(tmp_path, capsys):
    from raft_gym.engine import resolve_split
    from raft_gym.formats import WRITE_FORMATS, read_problem_file
    from raft_gym.problems import load_problems

    mini = load_problems(resolve_split("mini"))
    for fmt in WRITE_FORMATS:
        out = tmp_path / f"mini.{fmt}"
        assert main(["export", "--split", "mini", "--format", fmt, "--out", str(out)]) == 0
        assert f"wrote {out} (60 problems, {fmt}" in capsys.readouterr().out
        back = tmp_path / f"back.{fmt}.json.gz"
        assert main(["export", "--split", str(out), "--format", "raft-gym", "--out", str(back)]) == 0
        again = read_problem_file(back)
        assert len(again) == 60
        if fmt in ("raft-gym", "robometrics-extras"):
            assert again == mini


def test_export_bad_input_is_one_line(tmp_path, capsys):
    text = tmp_path / "notes.txt"
    text.write_text("just some notes\n")
    assert main(["export", "--split", str(text), "--format", "robometrics", "--out", str(tmp_path / "o.yaml")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("raft-gym export: error:") and "notes.txt" in err and "\n" not in err
    assert not (tmp_path / "o.yaml").exists()
