"""``hkmu`` with the numerical core of before issue 14 (``baseline``) in place of the current one.

Run as ``python benchmarks/_baseline_cli.py reproduce ...``: the modules issue 14 rewrote are
replaced in ``sys.modules`` by their frozen copies before the command imports them, so the
report, the plots and the command line are today's and only the core is the baseline.  The
study runs the stages that existed before issue 14 (:data:`BASELINE_STAGES`); the newer ones
(corrected motion, calibration, tolerance design) need the current core, so their modules are
imported before the swap and their stages left out.

``python benchmarks/_baseline_cli.py --current-core reproduce ...`` runs the same stages with
today's core: the two commands then do the same work, and their wall times compare.
"""

import importlib
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import hkmu  # noqa: E402
import hkmu.calibration_study  # noqa: E402, F401 (the newer stages' modules keep the current core)
import hkmu.motion  # noqa: E402, F401
import hkmu.tolerancing  # noqa: E402, F401

REPLACED = ("screws", "kinematics", "errors", "accuracy", "identification", "compensation")
BASELINE_STAGES = ("workspace", "error model", "validation", "accuracy", "identification", "compensation")
"""The stages of ``hkmu reproduce`` before issue 14, by name."""

CURRENT_CORE = sys.argv[1:2] == ["--current-core"]
if CURRENT_CORE:
    del sys.argv[1]
else:
    for name in REPLACED:
        module = importlib.import_module(f"baseline.{name}")
        sys.modules[f"hkmu.{name}"] = module
        setattr(hkmu, name, module)

import hkmu.cli  # noqa: E402
import hkmu.report  # noqa: E402
from hkmu.cli import main  # noqa: E402

hkmu.cli.COMMAND_MODULES = ()  # the newer commands need the current core; the baseline runs only reproduce
hkmu.report.STAGES = tuple(s for s in hkmu.report.STAGES if s.name in BASELINE_STAGES)

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
