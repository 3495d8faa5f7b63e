"""`evproc sweep` end to end: a local Dask cluster of 2 workers on loopback gives the same rows as the
tasks run one by one; `--resume` reruns nothing; a failing task is reported and the others complete;
a worker that dies ends as a failed task; a separately started `dask scheduler` + `dask worker`."""

from __future__ import annotations

import csv
import json
import os
import signal
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from evproc.sweep import same_results
from tests.cli.run import run
from tests.test_pipeline import SPIN, STILL, write_spin_log

DASK = Path(sys.executable).parent / "dask"


def read_rows(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def grid(tmp_path_factory) -> Path:
    """compensate on a small spinning log and a missing one × 2 window lengths, and an η override."""
    root = tmp_path_factory.mktemp("sweep")
    write_spin_log(root / "spin.mcap", events_per_window=400)
    path = root / "grid.yaml"
    path.write_text(
        "stage: compensate\n"
        "logs: [spin.mcap, missing.mcap]\n"
        "options:\n  methods: none,linear,nonlinear\n  window-ms: [5, 10]\n"
        "config:\n  compensation.eta: [1.0, 1.2]\n"
    )
    return path


@pytest.fixture(scope="module")
def serial(grid, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("serial") / "out"
    code, _, err = run("sweep", grid, "--workers", "0", "--out", out)
    assert code == 1, err  # the tasks on the missing log failed ...
    assert "4 of 8 tasks failed" in err and "no such file" in err
    assert "8/8 tasks, 4 failed" in err  # ... counted by the progress bar
    return out


@pytest.fixture(scope="module")
def cluster():
    import dask
    from distributed import LocalCluster

    from evproc.cli.sweep import LOCAL_CLUSTER_CONFIG

    with dask.config.set(LOCAL_CLUSTER_CONFIG), LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}) as c:
        yield c


def test_serial_rows_values_and_outputs(serial):
    rows = read_rows(serial)
    assert len(rows) == 8
    ok = [r for r in rows if r["status"] == "ok"]
    failed = [r for r in rows if r["status"] == "failed"]
    assert len(ok) == 4 and all(r["log"].endswith("spin.mcap") for r in ok)
    assert all(r["log"].endswith("missing.mcap") and "no such file" in r["error"] for r in failed)
    by = {(r["window-ms"], r["compensation.eta"]): r for r in ok}
    assert set(by) == {("5", "1"), ("5", "1.2"), ("10", "1"), ("10", "1.2")}
    assert int(by[("10", "1")]["windows"]) == STILL + SPIN and int(by[("5", "1")]["windows"]) == 2 * (STILL + SPIN)
    # η changes the nonlinear density only
    assert by[("10", "1")]["density_linear"] == by[("10", "1.2")]["density_linear"]
    assert by[("10", "1")]["density_nonlinear"] != by[("10", "1.2")]["density_nonlinear"]
    for r in ok:  # each task's outputs, its config and the completion marker
        run_dir = serial / r["out"]
        assert {"density_table.csv", "config.yaml", "task.json", "done.json"} <= {p.name for p in run_dir.iterdir()}
        assert f"eta: {float(r['compensation.eta'])}" in (run_dir / "config.yaml").read_text()
        assert json.loads((run_dir / "done.json").read_text())["row"]["task"] == r["task"]
    md = (serial / "summary.md").read_text()
    assert "## window-ms" in md and "## compensation.eta" in md and "## Failed tasks" in md
    info = json.loads((serial / "sweep.json").read_text())
    assert info["tasks"] == 8 and info["failed"] == 4 and info["executor"].startswith("serial")


def test_compensate_tasks_sharing_a_read_give_the_outputs_of_separate_runs(grid, serial, tmp_path):
    out = tmp_path / "alone"
    code, _, err = run("sweep", grid, "--workers", "0", "--no-share-reads", "--out", out)
    assert code == 1 and "4 of 8 tasks failed" in err
    rows = read_rows(out)
    assert same_results(rows, read_rows(serial))
    for r in rows:
        if r["status"] == "ok":
            for name in ("density.csv", "windows.csv", "density_table.csv", "density_table.md"):
                assert (out / r["out"] / name).read_bytes() == (serial / r["out"] / name).read_bytes(), name
            shared = json.loads((serial / r["out"] / "summary.json").read_text())
            assert shared["read_shared_by"] == 2  # the 2 values of η per window length
            assert "read_shared_by" not in json.loads((out / r["out"] / "summary.json").read_text())
    # the missing log fails before it is run; the 4 tasks on spin.mcap: 2 window lengths, 2 groups
    assert json.loads((serial / "sweep.json").read_text())["shared_reads"] == {
        "groups": 2, "tasks_in_groups": 4, "tasks_sharing_a_read": 4, "reads_shared": 2}


