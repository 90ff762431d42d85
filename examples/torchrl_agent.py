"""An existing TorchRL agent post-trained with trajectory matching, Flow-GRPO and PPO: same checkpoint, same env steps.

A standard TorchRL continuous-control agent (``ProbabilisticActor`` over an MLP +
``NormalParamExtractor`` + ``TanhNormal``, built by the library's
:func:`~torchrl_tmpo.modules.tanh_normal_mlp_actor`, a ``ValueOperator`` critic) on MuJoCo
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
   * ``flow_grpo_kl``: the same with Flow-GRPO's KL term to the pre-trained policy
     (``kl_to_ref_coeff=--kl-coeff``, the mean per-transition KL);
   * ``ppo``: ``ClipPPOLoss(actor, critic)`` with GAE (continuing the pre-training recipe);
   * not run by default: ``matching_budget`` (``kl_budget=--kl-budget`` instead of ``beta``),
     ``matching_budget_trust_region`` (and ``trust_region=--trust-region``),
     ``trajectory_balance`` (``TrajectoryBalanceLoss``, ``kl_budget``) and
     ``flow_grpo_adaptive_kl`` (the KL folded into the reward, its coefficient adapted to
     ``kl_target=--kl-budget``).

   The grouped losses collect through ``GroupedCollector`` (G groups of K episodes, each
   group from one shared reset); PPO through TorchRL's ``Collector`` with the same G x K envs
   and ``frames_per_batch = G x K x T`` (G x K episodes from seeded resets). Everything else is
   shared: the batch size, the optimizer (Adam, ``--lr``), ``--epochs`` passes of
   ``--minibatches`` minibatches over each batch (groups for the grouped losses, frames for
   PPO), gradient clipping, the evaluation.

Every loss is a method setting in the language of :func:`torchrl_tmpo.experiments.method_loss`
(``matching`` is ``{"loss": "tmpo_recommended", "beta": --beta}``, ``flow_grpo`` is
``{"loss": "reward_max"}``, ``flow_grpo_kl`` is ``{"loss": "reward_max", "kl_to_ref_coeff":
--kl-coeff}``, ...; ``{"loss": "ppo"}`` is ``ClipPPOLoss``). ``--settings`` adds named ones, a JSON
dict name -> setting, run by naming them in ``--losses`` (without ``--losses``, the settings' names
are run)::

    python examples/torchrl_agent.py --losses ppo kl1 --settings \
        '{"kl1": {"loss": "reward_max", "kl_to_ref_coeff": 1.0, "epochs": 1}}'

Beside ``method_loss``'s keys, a setting may hold the script's own ``epochs`` (or ``num_epochs``)
and ``minibatches`` (for that method instead of ``--epochs`` / ``--minibatches``) and ``replay``
(``{"capacity": C, "groups": n}``, :func:`torchrl_tmpo.experiments.method_replay_buffer`; grouped
losses only): after the reference log-densities (and a trust region's collecting moments) are
cached on the fresh batch, ``n`` groups drawn from the last ``C`` collected ones (not counting
this batch) are appended to it, and the epochs x minibatches run over the G + n groups, as
:func:`torchrl_tmpo.trainers.replay_train_step` does with one minibatch. ``{"loss": "ppo"}``
takes only ``epochs`` / ``num_epochs`` and ``minibatches``. A key that no one reads is refused
before anything runs, with an error naming it.

``--beta`` is on the reward's own scale. The library's ``RECOMMENDED_BETA`` (1.0) was chosen for
WallDetour's 0-1 rewards; HalfCheetah's returns over T = 200 steps differ by tens within a
group, so ``exp(R)`` puts all of the target's mass on the best episode of each group. The
shared ``--epochs`` x ``--minibatches`` steps per batch (PPO's habit) also differ from the
one step per batch ``recommended`` was tuned with; the loss is what varies here. The default 0.1
(``beta x`` the within-group spread of order 1) was chosen on the tuning seed 100
(``--first-seed 100 --seeds 1 --iterations 30 --losses matching``; the reported seeds are 0-2)
over 0.03, whose training return stayed flat (256 -> ~280, against ~330 for 0.1); larger
values were not run to the end (the CPU was shared).

``--kl-coeff`` (default 0.04) is Flow-GRPO's published KL coefficient (beta = 0.04), for a term
of the same form as here: the mean per-transition KL to the reference beside a clipped
surrogate on group-standardized advantages. It was not tuned on HalfCheetah (the KL here is
summed over the 6 action dimensions, where Flow-GRPO averages over latent elements, so it weighs
more than in images); a benchmark sweeps it through ``--settings``.

    python examples/torchrl_agent.py --out runs/torchrl_agent            # 3 seeds x 3 losses, ~30 min on 2 cores
    python examples/torchrl_agent.py --quick --out runs/torchrl_agent_quick
    python examples/torchrl_agent.py --device cuda --logger tensorboard --out runs/torchrl_agent_gpu

Writes ``metrics.json`` (per loss: its ``setting``; return before / after post-training with the
stochastic policy and with its mode, mean and spread over seeds and per seed; ``kl_to_start``
and ``policy_entropy`` (below); seconds per iteration; env steps; ``per_seed``, the per-seed
values of ``stochastic_return_after``, ``kl_to_start``, ``policy_entropy`` and
``seconds_per_iteration``; ``return_after``, the stochastic return after (the same entry as
``stochastic.after``); and, beside ``losses``, a ``pretrained`` row, the same for the pre-trained
policy, whose ``kl_to_start`` is 0), ``return_curves.png`` (training-batch return per loss, mean and spread
over seeds, and the pre-training curve), the curves (``--logger``: TorchRL's CSV logs by default, or
TensorBoard, W&B or MLflow, offline; ``pretrain/seed<seed>/return`` per pre-training batch,
``<loss>/seed<seed>/return`` and ``loss`` per post-training batch), ``checkpoint.pt`` (every
``--checkpoint-every`` iterations; ``--resume`` continues a killed run), and the policies.
``--device`` places the actor, the critic, the losses and the batches (default: cuda when available);
the MuJoCo envs and their ``ObservationNorm`` stay on the CPU (TorchRL's ``Collector`` and
``rollout`` cast between the two; the grouped collector's policy acts through
``torchrl_tmpo.experiments.device.act_on_device``).

Both diagnostics are measured on the evaluation episodes of the policy itself (its stochastic
rollouts from the ``--eval-episodes`` fixed resets), from the pre-tanh ``Normal(loc, scale)`` of
each step (the ``TanhNormal`` is that Normal pushed through ``tanh``):

* ``kl_to_start``: KL(post-trained || pre-trained) in nats per episode, the exact per-step KL
  (``torch.distributions.kl_divergence`` of the two Normals, summed over the action dimensions)
  summed over the T steps, averaged over the episodes (:func:`torchrl_tmpo.modules.episode_kl`;
  a KL is invariant under the shared ``tanh``, so this is the TanhNormal policies' KL);
* ``policy_entropy``: a diversity measure, the mean over the visited states of the pre-tanh
  Normal's entropy in nats (summed over the action dimensions; the ``tanh`` Jacobian left out).

Policies: each post-trained actor is saved as ``<out>/policies/<loss>_seed<seed>/`` and each
pre-trained one as ``<out>/policies/pretrained_seed<seed>/``
(:func:`torchrl_tmpo.trainers.save_policy`: safetensors weights and a ``policy.json`` naming
``torchrl_tmpo.modules:tanh_normal_mlp_actor``, with metadata ``method``, ``seed``, ``setting``,
``metrics``). The saved actor normalizes observations itself (the ``ObservationNorm`` statistics
are buffers of its first layer), so it acts on raw gymnasium observations::

    from torchrl_tmpo.trainers import load_policy
    actor = load_policy("runs/torchrl_agent/policies/ppo_seed0")
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):  # the mode (RANDOM: a sample)
        action = actor(TensorDict({"observation": torch.as_tensor(obs, dtype=torch.float32)}, []))["action"]

(``obs`` a raw ``gymnasium.make("HalfCheetah-v5")`` observation). Training keeps the
env's ``ObservationNorm`` (the critic reads the normalized observations too, and the collected
batches hold them), with the actor's own normalization left at the identity (loc 0, scale 1:
exact); the saved copy carries the statistics instead, which computes the same float
operations as the transform, so it acts exactly as the trained actor behind the env.
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import re
import time
from pathlib import Path

import gymnasium
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.envs import Compose, DoubleToFloat, ExplorationType, ObservationNorm, TransformedEnv  # noqa: E402
from torchrl.envs.utils import set_exploration_type  # noqa: E402
from torchrl.modules import MLP, ProbabilisticActor, ValueOperator  # noqa: E402
from torchrl.objectives import ClipPPOLoss  # noqa: E402
from torchrl.objectives.value import GAE  # noqa: E402
from torchrl.record.loggers import Logger  # noqa: E402
from tqdm import tqdm  # noqa: E402

from torchrl_tmpo.objectives import DEFAULT_KL_BUDGET, DEFAULT_TRUST_REGION  # noqa: E402
from torchrl_tmpo.collectors import GroupedCollector  # noqa: E402
from torchrl_tmpo.envs import GymnasiumGroupEnv  # noqa: E402
from torchrl_tmpo.modules import DistributionActor, ObservationNormalization, episode_kl  # noqa: E402
from torchrl_tmpo.modules import pre_tanh_normal, tanh_normal_mlp_actor  # noqa: E402
from torchrl_tmpo.experiments import ExperimentCheckpoint, add_script_arguments, method_loss  # noqa: E402
from torchrl_tmpo.experiments import method_replay_buffer, save_figure  # noqa: E402
from torchrl_tmpo.experiments import add_device_arguments, add_logger_argument, make_logger  # noqa: E402
from torchrl_tmpo.experiments import script_config, seed_statistics, write_json  # noqa: E402
from torchrl_tmpo.experiments.device import act_on_device, same_device, to_device  # noqa: E402
from torchrl_tmpo.trainers import save_policy, total_loss  # noqa: E402
from torchrl_tmpo.trainers.saved_policy import POLICY_FILE  # noqa: E402

LOSSES = ("matching", "matching_budget", "matching_budget_trust_region", "trajectory_balance", "flow_grpo",
          "flow_grpo_adaptive_kl", "flow_grpo_kl", "ppo")
DEFAULT_LOSSES = ("matching", "flow_grpo", "ppo")
# The setting keys this script reads itself (the rest go to torchrl_tmpo.experiments.method_loss).
SCRIPT_KEYS = ("epochs", "num_epochs", "minibatches", "replay")
PPO_KEYS = ("loss", "epochs", "num_epochs", "minibatches")  # what {"loss": "ppo"} reads
DEFAULT_KL_COEFF = 0.04  # Flow-GRPO's published KL coefficient (see the module docstring)
NUM_CELLS = (64, 64)  # the actor's and the critic's hidden layers
ACTOR_BUILDER = "torchrl_tmpo.modules:tanh_normal_mlp_actor"
PRETRAINED = "pretrained"  # the pre-trained row's name (metrics.json, policies/)
EVALUATION_SEED = 100_000  # evaluation resets: disjoint from every training reset


def builtin_settings(args: argparse.Namespace) -> dict[str, dict]:
    """The named losses as method settings (``method_loss``'s keys, or ``{"loss": "ppo"}``)."""
    return {
        "matching": {"loss": "tmpo_recommended", "beta": args.beta},
        "matching_budget": {"loss": "tmpo_recommended", "kl_budget": args.kl_budget},
        "matching_budget_trust_region": {"loss": "tmpo_recommended", "kl_budget": args.kl_budget,
                                         "trust_region": args.trust_region},
        "trajectory_balance": {"loss": "trajectory_balance", "kl_budget": args.kl_budget},
        # FlowGRPOLoss's clip range is 0.2 by default, the value method_loss pins: the same loss as before.
        "flow_grpo": {"loss": "reward_max"},
        "flow_grpo_adaptive_kl": {"loss": "reward_max", "kl_target": args.kl_budget},
        "flow_grpo_kl": {"loss": "reward_max", "kl_to_ref_coeff": args.kl_coeff},
        "ppo": {"loss": "ppo"},
    }


def check_setting(name: str, setting) -> None:
    """Refuses a setting that names a key no one reads, or a bad value (raises ValueError / TypeError)."""
    if not isinstance(setting, dict):
        raise ValueError(f"setting {name!r} must be a JSON object (key -> value), got {setting!r}.")
    if "epochs" in setting and "num_epochs" in setting:
        raise ValueError(f"setting {name!r} gives both 'epochs' and 'num_epochs' (the same thing): give one.")
    for key in ("epochs", "num_epochs", "minibatches"):
        value = setting.get(key)
        if key in setting and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ValueError(f"setting {name!r}: {key!r} must be an integer >= 1, got {value!r}.")
    if setting.get("loss") == "ppo":
        for key in setting:
            if key not in PPO_KEYS:
                raise ValueError(f"setting {name!r}: key {key!r} does not apply to loss 'ppo' (ClipPPOLoss with "
                                 f"GAE); its keys are {list(PPO_KEYS)}.")
        return
    try:
        method_replay_buffer(setting, seed=0)
        with torch.random.fork_rng():  # a throwaway actor, to build (and so check) the loss
            method_loss(setting, DistributionActor(tanh_normal_mlp_actor(1, 1, [1])), script_keys=SCRIPT_KEYS)
    except (ValueError, TypeError) as error:
        about_loss = str(error).startswith(("unknown loss", "the setting has no 'loss'"))
        hint = " (this script also runs {'loss': 'ppo'}: ClipPPOLoss)" if about_loss else ""
        raise type(error)(f"setting {name!r}: {error}{hint}") from None


def resolve_settings(args: argparse.Namespace, settings_json: str | None) -> dict[str, dict]:
    """The setting of every loss in ``args.losses`` (built-in names and ``--settings``' names)."""
    builtin = builtin_settings(args)
    custom = {}
    if settings_json is not None:
        try:
            custom = json.loads(settings_json)
        except json.JSONDecodeError as error:
            raise ValueError(f"--settings is not valid JSON ({error}): {settings_json!r}.") from None
        if not isinstance(custom, dict):
            raise ValueError(f"--settings must be a JSON object, name -> setting, got {settings_json!r}.")
        for name, setting in custom.items():
            if name in builtin or name == PRETRAINED:
                raise ValueError(f"--settings name {name!r} is taken (the built-in losses {list(builtin)} and "
                                 f"{PRETRAINED!r}): pick another name.")
            if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.+-]*", name):
                raise ValueError(f"--settings name {name!r}: use letters, digits and _ . + - , not first . + - "
                                 "(it names folders and log files).")
            check_setting(name, setting)
    if args.losses is None:
        args.losses = list(custom) if custom else list(DEFAULT_LOSSES)
    known = {**builtin, **custom}
    for name in args.losses:
        if name not in known:
            raise ValueError(f"--losses: unknown loss {name!r}; known: {list(known)} (add one with --settings).")
    args.losses = list(dict.fromkeys(args.losses))
    return {name: known[name] for name in args.losses}


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/torchrl_agent"))
    parser.add_argument("--env", default="HalfCheetah-v5", help="a gymnasium MuJoCo task without early termination")
    parser.add_argument("--losses", nargs="+", default=None, metavar="LOSS",
                        help=f"losses to run: {', '.join(LOSSES)} or names given in --settings (default "
                             f"{' '.join(DEFAULT_LOSSES)}, or the --settings names when --settings is given)")
    parser.add_argument("--settings", type=str, default=None,
                        help='more named losses, a JSON object name -> method setting, e.g. \'{"kl1": {"loss": '
                             '"reward_max", "kl_to_ref_coeff": 1.0, "epochs": 1}}\' (method_loss\'s keys, '
                             'epochs / num_epochs, minibatches, replay; or {"loss": "ppo"})')
    parser.add_argument("--kl-budget", type=float, default=DEFAULT_KL_BUDGET,
                        help="nats: the matching / trajectory-balance target's distance to the pre-trained policy, and "
                             "the adaptive-KL baseline's target")
    parser.add_argument("--trust-region", type=float, default=DEFAULT_TRUST_REGION,
                        help="nats per transition: the bound on the KL to the collecting policy (masked above it)")
    parser.add_argument("--kl-coeff", type=float, default=DEFAULT_KL_COEFF,
                        help="flow_grpo_kl's coefficient of the mean per-transition KL to the pre-trained policy "
                             f"(default {DEFAULT_KL_COEFF}, Flow-GRPO's)")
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
    add_device_arguments(parser)
    add_logger_argument(parser)
    ExperimentCheckpoint.add_arguments(parser, every=10)
    args = parser.parse_args()
    if args.seeds is None:
        args.seeds = 1 if args.quick else 3
    if args.quick:
        args.max_steps, args.pretrain_iterations, args.pretrain_envs = 40, 3, 8
        args.iterations, args.groups, args.group_size, args.eval_episodes = min(args.iterations, 4), 4, 4, 4
    try:
        args.method_settings = resolve_settings(args, args.settings)
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    if args.settings is not None:
        args.settings = json.loads(args.settings)  # recorded as data in metrics.json's config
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
    """The actor (its own normalization the identity: the env normalizes) and the critic, in this order."""
    observations, actions = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]
    actor = tanh_normal_mlp_actor(observations, actions, list(NUM_CELLS))
    critic = ValueOperator(MLP(in_features=observations, out_features=1, num_cells=list(NUM_CELLS),
                               activation_class=torch.nn.Tanh), in_keys=["observation"])
    return actor, critic


