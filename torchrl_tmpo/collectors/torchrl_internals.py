"""The only place where torchrl_tmpo relies on TorchRL internals (TorchRL 0.15).

TorchRL's ``Collector`` has no public hook for the three things ``GroupedCollector``
needs beyond overriding ``rollout()``; each is isolated here, and
``tests/test_torchrl_internals.py`` fails loudly (naming the attribute) when a TorchRL
release renames or removes one:

* under a multi-process runner the first batch's memory is shared with the parent and
  later batches only signal, so the collector must be told to write batches in place
  (``_use_buffers`` / ``_final_rollout``);
* the number of frames (here: trajectory groups) yielded so far is ``_frames``;
* a worker's exception reaches the parent only as "worker i dead": the worker loop's output
  queue (a local of TorchRL's worker function) is the one channel the parent reads.
"""

from __future__ import annotations

import sys
from typing import Any

from tensordict import TensorDict

__all__ = ["RUNNER_FUNCTION", "RUNNER_QUEUE", "frames_collected", "runner_output_queue", "write_batches_in_place"]

# TorchRL's multi-process worker loop (torchrl/collectors/_runner.py) and its output queue.
RUNNER_FUNCTION, RUNNER_QUEUE = "_main_async_collector_impl", "queue_out"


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
