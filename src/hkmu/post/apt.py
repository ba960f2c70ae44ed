"""Reading CAM cutter-location programs: APT CLDATA text (ISO 4343 / CLSF listings).

:func:`read_cl` (a file) and :func:`parse_cl` (text) return a :class:`ClProgram`: the tool points
(m, worktable frame) and unit tool axes, one row per point, with the move reaching each point
(rapid or feed, the feed in m/min, the source line), and the other records as :class:`Event` s,
carried comments and notes.

The text.  A *record* is ``MAJOR/arg, arg, ...`` or a bare major word (``RAPID``, ``FINI``); words
are case-insensitive, blanks around ``/`` and ``,`` are allowed, and a record may follow a
listing's sequence number (``  120 GOTO/...``).  ``$$`` starts a comment: a line holding only a
comment (or a sequence number and a comment) is an event of kind ``"comment"``, and so is a
comment after a record (placed just before the record's own event or point).  A line whose text
before any ``$$`` ends with ``$`` is continued by the next line: the pieces are joined as written,
without the ``$`` and the next line's leading blanks; the record's line is its first line.  Blank
lines are ignored; text that cannot be a record (a CAM banner, a line starting with a non-letter,
blank-separated words without ``/``) is listed in ``skipped``, as is every non-blank line after
``FINI`` or ``END``.

Motion.  ``GOTO/x,y,z[,i,j,k]`` is a point (without an axis: the last one, at first ``(0, 0, 1)``);
``FROM/...`` a start point reached by a rapid move; ``GODLTA/dx,dy,dz`` (``GODLTA/d``: along the
tool axis) a point relative to the current one.  ``RAPID`` makes the next point (only that one) a
rapid move.  ``FEDRAT/f[,MMPM|IPM]`` (or the word first) sets the feed, without a word in the
program's units per minute; feeds per revolution are refused.

``CIRCLE/xc,yc,zc,i,j,k,r,...`` and the ``GOTO`` of its end point (other records may come between,
not another motion) are the arc from the current point to that end point about the axis through
``c`` along ``n = (i, j, k)``, counter-clockwise about ``n`` (the right-hand rule, as in APT); an
end at the start's angle makes a full circle.  Both ends must be at ``r`` from the axis (to
``1e-3 r`` or 1 um, the larger).  The height along ``n`` (a helical arc) and the distance from the
axis go linearly with the angle from the start's to the end's (no step at the ends).  The arc
becomes equal angular steps of chord error ``r (1 - cos(dtheta / 2)) <= chord_tol_m`` (at most a
quarter turn each), the tool axis going by slerp from the start's to the end's with the angle
fraction; the last point is exactly the ``GOTO``'s.  All the arc's points, its end included, have
``arc`` set (the move to them is a chord), the ``GOTO``'s line and feed.

Other records.  ``UNITS/MM|INCHES|INCH``.  Events (``kind``: ``values``): ``SPINDL`` ("spindle":
``(rpm or None, "CLW"|"CCLW"|"ON"|"OFF")``, a speed without a direction is ``CLW``), ``COOLNT``
("coolant": its words), ``LOADTL/n`` and ``LOAD/TOOL,n`` ("tool": ``(n,)``), ``CUTTER`` ("cutter":
its numbers, lengths in m, but the 5th and 6th of the 7-parameter cutter are angles and stay in
degrees), ``TLDATA`` ("tldata": its numbers as written), ``MULTAX`` ("multax": ``("ON",)`` when
bare), ``TOOL PATH/`` and ``TOOL_PATH/`` ("tool_path"), ``PAINT`` ("paint"), ``END-OF-PATH``
("end_of_path": ``()``), ``STOP``, ``OPSTOP`` ("stop": the word).  ``PARTNO`` sets ``partno``;
``MSYS`` is named in ``notes``, not applied.  Any other record (``PPRINT``, ``INSERT``, unknown
words) is carried through as a comment (``carried``, its word in ``unknown``); those moving or
transforming the tool path (:data:`PATH_WORDS`) are also named in ``notes``: the points are used
as written.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NoReturn

import numpy as np

from hkmu.core.exceptions import DataFileError
from hkmu.core.screws import slerp

UNIT_M = {"MM": ("mm", 0.001), "INCHES": ("inch", 0.0254), "INCH": ("inch", 0.0254)}
"""The ``UNITS`` words: the units' name and metres per unit."""
FEED_M_PER_MIN = {"MMPM": 0.001, "IPM": 0.0254}
"""The ``FEDRAT`` units words: (m/min) per (unit/min)."""
AXIS_LENGTH_TOL = 1e-3
"""A programmed tool axis is normalised if its length is within this of 1, else refused."""
RADIUS_RTOL, RADIUS_ATOL_M = 1e-3, 1e-6
"""An arc's ends are at its radius ``r`` to the larger of ``RADIUS_RTOL r`` and ``RADIUS_ATOL_M``."""
FULL_CIRCLE_M = 1e-9
"""An arc whose end is within this (along the circle) of its start's angle is a full circle, m."""
MAX_ARC_POINTS = 1_000_000
"""Most points one CIRCLE may become (a tighter chord tolerance is refused)."""
MAX_COORDINATE_M = 1e3
"""Largest |component| of a point and a circle's centre, largest radius, m."""
PATH_WORDS = frozenset({"TRACUT", "COPY", "INDEX", "ORIGIN", "TRANS", "ROTABL", "ROTHED", "ROTATE", "GOHOME",
                        "CYCLE"})