def actor_dims(state_dict: dict) -> tuple[int, int]:
    """The observation and action sizes of an actor's ``state_dict`` (its normalization, its last layer)."""
    loc = next(value for key, value in state_dict.items() if key.endswith(".loc"))
    last_bias = [value for key, value in state_dict.items() if key.endswith(".bias")][-1]  # [2 x action_dim]
    return loc.numel(), last_bias.numel() // 2


def trained_actor(state_dict: dict, device: torch.device | str = "cpu") -> ProbabilisticActor:
    """An actor of the training layout (identity normalization) with these weights, on ``device``; torch's
    generator untouched."""
    with torch.random.fork_rng():
        actor = tanh_normal_mlp_actor(*actor_dims(state_dict), list(NUM_CELLS))
    actor.load_state_dict(state_dict)
    return actor.to(device)


def on_cpu(device: torch.device) -> bool:
    return same_device(device, "cpu")


def collector_devices(args) -> dict:
    """TorchRL ``Collector``'s device arguments: the policy and the batches on ``--device``, the env on the CPU."""
    return {} if on_cpu(args.device) else {"policy_device": args.device, "env_device": "cpu",
                                           "storing_device": args.device}


def actor_config(actor: ProbabilisticActor, observation_stats: dict) -> dict:
    """``tanh_normal_mlp_actor``'s keyword arguments for ``actor`` with the env's normalization inside (JSON data)."""
    norm = next(module for module in actor.modules() if isinstance(module, ObservationNormalization))
    if not (torch.equal(norm.loc, torch.zeros_like(norm.loc)) and torch.equal(norm.scale, torch.ones_like(norm.scale))):
        raise ValueError("the training actor normalizes its observations itself: saving it with the env's statistics "
                         "would normalize twice.")
    loc, scale = observation_stats["loc"].reshape(-1), observation_stats["scale"].reshape(-1)
    observations, actions = actor_dims(actor.state_dict())
    return {"observation_dim": observations, "action_dim": actions, "num_cells": list(NUM_CELLS),
            "observation_loc": loc.tolist(), "observation_scale": scale.tolist()}


