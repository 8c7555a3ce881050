"""A researcher's kit II: the shared page, aggregates across tasks and seeds, the notebook API, LaTeX to paste."""

from __future__ import annotations

import dataclasses
import json
import textwrap
from pathlib import Path

import numpy as np
import pytest

import corl_bench
from corl_bench import results as res


def _write_runs(root: Path, streams: dict[str, tuple[str, int]] | None = None,
                algos: tuple[tuple[str, float], ...] = (("alpha", 1.0), ("beta", 0.6), ("gamma", 0.3)),
                seeds: tuple[int, ...] = (0, 1, 2)) -> Path:
    """Small runs of a few algorithms on a few streams (success and return), with curves and machines."""
    streams = streams or {"toy": ("success", 3), "cw10@paper": ("success", 3), "ant-dir-4": ("return", 2)}
    for stream, (metric, n) in streams.items():
        tasks = [f"task-{j}-v3" for j in range(n)]
        for algo, scale in algos:
            for seed in seeds:
                d = root / stream / algo / f"cpu-seed{seed}"
                unit = 1.0 if metric == "success" else 100.0
                res.write_config(d, {
                    "algo": algo, "stream": stream.split("@")[0], "seed": seed, "preset": "cpu", "tasks": tasks,
                    "metric": metric,
                    "steps_per_task": 100, "command": f"cli.py --algo {algo} --stream {stream} --out DIR",
                    "run_config": {"algo": algo, "stream": stream.split("@")[0], "seed": seed, "preset": "cpu",
                                   "overrides": [], "data_version": "paper" if "@paper" in stream else None,
                                   "out": "runs"},
                    "machine": {"cpu": f"CPU model {seed}", "cpus": 2},
                    "train_data": [{"task": t, "quality": "expert", "episodes": 50, "sha256": f"{j:064x}"}
                                   for j, t in enumerate(tasks)]})
                rng = np.random.default_rng(seed)
                R = np.clip(np.tril(np.ones((n + 1, n)), -1) * scale * (0.9 + 0.1 * rng.random((n + 1, n))), 0, 1)
                res.write_matrix(d, [{"after_task": a - 1, "eval_task": j, "task_name": tasks[j],
                                      "value": float(R[a, j] * unit), "step": a * 100, "episodes": 10}
                                     for a in range(n + 1) for j in range(n)])
                res.write_curves(d, [{"step": (i + 1) * 100, "train_task": i, "eval_task": j, "task_name": tasks[j],
                                      "value": float(R[i + 1, j] * unit)} for i in range(n) for j in range(n)])
                res.write_summary(d, {"wall_time_s": 60.0})
    return root


# ----------------------------------------------------------------------------- C: the notebook API


NOTEBOOK = """
import corl_bench
from corl_bench.collect import collect_dataset

collect_dataset("push-v3", "expert", episodes=2, progress=False)
# a cell: one seed as an int, the output folder as a str
runs = corl_bench.run_experiment("finetune", "push-v3", seeds=0, preset="smoke", eval_episodes=1,
                                 out=OUT, progress=False)
# a cell: the runs found again from a str path, the leaderboard as a table
dirs = corl_bench.find_runs(OUT)
table = corl_bench.leaderboard(OUT)
md = corl_bench.markdown_leaderboard(runs)
"""


def test_a_notebook_calls_the_api_with_str_paths_and_an_int_seed(tmp_path, isolated_cache, capsys):
    ns: dict = {"OUT": str(tmp_path / "runs")}
    exec(compile(textwrap.dedent(NOTEBOOK), "notebook", "exec"), ns)  # noqa: S102 - the cells above
    assert [r.seed for r in ns["runs"]] == [0] and len(ns["dirs"]) == 1
    table = ns["table"]
    import pandas as pd

    assert isinstance(table, pd.DataFrame) and list(table["algorithm"]) == ["finetune"]
    assert {"performance", "performance_ci_low", "forgetting", "n_seeds"} <= set(table.columns)
    assert table["performance"].iloc[0] == pytest.approx(ns["runs"][0].metrics["performance"])
    assert "Cells:" in table.attrs["legend"] and "| finetune |" in ns["md"]


