"""Tree collection and scoring vs what a Flow-GRPO user runs, side by side (same model, same settings).

For a toy MLP velocity net and a tiny Flux transformer (diffusers ``FluxTransformer2DModel``
built from a config, random weights, no download), S = 10 steps, b = 3, branch levels
[0, 3, 6] (K = 27 leaves), G = 4 groups, one timed round runs, in turn:

* ``tree``: ``TreeCollector.expand`` (frontier batched over all nodes of all trees);
  ``tree_nfe(10, [0, 3, 6], 3) = 118`` model evaluations per tree, 472 for the 4 trees;
* ``independent``: the headline baseline, K independent trajectories per group,
  ``sampler.sample`` on G*K = 108 rows: 27 x 10 = 270 evaluations per group, 1080 in all;
* ``per_branch_batch1`` (secondary): the same tree with one batch-1 ``sampler.step`` per node;
* ``bare_model``: the bare network on the tree's batch shapes (the transformer itself for Flux,
  inputs packed beforehand): the floor any collector can reach for the same NFE (472);

then, in a second interleaved measurement, a ``TrajectoryMatchingLoss`` forward+backward on the
tree's group (U = 39 unique transitions per group) vs one copy of the path per leaf (81).

Targets (Flux): tree >= 2.0x faster than independent; collector <= 1.15x the bare
transformer; unique-transition scoring >= 1.8x faster than per-leaf scoring. Ratios are per
round (benchmarks/timing.py).

    python benchmarks/bench_tree.py [--rounds 7] [--threads 1] [--out results.json] [--smoke]

Prints one JSON document.
"""

from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict

from torchrl_tmpo import TrajectoryMatchingLoss
from torchrl_tmpo.collectors import FixedScheduler, TreeCollector, tree_nfe
from torchrl_tmpo.data import independent_groups
from torchrl_tmpo.modules import FlowSampler, FlowSDE, MLPVelocity
from timing import add_arguments, emit, machine, measure, pin_threads, target  # benchmarks/timing.py

SETTINGS = {"num_steps": 10, "branch_factor": 3, "branch_levels": [0, 3, 6], "groups": 4, "latent": [4, 16, 16],
            "flux": {"num_layers": 2, "num_single_layers": 2, "attention_head_dim": 16, "num_attention_heads": 4,
                     "joint_attention_dim": 64, "pooled_projection_dim": 32, "axes_dims_rope": [4, 6, 6]},
            "prompt_tokens": 8, "mlp_hidden": 256}
SMOKE = {"num_steps": 4, "branch_factor": 2, "branch_levels": [0, 2], "groups": 2, "latent": [4, 4, 4],
         "flux": {"num_layers": 1, "num_single_layers": 1, "attention_head_dim": 8, "num_attention_heads": 2,
                  "joint_attention_dim": 32, "pooled_projection_dim": 16, "axes_dims_rope": [2, 2, 4]},
         "prompt_tokens": 5, "mlp_hidden": 16}
FLUX_TARGETS = {"speedup_tree_over_independent": (">=", 2.0), "collector_over_bare_model": ("<=", 1.15),
                "speedup_unique_over_per_leaf_scoring": (">=", 1.8)}


def make_models(s: dict) -> dict:
    """name -> (velocity net, event shape, prompts [G] or None, bare call(rows, t, cond) or None)."""
    torch.manual_seed(0)
    models = {"mlp": (MLPVelocity(2, hidden=s["mlp_hidden"]), (2,), None, None)}
    try:
        from diffusers import FluxTransformer2DModel

        from torchrl_tmpo.modules import DiffusersVelocity, latent_image_ids, pack_latents
    except ImportError:  # the diffusers extra is optional
        return models
    config = s["flux"]
    flux = FluxTransformer2DModel(patch_size=1, in_channels=4 * s["latent"][0],
                                  **{**config, "axes_dims_rope": tuple(config["axes_dims_rope"])})
    groups, tokens = s["groups"], s["prompt_tokens"]
    prompts = TensorDict({"prompt_embeds": torch.randn(groups, tokens, config["joint_attention_dim"]),
                          "pooled_prompt_embeds": torch.randn(groups, config["pooled_projection_dim"])}, [groups])
    height, width = s["latent"][1:]
    text_ids, image_ids = torch.zeros(tokens, 3), latent_image_ids(height, width, "cpu", torch.float32)

    def bare_inputs(rows, t, cond):
        """What the transformer reads, prepared outside the timed call."""
        return {"hidden_states": pack_latents(rows), "timestep": t, "pooled_projections": cond["pooled_prompt_embeds"],
                "encoder_hidden_states": cond["prompt_embeds"], "txt_ids": text_ids, "img_ids": image_ids,
                "return_dict": False}

    models["flux_tiny"] = (DiffusersVelocity(flux), tuple(s["latent"]), prompts, (flux, bare_inputs))
    return models


