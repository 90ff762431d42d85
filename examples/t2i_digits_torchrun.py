"""T2I digits post-training in several processes: ``torchrun``, whole prompt groups per rank, the loss under DDP.

Each of the N ranks collects its own groups (every N-th digit prompt, its own noise stream from
``rank_seed(seed, rank)``), the loss runs under ``DistributedDataParallel`` (gradients averaged over
the ranks), and rank 0 writes the metrics, the logs, the checkpoint and the final policy::

    torchrun --nproc_per_node 2 examples/t2i_digits_torchrun.py --out runs/t2i_torchrun      # gloo on CPU
    torchrun --nproc_per_node 8 examples/t2i_digits_torchrun.py --device cuda --out runs/x    # nccl, one GPU per rank
    torchrun --nproc_per_node 2 examples/t2i_digits_torchrun.py --out runs/t2i_torchrun --resume
    torchrun --nproc_per_node 2 examples/t2i_digits_torchrun.py --fsdp --out runs/t2i_fsdp   # the transformer sharded
    python examples/t2i_digits_torchrun.py --simulate-ranks 2 --out runs/t2i_one_process      # the same, one process

``--simulate-ranks N`` runs the N ranks' collectors in one process and steps once on the union of their
batches: the one-process run over the same groups. With a loss that averages per group (a fixed
``beta``, ``kl_budget_scope="group"``, Flow-GRPO without ``kl_target``) and every group informative, it
gives the torchrun run's weights up to float summation order; ``kl_budget_scope="batch"`` (the default
of ``matching_kl_budget``) solves one temperature per rank instead of one for the union (see
:mod:`torchrl_tmpo.trainers.distributed`). A checkpoint written by one form resumes in the other
with the same N (also across ``--fsdp``: the checkpoint holds the unsharded weights and optimizer state).
``--fsdp`` shards every transformer block and the velocity network with FSDP2 (``fully_shard``) instead of
replicating them under DDP; the gradients are averaged the same way.

The base model is the digits' pre-trained flow (``pretrained_digit_velocity``, cached under ``--cache``:
rank 0 trains it at first use, the others wait for it). Default: 20 iterations of the benchmark's one
default (``matching_kl_budget``, a coarse-to-fine tree of K = 8 images per prompt); about 2 min with 2
CPU processes. Writes ``metrics.json`` (config, per-iteration reward and loss averaged over all
ranks, final task reward and feature diversity), ``curves.png``, the logs of ``--logger`` (TorchRL CSV by default; rank 0 only), ``checkpoint.pt`` and
the policy in ``OUT/policies/<method>_seed<seed>/``::

    policy = load_policy("runs/t2i_torchrun/policies/matching_kl_budget_seed0"); images, _ = policy.sample(torch.arange(10))
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402

from torchrl_tmpo.collectors import CoarseToFineScheduler, IndependentGroupCollector, TreeCollector  # noqa: E402
from torchrl_tmpo.experiments import add_script_arguments, method_loss, save_figure, script_config  # noqa: E402
from torchrl_tmpo.experiments import write_json  # noqa: E402
from torchrl_tmpo.experiments import add_logger_argument, make_logger  # noqa: E402
from torchrl_tmpo.experiments.device import add_device_arguments  # noqa: E402
from torchrl_tmpo.experiments.digit_base_model import pretrained_digit_velocity  # noqa: E402
from torchrl_tmpo.experiments.t2i_digits import DIGIT_POLICY_BUILDER, digit_diversity, digit_flow_policy  # noqa: E402
from torchrl_tmpo.experiments.t2i_digits import sample_digit_evaluation  # noqa: E402
from torchrl_tmpo.objectives import DEFAULT_KL_BUDGET  # noqa: E402
from torchrl_tmpo.rewards import DIGIT_NUM_CLASSES, DigitCorrectnessReward  # noqa: E402
from torchrl_tmpo.rewards import load_or_train_digit_classifier  # noqa: E402
from torchrl_tmpo.trainers import close_distributed, distributed_loss, gather_objects, init_distributed  # noqa: E402
from torchrl_tmpo.trainers import load_checkpoint, rank_seed, save_checkpoint, save_policy  # noqa: E402
from torchrl_tmpo.trainers import shard_contexts, train_step, unwrap_loss  # noqa: E402
from torchrl_tmpo.trainers.distributed import full_state_dict, load_full_state_dict, shard_transformer  # noqa: E402
from torchrl_tmpo.trainers.distributed import DistributedRun  # noqa: E402

METHODS = {  # name -> (collector, method setting)
    "matching_kl_budget": ("coarse_to_fine", {"loss": "tmpo_recommended", "kl_budget": DEFAULT_KL_BUDGET}),
    "matching_beta": ("coarse_to_fine", {"loss": "tmpo_recommended", "beta": 3.0}),
    "flow_grpo": ("independent", {"loss": "reward_max"}),
}


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/t2i_torchrun"))
    parser.add_argument("--cache", type=Path, default=None, help="folder of the base model and the classifier "
                                                                   "(default: OUT/cache)")
    parser.add_argument("--model", choices=["flux-tiny", "mlp"], default="flux-tiny")
    parser.add_argument("--method", choices=list(METHODS), default="matching_kl_budget")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    parser.add_argument("--fsdp", action="store_true",
                        help="shard the transformer over the ranks with FSDP2 (fully_shard) instead of DDP")
    parser.add_argument("--simulate-ranks", type=int, default=None, metavar="N",
                        help="one process that collects N ranks' groups and steps on their union")
    add_script_arguments(parser, seed=0, iterations=(20, "RL updates (one collected batch per rank each)"),
                         steps=(10, "denoising steps"), branch_factor=2,
                         levels=(3, "tree branch levels: K = branch_factor ** levels"),
                         noise_level=(0.7, "Flow-SDE a"), lr=3e-4, pretrain_updates=400, pretrain_batch=128,
                         eval_samples=(16, "evaluation samples per prompt"), checkpoint_every=5,
                         threads=(1, "torch threads per process"))
    add_device_arguments(parser)
    add_logger_argument(parser)
    parser.add_argument("--quick", action="store_true", help="a smoke run: 2 updates, short pre-training")
    args = parser.parse_args()
    if args.quick:
        args.iterations, args.pretrain_updates, args.eval_samples = 2, 30, 4
    if args.simulate_ranks is not None and args.simulate_ranks < 1:
        parser.error(f"--simulate-ranks must be >= 1, got {args.simulate_ranks}.")
    args.cache = args.cache if args.cache is not None else args.out / "cache"
    return args


def make_collector(args, policy, reward, run: DistributedRun, rank: int, world_size: int):
    """This rank's collector: its share of the ten prompts, its own noise stream, the run's tree levels."""
    prompts = shard_contexts(torch.arange(DIGIT_NUM_CLASSES), replace(run, rank=rank, world_size=world_size))
    generator = torch.Generator().manual_seed(rank_seed(args.seed, rank))
    total_groups = args.iterations * len(prompts)
    if METHODS[args.method][0] == "independent":
        collector = IndependentGroupCollector(policy, reward, group_size=args.branch_factor**args.levels,
                                              contexts=prompts, total_groups=total_groups, generator=generator)
    else:  # every rank branches at the same levels (the run's seed): their batches have one tree shape
        collector = TreeCollector(policy, prompts, reward_fn=reward, branch_factor=args.branch_factor,
                                  scheduler=CoarseToFineScheduler(args.steps, args.levels, seed=args.seed),
                                  total_groups=total_groups, generator=generator)
    return collector.set_keys(reward_context="label")


@torch.no_grad()
def evaluate(args, policy, correctness: DigitCorrectnessReward) -> dict:
    """``eval_samples`` images per prompt from a fixed noise: task reward, feature diversity, near-duplicates."""
    prompts, images, _ = sample_digit_evaluation(policy, args.eval_samples, args.seed, args.device)
    return {"task_reward": correctness.score(images, prompts).mean().item(),
            **digit_diversity(images, correctness, args.eval_samples)}


def loss_state(loss) -> dict:
    """The loss's own state (its controllers' buffers): the policy and its frozen reference are saved apart."""
    return {key: value for key, value in loss.state_dict().items()
            if not key.startswith(("actor_network.", "reference_actor."))}


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    run = init_distributed(args.device)
    if args.simulate_ranks is not None and run.distributed:
        raise SystemExit("--simulate-ranks runs in one process: launch it with python, not torchrun.")
    simulated = args.simulate_ranks or 1
    world_size = run.world_size * simulated
    try:  # before any work: the ten prompts must split evenly over the ranks
        shard_contexts(torch.arange(DIGIT_NUM_CLASSES), replace(run, world_size=world_size))
    except ValueError as error:
        raise SystemExit(f"{error}") from None
    args.out.mkdir(parents=True, exist_ok=True)
    if run.is_main:  # the base model and the classifier at first use; the other ranks wait, then read them
        pretrained_digit_velocity(args.cache, args.model, updates=args.pretrain_updates, batch_size=args.pretrain_batch)
        load_or_train_digit_classifier(args.cache)
    if run.distributed:
        dist.barrier()
    velocity = pretrained_digit_velocity(args.cache, args.model, updates=args.pretrain_updates,
                                         batch_size=args.pretrain_batch, progress=False)
    correctness = DigitCorrectnessReward(load_or_train_digit_classifier(args.cache), label_key="label",
                                         out_key="correctness")
    torch.manual_seed(args.seed)
    policy = digit_flow_policy(model=args.model, num_steps=args.steps, noise_level=args.noise_level,
                               velocity=copy.deepcopy(velocity)).to(run.device)
    reference = copy.deepcopy(policy).requires_grad_(False)  # a full copy on every rank, before any sharding
    collector_kind, setting = METHODS[args.method]
    if args.fsdp:  # FSDP2 averages the gradients itself: no DDP on top
        shard_transformer(policy.velocity_net, run)
        loss = method_loss(setting, policy, reference)
    else:
        loss = distributed_loss(method_loss(setting, policy, reference), run)
    optimizer = torch.optim.Adam(policy.parameters(), lr=args.lr)
    # This process's ranks: its own under torchrun, all N with --simulate-ranks.
    ranks = [run.rank] if run.distributed else list(range(simulated))
    collectors = {rank: make_collector(args, policy, correctness, run, rank, world_size) for rank in ranks}

    checkpoint_path, curve, start = args.out / "checkpoint.pt", [], 0
    if args.resume and checkpoint_path.exists():
        state = load_checkpoint(checkpoint_path)
        if state["world_size"] != world_size:
            raise SystemExit(f"{checkpoint_path} was written by {state['world_size']} ranks; this run has "
                             f"{world_size}: resume with the same --nproc_per_node / --simulate-ranks.")
        load_full_state_dict(policy, {"model": state["policy"], "optimizer": state["optimizer"]}, optimizer)
        unwrap_loss(loss).load_state_dict(state["loss_state"], strict=False)
        for rank, collector in collectors.items():
            collector.load_state_dict(state["collectors"][rank])
        curve, start = state["curve"], state["iteration"]
    logger = make_logger(args, args.out, "t2i_digits_torchrun") if run.is_main else None
    streams = {rank: iter(collector) for rank, collector in collectors.items()}
    started = time.perf_counter()
    for iteration in range(start, args.iterations):
        batch = torch.cat([next(streams[rank]) for rank in ranks], 0).to(run.device)
        out = train_step(loss, optimizer, batch)
        # The logged values are means over all ranks' groups (equal group counts per rank).
        row = torch.stack([batch["trajectories", "episode_reward"].mean(), out["loss"]]).detach()
        if run.distributed:
            dist.all_reduce(row)
            row /= run.world_size
        curve.append({"reward": row[0].item(), "loss": row[1].item()})
        if logger is not None:
            for key, value in curve[-1].items():
                logger.log_scalar(key, value, step=iteration)
        done = iteration + 1
        if done % args.checkpoint_every == 0 or done == args.iterations:
            states = gather_objects({rank: collectors[rank].state_dict() for rank in ranks}, run)
            full = full_state_dict(policy, optimizer)  # every rank takes part (FSDP gathers the shards)
            if run.is_main:
                save_checkpoint({"iteration": done, "world_size": world_size, "curve": curve,
                                 "policy": full["model"], "optimizer": full["optimizer"],
                                 "loss_state": loss_state(unwrap_loss(loss)),
                                 "collectors": {r: s for part in states for r, s in part.items()}}, checkpoint_path)
    seconds = time.perf_counter() - started
    # The trained weights as one process's module: rank 0 evaluates and saves it (no collective needed).
    trained_weights = full_state_dict(policy)["model"]
    if run.is_main:
        policy = digit_flow_policy(model=args.model, num_steps=args.steps, noise_level=args.noise_level)
        policy.load_state_dict(trained_weights)
        result = evaluate(args, policy.to(run.device), correctness)
        name = f"{args.method}_seed{args.seed}"
        save_policy(args.out / "policies" / name, policy.cpu(), builder=DIGIT_POLICY_BUILDER,
                    config={"model": args.model, "num_steps": args.steps, "noise_level": args.noise_level,
                            "lora_rank": None},
                    metadata={"method": args.method, "seed": args.seed, "world_size": world_size})
        config = {k: v for k, v in script_config(args).items() if k not in ("cache", "out")}
        write_json(args.out / "metrics.json", {
            "config": config, "world_size": world_size, "processes": run.world_size, "backend": run.backend,
            "sharding": "fsdp2" if args.fsdp and run.distributed else ("ddp" if run.distributed else None),
            "device": str(run.device), "setting": setting, "collector": collector_kind, "curve": curve,
            "seconds": seconds, "seconds_per_iteration": seconds / max(args.iterations - start, 1), **result})
        fig, axis = plt.subplots(figsize=(5, 3.5))
        axis.plot([row["reward"] for row in curve])
        axis.set(xlabel="iteration", ylabel="mean reward (all ranks)", title=f"{args.method}, {world_size} ranks")
        save_figure(fig, args.out / "curves.png")
        print(f"{args.method} on {world_size} rank(s) ({run.backend or 'one process'}, {run.device}): "
              f"task reward {result['task_reward']:.3f}, feature diversity {result['feature_diversity']:.3f}, "
              f"{seconds:.0f} s; wrote {args.out / 'metrics.json'}")
        print(json.dumps({"policy": str(args.out / "policies" / name)}))
    close_distributed(run)


if __name__ == "__main__":
    main()