def test_find_runs_and_leaderboard_take_one_str_or_path(tmp_path):
    root = _write_runs(tmp_path / "runs", {"toy": ("success", 2)}, seeds=(0, 1))
    assert res.find_runs(str(root)) == res.find_runs(root) == res.find_runs([root]) and len(res.find_runs(root)) == 6
    df = corl_bench.leaderboard(root)
    assert list(df["algorithm"]) == ["alpha", "beta", "gamma"] and list(df["rank"]) == [1, 2, 3]
    assert (df["performance_ci_low"] <= df["performance"]).all()
    with pytest.raises(FileNotFoundError, match="nowhere does not exist"):
        corl_bench.find_runs(str(tmp_path / "nowhere"))


def test_seeds_take_an_int_or_a_list_and_bad_seeds_name_the_argument(isolated_cache):
    from corl_bench.harness.api import _seeds

    assert _seeds(0) == [0] and _seeds([0, 2]) == [0, 2] and _seeds(range(3)) == [0, 1, 2]
    for bad, err in (("0", TypeError), (1.5, TypeError), (True, TypeError), ([0, "1"], TypeError),
                     ([-1], ValueError), ([], ValueError), ([1, 1], ValueError)):
        with pytest.raises(err, match="seeds"):
            corl_bench.plan("finetune", "push-v3", seeds=bad, preset="smoke")


def test_api_errors_name_arguments_not_flags(tmp_path, isolated_cache):
    from corl_bench.collect import collect_dataset

    collect_dataset("push-v3", "expert", episodes=2, progress=False)
    with pytest.raises(ValueError, match=r"overrides \{'lr': 'abc'\}") as e:
        corl_bench.plan("finetune", "push-v3", seeds=0, preset="smoke", overrides={"lr": "abc"})
    assert "--set" not in str(e.value)
    (cfg,) = corl_bench.plan("finetune", "push-v3", seeds=0, preset="smoke", out=tmp_path / "o",
                             overrides={"lr": 1e-3})  # a Path for out=
    other = dataclasses.replace(cfg, overrides=("lr=0.01",))
    res.write_json(cfg.run_dir() / "config.json", {"run_config": dataclasses.asdict(other)})
    with pytest.raises(ValueError, match="already holds a run with other settings") as e:
        corl_bench.plan("finetune", "push-v3", seeds=0, preset="smoke", out=str(tmp_path / "o"),
                        overrides={"lr": 1e-3})
    assert "--out" not in str(e.value) and "out=" in str(e.value)


# ----------------------------------------------------------------------------- D: LaTeX to paste


def _tex_table(tex: str, stream: str) -> tuple[list[str], list[list[str]], str]:
    """(header cells, body rows, caption) of the LaTeX table labelled tab:corl-bench-<stream>."""
    block = tex.split(f"\\label{{tab:corl-bench-{res.slug(stream)}}}", 1)
    caption = block[0].rsplit("\\caption{", 1)[1]
    head, body = block[1].split("\\toprule\n", 1)[1].split("\\midrule\n", 1)
    body = body.split("\\bottomrule", 1)[0]
    cells = [[c.strip() for c in ln.removesuffix("\\\\").split(" & ")] for ln in body.strip().splitlines()]
    return [c.strip() for c in head.strip().removesuffix("\\\\").split(" & ")], cells, caption


def test_latex_defaults_to_a_narrow_table_with_the_best_in_bold(tmp_path, capsys):
    root = _write_runs(tmp_path / "runs", {"toy": ("success", 3)})
    assert res.main([str(root), "--format", "latex", "--no-plots"]) == 0
    head, rows, caption = _tex_table(capsys.readouterr().out, "toy")
    assert head == ["algorithm", "seeds", "P$\\uparrow$", "FT$\\uparrow$", "F$\\downarrow$"]
    assert all(len(r) == 5 and "[" not in " ".join(r) for r in rows)  # no intervals by default
    assert rows[0][0] == "alpha" and rows[0][2].startswith("\\textbf{")  # the highest P in bold
    f_bold = [r[0] for r in rows if r[4].startswith("\\textbf{")]
    f_vals = {r[0]: float(r[4].removeprefix("\\textbf{").rstrip("}")) for r in rows}
    assert f_bold == [min(f_vals, key=f_vals.get)]  # forgetting: the lowest is the best
    assert "3 seeds, 100 gradient steps per task, 10 evaluation episodes per task, 50 training" in caption
    assert caption.count("CPU model") == 1 and "Machines: 3 models" in caption  # one line for the machines


