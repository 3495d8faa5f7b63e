"""`evproc` entry point: a click group that imports each command's module only when it runs.

Errors: `EvprocError` subclasses become one line `evproc: error: <path>: <what>` on stderr and
their exit code (2 usage, 3 bad input or output, 1 other); Ctrl-C exits 130; anything unexpected
exits 1 with one line (set `EVPROC_DEBUG=1` for the traceback).
"""

from __future__ import annotations

import importlib
import logging
import os
import sys

import click

from evproc import __version__
from evproc.errors import EvprocError

# command name -> (module, attribute, one-line help shown by `evproc --help`)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "info": ("evproc.cli.info", "info", "Show a log's topics and the streams evproc found."),
    "export": ("evproc.cli.export", "export", "Write a log's decoded events to .npz or .txt."),
    "simulate": ("evproc.cli.simulate", "simulate", "Generate a warehouse flight log with ground truth."),
    "compensate": ("evproc.cli.compensate", "compensate", "Ego-motion compensation and density tables."),
    "detect": ("evproc.cli.detect", "detect", "Detect and track dynamic obstacles; ground-truth metrics."),
    "plan": ("evproc.cli.plan", "plan", "APF planner: open-loop replay or closed-loop benchmark."),
    "report": ("evproc.cli.report", "report", "Run every stage on logs; tables, figures, HTML report."),
    "demo": ("evproc.cli.demo", "demo", "Simulate demo logs and report on them (make demo)."),
    "bench": ("evproc.cli.bench", "bench", "Measure each stage's throughput against references."),
    "sweep": ("evproc.cli.sweep", "sweep", "Run grids of stages over logs and parameters on Dask."),
}


