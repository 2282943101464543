"""vidimit's imports run one way, from the CLI down to the core (README: Architecture).

Every module of vidimit, vidimit.commands, vidimit.detectors and vidimit.envs is parsed (not imported), and
every import in it counts, the lazy ones inside functions included: a cycle through a function-level import is
still a cycle, it only fails later. The graph is then checked for cycles and for the layering rules.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = {"vidimit": ROOT / "vidimit", "vidimit.detectors": ROOT / "detectors", "vidimit.envs": ROOT / "envs"}


def project_modules() -> dict[str, Path]:
    """{dotted name: file} of every module of the project, as installed (package-dir: detectors/, envs/)."""
    mods: dict[str, Path] = {}
    for pkg, folder in PACKAGE_DIRS.items():
        for f in sorted(folder.rglob("*.py")):
            parts = list(f.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join([pkg, *parts])] = f
    return mods


def _lookup_target(call: ast.Call) -> str | None:
    """The module name an importlib.import_module / find_spec / __import__ call looks up, if it is spelled out
    (a string, or an f-string's leading text)."""
    f = call.func
    name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
    if name not in ("import_module", "find_spec", "__import__") or not call.args:
        return None
    arg = call.args[0]
    if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
        return arg.value
    if isinstance(arg, ast.JoinedStr) and arg.values and isinstance(arg.values[0], ast.Constant):
        return str(arg.values[0].value)
    return "<computed>"


def imports_of(name: str, path: Path, mods: dict[str, Path]) -> tuple[set[str], set[str], list[str]]:
    """(project modules `name` imports, other top-level packages it imports, importlib look-ups it makes)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    is_pkg = path.name == "__init__.py"
    base = name if is_pkg else name.rpartition(".")[0]
    own: set[str] = set()
    other: set[str] = set()
    lookups: list[str] = []
    for node in ast.walk(tree):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from . import x / from .m import y
                pkg = base.split(".")
                pkg = pkg[: len(pkg) - (node.level - 1)]
                mod = ".".join(pkg + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Call):
            t = _lookup_target(node)
            if t is not None:
                lookups.append(t)
            continue
        for t in targets:
            if t in mods:
                own.add(t)
            elif not t.startswith("vidimit"):
                other.add(t.split(".")[0])
    own.discard(name)
    return own, other, lookups


def import_graph() -> tuple[dict[str, set[str]], dict[str, set[str]], dict[str, list[str]]]:
    mods = project_modules()
    graph, other, lookups = {}, {}, {}
    for name, path in mods.items():
        graph[name], other[name], lookups[name] = imports_of(name, path, mods)
    return graph, other, lookups


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:  # recursion depth is bounded by the module count (~60)
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_walk_sees_the_whole_project_and_its_lazy_imports():
    graph, _, _ = import_graph()
    assert {"vidimit.learn", "vidimit.commands.learn", "vidimit.detectors.template", "vidimit.envs.flapper",
            "vidimit.cli"} <= set(graph)
    # a function-level import is an edge: learn imports the explorer only inside its steps
    assert "vidimit.explorer" in graph["vidimit.learn"]
    assert "vidimit.commands.learn" in graph["vidimit.cli"]


def test_lookup_finder_sees_a_spelled_out_module_name():
    tree = ast.parse('import importlib\nimportlib.import_module(f"vidimit.commands.{name}")\n'
                     'importlib.util.find_spec("vidimit.demos")\nimportlib.import_module(user_module)\n')
    found = [_lookup_target(n) for n in ast.walk(tree) if isinstance(n, ast.Call)]
    assert sorted(t for t in found if t) == ["<computed>", "vidimit.commands.", "vidimit.demos"]


def test_cycle_finder_finds_a_cycle_through_lazy_imports():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle():
    graph, _, _ = import_graph()
    found = cycles(graph)
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


def test_nothing_below_the_cli_imports_it():
    graph, _, _ = import_graph()
    cli = {m for m in graph if m == "vidimit.cli" or m.startswith("vidimit.commands")}
    upward = {m: sorted(graph[m] & cli) for m in graph if m not in cli and graph[m] & cli}
    assert not upward, f"modules below the CLI import it: {upward}"


def test_no_importlib_lookups_of_the_projects_own_modules():
    """A module of vidimit is imported, not looked up by name "if this install has it". (A computed name, such as
    the module of a user's `--env module:Id`, is a third party's and allowed.)"""
    _, _, lookups = import_graph()
    own = {m: [t for t in ts if t.startswith("vidimit")] for m, ts in lookups.items()}
    own = {m: ts for m, ts in own.items() if ts}
    assert not own, f"importlib look-ups of vidimit's own modules (import them): {own}"


def test_a_data_format_imports_no_learner_and_no_cli():
    graph, _, _ = import_graph()
    learners = {"vidimit.learn", "vidimit.continuous", "vidimit.policy", "vidimit.explorer", "vidimit.evaluate",
                "vidimit.baselines", "vidimit.cli"}
    for fmt in ("vidimit.demos", "vidimit.types", "vidimit.runs", "vidimit.replay"):
        bad = {m for m in graph[fmt] if m in learners or m.startswith("vidimit.commands")}
        assert not bad, f"{fmt} (a data format) imports {sorted(bad)}"


def test_only_the_viewer_imports_rerun():
    _, other, _ = import_graph()
    users = sorted(m for m, pkgs in other.items() if "rerun" in pkgs or "rerun_cli" in pkgs)
    assert users and all(m.startswith("vidimit.viewer") for m in users), users


def test_stage_configs_are_a_light_import():
    """LearnConfig (and every stage config in it) without torch, stable-baselines3, cv2 or rerun."""
    code = ("import sys; from vidimit.learn import LearnConfig, preset; preset('tiny'); "
            "heavy = [m for m in ('torch', 'stable_baselines3', 'cv2', 'rerun') if m in sys.modules]; "
            "print(heavy); sys.exit(1 if heavy else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
