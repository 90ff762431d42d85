"""The loss module of an example's method setting: the JSON dict behind ``--methods`` / ``--settings``.

The example scripts describe each compared method by a small dict of plain data (so that a
sweep, e.g. ``examples/frontier.py``, can pass new ones on the command line as JSON), for
instance ``{"loss": "tmpo", "beta": 10.0, "standardize": False, "target": "anchored"}``.
:func:`method_loss` turns the loss part of such a setting into a loss module, and refuses
keys it does not know, so that a typo cannot silently run another method.
"""

from __future__ import annotations

import copy
from collections.abc import Collection, Mapping
from typing import Any

import torch
from torch import nn
from torchrl.data import ReplayBuffer

from torchrl_tmpo.objectives import FlowGRPOLoss, TrajectoryBalanceLoss, TrajectoryMatchingLoss
from torchrl_tmpo.trainers import group_replay_buffer

__all__ = ["method_loss", "method_replay_buffer"]

# Flow-GRPO's clip range, pinned here so that the examples' numbers do not move with a library default.
_REWARD_MAX_CLIP_EPSILON = 0.2
# loss -> (required keys, optional keys). "loss" itself is always required.
_LOSS_KEYS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "reward_max": ((), ("kl_to_ref_coeff", "kl_in_reward_coeff", "kl_target", "trust_region", "loss_kwargs")),
    "tmpo": (("beta", "standardize"), ("target", "kl_to_ref_coeff", "trust_region", "loss_kwargs")),
    "tmpo_recommended": ((), ("beta", "kl_budget", "kl_to_ref_coeff", "trust_region", "loss_kwargs")),
    "trajectory_balance": ((), ("beta", "kl_budget", "trust_region", "loss_kwargs")),
}
_ALL_KEYS = ("loss", "beta", "standardize", "target", "kl_to_ref_coeff", "kl_in_reward_coeff", "kl_target",
             "kl_budget", "trust_region", "loss_kwargs")


