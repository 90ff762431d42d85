"""Tree collection and scoring, measured side by side in one run (same model, same settings).

For a toy MLP velocity net and a tiny Flux-like transformer (random weights), with S steps,
b = 3 and 3 branch levels (K = 27):

* batched frontier expansion (``TreeCollector.expand``) vs per-branch expansion with batch-1
  model calls (how TMPO's public sampler runs) vs K independent trajectories;
* scoring a group with unique transitions (U = 39) vs one copy of the path per leaf (81);
* collector time vs the bare model forward time for the same NFE (same batch shapes).

    python benchmarks/bench_tree.py [--rounds 5] [--out results.json]

Targets: batched >= 3x faster than per-branch; unique scoring >= 1.8x faster than per-leaf;
collector <= 1.15x the bare forward time. Prints JSON.
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict

from torchrl_tmpo import TrajectoryMatchingLoss
from torchrl_tmpo.collectors import FixedScheduler, TreeCollector, tree_nfe
from torchrl_tmpo.data import independent_groups
from torchrl_tmpo.modules import FlowSampler, FlowSDE, MLPVelocity
from timing import emit, median_times  # benchmarks/timing.py

NUM_STEPS, BRANCH, LEVELS, GROUPS = 10, 3, [0, 3, 6], 4


def make_models():
    torch.manual_seed(0)
    models = {"mlp": (MLPVelocity(2, hidden=256), (2,), None)}
    try:
        from diffusers import FluxTransformer2DModel

        from torchrl_tmpo.modules import DiffusersVelocity
    except ImportError:  # the diffusers extra is optional
        return models
    flux = FluxTransformer2DModel(patch_size=1, in_channels=16, num_layers=2, num_single_layers=2,
                                  attention_head_dim=16, num_attention_heads=4, joint_attention_dim=64,
                                  pooled_projection_dim=32, axes_dims_rope=(4, 6, 6))
    prompts = TensorDict({"prompt_embeds": torch.randn(GROUPS, 8, 64),
                          "pooled_prompt_embeds": torch.randn(GROUPS, 32)}, [GROUPS])
    models["flux_tiny"] = (DiffusersVelocity(flux), (4, 16, 16), prompts)
    return models


def per_branch_expand(sampler: FlowSampler, cond, generator) -> list[torch.Tensor]:
    """The baseline: every node of every tree advanced with its own batch-1 model call."""
    leaves = []
    for g in range(GROUPS):
        group_cond = None if cond is None else cond[g : g + 1]
        frontier = [torch.randn((1, *sampler.event_shape), generator=generator)]
        for k in range(NUM_STEPS):
            t, t_next = sampler.times[k].expand(1), sampler.times[k + 1].expand(1)
            branching = k in LEVELS
            children = []
            for node in frontier:
                mean, std = sampler.step_moments(node, t, t_next, group_cond, stochastic=branching)
                if not branching:
                    children.append(mean)
                    continue
                for _ in range(BRANCH):
                    children.append(mean + std * torch.randn(mean.shape, generator=generator))
            frontier = children
        leaves.extend(frontier)
    return leaves


def bare_forward_inputs(sampler: FlowSampler, cond) -> list[tuple]:
    """The model inputs of every step of the tree (frontier sizes 1, b, b^2, ... per group)."""
    inputs = []
    for k in range(NUM_STEPS):
        nodes = BRANCH ** sum(level < k for level in LEVELS)
        rows = torch.randn((GROUPS * nodes, *sampler.event_shape))
        batch_cond = None if cond is None else cond[torch.arange(GROUPS).repeat_interleave(nodes)]
        inputs.append((rows, sampler.times[k].expand(rows.shape[0]), batch_cond))
    return inputs


def bare_forward(sampler: FlowSampler, inputs: list[tuple]) -> None:
    """The model alone on the tree's batch shapes: the floor any collector can reach."""
    for rows, t, batch_cond in inputs:
        sampler.velocity_net(rows, t, batch_cond)


def bench_model(name, net, event_shape, cond, rounds) -> dict:
    sampler = FlowSampler(net, FlowSDE(0.7), event_shape=event_shape, num_steps=NUM_STEPS, stochastic_steps=LEVELS)
    reward = lambda x: -x.flatten(2).pow(2).mean(-1)  # noqa: E731
    collector = TreeCollector(sampler, cond, reward_fn=reward, branch_factor=BRANCH,
                              scheduler=FixedScheduler(LEVELS, NUM_STEPS), contexts_per_batch=GROUPS,
                              generator=torch.Generator().manual_seed(0))
    group_size = BRANCH ** len(LEVELS)
    repeated = None if cond is None else cond[torch.arange(GROUPS).repeat_interleave(group_size)]
    generator = torch.Generator().manual_seed(1)
    inputs = bare_forward_inputs(sampler, cond)
    with torch.no_grad():
        sampling = median_times({
            "tree_batched": lambda: collector.expand(cond, LEVELS, num_groups=GROUPS),
            "tree_per_branch_batch1": lambda: per_branch_expand(sampler, cond, generator),
            "independent_K_trajectories": lambda: sampler.sample(repeated, batch_size=GROUPS * group_size,
                                                                 generator=generator),
            "bare_model_forward_same_nfe": lambda: bare_forward(sampler, inputs),
        }, rounds)

    tree = collector.expand(cond, LEVELS, num_groups=GROUPS)
    path = tree["trajectories", "path_index"]
    per_leaf = independent_groups(tree["transitions"][torch.arange(GROUPS).view(GROUPS, 1, 1), path],
                                  tree["trajectories", "episode_reward"])
    loss = TrajectoryMatchingLoss(sampler, beta=1.0)

    def score(td):
        def run():
            sampler.zero_grad()
            loss(td)["loss_tm"].backward()
        return run

    scoring = median_times({"unique_transitions": score(tree), "one_copy_per_leaf": score(per_leaf)}, rounds)
    return {
        "event_shape": list(event_shape),
        "nfe_tree": tree_nfe(NUM_STEPS, LEVELS, BRANCH) * GROUPS,
        "nfe_independent": group_size * NUM_STEPS * GROUPS,
        "transitions_unique": tree["transitions"].batch_size[-1],
        "transitions_per_leaf": group_size * len(LEVELS),
        "median_seconds": {**sampling, **{f"score_{k}": v for k, v in scoring.items()}},
        "speedup_batched_over_per_branch": sampling["tree_per_branch_batch1"] / sampling["tree_batched"],
        "speedup_tree_over_independent": sampling["independent_K_trajectories"] / sampling["tree_batched"],
        "speedup_unique_over_per_leaf_scoring": scoring["one_copy_per_leaf"] / scoring["unique_transitions"],
        "collector_over_bare_forward": sampling["tree_batched"] / sampling["bare_model_forward_same_nfe"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--out", type=str, default=None)
    args = parser.parse_args()
    report = {
        "settings": {"num_steps": NUM_STEPS, "branch_factor": BRANCH, "branch_levels": LEVELS, "groups": GROUPS,
                     "torch_threads": torch.get_num_threads()},
        "targets": {"speedup_batched_over_per_branch": ">= 3", "speedup_unique_over_per_leaf_scoring": ">= 1.8",
                    "collector_over_bare_forward": "<= 1.15"},
    }
    for name, (net, event_shape, cond) in make_models().items():
        report[name] = bench_model(name, net, event_shape, cond, args.rounds)
    emit(report, args.out)


if __name__ == "__main__":
    main()
