"""The experiment harness of the example scripts: named runs that checkpoint, resume and merge.

:class:`ExperimentCheckpoint` is an experiment made of named runs (method x seed), each
checkpointed every ``every`` iterations, with finished runs' results, cached artefacts (e.g.
pre-trained weights), random states and a TorchRL logger's position in the same file, written
with :func:`torchrl_tmpo.trainers.save_checkpoint` (atomic, weights-only).
"""

from __future__ import annotations

import argparse
import os
import shutil
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch

from torchrl_tmpo.checks import atomic_file, check_integer
from torchrl_tmpo.trainers.checkpoint import load_checkpoint, random_state, save_checkpoint, set_random_state

__all__ = ["CHECKPOINT_ARGUMENTS", "ExperimentCheckpoint"]

CHECKPOINT_ARGUMENTS = ("resume", "checkpoint_every", "stop_after_checkpoints", "merge_from")
"""The command-line arguments :meth:`ExperimentCheckpoint.add_arguments` adds: they change
how a run is executed, not what it computes, so scripts leave them out of their recorded config."""


def _rewrite_csv_scalars(logger, scalars: Mapping[str, list]) -> None:
    """Makes a ``CSVLogger``'s files hold exactly the rows of a restored position.

    Rows logged after the checkpoint (before the run was killed) are dropped, so a
    resumed run does not log them twice.
    """
    folder = Path(logger.experiment.log_dir) / "scalars"
    for existing in folder.rglob("*.csv"):
        name = existing.relative_to(folder).with_suffix("").as_posix()
        if name not in scalars:
            existing.unlink()
    for name, rows in scalars.items():
        with atomic_file(folder / f"{name}.csv", "w") as file:
            file.write("".join(f"{step},{value}\n" for step, value in rows))