def method_loss(
    setting: Mapping[str, Any],
    policy: nn.Module,
    reference: nn.Module | None = None,
    *,
    script_keys: Collection[str] = (),
) -> FlowGRPOLoss | TrajectoryMatchingLoss | TrajectoryBalanceLoss:
    """The loss module a method setting asks for, on ``policy``.

    ``setting["loss"]`` picks the loss; the other keys are its hyperparameters:

    * ``"reward_max"``: :class:`~torchrl_tmpo.objectives.FlowGRPOLoss` (reward maximization,
      clip range 0.2), anchored at ``reference`` when ``kl_to_ref_coeff`` (Flow-GRPO's KL term)
      or ``kl_in_reward_coeff`` (the KL folded into the reward) is given;
    * ``"tmpo"``: :class:`~torchrl_tmpo.objectives.TrajectoryMatchingLoss` (Uni-TMPO) with the
      required ``beta`` and ``standardize`` (``standardize_rewards``) and ``target``
      (``"paper"`` by default), anchored at ``reference`` when ``target`` is ``"anchored"`` or
      ``kl_to_ref_coeff`` is given;
    * ``"tmpo_recommended"``: :meth:`TrajectoryMatchingLoss.recommended
      <torchrl_tmpo.objectives.TrajectoryMatchingLoss.recommended>` (anchored target, raw
      rewards), always anchored at ``reference``; ``beta`` defaults to ``RECOMMENDED_BETA``;
    * ``"trajectory_balance"``: :class:`~torchrl_tmpo.objectives.TrajectoryBalanceLoss` (the
      log-variance of ``s - s_ref - beta R`` within each group), always anchored at ``reference``.

    The keys:

    * ``loss``: ``"reward_max"``, ``"tmpo"``, ``"tmpo_recommended"`` or ``"trajectory_balance"``
      (required).
    * ``beta``: inverse temperature of the matching target (``"tmpo"``: required;
      ``"tmpo_recommended"``, ``"trajectory_balance"``: optional).
    * ``kl_budget``: the target's distance to ``reference`` in nats, instead of ``beta``
      (``"tmpo_recommended"``, ``"trajectory_balance"``).
    * ``kl_target``: the KL to ``reference`` (nats per trajectory) that an adaptive
      ``kl_in_reward_coeff`` keeps (``"reward_max"``; the coefficient, when given, is its start).
    * ``trust_region``: the bound in nats per transition on the KL to the policy that collected
      the batch (every loss; its mode, ``trust_region_mode``, goes in ``loss_kwargs``).
    * ``standardize``: standardize the rewards within each group (``"tmpo"`` only, required).
    * ``target``: ``"paper"`` or ``"anchored"`` (``"tmpo"`` only).
    * ``kl_to_ref_coeff``: coefficient of the KL term to ``reference`` (every loss; absent or
      None: no term).
    * ``kl_in_reward_coeff``: coefficient of the KL folded into the reward (``"reward_max"`` only).
    * ``loss_kwargs``: a dict of any other argument of the loss's constructor (``micro_batch``,
      ``score_reduction``, ``clip_epsilon``, ...); it may not repeat an argument that the keys
      above set.

    A key that the chosen loss does not read is refused rather than ignored (``standardize``
    with ``"tmpo_recommended"``, say), and so is any key outside this list unless the calling
    script names it in ``script_keys``: a typo such as ``kl_to_ref_coef`` would otherwise run
    the unanchored method without a word. The values themselves are checked by the loss's
    constructor.

    Args:
        setting: the method setting (plain data, e.g. parsed from JSON).
        policy: the policy being trained (the loss's actor).
        reference: the frozen policy to anchor to, where the setting anchors (the loss freezes
            it). None: a ``copy.deepcopy(policy)`` made then, i.e. the policy as it is now
            (the SFT policy before post-training). Unused where the setting does not anchor.

    Keyword Args:
        script_keys: keys of the setting that the calling script reads itself (e.g.
            ``kernel``, ``num_epochs``): accepted and left alone.

    Returns:
        A ``FlowGRPOLoss``, a ``TrajectoryMatchingLoss`` or a ``TrajectoryBalanceLoss``.

    Raises:
        ValueError: the setting has no ``loss`` key or an unknown one, misses a key its loss
            requires, holds a key its loss does not read or an unknown key, or its
            ``loss_kwargs`` repeats an argument; the message names the key and the known values.
        TypeError: the setting or its ``loss_kwargs`` is not a dict.

    Examples:
        >>> from torchrl_tmpo.toys import GaussianStepActor
        >>> policy = GaussianStepActor(event_dim=2)
        >>> loss = method_loss({"loss": "tmpo", "beta": 10.0, "standardize": False, "target": "anchored"}, policy)
        >>> type(loss).__name__, loss.beta.item(), loss.standardize_rewards, loss.target
        ('TrajectoryMatchingLoss', 10.0, False, 'anchored')
        >>> loss.reference_actor is not policy, loss.reference_actor is not None
        (True, True)
        >>> loss = method_loss({"loss": "reward_max", "kernel": "flow_sde"}, policy, script_keys=["kernel"])
        >>> type(loss).__name__, loss.reference_actor
        ('FlowGRPOLoss', None)
        >>> method_loss({"loss": "reward_max", "kl_to_ref_coef": 1.0}, policy)
        Traceback (most recent call last):
        ...
        ValueError: unknown setting key 'kl_to_ref_coef'; known keys: ['loss', 'beta', 'standardize', ...
    """
    if not isinstance(setting, Mapping):
        raise TypeError(f"a method setting is a dict of plain data, got {type(setting).__name__}.")
    loss = setting.get("loss")
    if not isinstance(loss, str) or loss not in _LOSS_KEYS:
        described = f"unknown loss {loss!r}" if "loss" in setting else "the setting has no 'loss' key"
        raise ValueError(f"{described}; known losses: {list(_LOSS_KEYS)} (setting {dict(setting)}).")
    required, optional = _LOSS_KEYS[loss]
    script_keys = set(script_keys)
    for key in setting:
        if key in script_keys or key == "loss" or key in required or key in optional:
            continue
        if key in _ALL_KEYS:
            raise ValueError(f"setting key {key!r} does not apply to loss {loss!r}; its keys are "
                             f"{['loss', *required, *optional]}.")
        raise ValueError(f"unknown setting key {key!r}; known keys: {list(_ALL_KEYS)}"
                         + (f" and the script's own {sorted(script_keys)}." if script_keys else "."))
    missing = [key for key in required if key not in setting]
    if missing:
        raise ValueError(f"loss {loss!r} needs setting key(s) {missing}; its keys are "
                         f"{['loss', *required, *optional]}.")
    loss_kwargs = setting.get("loss_kwargs", {})
    if not isinstance(loss_kwargs, Mapping):
        raise TypeError(f"setting key 'loss_kwargs' must be a dict of constructor arguments, got {loss_kwargs!r}.")

    kl_to_ref_coeff, kl_in_reward_coeff = setting.get("kl_to_ref_coeff"), setting.get("kl_in_reward_coeff")
    if loss == "reward_max":
        kl_target = setting.get("kl_target")
        anchored = kl_to_ref_coeff is not None or kl_in_reward_coeff is not None or kl_target is not None
        arguments = {"kl_to_ref_coeff": kl_to_ref_coeff, "kl_in_reward_coeff": kl_in_reward_coeff}
        if kl_target is not None:
            arguments["kl_target"] = kl_target
    elif loss == "tmpo":
        target = setting.get("target", "paper")
        anchored = target == "anchored" or kl_to_ref_coeff is not None
        arguments = {"beta": setting["beta"], "standardize_rewards": setting["standardize"], "target": target,
                     "kl_to_ref_coeff": kl_to_ref_coeff}
    else:  # "tmpo_recommended", "trajectory_balance": anchored by construction; only the keys given reach them
        anchored = True
        arguments = {key: setting[key] for key in ("beta", "kl_budget", "kl_to_ref_coeff")
                     if setting.get(key) is not None}
    if setting.get("trust_region") is not None:
        arguments["trust_region"] = setting["trust_region"]
    repeated = sorted({"reference_actor", *arguments} & set(loss_kwargs))
    if repeated:
        raise ValueError(f"loss_kwargs repeats {repeated}, which the setting's own keys (or the reference) set; "
                         "give each once.")
    if anchored and reference is None:
        reference = copy.deepcopy(policy)  # the policy as it is now (the SFT policy), frozen by the loss

    if loss == "reward_max":
        return FlowGRPOLoss(policy, **{"clip_epsilon": _REWARD_MAX_CLIP_EPSILON, **loss_kwargs},
                            reference_actor=reference if anchored else None, **arguments)
    if loss == "tmpo":
        return TrajectoryMatchingLoss(policy, reference_actor=reference if anchored else None, **arguments,
                                      **loss_kwargs)
    if loss == "trajectory_balance":
        return TrajectoryBalanceLoss(policy, reference, **arguments, **loss_kwargs)
    return TrajectoryMatchingLoss.recommended(policy, reference, **arguments, **loss_kwargs)


