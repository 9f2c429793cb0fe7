"""The package's modules import each other in one direction: no loop, function-level imports included."""
import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "pointvotenet"


def _module_name(path: Path) -> str:
    parts = ("pointvotenet",) + path.relative_to(PACKAGE).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _type_checking_only(node: ast.AST, parents: dict) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            return True
    return False


def import_graph() -> dict[str, set[str]]:
    """Each module of the package and the package modules it imports at run time (anywhere in
    its code; imports only for type checkers are left out)."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(tree):
            if _type_checking_only(node, parents):
                continue
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
                # "from package import module" imports the module; any other name, the package
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            else:
                continue
            for target in targets:
                while target and target not in modules:  # "import a.b.c": the deepest module that exists
                    target = target.rpartition(".")[0]
                if target and target != name:
                    graph[name].add(target)
    return graph


def loops(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_finder_sees_a_loop_through_a_function_level_import():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert loops(graph) == [["a", "b", "c"]]
    assert loops({"a": {"b"}, "b": set()}) == []


def test_the_package_has_no_import_loop():
    graph = import_graph()
    assert "pointvotenet.detection.detector" in graph and "pointvotenet.detection.acceptance" in graph["pointvotenet.detection.detector"]
    assert "pointvotenet.synth.sensor" in graph["pointvotenet.synth.generate"]  # subpackages are read too
    assert loops(graph) == []


# The layers, lowest first: each imports only itself and the layers before it.
LAYERS = ("foundation", "geometry", "io", "synth", "model", "detection", "evaluation", "training", "top")
FOUNDATION = {"errors", "atomic", "config", "layout", "threads", "workers", "allocator", "version", "_moved"}


def layer(module: str) -> str:
    inner = module.split(".")[1:]
    if not inner or inner[0] in {"cli", "demo"}:
        return "top"
    if inner[0] in FOUNDATION:
        return "foundation"
    assert inner[0] in LAYERS, f"{module} is in no layer"
    return inner[0]


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    return sorted(f"{a} -> {b}" for a, targets in graph.items() for b in targets
                  if LAYERS.index(layer(b)) > LAYERS.index(layer(a)))


def test_the_layer_check_sees_an_upward_import():
    graph = {"pointvotenet.io.bop": {"pointvotenet.detection.detector"}, "pointvotenet.detection.detector": {"pointvotenet.io.bop"}}
    assert upward_imports(graph) == ["pointvotenet.io.bop -> pointvotenet.detection.detector"]


def test_every_subpackage_imports_only_itself_and_the_layers_below():
    graph = import_graph()
    assert {layer(m) for m in graph} == set(LAYERS)  # every layer holds modules, and every module has a layer
    assert upward_imports(graph) == []


def test_an_old_module_path_still_imports_the_same_module_with_a_deprecation_warning():
    import importlib
    import sys

    import pytest

    import pointvotenet.detection.detector as new
    from pointvotenet._moved import MOVED

    sys.modules.pop("pointvotenet.detector", None)
    with pytest.warns(DeprecationWarning, match="pointvotenet.detector moved to pointvotenet.detection.detector"):
        old = importlib.import_module("pointvotenet.detector")
    assert old is new and old.Detector is new.Detector
    for old_path, new_path in MOVED.items():  # every alias names a module that exists, under its old name
        assert (PACKAGE / (new_path.split(".", 1)[1].replace(".", "/") + ".py")).is_file(), new_path
        assert not (PACKAGE / (old_path.split(".", 1)[1] + ".py")).exists(), old_path
    with pytest.warns(DeprecationWarning, match="moved to pointvotenet.evaluation.add_recall"):
        from pointvotenet.evaluation import evaluate
    from pointvotenet.evaluation.add_recall import evaluate as moved
    assert evaluate is moved
