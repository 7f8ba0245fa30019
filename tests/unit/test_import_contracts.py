"""Import contracts, read from the source with grimp: no cycles, and layers that point down.

geometry (meshes, NumPy) <- taichi_cov core (math, kernels, protocol, orchestration, CLI) <- controllers.
``controllers`` are plug-ins found through entry points: the core never imports them. ``scenario``
is read by everything and so imports no orchestration. The protocol (``hybrid``) and the state are
below the orchestration: they import neither the simulation nor the CLI.
"""
from __future__ import annotations

import pytest

grimp = pytest.importorskip("grimp")

PACKAGES = ("taichi_cov", "controllers", "geometry")
#: the simulation and the modules it delegates to (issue 22): nothing below them reaches them
SIMULATION = ("taichi_cov.simulation", "taichi_cov.run_loop", "taichi_cov.run_summary", "taichi_cov.run_state",
              "taichi_cov.plugin_calls", "taichi_cov.disturbance_step", "taichi_cov.act_step")
ORCHESTRATION = (*SIMULATION, "taichi_cov.hybrid", "taichi_cov.cli", "taichi_cov.studies", "taichi_cov.plots")


@pytest.fixture(scope="module")
def graph():
    return grimp.build_graph(*PACKAGES, include_external_packages=False, cache_dir=None)


def _modules(g, package: str) -> set[str]:
    return {m for m in g.modules if m == package or m.startswith(package + ".")}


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


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_cycles(graph, package):
    assert _cycles(graph, package) == []


def test_geometry_imports_nothing_of_taichi_cov_or_controllers(graph):
    bad = [(m, i) for m in _modules(graph, "geometry") for i in graph.find_modules_directly_imported_by(m)
           if not i.startswith("geometry")]
    assert bad == []


def test_the_core_never_imports_controllers(graph):
    bad = [(m, i) for m in _modules(graph, "taichi_cov") for i in graph.find_modules_directly_imported_by(m)
           if i.startswith("controllers")]
    assert bad == []


@pytest.mark.parametrize("target", ORCHESTRATION)
def test_scenario_imports_no_orchestration(graph, target):
    for m in sorted(_modules(graph, target)):
        assert graph.find_shortest_chain(importer="taichi_cov.scenario", imported=m) is None, m


@pytest.mark.parametrize("reader", ["taichi_cov.results", "taichi_cov.plots", "taichi_cov.export",
                                    "taichi_cov.report"])
def test_results_readers_import_no_simulation(graph, reader):
    for target in (*SIMULATION, "taichi_cov.hybrid", "taichi_cov.kernels", "taichi_cov.studies",
                   "taichi_cov.cli"):
        for m in sorted(_modules(graph, target)):
            assert graph.find_shortest_chain(importer=reader, imported=m) is None, (reader, m)


def test_nothing_imports_the_cli(graph):
    assert graph.find_modules_that_directly_import("taichi_cov.cli") == set()


@pytest.mark.parametrize("edge", [("taichi_cov.hybrid", "controllers.lyapunov_barrier"),
                                  ("taichi_cov.scenario", "taichi_cov.hybrid")], ids=lambda e: "->".join(e))
def test_the_edges_issue_11_removed_stay_gone(graph, edge):
    importer, imported = edge
    assert not graph.direct_import_exists(importer=importer, imported=imported)


@pytest.mark.parametrize("lower", ["taichi_cov.hybrid", "taichi_cov.state", "taichi_cov.automaton",
                                   "taichi_cov.kernels", "taichi_cov.control"])
def test_the_protocol_state_and_kernels_never_reach_the_orchestration(graph, lower):
    for top in (*SIMULATION, "taichi_cov.cli", "taichi_cov.studies", "taichi_cov.plots"):
        if top in graph.modules or any(m.startswith(top + ".") for m in graph.modules):
            assert graph.find_shortest_chain(importer=lower, imported=top) is None, (lower, top)
