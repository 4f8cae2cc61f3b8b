"""The layering of ARCHITECTURE.md, read from the source: imports only go downwards.

- nothing under `service/` imports torch (the runtime and the Docker image carry none);
- no module under `service/core/` imports `service.formats` or `service.api` (the types live in the core);
- `service.formats` never imports `service.api`;
- no cycle among the module-level imports of `service/`.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, module_level_only: bool) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    nodes = tree.body if module_level_only else list(ast.walk(tree))
    out: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def _service_files() -> list[Path]:
    return sorted((REPO / "service").rglob("*.py"))


def test_nothing_under_service_imports_torch():
    offenders = {_module_name(p) for p in _service_files()
                 if any(m == "torch" or m.startswith("torch.") for m in _imports(p, module_level_only=False))}
    assert offenders == set()


def test_core_imports_neither_formats_nor_api():
    offenders = {}
    for p in _service_files():
        name = _module_name(p)
        if not name.startswith("service.core"):
            continue
        bad = {m for m in _imports(p, module_level_only=False)
               if m.startswith(("service.formats", "service.api", "service.commands", "service.cli"))}
        if bad:
            offenders[name] = sorted(bad)
    assert offenders == {}


def test_formats_do_not_import_the_api():
    offenders = {_module_name(p) for p in (REPO / "service" / "formats").rglob("*.py")
                 if any(m.startswith("service.api") for m in _imports(p, module_level_only=False))}
    assert offenders == set()


def test_no_import_cycle_among_service_modules():
    modules = {_module_name(p): p for p in _service_files()}
    graph = {}
    for name, path in modules.items():
        deps = set()
        for m in _imports(path, module_level_only=True):
            # `from service.core import catalogue` names the module service.core.catalogue
            while m and m not in modules:
                m = m.rpartition(".")[0]
            if m and m != name and not name.startswith(m + "."):  # a package's own __init__ is not a cycle
                deps.add(m)
        graph[name] = deps
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(n: str, stack: list[str]) -> bool:
        state[n] = 1
        for d in sorted(graph[n]):
            if state.get(d) == 1:
                cycle.extend(stack[stack.index(d):] + [d] if d in stack else [n, d])
                return True
            if d not in state and visit(d, stack + [d]):
                return True
        state[n] = 2
        return False

    for n in sorted(graph):
        if n not in state and visit(n, [n]):
            break
    assert cycle == []
