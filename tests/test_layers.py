"""The package's layers: no import cycle (imports inside functions included), lower layers never import
higher ones, and the command modules share hkmu.cli.common instead of importing each other."""

import ast
from pathlib import Path

import hkmu

SRC = Path(hkmu.__file__).resolve().parent
LAYERS = ("core", "geometry", "head", "model", "statistics", "calibration", "design", "post", "io", "cli")
"""Sub-packages from the bottom: each may import only itself and the ones before it (``paper``, the
paper's reference values, and the package itself are below every layer but ``core``)."""
LAYER_EXCEPTIONS = {("geometry", "head")}
"""Same level: the machine files convert and check a head (:mod:`hkmu.head`), and the head's
kinematics read the machine and poses of :mod:`hkmu.geometry`."""


def module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def imports(path: Path) -> set[str]:
    """The hkmu modules a file imports anywhere (in functions too), except under ``if TYPE_CHECKING``."""
    tree = ast.parse(path.read_text())
    typing_only = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                   and getattr(node.test, "id", getattr(node.test, "attr", "")) == "TYPE_CHECKING"
                   for b in node.body for n in ast.walk(b)}
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("hkmu")}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            if not base.startswith("hkmu"):
                continue
            subs = {f"{base}.{a.name}" for a in node.names}
            known = {s for s in subs if s in MODULES}
            out |= known
            if len(known) < len(subs):
                out.add(base)
    return out - {name}


MODULES = {module_name(p): p for p in SRC.rglob("*.py")}
GRAPH = {m: imports(p) & set(MODULES) for m, p in MODULES.items()}


def test_there_is_no_import_cycle():
    """Depth-first search for a back edge; the cycle found is in the message."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(GRAPH[m]):
            if state.get(n) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(n):] + [n]))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in LAYERS else None


def test_lower_layers_do_not_import_higher_ones():
    bad = []
    for m, deps in GRAPH.items():
        lm = _layer(m)
        for d in deps:
            ld = _layer(d)
            if lm and ld and LAYERS.index(ld) > LAYERS.index(lm) and (lm, ld) not in LAYER_EXCEPTIONS:
                bad.append(f"{m} -> {d}")
    assert not bad, bad


def test_command_modules_share_only_the_common_helpers():
    commands = {m for m in MODULES if m.startswith("hkmu.cli.") and m not in ("hkmu.cli.common", "hkmu.cli.app",
                                                                               "hkmu.cli.__main__")}
    assert {"hkmu.cli.geometry", "hkmu.cli.analysis", "hkmu.cli.built", "hkmu.cli.calibrate",
            "hkmu.cli.tolerances"} <= commands
    for m in commands:
        assert not GRAPH[m] & (commands | {"hkmu.cli.app", "hkmu.cli"}), (m, GRAPH[m] & commands)


def test_the_graph_sees_imports_inside_functions():
    """The reading of imports itself: a function-level import is an edge (the model's exact counterpart
    is registered by hkmu.model.exact, which imports the closure at module level)."""
    assert "hkmu.model.closure" in GRAPH["hkmu.model.exact"]
    assert "hkmu.head.inverse" in GRAPH["hkmu.geometry.kinematics"]
    assert "hkmu.geometry.kinematics" not in GRAPH["hkmu.geometry.poses"]  # only for type checking
