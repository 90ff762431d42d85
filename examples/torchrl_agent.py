"""An existing TorchRL agent post-trained with trajectory matching, Flow-GRPO and PPO: same checkpoint, same env steps.

A standard TorchRL continuous-control agent (``ProbabilisticActor`` over an MLP +
``NormalParamExtractor`` + ``TanhNormal``, a ``ValueOperator`` critic) on MuJoCo
``HalfCheetah-v5`` (episodes of ``--max-steps`` steps; HalfCheetah never terminates early,
so every loss gets exactly the same env steps), written like a TorchRL sota-implementations
script:

1. pre-training, the usual way: ``ClipPPOLoss`` with GAE on TorchRL's ``Collector`` (observations
   normalized by an ``ObservationNorm`` whose statistics come from random-action rollouts);
2. post-training from that SAME checkpoint (actor, critic, normalization), once per loss:

   * ``matching``: ``TrajectoryMatchingLoss.recommended(DistributionActor(actor),
     DistributionActor(frozen copy), beta=--beta)`` (the target anchored at the pre-trained
     policy on raw returns);
   * ``flow_grpo``: ``FlowGRPOLoss(DistributionActor(actor))``;
   * ``ppo``: ``ClipPPOLoss(actor, critic)`` with GAE (continuing the pre-training recipe).

   The two grouped losses collect through ``GroupedCollector`` (G groups of K episodes, each
   group from one shared reset); PPO through TorchRL's ``Collector`` with the same G x K envs
   and ``frames_per_batch = G x K x T`` (G x K episodes from seeded resets). Everything else is
   shared: the batch size, the optimizer (Adam, ``--lr``), ``--epochs`` passes of
   ``--minibatches`` minibatches over each batch (groups for the grouped losses, frames for
   PPO), gradient clipping, the evaluation.

``--beta`` is on the reward's own scale. The library's ``RECOMMENDED_BETA`` (1.0) was chosen for
WallDetour's 0-1 rewards; HalfCheetah's returns over T = 200 steps differ by tens within a
group, so ``exp(R)`` puts all of the target's mass on the best episode of each group. The
shared ``--epochs`` x ``--minibatches`` steps per batch (PPO's habit) also differ from the
one step per batch ``recommended`` was tuned with; the loss is what varies here. The default 0.1
(``beta x`` the within-group spread of order 1) was chosen on the tuning seed 100
(``--first-seed 100 --seeds 1 --iterations 30 --losses matching``; the reported seeds are 0-2)
over 0.03, whose training return stayed flat (256 -> ~280, against ~330 for 0.1); larger
values were not run to the end (the CPU was shared).

    python examples/torchrl_agent.py --out runs/torchrl_agent            # 3 seeds x 3 losses, ~30 min on 2 cores
    python examples/torchrl_agent.py --quick --out runs/torchrl_agent_quick

Writes ``metrics.json`` (per loss: return before / after post-training with the stochastic
policy and with its mode, mean and spread over seeds and per seed; seconds per iteration;
env steps), ``return_curves.png`` (training-batch return per loss, mean and spread over
seeds, and the pre-training curve), TorchRL CSV logs and ``checkpoint.pt`` (every
``--checkpoint-every`` iterations; ``--resume`` continues a killed run).
"""

from __future__ import annotations

import argparse
import copy
import functools
import time
from pathlib import Path

import gymnasium
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tensordict.nn import NormalParamExtractor, TensorDictModule  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.envs import Compose, DoubleToFloat, ExplorationType, ObservationNorm, TransformedEnv  # noqa: E402
from torchrl.envs.utils import set_exploration_type  # noqa: E402
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator  # noqa: E402
from torchrl.objectives import ClipPPOLoss  # noqa: E402
from torchrl.objectives.value import GAE  # noqa: E402
from torchrl.record.loggers.csv import CSVLogger  # noqa: E402
from tqdm import tqdm  # noqa: E402

from torchrl_tmpo import FlowGRPOLoss, TrajectoryBalanceLoss, TrajectoryMatchingLoss  # noqa: E402
from torchrl_tmpo.objectives import DEFAULT_KL_BUDGET, DEFAULT_TRUST_REGION  # noqa: E402
from torchrl_tmpo.collectors import GroupedCollector  # noqa: E402
from torchrl_tmpo.envs import GymnasiumGroupEnv  # noqa: E402
from torchrl_tmpo.modules import DistributionActor  # noqa: E402
from torchrl_tmpo.experiments import ExperimentCheckpoint, add_script_arguments, save_figure  # noqa: E402
from torchrl_tmpo.experiments import script_config, seed_statistics, write_json  # noqa: E402
from torchrl_tmpo.trainers import total_loss  # noqa: E402