"""Carried records that move or transform the tool path (unless ``/OFF``, ``/NOMORE``): also named in ``notes``."""
_BARE_CARRIED = frozenset({"GOHOME", "NOPS", "REWIND", "OPSKIP", "PPRINT", "INSERT"})
_MOTION_WORDS = frozenset({"GOTO", "FROM", "GODLTA", "CIRCLE", "FEDRAT"})
_RECORD = re.compile(r"(?:\d+\s+)?([A-Za-z][A-Za-z0-9_-]*)\s*(/?)\s*(.*)")
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_TOOL_PATH = re.compile(r"PATH\s*/\s*(.*)", re.IGNORECASE)
_STOP = object()


@dataclass(frozen=True)
class Event:
    """A record of the program that is not a point, at its place in the program.

    Attributes
    ----------
    index : int
        The event applies before point ``index`` (``len(program)``: after the last point).
    line : int
        Source line (1-based) of the record's first physical line.
    kind : str
        ``"spindle"``, ``"coolant"``, ``"tool"``, ``"stop"``, ``"comment"``, ``"multax"``,
        ``"tool_path"``, ``"end_of_path"``, ``"paint"``, ``"cutter"`` or ``"tldata"``.
    text : str
        The record as written (one line, continuations joined; a comment from its ``$$``).
    values : tuple
        Numbers (float) and words (str); for each kind see the module docstring; a comment's text.
    """

    index: int
    line: int
    kind: str
    text: str
    values: tuple


@dataclass(frozen=True, eq=False)
class ClProgram:
    """A cutter-location program: its points with the moves reaching them, events and notes.

    Attributes
    ----------
    source : str
        The file name (or the ``source`` given to :func:`parse_cl`).
    units : str
        ``"mm"`` or ``"inch"``: the units applied (the program's ``UNITS``, else the argument).
    point : ndarray, shape (N, 3)
        Tool points, m, in the worktable frame (the ``origin`` added).
    axis : ndarray, shape (N, 3)
        Unit tool axes in the CAM sense: from the tool tip towards the spindle.
    rapid : ndarray of bool, shape (N,)
        The point is reached by a rapid move.
    feed : ndarray, shape (N,)
        Programmed feed of the move to the point, m/min; NaN for a rapid move or before any FEDRAT.
    line : ndarray of int, shape (N,)
        Source line (1-based) of the record that produced the point (an arc's: its GOTO's).
    arc : ndarray of bool, shape (N,)
        The move to the point is a chord of a linearised CIRCLE.
    events : tuple of Event
        In program order.
    carried : tuple of (int, str)
        Records not applied, carried through as comments: (line, text as written).
    unknown : tuple of str
        The distinct major words of ``carried``, sorted.
    skipped : tuple of int
        Lines of listing text that is not a record.
    notes : tuple of str
        What was reported, not applied (MSYS, records changing the path, a units conflict).
    partno : str or None
        The ``PARTNO`` text.
    """

    source: str
    units: str
    point: np.ndarray
    axis: np.ndarray
    rapid: np.ndarray
    feed: np.ndarray
    line: np.ndarray
    arc: np.ndarray
    events: tuple
    carried: tuple
    unknown: tuple
    skipped: tuple
    notes: tuple
    partno: str | None

    def __len__(self) -> int:
        return len(self.point)


