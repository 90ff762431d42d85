"""What each per-batch stage of the anchored loss's first epoch costs, measured by serving it precomputed.

The first forward+backward over a fresh batch (``TrajectoryMatchingLoss(target="anchored")``,
``validate="first_batch"``, the case ``bench_loss.py`` reports as ``anchored_fast_over_log_prob_plus_reference``)
does, besides the actor's and the reference's scorings, three things once per batch:

* ``read``: reading the batch's layout (rewards, path indices and weights, the used transitions, the
  informative groups), without validation;
* ``target``: the anchored target's constants (the recorded and the reference path scores, the log-target,
  the per-group weights and the target's diagnostics);
* ``record``: keeping the batch's record for later epochs (its entries' version counters).

Each variant below is the same loss with one stage (or all three) served from values computed beforehand on
the same batch, so that what it saves per call is what the stage costs there. The variants are instance-level
substitutions on separate loss objects, checked to give the full loss's value to the bit before timing. One
round runs, interleaved: the actor's ``log_prob`` forward+backward, the reference's ``log_prob`` (no grad), the
full first-epoch loss and the four variants, each on a fresh shallow copy of the batch (``bench_loss.py``'s
``chunk_small`` actor and batch: ``ChunkVelocity(hidden=64)``, G=8 groups of K=8, 4 steps).

Reported (benchmarks/timing.py): every candidate's time per call, each loss over (actor + one reference
scoring) per round, and ``stage_cost_ms``: each stage's cost per round, ``full - without_<stage>`` in
milliseconds (median and IQR; ``all`` for the three together).

    python benchmarks/bench_loss_stages.py [--rounds 21] [--threads 1] [--device cpu] [--out results.json] [--smoke]

Prints one JSON document.
"""

from __future__ import annotations

import argparse
import copy

import torch

from bench_loss import ACTORS, SMOKE, make_problem, scoring_candidates  # benchmarks/bench_loss.py
from torchrl_tmpo import TrajectoryMatchingLoss
from torchrl_tmpo.experiments.device import add_device_arguments
from timing import add_arguments, device_clock, emit, machine, measure, pin_threads  # benchmarks/timing.py

STAGES = ("read", "target", "record")


class _PrecomputedTarget:
    """Stands in for the loss's anchored target (``loss._target``): the batch's constants computed once."""

    def __init__(self, target, batch):
        self.target = target
        self.old_scores, self.prior = target._anchor(batch)

    def __getattr__(self, name: str):  # what the loss asks of its target besides the constants (reads_reference, ...)
        return getattr(self.target, name)

    def __call__(self, scores: torch.Tensor, batch) -> tuple[torch.Tensor, torch.Tensor]:
        return scores - self.old_scores, self.prior


def make_loss(actor, td, served: tuple[str, ...]) -> TrajectoryMatchingLoss:
    """The first-epoch loss with the ``served`` stages replaced by their values on ``td``."""
    loss = TrajectoryMatchingLoss(actor, beta=1.0, target="anchored", reference_actor=copy.deepcopy(actor),
                                  validate="first_batch")
    loss(td.clone(False))  # the first batch is validated: every timed call is an unvalidated first epoch
    if "read" in served:
        read = loss._read_batch(td.clone(False), validate=False, count=False)
        transitions_key = loss.tensor_keys.transitions
        loss._read_batch = lambda tensordict, validate=True, count=True: read._replace(
            transitions=tensordict.get(transitions_key))
    if "target" in served:
        scratch = copy.deepcopy(td)  # the reference scores the completed batch caches stay out of td
        batch = loss._complete_batch(loss._read_batch(scratch, validate=False, count=False), scratch)
        target = _PrecomputedTarget(loss._target, batch)
        matching = loss._matching_target(batch, torch.float32, target.prior)
        loss._target = target
        loss._matching_target = lambda batch, scores_dtype, prior: matching
    if "record" in served:
        loss._new_record = lambda tensordict, batch, validated: None
    return loss


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_arguments(parser, rounds=21)
    add_device_arguments(parser)
    args = parser.parse_args()
    pin_threads(args.threads)
    config = {**ACTORS["chunk_small"], **(SMOKE["chunk_small"] if args.smoke else {})}
    actor, td = make_problem("chunk_small", config, device=args.device)
    reference = copy.deepcopy(actor).requires_grad_(False)
    variants = {"full": (), **{f"without_{stage}": (stage,) for stage in STAGES}, "without_all": STAGES}
    losses = {name: make_loss(actor, td, served) for name, served in variants.items()}
    values = {name: loss(td.clone(False))["loss_tm"] for name, loss in losses.items()}
    for name, value in values.items():  # a variant that computed something else would time something else
        if not torch.equal(value, values["full"]):
            raise RuntimeError(f"{name} gives loss {value.item()}, the full loss {values['full'].item()}.")
    fresh = {}

    def with_loss(loss):
        def run():
            actor.zero_grad()
            loss(fresh["td"])["loss_tm"].backward()
        return run

    def new_batch():
        fresh.update(td=td.clone(False))  # shallow: the loss writes its reference cache into a batch of its own

    candidates = {**scoring_candidates(actor, reference, td), **{name: with_loss(loss) for name, loss in losses.items()}}
    result = measure(candidates, args.rounds, warmup=args.warmup, clock=device_clock(args.device),
                     setup={name: new_batch for name in losses},
                     ratios={f"{name}_over_log_prob_plus_reference": (name, ("log_prob", "reference_forward"))
                             for name in losses},
                     differences={name.removeprefix("without_"): ("full", name) for name in losses if name != "full"})
    report = {"benchmark": "bench_loss_stages", "machine": machine(args), "actor": config, **result}
    report["stage_cost_ms"] = report.pop("differences_ms")
    emit(report, args.out)


if __name__ == "__main__":
    main()