def save_actor(directory: Path, actor: ProbabilisticActor, observation_stats: dict, metadata: dict) -> Path:
    """Saves ``actor`` for inference on raw observations: the env's ``ObservationNorm`` statistics go inside it."""
    config = actor_config(actor, observation_stats)
    inference = copy.deepcopy(actor)
    norm = next(module for module in inference.modules() if isinstance(module, ObservationNormalization))
    with torch.no_grad():
        norm.loc.copy_(torch.tensor(config["observation_loc"]))
        norm.scale.copy_(torch.tensor(config["observation_scale"]))
    return save_policy(directory, inference, builder=ACTOR_BUILDER, config=config, metadata=metadata)


def make_ppo(actor, critic) -> tuple[ClipPPOLoss, GAE]:
    loss_fn = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_bonus=False, critic_coeff=0.5,
                          loss_critic_type="l2", normalize_advantage=True)
    return loss_fn, GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=False)


def grouped(setting: dict) -> bool:
    """Whether the loss reads trajectory groups (every loss but PPO)."""
    return setting["loss"] != "ppo"


def make_loss(setting: dict, actor, critic):
    """The only thing that differs between post-training runs (and, for PPO, its advantage module)."""
    if not grouped(setting):
        return make_ppo(actor, critic)
    reference = DistributionActor(copy.deepcopy(actor))  # the pre-trained policy, frozen
    return method_loss(setting, DistributionActor(actor), reference, script_keys=SCRIPT_KEYS), None