class _State:
    """What the scan of the records collects, in the program's units (converted at the end)."""

    def __init__(self, source: str):
        self.source, self.line, self.text = source, 0, ""
        self.pts: list[list[float]] = []
        self.axs: list[list[float]] = []
        self.lines: list[int] = []
        self.rapid: list[bool] = []
        self.feed_id: list[int] = []  # index in feeds, -1 before any FEDRAT
        self.feeds: list[tuple[float, str | None]] = []  # (value, MMPM | IPM | None)
        self.axis, self.cur_feed, self.rapid_next = [0.0, 0.0, 1.0], -1, False
        self.circle: tuple | None = None  # (line, centre, normal, radius) waiting for its GOTO
        self.arcs: list[tuple] = []  # (end point index, circle line, centre, normal, radius)
        self.events: list[tuple] = []  # (point index, line, kind, text, values)
        self.carried: list[tuple[int, str]] = []
        self.unknown: set[str] = set()
        self.skipped: list[int] = []
        self.notes: list[str] = []
        self.units: tuple[str, int] | None = None  # (word, line) of the first UNITS record
        self.partno: str | None = None

    def fail(self, message: str, line: int | None = None) -> NoReturn:
        raise DataFileError(self.source, f"line {self.line if line is None else line}", message)

    def event(self, kind: str, values: tuple) -> None:
        self.events.append((len(self.pts), self.line, kind, self.text, values))

    def add(self, xyz: list[float], rapid: bool) -> None:
        """Append a point (reached by a rapid move if ``rapid`` or after RAPID)."""
        self.pts.append(xyz)
        self.axs.append(self.axis)
        self.lines.append(self.line)
        self.rapid.append(rapid or self.rapid_next)
        self.feed_id.append(self.cur_feed)
        self.rapid_next = False

    def no_circle(self, word: str) -> None:
        if self.circle is not None:
            self.fail(f"the CIRCLE is not followed by a GOTO of its end point ({word} at line {self.line})",
                      self.circle[0])


def read_cl(path: str | Path, *, units: str | None = None, origin=(0.0, 0.0, 0.0),
            chord_tol_m: float = 2e-6) -> ClProgram:
    """Read a CL file (APT CLDATA text); see :func:`parse_cl`.

    Text that is not UTF-8 (and has no NUL byte) is read as Latin-1, with a note.

    Raises
    ------
    DataFileError
        ``<path>: cannot read (...)`` for a missing file, a folder or binary data; else as
        :func:`parse_cl`.
    """
    source = str(path)
    try:
        data = Path(path).read_bytes()
    except IsADirectoryError:
        raise DataFileError(source, "cannot read (a folder, not a CL file)") from None
    except OSError as exc:
        raise DataFileError(source, f"cannot read ({exc.strerror or exc})") from None
    nul = data.find(b"\0")
    if nul >= 0:
        raise DataFileError(source, f"cannot read (not text: a NUL byte at offset {nul})")
    note = None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        text = data.decode("latin-1")
        note = f"not UTF-8 (byte 0x{data[exc.start]:02x} at offset {exc.start}): read as Latin-1"
    program = parse_cl(text, source, units=units, origin=origin, chord_tol_m=chord_tol_m)
    return program if note is None else replace(program, notes=(note, *program.notes))


def parse_cl(text: str, source: str = "<cl>", *, units: str | None = None, origin=(0.0, 0.0, 0.0),
             chord_tol_m: float = 2e-6) -> ClProgram:
    """Parse APT CLDATA text (see the module docstring for the records).

    Parameters
    ----------
    text : str
        The program.
    source : str
        Its name in messages and in ``ClProgram.source``.
    units : {"mm", "inch"} or None
        The units of a program without a ``UNITS`` record (the record wins, with a note).
    origin : array_like, shape (3,)
        The part zero in the worktable frame, m: added to every point.
    chord_tol_m : float
        Largest chord error of a linearised arc, m (> 0).

    Returns
    -------
    ClProgram

    Raises
    ------
    DataFileError
        ``<source>: line N: <why>`` for a malformed record (naming the field), a non-unit or
        non-finite tool axis, a non-finite point, a CIRCLE without its GOTO or whose ends are
        off the circle; ``<source>: UNITS: ...`` without units; a program without points.
    ValueError
        ``units``, ``origin`` or ``chord_tol_m`` not allowed.
    """
    units = _check_arguments(units, origin, chord_tol_m)
    st = _State(source)
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    last = _scan(st, lines)
    if last is not None:
        st.skipped.extend(n for n in range(last + 1, len(lines) + 1) if lines[n - 1].strip())
    if st.circle is not None:
        st.fail("the CIRCLE is not followed by a GOTO of its end point (the program ends)", st.circle[0])
    if not st.pts:
        raise DataFileError(source, "no GOTO record (the program has no tool points)")
    name, scale = _program_units(st, units)
    cols, index = _columns(st, scale, chord_tol_m)
    cols["point"] += np.asarray(origin, dtype=float)
    for col in cols.values():
        col.setflags(write=False)
    events = tuple(Event(int(index[i]), ln, kind, text_, _scaled(kind, values, scale))
                   for i, ln, kind, text_, values in st.events)
    return ClProgram(source, name, **cols, events=events, carried=tuple(st.carried),
                     unknown=tuple(sorted(st.unknown)), skipped=tuple(st.skipped), notes=tuple(st.notes),
                     partno=st.partno)


