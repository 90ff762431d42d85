"""Tree collection + trajectory matching on the five-mode toy: coarse-to-fine vs random window.

The 2-D flow policy of ``five_modes_flow.py`` (MLP velocity net, flow-matching BC on a broad
Gaussian) is post-trained with ``TrajectoryMatchingLoss`` on groups collected by
``TreeCollector`` (b = 3, 3 branch levels, K = 27 leaves per tree), once with the paper's
progress-conditioned ``CoarseToFineScheduler`` and once with TreeGRPO's
``RandomWindowScheduler``, from the same start and budget.

    python examples/tree_toy.py --out runs/tree_toy
    python examples/tree_toy.py --out runs/tree_toy_bf16 --device cuda --dtype bfloat16 --logger tensorboard

Writes ``metrics.json``, ``branch_levels.png`` (where branches were placed over training)
and ``curves.png`` to ``--out``, the curves (``--logger``: TorchRL's CSV logs by default, or
TensorBoard, W&B or MLflow, offline; per update ``<scheduler>/seed<seed>/reward`` (the batch's
mean leaf reward), ``loss`` and ``nfe``, per evaluation ``eval_reward`` and ``eval_mode_entropy``),
and ``checkpoint.pt`` every ``--checkpoint-every`` iterations: ``--resume`` continues a killed
run where it stopped. ``--device`` places the velocity network, the sampler and the batches (the
tree's noise is drawn on the CPU, so a seed gives the same noise on every device); ``--dtype
bfloat16`` autocasts the velocity network only (the sampler's log-densities and the loss stay float32).
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from torchrl_tmpo import TrajectoryMatchingLoss  # noqa: E402
from torchrl_tmpo.collectors import CoarseToFineScheduler, RandomWindowScheduler, TreeCollector  # noqa: E402
from torchrl_tmpo.rewards import FivePeakReward  # noqa: E402
from torchrl_tmpo.metrics import mode_mass, normalized_entropy  # noqa: E402
from torchrl_tmpo.modules import FlowSampler, FlowSDE, MLPVelocity  # noqa: E402
from torchrl_tmpo.objectives import fit_flow_matching  # noqa: E402
from torchrl_tmpo.metrics import modes_kept  # noqa: E402
from torchrl_tmpo.experiments import ExperimentCheckpoint, add_script_arguments, save_figure  # noqa: E402
from torchrl_tmpo.experiments import add_device_arguments, add_logger_argument, make_logger  # noqa: E402
from torchrl_tmpo.experiments import script_config, write_json  # noqa: E402
from torchrl_tmpo.experiments.device import AutocastModule, autocast_dtype, seeded_generator, to_device  # noqa: E402
from torchrl_tmpo.trainers import train_step  # noqa: E402

MODE_RADIUS = 0.35


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_script_arguments(parser, out=Path("runs/tree_toy"), iterations=150,
                         trees=(4, "contexts (trees) per iteration"), steps=10, branch_factor=3, levels=3, beta=1.0,
                         lr=1e-3, pretrain_updates=1500, eval_every=25, eval_samples=2000, seed=0)
    add_device_arguments(parser, dtype=True)
    add_logger_argument(parser)
    ExperimentCheckpoint.add_arguments(parser, every=25)
    return parser.parse_args()


def schedulers(args) -> dict:
    return {
        "coarse_to_fine": CoarseToFineScheduler(args.steps, args.levels, seed=args.seed),
        "random_window": RandomWindowScheduler(args.steps, args.levels, success=0.3, seed=args.seed),
    }


@torch.no_grad()
def evaluate(sampler: FlowSampler, reward: FivePeakReward, args) -> dict:
    samples, _ = sampler.sample(batch_size=args.eval_samples, generator=seeded_generator(args.seed + 9, args.device))
    mass = mode_mass(reward.mode_of(samples, MODE_RADIUS), reward.num_modes)
    return {"mode_mass": mass.tolist(), "mode_entropy": normalized_entropy(mass).item(),
            "reward": reward(samples).mean().item()}


def velocity_net(net: MLPVelocity, args) -> torch.nn.Module:
    """A copy of ``net`` on ``--device``, under ``--dtype``'s autocast (float32: the copy itself)."""
    net = copy.deepcopy(net).to(args.device)
    return net if autocast_dtype(args.dtype) is None else AutocastModule(net, args.dtype)


