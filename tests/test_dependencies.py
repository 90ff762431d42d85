"""The dependency picture: every package imports only the packages below it (docs/architecture.md).

Read from the source with ``ast`` (no import side effects). ``ALLOWED[package]`` lists what a
package may import of ours besides itself; everything else is refused, so a new package needs a
rule here before it can be imported by anything:

    checks, _deprecation, worker_errors   <- nothing of ours (neutral)
    torchrl_internals                     <- worker_errors
    data                                  <- checks
    metrics                               <- checks
    rewards                               <- checks, data
    modules                               <- checks, data (its keys only: no group builders)
    toys                                  <- checks, data, modules
    objectives                            <- checks, data
    envs (simulator adapters)             <- checks, data, worker_errors, torchrl_internals
    collectors                            <- checks, data, modules, envs, worker_errors, torchrl_internals
    trainers                              <- checks
    tasks                                 <- checks, data, envs, rewards, metrics
    experiments (the examples' harness)   <- everything above

Then: no private name (``_x``) is imported from another package, and importing the collectors, the
losses or the T2I pieces costs no robot simulator (checked in a fresh interpreter).
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "torchrl_tmpo"
GROUP_BUILDERS = {"independent_groups", "group_by_id"}
NEUTRAL = ("checks", "_deprecation", "worker_errors", "torchrl_internals")
ALLOWED = {
    **{name: set() for name in NEUTRAL},
    "torchrl_internals": {"worker_errors"},
    "data": {"checks"},
    "metrics": {"checks"},
    "rewards": {"checks", "data", "_deprecation"},
    "modules": {"checks", "data"},
    "toys": {"checks", "data", "modules"},
    "objectives": {"checks", "data"},
    "envs": {"checks", "data", "worker_errors", "torchrl_internals", "_deprecation"},
    "collectors": {"checks", "data", "modules", "envs", "worker_errors", "torchrl_internals", "_deprecation"},
    "trainers": {"checks", "_deprecation"},
    "tasks": {"checks", "data", "envs", "rewards", "metrics"},
    "experiments": {"checks", "data", "metrics", "rewards", "modules", "toys", "objectives", "envs", "collectors",
                    "trainers", "tasks"},
    "__init__": {"objectives"},
}
SIMULATORS = ("mujoco", "metaworld", "robosuite", "gymnasium_robotics")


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
    return [(module, names) for module, names in _imports(path) if module.split(".")[0] == "torchrl_tmpo"]


def _package_of(path: Path) -> str:
    """The top-level package (or neutral module) of a file of ours: ``objectives``, ``checks``, ..."""
    parts = path.relative_to(PACKAGE).parts
    return parts[0] if len(parts) > 1 else Path(parts[0]).stem


def _imported_package(module: str, names: set[str]) -> list[str]:
    """What ``from module import names`` imports of ours, as top-level packages."""
    parts = module.split(".")
    if len(parts) > 1:
        return [parts[1]]
    return sorted(names)  # ``from torchrl_tmpo import objectives`` or a public re-export of __init__


def _library_files() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def test_every_package_has_a_rule():
    packages = {_package_of(path) for path in _library_files()}
    assert packages - set(ALLOWED) == set(), "give a new package its import rule in ALLOWED"


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_imports_point_down(package):
    offenders = []
    for path in _library_files():
        if _package_of(path) != package:
            continue
        for module, names in _ours(path):
            for imported in _imported_package(module, names):
                if imported != package and imported not in ALLOWED[package]:
                    offenders.append(f"{path.relative_to(ROOT)} imports {module} ({imported})")
    assert offenders == []


def test_the_rules_hold_no_cycle():
    """A package may not reach itself through the allowed imports (the layers are a DAG)."""
    def reachable(start: str) -> set[str]:
        seen, todo = set(), list(ALLOWED[start])
        while todo:
            name = todo.pop()
            if name not in seen:
                seen.add(name)
                todo += ALLOWED.get(name, ())
        return seen

    assert [package for package in ALLOWED if package in reachable(package)] == []


def test_no_policy_module_imports_the_group_builders():
    offenders = [f"{path.relative_to(ROOT)} imports {sorted(names & GROUP_BUILDERS)} from {module}"
                 for path in sorted((PACKAGE / "modules").rglob("*.py")) for module, names in _ours(path)
                 if module.startswith("torchrl_tmpo.data") and names & GROUP_BUILDERS]
    assert offenders == []


def test_no_private_name_is_imported_across_packages():
    offenders = []
    for path in [*_library_files(), *sorted((ROOT / "examples").glob("*.py")), *sorted((ROOT / "benchmarks").glob("*.py"))]:
        here = _package_of(path) if PACKAGE in path.parents else path.parent.name
        for module, names in _ours(path):
            there = module.split(".")[1] if "." in module else "__init__"
            private = sorted(name for name in names if name.startswith("_") and not name.startswith("__"))
            if private and there != here:
                offenders.append(f"{path.relative_to(ROOT)} imports {private} from {module}")
    assert offenders == []


def _modules_loaded_by(statement: str, *, after: str = "") -> set[str]:
    """Top-level module names that ``statement`` adds to ``sys.modules`` in a fresh interpreter (after ``after``)."""
    code = (f"import sys\n{after}\nbefore = set(sys.modules)\n{statement}\n"
            "print(' '.join(sorted({name.split('.')[0] for name in set(sys.modules) - before})))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    return set(result.stdout.split())


@pytest.mark.parametrize("statement", ["import torchrl_tmpo.collectors", "import torchrl_tmpo.objectives",
                                       "import torchrl_tmpo.rewards", "import torchrl_tmpo.modules"])
def test_importing_the_library_costs_no_robot_simulator(statement):
    """TorchRL's own ``torchrl.envs`` imports MuJoCo where it is installed (its custom MuJoCo envs), so the
    check counts what our import adds after TorchRL's: none of the four simulators."""
    loaded = _modules_loaded_by(statement, after="import torchrl.envs, torchrl.collectors, torchrl.objectives")
    assert loaded & set(SIMULATORS) == set()
    assert "torchrl_tmpo" in loaded  # the check saw the import happen


def test_the_collectors_never_import_metaworld_robosuite_or_gymnasium_robotics():
    assert _modules_loaded_by("import torchrl_tmpo.collectors") & {"metaworld", "robosuite", "gymnasium_robotics"} \
        == set()


def test_every_package_imports_with_the_simulators_absent():
    """With the four simulators unimportable (as without the robotics extra), every package still imports."""
    block = "\n".join(f"sys.modules[{name!r}] = None" for name in SIMULATORS)
    packages = sorted({_package_of(path) for path in _library_files()} - {"__init__"})
    statement = "\n".join(f"import torchrl_tmpo.{package}" for package in packages)
    assert "torchrl_tmpo" in _modules_loaded_by(statement, after=block)