def _check_arguments(units, origin, chord_tol_m) -> str | None:
    if units is not None:
        u = str(units).lower()
        if u not in ("mm", "inch", "inches"):
            raise ValueError(f"units must be 'mm' or 'inch', got {units!r}")
        units = "inch" if u == "inches" else u
    o = np.asarray(origin, dtype=float)
    if o.shape != (3,) or not np.all(np.isfinite(o)):
        raise ValueError(f"origin must be 3 finite numbers (m), got {origin!r}")
    if not (math.isfinite(chord_tol_m) and chord_tol_m > 0):
        raise ValueError(f"chord_tol_m must be a finite number > 0, got {chord_tol_m!r}")
    return units


# ---------------------------------------------------------------------------------------
# Lines to records
# ---------------------------------------------------------------------------------------


def _logical(st: _State, lines: list[str]):
    """Yield ``(first, last, content, comments)`` per record (``content`` None: a comment line).

    ``comments``: ``(line, text, as written)`` of the ``$$`` comments on the record's lines.
    """
    parts: list[str] = []
    comments: list[tuple[int, str, str]] = []
    first = 0
    for n, raw in enumerate(lines, 1):
        s = raw.strip()
        if not s:
            continue
        comment = None
        if "$" in s:
            i = s.find("$$")
            if i >= 0:
                comment = (n, s[i + 2:].strip(), s[i:])
                s = s[:i].rstrip()
                if not s or s.isdigit():
                    yield n, n, None, (comment,)
                    continue
            if s.endswith("$"):
                first = first if parts else n
                parts.append(s[:-1])
                comments += [comment] if comment else []
                continue
        if parts:
            parts.append(s)
            comments += [comment] if comment else []
            yield first, n, "".join(parts), tuple(comments)
            parts, comments = [], []
        else:
            yield n, n, s, () if comment is None else (comment,)
    if parts:
        st.fail("the record is continued ($) past the end of the file", first)


def _scan(st: _State, lines: list[str]) -> int | None:
    """Apply the records in order; the last line of FINI/END, or None at the end of the text."""
    for first, last, content, comments in _logical(st, lines):
        for ln, text, raw in comments:
            st.events.append((len(st.pts), ln, "comment", raw, (text,)))
        if content is None:
            continue
        st.line = first
        m = _RECORD.match(content)
        if m is None:
            st.skipped.append(first)
            continue
        word, slash, rest = m.groups()
        st.text = content[m.start(1):]
        major = word.upper()
        if major == "GOTO" and slash:
            _goto(st, slash, rest)
        elif _dispatch(st, major, slash, rest) is _STOP:
            return last
    return None


def _dispatch(st: _State, major: str, slash: str, rest: str):
    if not slash and rest:
        _words_and_text(st, major, rest)
        return None
    handler = _HANDLERS.get(major)
    if handler is not None:
        return handler(st, slash, rest)
    if slash or major in _BARE_CARRIED:
        _carry(st, major, rest)
    else:
        st.skipped.append(st.line)
    return None


def _words_and_text(st: _State, major: str, rest: str) -> None:
    """A word and blank-separated text: PARTNO, PPRINT, INSERT, TOOL PATH/; else not a record.

    A motion word followed by a number (``GOTO 1,2,3``) is a malformed record, not listing text.
    """
    if major == "PARTNO":
        _partno(st, "/", rest)
    elif major in ("PPRINT", "INSERT"):
        _carry(st, major, rest)
    elif major == "TOOL" and (m := _TOOL_PATH.match(rest)):
        _HANDLERS["TOOL_PATH"](st, "/", m.group(1))
    elif major in _MOTION_WORDS and rest[0] in "0123456789+-.":
        st.fail(f"{major} needs a / before its arguments")
    else:
        st.skipped.append(st.line)


def _carry(st: _State, major: str, rest: str) -> None:
    st.carried.append((st.line, st.text))
    st.unknown.add(major)
    if major in PATH_WORDS and rest.strip().upper() not in ("OFF", "NOMORE"):
        st.notes.append(f"{st.text} at line {st.line} moves or transforms the tool path; it is carried as a "
                        "comment, not applied (the points are used as written)")