def _on_the_cluster(grid, cluster, out: Path, reference: Path) -> list[dict]:
    """The grid (8 tasks, 4 of them bad) swept on `cluster` into `out`: its rows, which must be
    `reference`'s."""
    code, _, err = run("sweep", grid, "--scheduler", cluster.scheduler_address, "--out", out)
    assert code == 1 and "4 of 8 tasks failed" in err
    rows = read_rows(out)
    assert same_results(rows, read_rows(reference))
    return rows


def test_local_cluster_gives_the_serial_results_and_resume_reruns_nothing(grid, serial, cluster, tmp_path):
    out = tmp_path / "dask"
    rows = _on_the_cluster(grid, cluster, out, serial)
    assert json.loads((out / "sweep.json").read_text())["executor"].endswith("2 workers")
    marker_mtime = {r["task"]: (out / r["out"] / "done.json").stat().st_mtime_ns for r in rows if r["status"] == "ok"}
    code, _, err = run("sweep", grid, "--scheduler", cluster.scheduler_address, "--out", out, "--resume")
    resumed = read_rows(out)
    assert code == 1
    assert sorted(r["status"] for r in resumed) == ["cached"] * 4 + ["failed"] * 4
    assert {r["task"]: (out / r["out"] / "done.json").stat().st_mtime_ns
            for r in resumed if r["status"] == "cached"} == marker_mtime  # nothing rerun
    assert same_results(resumed, rows)
    code, _, err = run("sweep", grid, "--workers", "0", "--out", out)  # an existing sweep needs --resume/--force
    assert code == 3 and "--resume" in err


def test_default_local_cluster_on_plan_tasks_matches_serial(tmp_path):
    g = tmp_path / "plan.yaml"
    g.write_text("stage: plan\noptions:\n  scenario: [head-on, corridor]\n  planner: [apf, apf-rot]\n"
                 "  seeds: 1\n  no-figures: true\n")
    code, _, err = run("sweep", g, "--workers", "2", "--out", tmp_path / "a")
    assert code == 0, err
    code, _, err = run("sweep", g, "--workers", "0", "--out", tmp_path / "b")
    assert code == 0, err
    a = read_rows(tmp_path / "a")
    assert len(a) == 4 and all(r["status"] == "ok" for r in a)
    assert same_results(a, read_rows(tmp_path / "b"))
    head_on = {r["planner"]: r for r in a if r["scenario"] == "head-on"}
    assert float(head_on["apf-rot"]["success_rate"]) == 1.0 and int(head_on["apf-rot"]["runs"]) == 1


def _sigint_handler() -> str:
    h = signal.getsignal(signal.SIGINT)
    return h.name if isinstance(h, signal.Handlers) else repr(h)


def test_a_worker_that_dies_is_a_failed_task_not_a_hang():
    from evproc.cli.sweep import DaskRunner

    # Python's own Ctrl-C handler here, whatever this process inherited (a shell's background job
    # starts with SIGINT ignored)
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with DaskRunner(2, None) as runner:  # the sweep's own local cluster
            t0 = time.perf_counter()
            ((_, res, exc),) = list(runner.as_completed([runner.submit(os._exit, 1, key="die")]))
            elapsed = time.perf_counter() - t0
            ((_, fine, fine_exc),) = list(runner.as_completed([runner.submit(abs, -3, key="fine")]))
            runner.client.wait_for_workers(2, timeout=30)
            # Ctrl-C reaches the whole process group: the workers, the restarted one too, ignore it
            handlers = runner.client.run(_sigint_handler)
            main_handler = signal.getsignal(signal.SIGINT)
    finally:
        signal.signal(signal.SIGINT, inherited)
    assert len(handlers) == 2 and set(handlers.values()) == {"SIG_IGN"}
    assert main_handler is signal.default_int_handler  # this process's is back as it was
    assert res is None and type(exc).__name__ == "KilledWorker" and elapsed < 30
    assert (fine, fine_exc) == (3, None)  # the cluster goes on


