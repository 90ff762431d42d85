"""WallDetour: does RL post-training keep both routes of an SFT flow policy?

The paper's strategy-coverage experiment. A 2-D point agent reaches a target by a short
LEFT or a longer RIGHT detour around an asymmetric wall; both succeed under the reward
``0.9 * success + 0.1 * path efficiency``. An action-chunk flow policy is SFT-trained
(flow-matching BC) on scripted demonstrations of both routes, then post-trained with the
GroupedCollector (8 groups x 8 slots sharing a reset, chunks of H=8 with H'=4 executed)
under each method, same budget, same seeds, no route labels and no diversity bonus:

* ``tmpo``: Uni-TMPO as in the paper (``TrajectoryMatchingLoss``, Flow-SDE, beta=1 on
  group-standardized rewards);
* ``tmpo_recommended``: ``TrajectoryMatchingLoss.recommended``, the target anchored at the frozen
  SFT policy, ``q ∝ p_ref(tau) exp(beta R)`` on raw rewards, whose fixed point is the
  KL-regularized optimum ``pi ∝ pi_SFT exp(beta R)``;
* ``reward_max_kl``: Flow-GRPO with its KL term to the SFT policy (coefficient 10, 4 epochs per
  batch, as ``examples/frontier.py`` tuned it on the tuning seeds);
* ``reward_max_flow_sde`` and ``reward_max_flow_noise``: reward maximization
  (``FlowGRPOLoss``) with the Flow-SDE and the Flow-Noise (pi_RL) kernels;
* not run by default (``--methods``): the ablations ``tmpo_raw`` (paper target, raw rewards,
  beta=10), ``tmpo_anchored`` (anchored target, standardized, beta=1) and ``tmpo_anchored_raw``
  (anchored, raw rewards, beta=10).

The experiment itself is :mod:`torchrl_tmpo.experiments.strategy_coverage` (shared with
``examples/dual_target.py``); this script sets the task and its defaults.

After training, each policy is evaluated in distribution (ID) and with LEFT blocked
(zero adaptation). The route label is read only for evaluation and the training curves.

    python examples/wall_detour.py --out runs/wall_detour            # 3 seeds x 5 methods, ~14 min
    python examples/wall_detour.py --quick --out runs/wall_detour_quick
    python examples/wall_detour.py --env pointmaze --out runs/wall_detour_pointmaze
    python examples/wall_detour.py --device cuda --logger tensorboard --out runs/wall_detour_gpu

Writes ``metrics.json`` (per method: ID success, LEFT/RIGHT mass, normalized route entropy,
Block-Left success; mean and spread over seeds), ``rollouts.png`` (ID and Block-Left
rollouts per method), ``route_mass.png``, ``training_curves.png``, ``reward_vs_kl.png`` (ID
success against ``kl_to_start``, the path KL to the policy before post-training), the training
curves (``--logger``: TorchRL's CSV logs by default, or TensorBoard, W&B or MLflow, offline) and
``checkpoint.pt`` (every ``--checkpoint-every`` updates; ``--resume`` continues a killed run).
Per seed, ``metrics.json`` holds ``methods.<method>.<metric>.per_seed`` (the seeds in ``seeds``) and
``seconds_per_update.<method>``.

Every finished run's policy is saved to ``policies/<method>_seed<seed>/`` (the SFT policy as
``policies/sft_seed<seed>/``; ``torchrl_tmpo.trainers.save_policy``, built by
``torchrl_tmpo.modules.chunk_flow_policy``), one line away from acting::

    from tensordict import TensorDict
    from torchrl_tmpo.trainers import load_policy
    policy = load_policy("runs/wall_detour/policies/tmpo_recommended_seed0")
    td = policy(TensorDict({"observation": observation}, [n]))  # observation [n, 2]; pointmaze: "policy_observation"
    td["action"], td["vla_action", "chunk"]  # [n, 4, 2] executed actions, [n, 8, 2] the whole chunk
"""

from __future__ import annotations

import argparse
from pathlib import Path

from torchrl_tmpo.experiments import strategy_coverage as coverage
from torchrl_tmpo.tasks import wall_detour_task

# reward_max_kl: the KL-anchored baseline as frontier.py tuned it on WallDetour's tuning seeds.
METHODS = {
    "tmpo": {"loss": "tmpo", "kernel": "flow_sde", "beta": 1.0, "standardize": True},
    "tmpo_raw": {"loss": "tmpo", "kernel": "flow_sde", "beta": 10.0, "standardize": False},
    "tmpo_anchored": {"loss": "tmpo", "kernel": "flow_sde", "beta": 1.0, "standardize": True, "target": "anchored"},
    "tmpo_anchored_raw": {"loss": "tmpo", "kernel": "flow_sde", "beta": 10.0, "standardize": False,
                          "target": "anchored"},
    "tmpo_recommended": {"loss": "tmpo_recommended", "kernel": "flow_sde"},
    "reward_max_kl": {"loss": "reward_max", "kernel": "flow_sde", "kl_to_ref_coeff": coverage.REWARD_MAX_KL_COEFF,
                      "num_epochs": coverage.REWARD_MAX_KL_EPOCHS},
    "reward_max_flow_sde": {"loss": "reward_max", "kernel": "flow_sde"},
    "reward_max_flow_noise": {"loss": "reward_max", "kernel": "flow_noise"},
}
DEFAULTS = {"methods": ["tmpo", "tmpo_recommended", "reward_max_kl", "reward_max_flow_sde", "reward_max_flow_noise"],
            "seeds": 3, "iterations": 300, "groups": 8, "group_size": 8, "demos": None, "eval_batches": 4}


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/wall_detour"))
    parser.add_argument("--env", choices=["torch", "pointmaze"], default="torch")
    coverage.add_coverage_arguments(parser, methods=METHODS, defaults=DEFAULTS, checkpoint_every=25)
    args = parser.parse_args()
    coverage.resolve_coverage_arguments(parser, args, wall_detour_task(args.env), METHODS)
    args.workers = 1  # collected in this process (the published numbers were)
    if args.quick:
        args.seeds, args.iterations, args.sft_updates, args.demos, args.eval_batches = 1, 3, 50, 10, 1
    return args


def main() -> None:
    args = parse_args()
    coverage.run_strategy_coverage(wall_detour_task(args.env), args, experiment="wall_detour",
                          title=f"WallDetour ({args.env}), {{seeds}} seed(s), {{iterations}} updates, {{seconds:.0f}} s",
                          start_setting={"loss": "flow-matching BC only", "kernel": "flow_sde"}, table_width=24)


if __name__ == "__main__":
    main()
