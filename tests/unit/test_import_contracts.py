"""Import contracts, read from the source with grimp: no cycles, and wings that point down.

The rooms, from the bottom (each may import its own room and the rooms below it, never one above):

1. ``geometry`` (meshes, shells, waypoint grids: NumPy, SciPy, trimesh);
2. ``taichi_cov.errors``, ``taichi_cov.model`` (the paper's plain math), ``taichi_cov.files.npz_headers``
   (the archive guard) and ``taichi_cov.files.guards`` (the file guard: every file we read is checked
   through them first, the scenario's own files too: regular files, sizes within ``--max-memory``);
3. ``taichi_cov.kernels`` (Taichi);
4. ``taichi_cov.protocol`` (the hybrid automaton, batteries, schedule, partition, planning);
5. ``taichi_cov.scenario``, ``taichi_cov.domain``, ``taichi_cov.control`` (what a run is given: the scenario,
   its domain, the plug-in contract and registry);
6. ``taichi_cov.files`` (checkpoints, results folders, exports);
7. ``taichi_cov.pictures`` (figures, the report, the 3-D view: readers of a results folder);
8. ``taichi_cov.step`` (the simulation and its loop, which write files);
9. ``taichi_cov.studies``, ``taichi_cov.rl`` (many runs; the learning environments);
10. ``taichi_cov.cli``.

``controllers`` are plug-ins found through entry points: they may import the core, the core never
imports them. ``taichi_cov/__init__.py`` (the package's front: ``Scenario``, a lazy ``Simulation``) is
outside the layers.
"""
from __future__ import annotations

import pytest

grimp = pytest.importorskip("grimp")

PACKAGES = ("taichi_cov", "controllers", "geometry")
LAYERS: tuple[tuple[str, ...], ...] = (
    ("geometry",),
    ("taichi_cov.errors", "taichi_cov.model", "taichi_cov.files.npz_headers", "taichi_cov.files.guards"),
    ("taichi_cov.kernels",),
    ("taichi_cov.protocol",),
    ("taichi_cov.scenario", "taichi_cov.domain", "taichi_cov.control"),
    ("taichi_cov.files",),
    ("taichi_cov.pictures",),
    ("taichi_cov.step",),
    ("taichi_cov.studies", "taichi_cov.rl"),
    ("taichi_cov.cli",),
)
#: the wings: each a package with a docstring that says what lives there and what it may import
WINGS = ("taichi_cov.model", "taichi_cov.kernels", "taichi_cov.protocol", "taichi_cov.scenario", "taichi_cov.control",
         "taichi_cov.files", "taichi_cov.pictures", "taichi_cov.step", "taichi_cov.studies", "taichi_cov.rl",
         "taichi_cov.cli")


@pytest.fixture(scope="module")
def graph():
    return grimp.build_graph(*PACKAGES, include_external_packages=False, cache_dir=None)


def _modules(g, package: str) -> set[str]:
    return {m for m in g.modules if m == package or m.startswith(package + ".")}


def layer_of(module: str, layers=LAYERS) -> int | None:
    """The room of ``module``: the most specific prefix wins (``files.npz_headers`` sits below ``files``)."""
    best, best_len = None, -1
    for i, room in enumerate(layers):
        for prefix in room:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best_len:
                best, best_len = i, len(prefix)
    return best


def upward_imports(g, layers=LAYERS) -> list[tuple[str, str]]:
    """Every direct import from a room into a room above it."""
    out = []
    for m in sorted(g.modules):
        lm = layer_of(m, layers)
        if lm is None:
            continue
        for imp in sorted(g.find_modules_directly_imported_by(m)):
            li = layer_of(imp, layers)
            if li is not None and li > lm:
                out.append((m, imp))
    return out


def _cycles(g, package: str) -> list[list[str]]:
    """Strongly connected components of more than one module among ``package``'s direct imports (Tarjan)."""
    nodes = sorted(_modules(g, package))
    succ = {m: sorted(g.find_modules_directly_imported_by(m) & set(nodes)) for m in nodes}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in succ[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in nodes:
        if v not in index:
            visit(v)
    return out


def test_the_contract_checker_sees_a_cycle():
    g = grimp.ImportGraph()
    for m in ("p", "p.a", "p.b", "p.c"):
        g.add_module(m)
    g.add_import(importer="p.a", imported="p.b")
    g.add_import(importer="p.b", imported="p.a")
    g.add_import(importer="p.c", imported="p.a")
    assert _cycles(g, "p") == [["p.a", "p.b"]]


def test_the_contract_checker_sees_an_upward_import():
    g = grimp.ImportGraph()
    for m in ("p", "p.low", "p.low.x", "p.high", "p.high.y", "p.high.guard"):
        g.add_module(m)
    g.add_import(importer="p.high.y", imported="p.low.x")  # down: fine
    g.add_import(importer="p.low.x", imported="p.high.guard")  # into the lower room's exception: fine
    g.add_import(importer="p.low.x", imported="p.high.y")  # up
    layers = (("p.low", "p.high.guard"), ("p.high",))
    assert upward_imports(g, layers) == [("p.low.x", "p.high.y")]


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_cycles(graph, package):
    assert _cycles(graph, package) == []


def test_every_module_of_the_core_lives_in_a_room(graph):
    homeless = [m for m in _modules(graph, "taichi_cov") if m != "taichi_cov" and layer_of(m) is None
                and not m.startswith("taichi_cov.scenarios")]
    assert homeless == []


def test_no_room_imports_a_room_above_it(graph):
    assert upward_imports(graph) == []


def test_the_core_never_imports_controllers(graph):
    bad = [(m, i) for m in _modules(graph, "taichi_cov") for i in graph.find_modules_directly_imported_by(m)
           if i.startswith("controllers")]
    assert bad == []


def test_nothing_imports_the_cli(graph):
    outside = {m for m in graph.find_modules_that_directly_import("taichi_cov.cli") if not m.startswith("taichi_cov.cli")}
    assert outside == set()


@pytest.mark.parametrize("wing", WINGS)
def test_each_wing_is_a_package_that_says_what_lives_there(wing):
    import importlib

    mod = importlib.import_module(wing)
    assert mod.__file__.endswith("__init__.py"), wing
    assert mod.__doc__ and len(mod.__doc__.strip().splitlines()) >= 2, wing


def test_the_top_of_the_package_holds_what_a_user_meets_first():
    from pathlib import Path

    import taichi_cov

    top = sorted(p.name for p in Path(taichi_cov.__file__).parent.iterdir()
                 if p.name not in ("__pycache__", "scenarios") and not p.name.endswith(".pyc"))
    assert len(top) <= 14, top
    assert sum(1 for p in top if "." not in p) >= 5, top


@pytest.mark.parametrize("edge", [("taichi_cov.protocol.hybrid", "controllers.lyapunov_barrier"),
                                  ("taichi_cov.scenario.loading", "taichi_cov.protocol.hybrid"),
                                  ("taichi_cov.kernels.epilogue", "taichi_cov.protocol.automaton"),
                                  ("taichi_cov.kernels.epilogue", "taichi_cov.protocol.state"),
                                  ("taichi_cov.files.results", "taichi_cov.step.simulation")],
                         ids=lambda e: "->".join(e))
def test_the_edges_earlier_issues_removed_stay_gone(graph, edge):
    importer, imported = edge
    assert not graph.direct_import_exists(importer=importer, imported=imported)
