"""Dual-target placement: does RL post-training keep both placements of an SFT arm policy?

The paper's real-robot experiment in simulation. A robot arm must put a block on either of two
table goals; the LEFT one is closer to the block's start, so it earns slightly more under
``0.9 * success + 0.1 * efficiency``. An action-chunk flow policy (``ActionChunkPolicy``,
H = 8, H' = 4) is SFT-trained by flow-matching BC on an even mix of scripted state-based
pick-and-place demonstrations to each goal, then post-trained with the GroupedCollector
(G groups x K slots sharing a reset) under each method, same budget, same seeds, no target
labels:

* ``reward_max``: reward maximization (``FlowGRPOLoss``, Flow-SDE kernel);
* ``reward_max_kl``: the same with a KL to the frozen SFT policy (``kl_to_ref_coeff`` =
  ``REWARD_MAX_KL_COEFF``, ``REWARD_MAX_KL_EPOCHS`` epochs per batch: WallDetour's frontier choice);
* ``tmpo``: Uni-TMPO as in the paper (``TrajectoryMatchingLoss``, beta = 1, standardized rewards);
* ``tmpo_recommended``: ``TrajectoryMatchingLoss.recommended(policy, reference)``.

Each policy is then evaluated in distribution (ID) and with an obstacle on the LEFT goal
(zero adaptation). Which goal an episode reached is read from the recorded block position,
for evaluation and the training curves only.

    python examples/dual_target.py --sim fetch --out runs/dual_target_fetch          # default config
    python examples/dual_target.py --sim fetch --seeds 3 --out runs/dual_target_fetch_3seeds
    # three seeds as three processes (one collector process each), then one call that only aggregates them:
    for s in 0 1 2; do python examples/dual_target.py --first-seed $s --workers 1 --out runs/fetch_seed$s & done; wait
    python examples/dual_target.py --seeds 3 --workers 1 --out runs/fetch_3seeds \
        --merge-from runs/fetch_seed0 runs/fetch_seed1 runs/fetch_seed2
    python examples/dual_target.py --sim robosuite --out runs/dual_target_robosuite
    python examples/dual_target.py --sim fetch --quick --out runs/dual_target_quick

Writes ``metrics.json`` (per method: ``id_success``, ``left_share`` / ``right_share`` of the
successful ID episodes, ``target_entropy`` (normalized binary entropy of the shares),
``block_left_success``; mean, spread and per-seed values), ``target_choice.png``,
``paths.png`` (end-effector paths seen from above, ID and blocked, per method),
``training_curves.png``, TorchRL CSV logs and ``checkpoint.pt`` (every ``--checkpoint-every``
updates; ``--resume`` continues a killed run).
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torchrl.record.loggers.csv import CSVLogger  # noqa: E402

from torchrl_tmpo.collectors import GroupedCollector, MultiSyncGroupedCollector  # noqa: E402
from torchrl_tmpo.envs import dual_target_task  # noqa: E402
from torchrl_tmpo.metrics import route_coverage  # noqa: E402
from torchrl_tmpo.modules import ActionChunkPolicy, ChunkVelocity, FlowSampler, FlowSDE  # noqa: E402
from torchrl_tmpo.objectives import fit_flow_matching  # noqa: E402
from torchrl_tmpo.experiments import (  # noqa: E402
    ExperimentCheckpoint,
    method_loss,
    run_method_grid,
    script_config,
    seed_statistics,
    train_with_checkpoints,
    write_json,
)

# The setting examples/frontier.py chose for WallDetour on its tuning seeds (docs/findings.md, section 7):
# Flow-GRPO's KL term at coefficient 10 with 4 optimizer epochs per batch. Not re-tuned for this task.
REWARD_MAX_KL_COEFF = 10.0
REWARD_MAX_KL_EPOCHS = 4
METHODS = {
    "reward_max": {"loss": "reward_max"},
    "reward_max_kl": {"loss": "reward_max", "kl_to_ref_coeff": REWARD_MAX_KL_COEFF, "num_epochs": REWARD_MAX_KL_EPOCHS},
    "tmpo": {"loss": "tmpo", "beta": 1.0, "standardize": True},
    "tmpo_recommended": {"loss": "tmpo_recommended"},
}
DEFAULT_METHODS = list(METHODS)
# The setting keys this script reads itself; method_loss reads (and checks) the others.
SCRIPT_SETTING_KEYS = ("num_epochs",)
# Per simulator: (iterations, groups, group size) of the default run.
DEFAULT_BUDGET = {"fetch": (100, 8, 8), "robosuite": (40, 4, 8)}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sim", choices=["fetch", "robosuite"], default="fetch")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default runs/dual_target_<sim>)")
    parser.add_argument("--methods", nargs="+", default=DEFAULT_METHODS,
                        help=f"methods to run (known: {', '.join(METHODS)}, plus any given by --settings)")
    parser.add_argument("--settings", type=str, default=None,
                        help='extra methods as JSON (keys: those of torchrl_tmpo.experiments.method_loss, plus '
                             'num_epochs), e.g. \'{"tmpo_b3": {"loss": "tmpo", "beta": 3, "standardize": true}}\'')
    parser.add_argument("--seeds", type=int, default=1, help="how many seeds (--first-seed, ...); 3 for the paper's")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=None, help="RL updates (default per --sim)")
    parser.add_argument("--groups", type=int, default=None, help="G, groups per batch (default per --sim)")
    parser.add_argument("--group-size", type=int, default=None, help="K, slots per group (default per --sim)")
    parser.add_argument("--horizon", type=int, default=None, help="H, actions per chunk")
    parser.add_argument("--execute", type=int, default=None, help="H', executed actions")
    parser.add_argument("--max-steps", type=int, default=None, help="L, the step budget (24 fetch, 70 robosuite)")
    parser.add_argument("--flow-steps", type=int, default=4, help="denoising steps per chunk (all stochastic)")
    parser.add_argument("--noise-level", type=float, default=0.5, help="Flow-SDE a")
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--demos", type=int, default=None, help="scripted episodes per target (100 fetch, 30 robosuite)")
    parser.add_argument("--sft-updates", type=int, default=1500)
    parser.add_argument("--eval-batches", type=int, default=2, help="evaluation batches of G x K episodes")
    parser.add_argument("--workers", type=int, default=None,
                        help="MultiSyncCollector worker processes that collect the training batches (each G / "
                             "workers groups); 1 collects in this process. Default 2 for fetch (1.89x faster "
                             "updates on 2 cores: benchmarks/bench_dual_target_workers.py), 1 for robosuite "
                             "and --quick")
    parser.add_argument("--quick", action="store_true", help="a smoke run: 1 seed, few updates, small batches")
    ExperimentCheckpoint.add_arguments(parser, every=10)
    args = parser.parse_args(argv)
    args.method_settings = {**METHODS, **(json.loads(args.settings) if args.settings else {})}
    unknown = [name for name in args.methods if name not in args.method_settings]
    if unknown:
        parser.error(f"unknown methods {unknown}; known: {list(args.method_settings)}")
    task = dual_target_task(args.sim)
    for name in ("max_steps", "horizon", "execute"):
        if getattr(args, name) is None:
            setattr(args, name, getattr(task, name))
    iterations, groups, group_size = DEFAULT_BUDGET[args.sim]
    iterations = 3 if args.quick else iterations  # an explicit --iterations wins, --quick or not
    args.iterations = args.iterations or iterations
    args.groups = args.groups or groups
    args.group_size = args.group_size or group_size
    args.demos = args.demos or (100 if args.sim == "fetch" else 30)
    args.out = args.out or Path(f"runs/dual_target_{args.sim}")
    if args.quick:  # robosuite: 2 slots and short episodes (an env takes ~1 s to build, a step ~8 ms)
        args.seeds, args.sft_updates, args.eval_batches = 1, 30, 1
        args.groups, args.group_size, args.demos = (2, 4, 2) if args.sim == "fetch" else (1, 2, 1)
        if args.sim == "robosuite":
            args.max_steps = min(args.max_steps, 20)
    if args.workers is None:
        args.workers = 2 if args.sim == "fetch" and not args.quick else 1
    if args.workers < 1 or args.groups % args.workers:
        parser.error(f"--workers ({args.workers}) must divide --groups ({args.groups}): each worker collects whole groups")
    return args


def make_env(args, num_envs: int, block_left: bool = False):
    return dual_target_task(args.sim).make_env(num_envs, block_left=block_left, max_steps=args.max_steps,
                                               group_size=args.group_size)


def sft_velocity(args, seed: int, checkpoint: ExperimentCheckpoint) -> ChunkVelocity:
    """Flow-matching BC on scripted LEFT and RIGHT demonstrations (once per seed, then from the checkpoint)."""
    task = dual_target_task(args.sim)

    def fit() -> dict:
        torch.manual_seed(seed)
        # The demonstrations get at least the task's step budget (a --quick run's may be too short to place).
        data = task.demonstrations(args.demos, horizon=args.horizon, seed=seed,
                                   max_steps=max(args.max_steps, task.max_steps))
        net = ChunkVelocity(args.horizon, task.action_dim, observation_dim=task.observation_dim, hidden=128)
        # World-frame positions that vary by centimetres: standardized, the SFT policy's ID success
        # on Fetch goes from 0.30 to 0.80 (tuning seed 100, same data and updates).
        net.set_observation_normalization(data["cond", "observation"])
        generator = torch.Generator().manual_seed(seed)

        def batch(size: int):
            return data[torch.randint(len(data), (size,), generator=generator)]

        fit_flow_matching(net, batch, updates=args.sft_updates, batch_size=512, lr=2e-3, progress=True)
        return {"weights": net.state_dict()}

    fitted = checkpoint.cache(f"sft/seed{seed}", fit)
    net = ChunkVelocity(args.horizon, task.action_dim, observation_dim=task.observation_dim, hidden=128)
    net.load_state_dict(fitted["weights"])
    return net


def make_policy(args, net: ChunkVelocity, seed: int) -> ActionChunkPolicy:
    task = dual_target_task(args.sim)
    sampler = FlowSampler(copy.deepcopy(net), FlowSDE(args.noise_level), event_shape=(args.horizon, task.action_dim),
                          num_steps=args.flow_steps)
    return ActionChunkPolicy(sampler, execute_horizon=args.execute, observation_key=task.observation_key,
                             generator=torch.Generator().manual_seed(seed))


def collector(args, policy, env, seed: int, batches: int) -> GroupedCollector:
    task = dual_target_task(args.sim)
    return GroupedCollector(
        env, policy, num_groups=args.groups, group_size=args.group_size, max_steps=args.max_steps,
        total_groups=batches * args.groups, seed=seed, record_keys=list(task.record_keys),
        episode_reward=task.episode_reward(),
    )


def training_collector(args, policy, seed: int):
    """The training batches: in this process, or from ``--workers`` MultiSyncCollector workers."""
    if args.workers == 1:
        return collector(args, policy, make_env(args, args.groups * args.group_size), seed, args.iterations)
    task = dual_target_task(args.sim)
    worker_env = functools.partial(task.make_env, args.groups // args.workers * args.group_size,
                                   max_steps=args.max_steps, group_size=args.group_size)
    return MultiSyncGroupedCollector(
        worker_env, policy, num_workers=args.workers, num_groups=args.groups, group_size=args.group_size,
        max_steps=args.max_steps, total_groups=args.iterations * args.groups, seed=seed,
        record_keys=list(task.record_keys), episode_reward=task.episode_reward(),
    )


@torch.no_grad()
def evaluate(args, policy, seed: int, block_left: bool) -> dict:
    task = dual_target_task(args.sim)
    env = make_env(args, args.groups * args.group_size, block_left)
    batches = list(collector(args, policy, env, seed, args.eval_batches))
    env.close(raise_if_closed=False)  # the collector may have closed it
    labelled = [task.targets_and_success(batch) for batch in batches]
    coverage = route_coverage(torch.cat([t for t, _ in labelled]), torch.cat([s for _, s in labelled]))
    paths, valid = task.effector_paths(batches[0])
    return {"success": coverage["success"], "target_share": coverage["route_mass"],
            "target_entropy": coverage["route_entropy"],
            "mean_reward": torch.cat([b["trajectories", "episode_reward"].reshape(-1) for b in batches]).mean().item(),
            "paths": paths[:24].tolist(), "path_valid": valid[:24].tolist(),
            "path_target": labelled[0][0][:24].tolist()}


def evaluate_splits(args, policy, seed: int) -> dict:
    """In distribution, then with the LEFT goal blocked, on the seed's evaluation episodes."""
    return {"id": evaluate(args, policy, 10_000 + seed, False),
            "block_left": evaluate(args, policy, 10_000 + seed, True)}


