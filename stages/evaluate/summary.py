"""Summaries of an EVALUATIONS table: success counts, ETH3D-style AUC, Markdown and rich tables.

AUC rule (ETH3D's ranking, the area under the cumulative SE(3) ATE curve up to a threshold):
    AUC(thr) = sum over the sequences of one method/pass of max(0, thr - ate_se3_cm),
where only complete estimates count (a pose for every ground-truth frame); a sequence that could not
be evaluated, or whose estimate lacks frames, contributes 0. Its ATE is still reported (with the
held-pose penalty), but a degenerate estimate -- one pose held for the whole sequence has an ATE equal
to the spread of the true camera centres, small on sequences that mostly rotate -- must never earn
more credit than a complete one.

Trivial results: a row whose SE(3) ATE is not clearly below the trivial reference (the ATE of a camera
that never moves, ``trivial_ate_cm``) is marked "(trivial)": it may be a success by the numbers and
still say nothing about the estimate. The totals count them (``trivial``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import pyarrow as pa
from rich.table import Table

from manifests import to_table


@dataclass(frozen=True)
class SequenceResult:
    """One row of the EVALUATIONS table, typed."""

    sequence: str
    method: str
    pass_: int | None
    num_frames: int
    num_estimated: int
    ate_se3_cm: float | None
    ate_sim3_cm: float | None
    sim3_scale: float | None
    rpe_trans_cm: float | None
    rpe_rot_deg: float | None
    success: bool
    error: str | None
    rot_err_mean_deg: float | None = None
    rot_err_median_deg: float | None = None
    trivial_ate_cm: float | None = None
    trivial: bool | None = None

    @property
    def status(self) -> str:
        """"ok" (success), "fail" (evaluated, not a success) or "error" (not evaluated)."""
        if self.ate_se3_cm is None:
            return "error"
        return "ok" if self.success else "fail"


@dataclass(frozen=True)
class MethodTotals:
    """Aggregates over the sequences of one (method, pass)."""

    method: str
    pass_: int | None
    num_sequences: int
    evaluated: int
    successes: int
    auc: dict[float, float]
    trivial: int = 0  # evaluated rows marked trivial (ATE not clearly below the trivial reference)

    @property
    def label(self) -> str:
        return self.method if self.pass_ is None else f"{self.method} (pass {self.pass_})"


def _auc(rows: Sequence[SequenceResult], threshold_cm: float) -> float:
    return float(sum(
        max(0.0, threshold_cm - r.ate_se3_cm)
        for r in rows
        if r.ate_se3_cm is not None and r.num_frames > 0 and r.num_estimated == r.num_frames
    ))


def _fmt(value: float | None, digits: int = 2) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


SEQUENCE_HEADERS = (
    "sequence", "method", "frames", "estimated", "ATE SE(3) cm", "ATE Sim(3) cm", "scale", "RPE cm", "RPE deg",
    "rot mean deg", "rot median deg", "trivial ATE cm", "result",
)


@dataclass
class EvaluationSummary:
    """Per-sequence rows and per-(method, pass) totals; see the module docstring for the AUC rule.

    ``evaluated``, ``successes``, ``num_sequences`` and ``auc`` are those of the only (method, pass) in
    the table; with several, read ``totals`` (the properties raise ValueError).
    """

    rows: list[SequenceResult]
    totals: list[MethodTotals]
    thresholds_cm: tuple[float, ...]

    def _single(self) -> MethodTotals:
        if len(self.totals) != 1:
            raise ValueError(f"summary covers {len(self.totals)} method/pass groups; read .totals instead")
        return self.totals[0]

    @property
    def num_sequences(self) -> int:
        return self._single().num_sequences

    @property
    def evaluated(self) -> int:
        return self._single().evaluated

    @property
    def successes(self) -> int:
        return self._single().successes

    @property
    def auc(self) -> dict[float, float]:
        return self._single().auc

    def _cells(self, r: SequenceResult) -> list[str]:
        result = r.status if r.error is None else f"error: {r.error}"
        if r.trivial and r.error is None:
            result += " (trivial)"
        label = r.method if r.pass_ is None else f"{r.method} (pass {r.pass_})"
        return [
            r.sequence, label, str(r.num_frames), str(r.num_estimated), _fmt(r.ate_se3_cm), _fmt(r.ate_sim3_cm),
            _fmt(r.sim3_scale, 4), _fmt(r.rpe_trans_cm), _fmt(r.rpe_rot_deg), _fmt(r.rot_err_mean_deg),
            _fmt(r.rot_err_median_deg), _fmt(r.trivial_ate_cm), result,
        ]

    def _total_headers(self) -> list[str]:
        return ["method", "sequences", "evaluated", "successes"] + [f"AUC@{t:g}cm" for t in self.thresholds_cm] + [
            "trivial"
        ]

    def _total_cells(self, t: MethodTotals) -> list[str]:
        return [t.label, str(t.num_sequences), str(t.evaluated), str(t.successes)] + [
            f"{t.auc[thr]:.2f}" for thr in self.thresholds_cm
        ] + [str(t.trivial)]

    def markdown(self, plots: Mapping[str, str] | None = None) -> str:
        """A Markdown report: a totals table (counts, AUC per threshold, trivial results) then one row per
        sequence; ``plots`` (sequence -> path relative to the report) adds a link to each sequence's picture."""

        def table(headers: Sequence[str], body: list[list[str]]) -> list[str]:
            esc = [[c.replace("|", "\\|") for c in row] for row in body]
            return ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"] + [
                "| " + " | ".join(row) + " |" for row in esc
            ]

        lines = ["# Evaluation", "", "## Totals", ""]
        lines += table(self._total_headers(), [self._total_cells(t) for t in self.totals])
        lines += [
            "",
            "AUC@thr = sum over sequences of max(0, thr - SE(3) ATE in cm); unevaluated sequences add 0.",
            "trivial: the SE(3) ATE is not clearly below the trivial reference (the ATE of a camera that never "
            "moves, `trivial ATE cm`); such a result says little even when it counts as a success.",
            "",
            "## Sequences",
            "",
        ]
        headers = list(SEQUENCE_HEADERS)
        body = [self._cells(r) for r in self.rows]
        if plots:
            headers.append("plot")
            for cells, r in zip(body, self.rows):
                link = plots.get(r.sequence)
                cells.append(f"[png]({link})" if link else "-")
        lines += table(headers, body)
        return "\n".join(lines) + "\n"

    def rich_table(self) -> Table:
        """The per-sequence rows as a rich Table, with the totals in its caption."""
        table = Table(title="Evaluation", caption="; ".join(
            f"{t.label}: {t.successes}/{t.num_sequences} succeeded, "
            + ", ".join(f"AUC@{thr:g}cm {t.auc[thr]:.2f}" for thr in self.thresholds_cm)
            + (f", {t.trivial} trivial" if t.trivial else "")
            for t in self.totals
        ))
        for h in SEQUENCE_HEADERS:
            table.add_column(h, justify="left" if h in ("sequence", "method", "result") else "right")
        styles = {"ok": "green", "fail": "red", "error": "yellow"}
        for r in self.rows:
            table.add_row(*self._cells(r), style="magenta" if r.trivial and r.error is None else styles[r.status])
        return table


