"""The strategy-coverage experiment: does RL post-training keep both strategies of an SFT policy?

One experiment for every :class:`~torchrl_tmpo.tasks.StrategyTask` (WallDetour's routes,
dual-target placement's goals): an action-chunk flow policy is SFT-trained by flow-matching BC on
scripted demonstrations of both strategies, post-trained under each method with the
``GroupedCollector`` (same budget, same seeds, no strategy labels), then evaluated in distribution,
with LEFT blocked and, for a task with a ``scene_shift`` (dual-target Fetch), in its shifted scene.
``examples/wall_detour.py`` and ``examples/dual_target.py`` are this module with their task's
command-line defaults.

Every finished run's policy is saved with :func:`torchrl_tmpo.trainers.save_policy` to
``<out>/policies/<method>_seed<seed>/`` (the SFT policy of each seed as ``sft_seed<seed>``), built
by :func:`torchrl_tmpo.modules.chunk_flow_policy`; ``load_policy`` of that folder acts::

    policy = load_policy("runs/wall_detour/policies/tmpo_recommended_seed0")
    td = policy(TensorDict({"observation": observation}, [n]))  # observation [n, observation_dim]
    td["action"], td["vla_action", "chunk"]                      # [n, H', A] executed, [n, H, A] the chunk

What ``args`` (the example's parsed command line) must hold: ``out``, ``methods``,
``method_settings``, ``seeds``, ``first_seed``, ``iterations``, ``groups``, ``group_size``,
``horizon``, ``execute``, ``max_steps``, ``flow_steps``, ``noise_level``, ``lr``, ``demos``,
``sft_updates``, ``eval_batches``, ``workers`` (1: collect in this process), ``device`` and ``logger``
(:func:`~torchrl_tmpo.experiments.add_device_arguments`, :func:`~torchrl_tmpo.experiments.add_logger_argument`;
a Namespace without them runs on the CPU and logs to CSV) and the checkpoint arguments of
:meth:`~torchrl_tmpo.experiments.ExperimentCheckpoint.add_arguments`.

With ``--device cuda`` the policies, their noise generators, the SFT fit, the losses and the replay
buffers live on the GPU while the simulator stays on the CPU: the policy acts through
:func:`~torchrl_tmpo.experiments.device.act_on_device` and each collected batch moves to the GPU
before its update. The multi-process collector (``workers > 1``) collects on the CPU only.
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torchrl.record.loggers import Logger

from torchrl_tmpo.collectors import GroupedCollector, MultiSyncGroupedCollector
from torchrl_tmpo.experiments.checkpointed_training import train_with_checkpoints
from torchrl_tmpo.experiments.device import act_on_device, add_device_arguments, same_device, seeded_generator
from torchrl_tmpo.experiments.device import to_device
from torchrl_tmpo.experiments.experiment_checkpoint import ExperimentCheckpoint
from torchrl_tmpo.experiments.experiment_logger import add_logger_argument, make_logger
from torchrl_tmpo.experiments.method_grid import run_method_grid
from torchrl_tmpo.experiments.method_loss import method_loss, method_replay_buffer
from torchrl_tmpo.experiments.script import new_figure, save_figure, script_config, seed_statistics, write_json
from torchrl_tmpo.metrics import route_coverage
from torchrl_tmpo.modules import ActionChunkPolicy, ChunkVelocity, chunk_flow_policy
from torchrl_tmpo.objectives import fit_flow_matching
from torchrl_tmpo.objectives.functional import path_scores
from torchrl_tmpo.tasks.protocol import StrategyTask
from torchrl_tmpo.trainers.saved_policy import save_policy

__all__ = [
    "REWARD_MAX_KL_COEFF",
    "REWARD_MAX_KL_EPOCHS",
    "ROBOT_METHODS",
    "SCRIPT_SETTING_KEYS",
    "add_coverage_arguments",
    "chunk_policy_config",
    "evaluate_split",
    "evaluate_splits",
    "fit_sft_velocity",
    "make_chunk_policy",
    "path_kl_to_start",
    "resolve_coverage_arguments",
    "run_strategy_coverage",
    "train_method",
]

# Reward-max with a KL anchor as examples/frontier.py chose it on WallDetour's tuning seeds 100-102: Flow-GRPO's
# KL term to the SFT policy at coefficient 10, 4 optimizer epochs per batch (not re-tuned for other tasks).
REWARD_MAX_KL_COEFF = 10.0
REWARD_MAX_KL_EPOCHS = 4
ROBOT_METHODS = {
    "reward_max": {"loss": "reward_max"},
    "reward_max_flow_noise": {"loss": "reward_max", "kernel": "flow_noise"},
    "reward_max_kl": {"loss": "reward_max", "kl_to_ref_coeff": REWARD_MAX_KL_COEFF, "num_epochs": REWARD_MAX_KL_EPOCHS},
    "tmpo": {"loss": "tmpo", "beta": 1.0, "standardize": True},
    "tmpo_recommended": {"loss": "tmpo_recommended"},
}
"""The methods the robot comparisons run (``examples/dual_target.py``, ``examples/metaworld_ood.py``): reward
maximization with the Flow-SDE and the Flow-Noise kernels, the same with the KL anchor above, the paper's
Uni-TMPO (beta 1, standardized rewards) and ``TrajectoryMatchingLoss.recommended``."""
# The setting keys the experiment reads itself; method_loss reads (and checks) the others.
SCRIPT_SETTING_KEYS = ("kernel", "num_epochs", "group_size", "replay")
EVALUATION_SEED_OFFSET = 10_000  # evaluation episodes never reuse a training seed
PATHS_DRAWN = 24  # rollouts per panel of the paths figure
VELOCITY_HIDDEN = 128  # the ChunkVelocity's width
POLICIES_FOLDER = "policies"  # <out>/policies/<method>_seed<seed>: the saved final policies
START_NAME = "sft"
SPLITS = ("id", "block_left", "shifted")  # the evaluations, in order ("shifted": tasks with a scene_shift only)


def _task_splits(task: StrategyTask) -> tuple[str, ...]:
    """The :data:`SPLITS` a task is evaluated on: ``"shifted"`` only where it has a ``scene_shift``."""
    return SPLITS if getattr(task, "scene_shift", None) is not None else SPLITS[:2]


def add_coverage_arguments(parser: argparse.ArgumentParser, *, methods: Sequence[str], defaults: Mapping[str, Any],
                           checkpoint_every: int) -> None:
    """Adds the experiment's arguments; ``defaults`` sets the task's (a ``None`` default: from the task).

    Keys of ``defaults``: ``methods``, ``seeds``, ``iterations``, ``groups``, ``group_size``, ``demos``,
    ``eval_batches``.
    """
    parser.add_argument("--methods", nargs="+", default=list(defaults["methods"]),
                        help=f"methods to run (known: {', '.join(methods)}, plus any given by --settings)")
    parser.add_argument("--settings", type=str, default=None,
                        help="extra methods as JSON (keys: those of torchrl_tmpo.experiments.method_loss, plus "
                             "kernel, num_epochs, group_size), e.g. '{\"tmpo_b3\": {\"loss\": \"tmpo\", \"beta\": 3, "
                             "\"standardize\": true}}'")
    parser.add_argument("--seeds", type=int, default=defaults["seeds"],
                        help="how many seeds (--first-seed, --first-seed + 1, ...)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--iterations", type=int, default=defaults["iterations"],
                        help="RL updates (one collected batch each)")
    parser.add_argument("--groups", type=int, default=defaults["groups"], help="G, groups per batch")
    parser.add_argument("--group-size", type=int, default=defaults["group_size"], help="K, slots per group")
    parser.add_argument("--horizon", type=int, default=None, help="H, actions per chunk (default: the task's)")
    parser.add_argument("--execute", type=int, default=None, help="H', executed actions (default: the task's)")
    parser.add_argument("--max-steps", type=int, default=None, help="L, the step budget (default: the task's)")
    parser.add_argument("--flow-steps", type=int, default=4, help="denoising steps per chunk (all stochastic)")
    parser.add_argument("--noise-level", type=float, default=None, help="Flow-SDE a (default: the task's)")
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--demos", type=int, default=defaults["demos"],
                        help="scripted episodes per strategy (default: the task's demonstrations_per_strategy)")
    parser.add_argument("--sft-updates", type=int, default=1500)
    parser.add_argument("--eval-batches", type=int, default=defaults["eval_batches"],
                        help="evaluation batches of G x K episodes")
    parser.add_argument("--quick", action="store_true", help="a smoke run: 1 seed, few updates")
    add_device_arguments(parser)
    add_logger_argument(parser)
    ExperimentCheckpoint.add_arguments(parser, every=checkpoint_every)


def resolve_coverage_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace, task: StrategyTask,
                               methods: Mapping[str, Mapping[str, Any]]) -> argparse.Namespace:
    """Merges ``--settings`` into ``args.method_settings``, refuses unknown methods, fills the task's defaults."""
    args.method_settings = {**methods, **(json.loads(args.settings) if args.settings else {})}
    unknown = [name for name in args.methods if name not in args.method_settings]
    if unknown:
        parser.error(f"unknown methods {unknown}; known: {list(args.method_settings)}")
    for name in ("max_steps", "horizon", "execute", "noise_level"):
        if getattr(args, name) is None:
            setattr(args, name, getattr(task, name))
    if args.demos is None:
        args.demos = task.demonstrations_per_strategy
    return args


