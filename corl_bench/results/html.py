"""The leaderboard as one self-contained HTML page (`corl-report --format html`, `--out` writes
`index.html`): nothing is fetched when it is viewed.

The page is what a researcher shares: the headline stream first (`tables.ordered_streams`: the
paper's data, then the other success streams, then return streams), per stream its table (mean
with the interval below it; the protocol columns behind one checkbox, so that every table fits a
1,400 px window), sortable by a click (the first click puts the best first; an arrow marks the
order shown), then per group a collapsed section with its learning curves as inline SVG (mean
over seeds per task with its interval band, labelled ticks, a colour-blind-safe palette of
Okabe-Ito colours and line styles that tells 32 tasks apart), its evaluation matrix shaded in
cividis, and its runs with a `corl-run` command that pastes as it is, the sha256 of every training
dataset, the machine and the numerics. Every name and string is HTML-escaped.
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from corl_bench import metrics as M
from corl_bench.results.aggregate import Group
from corl_bench.results.command import run_command
from corl_bench.results.plots import line_style
from corl_bench.results.tables import (
    LOWER_IS_BETTER,
    _fmt,
    _primary,
    legend,
    protocol_cells,
    slug,
    stream_table_data,
    wall_cell,
)

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px auto;padding:0 16px;color:#222;
max-width:1360px}
h1{font-size:1.5em}h2{margin-top:2em;border-bottom:1px solid #ccc}h3{font-size:1.05em;margin:0;display:inline}
table{border-collapse:collapse;font-size:.85em;margin:.5em 0;max-width:100%}
th,td{border:1px solid #ddd;padding:3px 6px;text-align:right;vertical-align:top}
td:first-child,th:first-child{text-align:left;max-width:16em;overflow-wrap:anywhere}
table.leaderboard th{background:#f3f3f3;cursor:pointer;user-select:none;white-space:nowrap}
table.leaderboard th:after{content:" \\21C5";color:#aaa;font-size:.85em}
table.leaderboard th.sorted-asc:after{content:" \\25B2";color:#222}
table.leaderboard th.sorted-desc:after{content:" \\25BC";color:#222}
.ci{display:block;font-size:.8em;color:#666;white-space:nowrap}
.proto{display:none}body:has(#show-protocol:checked) .proto{display:table-cell}
table.matrix td{min-width:2.4em;text-align:center;font-size:.9em}table.matrix th{background:#f3f3f3}
.legend{font-size:.85em;color:#444;max-width:1100px}.caption{font-size:.9em;color:#333;max-width:1100px}
details{margin:.3em 0}summary{cursor:pointer}code{font-size:.85em;overflow-wrap:anywhere}
code.cmd{user-select:all;background:#f6f6f6;padding:1px 3px}
details.group{border-left:3px solid #ddd;padding-left:12px;margin:.4em 0}details.group[open]{margin-bottom:1.2em}
.summary-note{color:#555;font-size:.9em}svg{background:#fff;max-width:100%;height:auto}
"""

_SORT_JS = r"""
function sortTable(t,i,asc){
  var ths=t.tHead.rows[0].cells, rows=Array.prototype.slice.call(t.tBodies[0].rows);
  Array.prototype.forEach.call(ths,function(h){h.classList.remove("sorted-asc","sorted-desc");h.removeAttribute("aria-sort")});
  ths[i].classList.add(asc?"sorted-asc":"sorted-desc"); ths[i].setAttribute("aria-sort",asc?"ascending":"descending");
  rows.sort(function(a,b){
    var x=a.cells[i].dataset.sort, y=b.cells[i].dataset.sort;
    if(x===""&&y!=="") return 1; if(y===""&&x!=="") return -1;   // undefined values last, either way
    var nx=parseFloat(x), ny=parseFloat(y);
    var c=(!isNaN(nx)&&!isNaN(ny))?nx-ny:String(x).localeCompare(String(y));
    return asc?c:-c;});
  rows.forEach(function(r){t.tBodies[0].appendChild(r)});
}
document.querySelectorAll("table.leaderboard").forEach(function(t){
  Array.prototype.forEach.call(t.tHead.rows[0].cells,function(th,i){
    th.addEventListener("click",function(){
      // the first click puts the best first (data-best), a second reverses
      var c=th.classList, asc=c.contains("sorted-desc")?true:c.contains("sorted-asc")?false:th.dataset.best==="asc";
      sortTable(t,i,asc);});
  });
  t.dataset.sortable="ready";
});
// #sort=N sorts every table by its column N on load (#sort=N- descending): a view that can be linked
(function(){var m=location.hash.match(/sort=(\d+)(-?)/); if(!m) return;
  document.querySelectorAll("table.leaderboard").forEach(function(t){
    if(t.tHead.rows[0].cells[+m[1]]) sortTable(t,+m[1],!m[2]);});})();
// a link to a collapsed section opens it
function openTarget(){var id=decodeURIComponent(location.hash.slice(1)); var d=id&&document.getElementById(id);
  if(d&&d.tagName==="DETAILS") d.open=true;}
window.addEventListener("hashchange",openTarget); openTarget();
"""


