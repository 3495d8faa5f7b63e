"""Grid parsing, expansion, hashes, metrics readers and summary tables of `evproc sweep` (pure parts)."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import pytest

from evproc.errors import InputError
from evproc.sweep import (
    FileHasher,
    apply_overrides,
    columns,
    expand,
    metrics_compensate,
    metrics_json,
    metrics_plan,
    options_argv,
    parse_grid,
    same_results,
    summary_markdown,
    summary_tables,
    swept_columns,
    task_hash,
    task_row,
)


def _grid(tmp_path: Path, **data):
    return parse_grid({"stage": "compensate", **data}, tmp_path, tmp_path / "cache")


def test_expansion_is_the_product_in_grid_order(tmp_path):
    (tmp_path / "a.mcap").write_bytes(b"a")
    (tmp_path / "b.mcap").write_bytes(b"b")
    g = _grid(tmp_path, logs=["*.mcap"], options={"methods": ["none", "linear"], "window_ms": [5.0, 10.0, 20.0],
                                                   "static-only": True},
              config={"compensation.eta": [1.0, 1.1]})
    tasks = expand(g)
    assert len(tasks) == 2 * 2 * 3 * 2
    assert [Path(t.log.path).name for t in tasks[:12]] == ["a.mcap"] * 12  # logs outermost
    t = tasks[1]
    assert t.options == {"methods": "none", "window-ms": 5.0, "static-only": True}  # underscores → dashes
    assert t.config_overrides == {"compensation.eta": 1.1}
    assert "eta: 1.1" in t.config_yaml
    assert t.argv() == ["--methods", "none", "--window-ms", "5.0", "--static-only"]


def test_options_argv_flags_lists_and_omitted_values():
    assert options_argv({"a": True, "b": False, "c": None, "d": [1, 2], "e": 0.1, "f": "x"}) == \
        ["--a", "--d", "1,2", "--e", "0.1", "--f", "x"]


def test_a_value_listed_twice_runs_once(tmp_path):
    (tmp_path / "a.mcap").write_bytes(b"a")
    g = _grid(tmp_path, logs=["a.mcap", "a.mcap"], options={"window-ms": [5.0, 5.0, 10.0]})
    assert len(expand(g)) == 2


def test_grid_errors_name_the_problem(tmp_path):
    with pytest.raises(InputError, match="stage"):
        parse_grid({"stage": "nope", "logs": ["x"]}, tmp_path, tmp_path)
    with pytest.raises(InputError, match="unknown key"):
        _grid(tmp_path, logs=["x"], option={})
    with pytest.raises(InputError, match="matches no file"):
        _grid(tmp_path, logs=["*.bag"])
    with pytest.raises(InputError, match="needs logs"):
        _grid(tmp_path, options={"methods": "none"})
    with pytest.raises(InputError, match="set by the sweep"):
        _grid(tmp_path, logs=["x"], options={"out": "y"})
    with pytest.raises(InputError, match="unknown key 'compensation.etta'"):
        _grid(tmp_path, logs=["x"], config={"compensation.etta": 1.0})
    with pytest.raises(InputError, match="expected a number"):
        _grid(tmp_path, logs=["x"], config={"compensation.eta": ["high"]})
    with pytest.raises(InputError, match="duration_s"):
        _grid(tmp_path, simulate={"scenarios": ["ball"], "duration_s": -1})
    # a missing literal path is not a grid error: its tasks fail, the others run
    g = _grid(tmp_path, logs=["missing.mcap"])
    assert g.logs[0].path == str((tmp_path / "missing.mcap").resolve())


def test_plan_needs_no_log_and_list_valued_config_fields_are_wrapped(tmp_path):
    g = parse_grid({"stage": "plan", "options": {"scenario": ["head-on", "corridor"], "seeds": 1}}, tmp_path, tmp_path)
    tasks = expand(g)
    assert [t.log for t in tasks] == [None, None] and [t.options["scenario"] for t in tasks] == ["head-on", "corridor"]
    g = _grid(tmp_path, logs=["x"], config={"compensation.methods": [["none", "linear"]]})
    (t,) = expand(g)
    assert apply_overrides(t.config_overrides).compensation.methods == ("none", "linear")


def test_simulated_logs_are_named_and_hashed_by_what_generates_them(tmp_path):
    g = _grid(tmp_path, simulate={"scenarios": ["ball", "static"], "seeds": [1, 2], "duration_s": 0.5},
              options={"methods": ["none", "linear"]})
    assert len(g.logs) == 4 and len(expand(g)) == 8
    names = [Path(s.path).name for s in g.logs]
    assert names[0].startswith("ball_s1_0.5s_") and names[-1].startswith("static_s2_0.5s_")
    assert len({s.sim_hash for s in g.logs}) == 4
    same = _grid(tmp_path, simulate={"scenarios": ["ball"], "seeds": [1], "duration_s": 0.5})
    assert same.logs[0].sim_hash == g.logs[0].sim_hash
    other = _grid(tmp_path, simulate={"scenarios": ["ball"], "seeds": [1], "duration_s": 0.5},
                  config={"sim.noise_rate_hz": [0.5]})
    assert other.logs[0].sim_hash != g.logs[0].sim_hash  # a sim parameter changes the log


def test_sim_overrides_pair_each_task_with_its_own_log(tmp_path):
    g = _grid(tmp_path, simulate={"scenarios": ["ball"], "seeds": [1]}, config={"sim.noise_rate_hz": [0.1, 0.5]})
    tasks = expand(g)
    assert len(g.logs) == 2 and len(tasks) == 2
    assert {t.log.sim_hash for t in tasks} == {s.sim_hash for s in g.logs}
    assert tasks[0].log.sim_hash != tasks[1].log.sim_hash


def test_task_hash_changes_with_log_options_and_config_only(tmp_path):
    (tmp_path / "a.mcap").write_bytes(b"a")
    g = _grid(tmp_path, logs=["a.mcap"], options={"window-ms": [5.0, 10.0]}, config={"compensation.eta": [1.0, 1.1]})
    tasks = expand(g)
    hashes = {task_hash(t, "h") for t in tasks}
    assert len(hashes) == 4
    assert task_hash(tasks[0], "h") == task_hash(expand(g)[0], "h")  # deterministic
    assert task_hash(tasks[0], "h") != task_hash(tasks[0], "other log")
    assert len(task_hash(tasks[0], "h")) == 16


def test_file_hasher_is_the_sha256_of_the_bytes_and_caches(tmp_path):
    data = bytes(range(256)) * 5000
    f = tmp_path / "log.mcap"
    f.write_bytes(data)
    hasher = FileHasher(chunk_bytes=1000)
    assert hasher(f) == hashlib.sha256(data).hexdigest()
    assert len(hasher._cache) == 1 and hasher(f) == hasher(str(f)) and len(hasher._cache) == 1
    f.write_bytes(data + b"x")  # size (and mtime) changed: hashed again
    assert hasher(f) == hashlib.sha256(data + b"x").hexdigest()
    d = tmp_path / "bag"
    d.mkdir()
    (d / "metadata.yaml").write_text("m")
    (d / "bag_0.mcap").write_bytes(b"0123")
    expected = hashlib.sha256(b"bag_0.mcap\0" + b"0123" + b"metadata.yaml\0" + b"m").hexdigest()
    assert hasher(d) == expected
    with pytest.raises(InputError, match="no such file"):
        hasher(tmp_path / "none.mcap")


def test_metrics_readers(tmp_path):
    (tmp_path / "density_table.csv").write_text(
        "segment,windows,none,linear,gain_none_pct\nspin,4,1.5,2.0,-25\nall,7,1.25,1.5,-16.6666667\n")
    assert metrics_compensate(tmp_path) == {"windows": 7, "density_none": 1.25, "density_linear": 1.5,
                                            "gain_none_pct": -16.6666667}
    (tmp_path / "metrics.csv").write_text(
        "planner,scenario,seed,success,collision,min_clearance_m,path_length_m,max_jerk,time_to_goal_s\n"
        "apf,head-on,0,False,True,-0.01,5.0,1,\n"
        "apf,head-on,1,True,False,0.5,21.0,1,9.0\n")
    m = metrics_plan(tmp_path)
    assert m["runs"] == 2 and m["success_rate"] == 0.5 and m["collision_rate"] == 0.5
    assert m["min_clearance_m"] == -0.01 and m["mean_clearance_m"] == pytest.approx(0.245)
    assert m["time_to_goal_s"] == 9.0 and m["path_length_m"] == 13.0  # NaN time (no goal) left out
    assert metrics_json(tmp_path) == {}  # detect on a log without ground truth writes none
    (tmp_path / "metrics.json").write_text(json.dumps({"event": {"recall": 0.5, "n": 3}, "ok": True,
                                                       "notes": ["x"], "first_detection_range_m": None}))
    assert metrics_json(tmp_path) == {"event.recall": 0.5, "event.n": 3, "ok": 1, "first_detection_range_m": None}


def _rows():
    return [
        {"task": "a", "log": "x", "sim_scenario": "", "eta": 1.0, "density": 2.0, "status": "ok"},
        {"task": "b", "log": "x", "sim_scenario": "", "eta": 1.1, "density": 4.0, "status": "ok"},
        {"task": "c", "log": "y", "sim_scenario": "", "eta": 1.0, "density": 6.0, "status": "cached"},
        {"task": "d", "log": "y", "sim_scenario": "", "eta": 1.1, "status": "failed", "error": "boom"},
    ]


def test_summary_tables_mean_over_finished_tasks_per_value():
    rows = _rows()
    assert swept_columns(rows, ["eta"]) == ["log", "eta"]
    tables = summary_tables(rows, ["eta"], ["density"])
    assert tables["eta"] == [{"eta": "1", "tasks": 2, "failed": 0, "density": 4.0},
                             {"eta": "1.1", "tasks": 2, "failed": 1, "density": 4.0}]
    md = summary_markdown(rows, ["log", "eta"], ["density"], "t")
    assert "| y | 2 | 1 | 6 |" in md and "## eta" in md and "`d` (log=y, eta=1.1): boom" in md
    assert "4 tasks: 2 run, 1 cached, 1 failed" in md


def test_columns_and_same_results():
    rows = _rows()
    cols = columns(rows, ["eta"])
    assert cols[:7] == ["task", "stage", "log", "sim_scenario", "sim_seed", "sim_duration_s", "eta"]
    assert cols[-4:] == ["runtime_s", "status", "error", "out"] and "density" in cols
    other = [dict(r, runtime_s=9.0, status="cached" if r["status"] == "ok" else r["status"]) for r in rows[::-1]]
    assert same_results(rows, other)
    other[0] = dict(other[0], status="ok")  # a failed task reported as ok is a difference
    assert not same_results(rows, other)
    assert not same_results(rows, [dict(r, density=math.nan) for r in rows])


def test_task_row_carries_the_parameters(tmp_path):
    g = _grid(tmp_path, simulate={"scenarios": ["ball"], "seeds": [3], "duration_s": 2}, options={"methods": "none"})
    (t,) = expand(g)
    row = task_row(t, "abc", "runs/abc")
    assert row["sim_scenario"] == "ball" and row["sim_seed"] == 3 and row["sim_duration_s"] == 2.0
    assert row["methods"] == "none" and row["out"] == "runs/abc" and row["log"].endswith(".mcap")


def test_a_bad_scheduler_address_or_file_is_an_input_error(tmp_path):
    from evproc.cli.sweep import DaskRunner
    from evproc.errors import InputError

    bad_json = tmp_path / "s.json"
    bad_json.write_text('{"address": ')
    no_address = tmp_path / "t.json"
    no_address.write_text('{"id": 1}')
    for where, message in (("bogus", "cannot start or reach the Dask cluster"), (str(bad_json), "JSON expected"),
                           (str(no_address), 'no "address"')):
        with pytest.raises(InputError, match=message), DaskRunner(1, where):
            pass


def test_a_binary_or_missing_grid_file_is_an_input_error(tmp_path):
    from evproc.cli.sweep import load_grid
    from evproc.errors import InputError

    grid = tmp_path / "g.yaml"
    grid.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(InputError, match="grid is not a text file"):
        load_grid(grid, tmp_path / "cache")
    with pytest.raises(InputError, match="no such file"):
        load_grid(tmp_path / "none.yaml", tmp_path / "cache")
