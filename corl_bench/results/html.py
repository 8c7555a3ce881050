"""The leaderboard as one self-contained HTML page (`corl-report --format html`, `--out` writes
`index.html`): nothing is fetched when it is viewed.

Per stream: the table of `corl-report` (mean [CI] per cell) with columns sortable by a click (a
few lines of inline JavaScript; without it the table is still complete and in score order), then
per group its learning curves as inline SVG (mean over seeds per task, drawn from the same
curves as the PNG plots), its evaluation matrix as a colour-coded table, and its runs: the command
that made each, the sha256 of every training dataset, the machine and the numerics. Every name
and string is HTML-escaped.
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from corl_bench import metrics as M
from corl_bench.results.aggregate import Group
from corl_bench.results.tables import (
    TABLE_HEAD,
    format_cell,
    legend,
    protocol_cells,
    slug,
    stream_table_data,
    wall_cell,
)

_PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22",
            "#17becf")

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px;color:#222;max-width:1400px}
h1{font-size:1.5em}h2{margin-top:2em;border-bottom:1px solid #ccc}h3{font-size:1.05em;margin:1.2em 0 .4em}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0}
th,td{border:1px solid #ddd;padding:3px 7px;text-align:right;white-space:nowrap}
th{background:#f3f3f3;cursor:pointer;user-select:none}th.sorted-asc:after{content:" \\25B2"}
th.sorted-desc:after{content:" \\25BC"}td:first-child,th:first-child{text-align:left}
table.matrix td{min-width:2.6em;text-align:center}table.matrix th{cursor:default}
.legend{font-size:.85em;color:#444;max-width:1100px}.caption{font-size:.9em;color:#333}
details{margin:.3em 0 1em}summary{cursor:pointer}code{font-size:.85em;word-break:break-all}
.group{border-left:3px solid #ddd;padding-left:12px;margin:1.2em 0}svg{background:#fff}
"""

_SORT_JS = r"""
document.querySelectorAll("table.leaderboard").forEach(function(t){
  t.querySelectorAll("th").forEach(function(th,i){
    th.addEventListener("click",function(){
      var rows=Array.prototype.slice.call(t.tBodies[0].rows);
      var asc=!th.classList.contains("sorted-asc");
      t.querySelectorAll("th").forEach(function(h){h.classList.remove("sorted-asc","sorted-desc")});
      th.classList.add(asc?"sorted-asc":"sorted-desc");
      rows.sort(function(a,b){
        var x=a.cells[i].dataset.sort, y=b.cells[i].dataset.sort;
        var nx=parseFloat(x), ny=parseFloat(y);
        var c=(!isNaN(nx)&&!isNaN(ny))?nx-ny:String(x).localeCompare(String(y));
        return asc?c:-c;});
      rows.forEach(function(r){t.tBodies[0].appendChild(r)});
    });
  });
  t.dataset.sortable="ready";
});
// #sort=N sorts every table by its column N on load (#sort=N- descending): a view that can be linked
(function(){var m=location.hash.match(/sort=(\d+)(-?)/); if(!m) return;
  document.querySelectorAll("table.leaderboard").forEach(function(t){
    var th=t.querySelectorAll("th")[+m[1]]; if(!th) return; th.click(); if(m[2]) th.click();});})();
"""


def _e(text: Any) -> str:
    return html.escape(str(text), quote=True)


def _sort_key(agg: M.Aggregate | None) -> str:
    return "" if agg is None or not math.isfinite(agg.mean) else repr(float(agg.mean))


