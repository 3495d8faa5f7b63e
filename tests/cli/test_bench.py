"""`evproc bench` smoke test: the decode stage's rows, measured, with their reference ratio."""

from __future__ import annotations

import json

from tests.cli.run import run


def test_bench_decode_json():
    code, out, err = run("bench", "--stage", "decode", "--quick", "--json")
    assert code == 0, err
    rows = json.loads(out)
    decode = [r for r in rows if r["stage"] == "decode"]
    assert len(decode) == 3
    for r in decode:
        assert r["unit"] == "ev/s" and r["value"] > 1e6  # a real measurement, not a placeholder
    assert all(r["ratio"] > 1 for r in decode if r["ratio"] is not None)  # numpy beats the generic path
    assert rows[-1]["name"].startswith("peak memory") and rows[-1]["value"] > 10


def test_bench_realtime_quick_json():
    """Whole `evproc detect` runs on a simulated log, both ways, timed from inside and outside."""
    code, out, err = run("bench", "--stage", "realtime", "--quick", "--json")
    assert code == 0, err
    rows = [r for r in json.loads(out) if r["stage"] == "realtime"]
    assert len(rows) == 4 and all(r["unit"] == "s" and r["target"] == ">= 10x real time" for r in rows)
    for elapsed, whole in (rows[0:2], rows[2:4]):
        assert 0 < elapsed["value"] < whole["value"] < 60  # the process also starts the interpreter
        assert abs(elapsed["ratio"] - 1.0 / elapsed["value"]) < 1e-6  # a 1 s log: the real-time factor
