"""OutcomeDensityFlow: a flow policy scored by the exact density of its outcome.

A Gaussian *path* score says nothing about where a sample landed (on-policy it is a
function of the noise magnitudes only; ``docs/findings.md``), so trajectory matching
cannot push mass back from over-represented modes. This policy instead scores each
trajectory by ``log pi_theta(x)`` of its final sample: the velocity network defines
an invertible map from data to noise by explicit Euler steps in reverse time,

    x_S = x,   x_k = x_{k+1} + (t_k - t_{k+1}) v(x_{k+1}, t_{k+1}, c),   z = x_0
    log pi(x) = log N(z; 0, I) + sum_k log |det(I + (t_k - t_{k+1}) dv/dx(x_{k+1}))|

which is explicit and differentiable (the score), and samples by inverting each step
with Newton iterations (no graph needed). The recorded and recomputed
log-densities are the same function, so the on-policy ratio is exactly 1.
The Jacobian is computed exactly, which suits low-dimensional outcomes
(2-D toys, action chunks of tens of dims), not images. The density is exact as long as
the encoder stays invertible (``det(I + h dv/dx) > 0`` along the way); sampling checks
that each step was inverted, not global injectivity, so keep ``h * Lip(v)`` small
(enough ``num_steps``).
"""

from __future__ import annotations

import math

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torch import Tensor, nn

from torchrl_tmpo.checks import check_choice
from torchrl_tmpo.data.keys import TransitionKeys, record_log_prob, replace_keys
from torchrl_tmpo.modules.flow_sampler import condition_batch_size, time_grid

__all__ = ["OutcomeDensityFlow"]

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


