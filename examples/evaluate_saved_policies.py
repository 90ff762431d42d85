"""Evaluate saved dual-target or WallDetour policies on every split of their task, after the fact.

Every finished run of ``examples/dual_target.py``, ``examples/wall_detour.py`` and
``examples/benchmark.py`` saves its policy as ``policies/<method>_seed<seed>/`` (weights and the
constructor that rebuilds them). This script loads every such folder it is pointed at and
evaluates it in distribution, with LEFT blocked and, for a task with a shifted scene (Fetch: the
block starts within 5 cm instead of 2), in that scene, on the seed's evaluation episodes. The SFT
policy of the same folder (``sft_seed<seed>``) is the start that ``kl_to_start`` is measured
against. Use it to add an evaluation to runs made before it existed, without retraining.

    python examples/evaluate_saved_policies.py --sim fetch --out runs/fetch_saved_eval \\
        --policies runs/bench_fetch/fetch/seed0/policies runs/bench_fetch/fetch/seed1/policies

Writes ``metrics.json`` (per method: ``id_success``, ``block_left_success``, ``shifted_success``,
the target entropies, ``kl_to_start``; mean, spread and per-seed values, the seeds in ``seeds``),
``table.md``, ``splits.png`` (success per split and method) and prints the table. ``--resume``
reuses the policies already evaluated (``checkpoint.pt``).
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import torch

from torchrl_tmpo.checks import atomic_file
from torchrl_tmpo.experiments import ExperimentCheckpoint, add_device_arguments, new_figure, save_figure
from torchrl_tmpo.experiments import script_config
from torchrl_tmpo.experiments import seed_statistics, write_json
from torchrl_tmpo.experiments import strategy_coverage as coverage
from torchrl_tmpo.tasks import dual_target_task, wall_detour_task
from torchrl_tmpo.trainers import load_policy

FOLDER = re.compile(r"^(?P<method>.+)_seed(?P<seed>\d+)$")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sim", choices=["fetch", "robosuite", "torch", "pointmaze"], default="fetch",
                        help="fetch / robosuite: dual-target placement; torch / pointmaze: WallDetour")
    parser.add_argument("--policies", type=Path, nargs="+", required=True,
                        help="folders holding <method>_seed<seed>/ policy folders (a run's policies/)")
    parser.add_argument("--out", type=Path, default=Path("runs/saved_policy_evaluation"))
    parser.add_argument("--groups", type=int, default=8, help="evaluation groups per batch")
    parser.add_argument("--group-size", type=int, default=8)
    parser.add_argument("--eval-batches", type=int, default=2)
    parser.add_argument("--max-steps", type=int, default=None, help="the step budget (default: the task's)")
    add_device_arguments(parser)
    ExperimentCheckpoint.add_arguments(parser, every=1)
    args = parser.parse_args(argv)
    task = saved_task(args.sim)
    args.max_steps = args.max_steps or task.max_steps
    folders = [folder for root in args.policies for folder in sorted(root.iterdir()) if FOLDER.match(folder.name)]
    if not folders:
        parser.error(f"no <method>_seed<seed> policy folder in {[str(root) for root in args.policies]}")
    args.folders = folders
    return args


def saved_task(sim: str):
    return dual_target_task(sim) if sim in ("fetch", "robosuite") else wall_detour_task(sim)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    task = saved_task(args.sim)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    checkpoint = ExperimentCheckpoint.from_args(args, args.out)
    runs: dict[str, dict[int, dict]] = {}
    for folder in args.folders:
        match = FOLDER.match(folder.name)
        method, seed = match["method"], int(match["seed"])
        start = folder.parent / f"sft_seed{seed}"

        def evaluate(folder=folder, seed=seed, start=start, method=method) -> dict:
            policy = load_policy(folder, map_location=args.device)
            start_policy = load_policy(start, map_location=args.device) if method != "sft" and start.is_dir() else None
            splits = coverage.evaluate_splits(task, args, policy, seed, start_policy)
            return {split: {key: value for key, value in record.items() if not key.startswith("path")}
                    for split, record in splits.items()}

        source = "from the checkpoint" if f"evaluated/{folder}" in checkpoint.state["cache"] else "evaluated"
        runs.setdefault(method, {})[seed] = checkpoint.cache(f"evaluated/{folder}", evaluate)
        record = runs[method][seed]
        print(f"{method} seed {seed}: " + ", ".join(f"{split} {value['success']:.2f}" for split, value in record.items())
              + f" ({source})", flush=True)
    names = task.names
    splits = list(next(iter(next(iter(runs.values())).values())))
    methods = {}
    for method, by_seed in runs.items():
        seeds = sorted(by_seed)
        methods[method] = {"seeds": seeds, **{f"{split}_success": seed_statistics([by_seed[s][split]["success"] for s in seeds])
                                              for split in splits},
                           **{f"{split}_{names.entropy}": seed_statistics([by_seed[s][split][names.entropy] for s in seeds])
                              for split in splits},
                           "kl_to_start": seed_statistics([by_seed[s]["id"].get("kl_to_start", 0.0) for s in seeds])}
    lines = ["| method | seeds | " + " | ".join(f"{split} success" for split in splits) + f" | ID {names.entropy} |",
             "|---|---|" + "---|" * (len(splits) + 1)]
    for method, summary in methods.items():
        cells = [f"{summary[f'{split}_success']['mean']:.3f} ± {summary[f'{split}_success']['std']:.3f}" for split in splits]
        entropy = summary[f"id_{names.entropy}"]
        lines.append(f"| {method} | {len(summary['seeds'])} | " + " | ".join(cells)
                     + f" | {entropy['mean']:.3f} ± {entropy['std']:.3f} |")
    table = "\n".join(lines) + "\n"
    with atomic_file(args.out / "table.md", "w") as file:
        file.write(table)
    figure, axis = new_figure(figsize=(1.4 * len(methods) + 2, 3.4))
    width = 0.8 / len(splits)
    for index, split in enumerate(splits):
        positions = [column + (index - (len(splits) - 1) / 2) * width for column in range(len(methods))]
        axis.bar(positions, [m[f"{split}_success"]["mean"] for m in methods.values()], width,
                 yerr=[m[f"{split}_success"]["std"] for m in methods.values()], capsize=2, label=split)
    axis.set_xticks(range(len(methods)), list(methods), rotation=30, fontsize=7, ha="right")
    axis.set(ylabel="success (mean ± std over seeds)", ylim=(0, 1.05), title=f"{args.sim}: saved policies per split")
    axis.legend(fontsize=7)
    save_figure(figure, args.out / "splits.png")
    metrics = {"config": script_config(args),
               "task": args.sim, "splits": splits, "scene_shift": getattr(task, "scene_shift", None),
               "episodes_per_split": args.eval_batches * args.groups * args.group_size, "methods": methods}
    write_json(args.out / "metrics.json", metrics, indent=2)
    print(table, end="")
    print(f"wrote {args.out / 'metrics.json'}, table.md and splits.png")
    return metrics


if __name__ == "__main__":
    main()
