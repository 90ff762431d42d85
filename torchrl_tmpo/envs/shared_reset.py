"""Batched envs whose groups of slots can share a reset (for the GroupedCollector).

Shared resets per env type (what the GroupedCollector relies on):

* gymnasium envs (classic control, gymnasium-robotics PointMaze and Fetch): the same reset
  seed gives a bitwise-identical reset, so ``SerialEnv`` / ``ParallelEnv`` of ``GymEnv``
  reset with ``list_of_kwargs=[{"seed": s_g}, ...]`` share the group's state;
* natively batched envs (:class:`~torchrl_tmpo.tasks.WallDetourEnv`,
  :class:`~torchrl_tmpo.envs.GymnasiumGroupEnv`) take a ``group_seed`` reset entry instead;
* MetaWorld: :func:`~torchrl_tmpo.envs.metaworld_group_env` clones the group's first slot;
* robosuite: :func:`~torchrl_tmpo.envs.robosuite_group_env` (exact seeded resets, every slot
  built with the same construction seed, ``hard_reset=False``).

The table in ``docs/architecture.md`` lists them side by side.
"""

from __future__ import annotations

import contextlib
import importlib.util
import inspect
import json
import os
import tempfile
import uuid
import warnings
import weakref
from collections.abc import Callable
from typing import Any

from torchrl.envs import EnvBase, GymEnv, ParallelEnv, SerialEnv
from torchrl.envs.batched_envs import BatchedEnvBase

from torchrl_tmpo.torchrl_internals import wrap_step_and_reset
from torchrl_tmpo.worker_errors import error_record

# The robotics extra is optional, and importing gymnasium-robotics imports MuJoCo: it is imported
# on first use (register_gymnasium_robotics), never when this module is imported.
HAS_GYMNASIUM_ROBOTICS = importlib.util.find_spec("gymnasium_robotics") is not None


def register_gymnasium_robotics() -> None:
    """Imports gymnasium-robotics and registers its envs with gymnasium (once per process).

    Every builder of a gymnasium-robotics env calls it first, in the process that builds the env
    (a TorchRL worker included), so that importing :mod:`torchrl_tmpo.envs` costs no simulator.

    Raises:
        ImportError: without gymnasium-robotics (``pip install 'torchrl-tmpo[robotics]'``).
    """
    if not HAS_GYMNASIUM_ROBOTICS:
        raise ImportError("this env needs gymnasium-robotics: pip install 'torchrl-tmpo[robotics]'.")
    import gymnasium
    import gymnasium_robotics

    gymnasium.register_envs(gymnasium_robotics)

__all__ = ["SlotEnvFactory", "grouped_env", "pointmaze_env", "pop_error_records", "pop_error_reports",
           "register_gymnasium_robotics", "static_attribute", "HAS_GYMNASIUM_ROBOTICS"]


def _remove_report(path: str, owner_pid: int) -> None:
    # Only the process that made the factory owns the file (a forked copy must not delete it).
    if os.getpid() == owner_pid:
        with contextlib.suppress(OSError):
            os.remove(path)


