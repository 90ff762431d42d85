"""WallDetour: does RL post-training keep both routes of an SFT flow policy?

The paper's strategy-coverage experiment. A 2-D point agent reaches a target by a short
LEFT or a longer RIGHT detour around an asymmetric wall; both succeed under the reward
``0.9 * success + 0.1 * path efficiency``. An action-chunk flow policy is SFT-trained
(flow-matching BC) on scripted demonstrations of both routes, then post-trained with the
GroupedCollector (8 groups x 8 slots sharing a reset, chunks of H=8 with H'=4 executed)
under each method, same budget, same seeds, no route labels and no diversity bonus:

* ``tmpo``: Uni-TMPO as in the paper (``TrajectoryMatchingLoss``, Flow-SDE, beta=1 on
  group-standardized rewards);
* ``tmpo_anchored_raw``: the best principled setting found for flow policies (see
  docs/findings.md): the target anchored at the frozen SFT policy,
  ``q ∝ p_ref(tau) exp(beta R)`` on raw rewards with beta=10, whose fixed point is the
  KL-regularized optimum ``pi ∝ pi_SFT exp(beta R)``;
* ``reward_max_flow_sde`` and ``reward_max_flow_noise``: reward maximization
  (``FlowGRPOLoss``) with the Flow-SDE and the Flow-Noise (pi_RL) kernels;
* not run by default (``--methods``): the ablations ``tmpo_raw`` (paper target, raw
  rewards, beta=10) and ``tmpo_anchored`` (anchored target, standardized, beta=1).

After training, each policy is evaluated in distribution (ID) and with LEFT blocked
(zero adaptation). The route label is read only for evaluation and the training curves.

    python examples/wall_detour.py --out runs/wall_detour            # 3 seeds x 4 methods, ~8 min
    python examples/wall_detour.py --quick --out runs/wall_detour_quick
    python examples/wall_detour.py --env pointmaze --out runs/wall_detour_pointmaze

Writes ``metrics.json`` (per method: ID success, LEFT/RIGHT mass, normalized route entropy,
Block-Left success; mean and spread over seeds), ``rollouts.png`` (ID and Block-Left
rollouts per method), ``route_mass.png``, ``training_curves.png``, TorchRL CSV logs and
``checkpoint.pt`` (every ``--checkpoint-every`` updates; ``--resume`` continues a killed run).
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torchrl.record.loggers.csv import CSVLogger  # noqa: E402

from torchrl_tmpo.collectors import GroupedCollector  # noqa: E402
from torchrl_tmpo.envs import wall_detour_task  # noqa: E402
from torchrl_tmpo.metrics import route_coverage  # noqa: E402
from torchrl_tmpo.modules import (  # noqa: E402
    ActionChunkPolicy,
    ChunkVelocity,
    FlowNoise,
    FlowSampler,
    FlowSDE,
    NoiseHead,
)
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

# Chosen by examples/frontier.py on the tuning seeds 100-102 (docs/findings.md, section 7): Flow-GRPO's
# KL term at coefficient 10 with 4 optimizer epochs per batch (TrajectoryMatchingLoss.recommended: 1 epoch).
REWARD_MAX_KL_COEFF = 10.0
REWARD_MAX_KL_EPOCHS = 4
METHODS = {
    "tmpo": {"loss": "tmpo", "kernel": "flow_sde", "beta": 1.0, "standardize": True},
    "tmpo_raw": {"loss": "tmpo", "kernel": "flow_sde", "beta": 10.0, "standardize": False},
    "tmpo_anchored": {"loss": "tmpo", "kernel": "flow_sde", "beta": 1.0, "standardize": True, "target": "anchored"},
    "tmpo_anchored_raw": {"loss": "tmpo", "kernel": "flow_sde", "beta": 10.0, "standardize": False,
                          "target": "anchored"},
    "tmpo_recommended": {"loss": "tmpo_recommended", "kernel": "flow_sde"},
    "reward_max_kl": {"loss": "reward_max", "kernel": "flow_sde", "kl_to_ref_coeff": REWARD_MAX_KL_COEFF,
                      "num_epochs": REWARD_MAX_KL_EPOCHS},
    "reward_max_flow_sde": {"loss": "reward_max", "kernel": "flow_sde"},
    "reward_max_flow_noise": {"loss": "reward_max", "kernel": "flow_noise"},
}
DEFAULT_METHODS = ["tmpo", "tmpo_recommended", "reward_max_kl", "reward_max_flow_sde", "reward_max_flow_noise"]
# The setting keys this script reads itself; method_loss reads (and checks) the others.
SCRIPT_SETTING_KEYS = ("kernel", "num_epochs", "group_size")


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/wall_detour"))
    parser.add_argument("--env", choices=["torch", "pointmaze"], default="torch")
    parser.add_argument("--methods", nargs="+", default=DEFAULT_METHODS,
                        help=f"methods to run (known: {', '.join(METHODS)}, plus any given by --settings)")
    parser.add_argument("--settings", type=str, default=None,
                        help='extra methods as JSON (keys: those of torchrl_tmpo.experiments.method_loss, plus kernel, '
                             'num_epochs, group_size), e.g. \'{"anchored_b3": {"loss": "tmpo", "kernel": "flow_sde", '
                             '"beta": 3, "standardize": false, "target": "anchored"}}\'')
    parser.add_argument("--seeds", type=int, default=3, help="how many seeds (--first-seed, --first-seed + 1, ...)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=300, help="RL updates (one collected batch each)")
    parser.add_argument("--groups", type=int, default=8)
    parser.add_argument("--group-size", type=int, default=8)
    parser.add_argument("--horizon", type=int, default=None, help="H, actions per chunk (8 torch, 16 pointmaze)")
    parser.add_argument("--execute", type=int, default=None, help="H', executed actions (4 torch, 8 pointmaze)")
    parser.add_argument("--max-steps", type=int, default=None, help="L, the step budget (40 torch, 250 pointmaze)")
    parser.add_argument("--flow-steps", type=int, default=4, help="denoising steps per chunk (all stochastic)")
    parser.add_argument("--noise-level", type=float, default=0.5, help="Flow-SDE a")
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--demos", type=int, default=100, help="scripted episodes per route")
    parser.add_argument("--sft-updates", type=int, default=1500)
    parser.add_argument("--eval-batches", type=int, default=4, help="evaluation batches of G x K episodes")
    parser.add_argument("--quick", action="store_true", help="a smoke run: 1 seed, few updates")
    ExperimentCheckpoint.add_arguments(parser, every=25)
    args = parser.parse_args()
    args.method_settings = {**METHODS, **(json.loads(args.settings) if args.settings else {})}
    unknown = [name for name in args.methods if name not in args.method_settings]
    if unknown:
        parser.error(f"unknown methods {unknown}; known: {list(args.method_settings)}")
    task = wall_detour_task(args.env)
    for name in ("max_steps", "horizon", "execute"):
        if getattr(args, name) is None:
            setattr(args, name, getattr(task, name))
    if args.quick:
        args.seeds, args.iterations, args.sft_updates, args.demos, args.eval_batches = 1, 3, 50, 10, 1
    return args


def make_env(args, num_envs: int, block_left: bool = False):
    return wall_detour_task(args.env).make_env(num_envs, block_left=block_left, max_steps=args.max_steps)


def sft_velocity(args, seed: int, checkpoint: ExperimentCheckpoint) -> ChunkVelocity:
    """Flow-matching BC on scripted LEFT and RIGHT demonstrations (once per seed, then from the checkpoint)."""
    def fit() -> dict:
        torch.manual_seed(seed)
        data = wall_detour_task(args.env).demonstrations(args.demos, horizon=args.horizon, seed=seed,
                                                         max_steps=args.max_steps)
        observation_dim = data["cond", "observation"].shape[-1]
        net = ChunkVelocity(args.horizon, 2, observation_dim=observation_dim, hidden=128)
        generator = torch.Generator().manual_seed(seed)

        def batch(size: int):
            return data[torch.randint(len(data), (size,), generator=generator)]

        fit_flow_matching(net, batch, updates=args.sft_updates, batch_size=512, lr=2e-3, progress=True)
        return {"observation_dim": observation_dim, "weights": net.state_dict()}

    fitted = checkpoint.cache(f"sft/seed{seed}", fit)
    net = ChunkVelocity(args.horizon, 2, observation_dim=fitted["observation_dim"], hidden=128)
    net.load_state_dict(fitted["weights"])
    return net


def make_policy(args, net: ChunkVelocity, kernel: str, seed: int) -> ActionChunkPolicy:
    if kernel == "flow_sde":
        transition = FlowSDE(args.noise_level)
    else:
        transition = FlowNoise(NoiseHead((args.horizon, 2), hidden=64), sigma_min=0.02, sigma_max=0.3)
    sampler = FlowSampler(copy.deepcopy(net), transition, event_shape=(args.horizon, 2), num_steps=args.flow_steps)
    return ActionChunkPolicy(sampler, execute_horizon=args.execute,
                             observation_key=wall_detour_task(args.env).observation_key,
                             generator=torch.Generator().manual_seed(seed))


def collector(args, policy, env, seed: int, batches: int, group_size: int | None = None) -> GroupedCollector:
    """G x K = groups x group-size episodes per batch; another ``group_size`` keeps G x K (fewer, larger groups)."""
    task = wall_detour_task(args.env)
    group_size = group_size or args.group_size
    num_groups = args.groups * args.group_size // group_size
    return GroupedCollector(
        env, policy, num_groups=num_groups, group_size=group_size, max_steps=args.max_steps,
        total_groups=batches * num_groups, seed=seed, record_keys=list(task.record_keys),
        episode_reward=task.episode_reward(),
    )


@torch.no_grad()
def evaluate(args, policy, seed: int, block_left: bool) -> dict:
    env = make_env(args, args.groups * args.group_size, block_left)
    batches = list(collector(args, policy, env, seed, args.eval_batches))
    env.close()
    labelled = [wall_detour_task(args.env).routes_and_success(batch) for batch in batches]
    out = route_coverage(torch.cat([r for r, _ in labelled]), torch.cat([s for _, s in labelled]))
    first = batches[0]
    out["paths"] = first["steps", "observation"][..., :2].reshape(-1, args.max_steps, 2)[:24].float().tolist()
    out["path_valid"] = first["steps", "valid"].reshape(-1, args.max_steps)[:24].tolist()
    return out


def evaluate_splits(args, policy, seed: int) -> dict:
    """In distribution, then with LEFT blocked, on the seed's evaluation episodes."""
    return {"id": evaluate(args, policy, 10_000 + seed, False),
            "block_left": evaluate(args, policy, 10_000 + seed, True)}


