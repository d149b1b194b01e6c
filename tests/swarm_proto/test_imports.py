"""Structure (issue 9): no first-party import cycle, and each package imports only what docs/architecture.md
allows it to. Every import counts, module-level or inside a function (a lazy import is still a dependency),
except a script's own `if __name__ == "__main__":` block, which runs as `__main__`, not as the module."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("swarm_proto", "sitl_core", "fmu_gateway", "sim_bridge", "companion", "swarm_sitl")

# What each package may import of the first-party ones (besides itself, the standard library and third-party).
ALLOWED: dict[str, frozenset[str]] = {
    "swarm_proto": frozenset(),  # the protocol facts: the bottom, shared by all
    "sitl_core": frozenset({"swarm_proto"}),  # links, MAVLink endpoints, keys, clock
    "fmu_gateway": frozenset({"swarm_proto", "sitl_core"}),
    "sim_bridge": frozenset({"swarm_proto", "sitl_core"}),
    "companion": frozenset({"swarm_proto", "sitl_core"}),  # knows the vehicle through MAVLink only
    "swarm_sitl": frozenset(PACKAGES),  # the launcher wires everything
}
# Imports across the rule that are known and due to go (docs/architecture.md "Known exceptions"). The SMI
# stack itself is below the parts now (swarm_proto.smi + smi.dbc + attestation + health + supervision;
# sitl_core.smi_bus, localbus, secoc, smi_endpoint), and the SCM's port on it is the companion's. A new crossing fails this test, and so does an exception that is no longer needed
# (delete it here and in the doc).
KNOWN_EXCEPTIONS: frozenset[tuple[str, str]] = frozenset({
    ("companion.__main__", "swarm_sitl.scenario"),  # the launcher's scenario file, read by the process main
    ("companion.__main__", "swarm_sitl.companion_lie"),  # --lie-control: the process plays a compromised companion
})


def _modules() -> dict[str, Path]:
    mods: dict[str, Path] = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            if "_generated" in f.parts:
                continue
            name = ".".join(f.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = f
    return mods


MODULES = _modules()


def _main_blocks(tree: ast.Module) -> set[int]:
    """ids of the nodes inside top-level `if __name__ == "__main__":` blocks."""
    skip: set[int] = set()
    for node in tree.body:
        if (isinstance(node, ast.If) and isinstance(node.test, ast.Compare)
                and isinstance(node.test.left, ast.Name) and node.test.left.id == "__name__"):
            skip.update(id(n) for n in ast.walk(node))
    return skip


def _resolve(name: str) -> str | None:
    """The first-party module `name` refers to (a name inside a module resolves to the module)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str) -> set[str]:
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8"))
    skip = _main_blocks(tree)
    out: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            targets = [f"{node.module}.{a.name}" for a in node.names]  # `from pkg import module`
        else:
            continue
        for t in targets:
            r = _resolve(t)
            if r is not None and r != module:
                out.add(r)
    return out


GRAPH = {m: _imports(m) for m in MODULES}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        found.append(sorted(comp))
    return found


def test_the_cycle_finder_finds_a_cycle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_first_party_import_cycle() -> None:
    assert _cycles(GRAPH) == []


def _crossings() -> set[tuple[str, str]]:
    out = set()
    for mod, deps in GRAPH.items():
        pkg = mod.split(".")[0]
        for dep in deps:
            dep_pkg = dep.split(".")[0]
            if dep_pkg != pkg and dep_pkg not in ALLOWED[pkg]:
                out.add((mod, dep))
    return out


def test_each_package_imports_only_what_it_may() -> None:
    crossings = _crossings()
    assert crossings - KNOWN_EXCEPTIONS == set(), "new import across the package rules (docs/architecture.md)"
    assert KNOWN_EXCEPTIONS - crossings == set(), "an exception no longer needed: delete it here and in the doc"


def test_the_companion_never_imports_the_vehicle_model() -> None:
    """The companion knows its vehicle through MAVLink only (its types from swarm_proto): no module of it
    imports sim_bridge, and no exception says otherwise."""
    assert {(m, d) for m, deps in GRAPH.items() if m.split(".")[0] == "companion" for d in deps
            if d.split(".")[0] == "sim_bridge"} == set()
    assert {m for m, d in KNOWN_EXCEPTIONS if m.startswith("companion") and d.startswith("sim_bridge")} == set()


def test_swarm_proto_imports_no_first_party_package() -> None:
    assert {d for m, deps in GRAPH.items() if m.startswith("swarm_proto") for d in deps
            if not d.startswith("swarm_proto")} == set()