def test_simulated_logs_are_generated_once_and_reused(tmp_path):
    g = tmp_path / "sim.yaml"
    g.write_text("stage: compensate\nsimulate:\n  scenarios: [static]\n  seeds: [1]\n  duration_s: 0.04\n"
                 "options:\n  methods: [none, linear]\n")
    cache = tmp_path / "logs"
    code, _, err = run("sweep", g, "--workers", "0", "--out", tmp_path / "a", "--log-cache", cache)
    assert code == 0, err
    info = json.loads((tmp_path / "a" / "sweep.json").read_text())
    assert info["logs_generated"] == 1 and info["tasks"] == 2
    (log,) = cache.glob("static_s1_0.04s_*.mcap")
    assert json.loads(Path(str(log) + ".json").read_text())["seed"] == 1
    rows = read_rows(tmp_path / "a")
    assert [r["sim_scenario"] for r in rows] == ["static", "static"] and all(r["status"] == "ok" for r in rows)
    code, _, err = run("sweep", g, "--workers", "0", "--out", tmp_path / "a", "--log-cache", cache, "--force")
    assert code == 0, err
    assert json.loads((tmp_path / "a" / "sweep.json").read_text())["logs_generated"] == 0
    assert same_results(read_rows(tmp_path / "a"), rows)


def test_grid_errors_before_anything_runs(tmp_path):
    g = tmp_path / "bad.yaml"
    g.write_text("stage: plan\noptions:\n  scenario: [crossing]\n")
    code, _, err = run("sweep", g, "--workers", "0", "--out", tmp_path / "o")
    assert code == 3 and "crossing" in err and not (tmp_path / "o").exists()
    g.write_text("stage: plan\noptions:\n  speed: [1]\n")
    code, _, err = run("sweep", g, "--workers", "0", "--out", tmp_path / "o")
    assert code == 3 and "plan has no option --speed" in err
    g.write_text("stage: detect\nsimulate:\n  scenarios: [balls]\n")
    code, _, err = run("sweep", g, "--workers", "0", "--out", tmp_path / "o")
    assert code == 3 and "unknown scenario(s) balls" in err
    code, _, err = run("sweep", tmp_path / "none.yaml", "--workers", "0")
    assert code == 3 and "no such file" in err


