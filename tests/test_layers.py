"""The import rule of the layout, checked on the source (README "Layout").

commands → (server_app, client_app) → federation → data → grasp; settings is read by federation,
the apps and the commands and itself imports only names from data/, grasp/models and strategies;
strategies/ is a library that imports nothing from the app. Function-level imports count too.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
APP = "mtf_grasp_app"

# layer of a module -> the project layers it may import (itself included)
# (errors, the user-error types, sits below every layer of the app: it imports nothing)
ALLOWED = {
    "errors": {"errors"},
    "grasp": {"grasp", "errors"},
    "data": {"data", "grasp", "errors"},
    "settings": {"settings", "data", "grasp", "strategies", "errors"},
    "federation": {"federation", "settings", "data", "grasp", "strategies", "errors"},
    "apps": {"federation", "settings", "data", "grasp", "strategies", "errors"},
    "commands": {"commands", "apps", "federation", "settings", "data", "grasp", "strategies", "errors"},
    "strategies": {"strategies"},
}
# third-party packages a layer must not import
FORBIDDEN_PACKAGES = {"errors": {"flwr", "ray", "torch"}, "grasp": {"flwr", "ray"}, "data": {"flwr", "ray"},
                      "settings": {"torch"}, "strategies": {"torch"}}
# the commands' shared helpers: the only command modules another command may import (evaluate: report --html
# runs it on each run's model.pt, through its parser and run(); simulate: experiments runs it once per cell;
# real_fewshot and train_central: experiments trains a real-fewshot grid's alone and central cells in process)
COMMAND_HELPERS = {f"{APP}.commands.{name}" for name in ("processes", "flwr_cli", "run_folders", "options",
                                                          "overlays", "ray_cluster", "evaluate", "simulate",
                                                          "real_fewshot", "train_central")}


def layer_of(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] == "strategies":
        return "strategies"
    if parts[0] != APP or len(parts) == 1:
        return None
    if parts[1] in ("server_app", "client_app"):
        return "apps"
    return parts[1] if parts[1] in ALLOWED else None


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_module(name: str) -> bool:
    path = REPO / Path(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def imported_modules(source: str, text: str, is_package: bool) -> list[tuple[int, str]]:
    """Every module an import statement of module ``source`` names (relative imports resolved)."""
    tree = ast.parse(text)
    package = source if is_package else source.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            # `from pkg import module` imports that module; `from module import name`, the module
            submodules = [f"{base}.{alias.name}" for alias in node.names if _is_module(f"{base}.{alias.name}")]
            found += [(node.lineno, name) for name in submodules or [base]]
    return found


def _same_command(source: str, target: str) -> bool:
    """Modules of one command package (commands/report/*) import each other."""
    command = f"{APP}.commands."
    return source.startswith(command) and target.startswith(command) and (
        source[len(command):].split(".")[0] == target[len(command):].split(".")[0])


def project_sources() -> list[tuple[str, str, bool]]:
    """(module, source text, is a package) of every module of the app and of strategies/."""
    paths = sorted([*(REPO / APP).rglob("*.py"), *(REPO / "strategies").rglob("*.py")])
    return [(module_name(p), p.read_text(), p.name == "__init__.py") for p in paths]


def violations(sources: list[tuple[str, str, bool]]) -> list[str]:
    found = []
    for source, text, is_package in sources:
        layer = layer_of(source)
        if layer is None:
            continue
        for line, target in imported_modules(source, text, is_package):
            where = f"{source}:{line} imports {target}"
            top = target.split(".")[0]
            if top in FORBIDDEN_PACKAGES.get(layer, ()):
                found.append(f"{where} ({layer} must not import {top})")
                continue
            target_layer = layer_of(target)
            if target_layer is None:
                continue
            if target_layer not in ALLOWED[layer]:
                found.append(f"{where} ({layer} may not import {target_layer})")
            elif layer == "strategies" and target == "strategies":
                found.append(f"{where} (strategies modules import siblings, not their own __init__)")
            elif (target_layer == "commands" and layer == "commands" and target not in COMMAND_HELPERS
                  and not _same_command(source, target)):
                found.append(f"{where} (a command imports only the shared helpers of commands/)")
    return found


def test_every_import_follows_the_layer_order():
    assert violations(project_sources()) == []


@pytest.mark.parametrize(
    ("module", "text", "reason"),
    [
        (f"{APP}.grasp.probe", "from mtf_grasp_app.federation import robot", "grasp may not import federation"),
        (f"{APP}.grasp.probe", "def f():\n    import flwr", "grasp must not import flwr"),
        (f"{APP}.data.probe", "from ..commands import predict", "data may not import commands"),
        (f"{APP}.federation.probe", "from mtf_grasp_app import client_app", "federation may not import apps"),
        (f"{APP}.commands.probe", "from mtf_grasp_app.commands import predict", "a command imports only the shared"),
        ("strategies.probe", "from strategies import MTFGrasp", "not their own __init__"),
        ("strategies.probe", "from mtf_grasp_app.settings import RunSettings", "strategies may not import settings"),
        (f"{APP}.settings", "import torch", "settings must not import torch"),
        (f"{APP}.errors", "from mtf_grasp_app.settings import RunSettings", "errors may not import settings"),
    ],
)
def test_the_checker_reports_each_kind_of_violation(module: str, text: str, reason: str):
    reported = violations([(module, text, False)])
    assert len(reported) == 1 and reason in reported[0]


@pytest.mark.parametrize("module", [f"{APP}.settings", f"{APP}.commands"])
def test_settings_and_the_command_table_import_without_torch(module: str):
    code = f"import sys, {module}; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "False"


def import_cycles(sources: list[tuple[str, str, bool]]) -> list[list[str]]:
    """Cycles in the module graph of ``sources`` (TYPE_CHECKING and function-level imports included)."""
    modules = {source for source, _, _ in sources}
    graph = {source: sorted({t for _, t in imported_modules(source, text, is_package) if t in modules and t != source})
             for source, text, is_package in sources}
    cycles, state = [], {}

    def visit(module: str, path: list[str]) -> None:
        state[module] = "open"
        for target in graph[module]:
            if state.get(target) == "open":
                cycles.append([*path[path.index(target):], target])
            elif target not in state:
                visit(target, [*path, target])
        state[module] = "done"

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    return cycles


def test_no_module_imports_itself_back():
    assert import_cycles(project_sources()) == []


def test_the_cycle_check_sees_a_cycle():
    sources = [("strategies.a", "from .b import x", False), ("strategies.b", "if 0:\n    from .a import y", False)]
    assert import_cycles(sources) == [["strategies.a", "strategies.b", "strategies.a"]]
