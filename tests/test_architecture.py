"""The layout's rules, checked on the source: no import loops, no oversized modules without a reason."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import handvis

ROOT = Path(handvis.__file__).parent
MAX_LINES = 500
REASON = re.compile(r"(over|longer than) 500 lines", re.IGNORECASE)  # "# Over 500 lines: <why>" at the top


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, name: str, known: set[str]) -> set[str]:
    """handvis modules imported anywhere in the file (function-level imports included)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            # `from pkg import mod` imports the submodule pkg.mod when there is one
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:  # `import handvis.x.y` names a module; attributes fall back to theirs
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def import_graph() -> dict[str, set[str]]:
    files = {_module_name(p): p for p in ROOT.rglob("*.py")}
    known = set(files)
    return {name: _imports(path, name, known) for name, path in files.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle (a list of modules, first == last), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt == "handvis":  # the package's public facade re-exports; nothing inside imports it for logic
                continue
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def test_the_cycle_finder_finds_a_constructed_loop():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_no_import_loop_in_the_package():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import loop: " + " -> ".join(cycle)


def test_no_module_over_500_lines_without_a_reason_at_its_top():
    long = []
    for path in ROOT.rglob("*.py"):
        text = path.read_text()
        if text.count("\n") > MAX_LINES and not REASON.search(text[:600]):
            long.append(f"{path.relative_to(ROOT)} ({text.count(chr(10))} lines)")
    assert not long, f"split these or say why in their first lines ('# Over 500 lines: ...'): {long}"


# The groups, lowest first: a module may import its own group and the groups before it, never one after
# (docs/architecture.md draws the same order). "ground" is the modules directly in src/handvis/.
LAYERS = ["ground", "io", "triangulation", "models", "detectors", "synth", "data", "inference", "integrations",
          "training", "evaluation", "capture", "web", "cli"]
GROUND_FLOOR_MAX = 12


def _group(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and (ROOT / parts[1]).is_dir() else "ground"


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """'a -> b' for every import from a group to a later group in LAYERS (the entry point __main__ aside)."""
    rank = {name: i for i, name in enumerate(LAYERS)}
    bad = []
    for module, targets in graph.items():
        if module in ("handvis", "handvis.__main__"):
            continue
        for target in targets:
            if target != "handvis" and rank[_group(target)] > rank[_group(module)]:
                bad.append(f"{module} -> {target}")
    return sorted(bad)


def test_the_layer_check_finds_an_upward_import():
    graph = {"handvis.io.atomic": {"handvis.inference.pipeline"}, "handvis.inference.pipeline": {"handvis.io.atomic"}}
    assert upward_imports(graph) == ["handvis.io.atomic -> handvis.inference.pipeline"]


def test_every_group_is_in_the_layer_order_and_every_import_runs_down():
    groups = {p.name for p in ROOT.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert groups == set(LAYERS) - {"ground"}, "add the new group to LAYERS (and docs/architecture.md)"
    assert upward_imports(import_graph()) == []


def test_the_ground_floor_stays_small_and_holds_no_re_export_shims():
    ground = sorted(p.name for p in ROOT.glob("*.py"))
    assert len(ground) <= GROUND_FLOOR_MAX, ground
    shims = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*.py")
             if re.search(r"old imports|kept so .* imports work", p.read_text()[:800], re.IGNORECASE)]
    assert shims == [], f"modules that only re-export under an old name: {shims}"
