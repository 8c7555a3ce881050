"""`corl-report --format html`: one self-contained page, opened in a real headless browser."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from corl_bench import results as res

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
ARTIFACTS = Path(os.environ.get("CORL_BENCH_TEST_ARTIFACTS", Path(__file__).resolve().parents[1] / "test-artifacts"))
# the virtual time budget lets the page (and its script) finish before a dump or a screenshot on a busy machine
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-sync",
         "--disable-background-networking", "--disable-component-update", "--virtual-time-budget=10000"]


def _runs(root: Path) -> None:
    tasks = ["hammer-v3", "push-v3"]
    for algo, scale in (("alpha", 1.0), ("beta<&>", 0.5)):
        for seed in (0, 1, 2):
            d = root / algo.strip("<&>") / f"s{seed}"
            res.write_config(d, {"algo": algo, "stream": "toy", "seed": seed, "preset": "cpu", "tasks": tasks,
                                 "metric": "success", "steps_per_task": 100, "command": f"corl-run --algo {algo}",
                                 "train_data": [{"task": t, "quality": "expert", "episodes": 50,
                                                 "sha256": f"{j:064x}"} for j, t in enumerate(tasks)]})
            R = np.array([[0, 0], [1, 0.1], [0.8, 1]]) * scale * (1 - 0.05 * seed)
            res.write_matrix(d, [{"after_task": a - 1, "eval_task": j, "task_name": tasks[j], "value": float(R[a, j]),
                                  "step": a * 100, "episodes": 20} for a in range(3) for j in range(2)])
            res.write_curves(d, [{"step": (i + 1) * 100, "train_task": i, "eval_task": j, "task_name": tasks[j],
                                  "value": float(R[i + 1, j])} for i in range(2) for j in range(2)])
            res.write_summary(d, {"wall_time_s": 60.0 * (1 + seed)})


def test_the_page_is_self_contained_and_escaped(tmp_path, capsys):
    _runs(tmp_path / "runs")
    assert res.main([str(tmp_path / "runs"), "--format", "html", "--out", str(tmp_path / "rep"), "--no-plots"]) == 0
    page = capsys.readouterr().out
    assert page == (tmp_path / "rep" / "index.html").read_text()
    assert "beta&lt;&amp;&gt;" in page and "beta<&>" not in page
    assert not re.search(r"(src|href)=\"(https?:)?//", page)  # nothing to fetch
    assert page.count("<svg") == 2 and page.count('class="matrix"') == 2
    assert f"{1:064x}" in page and "corl-run --algo alpha" in page  # each run's data sha256 and command


@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium: apt-get install chromium (CI installs it)")
def test_the_page_renders_and_sorts_in_headless_chromium(tmp_path, capsys):
    _runs(tmp_path / "runs")
    assert res.main([str(tmp_path / "runs"), "--format", "html", "--no-plots"]) == 0
    page = tmp_path / "index.html"
    page.write_text(capsys.readouterr().out)
    url = page.as_uri()

    def dom(fragment: str = "") -> str:
        p = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom",
                            url + fragment], capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr[-2000:]
        return p.stdout

    shown = dom()
    assert 'data-sortable="ready"' in shown  # the script ran
    rows = re.findall(r"<tr><td data-sort=\"([^\"]+)\"", shown)
    assert rows[:2] == ["alpha", "beta&lt;&amp;&gt;"]  # score order
    by_name_desc = re.findall(r"<tr><td data-sort=\"([^\"]+)\"", dom("#sort=0-"))
    assert by_name_desc[:2] == ["beta&lt;&amp;&gt;", "alpha"]
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTIFACTS / "leaderboard.png"
    subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,1600",
                    f"--screenshot={shot}", url], capture_output=True, timeout=120, check=True)
    from matplotlib.image import imread

    img = imread(shot)
    assert img.shape[0] == 1600 and img.shape[1] == 1200
    assert img[..., :3].std() > 0.05  # not a blank page: text, tables and curves are drawn