LOSSES = ("matching", "matching_budget", "matching_budget_trust_region", "trajectory_balance", "flow_grpo",
          "flow_grpo_adaptive_kl", "ppo")
DEFAULT_LOSSES = ("matching", "flow_grpo", "ppo")
# the losses that read trajectory groups
GROUPED = ("matching", "matching_budget", "matching_budget_trust_region", "trajectory_balance", "flow_grpo",
           "flow_grpo_adaptive_kl")
EVALUATION_SEED = 100_000  # evaluation resets: disjoint from every training reset


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/torchrl_agent"))
    parser.add_argument("--env", default="HalfCheetah-v5", help="a gymnasium MuJoCo task without early termination")
    parser.add_argument("--losses", nargs="+", choices=LOSSES, default=list(DEFAULT_LOSSES))
    parser.add_argument("--kl-budget", type=float, default=DEFAULT_KL_BUDGET,
                        help="nats: the matching / trajectory-balance target's distance to the pre-trained policy, and "
                             "the adaptive-KL baseline's target")
    parser.add_argument("--trust-region", type=float, default=DEFAULT_TRUST_REGION,
                        help="nats per transition: the bound on the KL to the collecting policy (masked above it)")
    parser.add_argument("--seeds", type=int, default=None,
                        help="how many seeds (--first-seed, --first-seed + 1, ...; default 3, 1 with --quick)")
    add_script_arguments(parser, first_seed=0, max_steps=(200, "T, the episode length"),
                         pretrain_iterations=(60, "PPO pre-training batches"),
                         pretrain_envs=(16, "envs of a pre-training batch (x T frames)"),
                         iterations=(60, "post-training batches, each G x K x T env steps"), groups=(8, "G"),
                         group_size=(8, "K, episodes per shared reset"), lr=3e-4,
                         epochs=(4, "passes over each post-training batch"),
                         minibatches=(4, "minibatches per pass (post-training)"), max_grad_norm=0.5,
                         beta=(0.1, "matching's inverse temperature on raw returns"),
                         eval_episodes=(64, "evaluation episodes (fixed resets)"))
    parser.add_argument("--quick", action="store_true", help="a smoke run: 1 seed, a few short iterations")
    ExperimentCheckpoint.add_arguments(parser, every=10)
    args = parser.parse_args()
    if args.seeds is None:
        args.seeds = 1 if args.quick else 3
    if args.quick:
        args.max_steps, args.pretrain_iterations, args.pretrain_envs = 40, 3, 8
        args.iterations, args.groups, args.group_size, args.eval_episodes = min(args.iterations, 4), 4, 4, 4
    return args


# ----------------------------------------------------------------------------- env and agent


def make_env(args, num_envs: int, observation_stats: dict | None = None, *, seed: int | None = None) -> TransformedEnv:
    """``num_envs`` MuJoCo envs as one TorchRL env, observations normalized (stats given, or fitted with ``seed``)."""
    base = GymnasiumGroupEnv(functools.partial(gymnasium.make, args.env, max_episode_steps=args.max_steps), num_envs)
    stats = observation_stats or {}
    norm = ObservationNorm(loc=stats.get("loc"), scale=stats.get("scale"), in_keys=["observation"],
                           standard_normal=True)
    env = TransformedEnv(base, Compose(DoubleToFloat(), norm))
    if observation_stats is None:  # random-action rollouts from seeded resets (the caller seeds torch)
        env.set_seed(seed)
        norm.init_stats(num_iter=args.max_steps, reduce_dim=(0, 1), cat_dim=1)
    return env


def make_agent(env) -> tuple[ProbabilisticActor, ValueOperator]:
    observations, actions = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    actor_net = torch.nn.Sequential(
        MLP(in_features=observations, out_features=2 * actions, num_cells=[64, 64], activation_class=torch.nn.Tanh),
        NormalParamExtractor(),
    )
    actor = ProbabilisticActor(TensorDictModule(actor_net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                               distribution_class=TanhNormal, return_log_prob=True)
    critic = ValueOperator(MLP(in_features=observations, out_features=1, num_cells=[64, 64],
                               activation_class=torch.nn.Tanh), in_keys=["observation"])
    return actor, critic


def make_ppo(actor, critic) -> tuple[ClipPPOLoss, GAE]:
    loss_fn = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_bonus=False, critic_coeff=0.5,
                          loss_critic_type="l2", normalize_advantage=True)
    return loss_fn, GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=False)