def _fields(st: _State, major: str, slash: str, rest: str, what: str = "arguments") -> list[str]:
    if not slash or not rest.strip():
        st.fail(f"{major} needs {what} after /")
    return rest.split(",")


def _number(st: _State, major: str, i: int, field: str) -> float:
    """Field ``i`` (1-based) of a record as a finite number."""
    f = field.strip()
    if not _NUMBER.fullmatch(f):
        st.fail(f"{major} field {i} must be a number, got {f!r}")
    value = float(f)
    if not math.isfinite(value):
        st.fail(f"{major} field {i} must be a finite number, got {f!r}")
    return value


def _numbers(st: _State, major: str, rest: str) -> list[float]:
    """The fields of ``rest`` as numbers (fast: ``float`` on each; else the bad field is named).

    ``nan`` and ``inf`` pass here: the points and axes are checked together at the end.
    """
    fields = rest.split(",")
    if "_" not in rest:  # float() takes 1_000, a CL file does not
        try:
            return list(map(float, fields))
        except ValueError:
            pass
    return [_number(st, major, i, f) for i, f in enumerate(fields, 1)]


def _value(field: str):
    """A field of an event: a float if it is a number, else the text as written (stripped)."""
    f = field.strip()
    return float(f) if _NUMBER.fullmatch(f) else f


# ---------------------------------------------------------------------------------------
# Motion records
# ---------------------------------------------------------------------------------------


def _goto(st: _State, slash: str, rest: str, major: str = "GOTO") -> None:
    """``GOTO`` (ending a waiting CIRCLE's arc) or ``FROM`` (a rapid point): x,y,z[,i,j,k]."""
    if major != "GOTO":
        st.no_circle(major)
    if not slash or not rest.strip():
        st.fail(f"{major} needs x,y,z[,i,j,k] after /")
    v = _numbers(st, major, rest)
    if len(v) == 6:
        st.axis = v[3:]
    elif len(v) != 3:
        st.fail(f"{major} needs 3 or 6 numbers, got {len(v)}")
    if st.circle is not None:
        line, centre, normal, radius = st.circle
        if st.rapid_next:
            st.fail("a RAPID move cannot be a CIRCLE arc (RAPID before its GOTO)", line)
        st.arcs.append((len(st.pts), line, centre, normal, radius))
        st.circle = None
    st.add(v[:3], major == "FROM")


def _godlta(st: _State, slash: str, rest: str) -> None:
    """``GODLTA/dx,dy,dz`` or ``GODLTA/d`` (along the current tool axis): a point relative to the last."""
    st.no_circle("GODLTA")
    v = _numbers(st, "GODLTA", ",".join(_fields(st, "GODLTA", slash, rest, "dx,dy,dz or d")))
    if not st.pts:
        st.fail("GODLTA needs a current point (no point before it)")
    if len(v) == 1:
        norm = math.hypot(*st.axis)
        if not abs(norm - 1.0) <= AXIS_LENGTH_TOL:
            st.fail(f"GODLTA/d needs a unit tool axis, its length is {norm:.6g}")
        v = [v[0] * a / norm for a in st.axis]
    elif len(v) != 3:
        st.fail(f"GODLTA needs 1 or 3 numbers, got {len(v)}")
    st.add([p + d for p, d in zip(st.pts[-1], v, strict=True)], False)


def _fedrat(st: _State, slash: str, rest: str) -> None:
    number, word = None, None
    for i, f in enumerate(_fields(st, "FEDRAT", slash, rest, "a feed"), 1):
        u = f.strip().upper()
        if u in ("MMPM", "IPM", "MMPR", "IPR"):
            if word is not None:
                st.fail(f"FEDRAT has two units words ({word}, {u})")
            word = u
        elif number is not None:
            st.fail(f"FEDRAT needs one number, field {i} is another ({f.strip()!r})")
        elif _NUMBER.fullmatch(u):
            number = float(u)
        else:
            st.fail(f"FEDRAT field {i} must be a number or MMPM or IPM, got {f.strip()!r}")
    if number is None:
        st.fail("FEDRAT needs a feed (a number)")
    if word in ("MMPR", "IPR"):
        st.fail(f"FEDRAT/...,{word}: a feed per revolution is not supported; program the feed per minute "
                "(MMPM or IPM)")
    if not (math.isfinite(number) and number > 0):
        st.fail(f"FEDRAT: the feed must be a finite number > 0, got {number:g}")
    st.feeds.append((number, word))
    st.cur_feed = len(st.feeds) - 1