@pytest.mark.skipif(not DASK.exists(), reason="no dask CLI in the venv")
def test_separately_started_scheduler_and_workers(grid, serial, tmp_path):
    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ, DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES="0")
    procs = [subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sched_file)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.time() + 30
        while not sched_file.exists() and time.time() < deadline:
            time.sleep(0.2)
        assert sched_file.exists(), "the scheduler did not start"
        procs.append(subprocess.Popen([str(DASK), "worker", "--scheduler-file", str(sched_file), "--nworkers", "2",
                                       "--nthreads", "1", "--no-dashboard"], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        code, _, err = run("sweep", grid, "--scheduler", sched_file, "--out", tmp_path / "ext")
        assert code == 1 and "4 of 8 tasks failed" in err
        assert same_results(read_rows(tmp_path / "ext"), read_rows(serial))
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        shutil.rmtree(tmp_path / "ext", ignore_errors=True)


@pytest.fixture(scope="module")
def detect_grid(tmp_path_factory) -> Path:
    """detect on one small ball log: 2 methods × 2 thresholds × a good and a bad --imu-to-camera."""
    from tests.test_detect_pipeline import write_ball_log

    root = tmp_path_factory.mktemp("sweep_detect")
    write_ball_log(root / "ball.mcap")
    path = root / "grid.yaml"
    path.write_text("stage: detect\nlogs: [ball.mcap]\n"
                    "options:\n  method: [none, nonlinear]\n  threshold: [adaptive, fixed]\n  imu-to-camera: [null, bad]\n")
    return path


@pytest.fixture(scope="module")
def detect_alone(detect_grid, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("alone") / "out"
    code, _, err = run("sweep", detect_grid, "--workers", "0", "--no-share-reads", "--out", out)
    assert code == 1 and "4 of 8 tasks failed" in err, err
    return out


def _same_outputs(a: Path, b: Path, rows: list[dict[str, str]]) -> None:
    for r in rows:
        if r["status"] == "ok":
            for name in ("detections.csv", "tracks.csv", "metrics.json"):
                assert (a / r["out"] / name).read_bytes() == (b / r["out"] / name).read_bytes(), (r["out"], name)


def test_detect_tasks_on_one_log_share_its_read_with_the_results_of_separate_runs(detect_grid, detect_alone, tmp_path):
    out = tmp_path / "shared"
    code, _, err = run("sweep", detect_grid, "--workers", "0", "--out", out)
    assert code == 1 and "4 of 8 tasks failed" in err
    rows, alone = read_rows(out), read_rows(detect_alone)
    assert same_results(rows, alone)
    _same_outputs(out, detect_alone, rows)
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == 4 and all(r["imu-to-camera"] == "" for r in ok)
    assert all("imu-to-camera must be" in r["error"] for r in rows if r["status"] == "failed")
    info = json.loads((out / "sweep.json").read_text())
    # one worker slot: one group; 4 tasks fail at their options, the other 4 share one read
    assert info["shared_reads"] == {"groups": 1, "tasks_in_groups": 8, "tasks_sharing_a_read": 4, "reads_shared": 1}
    assert json.loads((detect_alone / "sweep.json").read_text())["shared_reads"] == {
        "groups": 0, "tasks_in_groups": 0, "tasks_sharing_a_read": 0, "reads_shared": 0}
    for r in ok:
        summary = json.loads((out / r["out"] / "summary.json").read_text())
        assert summary["read_shared_by"] == 4  # the 4 that parsed
        assert len(json.loads((out / r["out"] / "task.json").read_text())["group"]) == 7
        assert "one read shared by 4 runs" in (out / r["out"] / "stderr.txt").read_text()
        assert "read_shared_by" not in json.loads((detect_alone / r["out"] / "summary.json").read_text())


def test_detect_groups_on_a_cluster_give_the_same_results(detect_grid, detect_alone, cluster, tmp_path):
    out = tmp_path / "dask"
    rows = _on_the_cluster(detect_grid, cluster, out, detect_alone)
    _same_outputs(out, detect_alone, rows)
    # 2 slots: 2 groups of every other task, so the 4 good ones in one of them, sharing one read
    assert json.loads((out / "sweep.json").read_text())["shared_reads"] == {
        "groups": 2, "tasks_in_groups": 8, "tasks_sharing_a_read": 4, "reads_shared": 1}


def test_read_groups_fill_every_slot_and_keep_logs_apart():
    from evproc.cli.sweep import read_groups

    def tasks(logs: list[str], params: list[dict] | None = None) -> list:
        return [(i, {"log": log, "params": (params or [{}] * len(logs))[i]}) for i, log in enumerate(logs)]

    def shape(units: list) -> list:
        return [[i for i, _ in u] for u in units]

    eight = tasks(["a"] * 8)
    assert shape(read_groups("detect", eight, 2)) == [[0, 2, 4, 6], [1, 3, 5, 7]]
    assert shape(read_groups("detect", eight, 1)) == [list(range(8))]
    assert shape(read_groups("detect", eight, 0)) == [[i] for i in range(8)]  # --no-share-reads
    assert shape(read_groups("plan", eight, 2)) == [[i] for i in range(8)]  # detect and compensate only
    mixed = tasks(["a", "b", "a", "b", "c", "a"])
    units = shape(read_groups("detect", mixed, 2))  # at most 3 per group, one log per group
    assert sorted(i for u in units for i in u) == list(range(6)) and max(map(len, units)) <= 3
    assert all(len({mixed[i][1]["log"] for i in u}) == 1 for u in units)
    assert shape(read_groups("detect", tasks(["a"] * 3), 8)) == [[0], [1], [2]]  # more slots than tasks
    # what changes the read keeps tasks apart (so that each group can share one); what does not, not
    params = [{"window-ms": w, "method": m, "detection.threshold.k_sigma": k}
              for w in (5, 10) for m in ("none", "linear") for k in (1.0, 2.0)]
    assert shape(read_groups("detect", tasks(["a"] * 8, params), 2)) == [[0, 1, 2, 3], [4, 5, 6, 7]]
    params = [{"io.events_topic": t} for t in ("/a", "/b", "/a", "/b")]
    assert shape(read_groups("compensate", tasks(["a"] * 4, params), 2)) == [[0, 2], [1, 3]]
    from evproc.cli.sweep import GROUP_MAX_TASKS

    big = shape(read_groups("detect", tasks(["a"] * (2 * GROUP_MAX_TASKS + 1)), 1))  # memory: capped
    assert len(big) == 3 and max(map(len, big)) <= GROUP_MAX_TASKS


def test_ctrl_c_in_a_task_run_here_stops_the_sweep(monkeypatch, tmp_path):
    """`--workers 0`: Ctrl-C inside a task is the sweep's to handle (exit 130), not a failed task."""
    from evproc.cli import detect as detect_cli
    from evproc.cli.sweep import run_cli

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(detect_cli, "run_detect", interrupted)
    log = tmp_path / "x.mcap"
    log.write_bytes(b"")
    with pytest.raises(KeyboardInterrupt):
        run_cli(["detect", str(log), "--out", str(tmp_path / "out")])
