"""Conditional flow-matching behaviour cloning (the SFT stage before RL)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule
from tqdm import tqdm

from torchrl_tmpo.checks import check_choice
from torchrl_tmpo.data.keys import DemonstrationKeys
from torchrl_tmpo.data.trajectory_groups import MissingEntryError

__all__ = ["FlowMatchingBCLoss", "fit_flow_matching"]


class FlowMatchingBCLoss(LossModule):
    """Rectified-flow matching: ``|v(x_t, t, c) - (noise - x)|^2`` with ``x_t = (1 - t) x + t noise``.

    Same convention as :class:`~torchrl_tmpo.modules.FlowSampler`: ``t = 1`` is
    noise, the network predicts the velocity ``noise - x_data``.

    Args:
        velocity_net: ``(x, t, cond) -> velocity``.

    Keyword Args:
        time_sampling: ``"uniform"`` on (0, 1) or ``"logit_normal"`` (SD3's choice).
        generator: optional ``torch.Generator`` for the noise and times.

    Keys (``set_keys``):
        sample: demonstrations ``[B, *event]`` (default ``"x"``).
        cond: condition ``[B, ...]`` or a TensorDict (default ``"cond"``; absent = none).

    Examples:
        >>> from torchrl_tmpo.modules import MLPVelocity
        >>> loss = FlowMatchingBCLoss(MLPVelocity(2))
        >>> out = loss(TensorDict({"x": torch.randn(16, 2)}, [16]))
        >>> out["loss_bc"].backward()
    """

    @dataclass
    class _AcceptedKeys(DemonstrationKeys):
        """Keys (:class:`~torchrl_tmpo.data.DemonstrationKeys`): ``sample`` the demonstrations
        ``[B, *event]``; ``cond`` the condition."""

        sample: NestedKey = DemonstrationKeys.sample
        cond: NestedKey = DemonstrationKeys.cond

    default_keys = _AcceptedKeys

    def __init__(
        self,
        velocity_net: nn.Module,
        *,
        time_sampling: str = "uniform",
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        check_choice("time_sampling", time_sampling, ("uniform", "logit_normal"))
        self.velocity_net = velocity_net
        self.time_sampling = time_sampling
        self.generator = generator

    @property
    def functional(self) -> bool:
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list:
        return [self.tensor_keys.sample, self.tensor_keys.cond]

    @property
    def out_keys(self) -> list[str]:
        return ["loss_bc"]

    def _times(self, size: int, device) -> torch.Tensor:
        if self.time_sampling == "uniform":
            return torch.rand(size, generator=self.generator, device=device)
        return torch.sigmoid(torch.randn(size, generator=self.generator, device=device))

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        data = tensordict.get(self.tensor_keys.sample, None)
        if data is None:
            raise MissingEntryError(
                f"FlowMatchingBCLoss needs demonstrations at {self.tensor_keys.sample!r}; "
                "set_keys(sample=...) renames it."
            )
        cond = tensordict.get(self.tensor_keys.cond, None)
        t = self._times(data.shape[0], data.device)
        noise = torch.randn(data.shape, generator=self.generator, device=data.device, dtype=data.dtype)
        t_ = t.reshape(t.shape + (1,) * (data.ndim - 1)).to(data.dtype)
        noisy = (1 - t_) * data + t_ * noise
        error = self.velocity_net(noisy, t, cond) - (noise - data)
        return TensorDict({"loss_bc": error.pow(2).mean()}, batch_size=[])


def fit_flow_matching(
    velocity_net: nn.Module,
    data_fn,
    *,
    updates: int,
    batch_size: int = 512,
    lr: float = 2e-3,
    progress: bool = False,
    keys: DemonstrationKeys | None = None,
) -> list[float]:
    """Pre-trains ``velocity_net`` by flow-matching BC on batches from ``data_fn(batch_size)``.

    ``data_fn`` returns demonstrations ``[B, *event]`` (or a TensorDict with the demonstrations
    at ``keys.sample`` and optionally a condition at ``keys.cond``). Returns the loss curve.

    Args:
        keys: where the batches hold demonstrations and condition (default
            :class:`~torchrl_tmpo.data.DemonstrationKeys`: ``"x"``, ``"cond"``).

    Examples:
        >>> from torchrl_tmpo.modules import MLPVelocity
        >>> curve = fit_flow_matching(MLPVelocity(2, hidden=16), lambda n: torch.randn(n, 2), updates=3)
        >>> len(curve)
        3
        >>> renamed = DemonstrationKeys(sample="action", cond="observation")
        >>> batches = lambda n: TensorDict({"action": torch.randn(n, 2), "observation": torch.randn(n, 3)}, [n])
        >>> len(fit_flow_matching(MLPVelocity(2, hidden=16, cond_dim=3), batches, updates=2, keys=renamed))
        2
    """
    keys = keys or DemonstrationKeys()
    loss = FlowMatchingBCLoss(velocity_net)
    loss.set_keys(sample=keys.sample, cond=keys.cond)
    optimizer = torch.optim.Adam(velocity_net.parameters(), lr=lr)
    curve = []
    for _ in tqdm(range(updates), desc="flow-matching BC", disable=not progress or None, leave=False):
        batch = data_fn(batch_size)
        if not isinstance(batch, TensorDictBase):
            batch = TensorDict(batch_size=batch.shape[:1]).set(keys.sample, batch)
        out = loss(batch)
        optimizer.zero_grad()
        out["loss_bc"].backward()
        optimizer.step()
        curve.append(out["loss_bc"].item())
    return curve
