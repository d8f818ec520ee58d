"""A stage as picklable data, so another process (a pool worker, a Ray worker on another node) can build it again.

A step's units are closures over the step and its :class:`RunContext`; neither is sent. The spec holds the
step's class (module and name), the arguments its constructor got (recorded by ``Stage.__new__``) with the
run context replaced by a marker, and the run configuration as plain data (``to_plain``; rebuilt with
``from_plain``, the way ``config.json`` is saved and loaded). Paths are made absolute: a worker's working
folder is not the driver's.
"""

from __future__ import annotations

import hashlib
import importlib
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ..runner import Stage


class _Context:
    """Stands for the stage's RunContext among its constructor arguments."""

    def __repr__(self) -> str:
        return "<run context>"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _Context)

    def __hash__(self) -> int:
        return 0


CONTEXT = _Context()


@dataclass(frozen=True)
class StageSpec:
    module: str
    qualname: str
    config: dict[str, Any]  # RunConfig as plain data
    download_errors: dict[str, str] = field(default_factory=dict)
    args: tuple[Any, ...] = ()
    kwargs: dict[str, Any] = field(default_factory=dict)
    stage: str = ""

    @classmethod
    def of(cls, stage: Stage) -> StageSpec:
        """The spec of ``stage``; raises TypeError naming the stage when it cannot be sent to a worker."""
        from ..context import RunContext
        from ..fingerprint import to_plain

        args, kwargs = getattr(stage, "init_args", ((), {}))
        ctx = getattr(stage, "ctx", None)
        if not isinstance(ctx, RunContext):
            raise TypeError(f"stage {stage.name!r} ({type(stage).__name__}) has no run context to send to a worker")
        swap = lambda v: CONTEXT if v is ctx else v  # noqa: E731
        plain = to_plain(ctx.config)
        plain["run_dir"] = str(Path(plain["run_dir"]).resolve())
        plain["root"] = str(Path(plain["root"]).resolve())
        spec = cls(type(stage).__module__, type(stage).__qualname__, plain, dict(ctx.download_errors),
                   tuple(swap(a) for a in args), {k: swap(v) for k, v in kwargs.items()}, stage.name)
        try:
            pickle.dumps(spec)
        except Exception as exc:  # noqa: BLE001 - any pickling problem means the same thing here
            raise TypeError(f"stage {stage.name!r} cannot run in another process: its constructor arguments "
                            f"are not picklable ({exc}); use the local executor without --jobs") from exc
        return spec

    @property
    def key(self) -> str:
        """Identifies the spec (and so the planned stage) in a worker's cache."""
        return hashlib.sha256(pickle.dumps(self)).hexdigest()[:16]

    @property
    def run_dir(self) -> Path:
        return Path(self.config["run_dir"])

    def build(self) -> Stage:
        """The stage, built again from the spec (in a worker)."""
        from ..config import RunConfig, from_plain
        from ..context import RunContext

        cls = getattr(importlib.import_module(self.module), self.qualname)
        ctx = RunContext(from_plain(RunConfig, dict(self.config)), download_errors=dict(self.download_errors))
        swap = lambda v: ctx if isinstance(v, _Context) else v  # noqa: E731
        return cls(*[swap(a) for a in self.args], **{k: swap(v) for k, v in self.kwargs.items()})
