"""Five-peak toy: trajectory matching keeps modes, reward maximization collapses.

A one-step policy (a 1-D histogram density, its score one exact log-density) is
post-trained on a five-peak reward whose peak heights differ (1.0 ... 0.8), from
the same uniform start and budget, with ``TrajectoryMatchingLoss`` (Uni-TMPO) and
with ``FlowGRPOLoss`` (reward maximization). The matching result is compared with
the population fixed point of the standardized Boltzmann target,
``pi ∝ exp(beta R / sigma_pi)``.

    python examples/five_peaks.py --out runs/five_peaks
    python examples/five_peaks.py --out runs/five_peaks --resume   # continue a killed run
    python examples/five_peaks.py --out runs/five_peaks_tb --logger tensorboard --device cuda

Writes ``metrics.json``, ``densities.png``, ``mode_mass.png``, the curves (``--logger``: TorchRL's
CSV logs by default, or TensorBoard, W&B or MLflow, offline; ``<method>/expected_reward`` and
``<method>/mode_entropy`` at every evaluation, ``<method>/loss`` at every update) and
``checkpoint.pt`` (every ``--checkpoint-every`` updates) to ``--out``. ``--device`` places the
histogram policy, its noise and the batches (default: cuda when available); the exact mode masses
and expectations are read on the CPU.
"""

from __future__ import annotations

import argparse
import copy
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torchrl.record.loggers import Logger  # noqa: E402
from tqdm import tqdm  # noqa: E402

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss  # noqa: E402
from torchrl_tmpo.collectors import IndependentGroupCollector  # noqa: E402
from torchrl_tmpo.rewards import FivePeakReward  # noqa: E402
from torchrl_tmpo.metrics import normalized_entropy  # noqa: E402
from torchrl_tmpo.objectives.functional import standardized_target_fixed_point  # noqa: E402
from torchrl_tmpo.toys import HistogramPolicy  # noqa: E402
from torchrl_tmpo.metrics import modes_kept  # noqa: E402
from torchrl_tmpo.experiments import ExperimentCheckpoint, add_script_arguments, save_figure  # noqa: E402
from torchrl_tmpo.experiments import add_device_arguments, add_logger_argument, make_logger  # noqa: E402
from torchrl_tmpo.experiments import script_config, write_json  # noqa: E402
from torchrl_tmpo.experiments.device import same_device, seeded_generator  # noqa: E402
from torchrl_tmpo.trainers import train_step  # noqa: E402

METHODS = {"tmpo": TrajectoryMatchingLoss, "reward_max": FlowGRPOLoss}


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_script_arguments(parser, out=Path("runs/five_peaks"), steps=400, groups=16, group_size=16, beta=1.0,
                         clip_epsilon=0.2, lr=0.05, bins=200, mode_radius=0.15, eval_every=10, seed=0)
    add_device_arguments(parser)
    add_logger_argument(parser)
    ExperimentCheckpoint.add_arguments(parser, every=50)
    return parser.parse_args()


def on_cpu(policy: HistogramPolicy) -> HistogramPolicy:
    """The policy itself on the CPU, else a CPU copy: the exact masses and expectations are computed there."""
    return policy if same_device(policy.logits.device, "cpu") else copy.deepcopy(policy).cpu()


def mode_masses(policy: HistogramPolicy, reward: FivePeakReward, radius: float) -> list[float]:
    policy = on_cpu(policy)
    return [policy.interval_mass(c - radius, c + radius).item() for c in reward.centers.squeeze(-1).tolist()]


def train(name: str, args, reward: FivePeakReward, logger: Logger,
          checkpoint: ExperimentCheckpoint) -> tuple[HistogramPolicy, dict]:
    loss_cls = METHODS[name]
    kwargs = {"beta": args.beta} if name == "tmpo" else {"clip_epsilon": args.clip_epsilon}
    torch.manual_seed(args.seed)
    policy = HistogramPolicy(num_bins=args.bins).to(args.device)  # uniform start, shared by both methods
    loss = loss_cls(policy, **kwargs)
    optimizer = torch.optim.Adam(policy.parameters(), lr=args.lr)
    generator = seeded_generator(args.seed, args.device)  # the policy draws its noise on its device
    history = {"step": [], "mode_mass": [], "expected_reward": [], "mode_entropy": []}
    start = 0
    if (saved := checkpoint.progress(name)) is not None:
        state, start = saved["state"], saved["iteration"]
        policy.load_state_dict(state["policy"]), optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        history = state["history"]
        checkpoint.restore_random_state(name)
    # The collector draws from `generator` (saved above), so a resumed run continues its stream.
    batches = iter(IndependentGroupCollector(policy, reward, args.groups, args.group_size, generator=generator,
                                             total_groups=max(args.steps - start, 1) * args.groups))
    for step in tqdm(range(start, args.steps + 1), desc=name, leave=False, disable=None):
        if step % args.eval_every == 0 or step == args.steps:
            mass = mode_masses(policy, reward, args.mode_radius)
            history["step"].append(step)
            history["mode_mass"].append(mass)
            history["expected_reward"].append(on_cpu(policy).expectation(reward).item())
            history["mode_entropy"].append(normalized_entropy(torch.tensor(mass)).item())
            logger.log_scalar(f"{name}/expected_reward", history["expected_reward"][-1], step)
            logger.log_scalar(f"{name}/mode_entropy", history["mode_entropy"][-1], step)
        if step == args.steps:
            break
        out = train_step(loss, optimizer, next(batches))
        logger.log_scalar(f"{name}/loss", out["loss"].item(), step)
        checkpoint.save_progress(name, step + 1, {"policy": policy.state_dict(), "optimizer": optimizer.state_dict(),
                                                  "generator": generator.get_state(), "history": history})
    return policy, history