_REPLAY_KEYS = ("capacity", "groups")


def method_replay_buffer(setting: Mapping[str, Any], seed: int, *,
                         device: torch.device | str = "cpu") -> ReplayBuffer | None:
    """The replay buffer a method setting asks for with its ``replay`` key, or None (on-policy).

    ``setting["replay"] = {"capacity": C, "groups": n}``: a buffer of the last ``C`` collected
    groups, ``n`` of them replayed beside each fresh batch
    (:func:`~torchrl_tmpo.trainers.group_replay_buffer`, seeded with ``seed``). The scripts pass
    ``"replay"`` in their ``script_keys``: it is a training choice, not a loss argument.

    Args:
        setting: the method setting.
        seed: seeds the buffer's sampler.

    Keyword Args:
        device: where the groups are stored (the batches' device: ``--device``).

    Raises:
        ValueError: ``replay`` is not a dict with exactly the keys ``capacity`` and ``groups``.

    Examples:
        >>> buffer = method_replay_buffer({"loss": "trajectory_balance", "replay": {"capacity": 64, "groups": 8}}, 0)
        >>> buffer.batch_size, method_replay_buffer({"loss": "reward_max"}, 0)
        (8, None)
    """
    replay = setting.get("replay")
    if replay is None:
        return None
    if not isinstance(replay, Mapping) or sorted(replay) != sorted(_REPLAY_KEYS):
        raise ValueError(f"setting key 'replay' must be a dict with the keys {list(_REPLAY_KEYS)}, got {replay!r}.")
    return group_replay_buffer(replay["capacity"], replay["groups"], seed=seed, device=device)