def resolve_collector_workers(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.Namespace:
    """Fills ``args.workers`` when not given: 2 collector worker processes on the CPU, 1 (this process) for
    ``--quick`` and for a ``--device`` other than cpu; refuses more than 1 worker off the CPU.

    Call it after ``--quick`` has set its budget (the checks on how workers split the groups are the caller's).

    Examples:
        >>> parser = argparse.ArgumentParser()
        >>> _ = parser.add_argument("--workers", type=int, default=None)
        >>> _ = parser.add_argument("--quick", action="store_true")
        >>> add_device_arguments(parser)
        >>> resolve_collector_workers(parser, parser.parse_args(["--device", "cpu"])).workers
        2
        >>> resolve_collector_workers(parser, parser.parse_args(["--device", "cpu", "--quick"])).workers
        1
    """
    if args.workers is None:
        args.workers = 2 if not args.quick and args.device.type == "cpu" else 1
    if args.workers > 1 and args.device.type != "cpu":
        parser.error(f"--workers {args.workers} collects in CPU worker processes: with --device {args.device} "
                     "use --workers 1")
    return args


def fit_sft_velocity(task: StrategyTask, args: argparse.Namespace, seed: int,
                     checkpoint: ExperimentCheckpoint) -> ChunkVelocity:
    """Flow-matching BC on scripted LEFT and RIGHT demonstrations (once per seed, then from the checkpoint)."""
    def fit() -> dict:
        torch.manual_seed(seed)
        # The demonstrations get at least the task's step budget (a --quick run's may be too short to place).
        data = task.demonstrations(args.demos, horizon=args.horizon, seed=seed,
                                   max_steps=max(args.max_steps, task.max_steps))
        observation_dim = data["cond", "observation"].shape[-1]
        net = ChunkVelocity(args.horizon, task.action_dim, observation_dim=observation_dim, hidden=VELOCITY_HIDDEN)
        if task.normalize_observations:
            net.set_observation_normalization(data["cond", "observation"])
        generator = torch.Generator().manual_seed(seed)
        device = _device(args)
        to_device(net, device)

        def batch(size: int):  # drawn on the CPU (the same demonstrations on every device), fitted on the device
            return to_device(data[torch.randint(len(data), (size,), generator=generator)], device)

        fit_flow_matching(net, batch, updates=args.sft_updates, batch_size=512, lr=2e-3, progress=True)
        return {"observation_dim": observation_dim, "weights": net.state_dict()}

    fitted = checkpoint.cache(f"sft/seed{seed}", fit)
    # Checkpoints of 0.7 dual-target runs cached the weights alone: the task knows the size.
    observation_dim = fitted.get("observation_dim", getattr(task, "observation_dim", None))
    net = ChunkVelocity(args.horizon, task.action_dim, observation_dim=observation_dim, hidden=VELOCITY_HIDDEN)
    net.load_state_dict(fitted["weights"])
    return net


def chunk_policy_config(task: StrategyTask, args: argparse.Namespace, net: ChunkVelocity, seed: int,
                   kernel: str) -> dict[str, Any]:
    """The keyword arguments of :func:`~torchrl_tmpo.modules.chunk_flow_policy` (JSON data) of a run's policy."""
    key = task.observation_key
    return {"horizon": args.horizon, "action_dim": task.action_dim, "observation_dim": net.observation_loc.numel(),
            "execute_horizon": args.execute, "hidden": VELOCITY_HIDDEN, "kernel": kernel,
            "noise_level": args.noise_level, "noise_hidden": 64, "sigma_min": 0.02, "sigma_max": 0.3,
            "flow_steps": args.flow_steps, "observation_key": list(key) if isinstance(key, tuple) else key,
            "seed": seed}


def make_chunk_policy(task: StrategyTask, args: argparse.Namespace, net: ChunkVelocity, seed: int,
                      kernel: str = "flow_sde") -> ActionChunkPolicy:
    """A copy of ``net`` sampled with the Flow-SDE (``"flow_sde"``) or Flow-Noise (``"flow_noise"``) kernel.

    Built by :func:`~torchrl_tmpo.modules.chunk_flow_policy` (the builder the saved policies name),
    its noise generator seeded with ``seed``. On ``args.device`` (when there is one, and not the
    CPU) the policy, its noise generator (seeded alike) included, lives on that device and acts on
    the simulator's CPU data (:func:`~torchrl_tmpo.experiments.device.act_on_device`).
    """
    policy = chunk_flow_policy(**chunk_policy_config(task, args, net, seed, kernel), velocity_net=copy.deepcopy(net))
    device = _device(args)
    if not same_device(device, "cpu"):
        policy.to(device)
        if policy.generator is not None:
            policy.generator = seeded_generator(seed, device)
        act_on_device(policy, device)
    return policy


def _run_metrics(task: StrategyTask, result: Mapping[str, Any]) -> dict[str, Any]:
    """A run's results, flat: ``id_success``, ``id_route_mass``, ``block_left_kl_to_start``, ..."""
    metrics = {}
    for split in (split for split in SPLITS if split in result):
        for key, value in result[split].items():
            if value is None or isinstance(value, (int, float)) or key == task.names.coverage:
                metrics[f"{split}_{key}"] = value
    if "seconds_per_update" in result:
        metrics["seconds_per_update"] = result["seconds_per_update"]
    return metrics


def _save_run_policy(task: StrategyTask, args: argparse.Namespace, policy: ActionChunkPolicy, config: dict,
                     name: str, seed: int, setting: Mapping[str, Any], result: Mapping[str, Any]) -> None:
    """Writes ``<out>/policies/<name>_seed<seed>/`` (``save_policy``: weights and how to rebuild them)."""
    save_policy(args.out / POLICIES_FOLDER / f"{name}_seed{seed}", policy,
                builder="torchrl_tmpo.modules:chunk_flow_policy", config=config,
                metadata={"method": name, "seed": seed, "setting": dict(setting), "task": task.name,
                          "metrics": _run_metrics(task, result)})


def _device(args: argparse.Namespace) -> torch.device:
    """``args.device`` (``--device``), the CPU without one."""
    return torch.device(getattr(args, "device", None) or "cpu")


def _collector_arguments(task: StrategyTask, args: argparse.Namespace, group_size: int | None) -> dict:
    """G x K = groups x group-size episodes per batch; another ``group_size`` keeps G x K (fewer, larger groups)."""
    group_size = group_size or args.group_size
    return {"groups_per_batch": args.groups * args.group_size // group_size, "group_size": group_size,
            "max_steps": args.max_steps, "record_keys": list(task.record_keys),
            "episode_reward": task.episode_reward()}


def _make_env(task: StrategyTask, args: argparse.Namespace, block_left: bool = False, shifted: bool = False):
    shift = {"shifted": True} if shifted else {}  # tasks without a scene shift take no such argument
    return task.make_env(args.groups * args.group_size, block_left=block_left, max_steps=args.max_steps,
                         group_size=args.group_size, **shift)


def _training_collector(task: StrategyTask, args: argparse.Namespace, policy, seed: int, group_size: int | None):
    """The training batches: in this process, or from ``args.workers`` MultiSyncCollector workers."""
    settings = _collector_arguments(task, args, group_size)
    total_groups = args.iterations * settings["groups_per_batch"]
    if args.workers == 1:
        return GroupedCollector(_make_env(task, args), policy, total_groups=total_groups, seed=seed, **settings)
    if not same_device(_device(args), "cpu"):
        raise ValueError(f"workers={args.workers} collects in CPU worker processes: with --device {_device(args)} "
                         "collect in this process (workers 1).")
    if settings["groups_per_batch"] % args.workers:
        raise ValueError(f"workers ({args.workers}) must divide the groups per batch ({settings['groups_per_batch']}).")
    worker_env = functools.partial(task.make_env, settings["groups_per_batch"] // args.workers * settings["group_size"],
                                   max_steps=args.max_steps, group_size=settings["group_size"])
    return MultiSyncGroupedCollector(worker_env, policy, num_workers=args.workers, total_groups=total_groups,
                                     seed=seed, **settings)


def path_kl_to_start(batches: list, start_policy) -> float:
    """Mean ``s_policy - s_start`` over the evaluated trajectories: KL(pi || pi_start) per episode, in nats.

    The recorded log-densities are the evaluated policy's own (the batches were sampled from it), so the
    mean of the path-score difference is the Monte Carlo estimate of the path KL to the starting policy.
    """
    gaps = []
    for batch in batches:
        index, weight = batch["trajectories", "path_index"], batch["trajectories", "path_weight"]
        recorded = batch["transitions", "log_prob"]
        # The start policy scores on its own device (--device); the recorded batch stays where it was collected.
        device = next(start_policy.parameters()).device
        start = start_policy.log_prob(to_device(batch["transitions"], device)).to(recorded.device)
        used = torch.zeros_like(recorded, dtype=torch.bool).scatter(-1, index.flatten(-2), (weight > 0).flatten(-2))
        # Padding slots that no path reads may hold any value: they enter with weight 0.
        recorded, start = torch.where(used, recorded, 0.0), torch.where(used, start, 0.0)
        gaps.append((path_scores(recorded, index, weight) - path_scores(start, index, weight)).reshape(-1))
    return torch.cat(gaps).mean().item()


@torch.no_grad()
def evaluate_split(task: StrategyTask, args: argparse.Namespace, policy, seed: int, block_left: bool,
                   start_policy=None, *, shifted: bool = False) -> dict:
    """One evaluation of ``policy``: ``args.eval_batches`` batches of G x K episodes from reset seeds ``seed + ...``.

    ``block_left`` / ``shifted`` choose the split (LEFT blocked; the task's shifted scene). Returns
    ``success``, the strategy shares and entropy, ``mean_reward``, the drawn paths and, with
    ``start_policy``, ``kl_to_start`` (:func:`path_kl_to_start`).
    """
    names = task.names
    env = _make_env(task, args, block_left, shifted)
    settings = _collector_arguments(task, args, None)
    batches = list(GroupedCollector(env, policy, total_groups=args.eval_batches * settings["groups_per_batch"], seed=seed,
                                    **settings))
    env.close(raise_if_closed=False)  # the collector may have closed it
    labelled = [task.strategies_and_success(batch) for batch in batches]
    coverage = route_coverage(torch.cat([label for label, _ in labelled]), torch.cat([s for _, s in labelled]))
    paths, valid = task.drawn_paths(batches[0])
    kl = {} if start_policy is None else {"kl_to_start": path_kl_to_start(batches, start_policy)}
    return {**kl, "success": coverage["success"], names.coverage: coverage["route_mass"],
            names.entropy: coverage["route_entropy"],
            "mean_reward": torch.cat([b["trajectories", "episode_reward"].reshape(-1) for b in batches]).mean().item(),
            "paths": paths[:PATHS_DRAWN].tolist(), "path_valid": valid[:PATHS_DRAWN].tolist(),
            "path_strategy": labelled[0][0][:PATHS_DRAWN].tolist()}


def evaluate_splits(task: StrategyTask, args: argparse.Namespace, policy, seed: int, start_policy=None) -> dict:
    """In distribution, then with LEFT blocked, then in the shifted scene (a task with a ``scene_shift``
    only), on the seed's evaluation episodes (the same reset seeds in each).

    With ``start_policy`` (the policy before post-training), each split also reports ``kl_to_start``:
    the path KL of the evaluated policy to it, nats per episode.

    Returns:
        ``{"id": ..., "block_left": ...[, "shifted": ...]}``, each with ``success``, the strategy
        shares and entropy, ``mean_reward``, drawn paths (and ``kl_to_start``).
    """
    seed = EVALUATION_SEED_OFFSET + seed
    return {split: evaluate_split(task, args, policy, seed, split == "block_left", start_policy,
                                  shifted=split == "shifted") for split in _task_splits(task)}


def train_method(task: StrategyTask, args: argparse.Namespace, name: str, setting: dict, net: ChunkVelocity, seed: int,
           logger: Logger, checkpoint: ExperimentCheckpoint, *, batch_metrics=None, postfix=None) -> tuple:
    """One method's run from the SFT ``net``: ``(policy, curve, start_policy, policy config)``.

    ``batch_metrics(batch, losses) -> dict`` and ``postfix(row, seconds) -> dict`` replace the
    strategy task's training-curve entries and progress-bar fields (a task without strategies).
    """
    names = getattr(task, "names", None)
    torch.manual_seed(seed)  # each run draws its own initial weights (e.g. the Flow-Noise head)
    kernel = setting.get("kernel", "flow_sde")
    policy = make_chunk_policy(task, args, net, seed, kernel)
    start_policy = copy.deepcopy(policy)  # what kl_to_start measures against
    loss_module = method_loss(setting, policy, script_keys=SCRIPT_SETTING_KEYS)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=args.lr)
    data = _training_collector(task, args, policy, 1000 * seed + 17, setting.get("group_size"))

    def strategy_batch_metrics(batch, losses) -> dict:
        coverage = route_coverage(*task.strategies_and_success(batch))
        return {"reward": batch["trajectories", "episode_reward"].float().mean().item(),
                "success": coverage["success"], names.left: coverage["route_mass"][0], "loss": losses["loss"].item()}

    def strategy_postfix(row: dict, seconds: float) -> dict:
        return {"success": f"{row['success']:.2f}", "left": f"{row[names.left]:.2f}", "update_s": f"{seconds:.2f}"}

    batch_metrics, postfix = batch_metrics or strategy_batch_metrics, postfix or strategy_postfix

    curve = train_with_checkpoints(f"{name}/seed{seed}", loss_module, optimizer, data, iterations=args.iterations,
                                   checkpoint=checkpoint, batch_metrics=batch_metrics,
                                   num_epochs=setting.get("num_epochs", 1), logger=logger,
                                   description=f"{name} seed {seed}", progress_postfix=postfix,
                                   replay_buffer=method_replay_buffer(setting, seed, device=_device(args)),
                                   device=_device(args))
    data.shutdown()
    return policy, curve, start_policy, chunk_policy_config(task, args, net, seed, kernel)


