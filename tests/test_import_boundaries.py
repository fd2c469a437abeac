"""The layers of the code as rules over every import statement (ARCHITECTURE.md, docs/architecture.md).

Three checks, all static over the source (so a lazy import inside a function counts too), plus one
live check in a fresh interpreter:
- the device side (`edge/`, `firmware_bridge/`) never imports the build side (torch, transformers,
  optimum, onnx, `export`), and `firmware_bridge/` never imports `edge`;
- each layer of `edge/` and of `firmware_bridge/` imports only the layers below it (`LAYERS`): no
  backend imports a mock or a factory, no base module imports its children;
- no two modules of the project import each other, directly or round a circle;
- no module is longer than `MAX_MODULE_LINES` (split it along its seams instead).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("edge", "firmware_bridge", "export")
MAX_MODULE_LINES = 600
FORBIDDEN = {
    "edge": {"torch", "transformers", "optimum", "export", "onnx", "onnxscript"},
    "firmware_bridge": {"torch", "transformers", "optimum", "export", "onnx", "onnxscript", "edge"},
}

# What each layer may import from the project besides itself; an entry allows that module and every
# module under it. A layer is a subpackage or a module; a module belongs to its longest layer name.
CORE = {"edge.actions", "edge.geometry", "edge.frames"}
FW_BASE = {"firmware_bridge.errors", "firmware_bridge.deadlines", "firmware_bridge.mount",
           "firmware_bridge.continuous"}
LAYERS: dict[str, set[str]] = {
    # edge/: core, then inference / sim / camera / calibration, then daemon, then the CLI on top
    "edge.actions": set(),
    "edge.frames": set(),
    "edge.geometry": {"edge.actions"},
    "edge.inference": CORE,
    "edge.sim": CORE,
    "edge.camera": CORE | {"edge.sim"},
    "edge.calibration": CORE | {"firmware_bridge"},
    "edge.daemon": CORE | {"edge.inference", "edge.camera", "edge.calibration", "firmware_bridge"},
    "edge.eval": CORE | {"edge.inference", "edge.camera", "edge.sim", "edge.calibration", "edge.daemon",
                         "firmware_bridge"},
    "edge.cli": CORE | {"edge.inference", "edge.camera", "edge.sim", "edge.calibration", "edge.daemon",
                        "edge.eval", "firmware_bridge"},
    # firmware_bridge/: errors and the Mount interface, the backends, the mocks, then the factories
    "firmware_bridge.errors": set(),
    "firmware_bridge.ports": set(),
    "firmware_bridge.deadlines": {"firmware_bridge.errors"},
    "firmware_bridge.continuous": {"firmware_bridge.errors"},
    "firmware_bridge.mount": {"firmware_bridge.errors", "firmware_bridge.deadlines",
                              "firmware_bridge.continuous"},
    # presets are built on the Mount interface (above it); their file is written like the Grbl state files
    "firmware_bridge.presets": FW_BASE | {"firmware_bridge.grbl.state_file"},
    "firmware_bridge.onvif": FW_BASE,
    "firmware_bridge.watchdog": FW_BASE,  # above the interface, beside the backends: it watches any Mount
    "firmware_bridge.grbl": FW_BASE | {"firmware_bridge.ports"},
    "firmware_bridge.modbus": FW_BASE | {"firmware_bridge.ports"},
    "firmware_bridge.mock": FW_BASE | {"firmware_bridge.grbl.protocol", "firmware_bridge.modbus.profile"},
    "firmware_bridge.connect": FW_BASE | {"firmware_bridge.grbl", "firmware_bridge.modbus",
                                          "firmware_bridge.mock", "firmware_bridge.onvif"},
    "firmware_bridge.modbus_sim": FW_BASE | {"firmware_bridge.connect", "firmware_bridge.mock",
                                             "firmware_bridge.modbus"},
    "firmware_bridge": {"firmware_bridge.mount", "firmware_bridge.connect", "firmware_bridge.ports",
                        "firmware_bridge.errors"},
}


def _module_name(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))}


def _imports(path: Path, module: str) -> set[str]:
    """Every module name an import statement in `path` names (relative imports resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)  # `from pkg import module`
    return names


def _project_graph() -> dict[str, set[str]]:
    modules = _modules()
    return {m: {n for n in _imports(p, m) if n in modules and n != m} for m, p in modules.items()}


def _under(module: str, name: str) -> bool:
    return module == name or module.startswith(name + ".")


def _layer(module: str) -> str | None:
    """The longest layer name `module` is under; the package root `firmware_bridge` only as itself."""
    for layer in sorted(LAYERS, key=len, reverse=True):
        if _under(module, layer) and (layer != "firmware_bridge" or module == layer):
            return layer
    return None


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_forbidden_import_statement(package):
    offenders = {}
    for module, path in _modules().items():
        if module.split(".")[0] != package:
            continue
        bad = {n.split(".")[0] for n in _imports(path, module)} & FORBIDDEN[package]
        if bad:
            offenders[module] = sorted(bad)
    assert not offenders, f"device-side modules import build-side packages: {offenders}"


def test_every_device_module_belongs_to_a_layer():
    orphans = [m for m in _modules() if m.split(".")[0] in FORBIDDEN and m != "edge" and _layer(m) is None]
    assert not orphans, f"add these to a layer in LAYERS (and docs/architecture.md): {orphans}"


def test_each_layer_imports_only_the_layers_below_it():
    offenders = []
    for module, imported in _project_graph().items():
        layer = _layer(module)
        if layer is None:
            continue
        for name in imported:
            if _layer(name) != layer and not any(_under(name, allowed) for allowed in LAYERS[layer]):
                offenders.append(f"{module} -> {name}")
    assert not offenders, "imports against the layers:\n" + "\n".join(sorted(offenders))


def _find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt):], nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_no_import_circle():
    # A package's __init__ re-exporting its own submodules is not a circle of the code's layers.
    graph = {m: {n for n in deps if not n.startswith(m + ".")} for m, deps in _project_graph().items()}
    cycle = _find_cycle(graph)
    assert cycle is None, "import circle: " + " -> ".join(cycle or [])


def test_no_module_is_too_long():
    long = {m: n for m, p in _modules().items() if (n := len(p.read_text(encoding="utf-8").splitlines()))
            > MAX_MODULE_LINES}
    assert not long, f"modules over {MAX_MODULE_LINES} lines (split them along their seams): {long}"


def test_the_checks_see_lazy_imports_and_circles(tmp_path):
    sample = tmp_path / "sample.py"
    sample.write_text("def f():\n    from export.tiny import make_checkpoint\n    import torch.nn\n")
    assert {"export.tiny", "torch.nn"} <= _imports(sample, "sample")
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None


def test_importing_every_device_module_loads_no_build_side_package():
    modules = sorted(m for m in _modules() if m.split(".")[0] in FORBIDDEN and not m.endswith("__main__"))
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        "build_side = {'torch', 'transformers', 'optimum', 'export'}\n"
        "bad = sorted({n.split('.')[0] for n in sys.modules} & build_side)\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"importing the device modules loaded {out.stdout.strip()}"
