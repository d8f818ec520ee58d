"""Test-only baseline methods that misbehave the ways native code does (used as "tests.baselines.faulty:<name>")."""

from __future__ import annotations

import os
import signal
import time

import numpy as np

from stages.baselines import BaselineError, BaselineResult, MethodUnavailable


def hang(frames, config):
    time.sleep(3600)


def segfault(frames, config):
    os.kill(os.getpid(), signal.SIGSEGV)


def partial(frames, config):
    """Poses for only half of the frames: a truncated result."""
    return BaselineResult(np.tile(np.eye(4), (frames.num_rows // 2, 1, 1)), {"registered": frames.num_rows // 2})


def nothing(frames, config):
    return BaselineResult(np.full((frames.num_rows, 4, 4), np.nan), {"registered": 0})


def error(frames, config):
    raise BaselineError("no model could be reconstructed")


def unavailable(frames, config):
    raise MethodUnavailable("faulty: not installed; install with pip install syncpose[faulty]")


def identity(frames, config):
    """Every frame at the origin: a constant (trivial) estimate."""
    return BaselineResult(np.tile(np.eye(4), (frames.num_rows, 1, 1)), {"registered": frames.num_rows}, 0.01)
