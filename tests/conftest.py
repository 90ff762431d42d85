"""Shared test helpers: one small action-chunk flow policy for every collector and env test, and the
example scripts as importable modules, and a counter of host reads."""

import collections
import contextlib
import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from torchrl_tmpo.modules import ActionChunkPolicy, ChunkVelocity, FlowSampler, FlowSDE


def make_chunk_policy(observation_dim: int = 3, action_dim: int = 1, *, horizon: int = 4, execute: int = 2,
                      seed: int = 0, num_steps: int = 2, hidden: int = 16, instruction_dim: int = 0, kernel=None,
                      generator: bool = True, **policy_kwargs) -> ActionChunkPolicy:
    """A seeded ``ActionChunkPolicy`` over a one-block ``ChunkVelocity`` and a Flow-SDE sampler.

    ``generator=False`` draws the action noise from torch's global generator. ``policy_kwargs``
    go to ``ActionChunkPolicy`` (e.g. ``observation_key``).
    """
    torch.manual_seed(seed)
    net = ChunkVelocity(horizon, action_dim, observation_dim, instruction_dim, hidden=hidden, num_blocks=1)
    sampler = FlowSampler(net, kernel or FlowSDE(0.5), event_shape=(horizon, action_dim), num_steps=num_steps)
    return ActionChunkPolicy(sampler, execute_horizon=execute,
                             instruction_key="instruction" if instruction_dim else None,
                             generator=torch.Generator().manual_seed(seed) if generator else None, **policy_kwargs)


def make_gaussian_actor(seed: int = 0, **kwargs):
    """A seeded ``GaussianStepActor`` on 3-d states (the losses' test actor)."""
    from torchrl_tmpo.toys import GaussianStepActor

    torch.manual_seed(seed)
    return GaussianStepActor(event_dim=3, hidden=16, **kwargs)


def gaussian_groups(actor, num_groups: int = 4, group_size: int = 6, steps: int = 3, seed: int = 0,
                    reduction: str | None = None):
    """One batch of ``num_groups`` groups of ``group_size`` chained-step trajectories, one start per group."""
    from torchrl_tmpo.collectors import IndependentGroupCollector

    generator = torch.Generator().manual_seed(seed)
    starts = torch.randn(num_groups, actor.event_dim, generator=generator)  # one shared start per group
    sample_kwargs = {"num_steps": steps} if reduction is None else {"num_steps": steps, "reduction": reduction}
    collector = IndependentGroupCollector(actor, lambda x: x[..., 0], num_groups, group_size, contexts=starts,
                                          generator=generator, sample_kwargs=sample_kwargs)
    return next(iter(collector))


def parameter_grads(module):
    """Each parameter's gradient (zeros where there is none), cloned."""
    return [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in module.parameters()]


def perturbed_copy(actor, scale: float = 0.3, seed: int = 5):
    """A reference that differs from the actor, so the reference KL is non-zero."""
    import copy

    reference = copy.deepcopy(actor)
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in reference.parameters():
            p.add_(scale * torch.randn(p.shape, generator=generator))
    return reference


class NaNBelow(torch.nn.Module):
    """A velocity that turns NaN for t < threshold (a diverged network)."""

    def __init__(self, threshold):
        super().__init__()
        from torchrl_tmpo.modules import MLPVelocity

        self.net, self.threshold = MLPVelocity(2, hidden=8), threshold

    def forward(self, x, t, cond=None):
        out = self.net(x, t, cond)
        return torch.where((t < self.threshold).unsqueeze(-1), torch.full_like(out, float("nan")), out)


def load_example(script: str):
    """``examples/<script>`` imported as a module (its functions, without running ``main``)."""
    path = Path(__file__).resolve().parents[1] / "examples" / script
    spec = importlib.util.spec_from_file_location(f"{path.stem}_example", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def argument_refusal(script: str, argv: list[str], monkeypatch, capsys) -> str:
    """``examples/<script>``'s argument parsing on ``argv`` in this process (no interpreter to start): asserts
    it exits with argparse's code 2 and returns its error message."""
    example = load_example(script)
    monkeypatch.setattr(sys, "argv", [script, *argv])
    with pytest.raises(SystemExit) as exit_info:
        example.parse_args()
    assert exit_info.value.code == 2
    return capsys.readouterr().err


# Every torch.Tensor method that brings a value back to the host: on an accelerator each is a synchronization.
HOST_READS = ("item", "tolist", "__bool__", "cpu", "numpy", "nonzero", "__int__", "__float__", "__index__")


@contextlib.contextmanager
def counting_host_reads():
    """Counts the host reads of the code run inside, by name."""
    counts = collections.Counter()

    def counting(name, original):
        def wrapper(*args, **kwargs):
            counts[name] += 1
            return original(*args, **kwargs)

        return wrapper

    with pytest.MonkeyPatch.context() as patch:
        for name in HOST_READS:
            patch.setattr(torch.Tensor, name, counting(name, getattr(torch.Tensor, name)))
        patch.setattr(torch, "nonzero", counting("torch.nonzero", torch.nonzero))
        yield counts


# The modules whose tests run the examples end to end (tens of seconds each), longest first. They are
# collected first, so that the parallel workers start on them and finish on the many short tests:
# longest-processing-time-first scheduling evens out the workers' loads (a long test dispatched last
# leaves the other worker idle meanwhile). Whole modules move, so a module-scoped fixture is built once.
LONG_RUNNING_MODULES = ("test_benchmark_example.py", "test_torchrun.py", "test_metaworld_ood.py",
                        "test_example_resume.py", "test_examples.py", "test_torchrl_agent.py", "test_ray_collector.py")


def pytest_collection_modifyitems(config, items):
    def rank(item) -> int:
        name = item.path.name if item.path is not None else ""
        return LONG_RUNNING_MODULES.index(name) if name in LONG_RUNNING_MODULES else len(LONG_RUNNING_MODULES)

    items.sort(key=rank)  # stable: the order within each module and among the others is kept