class LazyGroup(click.Group):
    """A group whose commands are imported on first use, so `evproc --help` starts fast."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return [name for name, (module, _, _) in COMMANDS.items() if _module_exists(module)]

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in COMMANDS or not _module_exists(COMMANDS[cmd_name][0]):
            return None
        module, attr, _ = COMMANDS[cmd_name]
        return getattr(importlib.import_module(module), attr)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = [(name, COMMANDS[name][2]) for name in self.list_commands(ctx)]
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


def _module_exists(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="evproc")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bars (they are drawn only on a terminal anyway).")
def cli(verbose: int, quiet: bool) -> None:
    """evproc: event-camera obstacle perception on recorded UAV logs."""
    from evproc.cli.common import set_quiet

    set_quiet(quiet)
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="evproc: %(levelname)s: %(message)s", stream=sys.stderr)


class _Terminated(BaseException):
    """SIGTERM, raised where the program is, so that outputs in progress are cleaned up."""


def _on_sigterm(signum: int, frame: object) -> None:
    raise _Terminated()


ONE_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "OPENCV_FOR_THREADS_NUM")
"""Thread pools of numpy's BLAS and OpenCV, one thread each unless the environment says otherwise:
evproc runs its work in processes (the reader process, sweep workers), one per core, and a
library's second thread only competes with them (OpenCV's blur of a 240×180 image took 155 µs
with 2 threads against 88 µs with one, on 2 cores)."""


MALLOC_KEEP = {-1: 64 << 20, -3: 4 << 20}
"""glibc `mallopt` settings (M_TRIM_THRESHOLD 64 MiB, M_MMAP_THRESHOLD 4 MiB) unless the environment
sets MALLOC_TRIM_THRESHOLD_, MALLOC_MMAP_THRESHOLD_ or glibc.malloc tunables: freed blocks under
4 MiB stay in the heap for the next window instead of going back to the kernel and being faulted
in again (page faults and system time: README, detect speed)."""


def keep_freed_memory() -> bool:
    """Apply `MALLOC_KEEP` to this process (and the processes it forks later); False where it
    does not apply (not Linux, no `mallopt`, or the environment sets glibc's own variables)."""
    if (not sys.platform.startswith("linux")
            or any(k in os.environ for k in ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_"))
            or "glibc.malloc." in os.environ.get("GLIBC_TUNABLES", "")):
        return False
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # a C library without it
        return False
    applied = [mallopt(option, value) == 1 for option, value in MALLOC_KEEP.items()]  # each one tried
    return all(applied)


def main(argv: list[str] | None = None) -> None:
    """Run the CLI on `argv` (None: `sys.argv[1:]`) and map errors to exit codes; always ends in
    `SystemExit` (SIGTERM: cleaned up, exit 143). Sets the one-thread defaults (`ONE_THREAD_ENV`)
    where the environment gives none; nothing else outlives it."""
    import signal

    for name in ONE_THREAD_ENV:  # read when numpy and cv2 are first imported, which is later
        os.environ.setdefault(name, "1")
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        _main(argv)  # (always ends in SystemExit)
    finally:
        signal.signal(signal.SIGTERM, previous)


def console_main() -> None:
    """The console script `evproc` (through `evproc.cli.entry`) and `python -m evproc.cli.main`:
    `main` in a process of its own, so glibc keeps freed memory (`keep_freed_memory`) and the
    process ends right after the command (`end_now`) where nothing else runs in it. Ctrl-C before
    `main` handles it (its first lines) ends as a later one does: `evproc: interrupted`, exit 130,
    no traceback."""
    try:
        keep_freed_memory()
        main()
    except SystemExit as exc:
        end_now(exc.code)
        raise
    except KeyboardInterrupt:
        try:
            sys.stderr.write("evproc: interrupted\n")
        except (OSError, ValueError):
            pass
        end_now(130)
        raise SystemExit(130) from None


def end_now(code: object) -> None:
    """End the process with `code` (as `SystemExit` would: None 0, a text on stderr and 1) at once,
    without the interpreter's teardown of its modules and objects (the command's outputs are all
    written and moved into place by then): stdout, stderr and the logging handlers are flushed
    first (stdout that cannot be flushed, a broken pipe say, turns status 0 into 120 as the
    interpreter's exit does; a non-zero status is kept, and a stdout closed already is no
    failure). Returns, for the usual exit, where another thread or a child process still runs (a
    Dask cluster, say), which the teardown may have to wait for."""
    import threading

    mp = sys.modules.get("multiprocessing")
    if threading.active_count() > 1 or (mp is not None and mp.active_children()):
        return
    if code is None:
        status = 0
    elif isinstance(code, int):
        status = code
    else:
        status = 1
        try:
            print(code, file=sys.stderr)
        except (OSError, ValueError):
            pass
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except ValueError:  # closed already: nothing to flush
            pass
        except OSError:  # a broken pipe or a full disk: nothing more can be said there
            if stream is sys.stdout and status == 0:
                status = 120  # as the interpreter's exit when it cannot flush stdout
    os._exit(status)


_NO_ARGS_IS_HELP = getattr(click.exceptions, "NoArgsIsHelpError", ())
"""click ≥ 8.2 raises it (a `UsageError`) for a group given nothing; click 8.1 shows the help itself."""


def _main(argv: list[str] | None) -> None:
    try:
        cli.main(args=argv, prog_name="evproc", standalone_mode=False)
    except EvprocError as exc:
        click.echo(f"evproc: error: {exc}", err=True)
        sys.exit(exc.exit_code)
    except click.exceptions.Abort:
        click.echo("evproc: interrupted", err=True)
        sys.exit(130)
    except KeyboardInterrupt:
        click.echo("evproc: interrupted", err=True)
        sys.exit(130)
    except _Terminated:
        click.echo("evproc: terminated", err=True)
        sys.exit(143)
    except _NO_ARGS_IS_HELP as exc:  # `evproc` alone: its help, as always
        exc.show()
        sys.exit(exc.exit_code)
    except click.UsageError as exc:  # one line, as the other errors: the command, the problem, where help is
        where = exc.ctx.command_path if exc.ctx is not None else "evproc"
        click.echo(f"{where}: error: {exc.format_message()} (see '{where} --help')", err=True)
        sys.exit(exc.exit_code)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except BrokenPipeError:
        sys.exit(1)
    except Exception as exc:  # the last line of defence: one line, no traceback
        if os.environ.get("EVPROC_DEBUG"):
            raise
        click.echo(f"evproc: internal error: {type(exc).__name__}: {exc} (EVPROC_DEBUG=1 shows the traceback)", err=True)
        sys.exit(1)
    sys.exit(0)


if __name__ == "__main__":
    console_main()
