"""The command line: ``hkmu COMMAND [MACHINE] [options]``.

:mod:`~hkmu.cli.app` builds the parser and runs a command (exit codes, one-line errors, Ctrl-C);
each topic is a sibling module with ``register(add)`` -- :mod:`~hkmu.cli.geometry` (machines, info,
ik, workspace, errors, model), :mod:`~hkmu.cli.analysis` (validate, accuracy, identify, compensate,
reproduce), :mod:`~hkmu.cli.built` (draw, fk, simulate, correct), :mod:`~hkmu.cli.calibrate`,
:mod:`~hkmu.cli.tolerances` -- and they share :mod:`~hkmu.cli.common`.
"""

from hkmu.cli.app import build_parser, main, run

__all__ = ["build_parser", "main", "run"]
