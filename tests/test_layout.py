"""The package layout's rules, checked on the source: slrecon is independent of the simulator, no
module imports another's private names, and the first-party import graph has no cycle."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("slio", "slsim", "slrecon", "slbench")


def _modules() -> dict[str, Path]:
    """Dotted name -> file of every first-party module (a package by its __init__)."""
    out = {}
    for package in PACKAGES:
        for path in (REPO / package).rglob("*.py"):
            name = ".".join(path.relative_to(REPO).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = path
    return out


def _imports(path: Path) -> list[tuple[int, str, str | None]]:
    """(line, module, imported name or None) of every first-party import in a file, at any depth."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in PACKAGES:
            out += [(node.lineno, node.module, alias.name) for alias in node.names]
        elif isinstance(node, ast.Import):
            out += [(node.lineno, alias.name, None) for alias in node.names if alias.name.split(".")[0] in PACKAGES]
    return out


def test_slrecon_imports_nothing_of_the_simulator():
    """slrecon decodes real images: it reads the shared formats (slio), never slsim."""
    found = [f"{path.relative_to(REPO)}:{line}: {module}" for path in (REPO / "slrecon").rglob("*.py")
             for line, module, _ in _imports(path) if module.split(".")[0] in ("slsim", "slbench")]
    assert not found, found


def test_slrecon_and_slio_import_with_the_renderer_blocked():
    """``import slrecon`` (and its decoder) works where slsim, mitsuba and drjit cannot be imported."""
    code = ("import sys\n"
            "class Block:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name.split('.')[0] in ('slsim', 'mitsuba', 'drjit'):\n"
            "            raise ImportError(f'blocked: {name}')\n"
            "sys.meta_path.insert(0, Block())\n"
            "import slio.frame, slio.filters, slio.calibration\n"
            "import slrecon, slrecon.cli, slrecon.decode\n"
            "print('ok', sorted(m for m in sys.modules if m.split('.')[0] in ('slsim', 'mitsuba', 'drjit')))\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert run.returncode == 0 and run.stdout.strip() == "ok []", run.stderr


def _private(name: str | None) -> bool:
    return name is not None and name.startswith("_") and not name.startswith("__")


def test_no_private_name_is_imported_from_another_module():
    """A name starting with "_" belongs to its module. A private module (e.g. compiled kernels) may be
    imported by the modules of its own package only."""
    modules = _modules()
    found = []
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for line, module, imported in _imports(path):
            parts = module.split(".")
            private_module = next((i for i, p in enumerate(parts) if _private(p)), None)
            if private_module is not None and ".".join(parts[:private_module]) != package:
                found.append(f"{path.relative_to(REPO)}:{line}: {module}")
            if _private(imported) and f"{module}.{imported}" not in modules:  # a private name, not a module
                found.append(f"{path.relative_to(REPO)}:{line}: {module}.{imported}")
    for path in (REPO / "tests").rglob("*.py"):  # tests test public behaviour too
        found += [f"{path.relative_to(REPO)}:{line}: {module}.{imported}" for line, module, imported in _imports(path)
                  if _private(imported) and f"{module}.{imported}" not in modules]
    assert not found, found


def test_the_import_graph_has_no_cycle():
    """Data flows one way (slio <- slsim <- slbench, slio <- slrecon <- slbench): no module imports,
    even inside a function, a module that imports it back."""
    modules = _modules()
    graph = {}
    for name, path in modules.items():
        targets = set()
        for _, module, imported in _imports(path):
            target = f"{module}.{imported}" if imported and f"{module}.{imported}" in modules else module
            if target in modules and target != name:
                targets.add(target)
        graph[name] = targets
    state: dict[str, int] = {}  # 1: on the current path, 2: done

    def visit(node: str, path: list[str]) -> list[str] | None:
        state[node] = 1
        for target in sorted(graph[node]):
            if state.get(target) == 1:
                return path[path.index(target):] + [target]
            if target not in state:
                cycle = visit(target, path + [target])
                if cycle:
                    return cycle
        state[node] = 2
        return None

    for module in sorted(graph):
        if module not in state:
            cycle = visit(module, [module])
            assert cycle is None, " -> ".join(cycle)


#: a module (or compiled kernel file) longer than this must hold one concept and say which in its docstring
MODULE_LINES = 600


def test_a_long_module_says_which_one_concept_it_holds():
    long = []
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")) + sorted((REPO / package).rglob("*.pyx")):
            text = path.read_text()
            if text.count("\n") > MODULE_LINES:
                docstring = ast.get_docstring(ast.parse(text)) if path.suffix == ".py" else text[:3000]
                if "One concept" not in (docstring or ""):
                    long.append(f"{path.relative_to(REPO)}: {text.count(chr(10))} lines")
    assert not long, f"split these, or say in the docstring which one concept they hold ('One concept: ...'): {long}"
