"""Example scripts run as child processes: one seed each, one thread each, logged to a file.

The sweeps (``examples/frontier.py``, ``examples/benchmark.py``) run an example once per seed with
the whole grid of settings, a few processes at a time: a process per seed is what lets two cores
work at once, and a child's own ``--out`` folder (checkpoints, ``metrics.json``) is what lets the
sweep resume and merge.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Sequence
from pathlib import Path

__all__ = ["run_child_script"]


def run_child_script(command: Sequence[str], log: str | os.PathLike, *, threads: int = 1) -> None:
    """Runs ``command`` with ``threads`` torch / BLAS threads, stdout and stderr to ``log``.

    Args:
        command: the full command line (``[sys.executable, "examples/x.py", "--out", ...]``).
        log: the file that receives the child's output (its folder is created).
        threads: ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` of the child.

    Raises:
        RuntimeError: the child failed; the message names the script, the exit code and the log.

    Examples:
        >>> import sys, tempfile
        >>> log = Path(tempfile.mkdtemp()) / "child.log"
        >>> run_child_script([sys.executable, "-c", "print('hello')"], log)
        >>> log.read_text()
        'hello\\n'
    """
    log = Path(log)
    log.parent.mkdir(parents=True, exist_ok=True)
    environment = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    with open(log, "w") as handle:
        result = subprocess.run(list(command), stdout=handle, stderr=subprocess.STDOUT, env=environment)
    if result.returncode != 0:
        tail = log.read_text()[-2000:]
        raise RuntimeError(f"{' '.join(map(str, command[:2]))} ... failed with exit code {result.returncode}; "
                           f"see {log}. Its last lines:\n{tail}")
