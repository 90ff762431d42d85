"""Held-out MetaWorld tasks: does RL post-training on ten task types help on five it never saw?

The paper's MetaWorld generalization protocol (ML45: train on 45 types, test on 5 unseen) at laptop
scale, on MetaWorld's ML10 split: 10 training types, 5 held-out ones (drawer-open, door-close,
shelf-place, sweep-into, lever-pull). One multi-task action-chunk flow policy (``ActionChunkPolicy``,
H = 8, H' = 4; the 39-value state with the goal position visible, no task identity) is SFT-trained
by flow-matching BC on MetaWorld's scripted experts for the training types only, then post-trained
on the training types under each method with the GroupedCollector (each group one type, its K
slots sharing a cloned reset), same budget, same seeds:

* ``reward_max``: reward maximization (``FlowGRPOLoss``, Flow-SDE kernel);
* ``reward_max_flow_noise``: the same with the Flow-Noise kernel (pi_RL's);
* ``reward_max_kl``: the same with a KL to the frozen SFT policy (WallDetour's frontier choice);
* ``tmpo``: Uni-TMPO as in the paper (``TrajectoryMatchingLoss``, beta = 1, standardized rewards);
* ``tmpo_recommended``: ``TrajectoryMatchingLoss.recommended(policy, reference)``.

The reward is ``0.9 * success + 0.1 * efficiency``. Every policy is evaluated on the training types
and on the held-out types, which neither SFT nor RL saw.

    python examples/metaworld_ood.py --out runs/metaworld_ood              # the default run (2 workers)
    # the same 80 episodes per batch collected in this process:
    python examples/metaworld_ood.py --workers 1 --out runs/metaworld_ood_1w
    for s in 0 1 2; do python examples/metaworld_ood.py --first-seed $s --out runs/mw_seed$s; done
    python examples/metaworld_ood.py --seeds 3 --out runs/mw_3seeds --merge-from runs/mw_seed0 runs/mw_seed1 runs/mw_seed2
    python examples/metaworld_ood.py --quick --out runs/metaworld_quick

Writes ``metrics.json`` (per method: ``train_success``, ``held_out_success`` and per type
``held_out_success_per_task``; mean, spread and per-seed values), ``table.md``,
``held_out_success.png``, the training curves (``--logger``: TorchRL's CSV logs by default) and
``checkpoint.pt`` (``--resume`` continues a killed run). Every finished run's policy is saved to
``policies/<method>_seed<seed>/``::

    from tensordict import TensorDict
    from torchrl_tmpo.trainers import load_policy
    policy = load_policy("runs/metaworld_ood/policies/tmpo_recommended_seed0")
    td = policy(TensorDict({"observation": observation}, [n]))  # observation [n, 39]
    td["action"]  # [n, 4, 4]: the executed actions of the chunk
"""

from __future__ import annotations

import argparse
from pathlib import Path

from torchrl_tmpo.experiments import strategy_coverage as coverage
from torchrl_tmpo.experiments.held_out_tasks import run_held_out_tasks
from torchrl_tmpo.tasks.metaworld_ood import metaworld_held_out_tasks

METHODS = coverage.ROBOT_METHODS
# 20 groups of 4 (two of every training type): 80 episodes per batch, split whole between 2 workers.
DEFAULTS = {"methods": list(METHODS), "seeds": 1, "iterations": 30, "groups": 20, "group_size": 4,
            "demos": None, "eval_batches": 1}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--split", choices=["ml10"], default="ml10", help="the task split")
    parser.add_argument("--out", type=Path, default=Path("runs/metaworld_ood"))
    parser.add_argument("--workers", type=int, default=None,
                        help="MultiSyncCollector worker processes that collect the training batches; each must "
                             "hold a multiple of the 10 training types' groups. Default 2 (updates 1.85x faster "
                             "with 2 cores: benchmarks/bench_collector_workers.py --task metaworld), 1 for --quick "
                             "and a --device other than cpu (the workers collect on the CPU)")
    parser.add_argument("--eval-groups", type=int, default=4,
                        help="evaluation groups of K episodes per task type (4 x 4 = 16 episodes per type)")
    coverage.add_coverage_arguments(parser, methods=METHODS, defaults=DEFAULTS, checkpoint_every=5)
    args = parser.parse_args(argv)
    task = metaworld_held_out_tasks(args.split)
    coverage.resolve_coverage_arguments(parser, args, task, METHODS)
    types = len(task.train_tasks)
    if args.quick:
        args.seeds, args.iterations, args.sft_updates, args.demos = 1, 2, 20, 1
        args.groups, args.group_size, args.eval_groups, args.max_steps = types, 2, 1, min(args.max_steps, 60)
    coverage.resolve_collector_workers(parser, args)
    if args.workers < 1 or args.groups % (args.workers * types):
        parser.error(f"--groups ({args.groups}) must be a multiple of --workers ({args.workers}) x the {types} "
                     "training types: each worker collects whole groups of every type")
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    return run_held_out_tasks(metaworld_held_out_tasks(args.split), args, experiment="metaworld_ood",
                              start_setting={"loss": "flow-matching BC only"})


if __name__ == "__main__":
    main()
