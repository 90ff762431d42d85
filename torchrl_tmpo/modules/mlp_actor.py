"""A standard TorchRL continuous-control actor that normalizes its own observations.

:func:`tanh_normal_mlp_actor` builds the ``ProbabilisticActor`` of ``examples/torchrl_agent.py``
(an MLP, ``NormalParamExtractor``, ``TanhNormal``) from plain data, with the observation
normalization as the first layer (buffers, part of the ``state_dict``), so that a policy saved
by :func:`~torchrl_tmpo.trainers.save_policy` with this builder acts on raw observations once
:func:`~torchrl_tmpo.trainers.load_policy` has rebuilt it::

    actor = load_policy("runs/torchrl_agent/policies/ppo_seed0")
    action = actor(TensorDict({"observation": torch.as_tensor(obs, dtype=torch.float32)}, []))["action"]

:func:`pre_tanh_normal` and :func:`episode_kl` read the Gaussian under such an actor's tanh:
a KL is invariant under the shared bijection, so the KL between two ``TanhNormal`` policies is
the closed-form KL between their pre-tanh ``Normal`` distributions.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import Tensor, nn
from torch.distributions import Normal, kl_divergence
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

from torchrl_tmpo.checks import check_integer

__all__ = ["ObservationNormalization", "episode_kl", "pre_tanh_normal", "tanh_normal_mlp_actor"]


class ObservationNormalization(nn.Module):
    """``(observation - loc) / scale``: TorchRL's ``ObservationNorm(standard_normal=True)`` as a layer.

    The same float operations as the transform, so an actor that normalizes inside gives
    bit-identical outputs to one behind the env's ``ObservationNorm`` with the same statistics.
    ``loc`` and ``scale`` are buffers (saved and loaded with the ``state_dict``).

    Args:
        loc: the observations' mean, shape ``[observation_dim]``.
        scale: their standard deviation, same shape, every entry > 0.

    Raises:
        ValueError: the shapes differ, or a scale is not a finite number > 0.

    Examples:
        >>> norm = ObservationNormalization(torch.tensor([1.0, -1.0]), torch.tensor([2.0, 0.5]))
        >>> norm(torch.tensor([[3.0, 0.0]]))
        tensor([[1., 2.]])
        >>> sorted(norm.state_dict())
        ['loc', 'scale']
    """

    def __init__(self, loc: Tensor, scale: Tensor) -> None:
        super().__init__()
        loc = torch.as_tensor(loc, dtype=torch.float32)
        scale = torch.as_tensor(scale, dtype=torch.float32)
        if loc.shape != scale.shape:
            raise ValueError(f"observation loc and scale must have one shape, got {tuple(loc.shape)} and "
                             f"{tuple(scale.shape)}.")
        if not (torch.isfinite(scale).all() and (scale > 0).all()):
            raise ValueError(f"observation scale must be finite and > 0, got {scale.tolist()}.")
        self.register_buffer("loc", loc.clone())
        self.register_buffer("scale", scale.clone())

    def forward(self, observation: Tensor) -> Tensor:
        return (observation - self.loc) / self.scale


def _statistic(name: str, value: Sequence[float] | Tensor | None, dim: int, fill: float) -> Tensor:
    if value is None:
        return torch.full((dim,), fill)
    tensor = torch.as_tensor(value, dtype=torch.float32)
    if tensor.numel() != dim:
        raise ValueError(f"{name} must hold observation_dim = {dim} values, got {tensor.numel()} "
                         f"(shape {tuple(tensor.shape)}).")
    return tensor.reshape(dim)


def tanh_normal_mlp_actor(
    observation_dim: int,
    action_dim: int,
    num_cells: Sequence[int] = (64, 64),
    observation_loc: Sequence[float] | Tensor | None = None,
    observation_scale: Sequence[float] | Tensor | None = None,
) -> ProbabilisticActor:
    """A TorchRL ``ProbabilisticActor``: normalized ``observation`` -> MLP -> ``loc``, ``scale`` -> ``TanhNormal``.

    The module is ``TensorDictModule(Sequential(ObservationNormalization, MLP, NormalParamExtractor),
    ["observation"], ["loc", "scale"])`` under a ``ProbabilisticActor`` with ``TanhNormal`` on
    ``[-1, 1]`` and ``return_log_prob=True``; the MLP has ``Tanh`` activations. Every argument
    is plain data, so the actor is a :func:`~torchrl_tmpo.trainers.save_policy` builder
    (``"torchrl_tmpo.modules:tanh_normal_mlp_actor"``). Without statistics the normalization is
    the identity (loc 0, scale 1, exactly), for an actor behind an env that normalizes itself.
    Building it draws the MLP's initial weights from torch's global generator, exactly as
    ``MLP(in_features=observation_dim, out_features=2 * action_dim, num_cells=num_cells,
    activation_class=torch.nn.Tanh)`` alone does.

    Args:
        observation_dim: the observation's size (>= 1).
        action_dim: the action's size (>= 1).
        num_cells: the hidden layers' widths.
        observation_loc: the raw observations' mean, ``observation_dim`` values (None: 0).
        observation_scale: their standard deviation, ``observation_dim`` values > 0 (None: 1).

    Returns:
        The ``ProbabilisticActor``; ``actor(td)`` reads ``td["observation"]`` (raw, float32) and
        writes ``loc``, ``scale``, ``action`` and ``action_log_prob``.

    Raises:
        TypeError: a size is not an integer.
        ValueError: a size is < 1, or the statistics have the wrong size or a scale <= 0.

    Examples:
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> actor = tanh_normal_mlp_actor(3, 2, [16], observation_loc=[0.0, 1.0, 2.0],
        ...                               observation_scale=[1.0, 2.0, 4.0])
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     td = actor(TensorDict({"observation": torch.zeros(5, 3)}, [5]))
        >>> td["action"].shape, bool(td["action"].abs().max() <= 1)
        (torch.Size([5, 2]), True)
        >>> [key for key in actor.state_dict() if "loc" in key or "scale" in key]
        ['module.0.module.0.loc', 'module.0.module.0.scale']
    """
    observation_dim = check_integer("observation_dim", observation_dim, minimum=1)
    action_dim = check_integer("action_dim", action_dim, minimum=1)
    num_cells = [check_integer("num_cells", width, minimum=1) for width in num_cells]
    normalization = ObservationNormalization(_statistic("observation_loc", observation_loc, observation_dim, 0.0),
                                             _statistic("observation_scale", observation_scale, observation_dim, 1.0))
    net = nn.Sequential(
        normalization,
        MLP(in_features=observation_dim, out_features=2 * action_dim, num_cells=num_cells,
            activation_class=nn.Tanh),
        NormalParamExtractor(),
    )
    return ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                              distribution_class=TanhNormal, return_log_prob=True)


def pre_tanh_normal(actor: nn.Module, observation: Tensor, *, observation_key: str = "observation") -> Normal:
    """The per-dimension ``Normal(loc, scale)`` of a ``TanhNormal`` actor on a batch of observations.

    Runs the actor's parameter modules (``actor.get_dist_params``), not its sampler: no random
    draw. The ``TanhNormal`` is this ``Normal`` pushed through ``tanh`` (the same
    ``loc``/``scale``), so KLs computed here are those of the ``TanhNormal`` policies; its
    entropy is the pre-tanh one (nats per action dimension, the ``tanh`` Jacobian left out).

    Args:
        actor: a ``ProbabilisticActor`` (or any module with ``get_dist_params``) writing ``loc``
            and ``scale``, e.g. :func:`tanh_normal_mlp_actor`.
        observation: ``[*batch, observation_dim]``, the actor's input.

    Keyword Args:
        observation_key: where the actor reads it.

    Returns:
        ``Normal`` of batch shape ``[*batch, action_dim]``.

    Examples:
        >>> actor = tanh_normal_mlp_actor(3, 2, [8])
        >>> pre_tanh_normal(actor, torch.zeros(4, 5, 3)).loc.shape
        torch.Size([4, 5, 2])
    """
    td = TensorDict({observation_key: observation}, batch_size=observation.shape[:-1])
    params = actor.get_dist_params(td)
    return Normal(params["loc"], params["scale"])


def episode_kl(actor: nn.Module, reference: nn.Module, observation: Tensor) -> Tensor:
    """KL(actor || reference) of each episode in nats: the exact per-step KL summed over its steps.

    On the states an episode visited (``observation`` ``[*episodes, T, observation_dim]``,
    e.g. a rollout of ``actor``), the closed-form KL between the two pre-tanh ``Normal``
    distributions (:func:`pre_tanh_normal`, ``torch.distributions.kl_divergence``) summed over
    the action dimensions and the T steps. Where the episodes are sampled from ``actor``, the
    mean over episodes is the trajectory KL ``E[log pi(tau) / pi_ref(tau)]`` (the dynamics
    cancel), and it is invariant under the ``tanh`` both policies share.

    Args:
        actor: the policy the KL is from (e.g. the post-trained one).
        reference: the policy it is to (e.g. the pre-trained one).
        observation: ``[*episodes, T, observation_dim]``.

    Returns:
        ``[*episodes]``, >= 0; exactly 0 for ``reference`` = ``actor``.

    Examples:
        >>> actor = tanh_normal_mlp_actor(3, 2, [8])
        >>> observation = torch.randn(4, 10, 3)
        >>> episode_kl(actor, actor, observation)
        tensor([0., 0., 0., 0.])
    """
    with torch.no_grad():
        kl = kl_divergence(pre_tanh_normal(actor, observation), pre_tanh_normal(reference, observation))
    return kl.sum(-1).sum(-1)
