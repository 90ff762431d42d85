"""Dual-target placement: does RL post-training keep both placements of an SFT arm policy?

The paper's real-robot experiment in simulation. A robot arm must put a block on either of two
table goals; the LEFT one is closer to the block's start, so it earns slightly more under
``0.9 * success + 0.1 * efficiency``. An action-chunk flow policy (``ActionChunkPolicy``,
H = 8, H' = 4) is SFT-trained by flow-matching BC on an even mix of scripted state-based
pick-and-place demonstrations to each goal, then post-trained with the GroupedCollector
(G groups x K slots sharing a reset) under each method, same budget, same seeds, no target
labels:

* ``reward_max``: reward maximization (``FlowGRPOLoss``, Flow-SDE kernel);
* ``reward_max_flow_noise``: the same with the Flow-Noise kernel (learned per-step noise, pi_RL's);
* ``reward_max_kl``: the same with a KL to the frozen SFT policy (``kl_to_ref_coeff`` =
  ``REWARD_MAX_KL_COEFF``, ``REWARD_MAX_KL_EPOCHS`` epochs per batch: WallDetour's frontier choice);
* ``tmpo``: Uni-TMPO as in the paper (``TrajectoryMatchingLoss``, beta = 1, standardized rewards);
* ``tmpo_recommended``: ``TrajectoryMatchingLoss.recommended(policy, reference)``.

Each policy is then evaluated in distribution (ID), with an obstacle on the LEFT goal (zero
adaptation) and, on Fetch, in a shifted scene no stage saw (scene OOD: the block starts within 5 cm
of its nominal start instead of 2 cm; fixed before any run). Which goal an episode reached is read from the recorded block position,
for evaluation and the training curves only.

    python examples/dual_target.py --sim fetch --out runs/dual_target_fetch          # default config
    python examples/dual_target.py --sim fetch --seeds 3 --out runs/dual_target_fetch_3seeds
    # three seeds as three processes (one collector process each), then one call that only aggregates them:
    for s in 0 1 2; do python examples/dual_target.py --first-seed $s --workers 1 --out runs/fetch_seed$s & done; wait
    python examples/dual_target.py --seeds 3 --workers 1 --out runs/fetch_3seeds \
        --merge-from runs/fetch_seed0 runs/fetch_seed1 runs/fetch_seed2
    python examples/dual_target.py --sim robosuite --out runs/dual_target_robosuite   # 12 updates per method, ~1 h
    python examples/dual_target.py --sim fetch --quick --out runs/dual_target_quick

Writes ``metrics.json`` (per method: ``id_success``, ``left_share`` / ``right_share`` of the
successful ID episodes, ``target_entropy`` (normalized binary entropy of the shares),
``block_left_success``, on Fetch ``shifted_success`` and ``shifted_target_entropy``; mean, spread
and per-seed values), ``target_choice.png``,
``paths.png`` (end-effector paths seen from above, ID, blocked and shifted, per method),
``training_curves.png``, ``reward_vs_kl.png``, the training curves (``--logger``: TorchRL's
CSV logs by default, or TensorBoard, W&B or MLflow, offline) and ``checkpoint.pt`` (every
``--checkpoint-every`` updates; ``--resume`` continues a killed run). Per seed, ``metrics.json`` holds
``methods.<method>.<metric>.per_seed`` (the seeds in ``seeds``) and ``seconds_per_update.<method>``.

Every finished run's policy is saved to ``policies/<method>_seed<seed>/`` (the SFT policy as
``policies/sft_seed<seed>/``; ``torchrl_tmpo.trainers.save_policy``, built by
``torchrl_tmpo.modules.chunk_flow_policy``; ``--merge-from`` copies the merged runs' folders),
one line away from acting::

    from tensordict import TensorDict
    from torchrl_tmpo.trainers import load_policy
    policy = load_policy("runs/dual_target_fetch/policies/tmpo_recommended_seed0")
    td = policy(TensorDict({"observation": observation}, [n]))  # Fetch: observation [n, 25]
    td["action"], td["vla_action", "chunk"]  # [n, 4, 4] executed actions, [n, 8, 4] the whole chunk
"""

from __future__ import annotations

import argparse
from pathlib import Path

from torchrl_tmpo.experiments import strategy_coverage as coverage
from torchrl_tmpo.tasks import dual_target_task

# The robot comparisons' methods (reward_max_kl: the KL anchor as frontier.py tuned it on WallDetour's tuning seeds).
METHODS = coverage.ROBOT_METHODS
DEFAULTS = {"methods": list(METHODS), "seeds": 1, "iterations": None, "groups": None, "group_size": None,
            "demos": None, "eval_batches": 2}
# Per simulator: (iterations, groups, group size) of the default run.
DEFAULT_BUDGET = {"fetch": (100, 8, 8), "robosuite": (12, 4, 8)}  # robosuite: about 1 hour per seed on 2 cores


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sim", choices=["fetch", "robosuite"], default="fetch")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default runs/dual_target_<sim>)")
    parser.add_argument("--workers", type=int, default=None,
                        help="MultiSyncCollector worker processes that collect the training batches (each G / "
                             "workers groups); 1 collects in this process. Default 2 (updates 1.89x faster on "
                             "Fetch and 1.76x on robosuite with 2 cores: benchmarks/bench_collector_workers.py), "
                             "1 for --quick and a --device other than cpu (the workers collect on the CPU)")
    coverage.add_coverage_arguments(parser, methods=METHODS, defaults=DEFAULTS, checkpoint_every=10)
    args = parser.parse_args(argv)
    coverage.resolve_coverage_arguments(parser, args, dual_target_task(args.sim), METHODS)
    iterations, groups, group_size = DEFAULT_BUDGET[args.sim]
    iterations = 3 if args.quick else iterations  # an explicit --iterations wins, --quick or not
    args.iterations = args.iterations or iterations
    args.groups = args.groups or groups
    args.group_size = args.group_size or group_size
    args.out = args.out or Path(f"runs/dual_target_{args.sim}")
    if args.quick:  # robosuite: 2 slots and short episodes (an env takes ~1 s to build, a step ~8 ms)
        args.seeds, args.sft_updates, args.eval_batches = 1, 30, 1
        args.groups, args.group_size, args.demos = (2, 4, 2) if args.sim == "fetch" else (1, 2, 1)
        if args.sim == "robosuite":
            args.max_steps = min(args.max_steps, 20)
    coverage.resolve_collector_workers(parser, args)
    if args.workers < 1 or args.groups % args.workers:
        parser.error(f"--workers ({args.workers}) must divide --groups ({args.groups}): each worker collects whole groups")
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    return coverage.run_strategy_coverage(dual_target_task(args.sim), args, experiment="dual_target",
                                 title=f"Dual target ({args.sim}), {{seeds}} seed(s), {{iterations}} updates, "
                                       "{seconds:.0f} s",
                                 start_setting={"loss": "flow-matching BC only"}, table_width=18)


if __name__ == "__main__":
    main()
