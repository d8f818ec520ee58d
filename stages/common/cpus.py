"""How many CPU cores one unit of work may use in this process (its *CPU budget*).

The executor that runs a unit knows how many units run beside it: alone in the command's own process (the
default when a dataset has one sequence) a unit may use every core; on a pool of N workers each unit gets
cores / N. Stages that can split their own work (the features stage extracts frame chunks in parallel) ask
:func:`cpu_budget`; results never depend on it. ``SYNCPOSE_UNIT_CPUS=<n>`` in the environment overrides
what the executor set (``1``: no parallel chunks). The budget is not part of any fingerprint.
"""

from __future__ import annotations

import os

ENV = "SYNCPOSE_UNIT_CPUS"
_budget: int | None = None


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the platform says, else the CPU count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def set_cpu_budget(cores: int | None) -> None:
    """Set (``None``: clear) the budget of the units this process runs from now on."""
    global _budget
    if cores is not None and cores < 1:
        raise ValueError(f"a CPU budget is at least 1 core, got {cores}")
    _budget = cores


def cpu_budget() -> int:
    """Cores the unit running now may use: ``SYNCPOSE_UNIT_CPUS`` if set, else what the executor set, else 1."""
    text = os.environ.get(ENV, "").strip()
    if text:
        try:
            value = int(text)
        except ValueError:
            raise ValueError(f"{ENV}={text!r}: expected a whole number of cores") from None
        if value < 1:
            raise ValueError(f"{ENV}={text!r}: at least 1 core")
        return value
    return _budget or 1
