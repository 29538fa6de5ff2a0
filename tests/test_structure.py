"""The package's shape (issue "one home per concept"): no import cycle, no module over 400 lines, and no private name
imported from another module. Read from the source with `ast`, so a violation fails here before review."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "mvlad_jax"
MAX_LINES = 400


def _modules() -> dict[str, Path]:
  found = {}
  for path in sorted(PACKAGE.rglob("*.py")):
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    if parts[-1] == "__init__":
      parts = parts[:-1]
    found[".".join(parts)] = path
  return found


def _imports(name: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, str, int]]:
  """(imported module, imported name or "", line) for every import of a package module, top level or local."""
  package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
  out = []
  for node in ast.walk(ast.parse(path.read_text(), str(path))):
    if isinstance(node, ast.ImportFrom):
      if node.level:
        base = package.split(".")[: len(package.split(".")) - node.level + 1]
        source = ".".join(base + ([node.module] if node.module else []))
      else:
        source = node.module or ""
      for alias in node.names:
        submodule = f"{source}.{alias.name}"
        if submodule in modules:
          out.append((submodule, "", node.lineno))
        elif source in modules:
          out.append((source, alias.name, node.lineno))
    elif isinstance(node, ast.Import):
      out.extend((alias.name, "", node.lineno) for alias in node.names if alias.name in modules)
  return out


def test_no_module_is_longer_than_the_limit():
  long = {name: n for name, path in _modules().items() if (n := len(path.read_text().splitlines())) > MAX_LINES}
  assert not long, f"modules over {MAX_LINES} lines: {long}"


def test_no_private_name_is_imported_across_modules():
  modules = _modules()
  private = [f"{path.name}:{line} imports {source}.{imported}"
             for name, path in modules.items()
             for source, imported, line in _imports(name, path, modules)
             if imported.startswith("_") and not imported.startswith("__") and source != name]
  assert not private, private


def test_the_import_graph_has_no_cycle():
  modules = _modules()
  graph = {name: sorted({src for src, _, _ in _imports(name, path, modules) if src != name})
           for name, path in modules.items()}
  # A package's __init__ importing its own submodules is how packages export names, not a cycle of concepts.
  graph = {name: [dep for dep in deps if not (dep.startswith(name + ".") and modules[name].name == "__init__.py")]
           for name, deps in graph.items()}
  state: dict[str, int] = {}
  stack: list[str] = []

  def visit(node: str):
    state[node] = 1
    stack.append(node)
    for dep in graph[node]:
      if state.get(dep) == 1:
        pytest.fail("import cycle: " + " -> ".join(stack[stack.index(dep):] + [dep]))
      if dep not in state:
        visit(dep)
    stack.pop()
    state[node] = 2

  for name in graph:
    if name not in state:
      visit(name)