def _curve_svg(g: Group, width: int = 640, height: int = 220) -> str:
    """The group's curves, mean over seeds per evaluated task, as an inline SVG ('' without curves)."""
    runs = [r for r in g.runs if r.curves is not None and len(r.curves)]
    if not runs:
        return ""
    step = np.concatenate([r.curves.step for r in runs]).astype(float)
    ev = np.concatenate([r.curves.eval_task for r in runs])
    val = np.concatenate([r.curves.value for r in runs]).astype(float)
    success = g.metric_kind == "success"
    lo, hi = (0.0, 1.0) if success else (float(np.nanmin(val)), float(np.nanmax(val)))
    if hi <= lo:
        hi = lo + 1.0
    x0, x1 = float(step.min()), float(step.max()) or 1.0
    pad_l, pad_r, pad_t, pad_b = 44, 150, 10, 26

    def px(s: float) -> float:
        return pad_l + (s - x0) / max(x1 - x0, 1e-9) * (width - pad_l - pad_r)

    def py(v: float) -> float:
        return pad_t + (1 - (v - lo) / (hi - lo)) * (height - pad_t - pad_b)

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" role="img" '
             f'aria-label="{_e(g.label)} curves">',
             f'<rect x="{pad_l}" y="{pad_t}" width="{width - pad_l - pad_r}" height="{height - pad_t - pad_b}" '
             'fill="none" stroke="#999"/>']
    for i in range(1, len(g.tasks)):  # task boundaries
        xb = px(i * g.steps_per_task)
        parts.append(f'<line x1="{xb:.1f}" y1="{pad_t}" x2="{xb:.1f}" y2="{height - pad_b}" stroke="#bbb" '
                     'stroke-dasharray="3,3"/>')
    for v, label in ((lo, f"{lo:.3g}"), (hi, f"{hi:.3g}")):
        parts.append(f'<text x="{pad_l - 4}" y="{py(v) + 4:.1f}" font-size="10" text-anchor="end">{label}</text>')
    parts.append(f'<text x="{pad_l}" y="{height - 8}" font-size="10">global step {x0:.0f}</text>'
                 f'<text x="{width - pad_r}" y="{height - 8}" font-size="10" text-anchor="end">{x1:.0f}</text>')
    for j, task in enumerate(g.tasks):
        sel = ev == j
        if not sel.any():
            continue
        s_u, inv = np.unique(step[sel], return_inverse=True)
        mean = np.bincount(inv, weights=val[sel]) / np.bincount(inv)
        color = _PALETTE[j % len(_PALETTE)]
        pts = " ".join(f"{px(a):.1f},{py(b):.1f}" for a, b in zip(s_u, mean))
        parts.append(f'<polyline fill="none" stroke="{color}" stroke-width="1.5" points="{pts}"/>')
        ly = pad_t + 12 * j + 8
        parts.append(f'<line x1="{width - pad_r + 8}" y1="{ly - 3}" x2="{width - pad_r + 22}" y2="{ly - 3}" '
                     f'stroke="{color}" stroke-width="2"/><text x="{width - pad_r + 26}" y="{ly}" font-size="10">'
                     f"{j}: {_e(task)}</text>")
    parts.append("</svg>")
    return "".join(parts)


def _matrix_table(g: Group) -> str:
    """The seed-mean evaluation matrix as a table, each cell shaded by its value."""
    stack = np.stack([r.matrix for r in g.runs])
    with np.errstate(all="ignore"):
        R = np.nanmean(stack, axis=0)
    success = g.metric_kind == "success"
    lo, hi = (0.0, 1.0) if success else (float(np.nanmin(R)), float(np.nanmax(R)))
    rows = ["<table class=\"matrix\"><tr><th>after \\ on</th>" + "".join(
        f"<th title=\"{_e(t)}\">{j}</th>" for j, t in enumerate(g.tasks)) + "</tr>"]
    for k in range(R.shape[0]):
        cells = []
        for v in R[k]:
            if not math.isfinite(v):
                cells.append("<td></td>")
                continue
            f = (v - lo) / (hi - lo) if hi > lo else 0.5
            shade = f"hsl({int(120 * max(0.0, min(1.0, f)))},60%,{88 - 30 * max(0.0, min(1.0, f)):.0f}%)"
            cells.append(f'<td style="background:{shade}">{v:.2f}</td>' if success else
                         f'<td style="background:{shade}">{v:.0f}</td>')
        rows.append(f"<tr><th>{'before' if k == 0 else f'task {k - 1}'}</th>{''.join(cells)}</tr>")
    return "".join(rows) + "</table>"


