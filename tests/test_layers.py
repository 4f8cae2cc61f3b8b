"""The layering of ARCHITECTURE.md, read from the source: imports only go downwards.

- nothing under `service/` imports torch (the runtime and the Docker image carry none);
- no module under `service/core/` imports `service.formats` or `service.api` (the types live in the core);
- `service.formats` never imports `service.api`;
- the typed function API (`service/workflows/`) imports neither the web API nor the CLI, and nothing
  below it (`service/core/`, `service/formats/`) imports it; the package's top holds only its frame
  (the CLI's entry, the client, errors, paths, the version);
- no cycle among the module-level imports of `service/`;
- no cycle at all among the modules of `service/`, `training/` and `export/`, counting every import
  statement (module level, inside functions, under `if TYPE_CHECKING:`);
- the numpy side of `training/` (the recipe, the learned filters) and `export.classical` import without
  torch, and a classical card is exported (`orinet export`) in a process where `import torch` fails.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import textwrap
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


def test_the_function_api_sits_between_the_core_and_the_shells():
    offenders = {}
    for p in _service_files():
        name = _module_name(p)
        imported = _imports(p, module_level_only=False)
        if name.startswith("service.workflows"):
            bad = {m for m in imported if m.startswith(("service.api", "service.commands", "service.cli"))}
        elif name.startswith(("service.core", "service.formats")):
            bad = {m for m in imported if m.startswith("service.workflows")}
        else:
            continue
        if bad:
            offenders[name] = sorted(bad)
    assert offenders == {}
    top = sorted(p.stem for p in (REPO / "service").glob("*.py"))
    assert top == ["__init__", "cli", "client", "errors", "paths", "version"]


def test_the_two_halves_of_training_stand_apart():
    """`training.networks` (torch) never imports `training.filters`; `training.filters` (numpy) imports
    `training.networks` only inside a function (the `tilt` fit's checkpoint writer), never at module level."""
    nets = {_module_name(p): _imports(p, module_level_only=False) for p in (REPO / "training" / "networks").rglob("*.py")}
    filt = {_module_name(p): _imports(p, module_level_only=True) for p in (REPO / "training" / "filters").rglob("*.py")}
    assert len(nets) == 5 and len(filt) == 5  # the package files and four modules each
    assert {n: sorted(m for m in i if m.startswith("training.filters")) for n, i in nets.items()} == {n: [] for n in nets}
    assert {n: sorted(m for m in i if m.startswith("training.networks")) for n, i in filt.items()} == {n: [] for n in filt}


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


# -- no import circle among service, training and export, whatever the kind of import ---------------------

PACKAGES = ("service", "training", "export")


def _all_imports(path: Path, name: str) -> set[str]:
    """Every module named by an import statement of `path` (module `name`), wherever it stands: module
    level, in a function, under `if TYPE_CHECKING:`; relative imports resolved. `from A import b` names A
    and A.b (b a module or a name in A)."""
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([base] if base else []))
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}
    return out


