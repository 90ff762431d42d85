"""Shared helpers of the benchmark scripts: interleaved median timing and JSON output."""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable


def median_times(candidates: dict[str, Callable[[], object]], rounds: int) -> dict[str, float]:
    """Median wall time of each candidate; rounds interleave candidates so noise hits all alike."""
    for fn in candidates.values():
        fn()  # warm-up
    times = {name: [] for name in candidates}
    for _ in range(rounds):
        for name, fn in candidates.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def emit(report: dict, out: str | None) -> None:
    """Prints the report as JSON and writes it to ``out`` if given."""
    text = json.dumps(report, indent=2)
    print(text)
    if out:
        with open(out, "w") as handle:
            handle.write(text)