def make_loss(args, name: str, actor, critic):
    """The only thing that differs between post-training runs (and, for PPO, its advantage module)."""
    reference = DistributionActor(copy.deepcopy(actor))  # the pre-trained policy, frozen
    if name == "matching":
        return TrajectoryMatchingLoss.recommended(DistributionActor(actor), reference, beta=args.beta), None
    if name in ("matching_budget", "matching_budget_trust_region"):
        trust_region = args.trust_region if name == "matching_budget_trust_region" else None
        return TrajectoryMatchingLoss.recommended(DistributionActor(actor), reference, kl_budget=args.kl_budget,
                                                  trust_region=trust_region), None
    if name == "trajectory_balance":
        return TrajectoryBalanceLoss(DistributionActor(actor), reference, kl_budget=args.kl_budget), None
    if name == "flow_grpo":
        return FlowGRPOLoss(DistributionActor(actor)), None
    if name == "flow_grpo_adaptive_kl":
        return FlowGRPOLoss(DistributionActor(actor), reference_actor=reference, kl_target=args.kl_budget), None
    return make_ppo(actor, critic)


def make_collector(args, name: str, env, actor, seed: int, batches: int):
    envs = args.groups * args.group_size
    if name in GROUPED:
        return GroupedCollector(env, actor, groups_per_batch=args.groups, group_size=args.group_size,
                                max_steps=args.max_steps, total_groups=batches * args.groups, seed=seed)
    # G x K whole episodes per batch; each batch starts from seeded resets (set_seed before it).
    return Collector(env, actor, frames_per_batch=envs * args.max_steps, total_frames=batches * envs * args.max_steps,
                     reset_at_each_iter=True, auto_register_policy_transforms=False)


def batch_return(batch) -> tuple[float, int]:
    """Mean episode return of a collected batch and its env steps."""
    if "trajectories" in batch:
        trajectories = batch["trajectories"]
        return trajectories["episode_reward"].float().mean().item(), trajectories["env_steps"].sum().item()
    return batch["next", "reward"].sum(-2).mean().item(), batch.numel()  # [envs, T]: whole episodes


def update(loss_fn, advantage, optimizer, batch, *, epochs: int, minibatches: int, max_grad_norm: float):
    """``epochs`` passes of ``minibatches`` gradient steps (over groups, or over frames for PPO)."""
    if advantage is not None:
        with torch.no_grad():
            advantage(batch)
        batch = batch.reshape(-1)
    else:  # before the batch is split: what the minibatches compare against (reference, collecting policy)
        loss_fn.cache_batch(batch)
    parameters = list(loss_fn.parameters())
    for _ in range(epochs):
        for index in torch.randperm(batch.shape[0]).chunk(minibatches):
            losses = loss_fn(batch[index])
            optimizer.zero_grad()
            total_loss(losses).backward()
            torch.nn.utils.clip_grad_norm_(parameters, max_grad_norm)
            optimizer.step()
    if advantage is None:
        loss_fn.after_batch()  # once per collected batch (the adaptive KL coefficient)
    return losses


@torch.no_grad()
def evaluate(args, actor, observation_stats: dict, seed: int) -> dict:
    """Mean return of ``--eval-episodes`` episodes from fixed resets, sampling and with the mode."""
    env = make_env(args, args.eval_episodes, observation_stats)
    out = {}
    for mode, exploration in (("stochastic", ExplorationType.RANDOM), ("deterministic", ExplorationType.DETERMINISTIC)):
        env.set_seed(seed)
        with torch.random.fork_rng(), set_exploration_type(exploration):
            torch.manual_seed(seed)
            rollout = env.rollout(args.max_steps, actor, break_when_any_done=False)
        out[mode] = rollout["next", "reward"].sum(-2).mean().item()
    env.close()
    return out


# ----------------------------------------------------------------------------- pre-training and post-training


