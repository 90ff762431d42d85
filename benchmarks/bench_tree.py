"""Tree collection and scoring vs what a Flow-GRPO user runs, side by side (same model, same settings).

Models (``--config``, one or more; every transformer is a diffusers ``FluxTransformer2DModel``
built from a config, random weights, no download):

* ``tiny``: a toy MLP velocity net (``mlp``) and a tiny Flux transformer (``flux_tiny``, 4 x 16 x 16
  latents, 64 wide, 0.46 M parameters): CPU-sized, the measurement of docs/architecture.md;
* ``flux_size``: a FLUX-size transformer (``flux_size``): FLUX.1's attention head dim 128, T5 text
  width 4096, CLIP pooled width 768, 16 latent channels (64 packed) and rotary axes (16, 56, 56),
  at 8 heads (width 1024) and 2 double-stream + 4 single-stream blocks (FLUX.1: 24 heads, 19 + 38
  blocks), on 16 x 32 x 32 latents (256 image tokens) and 32 text tokens: 148,097,088 parameters
  (``FLUX_SIZE_PARAMETERS``), 0.6 GB in float32. Its timings are meant for a GPU; on a CPU it
  loads and runs, slowly: ``--one-tree`` took about 170 s for one tree (118 evaluations) on one
  thread of a shared 2-core AMD EPYC, so a full CPU measurement would take hours. On a GPU, the
  per-leaf scoring's backward holds the activations of 4 x 81 transformer rows (93 k tokens):
  an estimated 25-45 GB (bf16 autocast - float32).

Default: ``tiny`` on the CPU, ``tiny flux_size`` on CUDA. ``--device`` (default: cuda when there
is one) is where the networks and the sampler run; ``--dtype bfloat16`` (or ``float16``) runs the
Flux transformers under ``torch.autocast`` (sampling, the bare model and the scoring forward;
the MLP stays float32): the sampler's states and log-densities stay float32, only the
transformer's matmuls run in the low precision. On CUDA every clock reading synchronizes the
device first (benchmarks/timing.py).

With S = 10 steps, b = 3, branch levels [0, 3, 6] (K = 27 leaves), G = 4 groups, one timed
round runs, in turn:

* ``tree``: ``TreeCollector.expand`` (frontier batched over all nodes of all trees);
  ``tree_nfe(10, [0, 3, 6], 3) = 118`` model evaluations per tree, 472 for the 4 trees;
* ``independent``: the headline baseline, K independent trajectories per group,
  ``sampler.sample`` on G*K = 108 rows: 27 x 10 = 270 evaluations per group, 1080 in all;
* ``per_branch_batch1`` (secondary): the same tree with one batch-1 ``sampler.step`` per node;
* ``bare_model``: the bare network on the tree's batch shapes (the transformer itself for Flux,
  inputs packed beforehand): the floor any collector can reach for the same NFE (472);

then, in a second interleaved measurement, a ``TrajectoryMatchingLoss`` forward+backward on the
tree's group (U = 39 unique transitions per group) vs one copy of the path per leaf (81).

Targets (each Flux model): tree >= 2.0x faster than independent; collector <= 1.15x the bare
transformer; unique-transition scoring >= 1.8x faster than per-leaf scoring. Ratios are per
round (benchmarks/timing.py).

    python benchmarks/bench_tree.py [--config tiny flux_size] [--device cuda] [--dtype bfloat16]
                                    [--rounds 7] [--threads 1] [--out results.json] [--smoke] [--one-tree]

``--smoke`` shrinks the tree (S = 4, b = 2, levels [0, 2], G = 2) and every model (the
``flux_size`` smoke model keeps the FLUX-size code path: the same builder, autocast and inputs,
at 1 + 2 blocks, width 32, 4 x 4 x 4 latents): seconds on a CPU, numbers meaning nothing.
``--one-tree`` skips the rounds: it builds each chosen model and times one tree of one group
(118 evaluations at the full settings), once, e.g. to see whether ``flux_size`` is usable on a
machine. Prints one JSON document.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict

from torchrl_tmpo import TrajectoryMatchingLoss
from torchrl_tmpo.collectors import FixedScheduler, TreeCollector, tree_nfe
from torchrl_tmpo.data import independent_groups
from torchrl_tmpo.experiments.device import add_device_arguments, autocast
from torchrl_tmpo.modules import FlowSampler, FlowSDE, MLPVelocity
from timing import (  # benchmarks/timing.py
    add_arguments,
    device_clock,
    emit,
    machine,
    measure,
    pin_threads,
    synchronize,
    target,
)

CONFIGS = {"tiny": ("mlp", "flux_tiny"), "flux_size": ("flux_size",)}  # --config -> the models it measures
TREE = {"num_steps": 10, "branch_factor": 3, "branch_levels": [0, 3, 6], "groups": 4}
SMOKE_TREE = {"num_steps": 4, "branch_factor": 2, "branch_levels": [0, 2], "groups": 2}
# Per model: "hidden" (MLP), or a Flux transformer's config ("transformer", in_channels = 4 x latent
# channels), its latents [C, H, W] and prompt tokens.
MODELS = {
    "mlp": {"hidden": 256},
    "flux_tiny": {"latent": [4, 16, 16], "prompt_tokens": 8,
                  "transformer": {"num_layers": 2, "num_single_layers": 2, "attention_head_dim": 16,
                                  "num_attention_heads": 4, "joint_attention_dim": 64, "pooled_projection_dim": 32,
                                  "axes_dims_rope": [4, 6, 6]}},
    "flux_size": {"latent": [16, 32, 32], "prompt_tokens": 32,
                  "transformer": {"num_layers": 2, "num_single_layers": 4, "attention_head_dim": 128,
                                  "num_attention_heads": 8, "joint_attention_dim": 4096, "pooled_projection_dim": 768,
                                  "axes_dims_rope": [16, 56, 56]}},
}
SMOKE_MODELS = {
    "mlp": {"hidden": 16},
    "flux_tiny": {"latent": [4, 4, 4], "prompt_tokens": 5,
                  "transformer": {"num_layers": 1, "num_single_layers": 1, "attention_head_dim": 8,
                                  "num_attention_heads": 2, "joint_attention_dim": 32, "pooled_projection_dim": 16,
                                  "axes_dims_rope": [2, 2, 4]}},
    "flux_size": {"latent": [4, 4, 4], "prompt_tokens": 5,
                  "transformer": {"num_layers": 1, "num_single_layers": 2, "attention_head_dim": 16,
                                  "num_attention_heads": 2, "joint_attention_dim": 32, "pooled_projection_dim": 16,
                                  "axes_dims_rope": [4, 6, 6]}},
}
FLUX_SIZE_PARAMETERS = 148_097_088  # MODELS["flux_size"]'s transformer (tests/test_benchmarks.py checks it)
FLUX_TARGETS = {"speedup_tree_over_independent": (">=", 2.0), "collector_over_bare_model": ("<=", 1.15),
                "speedup_unique_over_per_leaf_scoring": (">=", 1.8)}


def flux_transformer(model: dict):
    """The random-weight ``FluxTransformer2DModel`` of a model entry (``MODELS["flux_size"]``, ...).

    Built on the current default device (``with torch.device("meta"): ...`` gives its shape
    without memory).

    Raises:
        ImportError: diffusers is not installed (``pip install 'torchrl-tmpo[diffusers]'``).
    """
    from diffusers import FluxTransformer2DModel

    config = model["transformer"]
    return FluxTransformer2DModel(patch_size=1, in_channels=4 * model["latent"][0],
                                  **{**config, "axes_dims_rope": tuple(config["axes_dims_rope"])})


class Model:
    """One measured model: its sampler's network, event shape, prompts and bare call, on a device.

    Attributes:
        net: the velocity network (``MLPVelocity`` or ``DiffusersVelocity``).
        event_shape: the sampled shape (``(2,)`` or the latents ``(C, H, W)``).
        cond: the G prompts (a TensorDict ``[G]``) or None.
        bare: ``(transformer, inputs(rows, t, cond) -> kwargs)`` for Flux, None for the MLP (its
            bare call is the network itself).
        autocast_dtype: the ``--dtype`` the network runs under (``"float32"`` for the MLP).
        info: what the report says about the model (class, parameter count, config).
    """

    def __init__(self, name: str, spec: dict, groups: int, device: torch.device, dtype: str) -> None:
        torch.manual_seed(0)
        if name == "mlp":
            self.net, self.event_shape, self.cond, self.bare = MLPVelocity(2, hidden=spec["hidden"]), (2,), None, None
            self.autocast_dtype = "float32"
            self.info = {"class": "MLPVelocity", "hidden": spec["hidden"]}
        else:
            self._build_flux(spec, groups, device)
            self.autocast_dtype = dtype
        self.net.to(device)
        self.info["parameters"] = sum(p.numel() for p in self.net.parameters())
        self.info["autocast_dtype"] = self.autocast_dtype

    def _build_flux(self, spec: dict, groups: int, device: torch.device) -> None:
        from torchrl_tmpo.modules import DiffusersVelocity, latent_image_ids, pack_latents

        flux = flux_transformer(spec)
        config = spec["transformer"]
        tokens = spec["prompt_tokens"]
        self.cond = TensorDict({"prompt_embeds": torch.randn(groups, tokens, config["joint_attention_dim"]),
                                "pooled_prompt_embeds": torch.randn(groups, config["pooled_projection_dim"])},
                               [groups]).to(device)
        height, width = spec["latent"][1:]
        text_ids = torch.zeros(tokens, 3, device=device)
        image_ids = latent_image_ids(height, width, device, torch.float32)

        def inputs(rows, t, cond) -> dict:
            """What the transformer reads, prepared outside the timed call."""
            return {"hidden_states": pack_latents(rows), "timestep": t,
                    "pooled_projections": cond["pooled_prompt_embeds"], "encoder_hidden_states": cond["prompt_embeds"],
                    "txt_ids": text_ids, "img_ids": image_ids, "return_dict": False}

        self.net, self.event_shape, self.bare = DiffusersVelocity(flux), tuple(spec["latent"]), (flux, inputs)
        self.info = {"class": type(flux).__name__, "in_channels": flux.config.in_channels,
                     "latent": list(spec["latent"]), "prompt_tokens": tokens,
                     "image_tokens": (height // 2) * (width // 2), **config,
                     "width": config["attention_head_dim"] * config["num_attention_heads"]}


def make_models(names: list[str], s: dict, device: torch.device, dtype: str) -> dict[str, Model]:
    """name -> :class:`Model` for the names whose dependencies are installed (Flux needs diffusers)."""
    models = {}
    for name in names:
        try:
            models[name] = Model(name, s["models"][name], s["tree"]["groups"], device, dtype)
        except ImportError:  # the diffusers extra is optional
            continue
    return models


def per_branch_expand(sampler: FlowSampler, cond, t: dict, generator: torch.Generator) -> list[torch.Tensor]:
    """The secondary baseline: every node of every tree advanced by its own batch-1 ``sampler.step``."""
    leaves = []
    for g in range(t["groups"]):
        group_cond = None if cond is None else cond[g : g + 1]
        frontier = [torch.randn((1, *sampler.event_shape), generator=generator, device=generator.device)]
        for k in range(t["num_steps"]):
            branching = k in t["branch_levels"]
            children = t["branch_factor"] if branching else 1
            frontier = [child for node in frontier
                        for child in sampler.step(node, k, group_cond, num_children=children, stochastic=branching,
                                                  generator=generator)[0].split(1)]
        leaves.extend(frontier)
    return leaves


def bare_model_call(sampler: FlowSampler, model: Model, t: dict) -> Callable[[], None]:
    """The network alone on the tree's batch shapes (frontier of b^(levels before k) nodes per group)."""
    groups, inputs, device, cond, bare = t["groups"], [], sampler.times.device, model.cond, model.bare
    for k in range(t["num_steps"]):
        nodes = t["branch_factor"] ** sum(level < k for level in t["branch_levels"])
        rows = torch.randn((groups * nodes, *sampler.event_shape), device=device)
        batch_cond = None if cond is None else cond[torch.arange(groups, device=device).repeat_interleave(nodes)]
        times = sampler.times[k].expand(rows.shape[0])
        inputs.append((rows, times, batch_cond) if bare is None else bare[1](rows, times, batch_cond))
    net = sampler.velocity_net if bare is None else bare[0]

    def run() -> None:
        for step in inputs:
            net(*step) if bare is None else net(**step)

    return run