def plot(args, reward, policies, histories, target_density, grid) -> None:
    fig, axes = plt.subplots(len(policies), 1, figsize=(8, 2.6 * len(policies)), sharex=True)
    for ax, (name, policy) in zip(axes, policies.items()):
        centers, density = on_cpu(policy).density()
        top = max(density.max().item(), target_density.max().item())
        ax.fill_between(grid, reward(grid.unsqueeze(-1)) * top, color="0.88", label="reward (scaled)")
        ax.plot(grid, target_density, "k--", lw=1.2, label=f"target fixed point (beta={args.beta})")
        ax.step(centers, density, where="mid", lw=1.5, color="C0" if name == "tmpo" else "C3", label=name)
        ax.set(ylabel="density", title=name)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("x")
    save_figure(fig, args.out / "densities.png", dpi=120)

    fig, axes = plt.subplots(1, len(histories), figsize=(10, 3.5), sharey=True)
    for ax, (name, history) in zip(axes, histories.items()):
        mass = torch.tensor(history["mode_mass"])
        for mode in range(mass.shape[1]):
            ax.plot(history["step"], mass[:, mode], label=f"peak {mode} (h={reward.heights[mode]:.2f})")
        ax.set(title=name, xlabel="update", ylabel="mode mass")
    axes[0].legend(fontsize=7)
    save_figure(fig, args.out / "mode_mass.png", dpi=120)


def main() -> None:
    args = parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)
    reward = FivePeakReward.line()
    logger = make_logger(args, args.out, "five_peaks")
    checkpoint = ExperimentCheckpoint.from_args(args, args.out, logger)
    policies, histories = {}, {}
    for name in METHODS:
        if (finished := checkpoint.finished(name)) is None:
            policy, history = train(name, args, reward, logger, checkpoint)
            checkpoint.finish(name, {"policy": policy.state_dict(), "history": history})
        else:
            policy, history = HistogramPolicy(num_bins=args.bins), finished["history"]
            policy.load_state_dict(finished["policy"])
        policies[name], histories[name] = policy, history

    grid = torch.linspace(-1, 1, 4001)[:-1] + 1 / 4000
    weights, sigma = standardized_target_fixed_point(reward(grid.unsqueeze(-1)), args.beta)
    target_density = (weights / (2 / grid.numel())).float()
    target_mass = [
        weights[(grid - c).abs() <= args.mode_radius].sum().item() for c in reward.centers.squeeze(-1).tolist()
    ]
    plot(args, reward, policies, histories, target_density, grid)

    metrics = {
        "config": script_config(args),
        "peak_heights": reward.heights.tolist(),
        "target_fixed_point": {"mode_mass": target_mass, "sigma": sigma},
    }
    for name, history in histories.items():
        mass = history["mode_mass"][-1]
        metrics[name] = {
            "mode_mass": mass,
            "top_mode_mass": mass[0],
            "min_mode_mass": min(mass),
            "modes_kept": modes_kept(mass),
            "mode_entropy": history["mode_entropy"][-1],
            "expected_reward": history["expected_reward"][-1],
            "history": history,
        }
    write_json(args.out / "metrics.json", metrics, indent=2)
    logger.shutdown()

    print(f"five peaks, heights {[round(h, 2) for h in reward.heights.tolist()]}, {args.steps} updates")
    print(f"  target fixed point    mode mass {[round(m, 3) for m in target_mass]}")
    for name in METHODS:
        m = metrics[name]
        print(
            f"  {name:<12} mode mass {[round(v, 3) for v in m['mode_mass']]}  kept {m['modes_kept']}/5  "
            f"entropy {m['mode_entropy']:.2f}  E[R] {m['expected_reward']:.3f}"
        )
    print(f"  wrote {args.out}/metrics.json, densities.png, mode_mass.png")


if __name__ == "__main__":
    main()