class OutcomeDensityFlow(nn.Module):
    """A deterministic flow policy whose score is the exact log-density of the outcome.

    Transitions hold one entry per trajectory (``U = K``, ``L = 1``), batch ``[B, 1]``, under
    ``keys`` (:class:`~torchrl_tmpo.data.TransitionKeys`; defaults shown)::

        "x_next"               [B, 1, D]     the outcome
        "cond"                 [B, 1, ...]   the condition (if any)
        "log_prob"             [B, 1]        log pi(x_next | cond), summed over the D dims
        "log_prob_reduction"   [B, 1] int8   LOG_PROB_REDUCTION_CODES["sum"] (= 0)

    Noise is drawn in the dtype and on the device of the ``times`` buffer, so
    ``policy.double()`` samples and scores in float64.

    Args:
        velocity_net: ``(x [N, D], t [N], cond) -> [N, D]``, e.g. a BC-trained :class:`MLPVelocity`.
        event_dim: D.
        num_steps: Euler steps of the map (more steps: smaller ``h * Lip(v)``, safer inversion).
        newton_iterations: most Newton iterations per inverted step when sampling (stops
            early once converged).
        tolerance: largest accepted inversion residual; sampling raises beyond it. The recorded
            log-density is exact for the returned sample whatever the residual; the residual only
            bounds how far the sample is from the exact pushforward of its noise.
        keys: where transitions are recorded and read back (:meth:`set_keys` renames some).

    Examples:
        >>> from torchrl_tmpo.modules import MLPVelocity
        >>> policy = OutcomeDensityFlow(MLPVelocity(2, hidden=16), event_dim=2, num_steps=8)
        >>> x, transitions = policy.sample(batch_size=4, generator=torch.Generator().manual_seed(0))
        >>> torch.allclose(policy.log_prob(transitions), transitions["log_prob"])
        True
        >>> transitions["log_prob_reduction"].squeeze(1).tolist()
        [0, 0, 0, 0]
    """

    def __init__(
        self,
        velocity_net: nn.Module,
        event_dim: int,
        num_steps: int = 32,
        newton_iterations: int = 20,
        tolerance: float = 1e-3,
        *,
        keys: TransitionKeys | None = None,
    ) -> None:
        super().__init__()
        self.velocity_net = velocity_net
        self.event_dim = event_dim
        self.event_shape = (event_dim,)
        self.num_steps = num_steps
        self.newton_iterations = newton_iterations
        self.tolerance = tolerance
        self.register_buffer("times", time_grid(num_steps))
        self.keys = keys if keys is not None else TransitionKeys()

    def set_keys(self, **renamed: NestedKey) -> OutcomeDensityFlow:
        """Renames recorded (and rescored) entries; returns ``self``.

        Args:
            **renamed: fields of :class:`~torchrl_tmpo.data.TransitionKeys` and their new keys.
        """
        self.keys = replace_keys(self.keys, **renamed)
        return self

    def _velocity_and_jacobian(self, x: Tensor, t: Tensor, cond) -> tuple[Tensor, Tensor]:
        """``v(x, t)`` ``[N, D]`` and ``dv/dx`` ``[N, D, D]``, differentiable when grad is enabled.

        One vector-Jacobian product per output dim gives row j of ``dv/dx`` for every
        sample at once (samples are independent).
        """
        differentiable = torch.is_grad_enabled()
        with torch.enable_grad():
            x = x if x.requires_grad else x.detach().requires_grad_(True)
            velocity = self.velocity_net(x, t, cond)
            rows = [
                torch.autograd.grad(velocity[:, j].sum(), x, create_graph=differentiable, retain_graph=True)[0]
                for j in range(self.event_dim)
            ]
        if not differentiable:
            velocity = velocity.detach()
        return velocity, torch.stack(rows, dim=1)

    def _step_matrix(self, jacobian: Tensor, h: float) -> Tensor:
        """``I + h dv/dx``: the Jacobian of one encoder step."""
        return torch.eye(self.event_dim, dtype=jacobian.dtype, device=jacobian.device) + h * jacobian

    def encode(self, x: Tensor, cond=None) -> tuple[Tensor, Tensor]:
        """Data -> noise: ``(z, sum of log-determinants)``, both differentiable."""
        total_log_det = x.new_zeros(x.shape[0])
        for k in reversed(range(self.num_steps)):
            h = float(self.times[k] - self.times[k + 1])
            t = self.times[k + 1].expand(x.shape[0])
            velocity, jacobian = self._velocity_and_jacobian(x, t, cond)
            x = x + h * velocity
            total_log_det = total_log_det + torch.linalg.slogdet(self._step_matrix(jacobian, h))[1]
        return x, total_log_det

    def outcome_log_prob(self, x: Tensor, cond=None) -> Tensor:
        """Exact ``log pi(x | cond)``, ``[N]``."""
        z, log_det = self.encode(x, cond)
        return (-0.5 * z**2 - _HALF_LOG_2PI).sum(-1) + log_det

    def log_prob(self, transitions: TensorDictBase, *, reduction: str = "sum") -> Tensor:
        """``log pi(x_next | cond)`` of each recorded outcome; ``"mean"`` divides by D."""
        flat = transitions.reshape(-1)
        log_prob = self.outcome_log_prob(flat.get(self.keys.x_next), flat.get(self.keys.cond, None))
        if check_choice("reduction", reduction, ("sum", "mean")) == "mean":
            log_prob = log_prob / self.event_dim
        return log_prob.reshape(transitions.batch_size)

    @torch.no_grad()
    def decode(self, z: Tensor, cond=None) -> tuple[Tensor, float]:
        """Noise -> data by inverting each Euler step; returns the sample and the worst residual."""
        x, worst = z, 0.0
        for k in range(self.num_steps):
            h = float(self.times[k] - self.times[k + 1])
            t = self.times[k + 1].expand(z.shape[0])
            target = x
            # Solve guess + h v(guess) = target: explicit predictor, then Newton (fast, and it
            # converges where plain fixed-point iteration does not once h * Lip(v) >= 1).
            guess = target - h * self.velocity_net(target, t, cond)
            for _ in range(self.newton_iterations):
                velocity, jacobian = self._velocity_and_jacobian(guess, t, cond)
                error = guess + h * velocity - target
                residual = error.abs().max().item()
                if residual <= 0.1 * self.tolerance:
                    break
                correction, info = torch.linalg.solve_ex(self._step_matrix(jacobian, h), error.unsqueeze(-1))
                if info.any():  # a singular step: the map is not invertible here
                    break
                guess = guess - correction.squeeze(-1)
            residual = (guess + h * self.velocity_net(guess, t, cond) - target).abs().max().item()
            worst = max(worst, residual)
            x = guess
        return x, worst

    @torch.no_grad()
    def sample(
        self,
        cond=None,
        *,
        batch_size: int | None = None,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, TensorDict]:
        """Samples ``[B, D]`` outcomes; transitions of batch ``[B, 1]`` (schema in the class docstring).

        Args:
            cond: ``[B, ...]`` condition (or None).
            batch_size: B when there is no condition.
            noise: ``[B, D]`` initial noise in the policy's dtype, on its device (default: drawn).
            generator: for reproducible noise.
        """
        size = condition_batch_size(cond, batch_size)
        dtype, device = self.times.dtype, self.times.device
        if noise is None:
            noise = torch.randn(size, self.event_dim, generator=generator, dtype=dtype, device=device)
        if tuple(noise.shape) != (size, self.event_dim):
            raise ValueError(f"noise has shape {tuple(noise.shape)}, expected {(size, self.event_dim)}.")
        if noise.dtype != dtype or noise.device != device:
            raise TypeError(
                f"noise has dtype {noise.dtype} on {noise.device}, but the policy runs in {dtype} on {device}."
            )
        z = noise
        x, residual = self.decode(z, cond)
        if not residual <= self.tolerance:
            raise RuntimeError(
                f"OutcomeDensityFlow could not invert its Euler map (Newton residual {residual:.2e} > "
                f"tolerance {self.tolerance:.0e}); raise num_steps or newton_iterations."
            )
        log_prob = self.outcome_log_prob(x, cond)
        record = TensorDict(batch_size=[size])
        record.set(self.keys.x_next, x)
        if cond is not None:
            record.set(self.keys.cond, cond)
        # The recorded density is the full (summed) outcome density; log_prob(reduction="mean")
        # divides by D, so a loss scoring with "mean" must be told this record used "sum".
        record_log_prob(record, log_prob, "sum", self.keys)
        return x, record.unsqueeze(1)