def test_latex_columns_are_chosen_and_intervals_are_optional(tmp_path, capsys):
    root = _write_runs(tmp_path / "runs", {"toy": ("success", 3)})
    assert res.main([str(root), "--format", "latex", "--no-plots", "--columns", "F,P", "--intervals"]) == 0
    head, rows, _ = _tex_table(capsys.readouterr().out, "toy")
    assert head == ["algorithm", "seeds", "F$\\downarrow$", "P$\\uparrow$"]
    assert all("{\\scriptsize [" in r[2] for r in rows)
    assert res.main([str(root), "--format", "latex", "--no-plots", "--columns", "P,bogus"]) == 2
    err = capsys.readouterr().err
    assert "'bogus'" in err and "P+FT-F" in err and err.count("\n") == 1


# ----------------------------------------------------------------------------- A: the page a researcher shares

import re  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-sync",
         "--disable-background-networking", "--disable-component-update", "--virtual-time-budget=10000"]
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="no Chromium: apt-get install chromium (CI installs it)")


def _page(root: Path, capsys, *extra: str) -> str:
    assert res.main([str(root), "--format", "html", "--no-plots", *extra]) == 0
    return capsys.readouterr().out


def test_the_page_opens_with_the_headline_stream_and_collapses_the_sections(tmp_path, capsys):
    page = _page(_write_runs(tmp_path / "runs"), capsys)
    order = re.findall(r'<h2 id="[^"]*">([^<]+)</h2>', page)
    assert order == ["cw10@paper", "toy", "ant-dir-4"]  # the paper's data first, the return stream last
    assert page.count('<details class="group"') == 9 and "<details open" not in page
    # the recorded command (a script and a placeholder folder) is replaced by one that pastes
    assert "cli.py" not in page and "--out DIR" not in page
    assert "corl-run --algo alpha --stream cw10 --data-version paper --preset cpu --seeds 1" in page
    assert "hsl(" not in page and "#E69F00" in page  # no red-green shading; Okabe-Ito lines
    first_svg = page.split("<svg", 1)[1].split("</svg>", 1)[0]
    assert "<polygon" in first_svg  # the interval band over seeds
    assert len(re.findall(r'text-anchor="end">[^<]+</text>', first_svg)) >= 5  # y ticks
    assert "global training step" in first_svg and "success rate" in first_svg
    primary = re.search(r'<th data-best="desc" class="sorted-desc" aria-sort="descending"[^>]*>([^<]+)</th>', page)
    assert primary and primary.group(1) == "P+FT-F"  # the initial order is marked
    assert re.search(r'<th data-best="asc"[^>]*>F</th>', page)  # forgetting: the lowest is the best


def test_a_twenty_task_legend_holds_every_task(tmp_path, capsys):
    root = _write_runs(tmp_path / "runs", {"cw20": ("success", 20)}, algos=(("alpha", 1.0),), seeds=(0, 1))
    svg = _page(root, capsys).split("<svg", 1)[1].split("</svg>", 1)[0]
    height = float(re.search(r'height="(\d+)"', svg).group(1))
    legend_y = [float(y) for y in re.findall(r'<text x="\d+" y="([\d.]+)" font-size="11">\d+: task-', svg)]
    assert len(legend_y) == 20 and max(legend_y) < height
    lines = re.findall(r"<polyline[^>]*>", svg)
    assert len(lines) == 20 and 0 < sum("stroke-dasharray" in ln for ln in lines) < 20  # past 8 colours, styles


def test_many_warnings_are_one_line(tmp_path, capsys):
    root = _write_runs(tmp_path / "runs", {"toy": ("success", 2)}, seeds=(0, 1, 2, 3))
    for d in list(root.rglob("cpu-seed2")) + list(root.rglob("cpu-seed3")):
        (d / res.MATRIX_FILE).unlink()  # a warning per incomplete run
    assert res.main([str(root), "--out", str(tmp_path / "rep"), "--no-plots"]) == 0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("corl-report:")]
    assert len(lines) == 1 and "6 warnings" in lines[0] and "--warnings all" in lines[0], err
    assert "incomplete runs skipped" in lines[0]
    assert res.main([str(root), "--no-plots", "--warnings", "all"]) == 0
    assert capsys.readouterr().err.count("skipping incomplete run") == 6


