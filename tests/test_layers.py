"""The floors of ARCHITECTURE.md ("Layers") hold in the code: no module imports sideways or up.

Every module of wpjax/, envs/ and experiments/ is parsed (ast; imports inside functions count
too) and each project import is resolved to the module it names. A module may import modules
on lower floors only, or modules of its own room (a package drawn as one room, e.g.
`wpjax/nn/`). The table must place every module, and every line of it must name one.
"""

from __future__ import annotations

import ast
import fnmatch
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("wpjax", "envs", "experiments")
_LINE = re.compile(r"^\s*(\d+)\s+(\S+)")


def floor_table(architecture: str) -> list[tuple[int, str]]:
    """(floor, path pattern) of each line of the code block under "## Layers"."""
    section = architecture.split("## Layers", 1)[1]
    block = section.split("```", 2)[1]
    rows = []
    for line in block.splitlines():
        m = _LINE.match(line)
        if m and ("/" in m.group(2) or m.group(2).endswith(".py")):
            rows.append((int(m.group(1)), m.group(2)))
    return rows


def place(path: str, table: list[tuple[int, str]]) -> tuple[int, str, str] | None:
    """(floor, room, table line) of a module path: an exact line wins, then a `*` pattern (each
    file its own room), then the longest package line (the package is one room)."""
    for floor, pattern in table:
        if pattern == path:
            return floor, path, pattern
    for floor, pattern in table:
        if "*" in pattern and fnmatch.fnmatch(path, pattern) and path.count("/") == (
                pattern.count("/")):
            return floor, path, pattern
    packages = [(f, p) for f, p in table if p.endswith("/") and path.startswith(p)]
    if packages:
        floor, pattern = max(packages, key=lambda fp: len(fp[1]))
        return floor, pattern, pattern
    return None


def module_name(path: str) -> str:
    parts = path[:-3].split("/")
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_imports(path: str, source: str, modules: dict[str, str]) -> set[str]:
    """Paths of the project modules that `source` (the module at `path`) imports; `modules`
    maps module names to paths."""
    own = module_name(path)
    package = own if path.endswith("__init__.py") else own.rpartition(".")[0]

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return modules.get(name)

    out = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(up + ([base] if base else []))
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                     for a in node.names]
        else:
            continue
        for name in names:
            if name.split(".")[0] in PACKAGES and (target := resolve(name)) not in (None, path):
                out.add(target)
    return out


def violations(sources: dict[str, str], table: list[tuple[int, str]]) -> list[str]:
    """Every broken rule of the floor `table` among `sources` ({module path: source})."""
    modules = {module_name(p): p for p in sources}
    imports = {p: project_imports(p, src, modules) for p, src in sources.items()}
    problems, placed = [], {}
    for path in sorted(sources):
        where = place(path, table)
        if where is not None:
            placed[path] = where
        elif not (path.endswith("__init__.py") and not imports[path]):
            # (a package's face that imports nothing is not drawn: it cannot lead upward)
            problems.append(f"{path}: on no floor of ARCHITECTURE.md's table; add a line")
    for path, (floor, room, _) in placed.items():
        for target in sorted(imports[path]):
            if target in placed:
                t_floor, t_room, _ = placed[target]
                if t_room != room and t_floor >= floor:
                    problems.append(f"{path} (floor {floor}) imports {target} (floor "
                                    f"{t_floor}): a module imports only lower floors")
    used = {line for _, _, line in placed.values()}
    problems += [f"ARCHITECTURE.md: floor {floor} line {pattern!r} places no module"
                 for floor, pattern in table if pattern not in used]
    return problems


def _tree_sources() -> dict[str, str]:
    return {str(p.relative_to(REPO)): p.read_text() for pkg in PACKAGES
            for p in sorted((REPO / pkg).rglob("*.py"))}


@pytest.fixture(scope="module")
def table() -> list[tuple[int, str]]:
    return floor_table((REPO / "ARCHITECTURE.md").read_text())


def test_no_module_imports_sideways_or_up(table):
    assert violations(_tree_sources(), table) == []


def test_the_check_catches_an_upward_import_and_an_unplaced_module(table):
    sources = _tree_sources()
    lifting = sources["wpjax/lifting.py"]
    up = {**sources, "wpjax/lifting.py": lifting + "\nfrom wpjax.nn import blocks\n"}
    assert violations(up, table) == [
        "wpjax/lifting.py (floor 1) imports wpjax/nn/blocks.py (floor 2): a module imports "
        "only lower floors"]
    inside = "\ndef f():\n    from experiments.bench import train\n"  # a late import counts
    sideways = {**sources, "experiments/bench/eval.py": sources["experiments/bench/eval.py"]
                + inside}
    bench = dict((line, floor) for floor, line in table)["experiments/bench/*.py"]
    assert violations(sideways, table) == [
        f"experiments/bench/eval.py (floor {bench}) imports experiments/bench/train.py "
        f"(floor {bench}): a module imports only lower floors"]
    new = {**sources, "wpjax/extra.py": "import numpy\n"}
    assert violations(new, table) == [
        "wpjax/extra.py: on no floor of ARCHITECTURE.md's table; add a line"]
    stale = [*table, (3, "wpjax/gone.py")]
    assert violations(sources, stale) == [
        "ARCHITECTURE.md: floor 3 line 'wpjax/gone.py' places no module"]
