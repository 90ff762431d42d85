"""How should an SFT action-chunk policy be executed? Its success per execution setting, before any RL.

A flow policy trained by flow-matching BC is executed with three choices that BC does not fix: how
many actions of each chunk run open-loop (H'), the Flow-SDE noise level a (RL needs a > 0) and
the number of denoising steps. This script fits the SFT policy of a dual-target or WallDetour task
once (the same demonstrations, BC updates and network as ``examples/dual_target.py`` /
``examples/wall_detour.py``), then evaluates it in distribution under every combination asked
for, on the same evaluation episodes. Run it on tuning seeds (default 100) and carry the chosen
setting to the reported seeds.

    python examples/sft_execution_sweep.py --sim robosuite --execute 1 2 4 --noise-level 0.1 0.3 0.5
    python examples/sft_execution_sweep.py --sim fetch --flow-steps 4 10 --out runs/sft_sweep_fetch

Writes ``metrics.json`` (per setting: ``execute``, ``noise_level``, ``flow_steps``, ``id_success``,
the strategy shares and entropy), ``sft_execution_sweep.png`` and prints a table. ``--resume``
reuses the fitted SFT policy and the settings already evaluated (``checkpoint.pt``).
"""

from __future__ import annotations

import argparse
import copy
import itertools
from pathlib import Path

from torchrl_tmpo.experiments import ExperimentCheckpoint, add_device_arguments, new_figure, save_figure
from torchrl_tmpo.experiments import script_config
from torchrl_tmpo.experiments import write_json
from torchrl_tmpo.experiments import strategy_coverage as coverage
from torchrl_tmpo.tasks import dual_target_task, wall_detour_task


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sim", choices=["fetch", "robosuite", "torch", "pointmaze"], default="robosuite",
                        help="fetch / robosuite: dual-target placement; torch / pointmaze: WallDetour")
    parser.add_argument("--out", type=Path, default=Path("runs/sft_execution_sweep"))
    parser.add_argument("--seed", type=int, default=100, help="the tuning seed (SFT data, noise, evaluation)")
    parser.add_argument("--execute", type=int, nargs="+", default=[1, 2, 4], help="H' values")
    parser.add_argument("--noise-level", type=float, nargs="+", default=[0.1, 0.3, 0.5], help="Flow-SDE a values")
    parser.add_argument("--flow-steps", type=int, nargs="+", default=[4], help="denoising-step counts")
    parser.add_argument("--demos", type=int, default=None, help="scripted episodes per strategy (the example's)")
    parser.add_argument("--sft-updates", type=int, default=1500)
    parser.add_argument("--groups", type=int, default=4, help="evaluation groups per batch")
    parser.add_argument("--group-size", type=int, default=8)
    parser.add_argument("--eval-batches", type=int, default=2)
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--horizon", type=int, default=None)
    parser.add_argument("--quick", action="store_true", help="a smoke run: few demonstrations and updates")
    add_device_arguments(parser)
    ExperimentCheckpoint.add_arguments(parser, every=1)
    args = parser.parse_args(argv)
    task = sweep_task(args.sim)
    args.demos = task.demonstrations_per_strategy if args.demos is None else args.demos
    args.max_steps, args.horizon = args.max_steps or task.max_steps, args.horizon or task.horizon
    if args.quick:
        args.demos, args.sft_updates, args.groups, args.group_size, args.eval_batches = 2, 20, 1, 2, 1
        args.max_steps = min(args.max_steps, 20)
    # What the harness's policy and evaluation read besides the swept values (set per setting on a copy).
    args.workers, args.lr, args.logger = 1, 3e-4, "csv"
    return args


def sweep_task(sim: str):
    return dual_target_task(sim) if sim in ("fetch", "robosuite") else wall_detour_task(sim)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    task = sweep_task(args.sim)
    args.out.mkdir(parents=True, exist_ok=True)
    checkpoint = ExperimentCheckpoint.from_args(args, args.out)
    cached = set(checkpoint.state["cache"])  # what a resumed run finds done
    net = coverage.fit_sft_velocity(task, args, args.seed, checkpoint)
    print(f"SFT policy: {'from the checkpoint' if f'sft/seed{args.seed}' in cached else 'fitted'}", flush=True)
    rows = []
    for execute, noise, steps in itertools.product(args.execute, args.noise_level, args.flow_steps):
        name = f"execute{execute}_noise{noise:g}_steps{steps}"

        def evaluate(execute=execute, noise=noise, steps=steps) -> dict:
            setting = copy.copy(args)
            setting.execute, setting.noise_level, setting.flow_steps = execute, noise, steps
            policy = coverage.make_chunk_policy(task, setting, net, args.seed)
            split = coverage.evaluate_split(task, setting, policy, coverage.EVALUATION_SEED_OFFSET + args.seed, False)
            return {"execute": execute, "noise_level": noise, "flow_steps": steps, "id_success": split["success"],
                    "strategy_shares": split[task.names.coverage], "strategy_entropy": split[task.names.entropy]}

        source = "from the checkpoint" if f"sweep/{name}" in cached else "evaluated"
        rows.append({"name": name, **checkpoint.cache(f"sweep/{name}", evaluate)})
        print(f"{name:28s} ID success {rows[-1]['id_success']:.2f} ({source})", flush=True)
    figure, axis = new_figure(figsize=(max(4.0, 0.5 * len(rows) + 2), 3.4))
    axis.bar(range(len(rows)), [row["id_success"] for row in rows])
    axis.set_xticks(range(len(rows)), [row["name"] for row in rows], rotation=60, fontsize=6, ha="right")
    axis.set(ylabel="ID success (SFT policy)", ylim=(0, 1), title=f"{args.sim}, seed {args.seed}")
    save_figure(figure, args.out / "sft_execution_sweep.png")
    metrics = {"config": script_config(args), "task": args.sim, "seed": args.seed,
               "episodes_per_setting": args.eval_batches * args.groups * args.group_size, "settings": rows}
    write_json(args.out / "metrics.json", metrics, indent=2)
    best = max(rows, key=lambda row: row["id_success"])
    print(f"best: {best['name']} (ID success {best['id_success']:.2f}); wrote {args.out / 'metrics.json'}")
    return metrics


if __name__ == "__main__":
    main()