def _e(text: Any) -> str:
    return html.escape(str(text), quote=True)


def _sort_key(agg: M.Aggregate | None) -> str:
    return "" if agg is None or not math.isfinite(agg.mean) else repr(float(agg.mean))


def _cell(agg: M.Aggregate | None, n_seeds: int, decimals: int) -> str:
    """A table cell's content: the mean, its interval below it in small type (several seeds)."""
    if agg is None or not math.isfinite(agg.mean):
        return "—"
    mean = _e(_fmt(agg.mean, decimals))
    if n_seeds < 2:
        return mean
    return f'{mean}<span class="ci">[{_e(_fmt(agg.ci[0], decimals))}, {_e(_fmt(agg.ci[1], decimals))}]</span>'


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About `n` round tick values covering [lo, hi] (1, 2, 2.5 or 5 times a power of ten apart)."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(n - 1, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    return [first + k * step for k in range(int((hi - first) / step + 1e-9) + 1)]


def _tick_label(v: float) -> str:
    """A tick's label: 12k for 12,000, 1.5M, 0.25 (no binary noise)."""
    a = abs(v)
    if a >= 1e6:
        return f"{v / 1e6:.3g}M"
    if a >= 1e3:
        return f"{v / 1e3:.3g}k"
    return f"{v:.3g}"


