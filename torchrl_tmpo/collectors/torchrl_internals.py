"""Deprecated: the TorchRL internals moved to :mod:`torchrl_tmpo.torchrl_internals`.

The envs use them too (and must not import the collectors), so they live in one neutral
module now; the old names resolve there for one release, with a ``DeprecationWarning``.
"""

from torchrl_tmpo._deprecation import moved_names

__getattr__ = moved_names(__name__, {
    name: "torchrl_tmpo.torchrl_internals"
    for name in ("RUNNER_FUNCTION", "RUNNER_QUEUE", "frames_collected", "runner_output_queue", "write_batches_in_place")
})