def train(args, name: str, setting: dict, net: ChunkVelocity, seed: int, logger: CSVLogger,
          checkpoint: ExperimentCheckpoint) -> tuple:
    run = f"{name}/seed{seed}"
    torch.manual_seed(seed)  # each run draws its own initial weights (e.g. the Flow-Noise head)
    policy = make_policy(args, net, setting["kernel"], seed)
    loss_module = method_loss(setting, policy, script_keys=SCRIPT_SETTING_KEYS)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=args.lr)
    env = make_env(args, args.groups * args.group_size)
    data = collector(args, policy, env, 1000 * seed + 17, args.iterations, setting.get("group_size"))
    task = wall_detour_task(args.env)

    def batch_metrics(batch, losses) -> dict:
        coverage = route_coverage(*task.routes_and_success(batch))
        return {"reward": batch["trajectories", "episode_reward"].float().mean().item(),
                "success": coverage["success"], "left_mass": coverage["route_mass"][0], "loss": losses["loss"].item()}

    curve = train_with_checkpoints(run, loss_module, optimizer, data, iterations=args.iterations,
                                   checkpoint=checkpoint, batch_metrics=batch_metrics,
                                   num_epochs=setting.get("num_epochs", 1), logger=logger,
                                   description=f"{name} seed {seed}")
    env.close()
    return policy, curve