def _curve_stats(g: Group, j: int, confidence: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, interval low, interval high) over seeds of task `j`'s curve (Student t; the mean
    itself where fewer than two seeds were evaluated at a step)."""
    from scipy import stats

    per_step: dict[float, list[float]] = {}
    for r in g.runs:
        if r.curves is None:
            continue
        sel = r.curves.eval_task == j
        for s, v in zip(r.curves.step[sel], r.curves.value[sel]):
            if math.isfinite(float(v)):
                per_step.setdefault(float(s), []).append(float(v))
    steps = np.array(sorted(per_step))
    mean, lo, hi = (np.empty(len(steps)) for _ in range(3))
    for k, s in enumerate(steps):
        vals = np.array(per_step[s])
        mean[k] = vals.mean()
        if len(vals) > 1:
            half = float(stats.t.ppf((1 + confidence) / 2, len(vals) - 1)) * vals.std(ddof=1) / math.sqrt(len(vals))
        else:
            half = 0.0
        lo[k], hi[k] = mean[k] - half, mean[k] + half
    return steps, mean, lo, hi


def _curve_svg(g: Group, confidence: float = 0.9, width: int = 900) -> str:
    """The group's curves as an inline SVG: per evaluated task the mean over seeds with its interval
    band, labelled ticks on both axes, dashed lines at task changes, a legend that holds every task
    ('' without curves)."""
    runs = [r for r in g.runs if r.curves is not None and len(r.curves)]
    if not runs:
        return ""
    I = len(g.tasks)
    series = [_curve_stats(g, j, confidence) for j in range(I)]
    success = g.metric_kind == "success"
    if success:
        lo, hi = 0.0, 1.0
    else:
        vals = np.concatenate([np.concatenate([s[2], s[3]]) for s in series if len(s[0])])
        lo, hi = float(np.nanmin(vals)), float(np.nanmax(vals))
        if hi <= lo:
            hi = lo + 1.0
        ticks = nice_ticks(lo, hi)
        lo, hi = min(lo, ticks[0]), max(hi, ticks[-1])
    steps = np.concatenate([s[0] for s in series])
    x0, x1 = float(steps.min()), float(steps.max())
    x0 = min(x0, 0.0)
    x1 = max(x1, float(I * g.steps_per_task), x0 + 1.0)
    legend_w = 200
    pad_l, pad_r, pad_t, pad_b = 54, legend_w + 16, 12, 44
    plot_h = 220
    height = max(pad_t + plot_h + pad_b, pad_t + 14 * I + 16)
    plot_w = width - pad_l - pad_r

    def px(s: float) -> float:
        return pad_l + (s - x0) / (x1 - x0) * plot_w

    def py(v: float) -> float:
        return pad_t + (1 - (min(max(v, lo), hi) - lo) / (hi - lo)) * plot_h

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
             f'viewBox="0 0 {width} {height}" role="img" aria-label="{_e(g.label)} learning curves" '
             'font-family="system-ui,sans-serif">']
    for v in (nice_ticks(0.0, 1.0) if success else nice_ticks(lo, hi)):
        y = py(v)
        parts.append(f'<line x1="{pad_l}" y1="{y:.1f}" x2="{pad_l + plot_w}" y2="{y:.1f}" stroke="#eee"/>'
                     f'<text x="{pad_l - 5}" y="{y + 4:.1f}" font-size="11" text-anchor="end">{_tick_label(v)}</text>')
    for v in nice_ticks(x0, x1, 6):
        x = px(v)
        parts.append(f'<line x1="{x:.1f}" y1="{pad_t + plot_h}" x2="{x:.1f}" y2="{pad_t + plot_h + 4}" stroke="#444"/>'
                     f'<text x="{x:.1f}" y="{pad_t + plot_h + 16}" font-size="11" text-anchor="middle">'
                     f'{_tick_label(v)}</text>')
    for i in range(1, I):  # task boundaries
        xb = px(i * g.steps_per_task)
        parts.append(f'<line x1="{xb:.1f}" y1="{pad_t}" x2="{xb:.1f}" y2="{pad_t + plot_h}" stroke="#bbb" '
                     'stroke-dasharray="3,3"/>')
    parts.append(f'<rect x="{pad_l}" y="{pad_t}" width="{plot_w}" height="{plot_h}" fill="none" stroke="#444"/>'
                 f'<text x="{pad_l + plot_w / 2:.0f}" y="{pad_t + plot_h + 34}" font-size="12" text-anchor="middle">'
                 'global training step</text>'
                 f'<text transform="translate(14,{pad_t + plot_h / 2:.0f}) rotate(-90)" font-size="12" '
                 f'text-anchor="middle">{"success rate" if success else "return"}</text>')
    for j, (s_u, mean, blo, bhi) in enumerate(series):
        if not len(s_u):
            continue
        color, dash, _ = line_style(j)
        if len(runs) > 1:
            band = [f"{px(a):.1f},{py(b):.1f}" for a, b in zip(s_u, bhi)]
            band += [f"{px(a):.1f},{py(b):.1f}" for a, b in zip(s_u[::-1], blo[::-1])]
            parts.append(f'<polygon fill="{color}" fill-opacity="0.18" stroke="none" points="{" ".join(band)}"/>')
        pts = " ".join(f"{px(a):.1f},{py(b):.1f}" for a, b in zip(s_u, mean))
        da = f' stroke-dasharray="{dash}"' if dash else ""
        parts.append(f'<polyline fill="none" stroke="{color}" stroke-width="1.8"{da} points="{pts}">'
                     f"<title>{j}: {_e(g.tasks[j])}</title></polyline>")
        ly = pad_t + 14 * j + 8
        lx = width - legend_w
        parts.append(f'<line x1="{lx}" y1="{ly - 4}" x2="{lx + 22}" y2="{ly - 4}" stroke="{color}" '
                     f'stroke-width="2.2"{da}/><text x="{lx + 27}" y="{ly}" font-size="11">'
                     f"{j}: {_e(g.tasks[j])}</text>")
    parts.append("</svg>")
    return "".join(parts)


def _cividis(f: float) -> tuple[str, str]:
    """(background, text colour) of a value at fraction `f` of its range: cividis, readable text on it."""
    from matplotlib import colormaps

    r, gg, b, _ = colormaps["cividis"](max(0.0, min(1.0, f)))
    lum = 0.2126 * r + 0.7152 * gg + 0.0722 * b
    return f"#{int(r * 255):02x}{int(gg * 255):02x}{int(b * 255):02x}", "#000" if lum > 0.5 else "#fff"


def _matrix_table(g: Group) -> str:
    """The seed-mean evaluation matrix as a table, each cell shaded in cividis (colour-blind safe) by its value."""
    stack = np.stack([r.matrix for r in g.runs])
    with np.errstate(all="ignore"):
        R = np.nanmean(stack, axis=0)
    success = g.metric_kind == "success"
    finite = R[np.isfinite(R)]
    lo, hi = (0.0, 1.0) if success else ((float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0))
    rows = ["<table class=\"matrix\"><tr><th>after \\ on</th>" + "".join(
        f"<th title=\"{_e(t)}\">{j}</th>" for j, t in enumerate(g.tasks)) + "</tr>"]
    for k in range(R.shape[0]):
        cells = []
        for v in R[k]:
            if not math.isfinite(v):
                cells.append("<td></td>")
                continue
            bg, fg = _cividis((v - lo) / (hi - lo) if hi > lo else 0.5)
            cells.append(f'<td style="background:{bg};color:{fg}">{v:.2f}</td>' if success else
                         f'<td style="background:{bg};color:{fg}">{v:.0f}</td>')
        rows.append(f"<tr><th>{'before' if k == 0 else f'task {k - 1}'}</th>{''.join(cells)}</tr>")
    return "".join(rows) + "</table>"


def _runs_details(g: Group) -> str:
    """Each run of the group: seed, a pasteable corl-run command, the training data's sha256, machine and numerics."""
    items = []
    for r in g.runs:
        m = r.config.get("machine") if isinstance(r.config.get("machine"), Mapping) else {}
        machine = f"{m.get('cpu', '?')} [{m.get('cpu_isa', '?')}] ({m.get('cpus', '?')} CPUs)" if m else "not recorded"
        n = r.numerics
        data = "".join(f"<li>{_e(d.get('task'))}/{_e(d.get('quality'))}: {_e(d.get('episodes'))} episodes, "
                       f"sha256 <code>{_e(d.get('sha256'))}</code></li>"
                       for d in r.config.get("train_data") or [] if isinstance(d, Mapping))
        items.append(f"<li>seed {r.seed} (<code>{_e(r.path.name)}</code>): <code class=\"cmd\">"
                     f"{_e(run_command(r.config))}</code><br>machine {_e(machine)}; training {_e(n['train'])}, "
                     f"sampling {_e(n['sample'])}; data version {_e(r.data_version)}"
                     f"<details><summary>training data ({len(r.config.get('train_data') or [])} datasets, "
                     f"sha256)</summary><ul>{data}</ul></details></li>")
    return f"<p class=\"caption\">Runs: each line's command makes that run again.</p><ul>{''.join(items)}</ul>"