class SlotEnvFactory:
    """Builds the env of one slot and makes its step and reset errors name the slot (picklable).

    Inside a worker process (one of a ``ParallelEnv``'s), TorchRL's parent only learns that
    the worker died (``"Cannot proceed, worker 2 dead."``): before the error leaves the
    worker, its :func:`~torchrl_tmpo.worker_errors.error_record` (plain data, written as JSON)
    is also written to :attr:`report_path`, which :meth:`pop_error_record` reads back in the
    parent (the :class:`~torchrl_tmpo.collectors.GroupedCollector` raises it there as the
    slot's own error: :mod:`torchrl_tmpo.worker_errors`). Nothing is written in the process
    that built the factory (a ``SerialEnv`` raises the slot's error directly); a report nobody
    read is deleted with the factory.

    Args:
        make_env: builds the slot's env (called with the batched env's ``create_env_kwargs``).
        slot: the slot's index, named in the errors.

    Examples:
        >>> from tensordict import TensorDict
        >>> factory = SlotEnvFactory(lambda: GymEnv("Pendulum-v1"), slot=3)
        >>> env = factory()
        >>> try:
        ...     env.step(TensorDict())  # no action
        ... except RuntimeError as error:
        ...     print(str(error)[:58])
        the env of slot 3 raised during a step: KeyError('key "act
        >>> factory.pop_error_record() is None  # same process: no report
        True
    """

    def __init__(self, make_env: Callable[..., EnvBase], slot: int) -> None:
        self.make_env, self.slot = make_env, slot
        # A fresh name per factory: several batched envs (and runs) may fail at once.
        self.report_path = os.path.join(tempfile.gettempdir(), f"torchrl_tmpo-slot{slot}-{uuid.uuid4().hex}.err")
        self.owner_pid = os.getpid()
        weakref.finalize(self, _remove_report, self.report_path, self.owner_pid)

    def __call__(self, **kwargs) -> EnvBase:
        return wrap_step_and_reset(self.make_env(**kwargs), self._tagged)

    def _tagged(self, method: Callable, what: str) -> Callable:
        slot = self.slot

        def tagged(*args, **kwargs):
            try:
                return method(*args, **kwargs)
            except Exception as error:
                tagged_error = RuntimeError(f"the env of slot {slot} raised during a {what}: {error!r}")
                tagged_error.__cause__ = error
                if os.getpid() != self.owner_pid:
                    self._write_report(tagged_error)
                raise tagged_error from error

        return tagged

    def _write_report(self, error: BaseException) -> None:
        record = error_record(error, f"the ParallelEnv worker of slot {self.slot}")
        partial_path = f"{self.report_path}.{os.getpid()}.part"
        try:  # written then renamed: the parent never reads half a report
            with open(partial_path, "w") as file:
                json.dump(record, file)
            os.replace(partial_path, self.report_path)
        except (OSError, TypeError, ValueError):  # reporting must never hide the env's own error
            with contextlib.suppress(OSError):
                os.remove(partial_path)

    def pop_error_record(self) -> dict | None:
        """The error record a worker process reported for this slot (then deleted), or None.

        A :func:`~torchrl_tmpo.worker_errors.error_record`; raise it with
        :func:`~torchrl_tmpo.worker_errors.rebuild_error`. A file that is not such a record is
        deleted and ignored.
        """
        try:
            with open(self.report_path) as file:
                text = file.read()
        except OSError:
            return None
        _remove_report(self.report_path, os.getpid())
        try:
            record = json.loads(text)
        except ValueError:
            return None
        return record if isinstance(record, dict) else None

    def pop_error_report(self) -> str | None:
        """Deprecated (use :meth:`pop_error_record`): the reported error as text, or None."""
        warnings.warn("SlotEnvFactory.pop_error_report is deprecated: use pop_error_record (an error record, "
                      "raised by torchrl_tmpo.worker_errors.rebuild_error); the old name will be removed in the "
                      "next release.", DeprecationWarning, stacklevel=2)
        record = self.pop_error_record()
        return None if record is None else _report_text(record)


def pop_error_records(env: EnvBase) -> list[dict]:
    """The error records the :class:`SlotEnvFactory` workers of a ``ParallelEnv`` reported (then deleted).

    ``env`` may be the batched env or a ``TransformedEnv`` of it; the lookup never triggers
    TorchRL's attribute dispatch to the workers. Envs built otherwise report nothing. Raise a
    record with :func:`~torchrl_tmpo.worker_errors.rebuild_error`.

    Examples:
        >>> pop_error_records(grouped_env(lambda: GymEnv("Pendulum-v1"), num_groups=1, group_size=2))
        []
    """
    while not isinstance(env, BatchedEnvBase):
        env = static_attribute(env, "base_env")
        if env is None:
            return []
    factories = static_attribute(env, "create_env_fn") or ()
    records = [factory.pop_error_record() for factory in factories if isinstance(factory, SlotEnvFactory)]
    return [record for record in records if record is not None]


