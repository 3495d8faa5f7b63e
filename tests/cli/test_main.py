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


CONSOLE = "import sys; sys.argv[0] = 'evproc'; from evproc.cli.entry import console_main; console_main()"


def test_the_console_script_ends_without_teardown_with_its_output_and_code(tmp_path) -> None:
    """Run as the console script, `main` ends the process at once (`end_now`): the whole of its
    stdout arrives (a JSON document), with the exit codes of `SystemExit` (0, 2 usage, 3 bad
    input), and no atexit handler runs (the teardown is skipped)."""
    import json

    from tests.synthetic_logs import make_content, write_with_evproc

    log = write_with_evproc(tmp_path / "log.mcap", "mcap", make_content(seed=1, messages_n=4, per_message=20))
    probe = "import atexit; atexit.register(lambda: print('teardown', flush=True)); " + CONSOLE
    ok = subprocess.run([sys.executable, "-c", probe, "info", str(log), "--json"], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["format"] == "mcap" and "teardown" not in ok.stdout
    bad = subprocess.run([sys.executable, "-c", probe, "info", str(tmp_path / "missing.mcap")], capture_output=True, text=True)
    assert bad.returncode == 3 and bad.stderr.startswith("evproc: error: ") and "teardown" not in bad.stdout
    usage = subprocess.run([sys.executable, "-c", probe, "info", "--bogus"], capture_output=True, text=True)
    assert usage.returncode == 2 and "No such option" in usage.stderr


def test_main_itself_leaves_the_process_to_its_caller(tmp_path) -> None:
    """`main` (a caller's own program, a notebook) ends in `SystemExit` and the interpreter's
    usual exit: its atexit handlers run; only the console script's `console_main` ends at once.
    Output that `end_now` cannot flush (stdout a closed pipe) gives status 120, not 0 (a non-zero
    status is kept); a stdout closed already, 0; a command that meets the closed pipe itself exits
    1 (`BrokenPipeError`)."""
    import os

    for call in ("main(['--version'])", "main()"):  # main() reads sys.argv, as the console script does
        probe = ("import atexit, sys; atexit.register(lambda: print('teardown', flush=True))\n"
                 "sys.argv = ['evproc', '--version']\n"
                 "from evproc.cli.main import main\n"
                 f"try:\n    {call}\nexcept SystemExit as e:\n    print('exit', e.code)\n")
        got = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
        assert got.returncode == 0 and got.stdout.splitlines()[-2:] == ["exit 0", "teardown"], (call, got)
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        unflushed = subprocess.run([sys.executable, "-c", "import sys; sys.stdout.write('x'); "
                                    "from evproc.cli.main import end_now; end_now(0)"], stdout=write_end,
                                   env={k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"})
        kept = subprocess.run([sys.executable, "-c", "import sys; sys.stdout.write('x'); "
                               "from evproc.cli.main import end_now; end_now(3)"], stdout=write_end,
                              env={k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"})
        command = subprocess.run([sys.executable, "-c", CONSOLE, "--version"], stdout=write_end,
                                 stderr=subprocess.PIPE, text=True)
    finally:
        os.close(write_end)
    assert unflushed.returncode == 120 and kept.returncode == 3  # (a non-zero status is kept)
    assert command.returncode == 1, command.stderr
    closed = subprocess.run([sys.executable, "-c", "import sys; sys.stdout.close(); "
                             "from evproc.cli.main import end_now; end_now(0)"], capture_output=True)
    assert closed.returncode == 0  # a stdout closed already is no failure, as for the interpreter


def test_end_now_leaves_the_exit_to_python_while_another_thread_runs() -> None:
    """With another thread alive (a Dask client, say) `end_now` returns, and the process exits as
    usual; a text code goes to stderr with status 1, as `SystemExit` does."""
    import threading

    from evproc.cli.main import end_now

    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        assert end_now(0) is None  # (it would have ended this test process otherwise)
    finally:
        stop.set()
        t.join()
    text = subprocess.run([sys.executable, "-c", "from evproc.cli.main import end_now; end_now('a message')"],
                          capture_output=True, text=True)
    assert text.returncode == 1 and text.stderr.strip() == "a message"


def test_end_now_leaves_the_exit_to_python_while_a_child_process_runs() -> None:
    """With a live `multiprocessing` child (a local Dask worker, say) `end_now` returns; once the
    child has ended it ends the process at once (no atexit handler runs)."""
    probe = (
        "import atexit, multiprocessing as mp, sys\n"
        "from evproc.cli.main import end_now\n"
        "atexit.register(lambda: print('teardown', flush=True))\n"
        "if __name__ == '__main__':\n"
        "    ctx = mp.get_context('fork')\n"
        "    stop = ctx.Event()\n"
        "    child = ctx.Process(target=stop.wait)\n"
        "    child.start()\n"
        "    print('returned' if end_now(0) is None else 'no', flush=True)\n"
        "    stop.set(); child.join()\n"
        "    end_now(7)\n"
    )
    got = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert got.returncode == 7 and got.stdout.splitlines() == ["returned"], got


@pytest.mark.parametrize(("args", "problem"), [
    (["detect", "log.mcap", "--window-ms", "abc"], "Invalid value for '--window-ms': 'abc' is not a valid float"),
    (["detect", "--bogus"], "No such option '--bogus'"),
    (["detect"], "Missing argument 'LOG'"),
    (["nonsense"], "No such command 'nonsense'"),
])
def test_usage_errors_are_one_line_naming_the_command_and_the_problem(args, problem) -> None:
    """A bad option value, an unknown option or command, a missing argument: one line on stderr
    (`<command>: error: <problem> (see '<command> --help')`), exit code 2, nothing on stdout."""
    from tests.cli.run import run

    code, out, err = run(*args)
    where = "evproc" if args[0] == "nonsense" else f"evproc {args[0]}"
    assert code == 2 and out == ""
    [line] = err.splitlines()
    assert line.startswith(f"{where}: error: ") and problem in line and line.endswith(f"(see '{where} --help')")


def test_evproc_alone_shows_its_help() -> None:
    """`evproc` without a command prints its usage and command list (not as an error line)."""
    from tests.cli.run import run

    code, out, err = run()
    text = out + err
    assert code in (0, 2) and "error" not in text and text.startswith("Usage: evproc") and "detect" in text


def _interrupted_at_import(module: str, hook_after_cli: bool) -> subprocess.CompletedProcess:
    """`evproc info --help` through the console script, with Ctrl-C raised when `module` is
    imported (an import hook): installed before the CLI is imported, or after it (then `module`
    is forgotten first, so that it is imported again)."""
    hook = "sys.meta_path.insert(0, Hook())\n"
    probe = ("import sys\n"
             + (f"sys.modules.pop({module!r}, None)\n" if hook_after_cli else "")
             + "class Hook:\n"
             "    def find_spec(self, name, path=None, target=None):\n"
             f"        if name == {module!r}:\n"
             "            raise KeyboardInterrupt\n"
             + ("" if hook_after_cli else hook)
             + "sys.argv[0] = 'evproc'\n"
             "from evproc.cli.entry import console_main\n"
             + (hook if hook_after_cli else "")
             + "console_main()\n")
    return subprocess.run([sys.executable, "-c", probe, "info", "--help"], capture_output=True, text=True)


def test_ctrl_c_while_the_cli_is_imported_is_one_line_and_exit_130() -> None:
    """The console script imports click and the command table inside the Ctrl-C handling
    (`evproc.cli.entry`): an interrupt there is `evproc: interrupted`, exit 130, no traceback
    (a traceback before). The interrupt is raised by an import hook when click is imported."""
    proc = _interrupted_at_import("click", hook_after_cli=False)
    assert proc.returncode == 130 and proc.stderr == "evproc: interrupted\n" and proc.stdout == ""


@pytest.mark.parametrize("module", ["ctypes", "signal"])
def test_ctrl_c_before_the_cli_handles_it_is_one_line_and_exit_130(module: str) -> None:
    """An interrupt after the CLI is imported but before `main` handles it (keep_freed_memory's
    `import ctypes`, main's `import signal`) gave a traceback (black-box test: 2 of 45 Ctrl-C at
    0.07-0.1 s). The interrupt is raised by an import hook when that module is imported."""
    proc = _interrupted_at_import(module, hook_after_cli=True)
    assert proc.returncode == 130 and proc.stderr == "evproc: interrupted\n" and proc.stdout == ""


def test_the_console_script_is_the_entry_module() -> None:
    """The installed `evproc` script runs `evproc.cli.entry:console_main` (pyproject)."""
    import tomllib
    from pathlib import Path

    meta = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())
    assert meta["project"]["scripts"]["evproc"] == "evproc.cli.entry:console_main"
