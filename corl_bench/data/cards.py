"""Data cards: a Hugging Face dataset card per dataset, a return histogram, a summary table in the
shape of the paper's statistics tables, and a manifest of checksums.

Layout of a cards directory (the same as a Hub repo made by `corl-data push`, minus the data):
  README.md                       summary: our statistics beside the paper's, scripted success
  manifest.json                   per dataset: file, sha256 (data), file_sha256 (bytes), size, counts
  <task>/<quality>.md             the dataset's card (YAML front matter + description)
  <task>/<quality>_returns.png    histogram of episode returns
  scripted_success.json           optional, written by benchmarks/scripted_success.py
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import math
import os
import re
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from corl_bench.data.dataset import OfflineDataset
from corl_bench.data.format import DatasetError, read_dataset
from corl_bench.fsutil import atomic_copy, atomic_write_bytes, atomic_write_text
from corl_bench.jsonutil import loads

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = "corl-bench-manifest"
LICENSE = "mit"


def file_sha256(path: str | os.PathLike, block: int = 1 << 22) -> str:
    """sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            h.update(chunk)
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def paper_stats() -> dict[str, Any]:
    """The paper's dataset statistics tables (corl_bench/_data/paper_dataset_stats.json)."""
    return json.loads(resources.files("corl_bench").joinpath("_data/paper_dataset_stats.json").read_text())


def paper_reference(task: str, quality: str) -> dict[str, Any]:
    """The paper's numbers for a dataset, where the paper has it (keys v1, v2 or locomotion)."""
    from corl_bench.tasks import get_task

    spec = get_task(task)
    stats = paper_stats()
    out: dict[str, Any] = {}
    if spec.suite == "metaworld":
        base = spec.name[: -len("-v3")]
        for version in ("v1", "v2"):
            for row in stats.get(f"continual_world_{version}", []):
                if row["task"] == f"{base}-{version}" and row["quality"] == quality:
                    out[version] = {"task": row["task"], "episodes": row["episodes"],
                                    "mean_success": row["mean_success"]}
    elif quality == "expert" and spec.suite == "ant-dir":
        row = stats.get("ant_dir_expert", {}).get(str(spec.param["goal_id"]))
        if row:
            out["locomotion"] = dict(row, task=f"Ant-dir goal {spec.param['goal_id']}")
    elif quality == "expert" and spec.suite == "cheetah-dir":
        key = "0" if spec.param["direction"] > 0 else "1"  # paper index 0/1 read as forward/backward
        row = stats.get("cheetah_dir_expert", {}).get(key)
        if row:
            out["locomotion"] = dict(row, paper_index=key, task=f"Cheetah-dir index {key}")
    return out


def _size_category(n: int) -> str:
    for limit, name in ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"),
                        (1_000_000, "100K<n<1M"), (10_000_000, "1M<n<10M")):
        if n < limit:
            return name
    return "10M<n<100M"


def dataset_summary(ds: OfflineDataset, path: Path | None = None) -> dict[str, Any]:
    """The numbers a card shows, computed from the data itself (not copied from the metadata)."""
    ep = ds.episode_index
    r = ep["return"].astype(np.float64)
    meta = ds.metadata
    out = {"task": meta.get("task"), "quality": meta.get("quality"), "suite": meta.get("suite"),
           "episodes": ds.num_episodes, "transitions": ds.num_transitions, "obs_dim": ds.obs_dim,
           "act_dim": ds.act_dim, "mean_success": float(np.mean(ep["success"])) if len(r) else 0.0,
           "return_mean": float(r.mean()), "return_std": float(r.std()), "return_min": float(r.min()),
           "return_median": float(np.median(r)), "return_max": float(r.max()),
           "length_mean": float(np.mean(ep["length"])), "sha256": meta.get("sha256")}
    if path is not None:
        out["file_sha256"] = file_sha256(path)
        out["bytes"] = Path(path).stat().st_size
    return out


def _small_axes() -> tuple[Any, Any]:
    """A card-sized figure and its axes (headless backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=(4.0, 2.4), dpi=80)


def _save_small(fig: Any, ax: Any, xlabel: str, ylabel: str, title: str, png: Path) -> None:
    """Label a card figure in the cards' common style, write it to `png` and close it."""
    import matplotlib.pyplot as plt

    ax.set_xlabel(xlabel, fontsize=7)
    ax.set_ylabel(ylabel, fontsize=7)
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=6)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(png, buf.getvalue())


def _histogram(ds: OfflineDataset, title: str, png: Path) -> None:
    ep = ds.episode_index
    r, s = ep["return"], ep["success"]
    fig, ax = _small_axes()
    bins = np.histogram_bin_edges(r, bins=min(30, max(5, int(math.sqrt(len(r))) + 1)))
    if ds.metadata.get("suite") == "metaworld":
        ax.hist([r[s], r[~s]], bins=bins, stacked=True, color=["#2a9d8f", "#e76f51"],
                label=[f"success ({int(s.sum())})", f"failure ({int((~s).sum())})"])
        ax.legend(fontsize=6, frameon=False)
    else:
        ax.hist(r, bins=bins, color="#457b9d")
    _save_small(fig, ax, "episode return", "episodes", title, png)


