"""The only place where torchrl_tmpo relies on TorchRL internals (TorchRL 0.15).

TorchRL has no public hook for a few things the grouped collector and its envs need; each is
isolated here, and ``tests/test_torchrl_internals.py`` fails loudly (naming the attribute)
when a TorchRL release renames or removes one:

* under a multi-process runner the first batch's memory is shared with the parent and later
  batches only signal, so the collector must be told to write batches in place
  (:func:`write_batches_in_place`: ``Collector._use_buffers`` / ``_final_rollout``);
* the number of frames (here: trajectory groups) yielded so far is ``Collector._frames``
  (:func:`frames_collected`);
* a collector worker's exception reaches the parent only as "worker i dead": the worker loop's
  output queue (a local of TorchRL's worker function, :func:`runner_output_queue`), which the
  parent unpickles with ``queue_out.get()``, is the one way back (:func:`send_error_to_runner`);
* a slot env's step and reset are wrapped by replacing the instance's ``_step`` / ``_reset``,
  which ``EnvBase.step`` / ``reset`` and TorchRL's batched envs and workers call
  (:func:`wrap_step_and_reset`);
* partial steps and resets are requested with the entries ``"_step"`` and ``"_reset"``
  (:data:`PARTIAL_STEP_KEY`, :data:`PARTIAL_RESET_KEY`).

This module imports nothing of ``torchrl_tmpo`` but :mod:`torchrl_tmpo.worker_errors`, so the
collectors and the envs both import it.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any

from tensordict import TensorDict

from torchrl_tmpo.worker_errors import raise_worker_error

__all__ = [
    "PARTIAL_RESET_KEY",
    "PARTIAL_STEP_KEY",
    "RUNNER_FUNCTION",
    "RUNNER_QUEUE",
    "frames_collected",
    "runner_output_queue",
    "send_error_to_runner",
    "wrap_step_and_reset",
    "write_batches_in_place",
]

# TorchRL's multi-process worker loop (torchrl/collectors/_runner.py) and its output queue.
RUNNER_FUNCTION, RUNNER_QUEUE = "_main_async_collector_impl", "queue_out"
PARTIAL_STEP_KEY = "_step"  # the bool mask of the envs a step steps (EnvBase.step, batched envs)
PARTIAL_RESET_KEY = "_reset"  # the bool mask of the envs a reset resets (passed on to EnvBase._reset)
# A failing worker stays alive this long after sending its error, so that the parent, which
# polls the queue and checks its workers in turn, reads the error before it sees a dead worker.
FAILURE_GRACE_S = 0.5


def write_batches_in_place(collector) -> None:
    """Makes a TorchRL ``Collector`` subclass hand out one preallocated batch, updated in place.

    TorchRL's multi-process runners read every batch from the first one's shared memory
    when ``return_same_td`` is set; ``Collector.__init__`` only prepares that when
    ``use_buffers=True``, which builds a rollout buffer from the env's specs that a
    grouped batch does not have. An empty ``_final_rollout`` with ``_use_buffers`` set
    tells TorchRL's iterator that the collector owns its buffer.
    """
    collector._use_buffers, collector._final_rollout = True, TensorDict()


def frames_collected(collector) -> int:
    """Frames a TorchRL ``Collector`` has yielded so far (its private counter ``_frames``)."""
    return int(collector._frames)


def runner_output_queue() -> Any | None:
    """The output queue of the TorchRL worker loop that runs the caller, or None outside one.

    Found by walking the call stack up to TorchRL's worker function: TorchRL passes the
    queue to that function only, never to the collector it builds.
    """
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_code.co_name == RUNNER_FUNCTION:
            queue = frame.f_locals.get(RUNNER_QUEUE)
            return queue if hasattr(queue, "put") else None
        frame = frame.f_back
    return None


class _RaisedOnUnpickling:
    """Unpickles as the raised error of an error record (:func:`torchrl_tmpo.worker_errors.rebuild_error`).

    TorchRL's parent reads its workers' batches with ``queue_out.get()`` and lets any exception
    other than a timeout through: this item put into that queue surfaces as the parent's
    exception, of the worker's own type and message.
    """

    def __init__(self, record: dict) -> None:
        self.record = record

    def __reduce__(self):
        return raise_worker_error, (self.record,)


def send_error_to_runner(record: dict) -> bool:
    """Sends an error record to the parent of the TorchRL worker loop that runs the caller.

    Puts it into the loop's output queue (:func:`runner_output_queue`), flushes the queue and
    waits :data:`FAILURE_GRACE_S` so that the parent reads it before it sees the worker die;
    the parent raises it on reading. Returns False (and sends nothing) outside a worker loop
    (a single process, Ray) or when the queue is full or broken.
    """
    queue = runner_output_queue()
    if queue is None:
        return False
    try:
        queue.put(_RaisedOnUnpickling(record), timeout=1.0)
        # Flush now: the worker process ends right after this error.
        queue.close()
        queue.join_thread()
    except Exception:  # a full or broken queue: the parent still sees the worker die
        return False
    time.sleep(FAILURE_GRACE_S)
    return True


def wrap_step_and_reset(env, wrap: Callable[[Callable, str], Callable]):
    """Routes every step and reset of one env through ``wrap(method, "step" | "reset")``; returns ``env``.

    TorchRL has no hook around an env's own step: ``EnvBase.step`` / ``EnvBase.reset`` call the
    instance's ``_step`` / ``_reset``, a ``SerialEnv`` calls its envs' ``_step`` and ``reset``,
    and a ``ParallelEnv`` worker calls its env's ``step`` / ``_step`` and ``reset``. Setting the
    instance attributes ``_step`` / ``_reset`` to the wrapped bound methods changes this env
    only.

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> calls = []
        >>> def counted(method, what):
        ...     def wrapped(*args, **kwargs):
        ...         calls.append(what)
        ...         return method(*args, **kwargs)
        ...     return wrapped
        >>> env = wrap_step_and_reset(GymEnv("Pendulum-v1"), counted)
        >>> _ = env.rand_step(env.reset())
        >>> calls
        ['reset', 'step']
    """
    env._step = wrap(env._step, "step")
    env._reset = wrap(env._reset, "reset")
    return env