def _circle(st: _State, slash: str, rest: str) -> None:
    st.no_circle("CIRCLE")
    fields = _fields(st, "CIRCLE", slash, rest, "xc,yc,zc,i,j,k,r")
    if len(fields) < 7:
        st.fail(f"CIRCLE needs at least 7 numbers (xc, yc, zc, i, j, k, r), got {len(fields)}")
    v = [_number(st, "CIRCLE", i, f) for i, f in enumerate(fields[:7], 1)]
    if not math.hypot(*v[3:6]) > 0:
        st.fail("CIRCLE: the axis (i, j, k) must not be zero")
    if not v[6] > 0:
        st.fail(f"CIRCLE: the radius must be > 0, got {v[6]:g}")
    if not st.pts:
        st.fail("CIRCLE needs a current point to start from (no point before it)")
    if st.rapid_next:
        st.fail("a RAPID move cannot be a CIRCLE arc")
    st.circle = (st.line, v[:3], v[3:6], v[6])


def _units(st: _State, slash: str, rest: str) -> None:
    fields = _fields(st, "UNITS", slash, rest, "MM or INCHES")
    word = fields[0].strip().upper()
    if len(fields) != 1 or word not in UNIT_M:
        st.fail(f"UNITS must be MM, INCHES or INCH, got {rest.strip()!r}")
    if st.units is None:
        st.units = (word, st.line)
    elif UNIT_M[word][0] != UNIT_M[st.units[0]][0]:
        st.fail(f"UNITS/{word} disagrees with UNITS/{st.units[0]} at line {st.units[1]} (one unit per program)")


# ---------------------------------------------------------------------------------------
# Events and other records
# ---------------------------------------------------------------------------------------


def _event(kind: str, major: str, numbers: bool = False, bare: tuple | None = None, lead: bool = False):
    """A handler making an event of ``kind`` from the fields' values (``numbers``: only the numbers;
    ``lead``: after the word itself); without fields ``bare`` (None: refused)."""

    def handler(st: _State, slash: str, rest: str) -> None:
        if bare is not None and not rest.strip():
            st.event(kind, bare)
            return
        values = tuple(_value(f) for f in _fields(st, major, slash, rest))
        if numbers:
            values = tuple(v for v in values if isinstance(v, float))
        elif kind in ("coolant", "multax"):
            values = tuple(v.upper() if isinstance(v, str) else v for v in values)
        st.event(kind, (major, *values) if lead else values)

    return handler


def _spindl(st: _State, slash: str, rest: str) -> None:
    rpm, state = None, None
    for i, f in enumerate(_fields(st, "SPINDL", slash, rest, "a speed or ON/OFF"), 1):
        u = f.strip().upper()
        if _NUMBER.fullmatch(u):
            if rpm is None:
                rpm = _number(st, "SPINDL", i, u)
                if rpm < 0:
                    st.fail(f"SPINDL: the speed must be >= 0 rpm, got {u}")
        elif u in ("CLW", "CCLW", "ON", "OFF"):
            state = u if state in (None, "ON") else state
        elif u in ("SFM", "SMM"):
            st.fail(f"SPINDL/{u}: a constant surface speed is not supported; program the speed in RPM")
    if state is None and rpm is None:
        st.fail("SPINDL needs a speed or ON/OFF")
    st.event("spindle", (rpm, state or "CLW"))


def _tool_number(st: _State, major: str, i: int, field: str) -> int:
    n = _number(st, major, i, field)
    if n < 0 or n != int(n):
        st.fail(f"{major}: the tool number must be a whole number >= 0, got {field.strip()}")
    return int(n)


def _loadtl(st: _State, slash: str, rest: str) -> None:
    st.event("tool", (_tool_number(st, "LOADTL", 1, _fields(st, "LOADTL", slash, rest, "a tool number")[0]),))


def _load(st: _State, slash: str, rest: str) -> None:
    fields = rest.split(",")
    if slash and len(fields) >= 2 and fields[0].strip().upper() == "TOOL":
        st.event("tool", (_tool_number(st, "LOAD", 2, fields[1]),))
    else:
        _carry(st, "LOAD", rest)


def _cutter(st: _State, slash: str, rest: str) -> None:
    st.event("cutter", tuple(_number(st, "CUTTER", i, f) for i, f in enumerate(_fields(st, "CUTTER", slash, rest), 1)))


def _partno(st: _State, slash: str, rest: str) -> None:
    if st.partno is None:
        st.partno = rest.strip()
    else:
        st.notes.append(f"PARTNO at line {st.line} is a second one: the first is kept")