def pop_error_reports(env: EnvBase) -> list[str]:
    """Deprecated (use :func:`pop_error_records`): the reported errors as text."""
    warnings.warn("pop_error_reports is deprecated: use pop_error_records (error records, raised by "
                  "torchrl_tmpo.worker_errors.rebuild_error); the old name will be removed in the next release.",
                  DeprecationWarning, stacklevel=2)
    return [_report_text(record) for record in pop_error_records(env)]


def _report_text(record: dict) -> str:
    """The text the deprecated report readers returned: the error, then the worker's traceback."""
    return (f"{record.get('message')}\n\nTraceback in the env's worker process (pid {record.get('pid')}):\n"
            f"{record.get('traceback', '')}")


def static_attribute(obj: Any, name: str) -> Any:
    """``obj.name`` or None, without calling ``obj.__getattr__``.

    TorchRL's batched envs forward unknown attributes to their workers (an unstarted
    ``SerialEnv`` recurses), and ``TransformedEnv`` forwards them to its base env. This reads
    the instance dict, the class (evaluating a property), and ``nn.Module``'s sub-modules
    (where a ``TransformedEnv`` keeps ``base_env``).

    Examples:
        >>> from torchrl.envs import StepCounter, TransformedEnv
        >>> env = TransformedEnv(SerialEnv(2, lambda: GymEnv("Pendulum-v1")), StepCounter())
        >>> type(static_attribute(env, "base_env")).__name__, static_attribute(env, "group_seed_key")
        ('SerialEnv', None)
    """
    try:
        value = inspect.getattr_static(obj, name)
    except AttributeError:
        modules = (vars(obj).get("_modules") or {}) if hasattr(obj, "__dict__") else {}
        return modules.get(name)
    if isinstance(value, property):
        try:
            return value.__get__(obj, type(obj))
        except AttributeError:
            return None
    return value


def grouped_env(
    make_env: Callable[[], EnvBase], num_groups: int, group_size: int, *, backend: str = "serial"
) -> SerialEnv | ParallelEnv:
    """A batched env of ``num_groups * group_size`` slots (slot ``g * K + k``).

    An error raised by a slot's env during a step or a reset is re-raised naming the slot (in
    the worker process for ``backend="parallel"``, where it is also reported back: see
    :class:`SlotEnvFactory`).

    Args:
        make_env: builds one env (a picklable callable for ``backend="parallel"``).
        num_groups, group_size: G and K.
        backend: ``"serial"`` (one process) or ``"parallel"`` (one worker per slot).

    Examples:
        >>> env = grouped_env(lambda: GymEnv("Pendulum-v1"), num_groups=2, group_size=2)
        >>> td = env.reset(list_of_kwargs=[{"seed": s} for s in (0, 0, 1, 1)])
        >>> bool((td["observation"][0] == td["observation"][1]).all()), tuple(env.batch_size)
        (True, (4,))
    """
    if group_size < 2:
        raise ValueError(f"group_size must be >= 2, got {group_size}.")
    if backend not in ("serial", "parallel"):
        raise ValueError(f"backend must be 'serial' or 'parallel', got {backend!r}.")
    batched = SerialEnv if backend == "serial" else ParallelEnv
    slots = num_groups * group_size
    return batched(slots, [SlotEnvFactory(make_env, slot) for slot in range(slots)])


def pointmaze_env(env_id: str = "PointMaze_UMaze-v3", **kwargs) -> GymEnv:
    """A gymnasium-robotics PointMaze as a TorchRL ``GymEnv`` (observation: position and velocity).

    ``kwargs`` go to ``gymnasium.make`` (e.g. ``maze_map=...``, ``continuing_task=False``).
    """
    register_gymnasium_robotics()
    return GymEnv(env_id, **kwargs)