def _runs_details(g: Group) -> str:
    """Each run of the group: seed, command, the training data's sha256, machine and numerics."""
    items = []
    for r in g.runs:
        m = r.config.get("machine") if isinstance(r.config.get("machine"), Mapping) else {}
        machine = f"{m.get('cpu', '?')} [{m.get('cpu_isa', '?')}] ({m.get('cpus', '?')} CPUs)" if m else "not recorded"
        n = r.numerics
        data = "".join(f"<li>{_e(d.get('task'))}/{_e(d.get('quality'))}: {_e(d.get('episodes'))} episodes, "
                       f"sha256 <code>{_e(d.get('sha256'))}</code></li>"
                       for d in r.config.get("train_data") or [] if isinstance(d, Mapping))
        items.append(f"<li>seed {r.seed} (<code>{_e(r.path.name)}</code>): <code>{_e(r.config.get('command', ''))}"
                     f"</code><br>machine {_e(machine)}; training {_e(n['train'])}, sampling {_e(n['sample'])}; "
                     f"data version {_e(r.data_version)}<ul>{data}</ul></li>")
    return f"<details><summary>{len(g.runs)} run(s): commands, data sha256, machines</summary><ul>" \
           f"{''.join(items)}</ul></details>"


def leaderboard_html(groups: Sequence[Group], aggs: Mapping[int, dict[str, M.Aggregate]], decimals: int = 2,
                     show_cw: bool = False, confidence: float = 0.9, method: str = "t") -> str:
    """The whole page: legend, then per stream its sortable table and each group's curves, matrix and runs."""
    out = ["<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">",
           "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">",
           "<title>corl-bench leaderboard</title>", f"<style>{_CSS}</style></head><body>",
           "<h1>corl-bench leaderboard</h1>", f"<p class=\"legend\">{_e(legend(groups, confidence, show_cw, method))} "
           "Click a column header to sort by it.</p>"]
    tables = stream_table_data(groups, aggs, show_cw)
    out.append("<p>Streams: " + ", ".join(f"<a href=\"#{_e(slug(t.stream))}\">{_e(t.stream)}</a>" for t in tables)
               + "</p>")
    for t in tables:
        out.append(f"<h2 id=\"{_e(slug(t.stream))}\">{_e(t.stream)}</h2>")
        out.append(f"<p class=\"caption\">{_e(t.what)}, {t.n_tasks} tasks. {_e(t.notes)}</p>")
        head = TABLE_HEAD + [title for _, title in t.columns] + ["wall (min)"]
        out.append("<table class=\"leaderboard\"><thead><tr>" + "".join(f"<th>{_e(h)}</th>" for h in head)
                   + "</tr></thead><tbody>")
        for i in t.members:
            g = groups[i]
            proto = protocol_cells(g)
            anchor = _e(slug(g.label, g.stream))
            cells = [f"<td data-sort=\"{_e(g.label)}\"><a href=\"#{anchor}\">{_e(g.label)}</a></td>"]
            cells += [f"<td data-sort=\"{_e(c)}\">{_e(c)}</td>" for c in proto]
            for k, _ in t.columns:
                agg = aggs[i].get(k)
                cells.append(f"<td data-sort=\"{_sort_key(agg)}\">{_e(format_cell(agg, len(g.runs), decimals))}</td>")
            wall = aggs[i].get("wall_time_s")
            cells.append(f"<td data-sort=\"{_sort_key(wall)}\">{_e(wall_cell(aggs[i]))}</td>")
            out.append("<tr>" + "".join(cells) + "</tr>")
        out.append("</tbody></table>")
        for i in t.members:
            g = groups[i]
            out.append(f"<div class=\"group\" id=\"{_e(slug(g.label, g.stream))}\"><h3>{_e(g.label)} on "
                       f"{_e(g.stream)}</h3>")
            svg = _curve_svg(g)
            if svg:
                out.append(f"<p class=\"caption\">Learning curves: mean over {len(g.runs)} seed(s) per evaluated "
                           "task; dashed lines at task changes.</p>" + svg)
            out.append("<p class=\"caption\">Evaluation matrix (mean over seeds): row = after training task, "
                       "column = evaluated task.</p>" + _matrix_table(g) + _runs_details(g) + "</div>")
    out.append(f"<script>{_SORT_JS}</script></body></html>")
    return "\n".join(out) + "\n"