def _diverged(task: StrategyTask, error: str) -> dict:
    """The record of a run whose policy became non-finite: no episode succeeds, its KL is unknown (None)."""
    names = task.names
    split = {"success": 0.0, names.coverage: [0.0, 0.0], names.entropy: 0.0, "mean_reward": None,
             "kl_to_start": None, "paths": [], "path_valid": [], "path_strategy": []}
    return {**{name: dict(split) for name in _task_splits(task)}, "curve": [], "diverged": error}


def _summarize(task: StrategyTask, runs: list[dict]) -> dict:
    """Mean and spread (std over seeds) of each scalar metric."""
    names = task.names
    return {
        "id_success": seed_statistics([r["id"]["success"] for r in runs]),
        names.left: seed_statistics([r["id"][names.coverage][0] for r in runs]),
        names.right: seed_statistics([r["id"][names.coverage][1] for r in runs]),
        names.entropy: seed_statistics([r["id"][names.entropy] for r in runs]),
        "block_left_success": seed_statistics([r["block_left"]["success"] for r in runs]),
        **_shifted_summary(task, runs),
        "mean_reward": seed_statistics([r["id"].get("mean_reward") for r in runs]),
        "kl_to_start": seed_statistics([r["id"].get("kl_to_start", 0.0) for r in runs]),
        "diverged": sum(1 for r in runs if r.get("diverged")),
    }


