"""The package's layers import one way, and the heavy dependencies stay in their layer.

Layers, bottom to top (``docs/design.md``): a module may import package modules of
its own layer or of the layers below it, never above; no import cycle among modules
(function-local imports included); numpyro only under ``infer/``; matplotlib only under
``report/``; ``diffastro --help`` loads neither JAX nor any layer below ``cli``.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "diffastro_bayes"
LAYERS = ["errors", "physics", "io", "memory", "cards", "simulate", "plate", "solver", "infer", "analysis", "report", "cli"]
ONLY_IN = {"numpyro": "infer", "matplotlib": "report", "arviz_plots": "report"}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PKG.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(mod: str) -> int:
    parts = mod.split(".")
    if len(parts) == 1:  # the package itself: imports nothing of its own
        return -1
    return LAYERS.index(parts[1])


def _imports(path: Path):
    """(imported module, line) for every import in the file, function-local ones too."""
    mod = _module_name(path)
    pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(pkg.split(".")[: len(pkg.split(".")) - node.level + 1])
                target = f"{base}.{node.module}" if node.module else base
            else:
                target = node.module
            yield target, node.lineno
            for a in node.names:  # 'from diffastro_bayes.x import y' may import the module x.y
                yield f"{target}.{a.name}", node.lineno


MODULES = {_module_name(p): p for p in PKG.rglob("*.py")}


def _graph():
    g = {}
    for mod, path in MODULES.items():
        g[mod] = {(t, line) for t, line in _imports(path) if t in MODULES and t != mod}
    return g


def test_every_module_is_in_a_layer():
    for mod in MODULES:
        parts = mod.split(".")
        assert len(parts) == 1 or parts[1] in LAYERS, f"{mod} is in no layer of {LAYERS}"


def test_layers_import_downwards_only():
    bad = [f"{mod} (layer {mod.split('.')[1]}) imports {t} (line {line})"
           for mod, targets in _graph().items() for t, line in targets if _layer(t) > _layer(mod)]
    assert not bad, "\n".join(sorted(bad))


def test_no_import_cycle():
    g = {m: {t for t, _ in ts} for m, ts in _graph().items()}
    # a package's __init__ re-exporting its own modules is not a cycle with them
    for m in g:
        g[m] = {t for t in g[m] if not (t.startswith(m + ".") and MODULES[m].name == "__init__.py")}
    state, stack = {}, []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(g[m]):
            if state.get(t) == 1:
                cycle = stack[stack.index(t):] + [t]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m)


@pytest.mark.parametrize("dep", sorted(ONLY_IN))
def test_heavy_dependencies_stay_in_their_layer(dep):
    home = ONLY_IN[dep]
    bad = [f"{mod} line {line}" for mod, path in MODULES.items() for t, line in _imports(path)
           if t.split(".")[0] == dep and (len(mod.split(".")) < 2 or mod.split(".")[1] != home)]
    assert not bad, f"{dep} imported outside {home}/: " + ", ".join(sorted(set(bad)))


def test_help_loads_no_jax_and_no_layer_below_cli():
    code = ("import sys; from diffastro_bayes.cli.main import build_parser, _command_in; "
            "build_parser(_command_in([])).format_help(); "
            "print(sorted(m for m in sys.modules if m == 'jax' or m.startswith('jax.') or m in ('numpy', 'xarray')"
            " or (m.startswith('diffastro_bayes.') and not m.startswith('diffastro_bayes.cli'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
