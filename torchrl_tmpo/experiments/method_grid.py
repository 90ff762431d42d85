"""The seeds x methods grid of a comparison: the starting policy once per seed, then each method's run.

What the example scripts that compare post-training methods from one SFT policy share: per
seed, something prepared once (the SFT weights), the starting policy's results, then one run
per method; every result goes into an
:class:`~torchrl_tmpo.experiments.ExperimentCheckpoint`, so a resumed experiment
reads the finished ones back instead of rerunning them.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, TypeVar

from torchrl_tmpo.experiments.experiment_checkpoint import ExperimentCheckpoint

__all__ = ["run_method_grid"]

Prepared = TypeVar("Prepared")


def run_method_grid(
    checkpoint: ExperimentCheckpoint,
    seeds: Iterable[int],
    methods: Sequence[str],
    *,
    prepare_seed: Callable[[int], Prepared],
    evaluate_start: Callable[[int, Prepared], Mapping[str, Any]],
    train_and_evaluate: Callable[[str, int, Prepared], Mapping[str, Any]],
    start_name: str = "sft",
) -> dict[str, list[dict[str, Any]]]:
    """Every method on every seed, from the same start, each run finished once and checkpointed.

    For each seed in order: ``prepared = prepare_seed(seed)``; the run
    ``f"{start_name}/seed{seed}"`` is ``evaluate_start(seed, prepared)``; then for each method
    in order the run ``f"{name}/seed{seed}"`` is ``train_and_evaluate(name, seed, prepared)``
    with ``"seconds"`` (its wall time) added. A run the checkpoint holds as finished is read
    back (:meth:`~torchrl_tmpo.experiments.ExperimentCheckpoint.finished`) and not
    computed; a computed one is stored with
    :meth:`~torchrl_tmpo.experiments.ExperimentCheckpoint.finish`. ``prepare_seed``
    runs every time (cache what it computes with
    :meth:`~torchrl_tmpo.experiments.ExperimentCheckpoint.cache`).

    Args:
        checkpoint: the experiment's checkpoint.
        seeds: the seeds, in the order to run them.
        methods: the methods' names, in the order to run them.

    Keyword Args:
        prepare_seed: ``seed -> prepared``, e.g. the SFT policy's weights.
        evaluate_start: ``(seed, prepared) -> results`` of the starting policy (plain data).
        train_and_evaluate: ``(name, seed, prepared) -> results`` of one method's run (plain
            data), e.g. with :func:`~torchrl_tmpo.experiments.train_with_checkpoints`.
        start_name: the starting policy's name among the results.

    Returns:
        ``{start_name: [results per seed], name: [results per seed] for each method}``.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> folder = Path(tempfile.mkdtemp())
        >>> def train_and_evaluate(name, seed, prepared):
        ...     print(f"training {name} on seed {seed}")
        ...     return {"reward": prepared + len(name)}
        >>> grid = dict(prepare_seed=lambda seed: 10 * seed, evaluate_start=lambda seed, prepared: {"reward": prepared},
        ...             train_and_evaluate=train_and_evaluate)
        >>> runs = run_method_grid(ExperimentCheckpoint(folder), [0, 1], ["tmpo"], **grid)
        training tmpo on seed 0
        training tmpo on seed 1
        >>> [run["reward"] for run in runs["tmpo"]], sorted(runs["tmpo"][0]), runs["sft"]
        ([4, 14], ['reward', 'seconds'], [{'reward': 0}, {'reward': 10}])
        >>> resumed = run_method_grid(ExperimentCheckpoint(folder, resume=True), [0, 1], ["tmpo"], **grid)
        >>> resumed == runs
        True
    """
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in [start_name, *methods]}
    for seed in seeds:
        prepared = prepare_seed(seed)
        run = f"{start_name}/seed{seed}"
        if (result := checkpoint.finished(run)) is None:
            result = dict(evaluate_start(seed, prepared))
            checkpoint.finish(run, result)
        runs[start_name].append(result)
        for name in methods:
            run = f"{name}/seed{seed}"
            if (result := checkpoint.finished(run)) is None:
                started = time.perf_counter()
                result = {**train_and_evaluate(name, seed, prepared), "seconds": time.perf_counter() - started}
                checkpoint.finish(run, result)
            runs[name].append(result)
    return runs