def per_branch_expand(sampler: FlowSampler, cond, s: dict, generator) -> list[torch.Tensor]:
    """The secondary baseline: every node of every tree advanced by its own batch-1 ``sampler.step``."""
    leaves = []
    for g in range(s["groups"]):
        group_cond = None if cond is None else cond[g : g + 1]
        frontier = [torch.randn((1, *sampler.event_shape), generator=generator)]
        for k in range(s["num_steps"]):
            branching = k in s["branch_levels"]
            children = s["branch_factor"] if branching else 1
            frontier = [child for node in frontier
                        for child in sampler.step(node, k, group_cond, num_children=children, stochastic=branching,
                                                  generator=generator)[0].split(1)]
        leaves.extend(frontier)
    return leaves


def bare_model_call(sampler: FlowSampler, cond, bare, s: dict):
    """The network alone on the tree's batch shapes (frontier of b^(levels before k) nodes per group)."""
    groups, inputs = s["groups"], []
    for k in range(s["num_steps"]):
        nodes = s["branch_factor"] ** sum(level < k for level in s["branch_levels"])
        rows = torch.randn((groups * nodes, *sampler.event_shape))
        batch_cond = None if cond is None else cond[torch.arange(groups).repeat_interleave(nodes)]
        t = sampler.times[k].expand(rows.shape[0])
        inputs.append((rows, t, batch_cond) if bare is None else bare[1](rows, t, batch_cond))
    net = sampler.velocity_net if bare is None else bare[0]

    def run() -> None:
        for step in inputs:
            net(*step) if bare is None else net(**step)

    return run


def bench_model(net, event_shape, cond, bare, s: dict, args) -> dict:
    steps, b, levels, groups = s["num_steps"], s["branch_factor"], s["branch_levels"], s["groups"]
    sampler = FlowSampler(net, FlowSDE(0.7), event_shape=event_shape, num_steps=steps, stochastic_steps=levels)
    reward = lambda x: -x.flatten(2).pow(2).mean(-1)
    collector = TreeCollector(sampler, cond, reward_fn=reward, branch_factor=b,
                              scheduler=FixedScheduler(levels, steps), groups_per_batch=groups, seed=0)
    group_size = b ** len(levels)
    repeated = None if cond is None else cond[torch.arange(groups).repeat_interleave(group_size)]
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        sampling = measure(
            {"tree": lambda: collector.expand(cond, levels, num_groups=groups),
             "independent": lambda: sampler.sample(repeated, batch_size=groups * group_size, generator=generator),
             "per_branch_batch1": lambda: per_branch_expand(sampler, cond, s, generator),
             "bare_model": bare_model_call(sampler, cond, bare, s)},
            args.rounds, warmup=args.warmup,
            ratios={"speedup_tree_over_independent": ("independent", "tree"),
                    "collector_over_bare_model": ("tree", "bare_model"),
                    "speedup_tree_over_per_branch_batch1": ("per_branch_batch1", "tree")})

    tree = collector.expand(cond, levels, num_groups=groups)
    path = tree["trajectories", "path_index"]
    per_leaf = independent_groups(tree["transitions"][torch.arange(groups).view(groups, 1, 1), path],
                                  tree["trajectories", "episode_reward"])
    loss = TrajectoryMatchingLoss(sampler, beta=1.0)

    def score(td):
        def run():
            sampler.zero_grad()
            loss(td)["loss_tm"].backward()
        return run

    scoring = measure({"unique_transitions": score(tree), "one_copy_per_leaf": score(per_leaf)},
                      args.rounds, warmup=args.warmup,
                      ratios={"speedup_unique_over_per_leaf_scoring": ("one_copy_per_leaf", "unique_transitions")})
    return {"event_shape": list(event_shape),
            "nfe": {"tree_nfe_per_tree": tree_nfe(steps, levels, b), "tree_total": tree_nfe(steps, levels, b) * groups,
                    "independent_per_group": group_size * steps, "independent_total": group_size * steps * groups},
            "transitions_per_group": {"unique": tree["transitions"].batch_size[-1], "per_leaf": group_size * len(levels)},
            "seconds_per_call": {**sampling["seconds_per_call"],
                                 **{f"score_{key}": value for key, value in scoring["seconds_per_call"].items()}},
            "calls_per_sample": {**sampling["calls_per_sample"],
                                 **{f"score_{key}": value for key, value in scoring["calls_per_sample"].items()}},
            "ratios": {**sampling["ratios"], **scoring["ratios"]}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_arguments(parser)
    args = parser.parse_args()
    pin_threads(args.threads)
    s = SMOKE if args.smoke else SETTINGS
    report = {"benchmark": "bench_tree", "machine": machine(args), "settings": s}
    for name, (net, event_shape, cond, bare) in make_models(s).items():
        report[name] = bench_model(net, event_shape, cond, bare, s, args)
    if "flux_tiny" in report:
        ratios = report["flux_tiny"]["ratios"]
        report["targets"] = {f"flux_tiny.{key}": target(ratios[key], op, value)
                             for key, (op, value) in FLUX_TARGETS.items()}
    else:
        report["targets"] = {"flux_tiny": "not measured: diffusers is not installed (pip install 'torchrl-tmpo[diffusers]')"}
    report["targets_met"] = {key: value["met"] for key, value in report["targets"].items() if isinstance(value, dict)}
    emit(report, args.out)


if __name__ == "__main__":
    main()
