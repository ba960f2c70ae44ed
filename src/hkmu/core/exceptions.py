"""The one exception type for user errors, and its kinds.

A user error is bad input the user can fix: a machine file, a data file (CSV, TOML), a
command-line argument, an output path.  Its message is one line,
``<file or argument>: <field>: <what is allowed>``; the CLI prints it as
``hkmu: error: <message>`` and exits with code 2 without writing anything.  Everything
else that goes wrong is a bug and keeps its traceback.
"""

from __future__ import annotations


class HkmuError(Exception):
    """Bad input the user can fix; the message is one line.

    Parameters
    ----------
    *parts : str
        ``source`` (a file or an argument such as ``"--grid"``), then optionally the field
        (``"limbs[2].link_length_m"``, ``"row 7: x_m"``), then what is allowed.  Empty
        parts are skipped; the parts are joined by ``": "``.

    Attributes
    ----------
    source : str
        The first part: the file or the argument.
    field : str
        The middle part (``""`` when there are only two parts).
    """

    def __init__(self, *parts: str):
        parts = tuple(str(p) for p in parts if p not in (None, ""))
        self.source = parts[0] if parts else ""
        self.field = ": ".join(parts[1:-1]) if len(parts) > 2 else ""
        super().__init__(one_line(": ".join(parts)))


def one_line(text: str) -> str:
    """``text`` as one printable line: control and other non-printable characters (a newline in
    a name from a file, an escape sequence) are shown escaped, runs of spaces collapsed."""
    text = "".join(ch if ch.isprintable() else ascii(ch)[1:-1] for ch in str(text))
    return " ".join(text.split())


class UsageError(HkmuError):
    """A command-line argument that cannot be used (``--grid: must be in [2, 101], got 401``)."""


class DataFileError(HkmuError, ValueError):
    """A data file (measurements, commands, targets, tolerances) that cannot be used."""
