"""Deterministic crash injection for the resume tests.

Set ``SYNCPOSE_FAULT=<point>@<n>`` and the process SIGKILLs itself the n-th time (1-based) it passes
``<point>``: exactly what a power cut or an OOM kill does, at a chosen place. Points: ``before-work``,
``after-work`` (outputs durable, completion record not yet written), ``after-record``,
``before-finish`` (all units of a stage done, gathered manifests not yet written). Unset, it costs one
dictionary lookup per unit.
"""

from __future__ import annotations

import os
import signal

POINTS = ("before-work", "after-work", "after-record", "before-finish")
_counts: dict[str, int] = {}


def checkpoint(point: str) -> None:
    """Kill the process here if SYNCPOSE_FAULT asks for it."""
    spec = os.environ.get("SYNCPOSE_FAULT")
    if not spec:
        return
    target, _, nth = spec.partition("@")
    if target not in POINTS:
        raise ValueError(f"SYNCPOSE_FAULT={spec!r}: unknown point {target!r}; known: {', '.join(POINTS)}")
    if target != point:
        return
    _counts[point] = _counts.get(point, 0) + 1
    if _counts[point] == int(nth or 1):
        os.kill(os.getpid(), signal.SIGKILL)