def pretrain(args, seed: int, logger: CSVLogger, checkpoint: ExperimentCheckpoint) -> dict:
    """A short ClipPPOLoss + GAE run (once per seed, then from the checkpoint)."""
    def fit() -> dict:
        torch.manual_seed(seed)
        envs = args.pretrain_envs
        env = make_env(args, envs, seed=1_000_000 + 10_000 * seed)
        observation_stats = {"loc": env.transform[-1].loc.clone(), "scale": env.transform[-1].scale.clone()}
        actor, critic = make_agent(env)
        loss_fn, advantage = make_ppo(actor, critic)
        optimizer = torch.optim.Adam(loss_fn.parameters(), lr=3e-4)
        collector = Collector(env, actor, frames_per_batch=envs * args.max_steps,
                              total_frames=args.pretrain_iterations * envs * args.max_steps, reset_at_each_iter=True,
                              auto_register_policy_transforms=False)
        curve = []
        collector.set_seed(2_000_000 + 10_000 * seed)
        progress = tqdm(collector, total=args.pretrain_iterations, desc=f"PPO pre-training seed {seed}", leave=False,
                        disable=None)
        for iteration, batch in enumerate(progress):
            update(loss_fn, advantage, optimizer, batch, epochs=10, minibatches=8, max_grad_norm=args.max_grad_norm)
            curve.append(batch_return(batch)[0])
            logger.log_scalar(f"pretrain/seed{seed}/return", curve[-1], step=iteration)
            collector.set_seed(2_000_000 + 10_000 * seed + (iteration + 1) * envs)
        collector.shutdown()
        return {"actor": actor.state_dict(), "critic": critic.state_dict(), "observation_stats": observation_stats,
                "curve": curve}

    return checkpoint.cache(f"pretrain/seed{seed}", fit)


def train(args, name: str, pretrained: dict, seed: int, logger: CSVLogger, checkpoint: ExperimentCheckpoint):
    run = f"{name}/seed{seed}"
    torch.manual_seed(seed)
    env = make_env(args, args.groups * args.group_size, pretrained["observation_stats"])
    actor, critic = make_agent(env)
    actor.load_state_dict(pretrained["actor"]), critic.load_state_dict(pretrained["critic"])
    loss_fn, advantage = make_loss(args, name, actor, critic)
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=args.lr)
    curve, start = [], 0
    if (saved := checkpoint.progress(run)) is not None:
        state, start, curve = saved["state"], saved["iteration"], saved["state"]["curve"]
        loss_fn.load_state_dict(state["loss"]), optimizer.load_state_dict(state["optimizer"])
    seed_base = 1000 * seed + 17  # the resets of batch i: seed_base + i * G (grouped) or + i * G x K (PPO)
    # A GroupedCollector restores its counters from its state; PPO's Collector runs the remaining batches.
    batches = args.iterations if name in GROUPED else args.iterations - start
    data = make_collector(args, name, env, actor, seed_base, batches)
    if saved is not None and name in GROUPED:
        data.load_state_dict(saved["state"]["collector"])
    checkpoint.restore_random_state(run)

    def seed_next_batch(iteration: int) -> None:
        if name not in GROUPED:
            data.set_seed(seed_base + iteration * args.groups * args.group_size)

    def progress_state() -> dict:  # built only on the iterations that save (see ExperimentCheckpoint.save_progress)
        saved = {"loss": loss_fn.state_dict(), "optimizer": optimizer.state_dict(), "curve": curve}
        if name in GROUPED:
            saved["collector"] = data.state_dict()
        return saved

    seed_next_batch(start)
    progress = tqdm(data, total=args.iterations, initial=start, desc=f"{name} seed {seed}", leave=False, disable=None)
    started = time.perf_counter()
    for iteration, batch in enumerate(progress, start):
        losses = update(loss_fn, advantage, optimizer, batch, epochs=args.epochs, minibatches=args.minibatches,
                        max_grad_norm=args.max_grad_norm)
        episode_return, env_steps = batch_return(batch)
        row = {"return": episode_return, "env_steps": env_steps, "loss": total_loss(losses).item(),
               "seconds": time.perf_counter() - started}
        curve.append(row)
        for key in ("return", "loss"):
            logger.log_scalar(f"{name}/seed{seed}/{key}", row[key], step=iteration)
        seed_next_batch(iteration + 1)
        checkpoint.save_progress(run, iteration + 1, progress_state)
        started = time.perf_counter()
    data.shutdown()
    return actor, curve


# ----------------------------------------------------------------------------- summary


stats = seed_statistics


