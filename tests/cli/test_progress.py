"""Progress bars: drawn on a terminal only, throttled, ended with a newline, off with --quiet."""

from __future__ import annotations

import contextlib
import io

import pytest

from evproc.cli import common
from evproc.cli.common import ProgressBar
from evproc.cli.main import main


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture(autouse=True)
def _not_quiet():
    common.set_quiet(False)
    yield
    common.set_quiet(False)


def test_bar_on_a_terminal_is_throttled_and_ends_the_line():
    tty = Tty()
    with ProgressBar("detect x.mcap", stream=tty) as bar:
        bar.update(0.5)
        bar.update(0.6)  # within 0.1 s of the last draw: not drawn
    text = tty.getvalue()
    assert text.startswith("\rdetect x.mcap [###############...............]  50 %")
    assert text.count("\r") == 2 and "100 %" not in text and " 60 %" in text  # close() draws the last value
    assert text.endswith("\n")


def test_no_bar_off_a_terminal_or_when_quiet():
    plain = io.StringIO()
    with ProgressBar("x", stream=plain) as bar:
        bar.update(1.0)
    assert plain.getvalue() == ""
    common.set_quiet(True)
    tty = Tty()
    with ProgressBar("x", stream=tty) as bar:
        bar.update(1.0)
    assert tty.getvalue() == ""


def _cli(*args: str) -> tuple[int, str]:
    err = Tty()
    code = 0
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        try:
            main(list(args))
        except SystemExit as exc:
            code = int(exc.code or 0)
    return code, err.getvalue()


def test_cli_draws_a_bar_on_a_terminal_and_quiet_removes_it(tmp_path):
    code, err = _cli("plan", "--scenario", "local-minimum", "--seeds", "1", "--no-figures", "--out", str(tmp_path / "a"))
    assert code == 0 and "\rplan closed loop [" in err and "100 %" in err
    code, err = _cli("--quiet", "plan", "--scenario", "local-minimum", "--seeds", "1", "--no-figures",
                     "--out", str(tmp_path / "b"))
    assert code == 0 and "plan closed loop" not in err


def test_lines_off_a_terminal_one_per_5_percent_and_the_final_state():
    log = io.StringIO()
    with ProgressBar("sweep", stream=log, lines_off_terminal=True) as bar:
        for k in range(1, 41):
            bar.update(k / 40, f"{k}/40 tasks")
    lines = log.getvalue().splitlines()
    assert len(lines) == 21 and lines[0].startswith("sweep [") and lines[0].endswith(" 1/40 tasks")  # steps 0..20
    assert lines[-1].endswith("100 %    0 s 40/40 tasks") and "\r" not in log.getvalue()