def make_collector(args, setting: dict, env, actor, seed: int, batches: int):
    envs = args.groups * args.group_size
    if grouped(setting):
        # Off the CPU the actor samples on --device from the env's CPU data (the collector's own wrapper, made here).
        policy = actor if on_cpu(args.device) else act_on_device(DistributionActor(actor), args.device)
        return GroupedCollector(env, policy, groups_per_batch=args.groups, group_size=args.group_size,
                                max_steps=args.max_steps, total_groups=batches * args.groups, seed=seed)
    # G x K whole episodes per batch; each batch starts from seeded resets (set_seed before it).
    return Collector(env, actor, frames_per_batch=envs * args.max_steps, total_frames=batches * envs * args.max_steps,
                     reset_at_each_iter=True, auto_register_policy_transforms=False, **collector_devices(args))


def batch_return(batch) -> tuple[float, int]:
    """Mean episode return of a collected batch and its env steps."""
    if "trajectories" in batch:
        trajectories = batch["trajectories"]
        return trajectories["episode_reward"].float().mean().item(), trajectories["env_steps"].sum().item()
    return batch["next", "reward"].sum(-2).mean().item(), batch.numel()  # [envs, T]: whole episodes


def update(loss_fn, advantage, optimizer, batch, *, epochs: int, minibatches: int, max_grad_norm: float,
           replay_buffer=None, device: torch.device | str = "cpu"):
    """``epochs`` passes of ``minibatches`` gradient steps (over groups, or over frames for PPO).

    The batch is first moved to ``device`` (the loss's). With a ``replay_buffer`` (grouped losses):
    the fresh batch's caches are written first, then groups replayed from past batches are appended
    and the passes run over all of them.
    """
    batch = to_device(batch, device)
    if advantage is not None:
        with torch.no_grad():
            advantage(batch)
        batch = batch.reshape(-1)
    else:  # before the batch is split: what the minibatches compare against (reference, collecting policy)
        loss_fn.cache_batch(batch)
        if replay_buffer is not None:  # as replay_train_step: draw from the past batches, then store this one
            replayed = replay_buffer.sample() if len(replay_buffer) > 0 else None
            replay_buffer.extend(batch)
            if replayed is not None:
                batch = torch.cat([batch, replayed if batch.device is None else replayed.to(batch.device)], 0)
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
def evaluate(args, actor, observation_stats: dict, seed: int, reference) -> dict:
    """Mean return of ``--eval-episodes`` episodes from fixed resets, sampling and with the mode.

    On the stochastic episodes also ``kl_to_start`` (KL(actor || reference) per episode, see the
    module docstring) and ``policy_entropy`` (the pre-tanh Normal's mean entropy per step).
    """
    env = make_env(args, args.eval_episodes, observation_stats)
    out = {}
    for mode, exploration in (("stochastic", ExplorationType.RANDOM), ("deterministic", ExplorationType.DETERMINISTIC)):
        env.set_seed(seed)
        with torch.random.fork_rng(), set_exploration_type(exploration):
            torch.manual_seed(seed)
            # Off the CPU, TorchRL casts the env's CPU data to the actor's device and the actions back.
            rollout = env.rollout(args.max_steps, actor, break_when_any_done=False,
                                  **({} if on_cpu(args.device) else {"auto_cast_to_device": True}))
        out[mode] = rollout["next", "reward"].sum(-2).mean().item()
        if mode == "stochastic":
            # [episodes, T, dim]: the (normalized) states the actions saw, on the actor's device
            observation = to_device(rollout["observation"], args.device)
            out["kl_to_start"] = episode_kl(actor, reference, observation).mean().item()
            out["policy_entropy"] = pre_tanh_normal(actor, observation).entropy().sum(-1).mean().item()
    env.close()
    return out


