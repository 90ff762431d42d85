"""The held-out-task experiment: does RL post-training on some task types help on types it never saw?

One multi-task action-chunk flow policy is SFT-trained by flow-matching BC on scripted
demonstrations of the training types only, post-trained on the training types under each
method (``GroupedCollector`` groups sharing a cloned reset, each group one type; same budget,
same seeds), then evaluated on the training types (in distribution) and on the held-out types,
which neither stage saw. ``examples/metaworld_ood.py`` is this module with MetaWorld ML10's
split (:class:`~torchrl_tmpo.tasks.metaworld_ood.HeldOutTasks`).

What ``args`` must hold: that of :mod:`~torchrl_tmpo.experiments.strategy_coverage` (its
:func:`~torchrl_tmpo.experiments.strategy_coverage.add_coverage_arguments`), plus
``eval_groups`` (evaluation groups of K episodes per task type and batch). Every finished run's
policy is saved to ``<out>/policies/<method>_seed<seed>/`` (the SFT policy as ``sft_seed<seed>``)
with :func:`~torchrl_tmpo.trainers.save_policy`, built by
:func:`~torchrl_tmpo.modules.chunk_flow_policy`.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from torchrl_tmpo.checks import atomic_file
from torchrl_tmpo.collectors import GroupedCollector
from torchrl_tmpo.experiments import strategy_coverage as coverage
from torchrl_tmpo.experiments.experiment_checkpoint import ExperimentCheckpoint
from torchrl_tmpo.experiments.experiment_logger import make_logger
from torchrl_tmpo.experiments.method_grid import run_method_grid
from torchrl_tmpo.experiments.script import new_figure, save_figure, script_config, seed_statistics, write_json
from torchrl_tmpo.tasks.metaworld_ood import HeldOutTasks
from torchrl_tmpo.trainers.saved_policy import save_policy

__all__ = ["SPLITS", "evaluate_task_splits", "run_held_out_tasks"]

SPLITS = ("train", "held_out")  # the training types (in distribution), the types no stage saw


def _batch_metrics(task, batch, losses) -> dict:
    return {"reward": batch["trajectories", "episode_reward"].float().mean().item(),
            "success": task.success(batch).float().mean().item(), "loss": losses["loss"].item()}


def _postfix(row: dict, seconds: float) -> dict:
    return {"success": f"{row['success']:.2f}", "update_s": f"{seconds:.2f}"}


@torch.no_grad()
def evaluate_task_split(task: HeldOutTasks, args: argparse.Namespace, policy, seed: int, held_out: bool, start_policy=None) -> dict:
    """Success per task type (over ``eval_batches`` batches of ``eval_groups`` groups per type)."""
    tasks = task.tasks(held_out)
    groups = args.eval_groups * len(tasks)
    env = task.make_env(groups * args.group_size, max_steps=args.max_steps, group_size=args.group_size,
                        held_out=held_out)
    batches = list(GroupedCollector(env, policy, groups_per_batch=groups, group_size=args.group_size,
                                    max_steps=args.max_steps, record_keys=list(task.record_keys),
                                    episode_reward=task.episode_reward(), total_groups=args.eval_batches * groups,
                                    seed=seed))
    env.close(raise_if_closed=False)  # the collector may have closed it
    success = torch.cat([task.success(batch).float() for batch in batches])  # [batches * G, K]
    names = [name for batch in batches for name in task.group_tasks(batch, held_out=held_out)]
    per_task = {name: success[[i for i, group in enumerate(names) if group == name]].mean().item() for name in tasks}
    kl = {} if start_policy is None else {"kl_to_start": coverage.path_kl_to_start(batches, start_policy)}
    return {"success": success.mean().item(), "success_per_task": per_task, **kl,
            "mean_reward": torch.cat([b["trajectories", "episode_reward"].reshape(-1) for b in batches]).mean().item()}


def evaluate_task_splits(task: HeldOutTasks, args: argparse.Namespace, policy, seed: int,
                         start_policy=None) -> dict:
    """The training types, then the held-out ones, on the seed's evaluation episodes.

    Returns:
        ``{"train": ..., "held_out": ...}``, each with ``success`` (over every episode),
        ``success_per_task`` (type -> success), ``mean_reward`` (and ``kl_to_start`` with
        ``start_policy``: the evaluated policy's path KL to it, nats per episode).
    """
    seed = coverage.EVALUATION_SEED_OFFSET + seed
    return {split: evaluate_task_split(task, args, policy, seed, split == "held_out", start_policy) for split in SPLITS}


def _summarize(task, runs: list[dict]) -> dict:
    summary = {}
    for split in SPLITS:
        summary[f"{split}_success"] = seed_statistics([r[split]["success"] for r in runs])
        summary[f"{split}_success_per_task"] = {
            name: seed_statistics([r[split]["success_per_task"][name] for r in runs])
            for name in task.tasks(split == "held_out")}
    summary["kl_to_start"] = seed_statistics([r["train"].get("kl_to_start", 0.0) for r in runs])
    return summary


def _save(task, args, policy, config: dict, name: str, seed: int, setting: Mapping[str, Any], result: dict) -> None:
    metrics = {f"{split}_success": result[split]["success"] for split in SPLITS}
    save_policy(args.out / coverage.POLICIES_FOLDER / f"{name}_seed{seed}", policy,
                builder="torchrl_tmpo.modules:chunk_flow_policy", config=config,
                metadata={"method": name, "seed": seed, "setting": dict(setting), "task": task.name, "metrics": metrics})


def _plot(task, out: Path, methods: Mapping[str, Mapping[str, Any]]) -> None:
    """``held_out_success.png``: success on each held-out type and overall, per method (mean and seed std)."""
    names = [*task.held_out_tasks, "all held-out", "training types"]
    figure, axis = new_figure(figsize=(1.3 * len(names) + 2, 3.6))
    width = 0.8 / max(len(methods), 1)
    for index, (method, summary) in enumerate(methods.items()):
        statistics = [*(summary["held_out_success_per_task"][name] for name in task.held_out_tasks),
                      summary["held_out_success"], summary["train_success"]]
        positions = [column + (index - (len(methods) - 1) / 2) * width for column in range(len(names))]
        axis.bar(positions, [s["mean"] for s in statistics], width, yerr=[s["std"] for s in statistics],
                 label=method, capsize=2)
    axis.set_xticks(range(len(names)), [name.removesuffix("-v3") for name in names], fontsize=7, rotation=20)
    axis.set_ylabel("success (mean ± std over seeds)"), axis.set_ylim(0, 1.05), axis.legend(fontsize=7)
    axis.set_title(f"{task.name}: success on task types no stage saw", fontsize=9)
    save_figure(figure, out / "held_out_success.png", dpi=120)


def _table(task, methods: Mapping[str, Mapping[str, Any]]) -> str:
    def cell(statistics) -> str:
        return f"{statistics['mean']:.2f} ± {statistics['std']:.2f}"

    header = ["method", "training types", "held-out types", *(n.removesuffix("-v3") for n in task.held_out_tasks),
              "KL to start"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method, summary in methods.items():
        kl = summary["kl_to_start"]
        lines.append("| " + " | ".join([method, cell(summary["train_success"]), cell(summary["held_out_success"]),
                                        *(cell(summary["held_out_success_per_task"][n]) for n in task.held_out_tasks),
                                        "-" if kl["mean"] is None else f"{kl['mean']:.2f}"]) + " |")
    return "\n".join(lines) + "\n"


def run_held_out_tasks(task: HeldOutTasks, args: argparse.Namespace, *, experiment: str,
                       start_setting: Mapping[str, Any]) -> dict:
    """Runs every method on every seed (resumable), writes ``metrics.json``, ``table.md`` and the plot.

    Args:
        task: the split (:class:`~torchrl_tmpo.tasks.metaworld_ood.HeldOutTasks`).
        args: the parsed command line (see the module docstring).
        experiment: the logger's experiment name.
        start_setting: what ``metrics.json`` records as the SFT policy's setting.

    Returns:
        The metrics written to ``args.out / "metrics.json"``.
    """
    torch.set_num_threads(1)  # small networks: one thread beats two fighting the simulator for two cores
    args.out.mkdir(parents=True, exist_ok=True)
    logger = make_logger(args, args.out, experiment)
    checkpoint = ExperimentCheckpoint.from_args(args, args.out, logger)
    started = time.perf_counter()

    def start_results(seed: int, net) -> dict:
        policy = coverage.make_chunk_policy(task, args, net, seed)
        result = evaluate_task_splits(task, args, policy, seed)
        _save(task, args, policy, coverage.chunk_policy_config(task, args, net, seed, "flow_sde"), coverage.START_NAME,
              seed, start_setting, result)
        return result

    def method_results(name: str, seed: int, net) -> dict:
        train_started = time.perf_counter()
        setting = args.method_settings[name]
        policy, curve, start_policy, config = coverage.train_method(
            task, args, name, setting, net, seed, logger, checkpoint,
            batch_metrics=lambda batch, losses: _batch_metrics(task, batch, losses), postfix=_postfix)
        seconds_per_update = (time.perf_counter() - train_started) / args.iterations
        result = {**evaluate_task_splits(task, args, policy, seed, start_policy), "curve": curve,
                  "seconds_per_update": seconds_per_update}
        _save(task, args, policy, config, name, seed, setting, result)
        return result

    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    runs = run_method_grid(checkpoint, seeds, args.methods,
                           prepare_seed=lambda seed: coverage.fit_sft_velocity(task, args, seed, checkpoint),
                           evaluate_start=start_results, train_and_evaluate=method_results,
                           start_name=coverage.START_NAME)
    for name, seed_runs in runs.items():  # runs merged from other folders bring their policies
        for seed in seeds:
            checkpoint.copy_merged(Path(coverage.POLICIES_FOLDER, f"{name}_seed{seed}"))
    methods = {name: {"setting": start_setting if name == coverage.START_NAME else args.method_settings.get(name),
                      **_summarize(task, seed_runs)} for name, seed_runs in runs.items()}
    _plot(task, args.out, methods)
    with atomic_file(args.out / "table.md", "w") as file:
        file.write(_table(task, methods))
    metrics = {
        "config": script_config(args), "seeds": seeds, "split": task.name,
        "train_tasks": list(task.train_tasks), "held_out_tasks": list(task.held_out_tasks),
        "seconds": time.perf_counter() - started,
        "seconds_per_update": {name: [run.get("seconds_per_update") for run in seed_runs]
                               for name, seed_runs in runs.items() if name != coverage.START_NAME},
        "methods": methods,
        "curves": {name: [run.get("curve", []) for run in seed_runs] for name, seed_runs in runs.items()},
    }
    write_json(args.out / "metrics.json", metrics, indent=2)
    logger.shutdown()
    print(f"{task.name}: {args.seeds} seed(s), {args.iterations} updates, {metrics['seconds']:.0f} s")
    print(_table(task, methods), end="")
    print(f"wrote {args.out / 'metrics.json'}, table.md and held_out_success.png")
    return metrics