def train(args, name: str, setting: dict, net: ChunkVelocity, seed: int, logger: CSVLogger,
          checkpoint: ExperimentCheckpoint) -> tuple:
    task = dual_target_task(args.sim)
    run = f"{name}/seed{seed}"
    torch.manual_seed(seed)
    policy = make_policy(args, net, seed)
    loss_module = method_loss(setting, policy, script_keys=SCRIPT_SETTING_KEYS)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=args.lr)
    data = training_collector(args, policy, 1000 * seed + 17)

    def batch_metrics(batch, losses) -> dict:
        coverage = route_coverage(*task.targets_and_success(batch))
        return {"reward": batch["trajectories", "episode_reward"].float().mean().item(),
                "success": coverage["success"], "left_share": coverage["route_mass"][0], "loss": losses["loss"].item()}

    def postfix(row: dict, seconds: float) -> dict:
        return {"success": f"{row['success']:.2f}", "left": f"{row['left_share']:.2f}", "update_s": f"{seconds:.2f}"}

    curve = train_with_checkpoints(run, loss_module, optimizer, data, iterations=args.iterations,
                                   checkpoint=checkpoint, batch_metrics=batch_metrics,
                                   num_epochs=setting.get("num_epochs", 1), logger=logger,
                                   description=f"{name} seed {seed}", progress_postfix=postfix)
    data.shutdown()
    return policy, curve


