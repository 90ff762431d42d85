"""kl_to_start of the strategy-coverage experiments: the Monte Carlo path KL to the policy before post-training."""

import copy

import torch
from conftest import make_chunk_policy

from torchrl_tmpo.collectors import GroupedCollector
from torchrl_tmpo.experiments import strategy_coverage
from torchrl_tmpo.tasks import WallDetourEnv

GROUPS, GROUP_SIZE, MAX_STEPS = 2, 3, 8


def _batches(policy):
    env = WallDetourEnv(GROUPS * GROUP_SIZE, max_steps=MAX_STEPS)
    collector = GroupedCollector(env, policy, groups_per_batch=GROUPS, group_size=GROUP_SIZE, max_steps=MAX_STEPS,
                                 total_groups=2 * GROUPS, seed=5, record_keys=["observation"])
    return list(collector)


def test_the_kl_to_itself_is_zero_and_to_another_policy_is_the_mean_path_log_ratio():
    policy = make_chunk_policy(2, 2)
    batches = _batches(policy)
    # Rescoring a batch of another composition than at sampling time rounds differently (float32).
    assert abs(strategy_coverage.path_kl_to_start(batches, copy.deepcopy(policy))) < 1e-5
    start = copy.deepcopy(policy)
    with torch.no_grad():
        for parameter in start.parameters():
            parameter.add_(0.3 * torch.randn_like(parameter))
    # By hand: for each trajectory, the weighted sum of (recorded - start) log-densities along its path.
    gaps = []
    with torch.no_grad():
        for batch in batches:
            recorded, start_log_prob = batch["transitions", "log_prob"], start.log_prob(batch["transitions"])
            index, weight = batch["trajectories", "path_index"], batch["trajectories", "path_weight"]
            for group in range(index.shape[0]):
                for slot in range(index.shape[1]):
                    gap = 0.0
                    for step in range(index.shape[2]):
                        w = weight[group, slot, step].item()
                        if w > 0:
                            u = index[group, slot, step]
                            gap += w * (recorded[group, u] - start_log_prob[group, u]).item()
                    gaps.append(gap)
    expected = sum(gaps) / len(gaps)
    measured = strategy_coverage.path_kl_to_start(batches, start)
    assert abs(measured - expected) <= 1e-4 * max(1.0, abs(expected)) and measured > 0
