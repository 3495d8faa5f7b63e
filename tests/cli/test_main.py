"""The entry point's process set-up (`evproc.cli.main`)."""

from __future__ import annotations

import subprocess
import sys

import pytest

ROUNDS = """
import resource, sys
import numpy as np
from evproc.cli.main import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "keep" else None
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
def one_round():  # six 1 MB images freed together: the top of the heap, which glibc trims
    images = [np.ones(250_000, np.float32) for _ in range(6)]
    del images
for _ in range(3):
    one_round()
before = faults()
for _ in range(20):
    one_round()
print(applied, (faults() - before) / 20)
"""


def _faults_per_round(mode: str, env: dict[str, str] | None = None) -> tuple[str, float]:
    out = subprocess.run([sys.executable, "-c", ROUNDS, mode], capture_output=True, text=True, check=True,
                         env=env).stdout.split()
    return out[0], float(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_images_stay_in_the_heap() -> None:
    applied, kept = _faults_per_round("keep")
    _, default = _faults_per_round("default")
    if default < 100:
        pytest.skip(f"this C library does not return such blocks to the kernel ({default:.0f} faults a round)")
    assert applied == "True"
    assert kept < 20, f"{kept:.0f} page faults a round with keep_freed_memory, {default:.0f} without"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_glibc_environment_variables_take_precedence() -> None:
    import os

    env = {**os.environ, "MALLOC_TRIM_THRESHOLD_": "131072"}
    applied, _ = _faults_per_round("keep", env)
    assert applied == "False"