def summarize_evaluations(table: pa.Table, thresholds_cm: Sequence[float] = (2.0, 8.0)) -> EvaluationSummary:
    """Summarise an EVALUATIONS table (validated against the schema); rows sorted by method, pass, sequence."""
    table = to_table("evaluations", table)
    rows = [
        SequenceResult(
            sequence=d["sequence"], method=d["method"], pass_=d["pass"], num_frames=d["num_frames"],
            num_estimated=d["num_estimated"], ate_se3_cm=d["ate_se3_cm"], ate_sim3_cm=d["ate_sim3_cm"],
            sim3_scale=d["sim3_scale"], rpe_trans_cm=d["rpe_trans_cm"], rpe_rot_deg=d["rpe_rot_deg"],
            success=bool(d["success"]), error=d["error"], rot_err_mean_deg=d["rot_err_mean_deg"],
            rot_err_median_deg=d["rot_err_median_deg"], trivial_ate_cm=d["trivial_ate_cm"], trivial=d["trivial"],
        )
        for d in table.to_pylist()
    ]
    rows.sort(key=lambda r: (r.method, -1 if r.pass_ is None else r.pass_, r.sequence))
    thresholds = tuple(float(t) for t in thresholds_cm)
    groups: dict[tuple[str, int | None], list[SequenceResult]] = {}
    for r in rows:
        groups.setdefault((r.method, r.pass_), []).append(r)
    totals = [
        MethodTotals(
            method=method,
            pass_=pass_,
            num_sequences=len(members),
            evaluated=sum(r.ate_se3_cm is not None for r in members),
            successes=sum(r.success for r in members),
            auc={t: _auc(members, t) for t in thresholds},
            trivial=sum(bool(r.trivial) and r.ate_se3_cm is not None for r in members),
        )
        for (method, pass_), members in groups.items()
    ]
    return EvaluationSummary(rows=rows, totals=totals, thresholds_cm=thresholds)