def summarize(runs: list[dict]) -> dict:
    """Mean and spread (std over seeds) of each scalar metric."""
    stats = seed_statistics
    return {
        "id_success": stats([r["id"]["success"] for r in runs]),
        "left_mass": stats([r["id"]["route_mass"][0] for r in runs]),
        "right_mass": stats([r["id"]["route_mass"][1] for r in runs]),
        "route_entropy": stats([r["id"]["route_entropy"] for r in runs]),
        "block_left_success": stats([r["block_left"]["success"] for r in runs]),
    }


def plot(args, results: dict) -> None:
    names = list(results)
    fig, axes = plt.subplots(2, len(names), figsize=(3.2 * len(names), 6.4), squeeze=False)
    for column, name in enumerate(names):
        first_seed = results[name]["runs"][0]
        for row, split in enumerate(("id", "block_left")):
            axis = axes[row, column]
            wall_detour_task(args.env).draw(axis, block_left=split == "block_left")
            for path, valid in zip(first_seed[split]["paths"], first_seed[split]["path_valid"]):
                points = torch.tensor(path)[torch.tensor(valid)]
                axis.plot(points[:, 0], points[:, 1], lw=0.8, alpha=0.7)
            stats = results[name]["summary"]
            title = f"{name}\nID success {stats['id_success']['mean']:.2f}" if row == 0 else \
                f"Block-Left success {stats['block_left_success']['mean']:.2f}"
            axis.set_title(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "rollouts.png", dpi=120)
    plt.close(fig)

    fig, axis = plt.subplots(figsize=(1.6 * len(names) + 2, 3.2))
    left = [results[n]["summary"]["left_mass"]["mean"] for n in names]
    right = [results[n]["summary"]["right_mass"]["mean"] for n in names]
    spread = [results[n]["summary"]["left_mass"]["std"] for n in names]
    axis.bar(names, left, yerr=spread, label="LEFT", color="tab:blue")
    axis.bar(names, right, bottom=left, label="RIGHT", color="tab:orange")
    axis.set_ylabel("route mass (successful ID episodes)"), axis.legend(), axis.tick_params(axis="x", labelsize=7)
    fig.tight_layout()
    fig.savefig(args.out / "route_mass.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for name in (n for n in names if results[n]["runs"][0]["curve"]):  # SFT has no training curve
        curves = torch.tensor([[row["left_mass"] for row in run["curve"]] for run in results[name]["runs"]])
        rewards = torch.tensor([[row["reward"] for row in run["curve"]] for run in results[name]["runs"]])
        axes[0].plot(rewards.mean(0), label=name), axes[1].plot(curves.mean(0), label=name)
    axes[0].set_title("episode reward (training batches)"), axes[1].set_title("LEFT mass (training batches)")
    axes[0].set_xlabel("update"), axes[1].set_xlabel("update"), axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out / "training_curves.png", dpi=120)
    plt.close(fig)


