"""Five-mode toy with a 2-D flow policy (the paper's Fig. "Five-mode distribution matching").

A three-layer MLP velocity network is pre-trained by flow-matching BC on a broad
Gaussian, then post-trained on a five-peak reward (peaks on a circle, heights
1.0 ... 0.8) from the same start and budget with:

* ``tmpo``: ``TrajectoryMatchingLoss``, paper-faithful (Flow-SDE, beta=1, exact sum scores);
* ``tmpo_anchored``: the same loss with ``target="anchored"`` (q ∝ pi_ref exp(beta R~) / pi_old);
* ``tmpo_recommended``: ``TrajectoryMatchingLoss.recommended`` (anchored, raw rewards) at the beta
  ``examples/frontier.py`` chose for this toy on its tuning seeds;
* ``reward_max``: ``FlowGRPOLoss`` (group-standardized advantage, clipped ratio);
* ``reward_max_kl``: ``FlowGRPOLoss`` with its KL term to the starting policy, at the coefficient
  the frontier chose.

    python examples/five_modes_flow.py --out runs/five_modes            # the comparison
    python examples/five_modes_flow.py --sweep --out runs/five_modes_sweep
    python examples/five_modes_flow.py --settings '[{"loss": "reward_max", "kernel": "outcome_density"}]'

Writes ``metrics.json`` (``sweep.json`` with ``--sweep`` or ``--settings``), ``samples.png``,
``mode_mass.png`` and ``reward_vs_entropy.png`` to ``--out``, and ``checkpoint.pt`` every
``--checkpoint-every`` updates: ``--resume`` continues a killed run where it stopped.
"""

from __future__ import annotations

import argparse
import copy
import itertools
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss  # noqa: E402
from torchrl_tmpo.collectors import IndependentGroupCollector  # noqa: E402
from torchrl_tmpo.rewards import FivePeakReward  # noqa: E402
from torchrl_tmpo.metrics import MODE_KEPT_THRESHOLD, mode_mass, modes_kept, normalized_entropy  # noqa: E402
from torchrl_tmpo.modules import FlowNoise, FlowSampler, FlowSDE, MLPVelocity, NoiseHead  # noqa: E402
from torchrl_tmpo.modules import OutcomeDensityFlow  # noqa: E402
from torchrl_tmpo.objectives import fit_flow_matching  # noqa: E402
from torchrl_tmpo.objectives.functional import boltzmann_log_target  # noqa: E402
from torchrl_tmpo.objectives.trajectory_matching import RECOMMENDED_BETA  # noqa: E402
from torchrl_tmpo.experiments import ExperimentCheckpoint, add_script_arguments, save_figure  # noqa: E402
from torchrl_tmpo.experiments import script_config, write_json  # noqa: E402
from torchrl_tmpo.trainers import train_step  # noqa: E402

MODE_RADIUS = 0.35
# Chosen by examples/frontier.py on the tuning seeds 100-102 of this toy (docs/findings.md, section 7), both with
# 4 optimizer epochs per batch. On this toy no setting of either family kept the modes at reward-max's reward,
# so the rule picked collapsed settings (anchored beta 20; the KL family's highest reward, coefficient 0.1).
TOY_RECOMMENDED_BETA = 20.0
TOY_REWARD_MAX_KL_COEFF = 0.1
TOY_EPOCHS = 4
METHODS = {
    "tmpo": {"loss": "tmpo"},
    "tmpo_anchored": {"loss": "tmpo", "target": "anchored"},
    "tmpo_recommended": {"loss": "tmpo_recommended", "loss_kwargs": {"beta": TOY_RECOMMENDED_BETA},
                         "num_epochs": TOY_EPOCHS},
    "reward_max": {"loss": "reward_max"},
    "reward_max_kl": {"loss": "reward_max", "kl_to_ref_coeff": TOY_REWARD_MAX_KL_COEFF, "num_epochs": TOY_EPOCHS},
}


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_script_arguments(parser, out=Path("runs/five_modes"), updates=300, groups=8, group_size=16,
                         steps=(10, "denoising steps (all stochastic)"), beta=1.0, noise_level=(0.7, "Flow-SDE a"),
                         lr=(3e-3, "Adam learning rate (the frontier's; 1e-3 before 0.6)"), pretrain_updates=1500,
                         broad_std=(0.8, "std of the pre-training Gaussian"), eval_samples=4000, eval_every=25,
                         seed=0)
    parser.add_argument("--sweep", action="store_true", help="run the setting sweep instead")
    parser.add_argument("--settings", type=str, default=None,
                        help='run these settings instead, a JSON list such as \'[{"loss": "tmpo", '
                             '"target": "anchored", "kernel": "outcome_density"}]\'')
    ExperimentCheckpoint.add_arguments(parser, every=50)
    return parser.parse_args()