def with_autocast(fn: Callable[[], object], device: torch.device, dtype: str) -> Callable[[], object]:
    """``fn`` under ``torchrl_tmpo.experiments.device.autocast(device, dtype)`` (float32: ``fn`` itself)."""
    if dtype == "float32":
        return fn

    def run() -> object:
        with autocast(device, dtype):
            return fn()

    return run


def make_sampler(model: Model, t: dict, device: torch.device) -> FlowSampler:
    return FlowSampler(model.net, FlowSDE(0.7), event_shape=model.event_shape, num_steps=t["num_steps"],
                       stochastic_steps=t["branch_levels"]).to(device)


def make_collector(sampler: FlowSampler, model: Model, t: dict) -> TreeCollector:
    reward = lambda x: -x.flatten(2).pow(2).mean(-1)
    return TreeCollector(sampler, model.cond, reward_fn=reward, branch_factor=t["branch_factor"],
                         scheduler=FixedScheduler(t["branch_levels"], t["num_steps"]), groups_per_batch=t["groups"],
                         seed=0)


def bench_model(model: Model, t: dict, args: argparse.Namespace) -> dict:
    """The two interleaved measurements (sampling, then scoring) of one model."""
    device, dtype, clock = args.device, model.autocast_dtype, device_clock(args.device)
    steps, b, levels, groups = t["num_steps"], t["branch_factor"], t["branch_levels"], t["groups"]
    sampler = make_sampler(model, t, device)
    collector = make_collector(sampler, model, t)
    cond = model.cond
    group_size = b ** len(levels)
    repeated = None if cond is None else cond[torch.arange(groups, device=device).repeat_interleave(group_size)]
    generator = torch.Generator(device=device).manual_seed(1)
    candidates = {"tree": lambda: collector.expand(cond, levels, num_groups=groups),
                  "independent": lambda: sampler.sample(repeated, batch_size=groups * group_size, generator=generator),
                  "per_branch_batch1": lambda: per_branch_expand(sampler, cond, t, generator),
                  "bare_model": bare_model_call(sampler, model, t)}
    with torch.no_grad():
        sampling = measure(
            {name: with_autocast(fn, device, dtype) for name, fn in candidates.items()},
            args.rounds, warmup=args.warmup, clock=clock,
            ratios={"speedup_tree_over_independent": ("independent", "tree"),
                    "collector_over_bare_model": ("tree", "bare_model"),
                    "speedup_tree_over_per_branch_batch1": ("per_branch_batch1", "tree")})

    with torch.no_grad(), autocast(device, dtype):
        tree = collector.expand(cond, levels, num_groups=groups)
    path = tree["trajectories", "path_index"]
    per_leaf = independent_groups(tree["transitions"][torch.arange(groups, device=device).view(groups, 1, 1), path],
                                  tree["trajectories", "episode_reward"])
    loss = TrajectoryMatchingLoss(sampler, beta=1.0)

    def score(td) -> Callable[[], None]:
        def run() -> None:
            sampler.zero_grad()
            with autocast(device, dtype):  # the forward only: backward runs each op in its forward's dtype
                value = loss(td)["loss_tm"]
            value.backward()
        return run

    scoring = measure({"unique_transitions": score(tree), "one_copy_per_leaf": score(per_leaf)},
                      args.rounds, warmup=args.warmup, clock=clock,
                      ratios={"speedup_unique_over_per_leaf_scoring": ("one_copy_per_leaf", "unique_transitions")})
    return {"model": model.info, "event_shape": list(model.event_shape),
            "nfe": {"tree_nfe_per_tree": tree_nfe(steps, levels, b), "tree_total": tree_nfe(steps, levels, b) * groups,
                    "independent_per_group": group_size * steps, "independent_total": group_size * steps * groups},
            "transitions_per_group": {"unique": tree["transitions"].batch_size[-1], "per_leaf": group_size * len(levels)},
            "seconds_per_call": {**sampling["seconds_per_call"],
                                 **{f"score_{key}": value for key, value in scoring["seconds_per_call"].items()}},
            "calls_per_sample": {**sampling["calls_per_sample"],
                                 **{f"score_{key}": value for key, value in scoring["calls_per_sample"].items()}},
            "ratios": {**sampling["ratios"], **scoring["ratios"]}}


