"""The loop a machine builder runs, as the README shows it: draw, plan, simulate, calibrate, correct,
verify.  ``python docs/worked_loop.py`` runs the commands in a temporary folder and prints the
README's blocks (between its ``worked-loop`` and ``post-example`` markers); ``tests/test_docs.py``
runs it and checks that the README holds exactly this output, so the numbers cannot drift.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import tempfile
from pathlib import Path

from hkmu.cli.app import main

TARGETS = "psi_deg,theta_deg,x_m,y_m,z_m\n0,0,0,0,0.25\n10,20,0.05,0.07,0.26\n-15,10,-0.03,0.02,0.3\n"
STEPS = (
    ("the machine as built (94 errors drawn from the tolerances; stands in for the real one)",
     "hkmu draw --seed 1 --out built.toml"),
    ("plan 40 measurement commands (D-optimal; point targets at 0 and 0.1 m along the spindle)",
     "hkmu calibrate plan --n 40 --measure point --out plan.csv --quiet"),
    ("measure them (here simulated on the built machine: 5 um noise)",
     "hkmu simulate built.toml --commands plan.csv --measure point --noise-um 5 --seed 7 --out measurements.csv"),
    ("identify the errors from the measurements: the calibrated machine file",
     "hkmu calibrate --measurements measurements.csv --out calibrated.toml --quiet"),
    ("the commands for the targets, corrected with the calibrated errors",
     "hkmu correct calibrated.toml --targets targets.csv --out commands.csv --quiet"),
    ("verify on the built machine: the tool against the targets",
     "hkmu fk built.toml --commands commands.csv --targets targets.csv --quiet"),
    ("the same targets without compensation, for comparison",
     "hkmu ik --targets targets.csv --out nominal.csv"),
    ("", "hkmu fk built.toml --commands nominal.csv --targets targets.csv --quiet"),
)
KEEP = ("Built machine", "40 planned", "Predicted", "80 point", "Calibrated machine", "Residual RMS",
        "Identifiability", "Condition number", "3 of 3", "Tool-point error")
"""Lines of each command's output the README shows (the tables in between are left out)."""


def _run(command: str) -> tuple[int, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(command.split()[1:])
    return code, out.getvalue() + err.getvalue()


def _round_off(line: str) -> str:
    """Values at round-off (below 1e-12), which differ between processors, shown as ``<1e-12``."""
    return re.sub(r"\b\d(\.\d+)?e-(1[2-9]|[2-9]\d)\b", "<1e-12", line)


def _shown(text: str) -> list[str]:
    """The output's summary lines (the console is wide: one line per message; tables left out)."""
    return [_round_off(line.strip()) for line in text.splitlines() if line.strip().startswith(KEEP)]


@contextlib.contextmanager
def _in_temporary_folder():
    """Run in a new empty folder, with a console wide enough for one line per message."""
    here, columns = os.getcwd(), os.environ.get("COLUMNS")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["COLUMNS"] = "1000"
        os.chdir(tmp)
        try:
            yield
        finally:
            os.chdir(here)
            if columns is None:
                os.environ.pop("COLUMNS")
            else:
                os.environ["COLUMNS"] = columns


def _checked(command: str) -> str:
    code, text = _run(command)
    if code != 0:
        raise RuntimeError(f"{command} failed ({code}): {text}")
    return text


def worked_loop() -> str:
    """The README's block: each command with the summary lines it printed."""
    lines = ["```text"]
    with _in_temporary_folder():
        with open("targets.csv", "w") as f:
            f.write(TARGETS)
        lines.append("$ printf '" + TARGETS.replace("\n", "\\n") + "' > targets.csv")
        for what, command in STEPS:
            text = _checked(command)
            if what:
                lines.append(f"# {what}")
            lines.append(f"$ {command}")
            lines += _shown(text)
    return "\n".join(lines + ["```"])


POST_EXAMPLE = ("hkmu draw --seed 3 --out built.toml",
                "hkmu post built.toml {example} --origin 0,0,0.2 --out sweep.nc --quiet")
"""The README's post-processor example: a drawn machine posts the shipped CAM program."""


def post_example() -> str:
    """The README's block of ``hkmu post``: the summary table's title and rows."""
    example = Path(__file__).resolve().parent.parent / "examples" / "tilted_sweep.cl"
    with _in_temporary_folder():
        for command in POST_EXAMPLE:
            text = _checked(command.format(example=example))
    lines = [line.rstrip() for line in text.splitlines()]
    start = next(k for k, line in enumerate(lines) if line.strip().startswith("Posted "))
    end = next(k for k, line in enumerate(lines) if line.startswith("┏"))
    title = " ".join(line.strip() for line in lines[start:end])  # the table's title, wrapped to its width
    rows = [line for line in lines if line.startswith("│")]
    return "\n".join(["```text", title.replace(str(example), "examples/tilted_sweep.cl"), *rows, "```"])


if __name__ == "__main__":
    print(worked_loop())
    print()
    print(post_example())
