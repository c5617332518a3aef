"""The package's layers import downward only, and no module reaches into another's private names.

Layers, lowest first (a module may import its own layer and the ones below):
  helpers (utils, paths, config, shapes, vocab) < tasks < data < modules (models) < policy < viz < serve, gym_envs
  < eval < lit < training < sweep < reports (eval.table) < entry points (cli, entry, quickstart).
The robot side (policy, serve) therefore never loads Lightning, and the simulator side (tasks) never
loads the datasets built on it.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "fmvla"
LAYERS = {
    "fmvla": 0, "fmvla.utils": 0, "fmvla.paths": 0, "fmvla.config": 0, "fmvla.resolvers": 0, "fmvla.shapes": 0,
    "fmvla.vocab": 0,
    "fmvla.tasks": 1,
    "fmvla.data": 2,
    "fmvla.modules": 3,
    "fmvla.policy": 4,
    "fmvla.viz": 5,
    "fmvla.serve": 6, "fmvla.gym_envs": 6,
    "fmvla.eval": 7,
    "fmvla.lit": 8,
    "fmvla.training": 9,
    "fmvla.sweep": 10,
    "fmvla.eval.table": 11,
    "fmvla.cli": 12, "fmvla.entry": 12, "fmvla.quickstart": 12,
}


def layer(module: str) -> int:
    """The layer of the longest LAYERS prefix of `module` ("fmvla" itself names only the package root)."""
    parts = module.split(".")
    for i in range(len(parts), 1, -1):
        if ".".join(parts[:i]) in LAYERS:
            return LAYERS[".".join(parts[:i])]
    if module == "fmvla":
        return LAYERS["fmvla"]
    raise KeyError(f"{module} is in no layer: add it to LAYERS in {__file__}")


def module_name(path: Path) -> str:
    return ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__")


def imports(path: Path):
    """(imported module, [names]) of every absolute fmvla import, including those inside functions."""
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.level > 0:
            raise AssertionError(f"{path}: relative import (line {node.lineno}): fmvla imports absolutely")
        if isinstance(node, ast.ImportFrom) and node.module == "fmvla":  # from fmvla import tasks -> fmvla.tasks
            yield from ((f"fmvla.{a.name}", []) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("fmvla"):
            yield node.module, [a.name for a in node.names]
        elif isinstance(node, ast.Import):
            yield from ((a.name, []) for a in node.names if a.name.startswith("fmvla"))


MODULES = sorted(PACKAGE.rglob("*.py"))


def test_every_module_is_in_a_layer():
    assert len(MODULES) > 50
    for path in MODULES:
        layer(module_name(path))
    with pytest.raises(KeyError, match="fmvla.newpkg.x is in no layer"):
        layer("fmvla.newpkg.x")


def test_imports_go_downward_only():
    upward = [f"{module_name(p)} (layer {layer(module_name(p))}) -> {target} (layer {layer(target)})"
              for p in MODULES for target, _ in imports(p) if layer(target) > layer(module_name(p))]
    assert not upward, "imports from a layer above:\n" + "\n".join(upward)


def test_no_private_names_cross_modules():
    private = [f"{module_name(p)} -> {target}.{n}" for p in MODULES for target, names in imports(p)
               for n in names if n.startswith("_") and target != module_name(p)]
    assert not private, "private names imported across modules:\n" + "\n".join(private)


def test_the_checker_sees_an_upward_import(tmp_path):
    # the rule itself: data importing the policy is upward, the policy importing data is not
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from fmvla.policy.config import MemoryConfig\n")
    assert [t for t, _ in imports(bad)] == ["fmvla.policy.config"]
    assert layer("fmvla.policy.config") > layer("fmvla.data.store")
    assert layer("fmvla.data.store") < layer("fmvla.policy.runtime")


def test_the_robot_side_loads_neither_lightning_nor_hydra():
    # a robot runs the policy (and its server) from the checkpoint file alone: no training stack on import
    code = ("import sys, fmvla.policy.runtime, fmvla.serve.server; "
            "print(sorted(m for m in ('lightning', 'hydra', 'pytorch_lightning') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