class ExperimentCheckpoint:
    """One resumable experiment made of named runs, saved atomically to ``directory/checkpoint.pt``.

    A run (e.g. ``"tmpo/seed0"``) calls :meth:`save_progress` every iteration (it saves
    every ``every`` iterations) with what it needs to continue (model, optimizer, collector
    state, curves so far) and :meth:`finish` with its results; :meth:`cache` stores values
    shared by runs (pre-trained weights). Each save also records the global random states
    and the logger's position (a TorchRL ``Logger``; a ``CSVLogger``'s files are cut back to
    that position on resume; the other loggers get their saved state back, not their files: what
    ``--resume`` does to each is in :mod:`torchrl_tmpo.experiments.experiment_logger`). With ``resume=True`` the last checkpoint is loaded: finished
    runs return their results from :meth:`finished`, and the interrupted run gets its state
    back from :meth:`progress`, after which it calls :meth:`restore_random_state` once it has
    rebuilt its objects (building modules draws from the global generator).

    Args:
        directory: where ``checkpoint.pt`` lives (usually the example's ``--out``).

    Keyword Args:
        resume: load the existing checkpoint (a missing one starts afresh).
        every: save a run's progress every this many iterations (>= 1).
        logger: a TorchRL logger whose position is saved and restored.
        stop_after_saves: exit the process (``os._exit``, as a kill would: no clean-up)
            right after this many progress saves: how the resume tests interrupt a run.

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> checkpoint = ExperimentCheckpoint(folder, every=2)
        >>> for iteration in range(3):
        ...     saved = checkpoint.save_progress("run", iteration + 1, {"weight": torch.full((1,), iteration + 1.0)})
        >>> ExperimentCheckpoint(folder, resume=True).progress("run")["state"]["weight"]
        tensor([2.])
        >>> checkpoint.finish("run", {"reward": 0.5})
        >>> ExperimentCheckpoint(folder, resume=True).finished("run")
        {'reward': 0.5}
    """

    filename = "checkpoint.pt"

    @staticmethod
    def add_arguments(parser: argparse.ArgumentParser, *, every: int = 10) -> None:
        """Adds ``--resume``, ``--checkpoint-every`` and ``--stop-after-checkpoints`` to a script's parser."""
        parser.add_argument("--resume", action="store_true",
                            help="continue from the checkpoint in --out (finished runs are not rerun)")
        parser.add_argument("--checkpoint-every", type=int, default=every,
                            help=f"iterations between checkpoints (default {every})")
        parser.add_argument("--stop-after-checkpoints", type=int, default=None,
                            help="exit as if killed right after this many checkpoints (to test --resume)")
        parser.add_argument("--merge-from", type=Path, nargs="+", default=[], metavar="DIR",
                            help="first add the finished runs of these --out folders (e.g. one seed each, "
                                 "run in parallel): only the missing runs are then run")

    @classmethod
    def from_args(cls, args: argparse.Namespace, directory: str | os.PathLike, logger=None) -> ExperimentCheckpoint:
        """The checkpoint of a script whose parser went through :meth:`add_arguments`."""
        checkpoint = cls(directory, resume=args.resume, every=args.checkpoint_every, logger=logger,
                         stop_after_saves=args.stop_after_checkpoints)
        for other in getattr(args, "merge_from", []):
            checkpoint.merge(other)
        return checkpoint

    def __init__(
        self,
        directory: str | os.PathLike,
        *,
        resume: bool = False,
        every: int = 10,
        logger=None,
        stop_after_saves: int | None = None,
    ) -> None:
        every = check_integer("every", every, minimum=1)
        stop_after_saves = check_integer("stop_after_saves", stop_after_saves, minimum=1, allow_none=True)
        self.path = Path(directory) / self.filename
        self.every, self.logger, self.stop_after_saves = every, logger, stop_after_saves
        self._saves = 0
        self.merged_from: list[Path] = []  # the folders merge() read, where copy_merged looks
        self.state: dict[str, Any] = {"finished": {}, "cache": {}, "progress": None}
        self.resumed = False
        if resume and self.path.is_file():
            self.state = load_checkpoint(self.path)
            self.resumed = True
            if logger is not None and "logger" in self.state:
                logger.load_state_dict(self.state["logger"])
                if hasattr(logger.experiment, "scalars") and hasattr(logger.experiment, "log_dir"):
                    _rewrite_csv_scalars(logger, self.state["logger"].get("local", {}).get("scalars", {}))

    def finished(self, run: str) -> Any | None:
        """The results a finished ``run`` stored, or None."""
        return self.state["finished"].get(run)

    def finish(self, run: str, result: Any) -> None:
        """Stores ``run``'s results (plain data) and saves; its progress is dropped."""
        self.state["finished"][run] = result
        if self.state["progress"] is not None and self.state["progress"]["run"] == run:
            self.state["progress"] = None
        self._save()

    def progress(self, run: str) -> dict[str, Any] | None:
        """``{"iteration": i, "state": ...}`` saved by an interrupted ``run``, or None."""
        progress = self.state["progress"]
        if progress is None or progress["run"] != run:
            return None
        return {"iteration": progress["iteration"], "state": progress["state"]}

    def restore_random_state(self, run: str) -> None:
        """Restores the global random states saved with ``run``'s progress (no-op without one)."""
        progress = self.state["progress"]
        if progress is not None and progress["run"] == run:
            set_random_state(progress["random_state"])

    def save_progress(self, run: str, iteration: int,
                      state: Mapping[str, Any] | Callable[[], Mapping[str, Any]]) -> bool:
        """Saves ``state`` (after ``iteration`` iterations) if ``iteration`` is a multiple of ``every``.

        ``state`` may be a function that returns it: it is then called only when a checkpoint
        is written, so the state dicts of a loop (a multi-process collector's asks every
        worker) are not built on the iterations that do not save.

        Returns:
            Whether a checkpoint was written.
        """
        if iteration % self.every:
            return False
        state = state() if callable(state) else state
        self.state["progress"] = {"run": run, "iteration": iteration, "state": dict(state),
                                  "random_state": random_state()}
        self._save()
        self._saves += 1
        if self.stop_after_saves is not None and self._saves >= self.stop_after_saves:
            os._exit(17)  # a simulated kill: no exception handlers, no atexit, no flush
        return True

    def cache(self, name: str, compute: Callable[[], Any]) -> Any:
        """``compute()`` once per experiment: stored in the checkpoint and returned on resume."""
        if name not in self.state["cache"]:
            self.state["cache"][name] = compute()
            self._save()
        return self.state["cache"][name]

    def merge(self, directory: str | os.PathLike) -> list[str]:
        """Adds the finished runs and the cached values of the experiment saved in ``directory``.

        How seeds run in parallel: each process writes its own ``--out``, and one more call
        with ``--merge-from`` those folders finds every run finished and only aggregates.
        A cached value this experiment already holds is kept (caches are keyed by what
        determines them, e.g. ``"sft/seed0"``). The other experiment's unfinished run and its
        CSV logs stay where they are.

        Returns:
            The names of the runs added.

        Raises:
            FileNotFoundError: ``directory`` holds no checkpoint (the path is named).
            ValueError: a run is finished in both with different results (the run is named).

        Examples:
            >>> import tempfile
            >>> first, second = Path(tempfile.mkdtemp()), Path(tempfile.mkdtemp())
            >>> ExperimentCheckpoint(first).finish("tmpo/seed0", {"success": 0.5})
            >>> ExperimentCheckpoint(second).finish("tmpo/seed1", {"success": 0.7})
            >>> merged = ExperimentCheckpoint(first, resume=True)
            >>> merged.merge(second)
            ['tmpo/seed1']
            >>> merged.finished("tmpo/seed1"), ExperimentCheckpoint(first, resume=True).finished("tmpo/seed1")
            ({'success': 0.7}, {'success': 0.7})
        """
        path = Path(directory) / self.filename
        if not path.is_file():
            raise FileNotFoundError(f"cannot merge {str(directory)!r}: it holds no {self.filename} ({path} is missing).")
        other = load_checkpoint(path)
        added = []
        for run, result in other["finished"].items():
            if run in self.state["finished"]:
                if not _same(self.state["finished"][run], result):
                    raise ValueError(
                        f"run {run!r} is finished both here ({self.path}) and in {path} with different results; "
                        "merge experiments that split their runs (e.g. one seed each)."
                    )
                continue
            self.state["finished"][run] = result
            added.append(run)
        for name, value in other["cache"].items():
            self.state["cache"].setdefault(name, value)
        self.merged_from.append(Path(directory))
        self._save()
        return added

    def copy_merged(self, relative: str | os.PathLike) -> Path | None:
        """``relative`` (a file or folder beside the checkpoint), copied from a merged experiment if missing.

        What a finished run wrote beside its checkpoint (e.g. its saved policy,
        ``policies/tmpo_seed1``) stays in the ``--out`` it ran in; :meth:`merge` brings its
        results, this brings the files: from the first folder merged (in merge order) that has
        them, copied under a temporary name and then renamed into place.

        Args:
            relative: the path inside the experiment's folder (``directory`` of the constructor).

        Returns:
            The path here, or None when neither this experiment nor a merged one has it.

        Examples:
            >>> import tempfile
            >>> first, second = Path(tempfile.mkdtemp()), Path(tempfile.mkdtemp())
            >>> ExperimentCheckpoint(second).finish("tmpo/seed1", {"success": 0.7})
            >>> (second / "policies" / "tmpo_seed1").mkdir(parents=True)
            >>> _ = (second / "policies" / "tmpo_seed1" / "policy.json").write_text("{}")
            >>> merged = ExperimentCheckpoint(first)
            >>> merged.merge(second)
            ['tmpo/seed1']
            >>> merged.copy_merged("policies/tmpo_seed1") == first / "policies" / "tmpo_seed1"
            True
            >>> (first / "policies" / "tmpo_seed1" / "policy.json").read_text(), merged.copy_merged("missing")
            ('{}', None)
        """
        target = self.path.parent / relative
        if target.exists():
            return target
        for source in (folder / relative for folder in self.merged_from):
            if not source.exists():
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            partial = target.with_name(f".{target.name}.partial")
            if partial.is_dir():
                shutil.rmtree(partial)
            if source.is_dir():
                shutil.copytree(source, partial)
            else:
                shutil.copy2(source, partial)
            os.replace(partial, target)
            return target
        return None

    def _save(self) -> None:
        if self.logger is not None:
            self.state["logger"] = self.logger.state_dict()
        save_checkpoint(self.state, self.path)


def _same(first: Any, second: Any) -> bool:
    """Equality of two checkpoint values (nested plain data and tensors)."""
    if isinstance(first, torch.Tensor) or isinstance(second, torch.Tensor):
        return isinstance(first, torch.Tensor) and isinstance(second, torch.Tensor) and torch.equal(first, second)
    if isinstance(first, Mapping) and isinstance(second, Mapping):
        return first.keys() == second.keys() and all(_same(first[key], second[key]) for key in first)
    if isinstance(first, (list, tuple)) and isinstance(second, (list, tuple)):
        return len(first) == len(second) and all(_same(a, b) for a, b in zip(first, second))
    return first == second