def one_tree(model: Model, t: dict, args: argparse.Namespace) -> dict:
    """Times one tree of one group, once (after one batch-1 model call that builds what is built lazily)."""
    device, dtype = args.device, model.autocast_dtype
    sampler = make_sampler(model, t, device)
    collector = make_collector(sampler, model, t)
    cond = None if model.cond is None else model.cond[:1]
    levels = t["branch_levels"]
    with torch.no_grad(), autocast(device, dtype):
        sampler.step(torch.randn((1, *model.event_shape), device=device), 0, cond)
        synchronize(device)
        start = time.perf_counter()
        collector.expand(cond, levels, num_groups=1)
        synchronize(device)
        seconds = time.perf_counter() - start
    return {"model": model.info, "nfe_per_tree": tree_nfe(t["num_steps"], levels, t["branch_factor"]),
            "seconds_one_tree": float(f"{seconds:.4g}")}


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_arguments(parser)
    add_device_arguments(parser, dtype=True)
    parser.add_argument("--config", nargs="+", choices=list(CONFIGS), default=None,
                        help="the models to measure (default: tiny on the CPU, tiny flux_size on CUDA)")
    parser.add_argument("--one-tree", action="store_true",
                        help="no rounds: build each model and time one tree of one group, once")
    return parser


def main() -> None:
    args = make_parser().parse_args()
    pin_threads(args.threads)
    if args.config is None:
        args.config = ["tiny", "flux_size"] if args.device.type == "cuda" else ["tiny"]
    names = [name for config in dict.fromkeys(args.config) for name in CONFIGS[config]]
    s = {"tree": SMOKE_TREE if args.smoke else TREE,
         "models": {name: (SMOKE_MODELS if args.smoke else MODELS)[name] for name in names}}
    report = {"benchmark": "bench_tree", "machine": machine(args), "config": args.config, "settings": s}
    models = make_models(names, s, args.device, args.dtype)
    missing = [name for name in names if name not in models]
    if args.one_tree:
        report["one_tree"] = {name: one_tree(model, s["tree"], args) for name, model in models.items()}
        report["not_measured"] = {name: "diffusers is not installed" for name in missing}
        emit(report, args.out)
        return
    for name, model in models.items():
        report[name] = bench_model(model, s["tree"], args)
    report["targets"] = {}
    for name in names:
        if name == "mlp":
            continue
        if name in models:
            ratios = report[name]["ratios"]
            report["targets"].update({f"{name}.{key}": target(ratios[key], op, value)
                                      for key, (op, value) in FLUX_TARGETS.items()})
        else:
            report["targets"][name] = "not measured: diffusers is not installed (pip install 'torchrl-tmpo[diffusers]')"
    report["targets_met"] = {key: value["met"] for key, value in report["targets"].items() if isinstance(value, dict)}
    emit(report, args.out)


if __name__ == "__main__":
    main()