def _msys(st: _State, slash: str, rest: str) -> None:
    st.notes.append(f"{st.text} at line {st.line} is reported, not applied (the points are used as written)")


_HANDLERS = {
    "GOTO": _goto, "FROM": lambda st, slash, rest: _goto(st, slash, rest, "FROM"), "GODLTA": _godlta,
    "RAPID": lambda st, slash, rest: setattr(st, "rapid_next", True),
    "FEDRAT": _fedrat, "CIRCLE": _circle, "UNITS": _units, "MSYS": _msys, "PARTNO": _partno,
    "SPINDL": _spindl, "COOLNT": _event("coolant", "COOLNT"), "LOADTL": _loadtl, "LOAD": _load,
    "CUTTER": _cutter, "TLDATA": _event("tldata", "TLDATA", numbers=True),
    "MULTAX": _event("multax", "MULTAX", bare=("ON",)), "PAINT": _event("paint", "PAINT"),
    "TOOL_PATH": _event("tool_path", "TOOL PATH"),
    "END-OF-PATH": _event("end_of_path", "END-OF-PATH", bare=()),
    "END_OF_PATH": _event("end_of_path", "END_OF_PATH", bare=()),
    "STOP": _event("stop", "STOP", bare=("STOP",), lead=True),
    "OPSTOP": _event("stop", "OPSTOP", bare=("OPSTOP",), lead=True),
    "FINI": lambda *_: _STOP, "END": lambda *_: _STOP,
}
"""The handler of each major word: ``handler(state, "/" or "", the text after it)``; FINI, END: :data:`_STOP`."""


# ---------------------------------------------------------------------------------------
# The program: units, arrays, arcs
# ---------------------------------------------------------------------------------------


def _program_units(st: _State, units: str | None) -> tuple[str, float]:
    """The units' name and metres per unit: the program's UNITS record, else the argument."""
    if st.units is None:
        if units is None:
            raise DataFileError(st.source, "UNITS",
                                "the program has no UNITS record; say the units with --units mm|inch")
        return units, UNIT_M["MM" if units == "mm" else "INCH"][1]
    name, scale = UNIT_M[st.units[0]]
    if units is not None and units != name:
        st.notes.append(f"UNITS/{st.units[0]} at line {st.units[1]} is used, not --units {units}")
    return name, scale


def _columns(st: _State, scale: float, chord_tol_m: float) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The per-point arrays (before the origin) and, shape (N_scanned + 1,), each scanned point's new index."""
    point = np.array(st.pts, dtype=float) * scale
    bad = ~(np.abs(point) <= MAX_COORDINATE_M).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        st.fail(f"the point ({', '.join(f'{v:g}' for v in st.pts[i])}) must be finite and within "
                f"{MAX_COORDINATE_M:g} m", st.lines[i])
    axis = np.array(st.axs, dtype=float)
    norm = np.hypot(np.hypot(axis[:, 0], axis[:, 1]), axis[:, 2])
    bad = ~(np.abs(norm - 1.0) <= AXIS_LENGTH_TOL)
    if bad.any():
        i = int(np.argmax(bad))
        what = "finite" if not np.isfinite(norm[i]) else f"a unit vector, its length is {norm[i]:.6g}"
        st.fail(f"the tool axis must be {what}", st.lines[i])
    rapid = np.array(st.rapid, dtype=bool)
    feeds = [value * (FEED_M_PER_MIN[word] if word else scale) for value, word in st.feeds]
    feed = np.append(np.array(feeds, dtype=float), np.nan)[np.array(st.feed_id, dtype=int)]
    feed[rapid] = np.nan
    cols = {"point": point, "axis": axis / norm[:, None], "rapid": rapid, "feed": feed,
            "line": np.array(st.lines, dtype=int), "arc": np.zeros(len(point), dtype=bool)}
    if not st.arcs:
        return cols, np.arange(len(point) + 1)
    return _expand_arcs(st, scale, chord_tol_m, cols)


def _scaled(kind: str, values: tuple, scale: float) -> tuple:
    """CUTTER numbers to m (its 5th and 6th, the 7-parameter cutter's angles, stay in degrees)."""
    if kind != "cutter":
        return values
    return tuple(v if i in (4, 5) else v * scale for i, v in enumerate(values))


