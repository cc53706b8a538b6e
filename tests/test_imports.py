"""The packages' import structure, read from the source with `ast` (nothing is imported):
no import cycle among the modules of `taichi_quad` and `policies`, counting the lazy
imports inside functions; `taichi_quad` never imports `policies`; no module imports a
private name (`_x`) from a module of another folder."""
import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGES = ("taichi_quad", "policies")


def module_files(root: str = ROOT) -> dict:
    """{dotted module name: path} of every module of PACKAGES."""
    modules = {}
    for package in PACKAGES:
        for folder, _, files in os.walk(os.path.join(root, package)):
            for name in files:
                if name.endswith(".py"):
                    path = os.path.join(folder, name)
                    dotted = os.path.relpath(path, root)[:-3].replace(os.sep, ".")
                    modules[dotted.removesuffix(".__init__")] = path
    return modules


def imports(module: str, path: str, modules: dict) -> list:
    """(imported module, imported name or None) of every import statement in `path`,
    at any depth; a name that is itself a module counts as that module."""
    is_package = path.endswith("__init__.py")
    here = module.split(".") if is_package else module.split(".")[:-1]
    found = []
    for node in ast.walk(ast.parse(open(path).read(), path)):
        if isinstance(node, ast.Import):
            found += [(alias.name, None) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(here[:len(here) - node.level + 1] + ([node.module] if node.module else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.append((sub, None) if sub in modules else (base, alias.name))
    return found


def known(name: str, modules: dict) -> str | None:
    """The module of PACKAGES that an import of `name` loads last (None: outside them)."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def import_graph(modules: dict) -> dict:
    graph = {m: set() for m in modules}
    for module, path in modules.items():
        for name, _ in imports(module, path, modules):
            target = known(name, modules)
            if target is not None and target != module:
                graph[module].add(target)
    return graph


def cycles(graph: dict) -> list:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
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


def test_the_cycle_finder_finds_a_lazy_import_cycle(tmp_path):
    package = tmp_path / "policies"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("from .b import f\n")
    (package / "b.py").write_text("def f():\n    from policies.a import g\n")
    (package / "c.py").write_text("from . import a\n")
    modules = module_files(str(tmp_path))
    assert cycles(import_graph(modules)) == [["policies.a", "policies.b"]]


def test_no_import_cycle_in_the_packages_lazy_imports_included():
    assert cycles(import_graph(module_files())) == []


def test_the_simulator_never_imports_the_learning_side():
    modules = module_files()
    graph = import_graph(modules)
    wrong = {m: sorted(t for t in graph[m] if t.startswith("policies")) for m in modules if m.startswith("taichi_quad")}
    assert {m: t for m, t in wrong.items() if t} == {}


def test_no_module_imports_a_private_name_from_another_folder():
    modules = module_files()
    folder = lambda m: os.path.dirname(modules[m])
    wrong = []
    for module, path in modules.items():
        for name, attribute in imports(module, path, modules):
            target = known(name, modules)
            private = (attribute or name.rpartition(".")[2]).startswith("_")
            if target is not None and private and not (attribute or "").startswith("__") \
                    and folder(target) != folder(module):
                wrong.append(f"{module}: {name}.{attribute}" if attribute else f"{module}: {name}")
    assert wrong == []