#: The protocol columns (hidden until "show protocol columns" is ticked) and the first-click direction per column.
_PROTO_HEAD = ["train ep/task", "eval ep", "steps/task", "kept data"]


def leaderboard_html(groups: Sequence[Group], aggs: Mapping[int, dict[str, M.Aggregate]], decimals: int = 2,
                     show_cw: bool = False, confidence: float = 0.9, method: str = "t") -> str:
    """The whole page: streams in reading order, each with its sortable table and collapsed per-group sections."""
    tables = stream_table_data(groups, aggs, show_cw, headline_first=True)
    out = ["<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">",
           "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">",
           "<title>corl-bench leaderboard</title>", f"<style>{_CSS}</style></head><body>",
           "<h1>corl-bench leaderboard</h1>",
           "<p>Streams: " + ", ".join(f"<a href=\"#{_e(slug(t.stream))}\">{_e(t.stream)}</a>" for t in tables)
           + "</p>",
           "<p class=\"legend\">Each cell: the mean over seeds, its interval below. Click a column header to sort "
           "(the first click puts the best first; ▼ marks the order shown); click an algorithm for its curves, "
           "matrix and runs. <label><input type=\"checkbox\" id=\"show-protocol\"> show the protocol columns "
           "(training and evaluation episodes, steps per task, kept data, wall time)</label></p>",
           f"<details class=\"legend\"><summary>What the numbers are</summary><p>"
           f"{_e(legend(groups, confidence, show_cw, method))}</p></details>"]
    for t in tables:
        out.append(f"<h2 id=\"{_e(slug(t.stream))}\">{_e(t.stream)}</h2>")
        out.append(f"<p class=\"caption\">{_e(t.what)}, {t.n_tasks} tasks. {_e(t.notes)}</p>")
        primary = _primary(groups[t.members[0]])
        head = [("algorithm", "asc", ""), ("seeds", "desc", "")] + [(h, "asc", "proto") for h in _PROTO_HEAD]
        head += [(title, "asc" if k in LOWER_IS_BETTER else "desc", "") for k, title in t.columns]
        head.append(("wall (min)", "asc", "proto"))
        shown = 2 + len(_PROTO_HEAD) + [k for k, _ in t.columns].index(primary) if primary in dict(t.columns) else -1
        ths = []
        for col, (h, best, cls) in enumerate(head):
            classes = " ".join(c for c in (cls, "sorted-desc" if col == shown else "") if c)
            aria = ' aria-sort="descending"' if col == shown else ""
            ths.append(f"<th data-best=\"{best}\"{f' class={chr(34)}{classes}{chr(34)}' if classes else ''}{aria}"
                       f" title=\"{'lower' if best == 'asc' else 'higher'} first on the first click\">{_e(h)}</th>")
        out.append("<table class=\"leaderboard\"><thead><tr>" + "".join(ths) + "</tr></thead><tbody>")
        for i in t.members:
            g = groups[i]
            proto = protocol_cells(g)
            anchor = _e(slug(g.label, g.stream))
            cells = [f"<td data-sort=\"{_e(g.label)}\"><a href=\"#{anchor}\">{_e(g.label)}</a></td>",
                     f"<td data-sort=\"{len(g.runs)}\">{len(g.runs)}</td>"]
            cells += [f"<td class=\"proto\" data-sort=\"{_e(c)}\">{_e(c)}</td>" for c in proto[1:]]
            for k, _ in t.columns:
                agg = aggs[i].get(k)
                cells.append(f"<td data-sort=\"{_sort_key(agg)}\">{_cell(agg, len(g.runs), decimals)}</td>")
            wall = aggs[i].get("wall_time_s")
            cells.append(f"<td class=\"proto\" data-sort=\"{_sort_key(wall)}\">{_e(wall_cell(aggs[i]))}</td>")
            out.append("<tr>" + "".join(cells) + "</tr>")
        out.append("</tbody></table>")
        for i in t.members:
            g = groups[i]
            main = aggs[i].get(primary)
            note = "" if main is None else f" — {dict(t.columns).get(primary, primary)} {_fmt(main.mean, decimals)}"
            out.append(f"<details class=\"group\" id=\"{_e(slug(g.label, g.stream))}\"><summary><h3>{_e(g.label)} "
                       f"on {_e(g.stream)}</h3><span class=\"summary-note\">{_e(note)}, {len(g.runs)} seed(s)"
                       f"</span></summary>")
            svg = _curve_svg(g, confidence)
            if svg:
                band = (f"with its {round(100 * confidence)}% Student-t interval over seeds (band)" if len(g.runs) > 1
                        else "one seed")
                out.append(f"<p class=\"caption\">Learning curves: mean over {len(g.runs)} seed(s) per evaluated "
                           f"task {band}; dashed lines at task changes.</p>" + svg)
            out.append("<p class=\"caption\">Evaluation matrix (mean over seeds): row = after training task, "
                       "column = evaluated task; shaded in cividis, dark low, light high.</p>"
                       + _matrix_table(g) + _runs_details(g) + "</details>")
    out.append(f"<script>{_SORT_JS}</script></body></html>")
    return "\n".join(out) + "\n"


__all__ = ["leaderboard_html", "nice_ticks"]
