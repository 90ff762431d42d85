"""LoRA post-training through ``peft``, the way FLUX users do it, with a reference policy that costs no copy.

* :func:`add_lora_adapters` adds LoRA adapters to the diffusers transformer of a policy
  (``transformer.add_adapter(peft.LoraConfig(...))``, diffusers' own entry point) and freezes
  every other parameter of the policy (the transformer's base weights, a
  :class:`~torchrl_tmpo.modules.ClassPromptEmbedding`, noise heads, ...).
* :class:`AdapterDisabledReference` is the reference policy: the *same* policy evaluated with
  its adapters disabled, which is exactly the model before LoRA training (peft's disabled
  layers compute ``base_layer(x)`` only). Its ``log_prob`` / ``transition_moments`` / ``sample``
  run the policy inside :func:`adapters_disabled`, which restores the adapters (and every
  ``requires_grad`` flag) on exit, exceptions included.

Both losses accept it as ``reference_actor`` (``TrajectoryMatchingLoss(target="anchored")``,
``FlowGRPOLoss(kl_to_ref_coeff=...)`` or ``kl_in_reward_coeff=``): it shares parameters with
the actor, which the losses otherwise refuse, but it declares itself a frozen view of the actor
(``frozen_view_of``) and the losses check that every parameter it shares is frozen, so training
the adapters never moves the reference.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

from torch import nn

from torchrl_tmpo.checks import check_integer
from torchrl_tmpo.modules.diffusers_velocity import DiffusersVelocity

__all__ = ["DEFAULT_LORA_TARGET_MODULES", "AdapterDisabledReference", "adapters_disabled", "add_lora_adapters",
           "lora_parameters"]

DEFAULT_LORA_TARGET_MODULES = ("to_q", "to_k", "to_v", "to_out.0")
"""The attention projections diffusers' Flux / SD3 LoRA recipes adapt."""


def _tuner_layers(module: nn.Module) -> list[nn.Module]:
    from peft.tuners.tuners_utils import BaseTunerLayer

    return [layer for layer in module.modules() if isinstance(layer, BaseTunerLayer)]


def lora_parameters(module: nn.Module) -> list[nn.Parameter]:
    """The adapter parameters of every peft layer inside ``module`` (no base weights).

    Examples:
        >>> lora_parameters(nn.Linear(2, 2))  # no adapters
        []
    """
    try:
        layers = _tuner_layers(module)
    except ImportError:
        return []
    found, seen = [], set()
    for layer in layers:
        for name in layer.adapter_layer_names:
            for parameter in getattr(layer, name).parameters():
                if id(parameter) not in seen:
                    seen.add(id(parameter))
                    found.append(parameter)
    return found


def _single_diffusers_velocity(policy: nn.Module) -> DiffusersVelocity:
    velocities = [module for module in policy.modules() if isinstance(module, DiffusersVelocity)]
    if len(velocities) != 1:
        raise ValueError(
            f"add_lora_adapters needs a policy holding exactly one DiffusersVelocity; {type(policy).__name__} holds "
            f"{len(velocities)}."
        )
    return velocities[0]