def plot(args, results: dict, pretraining: list[list[float]]) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    steps = args.pretrain_envs * args.max_steps
    curves = torch.tensor(pretraining)
    x = torch.arange(1, curves.shape[1] + 1) * steps
    mean, spread = curves.mean(0), curves.std(0, unbiased=False)
    axes[0].plot(x, mean, color="black")
    axes[0].fill_between(x, mean - spread, mean + spread, color="black", alpha=0.2)
    axes[0].set_title("PPO pre-training"), axes[0].set_xlabel("env steps")
    axes[0].set_ylabel(f"return ({args.max_steps} steps)")
    steps = args.groups * args.group_size * args.max_steps
    for name, result in results.items():
        curves = torch.tensor([[row["return"] for row in run["curve"]] for run in result["runs"]])
        mean, spread = curves.mean(0), curves.std(0, unbiased=False)
        x = torch.arange(1, curves.shape[1] + 1) * steps
        axes[1].plot(x, mean, label=name)
        axes[1].fill_between(x, mean - spread, mean + spread, alpha=0.2)
    axes[1].set_title(f"post-training from the same checkpoint ({args.seeds} seed(s), mean ± std)")
    axes[1].set_xlabel("env steps"), axes[1].legend()
    save_figure(fig, args.out / "return_curves.png", dpi=120)


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)  # small networks: one thread is faster than two fighting over two cores (and the env)
    args.out.mkdir(parents=True, exist_ok=True)
    logger = CSVLogger(exp_name="torchrl_agent", log_dir=str(args.out))
    checkpoint = ExperimentCheckpoint.from_args(args, args.out, logger)
    started = time.perf_counter()  # this invocation's wall time (a resumed run counts from its restart)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    before, pretraining = [], []
    results = {name: {"runs": []} for name in args.losses}
    for seed in seeds:
        pretrained = pretrain(args, seed, logger, checkpoint)
        pretraining.append(pretrained["curve"])
        if (evaluation := checkpoint.finished(f"pretrained/seed{seed}")) is None:
            env = make_env(args, 1, pretrained["observation_stats"])
            actor, _ = make_agent(env)
            env.close()
            actor.load_state_dict(pretrained["actor"])
            evaluation = evaluate(args, actor, pretrained["observation_stats"], EVALUATION_SEED + seed)
            checkpoint.finish(f"pretrained/seed{seed}", evaluation)
        before.append(evaluation)
        for name in args.losses:
            if (run := checkpoint.finished(f"{name}/seed{seed}")) is None:
                actor, curve = train(args, name, pretrained, seed, logger, checkpoint)
                run = {"after": evaluate(args, actor, pretrained["observation_stats"], EVALUATION_SEED + seed),
                       "curve": curve}
                checkpoint.finish(f"{name}/seed{seed}", run)
            results[name]["runs"].append(run)
    plot(args, results, pretraining)
    losses = {}
    for name, result in results.items():
        losses[name] = {mode: {"before": stats([b[mode] for b in before]),
                               "after": stats([r["after"][mode] for r in result["runs"]]),
                               "gain": stats([r["after"][mode] - b[mode] for r, b in zip(result["runs"], before, strict=True)])}
                        for mode in ("stochastic", "deterministic")}
        losses[name]["seconds_per_iteration"] = stats([sum(row["seconds"] for row in r["curve"]) / len(r["curve"])
                                                       for r in result["runs"]])
        losses[name]["env_steps"] = [sum(row["env_steps"] for row in r["curve"]) for r in result["runs"]]
        losses[name]["curves"] = [[row["return"] for row in r["curve"]] for r in result["runs"]]
    metrics = {"config": script_config(args), "seeds": seeds, "seconds": time.perf_counter() - started,
               "pretrain_env_steps": args.pretrain_iterations * args.pretrain_envs * args.max_steps,
               "losses": losses}
    write_json(args.out / "metrics.json", metrics, indent=2)
    post_steps = args.iterations * args.groups * args.group_size * args.max_steps
    print(f"{args.env}, T = {args.max_steps}, {args.seeds} seed(s), {metrics['pretrain_env_steps']} PPO pre-training "
          f"env steps, then {post_steps} post-training env steps per loss; {metrics['seconds']:.0f} s")
    width = max(len(name) for name in losses)
    print(f"{'loss':{width}s} {'return before':>16s} {'return after':>16s} {'mode before':>16s} {'mode after':>16s} "
          f"{'s / iteration':>14s}")
    for name, summary in losses.items():
        cells = [f"{summary[mode][when]['mean']:8.1f} ± {summary[mode][when]['std']:5.1f}"
                 for mode in ("stochastic", "deterministic") for when in ("before", "after")]
        print(f"{name:{width}s} {cells[0]:>16s} {cells[1]:>16s} {cells[2]:>16s} {cells[3]:>16s} "
              f"{summary['seconds_per_iteration']['mean']:14.2f}")
    print(f"(mean ± std over seeds {seeds}; 'mode' is the deterministic policy) wrote {args.out / 'metrics.json'}")


if __name__ == "__main__":
    main()