def _shifted_summary(task: StrategyTask, runs: list[dict]) -> dict:
    """``shifted_success`` and the shifted scene's strategy entropy, for a task with a ``scene_shift``
    (None for a run recorded before the shifted split existed)."""
    if "shifted" not in _task_splits(task):
        return {}
    names = task.names
    return {"shifted_success": seed_statistics([r.get("shifted", {}).get("success") for r in runs]),
            f"shifted_{names.entropy}": seed_statistics([r.get("shifted", {}).get(names.entropy) for r in runs])}


def _plot(task: StrategyTask, out: Path, results: dict) -> None:

    names, methods = task.names, list(results)
    colors = {0: "0.6", 1: "tab:blue", 2: "tab:orange"}  # none, LEFT, RIGHT
    splits = [split for split in SPLITS if all(split in results[m]["runs"][0] for m in methods)]
    fig, axes = new_figure(len(splits), len(methods), figsize=(3.1 * len(methods), 3.0 * len(splits)), squeeze=False)
    titles = {"block_left": ("Block-Left", "block_left_success"), "shifted": ("shifted scene", "shifted_success")}
    for column, method in enumerate(methods):
        first_seed = results[method]["runs"][0]
        for row, split in enumerate(splits):
            axis = axes[row, column]
            task.draw(axis, block_left=split == "block_left", **({"shifted": True} if split == "shifted" else {}))
            record = first_seed[split]
            strategies = record.get("path_strategy", [0] * len(record["paths"]))
            for path, valid, strategy in zip(record["paths"], record["path_valid"], strategies):
                points = torch.tensor(path)[torch.tensor(valid)]
                axis.plot(points[:, 0], points[:, 1], lw=0.8, alpha=0.7, color=colors[int(strategy)])
            stats = results[method]["summary"]
            if split == "id":
                title = f"{method}\nID success {stats['id_success']['mean']:.2f}"
            else:
                label, key = titles[split]
                mean = stats[key]["mean"]
                title = f"{label} success " + ("-" if mean is None else f"{mean:.2f}")
            axis.set_title(title, fontsize=8)
    fig.suptitle(f"paths ({task.name}; blue LEFT, orange RIGHT, grey failed)", fontsize=9)
    save_figure(fig, out / names.paths_figure, dpi=120)

    fig, axis = new_figure(figsize=(1.6 * len(methods) + 2, 3.2))
    left = [results[m]["summary"][names.left]["mean"] for m in methods]
    right = [results[m]["summary"][names.right]["mean"] for m in methods]
    spread = [results[m]["summary"][names.left]["std"] for m in methods]
    axis.bar(methods, left, yerr=spread, label="LEFT", color="tab:blue")
    axis.bar(methods, right, bottom=left, label="RIGHT", color="tab:orange")
    axis.set_ylabel(f"{names.strategy} {names.share} (successful ID episodes)")
    axis.legend(), axis.tick_params(axis="x", labelsize=7)
    save_figure(fig, out / names.share_figure, dpi=120)

    fig, axes = new_figure(1, 2, figsize=(9, 3.2))
    for method in (m for m in methods if results[m]["runs"][0]["curve"]):  # the start has no training curve
        shares = torch.tensor([[row[names.left] for row in run["curve"]] for run in results[method]["runs"]])
        rewards = torch.tensor([[row["reward"] for row in run["curve"]] for run in results[method]["runs"]])
        axes[0].plot(rewards.mean(0), label=method), axes[1].plot(shares.mean(0), label=method)
    axes[0].set_title("episode reward (training batches)"), axes[1].set_title(f"LEFT {names.share} (training batches)")
    axes[0].set_xlabel("update"), axes[1].set_xlabel("update"), axes[1].legend(fontsize=7)
    save_figure(fig, out / "training_curves.png", dpi=120)

    fig, axis = new_figure(figsize=(6, 4.2))
    for method in methods:
        stats = results[method]["summary"]
        kl, success = stats["kl_to_start"], stats["id_success"]
        if kl["mean"] is None:  # a diverged seed: no KL to place it at
            continue
        axis.errorbar(kl["mean"], success["mean"], xerr=kl["std"], yerr=success["std"], fmt="o", capsize=2)
        axis.annotate(method, (kl["mean"], success["mean"]), fontsize=6)
    axis.set_xscale("symlog", linthresh=0.1)
    axis.set(xlabel="KL to the starting policy (nats per episode)", ylabel="ID success",
             title=f"{task.name}: reward against KL to the start (mean ± std over seeds)")
    save_figure(fig, out / "reward_vs_kl.png", dpi=120)


