"""The installed package's shape: its modules import each other without a cycle, every import of one of its
own modules is at module level (none hidden in a function to dodge a cycle), and its floors run one way."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).parents[1] / "lerobot_policy_memoryvla"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def own_imports(path: Path) -> list[tuple[str, bool]]:
    """(imported module of the package, whether the import is at module level) for each import in ``path``."""
    tree = ast.parse(path.read_text())
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    top_level = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from .x import y / from . import x
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                targets = (
                    [f"{base}.{node.module}"] if node.module else [f"{base}.{a.name}" for a in node.names]
                )
            else:
                targets = [node.module] if node.module else []
        elif isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            continue
        for target in targets:
            if target.startswith("lerobot_policy_memoryvla"):
                found.append((target, id(node) in top_level))
    return found


def resolve(target: str, modules: set[str]) -> str:
    """The package module an import names (``from .envs import x`` names ``...envs`` or ``...envs.x``)."""
    while target not in modules:
        target = target.rsplit(".", 1)[0]
    return target


def import_graph() -> dict[str, set[str]]:
    paths = sorted(PACKAGE.rglob("*.py"))
    modules = {module_name(p) for p in paths}
    graph = {}
    for path in paths:
        name = module_name(path)
        graph[name] = {resolve(t, modules) for t, _ in own_imports(path)} - {name}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state, stack = {}, []

    def visit(node: str) -> list[str] | None:
        state[node], _ = "open", stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        state[node], _ = "done", stack.pop()
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_package_imports_form_no_cycle():
    graph = import_graph()
    # a package's __init__ imports its submodules, which import their siblings: not a cycle of concern
    modules = {m: {d for d in deps if not m.startswith(d + ".")} for m, deps in graph.items()}
    assert find_cycle(modules) is None, f"import cycle: {' -> '.join(find_cycle(modules))}"
    assert len(graph) > 20


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


@pytest.mark.parametrize("path", sorted(PACKAGE.rglob("*.py")), ids=lambda p: module_name(p))
def test_every_import_of_the_package_is_at_module_level(path):
    inside = [target for target, top in own_imports(path) if not top]
    assert inside == [], f"{path.name} imports {inside} inside a function"


def test_the_floors_run_one_way():
    """hub (files, model card) at the bottom; the checks above the config and the processor; the policy on
    top; the envs apart from the policy."""
    graph = import_graph()
    p = "lerobot_policy_memoryvla"
    assert not {d for d in graph[f"{p}.hub"] if d.startswith(p)}  # the lowest floor
    assert f"{p}.checkpoints" not in graph[f"{p}.processor_memoryvla"] | graph[f"{p}.configuration_memoryvla"]
    assert f"{p}.processor_memoryvla" in graph[f"{p}.checkpoints"]
    envs = {m for m in graph if m.startswith(f"{p}.envs")}
    assert all(not (graph[m] - envs) for m in envs), {m: graph[m] - envs for m in envs if graph[m] - envs}