@needs_chromium
def test_every_table_fits_1400_px_and_the_first_click_puts_the_best_first(tmp_path, capsys):
    root = _write_runs(tmp_path / "runs", {"cw10@paper": ("success", 10), "ant-dir-4": ("return", 4)},
                       algos=tuple((f"algorithm-with-a-long-name-{k}+ewc", 1 - 0.1 * k) for k in range(6)))
    page = _page(root, capsys)
    probe = """<script>
    var w=document.documentElement.clientWidth, over=[];
    document.querySelectorAll("details").forEach(function(d){d.open=true});
    document.querySelectorAll("table").forEach(function(t,i){
      if(t.getBoundingClientRect().right>w+0.5||t.scrollWidth>t.clientWidth+1) over.push(i)});
    var t=document.querySelector("table.leaderboard"), ths=t.tHead.rows[0].cells, fcol=-1;
    for(var i=0;i<ths.length;i++) if(ths[i].textContent==="F") fcol=i;
    ths[fcol].click();
    var f=Array.prototype.map.call(t.tBodies[0].rows,function(r){return parseFloat(r.cells[fcol].dataset.sort)});
    var fcls=ths[fcol].className; ths[fcol+1].click();  // P+FT-F after F: higher is better
    var s=Array.prototype.map.call(t.tBodies[0].rows,function(r){return parseFloat(r.cells[fcol+1].dataset.sort)});
    var p=document.createElement("pre"); p.id="probe";
    p.textContent=JSON.stringify({width:w, over:over, tables:document.querySelectorAll("table").length, f:f,
                                  arrow:fcls, s:s});
    document.body.appendChild(p);</script></body>"""
    html = tmp_path / "probe.html"
    html.write_text(page.replace("</body>", probe))
    p = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1400,1000",
                        "--dump-dom", html.as_uri()], capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr[-2000:]
    got = json.loads(re.search(r'<pre id="probe">(.*?)</pre>', p.stdout).group(1).replace("&quot;", '"'))
    assert got["width"] <= 1400 and got["tables"] >= 14 and got["over"] == []
    assert got["f"] == sorted(got["f"]) and "sorted-asc" in got["arrow"]  # forgetting: lowest first
    assert got["s"] == sorted(got["s"], reverse=True)  # the total score: highest first


@needs_chromium
def test_the_screenshot_comes_from_the_same_command(tmp_path, capsys):
    root = _write_runs(tmp_path / "runs", {"toy": ("success", 3)})
    shot = tmp_path / "img" / "page.png"
    assert res.main([str(root), "--out", str(tmp_path / "rep"), "--no-plots", "--screenshot", str(shot)]) == 0
    from matplotlib.image import imread

    img = imread(shot)
    assert img.shape[1] == 1400 and img[..., :3].std() > 0.05


# ----------------------------------------------------------------------------- B: aggregates across tasks and seeds


def test_aggregates_are_rliables_with_figures_per_stream(tmp_path, capsys):
    pytest.importorskip("rliable", reason="the aggregate extra: pip install corl-bench[aggregate]")
    from scipy import stats

    root = _write_runs(tmp_path / "runs", {"toy": ("success", 4), "ant-dir-4": ("return", 2)})
    out = tmp_path / "agg"
    assert res.main([str(root), "--aggregate", "--aggregate-reps", "50", "--out", str(out),
                     "--improvement", "alpha,gamma"]) == 0
    cap = capsys.readouterr()
    md = cap.out
    assert "| method | runs | IQM | mean | median | optimality gap |" in md and "## toy" in md
    assert "## ant-dir-4" not in md and "ant-dir-4 left out" in cap.err  # raw returns: no common scale
    assert "P(alpha > gamma) = 1.00" in md
    runs = [res.read_run(d) for d in res.find_runs(root / "toy" / "alpha")]
    pooled = np.concatenate([res.run_metrics(r)["per_task"]["performance"] for r in runs])
    iqm = stats.trim_mean(pooled, 0.25)
    row = next(ln for ln in md.splitlines() if ln.startswith("| alpha |"))
    assert row.split(" | ")[2].startswith(f"{iqm:.2f} [")
    names = {p.name for p in out.iterdir()}
    assert {"aggregates.md", "aggregates.csv", "methods_toy.png", "aggregates_toy.png", "profiles_toy.png",
            "methods_ant-dir-4.png"} <= names  # every stream's P figure, the return stream's too
    assert "probability of improvement" in (out / "aggregates.csv").read_text()


def test_aggregates_without_rliable_name_the_extra(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "rliable", None)  # as if not installed
    root = _write_runs(tmp_path / "runs", {"toy": ("success", 2)}, seeds=(0, 1))
    assert res.main([str(root), "--aggregate"]) == 2
    err = capsys.readouterr().err
    assert "pip install corl-bench[aggregate]" in err and err.count("\n") == 1