def _import_graph() -> dict[str, set[str]]:
    modules = {_module_name(p): p for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps = set()
        for m in _all_imports(path, name):
            while m and m not in modules:  # a name in a module → that module; outside the packages → nothing
                m = m.rpartition(".")[0]
            if m and m != name and not name.startswith(m + "."):  # a package's own __init__ is not a cycle
                deps.add(m)
        graph[name] = deps
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (a → … → a) per strongly connected component of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[set[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                components.append(comp)

    for v in sorted(graph):
        if v not in index:
            connect(v)

    def path_back(start: str, comp: set[str]) -> list[str]:
        # breadth-first inside the component: the shortest way from `start` back to itself
        prev: dict[str, str] = {}
        todo = [start]
        while todo:
            v = todo.pop(0)
            for w in sorted(graph[v] & comp):
                if w == start:
                    out = [v]
                    while out[-1] != start:
                        out.append(prev[out[-1]])
                    return [start, *reversed(out[:-1]), start] if v != start else [start, start]
                if w not in prev:
                    prev[w] = v
                    todo.append(w)
        raise AssertionError(f"no way back to {start} inside its component")

    return [path_back(min(comp), comp) for comp in components]


def test_the_cycle_finder_names_a_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e2"}, "e2": {"e"}}
    assert sorted(_cycles(graph)) == [["a", "b", "c", "a"], ["e", "e2", "e"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_among_service_training_and_export():
    """Function-level and `TYPE_CHECKING` imports count: a circle that only a lazy or a type-only import
    closes is still two modules that each need the other."""
    graph = _import_graph()
    assert {"training.filters.recipe", "export.classical", "service.core.models"} <= set(graph)  # the walk saw them
    cycles = [" → ".join(c) for c in _cycles(graph)]
    assert cycles == [], "import cycles: " + "; ".join(cycles)


# -- the numpy side without torch ---------------------------------------------------------------------------

# Run first in a fresh interpreter: from then on `import torch` (and any torch.*) raises ModuleNotFoundError,
# as on an install without the `train` extra. A finder, not `sys.modules["torch"] = None`: scipy's array-API
# helpers take any "torch" key in sys.modules for a loaded torch and then fail on its attributes.
_NO_TORCH = """
import sys


class _NoTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ModuleNotFoundError(f"No module named {name!r} (blocked by tests/test_layers.py)", name=name)
        return None


sys.meta_path.insert(0, _NoTorch())
"""
_TORCH_SIDE = ("torch", "training.networks.model", "training.networks.variants", "training.networks.train", "export.onnx_export")


def _run_without_torch(code: str, tmp_path: Path, timeout: int = 180) -> dict:
    """Run `code` (which sets `result`, a JSON-able dict) in a fresh interpreter where torch cannot be
    imported; returns `result` plus `torch_side`, the torch-side modules that got loaded anyway."""
    script = tmp_path / "no_torch.py"
    script.write_text(_NO_TORCH + textwrap.dedent(code) + textwrap.dedent(f"""
        import json

        try:
            import torch  # noqa: F401
            result["torch_blocked"] = False
        except ImportError:
            result["torch_blocked"] = True
        result["torch_side"] = sorted(m for m in sys.modules if m in {_TORCH_SIDE!r} or m.startswith("torch."))
        print("RESULT " + json.dumps(result))
        """), encoding="utf-8")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    r = subprocess.run([sys.executable, str(script)], check=False, capture_output=True, text=True, env=env, cwd=REPO,
                       timeout=timeout)
    assert r.returncode == 0, r.stdout + r.stderr
    line = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")][-1]
    out = json.loads(line[len("RESULT "):])
    assert out.pop("torch_blocked"), "the subprocess could import torch: the test does not test anything"
    return out


def test_the_numpy_recipe_and_the_classical_export_import_without_torch(tmp_path):
    out = _run_without_torch("""
        import json
        import export.classical, export.cli
        import training.data, training.filters.learned, training.filters.learned_vqf, training.filters.recipe, training.filters.tilt, training.networks.windows
        result = {"loaded": True}
        """, tmp_path)
    assert out == {"loaded": True, "torch_side": []}


def test_a_classical_card_is_exported_without_torch(tmp_path):
    """`orinet export` of a recipe run whose winner is classical (classical.json, written by the recipe's own
    `write_classical`) on two simulated recordings: no torch, and the folder holds a valid classical card."""
    out = _run_without_torch(f"""
        import json
        from pathlib import Path

        from service.cli import main
        from service.core import models as mdl
        from service.core import simulate as sim
        from service.core.imu_profile import IMU_BLOCK
        from training.filters.recipe import write_classical

        tmp = Path({str(tmp_path)!r})
        root, run, folder = tmp / "imu", tmp / "RUN", tmp / "models" / "mine"
        for i, name in enumerate(["A", "B"]):
            seq = sim.simulate(sim.SmoothMotion(rest_s=1.0), duration_s=8.0, rate_hz=100.0, seed=40 + i, name=name)
            sim.write_asl(seq, root / name, gyro_bias_rad_s=sim.DEFAULT_GYRO_BIAS_RAD_S)
        method, gains = "sins-tilt", {{"gain_rad_s": 0.05, "tau_s": 0.5}}
        record = {{"winner": method, "learned": False, "validation": {{method: 1.0}}}}
        recipe = {{"winner": method, "learned": False, "recordings": ["A", "B"], "calib_seconds": 2.0, "seconds": 1.0,
                   "validation": {{method: 1.0}}, "record": record,
                   "candidates": {{method: {{"final": {{"method": method, "gains": gains}}, "mean_deg": 1.0,
                                            "folds_deg": {{"A": 1.0, "B": 1.0}}, "learned": False}}}}}}
        write_classical(run, recipe, 100.0, root)
        rc = main(["export", str(run), "--out", str(folder), "--euroc", str(root), "--parity-sequence", "A"])
        card = mdl.read_card(folder)
        result = {{"rc": rc, "variant": card.variant, "classical": list(card.classical), "files": card.files,
                   "imu_block": IMU_BLOCK in card.extra, "sequences": card.training["sequences"],
                   "contents": sorted(p.name for p in folder.iterdir())}}
        """, tmp_path)
    assert out == {"rc": 0, "variant": "classical", "classical": ["sins-tilt", {"gain_rad_s": 0.05, "tau_s": 0.5}],
                   "files": {}, "imu_block": True, "sequences": ["A", "B"], "contents": ["model.json"],
                   "torch_side": []}
