"""Command line interface: ``hkmu <command> [MACHINE] [options]``.

Every command reads the shipped reference machine unless a machine file is given.
Angles on the command line are degrees, lengths metres.  ``--json`` prints one JSON
document on stdout (progress and warnings go to stderr).  Bad input (a machine file, a
pose, an option value, an output path) prints one line
``hkmu: error: <file or argument>: <field>: <what is allowed>`` and exits with code 2, without
writing any output file; Ctrl-C prints one line and exits with code 130.  Every size argument
is bounded by what a 2-core machine does in minutes (the bounds are in ``--help``).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import os
import signal
import sys
import threading

from hkmu import __version__
from hkmu.cli.common import EXIT_INTERRUPTED, EXIT_TERMINATED, EXIT_USAGE
from hkmu.core.exceptions import HkmuError, UsageError, one_line


def _join_negative_values(argv: list[str]) -> list[str]:
    """Let ``--pose -10,20,...`` (any option followed by a negative number) work: argparse would take
    ``-10,...`` for an option."""
    out = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a.startswith("--") and "=" not in a and i + 1 < len(argv) and argv[i + 1].startswith("-") \
                and len(argv[i + 1]) > 1 and (argv[i + 1][1].isdigit() or argv[i + 1][1] == "."):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line, ``hkmu: error: <argument>: <message>``
    (exit 2); ``--help`` still prints the usage."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"hkmu: error: {usage_message(message)}{_nearest(message)} (see {self.prog} --help)\n")


def _nearest(message: str) -> str:
    """For argparse's ``invalid choice: 'x' (choose from ...)``: ``; did you mean 'y'?`` with the nearest choice."""
    import difflib
    import re

    m = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)", message)
    if not m:
        return ""
    choices = re.findall(r"'([^']*)'", m.group(2))
    near = difflib.get_close_matches(m.group(1), choices, n=1, cutoff=0.6)
    return f"; did you mean '{near[0]}'?" if near else ""


def usage_message(message: str) -> str:
    """argparse's message as ``<argument>: <what is wrong>``."""
    if message.startswith("argument "):
        arg, _, rest = message[len("argument "):].partition(": ")
        return one_line(f"{arg.split('/')[0]}: {rest}")
    for prefix, what in (("the following arguments are required: ", "required"),
                         ("unrecognized arguments: ", "unrecognized argument")):
        if message.startswith(prefix):
            return one_line(f"{message[len(prefix):]}: {what}")
    return one_line(message)


def _late_bound(func):
    """``func`` looked up by name in its module when the command runs, so that the parser, built once
    per process (:func:`build_parser`), calls what the module holds then."""
    module, name = func.__module__, func.__name__

    def command(args):
        return getattr(sys.modules[module], name)(args)

    return command


@functools.cache
def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command-line parser, built once per process: parsing leaves it unchanged.  ``only`` (a
    module of :data:`COMMAND_MODULES`) registers that module's commands alone: a command starts
    without importing the others (``hkmu ik`` needs none of the studies' modules)."""
    parser = OneLineParser(
        prog="hkmu",
        description="Geometric accuracy of serial-parallel hybrid kinematic machining units "
                    "(the paper's 2PRU-PRS + XY unit is shipped as the default machine).",
    )
    parser.add_argument("--version", action="version", version=f"hkmu {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    def add(name, func, help_text, machine: bool = True):
        p = sub.add_parser(name, help=help_text, description=help_text)
        if machine:
            p.add_argument("machine", nargs="?", default=None, metavar="MACHINE",
                           help="machine file (TOML) or a shipped machine's name (hkmu machines); default: "
                                "the shipped reference machine")
        p.add_argument("--json", action="store_true", help="print JSON on stdout")
        p.set_defaults(func=_late_bound(func))
        return p

    for module in COMMAND_MODULES if only is None else (only,):
        importlib.import_module(f".{module}", __package__).register(add)
    return parser


COMMANDS = {
    "machines": "geometry", "info": "geometry", "ik": "geometry", "workspace": "geometry", "errors": "geometry",
    "model": "geometry", "validate": "analysis", "accuracy": "analysis", "identify": "analysis",
    "compensate": "analysis", "reproduce": "analysis", "draw": "built", "fk": "built", "simulate": "built",
    "correct": "built", "calibrate": "calibrate", "tolerances": "tolerances", "compare": "compare", "post": "post",
    "design": "design",
}
"""Each command's module (``tests/test_cli.py`` checks it against the full parser)."""


def _parser_for(argv: list[str]) -> argparse.ArgumentParser:
    """The parser of the command ``argv`` names (its module alone), or the full one (help, a mistyped word)."""
    word = next((a for a in argv if not a.startswith("-")), None)
    if word in COMMANDS and not any(a in ("-h", "--help") for a in argv[:argv.index(word)]):
        return build_parser(COMMANDS[word])
    return build_parser()


COMMAND_MODULES: tuple[str, ...] = ("geometry", "analysis", "built", "calibrate", "tolerances", "compare", "post",
                                   "design")
"""The modules of :mod:`hkmu.cli` that add commands, in the order of ``hkmu --help``: each has
``register(add)``, where ``add(name, func, help, machine=True) -> argparse.ArgumentParser``
creates a command that takes the optional MACHINE (unless ``machine=False``) and ``--json`` (see
:func:`build_parser`).  They share :mod:`hkmu.cli.common` and import nothing from each other."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that temporary files are removed on the way out."""


@contextlib.contextmanager
def _terminate_as_interrupt():
    """While a command runs in the main thread, SIGTERM unwinds the stack like Ctrl-C."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _quiet_broken_pipe() -> None:
    """After the reader of stdout went away (``| head``), keep Python's exit flush silent."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):  # stdout is not a real file (tests)
        pass


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit code: 0, 2 for bad input (one line on stderr), 130 after
    Ctrl-C (143 after SIGTERM).  Genuine bugs keep their traceback."""
    try:
        with _terminate_as_interrupt():
            return _run(list(sys.argv[1:] if argv is None else argv))
    except HkmuError as exc:
        print(f"hkmu: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as exc:
        terminated = isinstance(exc, Terminated)
        print(f"hkmu: {'terminated' if terminated else 'interrupted'}", file=sys.stderr)
        return EXIT_TERMINATED if terminated else EXIT_INTERRUPTED
    except BrokenPipeError:  # e.g. piped into head
        _quiet_broken_pipe()
        return 0


def _run(argv: list[str]) -> int:
    parser = _parser_for(argv)
    args = parser.parse_args(_join_negative_values(argv))  # usage errors: one line, SystemExit(2)
    if args.command is None:
        group = parser._subparsers  # argparse has no public API for the command names
        assert group is not None  # build_parser adds the subcommands
        commands = group._group_actions[0].choices
        assert commands is not None
        names = ", ".join(commands)
        raise UsageError("COMMAND", f"missing; one of {names} (see hkmu --help)")
    return int(args.func(args) or 0)


def run() -> None:
    """The ``hkmu`` command (and ``python -m hkmu.cli``): :func:`main`'s code as the process's exit code.

    After Ctrl-C or SIGTERM (the message printed, temporary files and child processes gone) the
    process leaves by ``os._exit`` once its streams are flushed: when the interruption came while
    scipy's modules were loading inside a study, CPython 3.11 went on to end the process by SIGINT
    (exit -2) instead of the 130 that :func:`main` returned (tests/test_robustness.py, the signal
    tests, with a second process competing for the cores).
    """
    code = main()
    if code in (EXIT_INTERRUPTED, EXIT_TERMINATED):
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):  # a closed or broken stream: leave anyway
                stream.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    run()