def pretrain(args) -> MLPVelocity:
    """Flow-matching BC on N(0, broad_std^2 I): the shared starting policy."""
    torch.manual_seed(args.seed)
    net = MLPVelocity(event_dim=2, hidden=128)
    fit_flow_matching(net, lambda n: args.broad_std * torch.randn(n, 2), updates=args.pretrain_updates,
                      progress=True)
    return net


def make_sampler(net: MLPVelocity, kernel: str, args, reduction: str):
    if kernel == "outcome_density":  # scored by the exact density of the final sample
        return OutcomeDensityFlow(copy.deepcopy(net), event_dim=2, num_steps=args.steps)
    if kernel == "flow_sde":
        transition = FlowSDE(args.noise_level)
    else:
        transition = FlowNoise(NoiseHead((2,), hidden=32), sigma_min=0.02, sigma_max=0.3)
    return FlowSampler(copy.deepcopy(net), transition, event_shape=(2,), num_steps=args.steps, reduction=reduction)


def make_loss(setting: dict, sampler: FlowSampler, args):
    reduction = setting.get("score_reduction", "sum")
    reference = copy.deepcopy(sampler)
    kl_to_ref_coeff = setting.get("kl_to_ref_coeff") or None
    kl_in_reward_coeff = setting.get("kl_in_reward_coeff")
    if setting["loss"] == "tmpo_recommended":
        return TrajectoryMatchingLoss.recommended(sampler, reference, score_reduction=reduction,
                                                  **setting.get("loss_kwargs", {}))
    if setting["loss"] == "reward_max":
        anchored = kl_to_ref_coeff is not None or kl_in_reward_coeff is not None
        return FlowGRPOLoss(sampler, clip_epsilon=0.2, score_reduction=reduction,
                            reference_actor=reference if anchored else None, kl_to_ref_coeff=kl_to_ref_coeff,
                            kl_in_reward_coeff=kl_in_reward_coeff)
    target = setting.get("target", "paper")
    use_reference = kl_to_ref_coeff is not None or target == "anchored"
    return TrajectoryMatchingLoss(
        sampler, beta=setting.get("beta", args.beta), score_reduction=reduction, target=target,
        standardize_rewards=setting.get("standardize", True),
        reference_actor=reference if use_reference else None, kl_to_ref_coeff=kl_to_ref_coeff,
    )


@torch.no_grad()
def evaluate(sampler: FlowSampler, reward: FivePeakReward, args, generator) -> dict:
    samples, _ = sampler.sample(batch_size=args.eval_samples, generator=generator)
    mass = mode_mass(reward.mode_of(samples, MODE_RADIUS), reward.num_modes)
    return {
        "mode_mass": mass.tolist(),
        "mode_entropy": normalized_entropy(mass).item(),
        "reward": reward(samples).mean().item(),
        "modes_kept": modes_kept(mass),
        "samples": samples[:600].tolist(),
    }