def main() -> None:
    args = parse_args()
    # Small networks: one thread is faster than two fighting over two cores (and the env).
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    logger = CSVLogger(exp_name="wall_detour", log_dir=str(args.out))
    checkpoint = ExperimentCheckpoint.from_args(args, args.out, logger)
    started = time.perf_counter()  # this invocation's wall time (a resumed run counts from its restart)

    def sft_results(seed: int, net: ChunkVelocity) -> dict:
        return {**evaluate_splits(args, make_policy(args, net, "flow_sde", seed), seed), "curve": []}

    def method_results(name: str, seed: int, net: ChunkVelocity) -> dict:
        policy, curve = train(args, name, args.method_settings[name], net, seed, logger, checkpoint)
        return {**evaluate_splits(args, policy, seed), "curve": curve}

    runs = run_method_grid(checkpoint, range(args.first_seed, args.first_seed + args.seeds), args.methods,
                           prepare_seed=lambda seed: sft_velocity(args, seed, checkpoint),
                           evaluate_start=sft_results, train_and_evaluate=method_results)
    results = {name: {"setting": args.method_settings.get(name), "runs": seed_runs}
               for name, seed_runs in runs.items()}
    results["sft"]["setting"] = {"loss": "flow-matching BC only", "kernel": "flow_sde"}
    for result in results.values():
        result["summary"] = summarize(result["runs"])
    plot(args, results)
    metrics = {
        "config": script_config(args),
        "seconds": time.perf_counter() - started,
        "seconds_per_run": {name: [run.get("seconds") for run in r["runs"]] for name, r in results.items()},
        "methods": {name: {"setting": r["setting"], **r["summary"]} for name, r in results.items()},
    }
    write_json(args.out / "metrics.json", metrics, indent=2)
    print(f"WallDetour ({args.env}), {args.seeds} seed(s), {args.iterations} updates, {metrics['seconds']:.0f} s")
    print(f"{'method':24s} {'ID success':>11s} {'LEFT/RIGHT':>11s} {'entropy':>8s} {'Block-Left':>11s}")
    for name, summary in metrics["methods"].items():
        print(f"{name:24s} {summary['id_success']['mean']:11.2f} "
              f"{summary['left_mass']['mean']:5.2f}/{summary['right_mass']['mean']:.2f} "
              f"{summary['route_entropy']['mean']:8.2f} {summary['block_left_success']['mean']:11.2f}")
    print(f"wrote {args.out / 'metrics.json'} and plots")


if __name__ == "__main__":
    main()
