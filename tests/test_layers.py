"""The house rules: commands at the top of foarjax/, packages below, imports one way, no MuJoCo under data/policy.

Every ``import`` in every module (function-level ones included) is read with ``ast`` and checked against
the layer each package may use (docs/design.md, "Layers").
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys

import foarjax

ROOT = os.path.dirname(os.path.abspath(foarjax.__file__))
COMMANDS = {"demos", "train", "rollout", "openloop", "export"}
BASE = {"foarjax"}  # the package root: __version__, _xla_env
ALLOWED = {  # package -> the packages it may import (besides itself and the root)
    "common": set(),
    "nn": {"common"},
    "sim": {"common"},
    "data": {"common"},  # not sim: the training pipeline loads without MuJoCo
    "collect": {"common", "sim", "data"},
    "policy": {"common", "nn"},
    "control": {"common"},
    "runs": {"common", "data", "policy", "sim"},
    "training": {"common", "nn", "sim", "data", "collect", "policy", "runs"},
    "evaluation": {"common", "sim", "data", "policy", "runs", "training", "control"},
}
MUJOCO_FREE = ("common", "nn", "data", "policy", "control")


def _modules():
    for folder, _, files in os.walk(ROOT):
        for name in sorted(files):
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                yield os.path.relpath(path, ROOT), path


def _imports(path: str):
    """(module names imported, line) for every import statement, the targets of ``from foarjax import x`` as
    ``foarjax.x``."""
    for node in ast.walk(ast.parse(open(path).read())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "foarjax":
                yield from ((f"foarjax.{a.name}", node.lineno) for a in node.names)
            else:
                yield node.module, node.lineno
        elif isinstance(node, ast.Import):
            yield from ((a.name, node.lineno) for a in node.names)


def _package(module: str) -> str:
    """'foarjax.sim.camera' -> 'sim', 'foarjax.train' -> 'train' (a command); the root's own names -> 'foarjax'."""
    parts = module.split(".")
    return "foarjax" if len(parts) == 1 or parts[1] in ("__version__", "_xla_env") else parts[1]


def test_top_level_holds_commands_and_packages_only():
    entries = {e for e in os.listdir(ROOT) if not e.startswith("__pycache__")}
    modules = {e[:-3] for e in entries if e.endswith(".py")}
    assert modules - {"__init__", "_xla_env"} == COMMANDS, sorted(modules)
    packages = {e for e in entries if os.path.isdir(os.path.join(ROOT, e))}
    assert packages == set(ALLOWED), sorted(packages)


def test_imports_run_one_way():
    wrong = []
    for rel, path in _modules():
        owner = rel.split(os.sep)[0].removesuffix(".py")
        if owner in COMMANDS or owner in ("__init__", "_xla_env"):
            continue
        for module, line in _imports(path):
            if not module.startswith("foarjax"):
                continue
            target = _package(module)
            if target in BASE or target == owner:
                continue
            if target not in ALLOWED[owner]:
                wrong.append(f"{rel}:{line} ({owner}) imports {module} ({target})")
    assert not wrong, "\n".join(wrong)


def test_lower_layers_never_name_mujoco():
    wrong = [f"{rel}:{line} imports {module}" for rel, path in _modules() if rel.split(os.sep)[0] in MUJOCO_FREE
             for module, line in _imports(path) if module.split(".")[0] in ("mujoco", "mujoco_mjx")]
    assert not wrong, "\n".join(wrong)


def test_data_and_policy_import_with_mujoco_absent():
    code = ("import sys; sys.modules['mujoco'] = None; sys.modules['mujoco.mjx'] = None\n"
            "import foarjax.data, foarjax.data.pipeline, foarjax.policy, foarjax.common.camera, foarjax.control\n"
            "from foarjax import policy; policy.get('foar')\n"
            "assert 'foarjax.sim' not in sys.modules, 'foarjax.sim was imported'\n"
            "print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]


def test_a_missing_mujoco_is_seen_by_the_check_itself():
    # the guard above is real: with mujoco blocked, the simulator does not import
    code = "import sys; sys.modules['mujoco'] = None\nimport foarjax.sim"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode != 0 and "mujoco" in out.stderr
