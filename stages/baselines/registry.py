"""The baseline methods by name, what each needs installed, and how to find one's function.

A method is a built-in name (``colmap``, ``glomap``, ``open3d``, ``orbslam3``) or, for plug-ins and tests,
a ``"package.module:function"`` reference to a function with the baseline signature. Looking a method up
never imports its dependencies: availability is checked with ``importlib.util.find_spec``, so the core
never imports an optional (GPL) extra.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
from collections.abc import Callable
from dataclasses import dataclass

import pyarrow as pa

from .types import BaselineConfig, BaselineResult

Estimator = Callable[[pa.Table, BaselineConfig], BaselineResult]


@dataclass(frozen=True)
class MethodSpec:
    name: str
    target: str  # "module:function"
    requires: tuple[str, ...]  # importable modules (distribution names for the version)
    extra: str | None  # the syncpose extra that installs them; None: core dependencies
    description: str

    def missing(self) -> list[str]:
        return [m for m in self.requires if importlib.util.find_spec(m) is None]

    @property
    def install_hint(self) -> str:
        return f"pip install syncpose[{self.extra}]" if self.extra else "pip install syncpose"


METHODS: dict[str, MethodSpec] = {
    "colmap": MethodSpec("colmap", "stages.baselines.colmap:estimate_colmap", ("pycolmap",), None,
                         "COLMAP incremental SfM (pycolmap), metric scale from depth"),
    "glomap": MethodSpec("glomap", "stages.baselines.colmap:estimate_glomap", ("pycolmap",), None,
                         "GLOMAP global SfM (pycolmap's global mapper), metric scale from depth"),
    "open3d": MethodSpec("open3d", "stages.baselines.open3d_rgbd:estimate_open3d", ("open3d",), None,
                         "Open3D RGB-D odometry + loop-closing pose graph"),
    "orbslam3": MethodSpec("orbslam3", "stages.baselines.orbslam3:estimate_orbslam3", ("pyorbslam3",), "orbslam3",
                           "ORB-SLAM3 RGB-D (pyorbslam3, GPL-3.0, optional)"),
}


def _target(method: str) -> str:
    if method in METHODS:
        return METHODS[method].target
    if ":" in method:
        return method
    raise KeyError(f"unknown baseline method {method!r}; expected one of {', '.join(METHODS)} or 'module:function'")


def unavailable_reason(method: str) -> str | None:
    """None when the method can run here, else "skipped: install with pip install syncpose[<extra>]"."""
    spec = METHODS.get(method)
    if spec is None:
        _target(method)  # raises for an unknown name
        return None
    missing = spec.missing()
    if missing:
        return f"skipped: install with {spec.install_hint} ({', '.join(missing)} not installed)"
    return None


def resolve_estimator(method: str) -> Estimator:
    """Import and return the method's function (imports its dependencies: call it in the worker)."""
    module, _, name = _target(method).partition(":")
    function = getattr(importlib.import_module(module), name, None)
    if not callable(function):
        raise KeyError(f"{module} has no function {name!r} (method {method!r})")
    return function


def method_version(method: str) -> str:
    """Versions of what the method runs on, for fingerprints ("pycolmap 4.2.1"); "" for plug-ins."""
    spec = METHODS.get(method)
    if spec is None:
        return ""
    parts = []
    for module in spec.requires:
        try:
            parts.append(f"{module} {importlib.metadata.version(module)}")
        except importlib.metadata.PackageNotFoundError:
            parts.append(f"{module} missing")
    return ", ".join(parts)