def run_strategy_coverage(task: StrategyTask, args: argparse.Namespace, *, experiment: str, title: str,
                          start_setting: Mapping[str, Any], table_width: int = 18) -> dict:
    """Runs every method on every seed (resumable), writes ``metrics.json`` and plots, prints the table.

    Args:
        task: the strategy task.
        args: the parsed command line (see the module docstring).
        experiment: the logger's experiment name (``--logger``; the CSV folder ``<out>/<experiment>``).
        title: the first line of the printed summary, formatted with ``seeds``, ``iterations`` and ``seconds``.
        table_width: the width of the table's method column.
        start_setting: what ``metrics.json`` records as the SFT policy's setting.

    Returns:
        The metrics written to ``args.out / "metrics.json"``.
    """
    torch.set_num_threads(1)  # small networks: one thread beats two fighting the simulator for two cores
    args.out.mkdir(parents=True, exist_ok=True)
    logger = make_logger(args, args.out, experiment)
    checkpoint = ExperimentCheckpoint.from_args(args, args.out, logger)
    started = time.perf_counter()  # this invocation's wall time (a resumed run counts from its restart)

    def start_results(seed: int, net: ChunkVelocity) -> dict:
        policy = make_chunk_policy(task, args, net, seed)
        result = {**evaluate_splits(task, args, policy, seed), "curve": []}
        _save_run_policy(task, args, policy, chunk_policy_config(task, args, net, seed, "flow_sde"), START_NAME, seed,
                         start_setting, result)
        return result

    def method_results(name: str, seed: int, net: ChunkVelocity) -> dict:
        train_started = time.perf_counter()
        try:
            policy, curve, start_policy, config = train_method(task, args, name, args.method_settings[name], net, seed,
                                                         logger, checkpoint)
        except ValueError as error:
            if "non-finite" not in str(error):
                raise
            print(f"{name} seed {seed} diverged: {error}", flush=True)
            return _diverged(task, str(error))
        seconds_per_update = (time.perf_counter() - train_started) / args.iterations
        result = {**evaluate_splits(task, args, policy, seed, start_policy), "curve": curve,
                  "seconds_per_update": seconds_per_update}
        # Saved before the run is finished in the checkpoint: a finished run has its policy folder.
        _save_run_policy(task, args, policy, config, name, seed, args.method_settings[name], result)
        return result

    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    runs = run_method_grid(checkpoint, seeds, args.methods,
                           prepare_seed=lambda seed: fit_sft_velocity(task, args, seed, checkpoint),
                           evaluate_start=start_results, train_and_evaluate=method_results, start_name=START_NAME)
    _gather_policies(task, args, checkpoint, runs, seeds, start_setting)
    results = {name: {"setting": args.method_settings.get(name), "runs": seed_runs}
               for name, seed_runs in runs.items()}
    results["sft"]["setting"] = dict(start_setting)
    for result in results.values():
        result["summary"] = _summarize(task, result["runs"])
    _plot(task, args.out, results)
    metrics = {
        "config": script_config(args),
        "seeds": seeds,  # the seed of each per_seed entry, in order
        "seconds": time.perf_counter() - started,
        "seconds_per_run": {name: [run.get("seconds") for run in r["runs"]] for name, r in results.items()},
        "seconds_per_update": {name: [run.get("seconds_per_update") for run in r["runs"]]
                               for name, r in results.items() if name != "sft"},
        "methods": {name: {"setting": r["setting"], **r["summary"]} for name, r in results.items()},
    }
    write_json(args.out / "metrics.json", metrics, indent=2)
    logger.shutdown()  # flushes TensorBoard's events, ends a W&B / MLflow run (nothing more for CSV)
    _print_table(task, title.format(seeds=args.seeds, iterations=args.iterations, seconds=metrics["seconds"]),
                 metrics["methods"], table_width)
    print(f"wrote {args.out / 'metrics.json'} and plots")
    return metrics