def add_lora_adapters(policy: nn.Module, *, rank: int, alpha: float | None = None,
                      target_modules: Sequence[str] = DEFAULT_LORA_TARGET_MODULES, dropout: float = 0.0,
                      adapter_name: str = "default") -> list[nn.Parameter]:
    """Adds LoRA adapters to the diffusers transformer of ``policy`` and freezes everything else.

    Calls ``transformer.add_adapter(peft.LoraConfig(r=rank, lora_alpha=alpha, target_modules=...,
    lora_dropout=dropout))`` on the transformer of the policy's one
    :class:`~torchrl_tmpo.modules.DiffusersVelocity`, then sets ``requires_grad=False`` on
    every parameter of ``policy`` that is not an adapter parameter. peft initializes
    ``lora_B`` to zero, so the adapted policy starts equal to the base one.

    Args:
        policy: a module holding one ``DiffusersVelocity`` (e.g. a ``FlowSampler``, or the
            velocity itself).
        rank: the LoRA rank ``r`` (positive).
        alpha: ``lora_alpha`` (the update is scaled by ``alpha / rank``); default ``rank``.
        target_modules: names of the ``nn.Linear`` layers to adapt.
        dropout: ``lora_dropout``.
        adapter_name: the adapter's name in peft.

    Returns:
        The trainable adapter parameters (give them to the optimizer; the loss's
        ``parameters()`` also holds the frozen ones, which get no gradient).

    Raises:
        ImportError: if peft is not installed.
        TypeError: if ``rank`` is not an integer.
        ValueError: if ``rank < 1`` or ``policy`` does not hold exactly one ``DiffusersVelocity``.

    Examples:
        >>> import pytest
        >>> diffusers = pytest.importorskip("diffusers")
        >>> _ = pytest.importorskip("peft")
        >>> import torch
        >>> _ = torch.manual_seed(0)
        >>> transformer = diffusers.FluxTransformer2DModel(
        ...     patch_size=1, in_channels=4, num_layers=1, num_single_layers=1, attention_head_dim=8,
        ...     num_attention_heads=2, joint_attention_dim=16, pooled_projection_dim=8, axes_dims_rope=(2, 2, 4))
        >>> velocity = DiffusersVelocity(transformer)
        >>> adapters = add_lora_adapters(velocity, rank=2)
        >>> trainable = [p for p in velocity.parameters() if p.requires_grad]
        >>> sum(p.numel() for p in trainable) == sum(p.numel() for p in adapters) > 0
        True
    """
    rank = check_integer("rank", rank, minimum=1)
    try:
        from peft import LoraConfig
    except ImportError as err:
        raise ImportError("add_lora_adapters needs peft: pip install 'torchrl-tmpo[diffusers]' peft.") from err
    transformer = _single_diffusers_velocity(policy).transformer
    config = LoraConfig(r=rank, lora_alpha=rank if alpha is None else alpha, target_modules=list(target_modules),
                        lora_dropout=dropout)
    transformer.add_adapter(config, adapter_name=adapter_name)
    adapters = lora_parameters(policy)
    adapter_ids = {id(parameter) for parameter in adapters}
    for parameter in policy.parameters():
        parameter.requires_grad_(id(parameter) in adapter_ids)
    return adapters


@contextlib.contextmanager
def adapters_disabled(module: nn.Module) -> Iterator[None]:
    """Runs the block with every peft adapter inside ``module`` disabled, then restores them.

    Each peft layer is switched off as diffusers' ``model.disable_adapters()`` does it
    (``layer.enable_adapters(False)``); on exit, exceptions included, every layer gets back
    its previous state and every parameter of ``module`` its previous ``requires_grad``
    (peft's toggles also flip the adapters' ``requires_grad``).

    Raises:
        ValueError: if ``module`` holds no peft adapter.

    Examples:
        >>> import pytest
        >>> peft = pytest.importorskip("peft")
        >>> import torch
        >>> base = nn.Sequential(nn.Linear(3, 3))
        >>> model = peft.inject_adapter_in_model(peft.LoraConfig(r=1, target_modules=["0"], init_lora_weights=False), base)
        >>> x = torch.randn(2, 3)
        >>> with adapters_disabled(model):
        ...     plain = model(x)
        >>> torch.allclose(plain, x @ model[0].base_layer.weight.T + model[0].base_layer.bias)
        True
        >>> model[0].disable_adapters  # enabled again
        False
    """
    layers = _tuner_layers(module)
    if not layers:
        raise ValueError(f"{type(module).__name__} holds no peft adapter to disable (add them with add_lora_adapters).")
    was_disabled = [layer.disable_adapters for layer in layers]
    requires_grad = [(parameter, parameter.requires_grad) for parameter in module.parameters()]
    try:
        for layer in layers:
            layer.enable_adapters(False)
        yield
    finally:
        for layer, disabled in zip(layers, was_disabled):
            layer.enable_adapters(not disabled)
        for parameter, flag in requires_grad:
            parameter.requires_grad_(flag)