def sac_curve(sac_training: dict[str, Any] | None) -> list[dict[str, Any]]:
    """The learning-curve points of a SAC training record that show the policy (the random-action
    warm-up and checkpoints without a finished episode left out)."""
    return [c for c in (sac_training or {}).get("curve") or []
            if c.get("mean_return") is not None and not c.get("random_actions")]


def _curve_plot(meta: dict[str, Any], title: str, png: Path) -> bool:
    """The SAC learning curve of a dataset's metadata, with its medium window shaded; False if none."""
    curve = sac_curve(meta.get("sac_training"))
    if not curve:
        return False
    fig, ax = _small_axes()
    ax.plot([c["step"] for c in curve], [c["mean_return"] for c in curve], marker=".", color="#457b9d")
    pool = meta.get("behaviour_pool") or {}
    window = pool.get("window")
    total = (meta.get("sac_training") or {}).get("steps_done")
    if pool.get("band"):  # a pool chosen by return: its checkpoints, not a window
        steps = [int(m.group(1)) for n in pool.get("checkpoints", []) if (m := re.search(r"(\d+)\.zip$", n))]
        for k, step in enumerate(steps):
            ax.axvline(step, color="#e9c46a", lw=1.5, label="medium pool" if k == 0 else None)
        if steps:
            ax.legend(fontsize=6, frameon=False)
    elif window and total:
        ax.axvspan(window[0] * total, window[1] * total, color="#e9c46a", alpha=0.3, label="medium pool")
        ax.legend(fontsize=6, frameon=False)
    _save_small(fig, ax, "env steps", "training episode return", title, png)
    return True


