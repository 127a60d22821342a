"""train/ has no import cycle (module-level and deferred imports alike): each module can be read, tested and
replaced on its own, and tools that follow imports see a layered package (issue 26: tasks/export → pretrain →
finetune → export was one). The torch-free copies of names the CLI shows equal the torch-side originals."""

from __future__ import annotations

from test_dependency_rules import REPO, imports, module_name


def import_graph() -> dict[str, set[str]]:
    """Module → the modules of train/ it imports (a `from package import name` counts as the package)."""
    modules = {module_name(p): p for p in sorted((REPO / "train").rglob("*.py"))}
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        for _, target in imports(path.read_text(), module, path.name == "__init__.py"):
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != module:
                graph[module].add(target)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph[node]):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def test_train_has_no_import_cycle() -> None:
    graph = import_graph()
    assert len(graph) > 60
    assert not cycles(graph), cycles(graph)


def test_the_cycle_check_sees_a_deferred_import_cycle() -> None:
    graph = import_graph()
    graph["smartpretrain.train.tasks.encoder_file"].add("smartpretrain.train.tasks.finetune")  # a planted circle
    planted = {"smartpretrain.train.tasks.encoder_file", "smartpretrain.train.tasks.finetune"}
    assert any(planted <= set(component) for component in cycles(graph))


def test_the_torch_free_option_names_equal_the_originals() -> None:
    from smartpretrain.train.data.views import PAIR_SAMPLINGS
    from smartpretrain.train.ssl.defaults import PAIR_SAMPLING_NAMES, RECON_LOSS_NAMES
    from smartpretrain.train.ssl.trl import RECON_LOSSES

    assert tuple(RECON_LOSSES) == RECON_LOSS_NAMES and tuple(PAIR_SAMPLINGS) == PAIR_SAMPLING_NAMES