class AdapterDisabledReference(nn.Module):
    """The reference policy of a LoRA run: the actor itself, evaluated with its adapters disabled.

    No second copy in memory: it holds the actor without registering it as a submodule (its
    ``state_dict()`` is empty, so a loss's checkpoint does not store the model twice), and its
    :meth:`parameters` are the actor's non-adapter parameters, the ones its output depends
    on. It declares ``frozen_view_of = actor``, which is how the losses accept a reference
    that shares parameters with the actor; they also check that those shared parameters are
    frozen (``requires_grad=False``, as :func:`add_lora_adapters` leaves them).

    Since peft's disabled layers compute the base layer alone, its log-densities equal those
    of the policy before LoRA was added, however far the adapters have been trained.

    Args:
        actor: the policy with peft adapters (e.g. a ``FlowSampler`` after :func:`add_lora_adapters`).

    Raises:
        ValueError: if ``actor`` holds no peft adapter.

    Examples:
        >>> import pytest
        >>> diffusers = pytest.importorskip("diffusers")
        >>> _ = pytest.importorskip("peft")
        >>> import torch
        >>> from torchrl_tmpo import TrajectoryMatchingLoss
        >>> from torchrl_tmpo.modules import ClassPromptEmbedding, FlowSampler, FlowSDE
        >>> _ = torch.manual_seed(0)
        >>> transformer = diffusers.FluxTransformer2DModel(
        ...     patch_size=1, in_channels=4, num_layers=1, num_single_layers=1, attention_head_dim=8,
        ...     num_attention_heads=2, joint_attention_dim=16, pooled_projection_dim=8, axes_dims_rope=(2, 2, 4))
        >>> velocity = DiffusersVelocity(transformer, cond_encoder=ClassPromptEmbedding.for_transformer(transformer, 10))
        >>> policy = FlowSampler(velocity, FlowSDE(0.7), event_shape=(1, 8, 8), num_steps=3)
        >>> _ = add_lora_adapters(policy, rank=2)
        >>> reference = AdapterDisabledReference(policy)
        >>> loss = TrajectoryMatchingLoss(policy, target="anchored", reference_actor=reference)
        >>> _, transitions = policy.sample(torch.tensor([1, 4]))
        >>> torch.allclose(reference.log_prob(transitions), transitions["log_prob"], atol=1e-4)  # B = 0: same model
        True
    """

    def __init__(self, actor: nn.Module) -> None:
        super().__init__()
        if not lora_parameters(actor):
            raise ValueError(
                f"AdapterDisabledReference needs an actor with peft adapters; {type(actor).__name__} has none "
                "(add them with add_lora_adapters)."
            )
        self._actor = (actor,)  # a tuple: not registered as a submodule, so nothing is stored twice

    @property
    def frozen_view_of(self) -> nn.Module:
        """The actor this reference evaluates (the declaration the losses' reference check reads)."""
        return self._actor[0]

    def named_parameters(self, prefix: str = "", recurse: bool = True, remove_duplicate: bool = True):
        """The actor's parameters outside its adapters (shared with the actor, frozen)."""
        adapters = {id(parameter) for parameter in lora_parameters(self.frozen_view_of)}
        for name, parameter in self.frozen_view_of.named_parameters(prefix=prefix, recurse=recurse,
                                                                   remove_duplicate=remove_duplicate):
            if id(parameter) not in adapters:
                yield name, parameter

    def log_prob(self, transitions, **kwargs):
        """``actor.log_prob(transitions, **kwargs)`` with the adapters disabled."""
        with adapters_disabled(self.frozen_view_of):
            return self.frozen_view_of.log_prob(transitions, **kwargs)

    def transition_moments(self, transitions):
        """``actor.transition_moments(transitions)`` with the adapters disabled."""
        with adapters_disabled(self.frozen_view_of):
            return self.frozen_view_of.transition_moments(transitions)

    def sample(self, *args, **kwargs):
        """``actor.sample(...)`` with the adapters disabled (samples of the base model)."""
        with adapters_disabled(self.frozen_view_of):
            return self.frozen_view_of.sample(*args, **kwargs)

    def forward(self, *args, **kwargs):
        """``actor(...)`` with the adapters disabled."""
        with adapters_disabled(self.frozen_view_of):
            return self.frozen_view_of(*args, **kwargs)

    def extra_repr(self) -> str:
        return f"frozen_view_of={type(self.frozen_view_of).__name__}"