def summarize(runs: list[dict]) -> dict:
    """Mean and spread (std over seeds) of each scalar metric."""
    stats = seed_statistics
    return {
        "id_success": stats([r["id"]["success"] for r in runs]),
        "left_share": stats([r["id"]["target_share"][0] for r in runs]),
        "right_share": stats([r["id"]["target_share"][1] for r in runs]),
        "target_entropy": stats([r["id"]["target_entropy"] for r in runs]),
        "block_left_success": stats([r["block_left"]["success"] for r in runs]),
    }


def plot(args, results: dict) -> None:
    task = dual_target_task(args.sim)
    names = list(results)
    colors = {0: "0.6", 1: "tab:blue", 2: "tab:orange"}  # none, LEFT, RIGHT
    fig, axes = plt.subplots(2, len(names), figsize=(3.0 * len(names), 5.6), squeeze=False)
    for column, name in enumerate(names):
        first_seed = results[name]["runs"][0]
        for row, split in enumerate(("id", "block_left")):
            axis = axes[row, column]
            task.draw(axis, block_left=split == "block_left")
            record = first_seed[split]
            for path, valid, target in zip(record["paths"], record["path_valid"], record["path_target"]):
                points = torch.tensor(path)[torch.tensor(valid)]
                axis.plot(points[:, 1], points[:, 0], lw=0.8, alpha=0.7, color=colors[int(target)])
            stats = results[name]["summary"]
            title = f"{name}\nID success {stats['id_success']['mean']:.2f}" if row == 0 else \
                f"Block-Left success {stats['block_left_success']['mean']:.2f}"
            axis.set_title(title, fontsize=8)
    fig.suptitle(f"end-effector paths from above ({args.sim}; blue LEFT, orange RIGHT, grey failed)", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out / "paths.png", dpi=120)
    plt.close(fig)

    fig, axis = plt.subplots(figsize=(1.6 * len(names) + 2, 3.2))
    left = [results[n]["summary"]["left_share"]["mean"] for n in names]
    right = [results[n]["summary"]["right_share"]["mean"] for n in names]
    spread = [results[n]["summary"]["left_share"]["std"] for n in names]
    axis.bar(names, left, yerr=spread, label="LEFT", color="tab:blue")
    axis.bar(names, right, bottom=left, label="RIGHT", color="tab:orange")
    axis.set_ylabel("target share (successful ID episodes)"), axis.legend(), axis.tick_params(axis="x", labelsize=7)
    fig.tight_layout()
    fig.savefig(args.out / "target_choice.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for name in (n for n in names if results[n]["runs"][0]["curve"]):
        shares = torch.tensor([[row["left_share"] for row in run["curve"]] for run in results[name]["runs"]])
        rewards = torch.tensor([[row["reward"] for row in run["curve"]] for run in results[name]["runs"]])
        axes[0].plot(rewards.mean(0), label=name), axes[1].plot(shares.mean(0), label=name)
    axes[0].set_title("episode reward (training batches)"), axes[1].set_title("LEFT share (training batches)")
    axes[0].set_xlabel("update"), axes[1].set_xlabel("update"), axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out / "training_curves.png", dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(1)  # small networks: one thread beats two fighting the simulator for two cores
    args.out.mkdir(parents=True, exist_ok=True)
    logger = CSVLogger(exp_name="dual_target", log_dir=str(args.out))
    checkpoint = ExperimentCheckpoint.from_args(args, args.out, logger)
    started = time.perf_counter()

    def sft_results(seed: int, net: ChunkVelocity) -> dict:
        return {**evaluate_splits(args, make_policy(args, net, seed), seed), "curve": []}

    def method_results(name: str, seed: int, net: ChunkVelocity) -> dict:
        train_started = time.perf_counter()
        policy, curve = train(args, name, args.method_settings[name], net, seed, logger, checkpoint)
        seconds_per_update = (time.perf_counter() - train_started) / args.iterations
        return {**evaluate_splits(args, policy, seed), "curve": curve, "seconds_per_update": seconds_per_update}

    runs = run_method_grid(checkpoint, range(args.first_seed, args.first_seed + args.seeds), args.methods,
                           prepare_seed=lambda seed: sft_velocity(args, seed, checkpoint),
                           evaluate_start=sft_results, train_and_evaluate=method_results)
    results = {name: {"setting": args.method_settings.get(name), "runs": seed_runs}
               for name, seed_runs in runs.items()}
    results["sft"]["setting"] = {"loss": "flow-matching BC only"}
    for result in results.values():
        result["summary"] = summarize(result["runs"])
    plot(args, results)
    metrics = {
        "config": script_config(args),
        "seconds": time.perf_counter() - started,
        "seconds_per_run": {name: [run.get("seconds") for run in r["runs"]] for name, r in results.items()},
        "seconds_per_update": {name: [run.get("seconds_per_update") for run in r["runs"]]
                               for name, r in results.items() if name != "sft"},
        "methods": {name: {"setting": r["setting"], **r["summary"]} for name, r in results.items()},
    }
    write_json(args.out / "metrics.json", metrics, indent=2)
    print(f"Dual target ({args.sim}), {args.seeds} seed(s), {args.iterations} updates, {metrics['seconds']:.0f} s")
    print(f"{'method':18s} {'ID success':>11s} {'LEFT/RIGHT':>11s} {'entropy':>8s} {'Block-Left':>11s}")
    for name, summary in metrics["methods"].items():
        print(f"{name:18s} {summary['id_success']['mean']:11.2f} "
              f"{summary['left_share']['mean']:5.2f}/{summary['right_share']['mean']:.2f} "
              f"{summary['target_entropy']['mean']:8.2f} {summary['block_left_success']['mean']:11.2f}")
    print(f"wrote {args.out / 'metrics.json'} and plots")
    return metrics


if __name__ == "__main__":
    main()