def _fmt(x: Any, nd: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


#: What each quality means, as the paper's dataset tables define it and as it is made here
#: (Meta-World from the scripted experts, locomotion from SAC).
QUALITY_MEANING: dict[str, dict[str, str]] = {
    "expert": {
        "paper": "the final policy of a SAC trained about 1M steps on the task",
        "metaworld": "Meta-World's scripted expert policy for the task, unperturbed (actions clipped to the box)",
        "locomotion": "the final SAC policy, its mean action (deterministic)",
    },
    "medium": {
        "paper": "behaviour policies taken between the middle and the end of SAC training (mixed quality: "
                 "CW4's mean success 0.32-0.94)",
        "metaworld": "the scripted expert with a per-episode random-action rate, its strength calibrated so the "
                     "mean success falls in 0.3-0.8 (target 0.55): a mix of clean, clumsy and failed episodes",
        "locomotion": "SAC checkpoints, one drawn per episode, sampling their own Gaussian actions: those whose "
                      "own return lies in 0.3-0.7 of the paper's expert return for the task (Ant-dir's 40 goals), "
                      "or a window of training (the second half unless the card's behaviour pool names another)",
    },
    "random": {
        "paper": "not part of the paper's benchmark (its tables have expert and medium data)",
        "metaworld": "uniform random actions in the action box",
        "locomotion": "uniform random actions in the action box",
    },
}


def quality_meaning(quality: str, suite: str | None) -> tuple[str, str]:
    """(the paper's meaning, this project's) of a quality for a suite."""
    m = QUALITY_MEANING.get(quality, {})
    ours = m.get("metaworld" if suite == "metaworld" else "locomotion", "not defined")
    return m.get("paper", "not defined"), ours


def _nonfinite_lines(meta: dict[str, Any]) -> list[str]:
    """A warning paragraph for data imported with non-finite values (`corl-data import --allow-nonfinite`)."""
    bad = meta.get("nonfinite")
    if not isinstance(bad, dict) or not bad:
        return []
    counts = ", ".join(f"{int(v):,} in {k}" for k, v in bad.items() if isinstance(v, int))
    return [f"**Non-finite values.** This data was imported with NaN or infinite values ({counts}), allowed "
            "with `--allow-nonfinite`: normalizers and losses computed over it are not finite.", ""]


def _card_data(meta: dict[str, Any], summary: dict[str, Any], paper: dict[str, Any]) -> Any:
    """The card's front matter (`huggingface_hub.DatasetCardData`): license, tags, config, statistics."""
    from huggingface_hub import DatasetCardData

    task, quality = summary["task"], summary["quality"]
    rel = f"{task}/{quality}.hdf5"
    return DatasetCardData(
        license=LICENSE, pretty_name=f"corl-bench {task} {quality}",
        task_categories=["reinforcement-learning"], size_categories=[_size_category(summary["transitions"])],
        tags=["offline-reinforcement-learning", "continual-learning", "corl-bench", summary["suite"] or "unknown",
              quality],
        configs=[{"config_name": "default", "data_files": [{"split": "train", "path": rel}]}],
        corl_bench={**{k: summary[k] for k in ("task", "quality", "suite", "episodes", "transitions", "obs_dim",
                                                "act_dim", "mean_success", "return_mean", "return_std",
                                                "return_min", "return_median", "return_max", "length_mean",
                                                "sha256", "file_sha256", "bytes") if k in summary},
                    "file": rel, "policy": meta.get("policy", {}).get("kind"), "command": meta.get("command"),
                    "seed": meta.get("seed"), "created": meta.get("created"),
                    "format_version": meta.get("format_version"), "paper": paper or None},
    )


def _statistics_lines(meta: dict[str, Any], summary: dict[str, Any], png_name: str) -> list[str]:
    """The card's opening paragraph, what its quality means, and its statistics table."""
    task, quality = summary["task"], summary["quality"]
    lines = [f"# {task} — {quality}", "",
             f"Offline RL dataset of the corl-bench task `{task}` ({summary['suite']}), quality **{quality}**: "
             f"{summary['episodes']} episodes, {summary['transitions']} transitions of at most "
             f"{meta.get('episode_steps', 200)} steps. Collected by `corl-collect`; "
             f"metric `{meta.get('metric', 'success')}`.", "",
             "**What {} means.** In the paper: {}. Here: {}.".format(
                 quality, *quality_meaning(quality, summary["suite"])), "",
             *_nonfinite_lines(meta),
             "## Statistics", "", "| | value |", "|---|---|",
             f"| episodes | {summary['episodes']} |", f"| transitions | {summary['transitions']} |",
             f"| observation dim | {summary['obs_dim']} |", f"| action dim | {summary['act_dim']} |"]
    if summary["suite"] == "metaworld":
        lines.append(f"| mean success | {summary['mean_success']:.3f} |")
    return lines + [f"| return mean ± std | {summary['return_mean']:.2f} ± {summary['return_std']:.2f} |",
                    f"| return min / median / max | {summary['return_min']:.2f} / {summary['return_median']:.2f} / "
                    f"{summary['return_max']:.2f} |", f"| mean episode length | {summary['length_mean']:.1f} |", "",
                    f"![episode returns]({png_name})", ""]


def _paper_lines(paper: dict[str, Any], suite: str) -> list[str]:
    """The paper's dataset of the same task and quality, where it has one."""
    if not paper:
        return []
    lines = ["## The paper's dataset", "", "| source | episodes | mean success / return |", "|---|---|---|"]
    for key, row in paper.items():
        val = row.get("mean_success", row.get("mean_return"))
        lines.append(f"| paper {row.get('task', key)} | {row['episodes']} | {_fmt(val)} |")
    return lines + ["", "The paper's Continual World data came from Meta-World v1/v2 and SAC; this dataset is "
                        "Meta-World v3 (v1/v2 no longer exist)." if suite == "metaworld" else
                    "The paper's numbers are from its own SAC experts.", ""]


def _policy_lines(meta: dict[str, Any]) -> list[str]:
    """The behaviour policy, and how its episodes were chosen (successes only) or perturbed (medium)."""
    policy = meta.get("policy", {})
    lines = ["## Behaviour policy", "", f"- kind: `{policy.get('kind')}`"]
    for k, v in policy.items():
        if k != "kind":
            lines.append(f"- {k}: {json.dumps(v) if not isinstance(v, str) else v}")
    kept = meta.get("successful_only")
    if kept:
        lines += ["", "### Successful episodes only", "",
                  f"The expert fails on some episodes of this task, so only its successes were kept "
                  f"(`--successful-only`): episodes 0, 1, ... were rolled out in order, seeded as always, and the "
                  f"first {kept.get('episodes_kept')} that succeeded make this dataset, out of "
                  f"{kept.get('episodes_tried')} rolled out (success {_fmt(kept.get('success_of_tried'))} over "
                  f"those). A learner imitating it sees no failed attempt.", ""]
    cal = meta.get("calibration")
    if cal:
        lines += ["", "### Medium calibration", "",
                  f"Perturbation strength **{cal.get('strength')}** ({cal.get('method')}), chosen so the mean "
                  f"success lies in {cal.get('band')} (target {cal.get('target')}); calibrated success "
                  f"{_fmt(cal.get('calibrated_success'))} on {cal.get('episodes')} episodes "
                  f"({cal.get('episode_seeds', '')}).", ""]
        if cal.get("trace"):
            lines += ["| strength | success |", "|---|---|"] + [f"| {a:.4f} | {b:.3f} |" for a, b in cal["trace"]]
    return lines


def _sac_lines(meta: dict[str, Any], summary: dict[str, Any], actors: str | None) -> list[str]:
    """The SAC that made the data: budget, hyperparameters, behaviour pool and learning curve."""
    sac = meta.get("sac_training")
    if not sac:
        return []
    scope = ("one goal-conditioned policy over " + ", ".join(sac.get("tasks") or [])
             if sac.get("goal_conditioned") else "trained on this task alone")
    lines = ["", "### SAC training", "",
             f"stable-baselines3 SAC, {sac.get('steps_done')} env steps, {scope}"
             f", {(sac.get('wall_seconds') or 0) / 60:.1f} min wall on a shared 2-core CPU. "
             f"Hyperparameters: `{json.dumps(sac.get('hyperparameters'))}`."
             + (f" The final policy is stored beside the dataset as `{meta['policy_file']}`."
                if meta.get("policy_file") else "")
             + _finetune_sentence(sac) + _actors_sentence(meta, summary, actors) + _budget_sentence(sac, summary),
             ""]
    pool = meta.get("behaviour_pool")
    if pool and pool.get("band"):  # chosen by return: each checkpoint's own return, and which ones were kept
        band = pool["band"]
        kept = set(pool.get("checkpoints") or [])
        lines += [f"Medium behaviour pool: {pool.get('rule')}: returns {band['returns'][0]:.1f}-"
                  f"{band['returns'][1]:.1f}. Each checkpoint's mean return over the data's first "
                  f"{band['episodes']} episodes (its stochastic actions):", "",
                  "| checkpoint | mean return | in the pool |", "|---|---|---|"]
        lines += [f"| {e['checkpoint']} | {e['mean_return']:.1f} | {'yes' if e['checkpoint'] in kept else ''} |"
                  for e in band.get("evaluated", [])]
    elif pool:
        lines.append(f"Medium behaviour pool: {pool}")
    curve = sac_curve(sac)
    if curve:
        first, every = curve[0]["step"], sac.get("checkpoint_every") or 0
        resumed = [r for r in sac.get("resumed_from") or [] if r < first]
        late = (f" It starts after step {resumed[-1] if resumed else first - every}, where a training begun "
                "before curves were recorded was resumed." if every and first > 2 * every else "")
        lines += ["", "Learning curve: the mean return of the training episodes (SAC's own stochastic "
                  "actions) that ended before each checkpoint, as SB3's Monitor recorded them (the random-action "
                  "warm-up left out)." + late, "",
                  f"![learning curve]({summary['quality']}_sac_curve.png)", "",
                  "| env steps | training episodes | mean return | wall min |", "|---|---|---|---|"]
        lines += [f"| {c['step']} | {c['episodes']} | {c['mean_return']:.1f} | "
                  f"{(c.get('wall_seconds') or 0) / 60:.1f} |" for c in curve]
    return lines


def cards_version(out_dir: str | os.PathLike) -> str | None:
    """The data version whose committed cards folder `out_dir` is (its path ends with that folder),
    other than the default one; None elsewhere. A card there says how to load that version's file."""
    from corl_bench.data.versions import DATA_VERSIONS, DEFAULT_VERSION

    parts = Path(out_dir).resolve().parts
    for name, version in DATA_VERSIONS.items():
        tail = Path(version.cards).parts
        if name != DEFAULT_VERSION and parts[-len(tail):] == tail:
            return name
    return None


def _format_lines(meta: dict[str, Any], summary: dict[str, Any], data_version: str | None) -> list[str]:
    """How to reproduce and load the file, its checksums and provenance."""
    task, quality = summary["task"], summary["quality"]
    version = f", data_version=\"{data_version}\"" if data_version else ""
    return ["", "## Reproduce", "", "```", str(meta.get("command")), "```", "",
            "## Format", "",
            "One HDF5 file (corl-bench format version "
            f"{meta.get('format_version')}): D4RL-named flat arrays `observations` (N, {summary['obs_dim']}) "
            f"float32, `actions` (N, {summary['act_dim']}) float32 (clipped to the action box), `rewards`, "
            "`terminals`, `timeouts`, `infos/success`; an episode index `episodes/{start,length,return,success,"
            "seed,final_observations}` (episode k seeded `episode_seed(seed, k)`); JSON metadata with the full "
            "provenance. Load it with", "", "```python",
            "from corl_bench.data.loaders import load_dataset",
            f"ds = load_dataset(\"{task}\", \"{quality}\"{version})  # or source=\"hf://ORG/REPO\"", "```", "",
            "## Checksums", "", f"- data sha256 (stored in the file, checked on load): `{summary['sha256']}`",
            f"- file sha256: `{summary.get('file_sha256')}`", "", "## Provenance", "",
            f"- created {meta.get('created')}, corl-bench {meta.get('package_version')}",
            f"- versions: {json.dumps(meta.get('versions', {}))}",
            f"- collection: {json.dumps(meta.get('collection', {}))}", ""]


def card_text(ds: OfflineDataset, summary: dict[str, Any], png_name: str, actors: str | None = None,
              data_version: str | None = None) -> str:
    """The card's Markdown (front matter through `huggingface_hub.DatasetCardData`); `actors` is the
    committed actors file of the data, relative to the cards directory, if it has one; `data_version`
    the version (other than the default) whose folder `load_dataset` must be told to read."""
    meta = ds.metadata
    paper = paper_reference(summary["task"], summary["quality"])
    lines = (_statistics_lines(meta, summary, png_name) + _paper_lines(paper, summary["suite"])
             + _policy_lines(meta) + _sac_lines(meta, summary, actors) + _format_lines(meta, summary, data_version))
    return f"---\n{_card_data(meta, summary, paper).to_yaml()}\n---\n\n" + "\n".join(lines)


def dataset_key(meta: dict[str, Any], path: str | os.PathLike) -> tuple[str, str]:
    """(task, quality) named by a dataset's metadata, which become paths of cards and Hub files:
    a known task and quality, else `DatasetError`."""
    from corl_bench.data.cache import QUALITIES
    from corl_bench.tasks import list_tasks

    task, quality = meta.get("task"), meta.get("quality")
    if task not in set(list_tasks()) or quality not in QUALITIES:
        raise DatasetError(f"{path}: its metadata names task {str(task)[:60]!r} and quality {str(quality)[:20]!r}; "
                           "cards and Hub files need a known task and quality")
    return task, quality


def _inside(path: Path, directory: Path) -> str | None:
    """`path` relative to `directory` (POSIX) if it is an existing file inside it, else None."""
    try:
        return path.resolve().relative_to(directory.resolve()).as_posix() if path.is_file() else None
    except ValueError:
        return None


def write_card(path: str | os.PathLike, out_dir: str | os.PathLike) -> dict[str, Any]:
    """Write the card and histogram of the dataset at `path` into `out_dir`; returns its manifest entry."""
    from huggingface_hub import DatasetCard

    path = Path(path)
    ds = read_dataset(path, verify=True)
    dataset_key(ds.metadata, path)
    summary = dataset_summary(ds, path)
    task, quality = summary["task"], summary["quality"]
    out = Path(out_dir) / task
    png = out / f"{quality}_returns.png"
    _histogram(ds, f"{task} {quality}: {summary['episodes']} episodes", png)
    _curve_plot(ds.metadata, f"{task}: SAC learning curve", out / f"{quality}_sac_curve.png")
    actors = path.with_name(str(ds.metadata["actors_file"])) if ds.metadata.get("actors_file") else None
    extra: dict[str, Any] = {}
    source = (ds.metadata.get("settings") or {}).get("sac_actors")
    committed = _inside(Path(source), Path(out_dir)) if source and ds.metadata.get("behaviour_pool") else None
    if committed is not None:  # chosen from an actors file already among the cards: named, not copied
        extra["actors"] = committed
    elif actors is not None and actors.exists():  # the SAC actors that made the data, committed with the card
        atomic_copy(actors, out / f"{quality}_actors.pt")
        extra["actors"] = f"{task}/{quality}_actors.pt"
    card = DatasetCard(card_text(ds, summary, png.name, extra.get("actors"), cards_version(out_dir)))
    atomic_write_text(out / f"{quality}.md", str(card))
    return {**summary, "file": f"{task}/{quality}.hdf5", "card": f"{task}/{quality}.md",
            "histogram": f"{task}/{png.name}", "command": ds.metadata.get("command"),
            "policy": ds.metadata.get("policy", {}).get("kind"),
            "calibration": {k: ds.metadata["calibration"].get(k) for k in ("strength", "calibrated_success")}
            if ds.metadata.get("calibration") else None,
            "successful_only": {k: ds.metadata["successful_only"].get(k)
                                for k in ("episodes_tried", "success_of_tried")}
            if ds.metadata.get("successful_only") else None,
            "sac_training": {k: ds.metadata["sac_training"].get(k) for k in ("steps_done", "goal_conditioned",
                                                                             "seed", "hyperparameters",
                                                                             "wall_seconds")}
            | {"goals": len(ds.metadata["sac_training"].get("tasks") or [task])}
            | ({"finetune": ds.metadata["sac_training"]["finetune"]}  # a per-goal expert: how it was made
               if ds.metadata["sac_training"].get("finetune") else {})
            if ds.metadata.get("sac_training") else None, **extra}


def write_manifest(entries: dict[str, dict[str, Any]], out_dir: Path) -> Path:
    """Write `manifest.json` (per dataset: file, card, sha256 of data and bytes, counts) atomically."""
    path = Path(out_dir) / MANIFEST_NAME
    doc = {"format": MANIFEST_FORMAT, "version": 1, "datasets": dict(sorted(entries.items()))}
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")
    return path


def read_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """A manifest's JSON; one that is not JSON or not a corl-bench manifest raises `DatasetError`."""
    try:
        doc = loads(Path(path).read_text(encoding="utf-8"), str(path))
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path} is not a readable manifest ({type(exc).__name__}: {str(exc)[:120]})") from exc
    if not isinstance(doc, dict) or doc.get("format") != MANIFEST_FORMAT:
        raise DatasetError(f"{path} is not a corl-bench manifest (no \"format\": \"{MANIFEST_FORMAT}\")")
    if not isinstance(doc.get("datasets"), dict):
        raise DatasetError(f"{path} is not a corl-bench manifest (no 'datasets' table)")
    return doc