def _expand_arcs(st: _State, scale: float, chord_tol_m: float, cols: dict[str, np.ndarray]):
    """``cols`` with each arc's end point replaced by the arc's points; each old point's new index."""
    out: dict[str, list[np.ndarray]] = {key: [] for key in cols}
    prev = 0
    ends, inserted = [], []
    for end, circle_line, centre, normal, radius in st.arcs:
        p, a = _arc_points(st, circle_line, cols["point"][end - 1:end + 1], cols["axis"][end - 1:end + 1],
                           np.array(centre, dtype=float) * scale, np.array(normal, dtype=float), radius * scale,
                           chord_tol_m)
        k = len(p)
        new = {"point": p, "axis": a, "rapid": np.zeros(k, bool), "feed": np.full(k, cols["feed"][end]),
               "line": np.full(k, cols["line"][end]), "arc": np.ones(k, bool)}
        for key, col in cols.items():
            out[key] += [col[prev:end], new[key]]
        prev = end + 1
        ends.append(end)
        inserted.append(k - 1)
    old = np.arange(len(cols["point"]) + 1)
    before = np.concatenate([[0], np.cumsum(inserted)])[np.searchsorted(ends, old, side="left")]
    return {key: np.concatenate([*out[key], col[prev:]]) for key, col in cols.items()}, old + before


def _arc_points(st: _State, circle_line: int, ends, axes, c, n, r: float, chord_tol_m: float):
    """The points (k, 3), m, and unit axes (k, 3) of the arc from ``ends[0]`` to ``ends[1]`` about ``(c, n)``.

    Counter-clockwise about ``n``, ``k`` equal angular steps of chord error ``<= chord_tol_m``; the
    last point and axis are ``ends[1]`` and ``axes[1]`` (``axes``: the unit axes at the ends).
    """
    (p0, p1), (a0, a1) = ends, axes
    if not ((np.abs(c) <= MAX_COORDINATE_M).all() and r <= MAX_COORDINATE_M):
        st.fail(f"CIRCLE: the centre and radius must be within {MAX_COORDINATE_M:g} m", circle_line)
    n = n / math.hypot(*n)
    u0, u1 = p0 - c, p1 - c
    h0, h1 = float(u0 @ n), float(u1 @ n)
    v0, v1 = u0 - h0 * n, u1 - h1 * n
    rho0, rho1 = float(np.linalg.norm(v0)), float(np.linalg.norm(v1))
    tol = max(RADIUS_RTOL * r, RADIUS_ATOL_M)
    for name, dist in (("start", rho0), ("end", rho1)):
        if not (abs(dist - r) <= tol and dist > 0):
            st.fail(f"CIRCLE: the arc's {name} point is {dist:.6g} m from the circle's axis, not at its radius "
                    f"{r:.6g} m (to {tol:.2g} m)", circle_line)
    e0 = v0 / rho0
    w = np.cross(n, e0)
    theta = math.atan2(float(v1 @ w), float(v1 @ e0)) % (2.0 * math.pi)
    if min(theta, 2.0 * math.pi - theta) * r <= FULL_CIRCLE_M:
        theta = 2.0 * math.pi
    ratio = chord_tol_m / (2.0 * r)  # sagitta r (1 - cos(d/2)) = 2 r sin^2(d/4) <= tol
    step = min(4.0 * math.asin(math.sqrt(ratio)) * (1.0 - 1e-9) if ratio < 1.0 else math.pi, math.pi / 2)
    k = max(1, math.ceil(theta / step))
    if k > MAX_ARC_POINTS:
        st.fail(f"CIRCLE: the arc needs {k:,} points at a chord tolerance of {chord_tol_m:g} m "
                f"(at most {MAX_ARC_POINTS:,})", circle_line)
    t = np.arange(1, k + 1) / k
    ang = (theta * t)[:, None]
    rho = (rho0 + (rho1 - rho0) * t)[:, None]
    h = (h0 + (h1 - h0) * t)[:, None]
    pts = c + h * n + rho * (np.cos(ang) * e0 + np.sin(ang) * w)
    pts[-1] = p1
    tool = _slerp(st, circle_line, a0, a1, t)
    tool[-1] = a1
    return pts, tool


def _slerp(st: _State, circle_line: int, a0, a1, t: np.ndarray) -> np.ndarray:
    """Unit vectors (k, 3) from unit ``a0`` (t = 0) to ``a1`` (t = 1) along their great circle."""
    omega = math.atan2(float(np.linalg.norm(np.cross(a0, a1))), float(a0 @ a1))
    if math.pi - omega < 1e-6:
        st.fail("CIRCLE: the tool axis turns by 180 deg along the arc (its interpolation is undefined)", circle_line)
    return slerp(np.broadcast_to(a0, (len(t), 3)), np.broadcast_to(a1, (len(t), 3)), t)[0]