def post_train(setting: dict, net: MLPVelocity, reward: FivePeakReward, args, checkpoint: ExperimentCheckpoint,
               run: str) -> dict:
    torch.manual_seed(args.seed + 1)
    sampler = make_sampler(net, setting.get("kernel", "flow_sde"), args, setting.get("score_reduction", "sum"))
    loss = make_loss(setting, sampler, args)
    optimizer = torch.optim.Adam(loss.parameters(), lr=args.lr)
    generator = torch.Generator().manual_seed(args.seed + 2)
    eval_generator = torch.Generator().manual_seed(args.seed + 3)
    group_size = setting.get("group_size", args.group_size)
    num_groups = max(1, args.groups * args.group_size // group_size)  # same samples per update
    history = {"update": [], "mode_mass": [], "reward": [], "mode_entropy": []}
    snapshots, seconds, first_update = {}, 0.0, 0
    if (saved := checkpoint.progress(run)) is not None:
        state, first_update = saved["state"], saved["iteration"]
        loss.load_state_dict(state["loss"]), optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"]), eval_generator.set_state(state["eval_generator"])
        history, snapshots, seconds, result = state["history"], state["snapshots"], state["seconds"], state["result"]
        checkpoint.restore_random_state(run)
    # The collector draws from `generator` (saved with the run), so a resumed run continues its stream.
    batches = iter(IndependentGroupCollector(sampler, reward, num_groups, group_size, generator=generator,
                                             total_groups=max(args.updates - first_update, 1) * num_groups))
    start = time.perf_counter() - seconds
    for update in tqdm(range(first_update, args.updates + 1), desc=run, leave=False, disable=None):
        if update % args.eval_every == 0 or update == args.updates:
            result = evaluate(sampler, reward, args, eval_generator)
            history["update"].append(update)
            for key in ("mode_mass", "reward", "mode_entropy"):
                history[key].append(result[key])
            if update in (0, args.updates // 3, args.updates):
                snapshots[update] = result["samples"]
        if update == args.updates:
            break
        batch = next(batches)
        train_step(loss, optimizer, batch, num_epochs=setting.get("num_epochs", 1))
        checkpoint.save_progress(run, update + 1, {
            "loss": loss.state_dict(), "optimizer": optimizer.state_dict(), "generator": generator.get_state(),
            "eval_generator": eval_generator.get_state(), "history": history, "snapshots": snapshots,
            "seconds": time.perf_counter() - start, "result": result})
    final = {key: value for key, value in result.items() if key != "samples"}
    return {"setting": setting, **final, "seconds": time.perf_counter() - start,
            "history": history, "snapshots": snapshots}


def run_once(checkpoint: ExperimentCheckpoint, run: str, setting: dict, net, reward, args) -> dict:
    """``post_train`` unless the checkpoint holds the run's results already."""
    if (result := checkpoint.finished(run)) is None:
        result = post_train(setting, net, reward, args, checkpoint, run)
        checkpoint.finish(run, result)
    return dict(result)


def plot_comparison(results: dict, reward: FivePeakReward, out: Path) -> None:
    names = list(results)
    updates = sorted(results[names[0]]["snapshots"])
    fig, axes = plt.subplots(len(names), len(updates), figsize=(3 * len(updates), 3 * len(names)))
    for row, name in enumerate(names):
        for col, update in enumerate(updates):
            ax = axes[row][col]
            points = torch.tensor(results[name]["snapshots"][update])
            ax.scatter(reward.centers[:, 0], reward.centers[:, 1], s=400 * reward.heights, c="0.85")
            ax.scatter(points[:, 0], points[:, 1], s=2, alpha=0.5)
            ax.set(xlim=(-2, 2), ylim=(-2, 2), xticks=[], yticks=[], title=f"{name}, update {update}")
            ax.set_aspect("equal")
    save_figure(fig, out / "samples.png", dpi=100)

    fig, axes = plt.subplots(1, len(names), figsize=(4 * len(names), 3.2), sharey=True)
    for ax, name in zip(axes, names):
        history = results[name]["history"]
        mass = torch.tensor(history["mode_mass"])
        for mode in range(mass.shape[1]):
            ax.plot(history["update"], mass[:, mode], label=f"h={reward.heights[mode]:.2f}")
        ax.axhline(MODE_KEPT_THRESHOLD, color="k", lw=0.5, ls=":")
        ax.set(title=name, xlabel="update", ylabel="mode mass")
    axes[0].legend(fontsize=7)
    save_figure(fig, out / "mode_mass.png", dpi=100)


def plot_reward_vs_entropy(rows: list[dict], out: Path, label_key) -> None:
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for row in rows:
        kept = row["modes_kept"] == 5
        ax.scatter(row["mode_entropy"], row["reward"], marker="o" if kept else "x", s=30)
        ax.annotate(label_key(row), (row["mode_entropy"], row["reward"]), fontsize=5)
    ax.set(xlabel="normalized mode entropy", ylabel="mean reward",
           title=f"reward vs mode entropy (o: all 5 modes >= {MODE_KEPT_THRESHOLD})")
    save_figure(fig, out / "reward_vs_entropy.png", dpi=120)


def sweep_settings() -> list[dict]:
    settings = [{"loss": "reward_max", "kernel": kernel} for kernel in ("flow_sde", "flow_noise")]
    grid = itertools.product(("paper", "anchored"), (0.3, 1.0, 3.0), ("flow_sde", "flow_noise"),
                             ("sum", "mean"), (0.0, 1.0), (8, 32))
    for target, beta, kernel, reduction, kl_to_ref_coeff, group_size in grid:
        settings.append({"loss": "tmpo", "target": target, "beta": beta, "kernel": kernel,
                         "score_reduction": reduction, "kl_to_ref_coeff": kl_to_ref_coeff, "group_size": group_size})
    return settings


@torch.no_grad()
def predicted_fixed_point(setting: dict, reference_samples: dict, net: MLPVelocity, reward: FivePeakReward,
                          args) -> dict | None:
    """The population fixed point ``pi_ref exp(beta R)`` of an anchored raw-reward setting.

    Estimated by self-normalized importance weights ``softmax(beta R)`` over 20000 samples of the
    starting (reference) policy: the K -> infinity limit of the group-normalized target. For the
    KL-in-reward form the optimum is the same with ``beta = 1 / coefficient``. None for other settings.
    ``reference_samples`` caches the samples (and their rewards and modes) per kernel: every setting
    of a sweep is scored against the same draw.
    """
    if setting.get("kl_in_reward_coeff"):
        beta = 1.0 / setting["kl_in_reward_coeff"]
    elif setting.get("target") == "anchored" and not setting.get("standardize", True):
        beta = setting["beta"]
    elif setting["loss"] == "tmpo_recommended":
        beta = setting.get("loss_kwargs", {}).get("beta", RECOMMENDED_BETA)
    else:
        return None
    kernel = setting.get("kernel", "flow_sde")
    if kernel not in reference_samples:
        sampler = make_sampler(net, kernel, args, "sum")
        samples, _ = sampler.sample(batch_size=20_000, generator=torch.Generator().manual_seed(args.seed + 4))
        reference_samples[kernel] = (reward(samples), reward.mode_of(samples, MODE_RADIUS))
    rewards, modes = reference_samples[kernel]
    weights = boltzmann_log_target(rewards, beta, standardize=False).exp()
    mass = torch.stack([weights[modes == m].sum() for m in range(reward.num_modes)])
    return {"beta": beta, "mode_mass": mass.tolist(), "reward": (weights * rewards).sum().item(),
            "modes_kept": modes_kept(mass), "mode_entropy": normalized_entropy(mass).item()}


def describe(setting: dict) -> str:
    """A compact label of a setting."""
    return ",".join(f"{k}={v}" for k, v in setting.items() if k != "loss") or setting["loss"]


def main() -> None:
    args = parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    reward = FivePeakReward.ring()
    checkpoint = ExperimentCheckpoint.from_args(args, args.out)
    net = MLPVelocity(event_dim=2, hidden=128)
    net.load_state_dict(checkpoint.cache("pretrained", lambda: pretrain(args).state_dict()))
    config = script_config(args)
    if args.sweep or args.settings:
        settings = json.loads(args.settings) if args.settings else sweep_settings()
        rows, reference_samples = [], {}
        for index, setting in enumerate(settings):
            result = run_once(checkpoint, f"sweep {index}", setting, net, reward, args)
            result.pop("snapshots")
            result["predicted_fixed_point"] = predicted_fixed_point(setting, reference_samples, net, reward, args)
            rows.append(result)
            print(f"{setting['loss']:<10} {describe(setting):<90} kept {result['modes_kept']}  "
                  f"entropy {result['mode_entropy']:.2f}  reward {result['reward']:.3f}", flush=True)
        # "Within 10% of reward-max": against reward-max with the same kernel (the kernel's
        # noise sets how tightly samples sit on a peak, so rewards differ across kernels).
        best_reward_max = {r["setting"].get("kernel", "flow_sde"): r["reward"]
                           for r in rows if r["setting"]["loss"] == "reward_max"}
        for row in rows:
            reference = best_reward_max.get(row["setting"].get("kernel", "flow_sde"), float("nan"))
            row["keeps_modes_at_90pct_reward"] = row["modes_kept"] == 5 and row["reward"] >= 0.9 * reference
        write_json(args.out / "sweep.json", {"config": config, "rows": rows})
        plot_reward_vs_entropy(rows, args.out, lambda row: describe(row["setting"]))
        winners = [describe(r["setting"]) for r in rows if r["keeps_modes_at_90pct_reward"]]
        print(f"reward-max reward per kernel {best_reward_max}; settings keeping all 5 modes at >= 90% of it: "
              f"{len(winners)}")
        for winner in winners:
            print("  ", winner)
        return

    results = {name: run_once(checkpoint, name, setting, net, reward, args) for name, setting in METHODS.items()}
    plot_comparison(results, reward, args.out)
    plot_reward_vs_entropy(list(results.values()), args.out, lambda row: row["setting"].get("target", row["setting"]["loss"]))
    metrics = {"config": config, "peak_heights": reward.heights.tolist(), "mode_radius": MODE_RADIUS}
    for name, result in results.items():
        metrics[name] = {k: v for k, v in result.items() if k != "snapshots"}
    write_json(args.out / "metrics.json", metrics)
    print(f"five modes on a ring, heights {[round(h, 2) for h in reward.heights.tolist()]}, {args.updates} updates, "
          f"groups {args.groups} x {args.group_size}")
    for name, result in results.items():
        print(f"  {name:<14} mode mass {[round(m, 3) for m in result['mode_mass']]}  kept {result['modes_kept']}/5  "
              f"entropy {result['mode_entropy']:.2f}  reward {result['reward']:.3f}  ({result['seconds']:.0f} s)")
    print(f"  wrote {args.out}/metrics.json, samples.png, mode_mass.png, reward_vs_entropy.png")


if __name__ == "__main__":
    main()
