"""The whole report page: one self-contained HTML file (inline CSS and JS, pictures as data URIs).

It opens from a file URL with no network: nothing is fetched. The sequence table sorts by any column
(click its header; the verdict column sorts the likely failed first).
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from dataclasses import dataclass, field

CSS = """
:root { --fg:#1d232b; --muted:#5d6875; --line:#d9dee4; --bg:#f6f7f9; --good:#1f7a3f; --bad:#b3261e; --mid:#7a5b00; }
* { box-sizing: border-box; }
body { margin:0; font: 15px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif; color:var(--fg); background:var(--bg); }
header { background:#16202c; color:#fff; padding:18px 32px; }
header h1 { margin:0 0 4px; font-size:22px; font-weight:600; }
header .sub { color:#b9c4d0; font-size:13px; }
main { max-width:1280px; margin:0 auto; padding:20px 32px 60px; }
.cards { display:flex; flex-wrap:wrap; gap:12px; margin:4px 0 20px; }
.card { background:#fff; border:1px solid var(--line); border-radius:8px; padding:10px 16px; min-width:140px; }
.card .v { font-size:24px; font-weight:600; }
.card .k { color:var(--muted); font-size:12px; text-transform:uppercase; letter-spacing:.04em; }
.card.bad .v { color:var(--bad); } .card.good .v { color:var(--good); }
h2 { font-size:18px; margin:28px 0 8px; }
table { border-collapse:collapse; width:100%; background:#fff; border:1px solid var(--line); font-size:13.5px; }
.scroll { overflow-x:auto; }
th, td { padding:6px 8px; border-bottom:1px solid var(--line); text-align:right; white-space:nowrap; }
thead th { white-space:normal; vertical-align:bottom; }
th:first-child, td:first-child, td.text, th.text { text-align:left; }
td.reason { white-space:normal; max-width:320px; color:var(--muted); text-align:left; }
thead th { background:#eef1f4; position:sticky; top:0; cursor:pointer; user-select:none; }
thead th:after { content:" \\2195"; color:#9aa5b1; font-size:11px; }
thead th.asc:after { content:" \\2191"; color:var(--fg); } thead th.desc:after { content:" \\2193"; color:var(--fg); }
tbody tr:hover { background:#f2f6fb; }
.badge { display:inline-block; padding:1px 8px; border-radius:10px; font-size:12px; font-weight:600; }
.badge.good { background:#e3f3e8; color:var(--good); } .badge.bad { background:#fbe5e3; color:var(--bad); }
.badge.neutral { background:#eceff2; color:var(--muted); } .badge.mid { background:#fff3cd; color:var(--mid); }
section.sequence { background:#fff; border:1px solid var(--line); border-radius:8px; padding:4px 20px 16px; margin:18px 0; }
section.sequence.failed { border-color:#e8b4ae; }
.facts { margin:4px 0; } .links { margin:4px 0; font-size:13px; }
.reason { color:var(--muted); }
.figures { display:flex; flex-wrap:wrap; gap:14px; }
figure { margin:8px 0; }
.figures figure { flex:1 1 100%; max-width:960px; }
.figures figure.square { max-width:600px; }
.figures img { width:100%; height:auto; border:1px solid var(--line); border-radius:4px; background:#fff; }
figcaption { color:var(--muted); font-size:12px; margin-top:3px; }
.strip { display:flex; gap:6px; overflow-x:auto; padding:6px 0 2px; }
.thumb { margin:0; flex:0 0 auto; } .thumb img { height:90px; width:auto; border-radius:3px; display:block; }
.thumb figcaption { text-align:center; } .thumb.missing { color:var(--bad); font-size:12px; padding:30px 8px; }
.note { color:var(--muted); font-size:13px; }
a { color:#1a5fb4; }
"""

JS = """
document.querySelectorAll('table.sortable').forEach(function (table) {
  var heads = table.querySelectorAll('thead th');
  heads.forEach(function (th, col) {
    th.addEventListener('click', function () {
      var asc = !th.classList.contains('asc');
      heads.forEach(function (h) { h.classList.remove('asc', 'desc'); });
      th.classList.add(asc ? 'asc' : 'desc');
      var body = table.tBodies[0];
      var rows = Array.prototype.slice.call(body.rows);
      rows.sort(function (a, b) {
        var x = a.cells[col].getAttribute('data-v'), y = b.cells[col].getAttribute('data-v');
        var nx = parseFloat(x), ny = parseFloat(y);
        var cmp;
        if (x === '' || x === null) { cmp = (y === '' || y === null) ? 0 : 1; return cmp; }
        if (y === '' || y === null) { return -1; }
        cmp = (!isNaN(nx) && !isNaN(ny)) ? nx - ny : String(x).localeCompare(String(y));
        return asc ? cmp : -cmp;
      });
      rows.forEach(function (r) { body.appendChild(r); });
    });
  });
});
"""

VERDICT_ORDER = {"likely failed": 0, "failed": 0, "unknown": 1, "looks ok": 2}


@dataclass
class PageData:
    """Everything the page shows; ``rows`` and ``sections`` come from :func:`stages.report.sequence_part`."""

    title: str
    subtitle: str
    rows: list[dict]
    sections: list[str]
    failures: dict[str, str] = field(default_factory=dict)  # sequence -> why it has no section
    methods: list[dict] = field(default_factory=list)  # one per evaluated label: label, sequences, successes, auc...
    links: list[tuple[str, str]] = field(default_factory=list)  # (text, relative href)


def _cell(value, text: str | None = None, cls: str = "") -> str:  # noqa: ANN001 - any plain value
    v = "" if value is None else (f"{value:.6g}" if isinstance(value, float) else str(value))
    shown = text if text is not None else ("&ndash;" if value is None else html.escape(v))
    klass = f' class="{cls}"' if cls else ""
    return f'<td{klass} data-v="{html.escape(v)}">{shown}</td>'


def _num(value, spec: str) -> str:  # noqa: ANN001
    return "&ndash;" if value is None else format(value, spec)


def _badge(verdict: str) -> str:
    cls = {"likely failed": "bad", "failed": "bad", "looks ok": "good"}.get(verdict, "neutral")
    return f'<span class="badge {cls}">{html.escape(verdict)}</span>'


def render_page(data: PageData) -> str:
    """The HTML text of the page."""
    rows = sorted(data.rows, key=lambda r: r["sequence"])
    has_gt = any(r.get("ate_se3_cm") is not None for r in rows)
    flagged = sum(r["verdict"] == "likely failed" for r in rows) + len(data.failures)
    frames = sum(r["frames"] for r in rows)
    runtime = sum(r["runtime_s"] or 0.0 for r in rows)
    cards = [("sequences", str(len(rows) + len(data.failures)), ""),
             ("flagged as likely failed", str(flagged), "bad" if flagged else "good")]
    if has_gt:
        evaluated = [r for r in rows if r.get("ate_se3_cm") is not None]
        cards.append(("successes (ground truth)", f"{sum(bool(r['success']) for r in evaluated)} / {len(evaluated)}", ""))
    cards += [("frames", f"{frames:,}", ""), ("estimation time", _duration(runtime), "")]
    out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
           '<meta name="viewport" content="width=device-width, initial-scale=1">',
           f"<title>{html.escape(data.title)}</title><style>{CSS}</style></head><body>",
           f"<header><h1>{html.escape(data.title)}</h1><div class=\"sub\">{html.escape(data.subtitle)}</div></header><main>",
           '<div class="cards">' + "".join(
               f'<div class="card {cls}"><div class="v">{html.escape(v)}</div><div class="k">{html.escape(k)}</div></div>'
               for k, v, cls in cards) + "</div>"]
    if data.links:
        out.append('<p class="links">' + " &middot; ".join(
            f'<a href="{html.escape(href)}">{html.escape(text)}</a>' for text, href in data.links) + "</p>")
    if len(data.methods) > 1 or (data.methods and has_gt):
        out.append(_methods(data.methods))
    out.append("<h2>Sequences</h2>")
    out.append('<p class="note">Click a column to sort. The verdict is the estimator\'s own, from ground-truth-free '
               "checks" + ("; ATE and rotation error are against the ground truth." if has_gt else
                           "; this run has no ground truth, so no errors are shown.") + "</p>")
    out.append(_table(rows, data.failures, has_gt))
    for name, error in sorted(data.failures.items()):
        out.append(f'<section class="sequence failed" id="seq-{html.escape(name)}"><h2>{html.escape(name)}</h2>'
                   f'<p class="facts">{_badge("failed")} <span class="reason">{html.escape(error)}</span></p></section>')
    out.extend(data.sections)
    out.append(f"</main><script>{JS}</script></body></html>")
    return "\n".join(out)


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.1f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def _methods(methods: Sequence[dict]) -> str:
    thresholds = sorted({t for m in methods for t in m.get("auc", {})})
    head = "".join(f"<th>AUC@{t:g} cm</th>" for t in thresholds)
    body = []
    for m in methods:
        auc = "".join(_cell(m["auc"].get(t), _num(m["auc"].get(t), ".2f")) for t in thresholds)
        body.append(f"<tr>{_cell(m['label'], cls='text')}{_cell(m['sequences'])}{_cell(m['evaluated'])}"
                    f"{_cell(m['successes'])}{auc}</tr>")
    return ("<h2>Methods</h2><table class=\"sortable methods\"><thead><tr><th class=\"text\">poses</th><th>sequences</th>"
            f"<th>evaluated</th><th>successes</th>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>")


def _table(rows: list[dict], failures: dict[str, str], has_gt: bool) -> str:
    heads = ["sequence", "verdict", "reason", "registered", "interpolated", "bridged", "loops", "depth agreement",
             "refinement", "runtime (s)", "pair residual (cm)"]
    if has_gt:
        heads += ["ATE (cm)", "rotation (deg)", "result"]
    text_cols = {"sequence", "verdict", "reason", "refinement", "result"}
    thead = "".join(f'<th class="text">{h}</th>' if h in text_cols else f"<th>{h}</th>" for h in heads)
    body = []
    for r in rows:
        name = html.escape(r["sequence"])
        kinds = r["kinds_known"]
        cells = [f'<td class="text" data-v="{name}"><a href="#seq-{name}">{name}</a></td>',
                 f'<td class="text verdict" data-v="{VERDICT_ORDER.get(r["verdict"], 1)}">{_badge(r["verdict"])}</td>',
                 f'<td class="reason" data-v="{html.escape(r["reason"])}">{html.escape(r["reason"])}</td>',
                 _cell(r["registered"] if kinds else r["posed"]),
                 _cell(r["interpolated"] if kinds else None), _cell(r["bridged"] if kinds else None),
                 _cell(r["loops"]), _cell(r["depth_agreement"], _num(r["depth_agreement"], ".2f")),
                 _cell(r["refinement"], cls="text"), _cell(r["runtime_s"], _num(r["runtime_s"], ".1f")),
                 _cell(None if r["median_residual_m"] is None else r["median_residual_m"] * 100.0,
                       _num(None if r["median_residual_m"] is None else r["median_residual_m"] * 100.0, ".2f"))]
        if has_gt:
            result = None if r["success"] is None else ("success" if r["success"] else "fail")
            if result and r.get("trivial"):
                result += " (trivial)"
            cells += [_cell(r["ate_se3_cm"], _num(r["ate_se3_cm"], ".2f")),
                      _cell(r["rot_err_mean_deg"], _num(r["rot_err_mean_deg"], ".2f")), _cell(result, cls="text")]
        body.append(f"<tr>{''.join(cells)}</tr>")
    for name, error in sorted(failures.items()):
        n = html.escape(name)
        blanks = "".join('<td data-v=""></td>' for _ in heads[3:])
        body.append(f'<tr><td class="text" data-v="{n}"><a href="#seq-{n}">{n}</a></td>'
                    f'<td class="text verdict" data-v="0">{_badge("failed")}</td>'
                    f'<td class="reason" data-v="{html.escape(error)}">{html.escape(error)}</td>{blanks}</tr>')
    return (f'<div class="scroll"><table class="sortable sequences"><thead><tr>{thead}</tr></thead>'
            f'<tbody>{"".join(body)}</tbody></table></div>')
