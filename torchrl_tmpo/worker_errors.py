"""The one channel that carries an error from a worker process to the main process.

TorchRL's worker processes carry no exception back: a ``ParallelEnv`` worker that raises just
dies (the parent raises ``Cannot proceed, worker i dead.``), and so does a
``MultiSyncCollector`` worker (``At least one process failed``). Every path of this library
that runs code in such a worker therefore sends its error the same way:

1. the worker turns the exception into an **error record** (:func:`error_record`): plain data
   (its type's import path, its arguments, message, notes, traceback and cause chain; JSON-safe,
   so reading it back never unpickles code);
2. the record travels by the one transport its TorchRL runner leaves open (a report file for a
   ``ParallelEnv`` worker, :class:`~torchrl_tmpo.envs.shared_reset.SlotEnvFactory`; TorchRL's
   output queue for a collector worker,
   :func:`torchrl_tmpo.torchrl_internals.send_error_to_runner`);
3. the main process raises :func:`rebuild_error` of it: **the worker's own exception type and
   message**, chained to its own cause (rebuilt the same way), with notes saying where it was
   raised and holding the worker's traceback.

An error raised in the main process itself (a ``SerialEnv``) is not sent anywhere: it is
already that exception, so every backend raises the same type, message and cause.

This module imports nothing of ``torchrl_tmpo``.
"""

from __future__ import annotations

import os
import sys
import traceback
from typing import Any

__all__ = ["WorkerError", "add_note", "error_record", "raise_worker_error", "rebuild_error"]

_PLAIN_ARGS = (str, int, float, bool, type(None))
_MAX_CAUSES = 8  # a cause chain longer than this is cut (its text stays in the traceback)


class WorkerError(RuntimeError):
    """A worker's error whose type cannot be rebuilt in the main process.

    Raised by :func:`rebuild_error` when the type is not importable here (its module is not
    loaded in the main process) or does not rebuild from its arguments to the same message.
    The message is ``"<module.Type>: <message>"``; the type's path is kept in :attr:`type_name`.
    """

    def __init__(self, type_name: str, message: str) -> None:
        super().__init__(f"{type_name}: {message}")
        self.type_name, self.message = type_name, message

    def __reduce__(self):
        return type(self), (self.type_name, self.message)


def add_note(error: BaseException, note: str) -> None:
    """``error.add_note(note)`` (Python >= 3.11), or the same ``__notes__`` list before 3.11."""
    if hasattr(error, "add_note"):
        error.add_note(note)
    else:  # pragma: no cover - Python 3.10
        error.__notes__ = [*getattr(error, "__notes__", ()), note]


def error_record(error: BaseException, origin: str) -> dict[str, Any]:
    """The plain-data record of an exception, to send to the main process.

    Args:
        error: the exception, as raised in the worker.
        origin: where it was raised, in words (``"the ParallelEnv worker of slot 2"``).

    Returns:
        ``{"origin", "pid", "type", "module", "qualname", "args", "message", "notes",
        "traceback", "cause"}``: the exception type (``"module.qualname"`` and its two parts),
        its ``args`` (None unless all are str / int / float / bool / None), ``str(error)``, its
        notes, the formatted traceback (with the cause chain) and the record of
        ``error.__cause__`` (or None).

    Examples:
        >>> try:
        ...     raise RuntimeError("slot 2 failed") from ValueError("exploded")
        ... except RuntimeError as error:
        ...     record = error_record(error, "a worker")
        >>> record["type"], record["args"], record["cause"]["type"], record["cause"]["message"]
        ('builtins.RuntimeError', ['slot 2 failed'], 'builtins.ValueError', 'exploded')
    """
    record = _record(error, depth=0)
    record["origin"], record["pid"] = origin, os.getpid()
    record["traceback"] = "".join(traceback.format_exception(type(error), error, error.__traceback__))
    return record


def _record(error: BaseException, depth: int) -> dict[str, Any]:
    cause = error.__cause__
    args = list(error.args) if all(isinstance(arg, _PLAIN_ARGS) for arg in error.args) else None
    return {
        "type": f"{type(error).__module__}.{type(error).__qualname__}",
        "module": type(error).__module__,
        "qualname": type(error).__qualname__,
        "args": args,
        "message": str(error),
        "notes": [str(note) for note in getattr(error, "__notes__", ())],
        "cause": _record(cause, depth + 1) if cause is not None and depth + 1 < _MAX_CAUSES else None,
    }


def rebuild_error(record: dict[str, Any]) -> BaseException:
    """The exception an :func:`error_record` describes, to raise in the main process.

    The same type, arguments and message (a :class:`WorkerError` naming the type where it cannot
    be rebuilt), its notes, and its cause rebuilt as ``__cause__``; a last note says where it was
    raised (``record["origin"]``, pid) and holds the worker's traceback.

    Examples:
        >>> try:
        ...     raise RuntimeError("slot 2 failed") from ValueError("exploded")
        ... except RuntimeError as error:
        ...     record = error_record(error, "a worker")
        >>> rebuilt = rebuild_error(record)
        >>> type(rebuilt).__name__, str(rebuilt), repr(rebuilt.__cause__)
        ('RuntimeError', 'slot 2 failed', "ValueError('exploded')")
        >>> rebuilt.__notes__[-1].startswith("raised in a worker (pid ")
        True
    """
    error = _rebuilt(record)
    if record.get("origin") is not None:
        add_note(error, f"raised in {record['origin']} (pid {record.get('pid')}); its traceback there:\n"
                        f"{record.get('traceback', '').rstrip()}")
    return error


def raise_worker_error(record: dict[str, Any]) -> None:
    """Raises :func:`rebuild_error` of ``record`` (what unpickling a queued error calls)."""
    raise rebuild_error(record)


def _rebuilt(record: dict[str, Any]) -> BaseException:
    error = _instantiate(str(record.get("module")), str(record.get("qualname")), str(record.get("type")),
                         record.get("args"), str(record.get("message")))
    for note in record.get("notes") or ():
        add_note(error, note)
    cause = record.get("cause")
    if cause is not None:
        error.__cause__ = _rebuilt(cause)
        error.__suppress_context__ = True  # shown as "the direct cause", as where it was raised
    return error


def _instantiate(module_name: str, qualname: str, type_name: str, args, message: str) -> BaseException:
    # Only a type of an already imported module: a record never makes this process import code.
    owner: Any = sys.modules.get(module_name)
    for part in qualname.split("."):
        owner = getattr(owner, part, None)
    if isinstance(owner, type) and issubclass(owner, BaseException) and args is not None:
        try:
            error = owner(*args)
        except Exception:
            error = None
        if error is not None and str(error) == message:
            return error
    return WorkerError(type_name, message)