def _gather_policies(task: StrategyTask, args: argparse.Namespace, checkpoint: ExperimentCheckpoint,
                     runs: Mapping[str, list[dict]], seeds: Sequence[int], start_setting: Mapping[str, Any]) -> None:
    """Makes ``<out>/policies`` hold every finished run's policy: runs merged from other folders bring theirs.

    A missing SFT policy (a checkpoint from before policies were saved) is rebuilt from the cached
    SFT weights; a missing post-trained one cannot be, and is reported. Diverged runs have none.
    """
    for name, seed_runs in runs.items():
        for seed, result in zip(seeds, seed_runs):
            if result.get("diverged") or checkpoint.copy_merged(Path(POLICIES_FOLDER, f"{name}_seed{seed}")):
                continue
            if name == START_NAME:
                net = fit_sft_velocity(task, args, seed, checkpoint)
                _save_run_policy(task, args, make_chunk_policy(task, args, net, seed),
                                 chunk_policy_config(task, args, net, seed, "flow_sde"), name, seed, start_setting, result)
            else:
                print(f"no saved policy for {name} seed {seed}: it finished before policies were saved, and no "
                      f"--merge-from folder holds {POLICIES_FOLDER}/{name}_seed{seed}", flush=True)


def _print_table(task: StrategyTask, title: str, methods: Mapping[str, Mapping[str, Any]], width: int) -> None:
    names = task.names
    print(title)
    shifted = all("shifted_success" in summary for summary in methods.values())

    def number(statistics) -> str:
        return f"{statistics['mean']:11.2f}" if statistics["mean"] is not None else f"{'-':>11s}"

    print(f"{'method':{width}s} {'ID success':>11s} {'LEFT/RIGHT':>11s} {'entropy':>8s} {'Block-Left':>11s} "
          + (f"{'shifted':>11s} " if shifted else "") + f"{'KL to start':>11s}")
    for name, summary in methods.items():
        print(f"{name:{width}s} {summary['id_success']['mean']:11.2f} "
              f"{summary[names.left]['mean']:5.2f}/{summary[names.right]['mean']:.2f} "
              f"{summary[names.entropy]['mean']:8.2f} {summary['block_left_success']['mean']:11.2f} "
              + (number(summary["shifted_success"]) + " " if shifted else "")
              + number(summary["kl_to_start"]) + (f"  ({summary['diverged']} diverged)" if summary.get("diverged") else ""))
