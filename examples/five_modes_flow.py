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
  the frontier chose;

and, with ``--methods``, the scale-free methods at the library's one default (``DEFAULT_KL_BUDGET``
nats, ``DEFAULT_TRUST_REGION``; not tuned on this toy):

* ``tmpo_kl_budget``: ``TrajectoryMatchingLoss.recommended(..., kl_budget=...)``, one step per batch;
* ``tmpo_kl_budget_trust_region``: the same with the trust region and 4 epochs per batch;
* ``trajectory_balance``: ``TrajectoryBalanceLoss(..., kl_budget=...)`` on fresh groups;
* ``trajectory_balance_replay``: the same, each update adding 8 groups replayed from the last 64;
* ``reward_max_adaptive_kl``: ``FlowGRPOLoss`` with the KL in the reward, its coefficient adapted so
  that the KL to the start stays at the budget (PPO's rule).

``--kernels flow_sde memoryless`` runs every method once per transition kernel: ``flow_sde``
(Flow-SDE at ``--noise-level``, run names as above) and ``memoryless`` (``FlowSDE.memoryless()``,
run names such as ``tmpo_recommended@memoryless``).

Every anchored raw-reward setting (``tmpo_recommended``, anchored ``tmpo`` with ``standardize``
false, the KL-in-reward form) is scored against two predicted fixed points, both estimated from
``--reference-noises`` initial noises x ``--completions-per-noise`` completions of the starting
policy with the run's kernel (``torchrl_tmpo.metrics.predicted_fixed_point``): the marginal tilt
``pi_ref(x) exp(beta R(x)) / Z`` and the per-noise tilt (each initial noise's completions tilted
separately: the KL-regularized optimum over paths from a fixed initial-noise distribution). They
agree for a memoryless kernel; ``tv_to_marginal_tilt`` / ``tv_to_per_noise_tilt`` give the trained
mode mass's total-variation distance to each.

    python examples/five_modes_flow.py --out runs/five_modes            # the comparison
    python examples/five_modes_flow.py --kernels flow_sde memoryless --out runs/five_modes_kernels
    python examples/five_modes_flow.py --sweep --out runs/five_modes_sweep
    python examples/five_modes_flow.py --settings '[{"loss": "reward_max", "kernel": "outcome_density"}]'
    python examples/five_modes_flow.py --settings '{"rm_noise": {"loss": "reward_max", "kernel": "flow_noise"}}'
    python examples/five_modes_flow.py --device cuda --logger tensorboard --out runs/five_modes_gpu

``--settings`` takes a JSON list of settings (runs named ``sweep_0``, ``sweep_1``, ...) or a JSON
object name -> setting (runs named by its keys).

Writes ``metrics.json`` (``sweep.json`` with ``--sweep`` or ``--settings``), ``samples.png``,
``mode_mass.png`` and ``reward_vs_entropy.png`` to ``--out``, the curves (``--logger``: TorchRL's
CSV logs by default, or TensorBoard, W&B or MLflow, offline; per update ``<run>/seed<seed>/reward``
(the batch's mean reward) and ``loss``, per evaluation ``eval_reward`` and ``eval_mode_entropy``),
and ``checkpoint.pt`` every ``--checkpoint-every`` updates: ``--resume`` continues a killed run
where it stopped. ``--device`` places the velocity network, the samplers, their noise and the
batches (default: cuda when available). Each run's
record holds its ``name``, ``seed``, ``reward`` (mean reward), ``mode_entropy``, ``modes_kept``,
``kl_to_start``, ``seconds`` and ``seconds_per_update``.

Every post-trained policy is saved (``torchrl_tmpo.trainers.save_policy``, built by
``torchrl_tmpo.toys.toy_flow_policy``) to ``<out>/policies/<run>_seed<seed>/``, and the pre-trained
start (with the Flow-SDE kernel at ``--noise-level``) to ``<out>/policies/start_seed<seed>/``::

    from torchrl_tmpo.trainers import load_policy
    policy = load_policy("runs/five_modes/policies/tmpo_recommended_seed0")
    samples, transitions = policy.sample(batch_size=1000)  # samples [1000, 2]
"""

from __future__ import annotations

import argparse
import copy
import itertools
import json
import re
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from torchrl_tmpo.collectors import IndependentGroupCollector  # noqa: E402
from torchrl_tmpo.rewards import FivePeakReward  # noqa: E402
from torchrl_tmpo.metrics import MODE_KEPT_THRESHOLD, mode_mass, modes_kept, normalized_entropy  # noqa: E402
from torchrl_tmpo.metrics import mode_mass_total_variation, predicted_fixed_point  # noqa: E402
from torchrl_tmpo.modules import FlowSampler, FlowSDE, MLPVelocity  # noqa: E402
from torchrl_tmpo.objectives import fit_flow_matching  # noqa: E402
from torchrl_tmpo.objectives.functional import kl_budget_temperature  # noqa: E402
from torchrl_tmpo.objectives.trajectory_matching import RECOMMENDED_BETA  # noqa: E402
from torchrl_tmpo.experiments import ExperimentCheckpoint, add_script_arguments, method_loss, save_figure  # noqa: E402
from torchrl_tmpo.experiments import method_replay_buffer  # noqa: E402
from torchrl_tmpo.objectives import DEFAULT_KL_BUDGET, DEFAULT_TRUST_REGION  # noqa: E402
from torchrl_tmpo.experiments import add_device_arguments, add_logger_argument, make_logger  # noqa: E402
from torchrl_tmpo.experiments import script_config, write_json  # noqa: E402
from torchrl_tmpo.experiments.device import seeded_generator, to_device  # noqa: E402
from torchrl_tmpo.toys import toy_flow_policy  # noqa: E402
from torchrl_tmpo.trainers import replay_train_step, save_policy, train_step  # noqa: E402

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
    # The scale-free methods at the library's one default (not tuned on this toy).
    "tmpo_kl_budget": {"loss": "tmpo_recommended", "kl_budget": DEFAULT_KL_BUDGET},
    "tmpo_kl_budget_trust_region": {"loss": "tmpo_recommended", "kl_budget": DEFAULT_KL_BUDGET,
                                    "trust_region": DEFAULT_TRUST_REGION, "num_epochs": TOY_EPOCHS},
    "trajectory_balance": {"loss": "trajectory_balance", "kl_budget": DEFAULT_KL_BUDGET},
    "trajectory_balance_replay": {"loss": "trajectory_balance", "kl_budget": DEFAULT_KL_BUDGET,
                                  "replay": {"capacity": 64, "groups": 8}},
    "reward_max_adaptive_kl": {"loss": "reward_max", "kl_target": DEFAULT_KL_BUDGET},
}
DEFAULT_METHODS = ("tmpo", "tmpo_anchored", "tmpo_recommended", "reward_max", "reward_max_kl")
# The setting keys this script reads itself (the rest go to torchrl_tmpo.experiments.method_loss).
SCRIPT_KEYS = ("kernel", "score_reduction", "num_epochs", "group_size", "replay")
KERNELS = ("flow_sde", "memoryless")  # --kernels: the main comparison's transition kernels
DEFAULT_KERNEL = "flow_sde"  # its runs keep the bare method names
REFERENCE_CHUNK = 50_000  # reference samples per sampler call of the predicted fixed points
# Below this many effective completions per initial noise the per-noise estimate is flagged: it is
# then nearer the best-of-M distribution than the per-noise tilt.
MIN_EFFECTIVE_COMPLETIONS = 5.0
POLICIES_FOLDER = "policies"  # <out>/policies/<run>_seed<seed>: the saved final policies
START_NAME = "start"
POLICY_BUILDER = "torchrl_tmpo.toys:toy_flow_policy"
RUN_NAME = re.compile(r"[A-Za-z0-9_.@+=-]+")  # --settings names: they name folders


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_script_arguments(parser, out=Path("runs/five_modes"), updates=300, groups=8, group_size=16,
                         steps=(10, "denoising steps (all stochastic)"), beta=1.0, noise_level=(0.7, "Flow-SDE a"),
                         lr=(3e-3, "Adam learning rate (the frontier's; 1e-3 before 0.6)"), pretrain_updates=1500,
                         broad_std=(0.8, "std of the pre-training Gaussian"), eval_samples=4000, eval_every=25,
                         seed=0)
    parser.add_argument("--methods", nargs="+", choices=list(METHODS), default=list(DEFAULT_METHODS),
                        help="the compared methods (default: the README's five)")
    parser.add_argument("--kernels", nargs="+", choices=KERNELS, default=[DEFAULT_KERNEL],
                        help="run every method once per kernel: flow_sde (Flow-SDE at --noise-level), memoryless "
                             "(FlowSDE.memoryless(), a = sqrt(2)); runs other than flow_sde are named method@kernel")
    # At beta 20 the per-noise estimate needs thousands of completions per noise: with M = 50 it is
    # close to the best-of-50 distribution (TV 0.37 from the marginal tilt with the memoryless kernel,
    # where the two are equal); M = 5000 leaves about 0.01-0.02.
    add_script_arguments(parser, reference_noises=(40, "N, initial noises of the predicted fixed points"),
                         completions_per_noise=(5000, "M, reference completions of each initial noise"))
    parser.add_argument("--sweep", action="store_true", help="run the setting sweep instead")
    parser.add_argument("--settings", type=str, default=None,
                        help='run these settings instead: a JSON list such as \'[{"loss": "tmpo", '
                             '"target": "anchored", "kernel": "outcome_density"}]\' (runs sweep_0, sweep_1, ...) '
                             'or a JSON object name -> setting such as \'{"rm": {"loss": "reward_max"}}\'')
    add_device_arguments(parser)
    add_logger_argument(parser)
    ExperimentCheckpoint.add_arguments(parser, every=50)
    args = parser.parse_args()
    if args.settings is not None:
        try:
            named_settings(json.loads(args.settings))
        except (ValueError, TypeError) as error:
            parser.error(f"--settings: {error}")
    return args


def named_settings(settings: list | dict) -> list[tuple[str, str, dict]]:
    """``(checkpoint run, name, setting)`` of each ``--settings`` entry, in order.

    A list's entries are the runs ``"sweep {i}"`` (the checkpoint's names since the sweep existed),
    named ``sweep_{i}``; an object's keys name its runs (and their checkpoint entries).
    """
    if isinstance(settings, dict):
        entries = [(name, name, setting) for name, setting in settings.items()]
    elif isinstance(settings, list):
        entries = [(f"sweep {index}", f"sweep_{index}", setting) for index, setting in enumerate(settings)]
    else:
        raise TypeError(f"expected a JSON list of settings or an object name -> setting, got {type(settings).__name__}")
    for _, name, setting in entries:
        if not RUN_NAME.fullmatch(name):
            raise ValueError(f"the run name {name!r} may only hold letters, digits and _ . @ + = - (it names a folder)")
        if not isinstance(setting, dict) or "loss" not in setting:
            raise ValueError(f"the setting of {name!r} must be an object with a 'loss' key, got {setting!r}")
    return entries


def pretrain(args) -> MLPVelocity:
    """Flow-matching BC on N(0, broad_std^2 I): the shared starting policy."""
    torch.manual_seed(args.seed)
    net = MLPVelocity(event_dim=2, hidden=128).to(args.device)
    # The data is drawn on the CPU (the same points on every device) and fitted on --device.
    fit_flow_matching(net, lambda n: to_device(args.broad_std * torch.randn(n, 2), args.device),
                      updates=args.pretrain_updates, progress=True)
    return net


def policy_config(kernel: str, args, reduction: str) -> dict:
    """The ``toy_flow_policy`` keyword arguments (JSON data) of a run's policy."""
    return {"event_dim": 2, "hidden": 128, "kernel": kernel, "noise_level": args.noise_level, "num_steps": args.steps,
            "reduction": reduction, "noise_hidden": 32, "sigma_min": 0.02, "sigma_max": 0.3}


def make_sampler(net: MLPVelocity, kernel: str, args, reduction: str):
    """A copy of ``net`` under ``kernel`` (``torchrl_tmpo.toys.TOY_FLOW_KERNELS``), on ``--device``."""
    return toy_flow_policy(**policy_config(kernel, args, reduction), velocity_net=copy.deepcopy(net)).to(args.device)


def save_run_policy(args, sampler, name: str, setting: dict, result: dict) -> None:
    """Writes ``<out>/policies/<name>_seed<seed>/`` with the run's scalar results as metadata."""
    config = policy_config(setting.get("kernel", DEFAULT_KERNEL), args, setting.get("score_reduction", "sum"))
    metrics = {key: value for key, value in result.items() if value is None or isinstance(value, (int, float))}
    save_policy(args.out / POLICIES_FOLDER / f"{name}_seed{args.seed}", sampler, builder=POLICY_BUILDER,
                config=config, metadata={"method": name, "seed": args.seed, "setting": setting, "metrics": metrics})


def loss_setting(setting: dict, args) -> dict:
    """The setting in ``method_loss``'s keys: the script's defaults filled in, its own keys translated.

    ``tmpo`` takes ``beta`` from ``--beta`` and ``standardize`` true unless given; a zero or None
    ``kl_to_ref_coeff`` means no term (so no anchoring); ``score_reduction`` (read by the sampler
    too) becomes the loss's ``loss_kwargs["score_reduction"]``, ``sum`` unless given.
    """
    translated = {key: value for key, value in setting.items() if key != "score_reduction"}
    if not translated.get("kl_to_ref_coeff"):
        translated.pop("kl_to_ref_coeff", None)
    if setting["loss"] == "tmpo":
        translated.setdefault("beta", args.beta)
        translated.setdefault("standardize", True)
    loss_kwargs = dict(setting.get("loss_kwargs") or {})
    if "score_reduction" in loss_kwargs:
        raise ValueError("give score_reduction as the setting's own key, not in loss_kwargs: the sampler reads it too.")
    translated["loss_kwargs"] = {**loss_kwargs, "score_reduction": setting.get("score_reduction", "sum")}
    return translated


def make_loss(setting: dict, sampler: FlowSampler, args):
    """The setting's loss on ``sampler``, anchored (where it anchors) at a frozen copy of it."""
    return method_loss(loss_setting(setting, args), sampler, copy.deepcopy(sampler), script_keys=SCRIPT_KEYS)


@torch.no_grad()
def evaluate(sampler: FlowSampler, reward: FivePeakReward, args, generator, start_sampler=None) -> dict:
    samples, transitions = sampler.sample(batch_size=args.eval_samples, generator=generator)
    mass = mode_mass(reward.mode_of(samples, MODE_RADIUS), reward.num_modes)
    # The path KL to the policy before post-training, nats per sample (Monte Carlo over the evaluated paths).
    # None for the outcome-density policy: its score is the outcome's, not a path's.
    kl = {} if start_sampler is None else {"kl_to_start": None if not isinstance(sampler, FlowSampler) else
                                           (transitions["log_prob"] - start_sampler.log_prob(transitions))
                                           .sum(-1).mean().item()}
    return {**kl,
        "mode_mass": mass.tolist(),
        "mode_entropy": normalized_entropy(mass).item(),
        "reward": reward(samples).mean().item(),
        "modes_kept": modes_kept(mass),
        "samples": samples[:600].tolist(),
    }


def post_train(setting: dict, net: MLPVelocity, reward: FivePeakReward, args, checkpoint: ExperimentCheckpoint,
               run: str, logger, name: str) -> dict:
    """One run (``run`` in the checkpoint), logged as ``<name>/seed<seed>/<key>``."""
    torch.manual_seed(args.seed + 1)
    sampler = make_sampler(net, setting.get("kernel", "flow_sde"), args, setting.get("score_reduction", "sum"))
    start_sampler = copy.deepcopy(sampler)  # what kl_to_start measures against
    loss = make_loss(setting, sampler, args)
    optimizer = torch.optim.Adam(loss.parameters(), lr=args.lr)
    replay_buffer = method_replay_buffer(setting, seed=args.seed + 5, device=args.device)
    generator = seeded_generator(args.seed + 2, args.device)  # the samplers draw their noise on their device
    eval_generator = seeded_generator(args.seed + 3, args.device)
    logged = f"{name}/seed{args.seed}"
    group_size = setting.get("group_size", args.group_size)
    num_groups = max(1, args.groups * args.group_size // group_size)  # same samples per update
    history = {"update": [], "mode_mass": [], "reward": [], "mode_entropy": []}
    snapshots, seconds, first_update = {}, 0.0, 0
    if (saved := checkpoint.progress(run)) is not None:
        state, first_update = saved["state"], saved["iteration"]
        loss.load_state_dict(state["loss"]), optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"]), eval_generator.set_state(state["eval_generator"])
        history, snapshots, seconds, result = state["history"], state["snapshots"], state["seconds"], state["result"]
        if replay_buffer is not None:
            replay_buffer.load_state_dict(state["replay_buffer"])
        checkpoint.restore_random_state(run)
    # The collector draws from `generator` (saved with the run), so a resumed run continues its stream.
    batches = iter(IndependentGroupCollector(sampler, reward, num_groups, group_size, generator=generator,
                                             total_groups=max(args.updates - first_update, 1) * num_groups))
    start = time.perf_counter() - seconds
    for update in tqdm(range(first_update, args.updates + 1), desc=run, leave=False, disable=None):
        if update % args.eval_every == 0 or update == args.updates:
            result = evaluate(sampler, reward, args, eval_generator, start_sampler)
            history["update"].append(update)
            for key in ("mode_mass", "reward", "mode_entropy"):
                history[key].append(result[key])
            if update in (0, args.updates // 3, args.updates):
                snapshots[update] = result["samples"]
            logger.log_scalar(f"{logged}/eval_reward", result["reward"], step=update)
            logger.log_scalar(f"{logged}/eval_mode_entropy", result["mode_entropy"], step=update)
        if update == args.updates:
            break
        batch = next(batches)
        if replay_buffer is None:
            out = train_step(loss, optimizer, batch, num_epochs=setting.get("num_epochs", 1))
        else:  # the fresh groups and groups replayed from past batches
            out = replay_train_step(loss, optimizer, batch, replay_buffer, num_epochs=setting.get("num_epochs", 1))
        logger.log_scalar(f"{logged}/reward", batch["trajectories", "episode_reward"].mean().item(), step=update)
        logger.log_scalar(f"{logged}/loss", out["loss"].item(), step=update)
        checkpoint.save_progress(run, update + 1, {
            **({} if replay_buffer is None else {"replay_buffer": replay_buffer.state_dict()}),
            "loss": loss.state_dict(), "optimizer": optimizer.state_dict(), "generator": generator.get_state(),
            "eval_generator": eval_generator.get_state(), "history": history, "snapshots": snapshots,
            "seconds": time.perf_counter() - start, "result": result})
    final = {key: value for key, value in result.items() if key != "samples"}
    seconds = time.perf_counter() - start
    return sampler, {"setting": setting, **final, "seconds": seconds,
                     "seconds_per_update": seconds / max(args.updates, 1), "history": history, "snapshots": snapshots}


def run_once(checkpoint: ExperimentCheckpoint, run: str, setting: dict, net, reward, args, logger,
             name: str | None = None) -> dict:
    """``post_train`` unless the checkpoint holds the run's results already; the policy goes to ``policies/``.

    A computed run's policy is saved before the run is finished in the checkpoint (so a resumed
    experiment has it); a run merged from another ``--out`` (``--merge-from``) brings its folder.
    """
    name = name or run
    folder = Path(POLICIES_FOLDER, f"{name}_seed{args.seed}")
    if (result := checkpoint.finished(run)) is None:
        sampler, result = post_train(setting, net, reward, args, checkpoint, run, logger, name)
        save_run_policy(args, sampler, name, setting, result)
        checkpoint.finish(run, result)
    elif checkpoint.copy_merged(folder) is None:
        print(f"no saved policy for {name}: it finished before policies were saved, and no --merge-from folder "
              f"holds {folder}", flush=True)
    return {"name": name, "seed": args.seed, **result}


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


def fixed_point_beta(setting: dict) -> float | None:
    """The beta of the fixed point ``pi_ref exp(beta R)`` an anchored raw-reward setting aims at, else None.

    ``tmpo_recommended`` (its ``beta``, ``RECOMMENDED_BETA`` by default), anchored ``tmpo`` with
    raw rewards, and the KL-in-reward form (``beta = 1 / coefficient``). None for the rest, and for
    a setting whose temperature is solved per batch (``kl_budget``) or adapted (``kl_target``).
    """
    if setting.get("kl_budget") is not None or setting.get("kl_target") is not None:
        return None
    if setting.get("kl_in_reward_coeff"):
        return 1.0 / setting["kl_in_reward_coeff"]
    if setting["loss"] == "tmpo" and setting.get("target") == "anchored" and not setting.get("standardize", True):
        return setting["beta"]
    if setting["loss"] == "tmpo_recommended":
        return setting.get("beta", (setting.get("loss_kwargs") or {}).get("beta", RECOMMENDED_BETA))
    return None


@torch.no_grad()
def reference_draw(kernel: str, net: MLPVelocity, reward: FivePeakReward, args) -> tuple[torch.Tensor, torch.Tensor]:
    """Rewards and modes ``[N, M]`` of the starting policy: ``M`` completions of each of ``N`` initial noises."""
    sampler = make_sampler(net, kernel, args, "sum")
    generator = seeded_generator(args.seed + 4, args.device)
    num_noises, completions = args.reference_noises, args.completions_per_noise
    initial = torch.randn(num_noises, 2, generator=generator, dtype=sampler.times.dtype,  # the toy's 2-D event
                          device=sampler.times.device)
    rewards, modes = [], []
    for noise in initial.repeat_interleave(completions, dim=0).split(REFERENCE_CHUNK):  # row n * M + m: noise n
        samples, _ = sampler.sample(batch_size=len(noise), noise=noise, generator=generator)
        rewards.append(reward(samples))
        modes.append(reward.mode_of(samples, MODE_RADIUS))
    return torch.cat(rewards).reshape(num_noises, completions), torch.cat(modes).reshape(num_noises, completions)


def predicted_fixed_points(setting: dict, reference_draws: dict, net: MLPVelocity, reward: FivePeakReward,
                           args) -> dict | None:
    """Both predicted fixed points of an anchored raw-reward setting (None for other settings).

    ``marginal_tilt``: ``pi_ref(x) exp(beta R(x)) / Z``, one softmax over all ``N x M`` reference
    samples; ``per_noise_tilt``: each initial noise's ``M`` completions tilted among themselves,
    ``1 / N`` per noise (the optimum over paths from a fixed initial-noise distribution). For the
    KL-in-reward form the optimum is the same with ``beta = 1 / coefficient``. The top-level
    ``mode_mass``, ``reward``, ``modes_kept`` and ``mode_entropy`` repeat the marginal tilt's (the
    single prediction of earlier versions, which ``examples/frontier.py`` reads).
    ``reference_draws`` caches the draw per kernel: every setting is scored against the same one.
    """
    budget = setting.get("kl_budget", setting.get("kl_target"))
    beta = fixed_point_beta(setting)
    if beta is None and budget is None:
        return None
    kernel = setting.get("kernel", DEFAULT_KERNEL)
    if kernel not in reference_draws:
        reference_draws[kernel] = reference_draw(kernel, net, reward, args)
    rewards, modes = reference_draws[kernel]
    if beta is None:  # a KL budget (or the adaptive KL's target): the population tilt that far from the start
        flat = rewards.reshape(1, -1).double()
        beta = kl_budget_temperature(flat, torch.zeros_like(flat), budget)[0].item()
    out = {"beta": beta, "reference_noises": args.reference_noises,
           "completions_per_noise": args.completions_per_noise}
    for name, per_noise in (("marginal_tilt", False), ("per_noise_tilt", True)):
        point = predicted_fixed_point(rewards, modes, beta, reward.num_modes, per_noise=per_noise)
        out[name] = {"mode_mass": point["mode_mass"].tolist(), "reward": point["reward"].item(),
                     "modes_kept": modes_kept(point["mode_mass"]),
                     "mode_entropy": normalized_entropy(point["mode_mass"]).item(),
                     "kl_to_reference": point["kl_to_reference"].item(),
                     "effective_sample_size": point["effective_sample_size"].item(),
                     "effective_completions_per_noise": point["effective_completions_per_noise"].item()}
    out.update({key: out["marginal_tilt"][key] for key in ("mode_mass", "reward", "modes_kept", "mode_entropy")})
    return out


def score_against_predictions(result: dict, predicted: dict | None) -> dict:
    """``result`` with its predictions and the TV distance of its final mode mass to each (None without)."""
    result["predicted_fixed_point"] = predicted
    for name in ("marginal_tilt", "per_noise_tilt"):
        result[f"tv_to_{name}"] = (None if predicted is None else
                                   mode_mass_total_variation(result["mode_mass"], predicted[name]["mode_mass"]))
    return result


def describe(setting: dict) -> str:
    """A compact label of a setting."""
    return ",".join(f"{k}={v}" for k, v in setting.items() if k != "loss") or setting["loss"]


SUMMARY_KEYS = ("modes_kept", "reward", "mode_entropy", "mode_mass", "kl_to_start", "tv_to_marginal_tilt",
                "tv_to_per_noise_tilt")


def comparison_runs(methods: list[str], kernels: list[str]) -> dict[str, tuple[str, str, dict]]:
    """Run name -> (method, kernel, setting): every method once per kernel.

    The default kernel's runs keep the method's name and setting (so earlier checkpoints and
    tables stay valid); the others are ``method@kernel`` with ``kernel`` in the setting.
    """
    runs = {}
    for kernel in dict.fromkeys(kernels):
        for method, setting in ((name, METHODS[name]) for name in methods):
            if kernel == DEFAULT_KERNEL:
                runs[method] = (method, kernel, setting)
            else:
                runs[f"{method}@{kernel}"] = (method, kernel, {**setting, "kernel": kernel})
    return runs


def describe_distances(result: dict) -> str:
    if result.get("predicted_fixed_point") is None:
        return ""
    return (f"  TV to marginal tilt {result['tv_to_marginal_tilt']:.3f}, "
            f"to per-noise tilt {result['tv_to_per_noise_tilt']:.3f}")


def print_kernel_table(results: dict) -> None:
    """Method, kernel, modes kept, reward and the TV distance to each predicted fixed point."""
    width = max(len(result["method"]) for result in results.values())
    print(f"  {'method':<{width}} {'kernel':<11} {'kept':>4} {'reward':>7} {'entropy':>7} {'KL to start':>11} "
          f"{'TV marginal':>12} {'TV per-noise':>13}")
    for result in results.values():
        tv = [f"{result[key]:.3f}" if result[key] is not None else "-"
              for key in ("tv_to_marginal_tilt", "tv_to_per_noise_tilt")]
        kl = f"{result['kl_to_start']:.2f}" if result.get("kl_to_start") is not None else "-"
        print(f"  {result['method']:<{width}} {result['kernel']:<11} {result['modes_kept']:>4} {result['reward']:>7.3f} "
              f"{result['mode_entropy']:>7.2f} {kl:>11} {tv[0]:>12} {tv[1]:>13}")


def main() -> None:
    args = parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    reward = FivePeakReward.ring()
    logger = make_logger(args, args.out, "five_modes_flow")
    checkpoint = ExperimentCheckpoint.from_args(args, args.out, logger)
    net = MLPVelocity(event_dim=2, hidden=128)
    net.load_state_dict(checkpoint.cache("pretrained", lambda: pretrain(args).state_dict()))
    save_run_policy(args, make_sampler(net, DEFAULT_KERNEL, args, "sum"), START_NAME,
                    {"loss": "flow-matching BC only", "kernel": DEFAULT_KERNEL}, {})
    config = script_config(args)
    if args.sweep or args.settings:
        entries = named_settings(json.loads(args.settings) if args.settings else sweep_settings())
        rows, reference_draws = [], {}
        for run, name, setting in entries:
            result = run_once(checkpoint, run, setting, net, reward, args, logger, name)
            result.pop("snapshots")
            score_against_predictions(result, predicted_fixed_points(setting, reference_draws, net, reward, args))
            rows.append(result)
            print(f"{setting['loss']:<10} {describe(setting):<90} kept {result['modes_kept']}  "
                  f"entropy {result['mode_entropy']:.2f}  reward {result['reward']:.3f}"
                  f"{describe_distances(result)}", flush=True)
        # "Within 10% of reward-max": against reward-max with the same kernel (the kernel's
        # noise sets how tightly samples sit on a peak, so rewards differ across kernels).
        # Plain reward-max only: a KL-anchored reward_max row is a baseline, not the reference (the best of them).
        best_reward_max = {}
        for r in rows:
            setting = r["setting"]
            if setting["loss"] == "reward_max" and not setting.get("kl_to_ref_coeff") and not setting.get("kl_target"):
                kernel = setting.get("kernel", "flow_sde")
                best_reward_max[kernel] = max(best_reward_max.get(kernel, float("-inf")), r["reward"])
        for row in rows:
            reference = best_reward_max.get(row["setting"].get("kernel", "flow_sde"), float("nan"))
            row["keeps_modes_at_90pct_reward"] = row["modes_kept"] == 5 and row["reward"] >= 0.9 * reference
        write_json(args.out / "sweep.json", {"config": config, "rows": rows})
        logger.shutdown()
        plot_reward_vs_entropy(rows, args.out, lambda row: describe(row["setting"]))
        winners = [describe(r["setting"]) for r in rows if r["keeps_modes_at_90pct_reward"]]
        print(f"reward-max reward per kernel {best_reward_max}; settings keeping all 5 modes at >= 90% of it: "
              f"{len(winners)}")
        for winner in winners:
            print("  ", winner)
        return

    runs = comparison_runs(args.methods, args.kernels)
    results, reference_draws = {}, {}
    for run, (method, kernel, setting) in runs.items():
        results[run] = run_once(checkpoint, run, setting, net, reward, args, logger)
        results[run].update(method=method, kernel=kernel)
        score_against_predictions(results[run], predicted_fixed_points(setting, reference_draws, net, reward, args))
    plot_comparison(results, reward, args.out)
    plot_reward_vs_entropy([{**result, "run": run} for run, result in results.items()], args.out,
                           lambda row: row["run"])
    metrics = {"config": config, "peak_heights": reward.heights.tolist(), "mode_radius": MODE_RADIUS}
    for run, result in results.items():
        metrics[run] = {k: v for k, v in result.items() if k != "snapshots"}
    metrics["kernels"] = {kernel: {
        "transition": "FlowSDE",
        "noise_level": args.noise_level if kernel == "flow_sde" else FlowSDE.MEMORYLESS_NOISE_LEVEL,
        "methods": {method: {"run": run, **{key: results[run].get(key) for key in SUMMARY_KEYS}}
                    for run, (method, run_kernel, _) in runs.items() if run_kernel == kernel},
    } for kernel in args.kernels}
    write_json(args.out / "metrics.json", metrics)
    logger.shutdown()
    print(f"five modes on a ring, heights {[round(h, 2) for h in reward.heights.tolist()]}, {args.updates} updates, "
          f"groups {args.groups} x {args.group_size}")
    for run, result in results.items():
        print(f"  {run:<28} mode mass {[round(m, 3) for m in result['mode_mass']]}  kept {result['modes_kept']}/5  "
              f"entropy {result['mode_entropy']:.2f}  reward {result['reward']:.3f}  ({result['seconds']:.0f} s)")
        if (predicted := result["predicted_fixed_point"]) is not None:
            for name in ("marginal_tilt", "per_noise_tilt"):
                point = predicted[name]
                print(f"  {'':<28}   predicted {name:<15} {[round(m, 3) for m in point['mode_mass']]}  "
                      f"kept {point['modes_kept']}/5  reward {point['reward']:.3f}  (beta {predicted['beta']:g}, "
                      f"effective samples {point['effective_sample_size']:.0f})")
            effective = predicted["per_noise_tilt"]["effective_completions_per_noise"]
            if effective < MIN_EFFECTIVE_COMPLETIONS:
                print(f"  {'':<28}   (only {effective:.1f} effective completions per noise: the per-noise estimate "
                      f"is biased towards the reference; raise --completions-per-noise)")
    print_kernel_table(results)
    print(f"  wrote {args.out}/metrics.json, samples.png, mode_mass.png, reward_vs_entropy.png")



if __name__ == "__main__":
    main()