# ----------------------------------------------------------------------------- pre-training and post-training


def pretrain(args, seed: int, logger: Logger, checkpoint: ExperimentCheckpoint) -> dict:
    """A short ClipPPOLoss + GAE run (once per seed, then from the checkpoint)."""
    def fit() -> dict:
        torch.manual_seed(seed)
        envs = args.pretrain_envs
        env = make_env(args, envs, seed=1_000_000 + 10_000 * seed)
        observation_stats = {"loc": env.transform[-1].loc.clone(), "scale": env.transform[-1].scale.clone()}
        actor, critic = make_agent(env)
        actor.to(args.device), critic.to(args.device)
        loss_fn, advantage = make_ppo(actor, critic)
        optimizer = torch.optim.Adam(loss_fn.parameters(), lr=3e-4)
        collector = Collector(env, actor, frames_per_batch=envs * args.max_steps,
                              total_frames=args.pretrain_iterations * envs * args.max_steps, reset_at_each_iter=True,
                              auto_register_policy_transforms=False, **collector_devices(args))
        curve = []
        collector.set_seed(2_000_000 + 10_000 * seed)
        progress = tqdm(collector, total=args.pretrain_iterations, desc=f"PPO pre-training seed {seed}", leave=False,
                        disable=None)
        for iteration, batch in enumerate(progress):
            update(loss_fn, advantage, optimizer, batch, epochs=10, minibatches=8, max_grad_norm=args.max_grad_norm,
                   device=args.device)
            curve.append(batch_return(batch)[0])
            logger.log_scalar(f"pretrain/seed{seed}/return", curve[-1], step=iteration)
            collector.set_seed(2_000_000 + 10_000 * seed + (iteration + 1) * envs)
        collector.shutdown()
        return {"actor": actor.state_dict(), "critic": critic.state_dict(), "observation_stats": observation_stats,
                "curve": curve}

    return checkpoint.cache(f"pretrain/seed{seed}", fit)