def write_cards(paths: Sequence[str | os.PathLike], out_dir: str | os.PathLike, *,
                merge: bool = True) -> dict[str, dict[str, Any]]:
    """Cards for every dataset in `paths`, then the manifest and the summary README of `out_dir`.

    With `merge`, entries already in the directory's manifest (other datasets) are kept.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    entries: dict[str, dict[str, Any]] = {}
    mpath = out_dir / MANIFEST_NAME
    if merge and mpath.exists():
        entries.update(read_manifest(mpath)["datasets"])
    for p in paths:
        e = write_card(p, out_dir)
        entries[f"{e['task']}/{e['quality']}"] = e
    write_manifest(entries, out_dir)
    write_summary(entries, out_dir)
    return entries


def _load_scripted(out_dir: Path) -> dict[str, Any] | None:
    p = out_dir / "scripted_success.json"
    return json.loads(p.read_text()) if p.exists() else None


def streams_of(task: str, quality: str) -> list[str]:
    """Named streams that use this dataset (the task at the stream's quality)."""
    from corl_bench.stream_defs import NAMED_STREAMS

    return [name for name, (tasks, q, _s, _d) in NAMED_STREAMS.items() if task in tasks and q == quality]


def _actors_sentence(meta: dict[str, Any], summary: dict[str, Any], actors: str | None) -> str:
    """Where the card's SAC actors are committed, for a card's SAC section."""
    if not actors:
        return ""
    own = actors == f"{summary['task']}/{summary['quality']}_actors.pt"
    pool = (meta.get("behaviour_pool") or {}).get("checkpoints")
    where = (f"committed with this card as `{Path(actors).name}`" if own else
             f"entries {', '.join(pool) if pool else ''} of the committed `{actors}` (in this directory)")
    return (f" The actors that made this data (no critics) are {where}; `corl-collect --sac-actors` re-collects "
            "from them without training.")


def _tune_clause(ft: dict[str, Any]) -> str:
    """How one fine-tune ran: method, refill, training steps, wall time, best evaluation, command."""
    return (f"{ft.get('method')}; {ft.get('refill', 0):,} steps of the policy's own actions into the buffer, then "
            f"{ft.get('updates_steps', 0):,} env steps of training at {ft.get('gradient_steps', 8)} updates per "
            f"{ft.get('train_freq', 8)} steps, {ft.get('wall_seconds', 0) / 60:.0f} min on one core"
            + (f" of {ft['machine']}" if ft.get("machine") else "")
            + f"; its best evaluation, {ft.get('best_ratio')} of the paper's return, is this actor; "
              f"`{ft.get('command')}`")


def _finetune_sentence(sac: dict[str, Any]) -> str:
    """How a per-goal expert was made from the shared SAC, where its actors file records it: a
    fine-tune on this goal, another goal's fine-tune carried here by the Ant's symmetry, or both."""
    ft = sac.get("finetune")
    if not isinstance(ft, dict):
        return ""
    sym = ft.get("symmetry") if isinstance(ft.get("symmetry"), dict) else None
    if sym and ft.get("mapped_to"):  # another goal's actor, mapped, no training here
        return (f" This dataset's actor is not that policy's: it was fine-tuned from it on {ft.get('goal')} alone "
                f"({_tune_clause(ft).replace(', is this actor', '')}), then carried to this goal without further "
                f"training by the Ant's body symmetry `{sym.get('symmetry')}` (legs relabelled, the frame turned "
                f"or mirrored; exact in MuJoCo), whose image of {ft.get('goal')}'s direction "
                f"({sym.get('image_degrees')}°) lies {sym.get('gap_degrees')}° from this goal's; mapped, it "
                f"evaluated at {sym.get('ratio')} of this goal's paper return over 5 episodes "
                f"(`python benchmarks/ant_symmetry.py export --source {ft.get('goal')} --goal {ft.get('mapped_to')} "
                "--out FILE`).")
    src = ft.get("mapped_from") if isinstance(ft.get("mapped_from"), dict) else None
    if src:  # a warm start from another goal's model, mapped by the symmetry
        first = src.get("source_finetune") or {}
        return (f" This dataset's actor is not that policy's: the policy was first fine-tuned on {src.get('source')} "
                f"alone ({first.get('updates_steps', 0):,} env steps), that model carried to this goal by the Ant's "
                f"body symmetry `{src.get('symmetry')}` ({src.get('gap_degrees')}° from this goal), then "
                f"fine-tuned here ({_tune_clause(ft)}).")
    return f" This dataset's actor is not that policy's: it was fine-tuned from it on {ft.get('goal')} alone " \
           f"({_tune_clause(ft)})."


def _finetune_phrase(ft: dict[str, Any] | None) -> str:
    """The goal table's words for how a per-goal expert went on from the shared SAC."""
    if not ft:
        return ""
    if ft.get("mapped_to"):
        return f", then {int(ft.get('updates_steps') or 0):,} on {ft.get('goal')} alone, mapped here by symmetry"
    src = ft.get("mapped_from") if isinstance(ft.get("mapped_from"), dict) else None
    if src:
        first = int((src.get("source_finetune") or {}).get("updates_steps") or 0)
        return (f", then {first:,} on {src.get('source')}, mapped here by symmetry, then "
                f"{int(ft.get('updates_steps') or 0):,} on this goal")
    return f", then {int(ft.get('updates_steps') or 0):,} on this goal alone"


def _budget_sentence(sac: dict[str, Any], summary: dict[str, Any]) -> str:
    """The SAC's budget against the paper's, and, where the paper has one, the data's return against its expert's."""
    steps, tasks = int(sac.get("steps_done") or 0), sac.get("tasks") or []
    if sac.get("goal_conditioned") and len(tasks) > 1:
        text = " " + _shared_budget(steps, len(tasks))
    elif steps < 1_000_000:
        text = " This budget is far below the paper's (about 1M steps per expert)."
    else:
        text = ""
    ratio = paper_ratio(summary)
    if ratio != "-":
        text += f" Mean return over the paper's expert return for this task: {ratio}."
    return text


def _shared_budget(steps: int, goals: int) -> str:
    """One goal-conditioned SAC's budget per goal against the paper's per-expert budget (cards and summary)."""
    return (f"One goal-conditioned SAC of {steps:,} env steps serves {goals} goals: about {steps // goals:,} steps "
            "of experience per goal, against about 1M per expert in the paper.")


def _natural_key(name: str) -> list[Any]:
    """Sort key putting ant-dir-4 before ant-dir-10."""
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


EXPERT_TARGET, MEDIUM_TARGET = 0.8, (0.3, 0.7)  # of the paper's expert return, for locomotion data


def paper_ratio(e: dict[str, Any]) -> str:
    """A locomotion row's mean return over the paper's expert return for its task, with its target."""
    ref = paper_reference(e["task"], "expert").get("locomotion")
    if not ref or e["quality"] not in ("expert", "medium"):
        return "-"
    r = e["return_mean"] / float(ref["mean_return"])
    if e["quality"] == "expert":
        return f"{r:.2f} (>= {EXPERT_TARGET}: {'met' if r >= EXPERT_TARGET else 'below'})"
    lo, hi = MEDIUM_TARGET
    return f"{r:.2f} ({lo}-{hi}: {'met' if lo <= r <= hi else 'outside'})"


def _size_sentence(rows: list[dict[str, Any]]) -> str:
    """What the episode counts are: the paper's (`corl-collect`'s defaults) or smaller ones."""
    from corl_bench.suites import get_suite
    from corl_bench.tasks import get_task

    def paper_count(e: dict[str, Any]) -> int:
        own = paper_reference(e["task"], e["quality"]).get("locomotion", {}).get("episodes")
        return own if isinstance(own, int) else get_suite(get_task(e["task"]).suite).default_episodes(e["quality"])

    if all(e["episodes"] >= paper_count(e) for e in rows):
        return ("Episode counts are the paper's (`corl-collect`'s defaults: 5,000 expert and 2,000 medium episodes "
                "per Meta-World task; the paper's own count per Ant-dir goal and Cheetah-dir direction, 1,000 or "
                "999).")
    return ("Episode counts here are small (what a 2-core CPU could collect); the commands reproduce the "
            "paper-sized datasets with the default `--episodes`.")


def _metaworld_table(mw: list[dict[str, Any]]) -> list[str]:
    """The Continual World table: ours beside the paper's v1 and v2 statistics."""
    lines = ["## Continual World tasks (Meta-World v3)", "",
             "| task | quality | streams | policy | episodes | transitions | mean success | return mean ± std | "
             "paper v1: episodes / success | paper v2: episodes / success |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for e in mw:
        ref = paper_reference(e["task"], e["quality"])
        v1 = f"{ref['v1']['episodes']} / {ref['v1']['mean_success']:.4f}" if "v1" in ref else "-"
        v2 = f"{ref['v2']['episodes']} / {ref['v2']['mean_success']:.4f}" if "v2" in ref else "-"
        pol = e.get("policy") or "-"
        if e.get("calibration"):
            pol += f" + perturbation {e['calibration']['strength']:.3f}"
        if e.get("successful_only"):
            pol += f", successes of {e['successful_only']['episodes_tried']} episodes"
        lines.append(f"| [{e['task']}]({e['card']}) | {e['quality']} | "
                     f"{', '.join(streams_of(e['task'], e['quality'])) or '-'} | {pol} | {e['episodes']} | "
                     f"{e['transitions']} | {e['mean_success']:.3f} | {e['return_mean']:.1f} ± "
                     f"{e['return_std']:.1f} | {v1} | {v2} |")
    return lines + [""]


def _locomotion_table(loco: list[dict[str, Any]]) -> list[str]:
    """The Ant-dir / Cheetah-dir table with the SAC budgets and the targets against the paper."""
    from corl_bench.tasks import get_task

    lines = ["## Locomotion (Ant-dir, Cheetah-dir)", "",
             "| task | goal | quality | streams | policy | episodes | transitions | return mean ± std | "
             "paper: episodes / mean return | return / paper's expert (target) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for e in loco:
        spec = get_task(e["task"])
        goal = (f"{math.degrees(spec.param['goal']):.1f}°" if spec.suite == "ant-dir"
                else f"{spec.param['direction']:+.0f}")
        ref = paper_reference(e["task"], e["quality"]).get("locomotion")
        pref = f"{ref['episodes']} / {ref['mean_return']:.2f}" if ref else "-"
        pol = e.get("policy") or "-"
        sac = e.get("sac_training")
        if sac:
            ft = sac.get("finetune") if isinstance(sac.get("finetune"), dict) else None
            pol += (f" ({sac['steps_done']} steps" + (", goal-conditioned" if sac.get("goal_conditioned") else "")
                    + _finetune_phrase(ft) + ")")
        lines.append(f"| [{e['task']}]({e['card']}) | {goal} | {e['quality']} | "
                     f"{', '.join(streams_of(e['task'], e['quality'])) or '-'} | {pol} | {e['episodes']} | "
                     f"{e['transitions']} | {e['return_mean']:.1f} ± {e['return_std']:.1f} | {pref} | "
                     f"{paper_ratio(e)} |")
    sacs = [e["sac_training"] for e in loco if e.get("sac_training")]
    short = sorted({s.get("steps_done") or 0 for s in sacs if not s.get("goal_conditioned")})
    if short and short[0] < 1_000_000:
        lines += ["", f"SAC budgets of one task ({', '.join(f'{n:,}' for n in short)} steps) are below the "
                      "paper's (about 1M steps per expert); the last column says where each dataset stands "
                      "against the paper's expert all the same, and each card's SAC section gives the budget."]
    shared = sorted({(s["steps_done"], s["goals"]) for s in sacs if s.get("goal_conditioned") and s.get("goals")})
    lines += [line for steps, n in shared for line in ("", _shared_budget(steps, n))]
    lines += ["", f"Targets: expert data at >= {EXPERT_TARGET} of the paper's expert return for its goal, medium "
                  f"data within {MEDIUM_TARGET[0]}-{MEDIUM_TARGET[1]} of it (the paper gives no medium statistics "
                  "for these tasks)."]
    return lines + [""]


def _scripted_table(scripted: dict[str, Any]) -> list[str]:
    """The scripted experts' success on all 50 Meta-World tasks, beside the paper's v2 expert success."""
    lines = ["## Scripted expert success within 200 steps (all 50 Meta-World v3 tasks)", "",
             f"`{scripted.get('command')}`: {scripted.get('episodes')} episodes per task, episode k seeded "
             f"episode_seed({scripted.get('seed')}, k) as in the collector, actions clipped, success = "
             "info['success'] reached 1. Beside it the paper's v2 expert success (its SAC data).", "",
             "| task | scripted success | median steps to success | paper v2 expert success |",
             "|---|---|---|---|"]
    for t, r in sorted(scripted["tasks"].items()):
        ref = paper_reference(t, "expert").get("v2")
        med = r.get("median_steps_to_success")
        lines.append(f"| {t} | {r['success']:.2f} | {_fmt(med, 0)} | "
                     f"{_fmt(ref['mean_success'], 2) if ref else '-'} |")
    vals = [r["success"] for r in scripted["tasks"].values()]
    below = ", ".join(t for t, r in sorted(scripted["tasks"].items()) if r["success"] < 0.9) or "none"
    return lines + ["", f"Mean over {len(vals)} tasks: {np.mean(vals):.3f}; tasks below 0.9: {below}.", ""]


_FILES_SECTION = ["## Files", "", "- `<task>/<quality>.hdf5`: the data (on the Hub; not in git)",
                  "- `<task>/<quality>.md`, `<task>/<quality>_returns.png`: card and return histogram",
                  "- `manifest.json`: sha256 of the data (as stored in the file) and of the file bytes", "",
                  "`corl-data pull` refuses a manifest whose names are not known `task/quality` pairs with "
                  "files `<task>/<quality>.hdf5` and `.md`. The `.policy.zip` files are provenance: "
                  "stable-baselines3 loads them (and replay buffers) with pickle, which can run code, so never "
                  "load a policy file that came from a pull, and keep a datasets root unwritable by other "
                  "users.", ""]


def write_summary(entries: dict[str, dict[str, Any]], out_dir: Path) -> Path:
    """`README.md`: the statistics tables (ours beside the paper's) and the scripted-expert table."""
    from huggingface_hub import DatasetCard, DatasetCardData

    rows = sorted(entries.values(), key=lambda e: (e["suite"] != "metaworld", e["quality"], _natural_key(e["task"])))
    total = sum(e["transitions"] for e in rows)
    data = DatasetCardData(
        license=LICENSE, pretty_name="corl-bench offline datasets", task_categories=["reinforcement-learning"],
        size_categories=[_size_category(total)],
        tags=["offline-reinforcement-learning", "continual-learning", "corl-bench", "metaworld", "mujoco"],
        configs=[{"config_name": f"{e['task']}-{e['quality']}", "data_files": [{"split": "train", "path": e["file"]}]}
                 for e in rows])
    lines = ["# corl-bench datasets", "",
             "Offline datasets for continual offline RL (Continual World on Meta-World v3, Ant-dir, Cheetah-dir), "
             "collected with `corl-collect`. Every dataset has a card (`<task>/<quality>.md`) with its statistics, "
             "behaviour policy, command and checksums; `manifest.json` lists the checksums that `corl-data pull` "
             f"verifies. {_size_sentence(rows)}", "",
             f"{len(rows)} datasets, {total} transitions.", "",
             "## What each quality means", "",
             "| quality | in the paper | here, Meta-World | here, Ant-dir / Cheetah-dir |", "|---|---|---|---|"]
    lines += [f"| {q} | {m['paper']} | {m['metaworld']} | {m['locomotion']} |" for q, m in QUALITY_MEANING.items()]
    lines.append("")
    mw = [e for e in rows if e["suite"] == "metaworld"]
    loco = [e for e in rows if e["suite"] != "metaworld"]
    lines += _metaworld_table(mw) if mw else []
    lines += _locomotion_table(loco) if loco else []
    scripted = _load_scripted(out_dir)
    lines += _scripted_table(scripted) if scripted else []
    lines += _FILES_SECTION
    path = out_dir / "README.md"
    atomic_write_text(path, str(DatasetCard(f"---\n{data.to_yaml()}\n---\n\n" + "\n".join(lines))))
    return path
