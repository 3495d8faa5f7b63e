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