def train(args, name: str, pretrained: dict, seed: int, logger: Logger, checkpoint: ExperimentCheckpoint):
    run = f"{name}/seed{seed}"
    setting = args.method_settings[name]
    is_grouped = grouped(setting)
    epochs = setting.get("epochs", setting.get("num_epochs", args.epochs))
    minibatches = setting.get("minibatches", args.minibatches)
    torch.manual_seed(seed)
    env = make_env(args, args.groups * args.group_size, pretrained["observation_stats"])
    actor, critic = make_agent(env)
    actor.load_state_dict(pretrained["actor"]), critic.load_state_dict(pretrained["critic"])
    actor.to(args.device), critic.to(args.device)
    loss_fn, advantage = make_loss(setting, actor, critic)
    # Its own generator, seeded per seed: the draws do not touch torch's global one.
    replay_buffer = method_replay_buffer(setting, seed=3_000_000 + seed, device=args.device) if is_grouped else None
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=args.lr)
    curve, start = [], 0
    if (saved := checkpoint.progress(run)) is not None:
        state, start, curve = saved["state"], saved["iteration"], saved["state"]["curve"]
        loss_fn.load_state_dict(state["loss"]), optimizer.load_state_dict(state["optimizer"])
        if replay_buffer is not None:
            replay_buffer.load_state_dict(state["replay_buffer"])
    seed_base = 1000 * seed + 17  # the resets of batch i: seed_base + i * G (grouped) or + i * G x K (PPO)
    # A GroupedCollector restores its counters from its state; PPO's Collector runs the remaining batches.
    batches = args.iterations if is_grouped else args.iterations - start
    data = make_collector(args, setting, env, actor, seed_base, batches)
    if saved is not None and is_grouped:
        data.load_state_dict(saved["state"]["collector"])
    checkpoint.restore_random_state(run)

    def seed_next_batch(iteration: int) -> None:
        if not is_grouped:
            data.set_seed(seed_base + iteration * args.groups * args.group_size)

    def progress_state() -> dict:  # built only on the iterations that save (see ExperimentCheckpoint.save_progress)
        saved = {"loss": loss_fn.state_dict(), "optimizer": optimizer.state_dict(), "curve": curve}
        if is_grouped:
            saved["collector"] = data.state_dict()
        if replay_buffer is not None:
            saved["replay_buffer"] = replay_buffer.state_dict()
        return saved

    seed_next_batch(start)
    progress = tqdm(data, total=args.iterations, initial=start, desc=f"{name} seed {seed}", leave=False, disable=None)
    started = time.perf_counter()
    for iteration, batch in enumerate(progress, start):
        losses = update(loss_fn, advantage, optimizer, batch, epochs=epochs, minibatches=minibatches,
                        max_grad_norm=args.max_grad_norm, replay_buffer=replay_buffer, device=args.device)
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