def train(name: str, scheduler, net: MLPVelocity, reward: FivePeakReward, args, logger,
          checkpoint: ExperimentCheckpoint) -> dict:
    torch.manual_seed(args.seed)
    sampler = FlowSampler(velocity_net(net, args), FlowSDE(0.7), event_shape=(2,), num_steps=args.steps)
    sampler.to(args.device)
    collector = TreeCollector(sampler, None, reward_fn=reward, branch_factor=args.branch_factor, scheduler=scheduler,
                              groups_per_batch=args.trees, total_groups=args.iterations * args.trees,
                              generator=torch.Generator().manual_seed(args.seed + 1))
    loss = TrajectoryMatchingLoss(sampler, beta=args.beta)
    optimizer = torch.optim.Adam(loss.parameters(), lr=args.lr)
    history = {"iteration": [], "branch_levels": [], "nfe": [], "eval_iteration": [], "mode_mass": [],
               "mode_entropy": [], "reward": []}
    start = 0
    if (saved := checkpoint.progress(name)) is not None:
        state, start = saved["state"], saved["iteration"]
        loss.load_state_dict(state["loss"]), optimizer.load_state_dict(state["optimizer"])
        collector.load_state_dict(state["collector"])  # generator, scheduler and iteration counter
        history = state["history"]
        checkpoint.restore_random_state(name)
    progress = tqdm(collector, total=args.iterations, initial=start, desc=name, leave=False, disable=None)
    for iteration, groups in enumerate(progress, start):
        run = f"{name}/seed{args.seed}"
        if iteration % args.eval_every == 0:
            result = evaluate(sampler, reward, args)
            history["eval_iteration"].append(iteration)
            for key, value in result.items():
                history[key].append(value)
            logger.log_scalar(f"{run}/eval_reward", result["reward"], step=iteration)
            logger.log_scalar(f"{run}/eval_mode_entropy", result["mode_entropy"], step=iteration)
        groups = to_device(groups, args.device)
        history["iteration"].append(iteration)
        history["branch_levels"].append(groups["branch_levels"][0].tolist())
        history["nfe"].append(int(groups["nfe"].sum()))
        out = train_step(loss, optimizer, groups)
        for key, value in (("reward", groups["trajectories", "episode_reward"].mean().item()),
                           ("loss", out["loss"].item()), ("nfe", history["nfe"][-1])):
            logger.log_scalar(f"{run}/{key}", value, step=iteration)
        checkpoint.save_progress(name, iteration + 1, {"loss": loss.state_dict(), "optimizer": optimizer.state_dict(),
                                                       "collector": collector.state_dict(), "history": history})
    final = evaluate(sampler, reward, args)
    for key, value in final.items():
        history[key].append(value)
    history["eval_iteration"].append(args.iterations)
    independent_nfe = args.trees * args.branch_factor**args.levels * args.steps
    return {**final, "modes_kept": modes_kept(final["mode_mass"]),
            "mean_nfe_per_iteration": sum(history["nfe"]) / len(history["nfe"]),
            "independent_nfe_per_iteration": independent_nfe, "history": history}


def plot(results: dict, args) -> None:
    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 3.5), sharey=True)
    for ax, (name, result) in zip(axes, results.items()):
        history = result["history"]
        for iteration, levels in zip(history["iteration"], history["branch_levels"]):
            ax.scatter([iteration] * len(levels), levels, s=4, c="C0")
        ax.set(title=f"{name}: branch levels", xlabel="iteration", ylabel="denoising step (0 = noise)")
    save_figure(fig, args.out / "branch_levels.png", dpi=110)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for name, result in results.items():
        history = result["history"]
        axes[0].plot(history["eval_iteration"], history["reward"], label=name)
        axes[1].plot(history["eval_iteration"], history["mode_entropy"], label=name)
    axes[0].set(xlabel="iteration", ylabel="mean reward")
    axes[1].set(xlabel="iteration", ylabel="normalized mode entropy")
    axes[0].legend()
    save_figure(fig, args.out / "curves.png", dpi=110)


def main() -> None:
    args = parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    reward = FivePeakReward.ring()
    logger = make_logger(args, args.out, "tree_toy")
    checkpoint = ExperimentCheckpoint.from_args(args, args.out, logger)

    def pretrain() -> dict:
        torch.manual_seed(args.seed)
        net = MLPVelocity(event_dim=2, hidden=128).to(args.device)
        # The data is drawn on the CPU (the same points on every device) and fitted on --device.
        fit_flow_matching(net, lambda n: to_device(0.8 * torch.randn(n, 2), args.device),
                          updates=args.pretrain_updates, progress=True)
        return net.state_dict()

    net = MLPVelocity(event_dim=2, hidden=128)
    net.load_state_dict(checkpoint.cache("pretrained", pretrain))
    results = {}
    for name, scheduler in schedulers(args).items():
        if (result := checkpoint.finished(name)) is None:
            result = train(name, scheduler, net, reward, args, logger, checkpoint)
            checkpoint.finish(name, result)
        results[name] = result
    plot(results, args)
    write_json(args.out / "metrics.json", {"config": script_config(args), **results})
    logger.shutdown()
    print(f"tree toy: {args.trees} trees x {args.branch_factor}^{args.levels} leaves, {args.iterations} iterations")
    for name, result in results.items():
        print(f"  {name:<15} mode mass {[round(m, 3) for m in result['mode_mass']]}  kept {result['modes_kept']}/5  "
              f"entropy {result['mode_entropy']:.2f}  reward {result['reward']:.3f}  "
              f"NFE/iter {result['mean_nfe_per_iteration']:.0f} (independent: {result['independent_nfe_per_iteration']})")
    print(f"  wrote {args.out}/metrics.json, branch_levels.png, curves.png")


if __name__ == "__main__":
    main()
