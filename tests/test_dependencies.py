"""The dependency picture: imports point down, policies never build training batches.

Read from the source with ``ast`` (no import side effects):

    data        <- nothing of ours
    objectives  <- data (and its own math); never modules, collectors, envs
    modules     <- data's keys only (no group builders); never objectives, collectors
    collectors  <- data, modules, envs; never objectives
    benchmarks  <- never torchrl_tmpo.testing
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "torchrl_tmpo"
GROUP_BUILDERS = {"independent_groups", "group_by_id"}


def _imports(path: Path) -> list[tuple[str, set[str]]]:
    """``(module, imported names)`` for every import in a file (``import a.b`` gives ``("a.b", set())``)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, set()) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            found.append((node.module, {alias.name for alias in node.names}))
    return found


def _ours(path: Path) -> list[tuple[str, set[str]]]:
    return [(module, names) for module, names in _imports(path) if module.startswith("torchrl_tmpo")]


def _files(folder: Path) -> list[Path]:
    return sorted(folder.rglob("*.py"))


FORBIDDEN = {
    "data": ("torchrl_tmpo.objectives", "torchrl_tmpo.modules", "torchrl_tmpo.collectors", "torchrl_tmpo.envs",
             "torchrl_tmpo.metrics", "torchrl_tmpo.trainers", "torchrl_tmpo.testing", "torchrl_tmpo.toys"),
    "objectives": ("torchrl_tmpo.modules", "torchrl_tmpo.collectors", "torchrl_tmpo.envs", "torchrl_tmpo.testing",
                   "torchrl_tmpo.toys"),
    "modules": ("torchrl_tmpo.objectives", "torchrl_tmpo.collectors", "torchrl_tmpo.envs", "torchrl_tmpo.testing"),
    "collectors": ("torchrl_tmpo.objectives", "torchrl_tmpo.testing"),
}


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_imports_point_down(layer):
    offenders = [f"{path.relative_to(ROOT)} imports {module}" for path in _files(PACKAGE / layer)
                 for module, _ in _ours(path) if module.startswith(FORBIDDEN[layer])]
    assert offenders == []


def test_no_policy_module_imports_the_group_builders():
    offenders = [f"{path.relative_to(ROOT)} imports {sorted(names & GROUP_BUILDERS)} from {module}"
                 for path in _files(PACKAGE / "modules") for module, names in _ours(path)
                 if module.startswith("torchrl_tmpo.data") and names & GROUP_BUILDERS]
    assert offenders == []


def test_no_benchmark_imports_the_test_helpers():
    offenders = [f"{path.relative_to(ROOT)} imports {module}" for path in _files(ROOT / "benchmarks")
                 for module, _ in _ours(path) if module.startswith("torchrl_tmpo.testing")]
    assert offenders == []
