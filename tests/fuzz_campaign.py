"""Fuzz campaign: mutated machine files through ``load_machine``, ``info``, ``ik`` and ``accuracy``.

Run by hand (it is not part of the test suite; ``tests/test_fuzz.py`` runs a small budget of the
same mutations there)::

    python tests/fuzz_campaign.py --files 5000 --workers 2

Every mutated file goes through ``load_machine`` and ``hkmu info``, ``hkmu ik`` and, when the file
loads, a small ``hkmu accuracy --method exact --grid 3``.  A run is *good* when it ends in exit 0,
or in exit 2 with exactly one line ``hkmu: error: ...`` on stderr.  The script prints the counts of
exit codes, tracebacks (an exception escaping ``main``), hangs (a run over ``--timeout`` seconds),
multi-line errors, error lines that do not name the file, and Python warnings on stderr, with one
example of each kind of failure; it exits 1 when any run was not good.

Each case runs in-process in one of ``--workers`` worker processes under an alarm; a worker that
does not answer within twice the timeout is counted as a hang and replaced.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import copy
import datetime
import io
import json
import math
import os
import random
import signal
import sys
import tempfile
import time
import tomllib
import warnings
from pathlib import Path

# ---------------------------------------------------------------------------------------
# TOML writer (enough for machine files: tables, arrays of tables, inline values)
# ---------------------------------------------------------------------------------------


def toml_string(s: str) -> str:
    """A TOML basic string; control characters are escaped so that the parsed value holds them."""
    out = ['"']
    for ch in s:
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def toml_key(k: str) -> str:
    if k and all(c.isascii() and (c.isalnum() or c in "_-") for c in k):
        return k
    return toml_string(k)


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return toml_string(v)
    if isinstance(v, (datetime.date, datetime.time)):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{toml_key(str(k))} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v).__name__)


def dump_toml(data: dict) -> str:
    """TOML text of a parsed document: top-level tables as ``[t]``, arrays of tables as ``[[t]]``."""
    head, tail = [], []
    for k, v in data.items():
        key = toml_key(str(k))
        if isinstance(v, dict):
            tail.append(f"[{key}]")
            tail.extend(f"{toml_key(str(kk))} = {toml_value(vv)}" for kk, vv in v.items())
        elif isinstance(v, list) and v and all(isinstance(t, dict) for t in v):
            for t in v:
                tail.append(f"[[{key}]]")
                tail.extend(f"{toml_key(str(kk))} = {toml_value(vv)}" for kk, vv in t.items())
        else:
            head.append(f"{key} = {toml_value(v)}")
    return "\n".join(head + tail) + "\n"


# ---------------------------------------------------------------------------------------
# Mutations: each takes a random.Random and returns the bytes of a machine file
# ---------------------------------------------------------------------------------------


def reference_text() -> str:
    from hkmu.geometry.machine_file import reference_machine_path

    return reference_machine_path().read_text(encoding="utf-8")


_REFERENCE: dict = {}


def _reference() -> tuple[str, dict]:
    if not _REFERENCE:
        text = reference_text()
        _REFERENCE["text"], _REFERENCE["data"] = text, tomllib.loads(text)
    return _REFERENCE["text"], copy.deepcopy(_REFERENCE["data"])


def _paths(obj, prefix=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield prefix + (i,)
            yield from _paths(v, prefix + (i,))


def _get(obj, path):
    for p in path:
        obj = obj[p]
    return obj


def _set(obj, path, value):
    _get(obj, path[:-1])[path[-1]] = value


def _pick(rng: random.Random, data, want=lambda v: True):
    paths = [p for p in _paths(data) if want(_get(data, p))]
    return rng.choice(paths) if paths else None


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


ODD_VALUES = ["x", "", 0, -1, 1.5, True, False, [], {}, [1, 2], [0.0, 0.0, 0.0], {"a": 1}, ["d5", 4], [[1]],
              datetime.date(2024, 1, 1), "PRU", "1", [""], ["", "", ""]]
ODD_NUMBERS = [math.nan, math.inf, -math.inf, 1e300, -1e300, 1e200, 10 ** 400, -(10 ** 400), 0, 0.0, -0.0, 1e-300,
               5e-324, 1e-7, 1e4, 2 ** 63, -(2 ** 63) - 1, 123456789.0]
ODD_CHARS = ["\n", "\r", "\t", "\x00", "\x1b", "\x7f", "\u2028", "\u202e", "\ufeff", "\u00e9", "\U0001f642", " ",
             "\x85", "\u200b", "[/]", "[bold]", "[/x]", ":smile:", "%s", "{0}", "$x^{$", "<b>"]
ODD_BYTES = [b"\xff", b"\x00", b"\xc3", b"\xed\xa0\x80", b"\x80", b"\xfe\xff", b"\r", b"\x1b[31m"]


def m_delete_key(rng, data):
    path = _pick(rng, data)
    if path is not None:
        del _get(data, path[:-1])[path[-1]]
    return data


def m_change_type(rng, data):
    path = _pick(rng, data)
    if path is not None:
        _set(data, path, copy.deepcopy(rng.choice(ODD_VALUES)))
    return data


def m_bad_number(rng, data):
    path = _pick(rng, data, _is_num)
    if path is not None:
        old = _get(data, path)
        _set(data, path, rng.choice(ODD_NUMBERS + [-old, old * 1e6, old * 1e-9]))
    return data


def m_swap_range(rng, data):
    path = _pick(rng, data, lambda v: isinstance(v, list) and len(v) == 2)
    if path is not None:
        v = _get(data, path)
        _set(data, path, [v[1], v[0]] if rng.random() < 0.7 else [v[0], v[0]])
    return data


def m_vector_length(rng, data):
    path = _pick(rng, data, lambda v: isinstance(v, list) and v and not isinstance(v[0], dict))
    if path is not None:
        v = list(_get(data, path))
        r = rng.random()
        v = v[:-1] if r < 0.4 else (v + v[-1:] if r < 0.8 else [])
        _set(data, path, v)
    return data


def m_huge_vector(rng, data):
    path = _pick(rng, data, lambda v: isinstance(v, list) and len(v) == 3 and all(_is_num(c) for c in v))
    if path is not None:
        big = rng.choice([1e200, 1e155, 1e308, 1e-200, 1e-320])
        _set(data, path, rng.choice([[big, 0.0, 0.0], [big, big, 0.0], [0.0, -big, big], [1.0, 0.0, big]]))
    return data


def m_unknown_letters(rng, data):
    path = _pick(rng, data, lambda v: isinstance(v, str))
    if path is not None:
        choices = ["PRX", "PUR", "", "prU", "PRRU", "PRUS", "RRR", "x y w", "x x", "xyz", "d6", "dx_1_1",
                   "psi theta phi phi", "P R U"]
        _set(data, path, rng.choice(choices))
    return data


def m_duplicate_names(rng, data):
    limbs = data.get("limbs") or []
    axes = (data.get("serial") or {}).get("axes") or []
    k = rng.randrange(3)
    if k == 0 and len(limbs) >= 2:
        limbs[rng.randrange(len(limbs))]["name"] = rng.choice(["1", "2", "3", "4", "5", "d4", "01"])
    elif k == 1 and len(axes) >= 2:
        axes[rng.randrange(len(axes))]["name"] = rng.choice(["d4", "d5", "d1", "d3", "4", "x", ""])
    else:
        data.setdefault("serial", {})["chain_order"] = rng.choice([["d5", "d5"], ["d4"], ["d4", "d5", "d4"],
                                                                   ["d5", 4], [], "d5", ["d6", "d4"]])
    return data


def m_unicode(rng, data):
    ch = rng.choice(ODD_CHARS)
    if rng.random() < 0.5:
        path = _pick(rng, data, lambda v: isinstance(v, str))
        if path is not None:
            s = _get(data, path)
            i = rng.randrange(len(s) + 1)
            _set(data, path, s[:i] + ch + s[i:])
    else:
        path = _pick(rng, data, lambda v: isinstance(v, dict) and v)
        if path is not None or isinstance(data, dict):
            table = _get(data, path) if path is not None else data
            key = rng.choice(list(table))
            table[key + ch if rng.random() < 0.5 else ch + key] = table.pop(key)
    return data


def m_empty_errors(rng, data):
    holders = [t for t in (data.get("limbs") or []) if isinstance(t, dict)]
    if isinstance(data.get("serial"), dict):
        holders.append(data["serial"])
    if holders:
        t = rng.choice(holders)
        n = len(t.get("errors") or []) or rng.choice([3, 5, 6])
        r = rng.random()
        if r < 0.5:
            t["errors"] = [""] * n
        elif r < 0.8:
            errs = list(t.get("errors") or [""] * n)
            errs[rng.randrange(len(errs))] = ""
            t["errors"] = errs
        else:
            t["errors"] = [" "] * rng.choice([0, 1, n - 1, n + 1])
    return data


def m_tolerances(rng, data):
    tol = data.setdefault("tolerances", {})
    key = rng.choice(["position_m", "angle_deg", "zero_offset_m", "sigma_fraction", "errors"])
    if key == "errors":
        name = rng.choice(["dx_1_1", "dpsi_3_1", "dw_4_2", "dx_9_9", "dx_1_1\n", "dq_1_1", "dw_4_1"])
        tol["errors"] = {name: rng.choice(ODD_NUMBERS + [0.01, "big"])}
    else:
        v = rng.choice(ODD_NUMBERS)
        tol[key] = {"parallel": v, "serial": 1e-5} if rng.random() < 0.5 and key != "sigma_fraction" else v
    return data


def m_zero_tolerances(rng, data):
    """Valid files whose machine holds some or all of its errors exactly: tolerance classes at 0 or -0.0."""
    tol = data.setdefault("tolerances", {})
    for key in rng.sample(["position_m", "angle_deg", "zero_offset_m"], rng.randint(1, 3)):
        zero = rng.choice([0.0, -0.0])
        tol[key] = zero if key == "zero_offset_m" else {"parallel": zero, "serial": rng.choice([zero, 1e-5])}
    return data


def m_perturb(rng, data):
    """Plausible edits that keep the file valid more often: a number scaled or nudged, so that the
    kinematics and the error model meet unusual (unreachable, singular, skewed) machines."""
    for _ in range(rng.randint(1, 4)):
        path = _pick(rng, data, _is_num)
        if path is None:
            break
        old = _get(data, path)
        r = rng.random()
        new = old * rng.uniform(0.3, 3.0) if r < 0.4 else (old + rng.uniform(-0.3, 0.3) if r < 0.8 else -old)
        _set(data, path, float(new))
    return data


def m_tilt_axis(rng, data):
    """A direction or point turned by a random amount (skewed limbs, nearly parallel axes)."""
    path = _pick(rng, data, lambda v: isinstance(v, list) and len(v) == 3 and all(_is_num(c) for c in v))
    if path is not None:
        v = [float(c) for c in _get(data, path)]
        scale = rng.choice([1e-9, 1e-6, 1e-3, 0.1, 1.0])
        _set(data, path, [c + scale * rng.gauss(0.0, 1.0) for c in v])
    return data


STRUCTURAL = {
    "perturb": m_perturb, "tilt_axis": m_tilt_axis,
    "delete_key": m_delete_key, "change_type": m_change_type, "bad_number": m_bad_number,
    "swap_range": m_swap_range, "vector_length": m_vector_length, "huge_vector": m_huge_vector,
    "unknown_letters": m_unknown_letters, "duplicate_names": m_duplicate_names, "unicode": m_unicode,
    "empty_errors": m_empty_errors, "tolerances": m_tolerances, "zero_tolerances": m_zero_tolerances,
}


def t_truncate(rng, raw: bytes) -> bytes:
    return raw[:rng.randrange(len(raw))]


def t_byte_flips(rng, raw: bytes) -> bytes:
    b = bytearray(raw)
    for _ in range(rng.randint(1, 5)):
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
    return bytes(b)


def t_insert_bytes(rng, raw: bytes) -> bytes:
    i = rng.randrange(len(raw) + 1)
    return raw[:i] + rng.choice(ODD_BYTES) + raw[i:]


def t_deep_nesting(rng, raw: bytes) -> bytes:
    n = rng.choice([50, 500, 3000, 20000])
    inner = ("[" * n + "]" * n) if rng.random() < 0.5 else ("{a = " * n + "1" + "}" * n)
    return raw + f"\n[deep]\nx = {inner}\n".encode()


def t_lines(rng, raw: bytes) -> bytes:
    lines = raw.split(b"\n")
    i = rng.randrange(len(lines))
    if rng.random() < 0.5:
        del lines[i]
    else:
        lines.insert(i, lines[rng.randrange(len(lines))])
    return b"\n".join(lines)


def t_big(rng, raw: bytes) -> bytes:
    return raw + b"# " + b"x" * rng.choice([10_000, 2_000_000]) + b"\n"


TEXTUAL = {"truncate": t_truncate, "byte_flips": t_byte_flips, "insert_bytes": t_insert_bytes,
           "deep_nesting": t_deep_nesting, "lines": t_lines, "big": t_big}

MUTATIONS = tuple(STRUCTURAL) + tuple(TEXTUAL) + ("combined",)
"""Names of the mutation kinds, structural (on the parsed tables) then textual (on the bytes)."""


def mutate(kind: str, rng: random.Random) -> bytes:
    """Bytes of the shipped machine file after one mutation of ``kind`` drawn with ``rng``."""
    text, data = _reference()
    if kind in TEXTUAL:
        base = text.encode() if rng.random() < 0.6 else dump_toml(data).encode()
        return TEXTUAL[kind](rng, base)
    kinds = [kind] if kind != "combined" else rng.sample(sorted(STRUCTURAL), rng.randint(2, 3))
    for k in kinds:
        data = STRUCTURAL[k](rng, data)
    return dump_toml(data).encode("utf-8", errors="surrogatepass")


# ---------------------------------------------------------------------------------------
# Running one case
# ---------------------------------------------------------------------------------------

POSES = ("10,20,0.05,0.07,0.26", "0,0,0,0,0.3", "-30,40,0.1,-0.17,0.15", "0,0,0,0,2", "0,0,0,0,1e20")


class Hang(Exception):
    """Raised by the alarm when a run takes longer than the timeout."""


def _alarm(signum, frame):
    raise Hang()


def run_cli(argv: list[str]) -> dict:
    """``hkmu.cli.app(argv)`` in-process: exit code, stdout, stderr and any escaping exception."""
    from hkmu.cli.app import main

    out, err = io.StringIO(), io.StringIO()
    code, exc = None, None
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
        warnings.simplefilter("always")  # as in a fresh process: every warning is shown
        try:
            code = main(argv)
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except Hang:
            raise
        except BaseException as e:  # noqa: BLE001 - a traceback is what is counted here
            exc = f"{type(e).__name__}: {e}"[:300]
    return {"code": code, "stdout": out.getvalue(), "stderr": err.getvalue(), "exception": exc}


def classify(run: dict, source: str | None = None) -> list[str]:
    """Problems of one run: ``traceback``, ``multi_line_error``, ``exit_<n>``, ``unnamed`` (an error line
    naming neither ``source`` nor an argument), ``warning``."""
    if run["exception"] is not None:
        return ["traceback"]
    problems = []
    err = run["stderr"]
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if run["code"] == 2:
        if len(lines) != 1 or not lines[0].startswith("hkmu: error: "):
            problems.append("multi_line_error")
        elif source is not None and not lines[0].startswith((f"hkmu: error: {source}: ", "hkmu: error: --")):
            problems.append("unnamed")  # names neither the file nor an argument
    elif run["code"] != 0:
        problems.append(f"exit_{run['code']}")
    if "Warning:" in err or "Traceback" in err:
        problems.append("warning" if "Traceback" not in err else "traceback")
    return problems


def check_load(path: str) -> dict:
    """``load_machine(path)``: ok, a one-line HkmuError naming the file, or an exception."""
    from hkmu.core.exceptions import HkmuError
    from hkmu.geometry.machine_file import load_machine

    err = io.StringIO()
    with contextlib.redirect_stderr(err), warnings.catch_warnings():
        warnings.simplefilter("always")
        try:
            load_machine(path)
            return {"code": 0, "stdout": "", "stderr": err.getvalue(), "exception": None, "loaded": True}
        except HkmuError as e:
            return {"code": 2, "stdout": "", "stderr": err.getvalue() + f"hkmu: error: {e}\n", "exception": None,
                    "loaded": False}
        except Hang:
            raise
        except Exception as e:  # noqa: BLE001
            return {"code": None, "stdout": "", "stderr": "", "exception": f"{type(e).__name__}: {e}"[:300],
                    "loaded": False}


MORE_COMMANDS = {
    "errors": ["errors", "--json"],
    "model": ["model", "--pose", POSES[0], "--allow-unreachable", "--json"],
    "workspace": ["workspace", "--step-deg", "10", "--step-m", "0.05", "--no-plot", "--quiet", "--json"],
    "validate": ["validate", "--poses", "2", "--quiet", "--json"],
    "identify": ["identify", "--method", "projection", "--quiet", "--json"],
    "compensate": ["compensate", "--workspace", "position", "--method", "exact", "--grid", "3", "--quiet", "--json"],
    "compensate_mc": ["compensate", "--workspace", "orientation", "--method", "mc", "--samples", "3000", "--grid", "5",
                      "--quiet", "--json"],  # the residuals' concentrated products (accuracy.concentrate_columns)
    "tolerances": ["tolerances", "--spec-um", "60", "--grid", "3", "--samples", "2000", "--no-plot", "--quiet",
                   "--json", "--out", "{out}/allocated.toml"],
}
"""With ``--more``: the other commands, run on the files that load (small sizes)."""


def run_case(path: str, out_dir: str, pose: str, accuracy: bool, plots: bool, more: bool = False
             ) -> dict[str, dict]:
    """The runs of one machine file: ``load``, ``info``, ``ik`` and (if it loads) ``accuracy``,
    and with ``more`` the commands of :data:`MORE_COMMANDS`."""
    runs = {"load": check_load(path), "info": run_cli(["info", path]), "ik": run_cli(["ik", path, "--pose", pose])}
    if accuracy and runs["load"]["loaded"]:
        argv = ["accuracy", path, "--workspace", "orientation", "--method", "exact", "--grid", "3",
                "--out", out_dir, "--quiet"]
        runs["accuracy"] = run_cli(argv + ([] if plots else ["--no-plot"]))
    if more and runs["load"]["loaded"]:
        for name, argv in MORE_COMMANDS.items():
            runs[name] = run_cli(argv[:1] + [path] + [a.replace("{out}", out_dir) for a in argv[1:]])
    return runs


# ---------------------------------------------------------------------------------------
# The campaign
# ---------------------------------------------------------------------------------------


def _worker_init():
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    signal.signal(signal.SIGALRM, _alarm)


def _work(task) -> dict:
    index, kind, seed, timeout, plots_every, workdir, more = task
    rng = random.Random(seed)
    if kind == "special":
        path = _special_file(index, workdir)
        data = None
    else:
        data = mutate(kind, rng)
        path = os.path.join(workdir, f"m{os.getpid()}.toml")
        with open(path, "wb") as f:
            f.write(data)
    out_dir = os.path.join(workdir, f"out{os.getpid()}")
    t0 = time.perf_counter()
    signal.alarm(timeout)
    try:
        runs = run_case(path, out_dir, POSES[index % len(POSES)], accuracy=True,
                        plots=plots_every > 0 and index % plots_every == 0, more=more)
        hang = False
    except Hang:
        runs, hang = {}, True
    finally:
        signal.alarm(0)
    result = {"index": index, "kind": kind, "seed": seed, "hang": hang, "seconds": time.perf_counter() - t0,
              "runs": {}}
    for name, run in runs.items():
        result["runs"][name] = {"code": run["code"], "problems": classify(run, path),
                                "stderr": run["stderr"][-400:], "exception": run["exception"]}
    if hang or any(r["problems"] for r in result["runs"].values()):
        result["sample"] = (data[:2000].decode("utf-8", "replace") if data is not None else path)
    return result


SPECIAL = ("fifo", "/dev/zero", "directory", "missing", "empty", "/proc/self/status")


def _special_file(index: int, workdir: str) -> str:
    which = SPECIAL[index % len(SPECIAL)]
    if which == "fifo":
        p = os.path.join(workdir, f"fifo{os.getpid()}")
        if not os.path.exists(p):
            os.mkfifo(p)
        return p
    if which == "directory":
        return workdir
    if which == "missing":
        return os.path.join(workdir, "no-such-file.toml")
    if which == "empty":
        p = os.path.join(workdir, "empty.toml")
        Path(p).write_bytes(b"")
        return p
    return which


def campaign(n_files: int, workers: int, timeout: int, seed: int, plots_every: int, report: Path | None,
             more: bool = False, kinds=MUTATIONS) -> int:
    rng = random.Random(seed)
    tasks = []
    with tempfile.TemporaryDirectory(prefix="hkmu-fuzz-") as workdir:
        for i in range(n_files):
            kind = "special" if i < len(SPECIAL) else kinds[i % len(kinds)]
            tasks.append((i, kind, rng.randrange(2 ** 32), timeout, plots_every, workdir, more))
        results = _run_pool(tasks, workers, timeout)
    return _report(results, report)


def _run_pool(tasks, workers, timeout):
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    results = []
    pending = list(tasks)
    t0 = time.perf_counter()
    while pending:
        pool = ctx.Pool(workers, initializer=_worker_init)
        handles = [(t, pool.apply_async(_work, (t,))) for t in pending]
        pending = []
        broken = False
        for t, h in handles:
            if broken:
                pending.append(t)
                continue
            try:
                results.append(h.get(timeout=2 * timeout + 30))
            except mp.TimeoutError:
                results.append({"index": t[0], "kind": t[1], "seed": t[2], "hang": True, "runs": {},
                                "seconds": 2 * timeout + 30, "sample": "worker did not answer"})
                broken = True  # the worker is stuck: replace the pool, redo the cases not answered
            done = len(results)
            if done % 250 == 0:
                print(f"  {done} / {len(tasks)} files, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
        pool.terminate()
        pool.join()
    return sorted(results, key=lambda r: r["index"])


def _report(results, report: Path | None) -> int:
    runs = collections.Counter()
    codes = collections.Counter()
    problems = collections.Counter()
    examples = {}
    hangs = 0
    for r in results:
        if r["hang"]:
            hangs += 1
            examples.setdefault("hang", r)
        for name, run in r["runs"].items():
            runs[name] += 1
            codes[(name, run["code"])] += 1
            for p in run["problems"]:
                problems[p] += 1
                examples.setdefault(p, {**r, "target": name})
    total = sum(runs.values())
    print(f"files: {len(results)}; runs: {total} ({', '.join(f'{k} {v}' for k, v in sorted(runs.items()))})")
    print("exit codes: " + ", ".join(f"{name} {code}: {n}" for (name, code), n in sorted(codes.items(), key=str)))
    print(f"tracebacks: {problems['traceback']}")
    print(f"hangs: {hangs}")
    print(f"multi-line errors: {problems['multi_line_error']}")
    print(f"error lines without the file: {problems['unnamed']}")
    print(f"warnings on stderr: {problems['warning']}")
    other = {k: v for k, v in problems.items() if k.startswith("exit_")}
    print(f"other exit codes: {sum(other.values())} {other or ''}")
    print(f"slowest file: {max(r['seconds'] for r in results):.1f} s")
    for kind, ex in examples.items():
        run = ex["runs"].get(ex.get("target"), {})
        print(f"--- example {kind}: file {ex['index']} ({ex['kind']}, seed {ex['seed']}), {ex.get('target', '')}: "
              f"{run.get('exception') or run.get('stderr', '').strip()[:300]!r}")
    if report is not None:
        report.write_text(json.dumps(results, indent=1, default=str))
    bad = hangs + sum(problems.values())
    return 1 if bad else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--files", type=int, default=5000, help="mutated files (default 5000)")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--timeout", type=int, default=60, help="seconds per file before it counts as a hang")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plots-every", type=int, default=10,
                    help="run accuracy with its figures for every N-th file (default 10; 0: never)")
    ap.add_argument("--report", type=Path, help="write every result as JSON to this file")
    ap.add_argument("--more", action="store_true", help="also run " + ", ".join(MORE_COMMANDS) + " on files that load")
    ap.add_argument("--kinds", help="comma-separated mutation kinds (default: all of " + ", ".join(MUTATIONS) + ")")
    a = ap.parse_args(argv)
    kinds = tuple(a.kinds.split(",")) if a.kinds else MUTATIONS
    unknown = set(kinds) - set(MUTATIONS)
    if unknown:
        ap.error(f"unknown mutation kinds: {', '.join(sorted(unknown))}")
    return campaign(a.files, a.workers, a.timeout, a.seed, a.plots_every, a.report, a.more, kinds)


if __name__ == "__main__":
    sys.exit(main())