def run_metrics(evaluation: dict, curve: list[dict] | None = None) -> dict:
    """One run's numbers, as saved beside its policy."""
    metrics = {"stochastic_return": evaluation["stochastic"], "deterministic_return": evaluation["deterministic"],
               "kl_to_start": evaluation["kl_to_start"], "policy_entropy": evaluation["policy_entropy"]}
    if curve is not None:
        metrics["seconds_per_iteration"] = sum(row["seconds"] for row in curve) / len(curve)
    return metrics


def pretraining_setting(args) -> dict:
    """What the pre-trained row ran, in the settings' language."""
    return {"loss": "ppo", "epochs": 10, "minibatches": 8, "iterations": args.pretrain_iterations,
            "envs": args.pretrain_envs, "lr": 3e-4}


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)  # small networks: one thread is faster than two fighting over two cores (and the env)
    args.out.mkdir(parents=True, exist_ok=True)
    logger = make_logger(args, args.out, "torchrl_agent")
    checkpoint = ExperimentCheckpoint.from_args(args, args.out, logger)
    started = time.perf_counter()  # this invocation's wall time (a resumed run counts from its restart)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    policies = args.out / "policies"
    before, pretraining = [], []
    results = {name: {"runs": []} for name in args.losses}
    for seed in seeds:
        pretrained = pretrain(args, seed, logger, checkpoint)
        pretraining.append(pretrained["curve"])
        # the pre-trained policy: the reference of kl_to_start
        start_actor = trained_actor(pretrained["actor"], args.device)
        if (evaluation := checkpoint.finished(f"pretrained/seed{seed}")) is None or "kl_to_start" not in evaluation:
            evaluation = evaluate(args, start_actor, pretrained["observation_stats"], EVALUATION_SEED + seed,
                                  reference=start_actor)
            checkpoint.finish(f"pretrained/seed{seed}", evaluation)
        before.append(evaluation)
        save_actor(policies / f"{PRETRAINED}_seed{seed}", start_actor, pretrained["observation_stats"],
                   {"method": PRETRAINED, "seed": seed, "setting": pretraining_setting(args),
                    "metrics": run_metrics(evaluation)})
        for name in args.losses:
            if (run := checkpoint.finished(f"{name}/seed{seed}")) is None:
                actor, curve = train(args, name, pretrained, seed, logger, checkpoint)
                run = {"after": evaluate(args, actor, pretrained["observation_stats"], EVALUATION_SEED + seed,
                                         reference=start_actor),
                       "curve": curve, "actor": actor.state_dict()}
                checkpoint.finish(f"{name}/seed{seed}", run)
            folder = policies / f"{name}_seed{seed}"
            if (folder / POLICY_FILE).is_file():  # written once (a resumed or merged run rewrites it from its record)
                pass
            elif "actor" not in run:  # a record from before the policies were saved
                if checkpoint.copy_merged(folder.relative_to(args.out)) is None:
                    print(f"warning: no weights recorded for {name} seed {seed}: {folder} not written")
            else:
                save_actor(folder, trained_actor(run["actor"]), pretrained["observation_stats"],
                           {"method": name, "seed": seed, "setting": args.method_settings[name],
                            "metrics": run_metrics(run["after"], run["curve"])})
            results[name]["runs"].append(run)
    plot(args, results, pretraining)
    losses = {}
    for name, result in results.items():
        runs = result["runs"]
        losses[name] = {"setting": args.method_settings[name]}
        losses[name].update({mode: {"before": stats([b[mode] for b in before]),
                                    "after": stats([r["after"][mode] for r in runs]),
                                    "gain": stats([r["after"][mode] - b[mode]
                                                   for r, b in zip(runs, before, strict=True)])}
                             for mode in ("stochastic", "deterministic")})
        losses[name]["seconds_per_iteration"] = stats([sum(row["seconds"] for row in r["curve"]) / len(r["curve"])
                                                       for r in runs])
        losses[name]["env_steps"] = [sum(row["env_steps"] for row in r["curve"]) for r in runs]
        losses[name]["curves"] = [[row["return"] for row in r["curve"]] for r in runs]
        for key in ("kl_to_start", "policy_entropy"):
            losses[name][key] = stats([r["after"][key] for r in runs])
        losses[name]["return_after"] = losses[name]["stochastic"]["after"]  # the headline number, by its name
        losses[name]["per_seed"] = {"stochastic_return_after": losses[name]["stochastic"]["after"]["per_seed"],
                                    "kl_to_start": losses[name]["kl_to_start"]["per_seed"],
                                    "policy_entropy": losses[name]["policy_entropy"]["per_seed"],
                                    "seconds_per_iteration": losses[name]["seconds_per_iteration"]["per_seed"]}
    start_row = {mode: stats([b[mode] for b in before]) for mode in ("stochastic", "deterministic")}
    start_row["return_after"] = start_row["stochastic"]  # as a loss row's: the policy's own stochastic return
    start_row.update({key: stats([b[key] for b in before]) for key in ("kl_to_start", "policy_entropy")})
    start_row["per_seed"] = {"stochastic_return": start_row["stochastic"]["per_seed"],
                             "kl_to_start": start_row["kl_to_start"]["per_seed"],
                             "policy_entropy": start_row["policy_entropy"]["per_seed"]}
    metrics = {"config": script_config(args), "seeds": seeds, "seconds": time.perf_counter() - started,
               "pretrain_env_steps": args.pretrain_iterations * args.pretrain_envs * args.max_steps,
               "pretrained": start_row, "losses": losses}
    write_json(args.out / "metrics.json", metrics, indent=2)
    logger.shutdown()
    post_steps = args.iterations * args.groups * args.group_size * args.max_steps
    print(f"{args.env}, T = {args.max_steps}, {args.seeds} seed(s), {metrics['pretrain_env_steps']} PPO pre-training "
          f"env steps, then {post_steps} post-training env steps per loss; {metrics['seconds']:.0f} s")
    width = max(len(name) for name in [*losses, PRETRAINED])
    print(f"{'loss':{width}s} {'return before':>16s} {'return after':>16s} {'mode before':>16s} {'mode after':>16s} "
          f"{'KL to start':>16s} {'entropy':>14s} {'s / iteration':>14s}")
    print(f"{PRETRAINED:{width}s} {'':>16s} {'':>16s} {'':>16s} {'':>16s} {0.0:16.2f} "
          f"{start_row['policy_entropy']['mean']:14.2f}")
    for name, summary in losses.items():
        cells = [f"{summary[mode][when]['mean']:8.1f} ± {summary[mode][when]['std']:5.1f}"
                 for mode in ("stochastic", "deterministic") for when in ("before", "after")]
        kl = f"{summary['kl_to_start']['mean']:8.2f} ± {summary['kl_to_start']['std']:5.2f}"
        print(f"{name:{width}s} {cells[0]:>16s} {cells[1]:>16s} {cells[2]:>16s} {cells[3]:>16s} {kl:>16s} "
              f"{summary['policy_entropy']['mean']:14.2f} {summary['seconds_per_iteration']['mean']:14.2f}")
    print(f"(mean ± std over seeds {seeds}; 'mode' is the deterministic policy; KL to start in nats per episode, "
          f"entropy of the pre-tanh Normal in nats per step) wrote {args.out / 'metrics.json'} and {policies}")


if __name__ == "__main__":
    main()
