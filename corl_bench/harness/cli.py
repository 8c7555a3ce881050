"""`corl-run`: train and evaluate algorithms on streams through the one continual protocol."""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from corl_bench.cliutil import ArgumentParser, pipe_safe
from corl_bench.config import describe
from corl_bench.data.versions import DATA_VERSIONS

if TYPE_CHECKING:
    from corl_bench.harness.launch import MissingData
    from corl_bench.harness.runner import RunConfig

EXAMPLES = """\
examples:
  corl-run --algo finetune,multitask --stream cw10 --seeds 0,1,2 --preset cpu
  corl-run --algo cod --stream ant-dir-4 --preset cpu --set rehearsal_every=2 --set rehearsal_fraction=0.1
  corl-run --algo cod --stream ant-dir-4 --sweep rehearsal_every=2,10,14 --sweep rehearsal_fraction=0.01,0.1
  corl-run --algo finetune --stream cw10 --seeds 0,1,2 --reference   # + single-task reference runs (CW FT)
  corl-run --algo finetune --stream faucet-close-v3       # one task is a stream too
  corl-run --algo cod+ewc --stream cw4                     # a composition: CoD with EWC on its U-Net
  corl-run --algo finetune,agem --stream cw10 --seeds 0,1,2 --publish results/   # copy results into results/
  corl-run --resume runs/cw10/finetune/cpu-seed0           # continue a killed run
  corl-run --reevaluate runs/cw4/cod/cpu-seed0 --set temperature=0   # same weights, another sampler setting
  corl-run --list                                          # algorithms, streams, presets
  corl-run --algo cod --show-config                        # every config field of an algorithm

Datasets come from the local cache ($CORL_BENCH_HOME/datasets, default ~/.cache/corl-bench/datasets).
Before anything is written corl-run says what it will run (streams, preset, budget) and checks every
input; missing datasets are listed together with the one corl-collect command that makes them all
(or pass --collect EPISODES to make small ones on the fly).
The protocol preset owns the budget (steps per task, evaluation episodes) for every algorithm.
Then: corl-report runs/ --out report/   (runs under runs/reference/ serve as CW FT references)
"""


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="corl-run", description=__doc__, epilog=EXAMPLES,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algo", default=None, help="algorithm name(s), comma-separated (see --list; default: "
                                                "finetune); join a learner and plugin methods with + to combine "
                                                "them, e.g. ewc+agem, cod+ewc, dgr+mas")
    p.add_argument("--stream", default=None, help="stream name(s), comma-separated with ';' between streams, "
                   "one task name (a one-task stream), or task names joined by commas for a custom stream "
                   "(default: cw10)")
    p.add_argument("--seeds", default="0", help="comma-separated seeds, or a range like 0-4 (default: 0); a seed "
                   "named twice runs once")
    p.add_argument("--preset", default=None,
                   help="budget preset of the algorithm and of the protocol: smoke, cpu or paper (default: cpu); "
                   "an algorithm may have more, e.g. cod's 'authors' (evaluated with the paper protocol)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override an algorithm config field (repeatable; --show-config lists fields)")
    p.add_argument("--sweep", action="append", default=[], metavar="KEY=V1,V2",
                   help="run every value of a config field (repeatable: the grid is the product)")
    p.add_argument("--tag", default=None,
                   help="a folder of its own for these runs, <stream>/<algo>/<TAG>/<preset>-seed<k> (e.g. steps9000 "
                        "for another --steps-per-task beside the preset's runs); letters, digits, '.', '_', '-'")
    p.add_argument("--launcher", default="local", choices=["local", "ray"],
                   help="local (default): runs one after another in this process; ray: one Ray task per run, on "
                   "the Ray instance this process is connected to or a local one it starts")
    p.add_argument("--jobs", type=int, default=1,
                   help="with the local launcher: runs at once, each in its own process on one core (default: 1)")
    p.add_argument("--out", default="runs", help="where run directories go (default: ./runs)")
    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.add_argument("--quality", default=None, help="dataset quality for every task (default: the stream's)")
    p.add_argument("--data-root", default=None, help="dataset directory (default: $CORL_BENCH_HOME/datasets)")
    p.add_argument("--data-version", default=None, choices=list(DATA_VERSIONS),
                   help="a named data version instead of --data-root: small (the default cache: 50-episode cards) "
                        "or paper (the paper's sizes, corrected experts; $CORL_BENCH_HOME/versions/paper/datasets); "
                        "recorded with each run and kept apart by corl-report")
    p.add_argument("--obs-noise", default=None, metavar="ETA:RHO",
                   help="train on observations perturbed as o + clip(eta N(0, I), -rho, rho), the paper's noisy-data "
                        "test (e.g. 0.1:0.5 or 0.5:1.0; evaluation stays clean); give the runs a --tag")
    p.add_argument("--mixed-data", action="store_true",
                   help="train on a stream whose datasets differ in size from one another or from the data "
                        "version's (refused otherwise, naming them; the report labels such runs)")
    p.add_argument("--steps-per-task", type=int, default=None,
                   help="gradient steps per task for every algorithm (default: the protocol preset's)")
    p.add_argument("--eval-episodes", type=int, default=None, help="evaluation episodes per task")
    p.add_argument("--evals-per-task", type=int, default=None, help="evaluations per task (curve resolution)")
    p.add_argument("--checkpoint-every", type=int, default=None, help="steps between periodic checkpoints")
    p.add_argument("--reference", action="store_true",
                   help="also make single-task reference runs of every task of the stream (for CW forward "
                   "transfer), under <out>/reference/<task>-<quality>/<algo>/<preset>-seed<k>")
    p.add_argument("--ft-p0", default="measured", choices=["measured", "zero"],
                   help="p_0(start) in the paper's FT: measured (default), or zero (t-DGR's convention); "
                   "recorded in config.json and metrics.json")
    p.add_argument("--publish", default=None, metavar="DIR",
                   help="copy each finished run's small result files (config, matrix, curves, start evaluations, "
                   "metrics, summary; no checkpoints or logs) to DIR/<same relative path as under --out>, "
                   "e.g. --publish results/; finished runs are not retrained, so rerunning a command with "
                   "--publish publishes its runs")
    p.add_argument("--collect", type=int, default=0, metavar="EPISODES",
                   help="collect the missing datasets first, this many episodes each (the default policy); "
                   "without it a missing dataset stops the command before anything is written")
    p.add_argument("--resume", default=None, metavar="RUN_DIR",
                   help="continue a killed run (with --publish: publish it when it finishes)")
    p.add_argument("--reevaluate", default=None, metavar="RUN_DIR",
                   help="evaluate a finished run's weights again (its task-boundary checkpoints, the same "
                        "evaluation episodes) with settings training never reads changed: --set (e.g. cod's "
                        "temperature=0) and --eval-episodes; into <stream>/<algo>/<changes>/<preset>-seed<k> "
                        "under --out (default: beside the run); --publish as for a run")
    p.add_argument("--previous-checkpoint", action="store_true",
                   help="with --resume: go back to the checkpoint before the latest (when the latest is damaged; "
                        "it is kept as latest.pt.damaged) and continue from there")
    p.add_argument("--trust-checkpoint", action="store_true",
                   help="with --resume: load a checkpoint that cannot be checked (no latest.json sha256 record, or "
                        "written before checkpoints carried the run's identity); one that names another run is "
                        "still refused")
    p.add_argument("--tensorboard", action="store_true",
                   help='also write TensorBoard scalars, the log.jsonl records (pip install "corl-bench[tensorboard]")')
    p.add_argument("--wandb", action="store_true",
                   help="also log to Weights & Biases under <run>/wandb: online when W&B is logged in here (or "
                        "WANDB_MODE says so), else offline (wandb sync later); pip install \"corl-bench[wandb]\"")
    p.add_argument("--wandb-project", default=None, help="with --wandb: the W&B project (default: $WANDB_PROJECT, "
                                                         "else corl-bench)")
    p.add_argument("--wandb-entity", default=None, help="with --wandb: the W&B entity (default: $WANDB_ENTITY)")
    p.add_argument("--wandb-group", default=None,
                   help="with --wandb: the W&B group (default: $WANDB_RUN_GROUP, else the run's folder without its "
                        "seed, e.g. cw10/cod/cpu, so that seeds group)")
    p.add_argument("--wandb-tags", default=None, help="with --wandb: extra W&B tags, comma-separated (default: "
                                                      "$WANDB_TAGS); algorithm, stream, preset and data version "
                                                      "are always tags")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="read options from an experiment file (YAML or TOML: algorithms, streams, seeds, preset, "
                        "data version, set, sweep, ...); options given beside it override the file's")
    p.add_argument("--print", dest="print_runs", action="store_true",
                   help="print the runs this command would make (and which are finished) and exit; nothing runs")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--list", action="store_true", help="list algorithms, streams and presets, then exit")
    p.add_argument("--show-config", action="store_true", help="print the config fields of --algo, then exit")
    return p


#: Seeds are integers in [0, MAX_SEED); one command runs at most MAX_SEEDS of them.
MAX_SEED = 2**31
MAX_SEEDS = 1000


def parse_seeds(text: str) -> list[int]:
    """`0,1,2` or `0-4` (or both mixed) as a list of distinct seeds in [0, 2^31), at most 1,000
    of them; a bad part names --seeds."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part[1:]:
                a, b = part[0] + part[1:].split("-", 1)[0], part[1:].split("-", 1)[1]
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                if hi - lo + 1 > MAX_SEEDS:
                    raise OverflowError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except OverflowError:
            raise ValueError(f"--seeds {text!r}: {part!r} spans more than {MAX_SEEDS:,} seeds, the most one command "
                             "runs (split it into several)") from None
        except ValueError:
            raise ValueError(f"--seeds {text!r}: {part!r} is not a seed or a range of seeds "
                             "(use e.g. 0,1,2 or 0-4)") from None
    if not out:
        raise ValueError(f"--seeds {text!r} names no seed")
    bad = [s for s in out if not 0 <= s < MAX_SEED]
    if bad:
        raise ValueError(f"--seeds {text!r}: seed {bad[0]} is outside 0 to {MAX_SEED - 1:,} (use e.g. 0,1,2 or 0-4)")
    seeds = list(dict.fromkeys(out))  # a seed named twice is one run
    if len(seeds) > MAX_SEEDS:
        raise ValueError(f"--seeds {text!r} names {len(seeds):,} seeds; one command runs at most {MAX_SEEDS:,} "
                         "(split it into several)")
    return seeds


def describe_plan(configs: Sequence[RunConfig], defaulted: Sequence[str], launcher: str) -> str:
    """What corl-run is about to do, in a few lines: runs, streams, preset and its budget, seeds."""
    from corl_bench.harness.runner import build_stream

    c0 = configs[0]
    p = c0.protocol()
    algos = list(dict.fromkeys(c.algo for c in configs))
    seeds = list(dict.fromkeys(c.seed for c in configs))
    streams = []
    for s in dict.fromkeys(c.stream for c in configs if not (c.name or "").startswith("reference/")):
        st = build_stream(dataclasses.replace(c0, stream=s))
        qual = "/".join(dict.fromkeys(st.qualities))
        version = f", data version {c0.data_version}" if c0.data_version not in (None, "small") else ""
        noise = f", observation noise {c0.obs_noise}" if c0.obs_noise else ""
        streams.append(f"{st.name} ({len(st)} task{'s' if len(st) > 1 else ''}, {qual} data{version}{noise})")
    refs = sum(1 for c in configs if (c.name or "").startswith("reference/"))
    note = f" (default{'s' if len(defaulted) > 1 else ''}: {', '.join(defaulted)})" if defaulted else ""
    lines = [f"corl-run: {len(configs)} run(s){f', {refs} of them single-task references' if refs else ''}: "
             f"{', '.join(algos)} on {'; '.join(streams)}, seeds {','.join(map(str, seeds))}, "
             f"launcher {launcher}{note}",
             f"  preset {c0.preset}: {p.steps_per_task:,} gradient steps per task, {p.eval_episodes} evaluation "
             f"episodes per task, {p.evals_per_task} evaluation(s) per task; runs under {Path(c0.out)}"]
    return "\n".join(lines)


def _missing_message(missing: Sequence[MissingData], root: str | None, needed: dict[Path, tuple[str, str]],
                     data_version: str | None = None, quick: bool | None = None) -> str:
    """Every missing or unreadable dataset (and the sizes of those present), and the commands that
    make them all."""
    from corl_bench.collect.cli import dataset_size
    from corl_bench.data.cache import datasets_dir
    from corl_bench.data.format import DatasetError, read_metadata
    from corl_bench.harness.launch import collect_commands
    from corl_bench.tasks import get_task

    absent = [m for m in missing if m.problem is None]
    bad = [m for m in missing if m.problem is not None]
    lines = [f"corl-run: error: {len(missing)} of the {len(needed)} datasets these runs need "
             f"{'are' if len(missing) > 1 else 'is'} not usable in {datasets_dir(root)}; nothing was written."]
    if absent:
        lines.append(f"  missing ({len(absent)}): " + ", ".join(f"{m.task}/{m.quality}" for m in absent))
    for m in bad:
        lines.append(f"  unreadable: {m.task}/{m.quality}: {m.problem}")
    present = []
    for path, (task, quality) in needed.items():
        if all(m.path != path for m in missing):
            try:
                present.append(f"{task}/{quality} ({read_metadata(path).get('episodes', '?')} episodes)")
            except DatasetError:
                present.append(f"{task}/{quality}")
    if present:
        lines.append(f"  present ({len(present)}): " + ", ".join(present))
    from corl_bench.data.versions import get_data_version

    episodes = get_data_version(data_version).episodes if data_version else None  # small: 50; paper: its counts
    n, _t, mb = dataset_size(missing[0].task, missing[0].quality, episodes)
    total = sum(dataset_size(m.task, m.quality, episodes)[2] for m in missing)
    size = "the paper's size" if episodes is None else f"the {data_version} version's size"
    # the paper version by default: the plain command makes it (Meta-World; locomotion needs --data-version paper)
    defaulted = data_version == "paper" and quick and all(get_task(m.task).suite == "metaworld" for m in missing)
    cmds = collect_commands(missing, None, None) if defaulted else collect_commands(missing, root, data_version)
    lines.append(f"Make {'them all' if len(missing) > 1 else 'it'} with ({size}: {n:,} episodes per "
                 f"dataset, about {mb:,.0f} MB each, {total:,.0f} MB in all; it prints its time estimate first):")
    lines += [f"    {c}" for c in cmds]
    if data_version is None if quick is None else quick:
        lines.append("For a quick try, small datasets: corl-collect --episodes 50 with the same --env/--stream (into "
                     "the default cache, which corl-run then finds), or run this corl-run again with --collect 50.")
    from corl_bench.collect import default_policy
    from corl_bench.collect.cli import cards_roll_out

    sac = [m for m in missing if default_policy(m.task, m.quality) == "sac"]
    cards = get_data_version(data_version).cards if data_version else None
    if sac and cards and cards_roll_out(cards, [(m.task, m.quality) for m in sac]):
        lines.append("These tasks have no scripted expert: their cards' committed SAC actors are rolled out "
                     "(no SAC is trained; run it in the repository checkout, where data_cards/ is).")
    elif sac:
        lines.append("These tasks have no scripted expert: each dataset comes from a SAC policy trained first "
                     "(--sac-steps, 1,000,000 by default: hours on a CPU; --sac-shared trains one for a stream).")
    return "\n".join(lines)


def _collect(missing: Sequence[MissingData], episodes: int, root: str | None, progress: bool) -> None:
    """Collect the missing datasets with `episodes` episodes each (an unreadable one is replaced)."""
    from corl_bench.collect import collect_dataset
    from corl_bench.collect.cli import dataset_size

    mb = sum(dataset_size(m.task, m.quality, episodes)[2] for m in missing)
    print(f"collecting {len(missing)} dataset(s) first, {episodes} episodes each (about {mb:,.0f} MB in all)")
    for m in missing:
        path = collect_dataset(m.task, m.quality, episodes=episodes, root=root, force=m.problem is not None,
                               progress=progress)
        print(f"  {m.task}/{m.quality}: {path}")


def _print_list() -> int:
    """`--list`: the registered algorithms (and what composes), the named streams, the presets."""
    from corl_bench.algorithms import get_algorithm, list_algorithms
    from corl_bench.learner import refusal
    from corl_bench.streams import NAMED_STREAMS

    print("algorithms:")
    for name in list_algorithms(available_only=False):
        spec = get_algorithm(name)
        try:
            spec.load()
            mark = ""
        except (ImportError, AttributeError):
            mark = "  (not available in this install)"
        print(f"  {name:18s} {spec.description}{mark}")
    composable = [n for n in list_algorithms() if refusal(get_algorithm(n)) is None]
    print(f"  compositions: one learner and plugin methods joined with '+', e.g. ewc+agem, cod+ewc or "
          f"dgr+mas (composable: {', '.join(composable)}; docs/baselines.md has the table)")
    print("streams:")
    for name, (tasks, q, setting, desc) in NAMED_STREAMS.items():
        print(f"  {name:16s} {len(tasks):2d} tasks, {q}, {setting}: {desc}")
    print("presets: smoke (seconds), cpu (a laptop), paper (the paper's budgets, for a GPU)")
    return 0


def _show_config(args: argparse.Namespace) -> int:
    """`--show-config`: every config field of each --algo, resolved for --preset and --set."""
    from corl_bench.algorithms import get_algorithm
    from corl_bench.harness.runner import RunConfig, algorithm_config

    for algo in args.algo.split(","):
        spec = get_algorithm(algo)
        cls = spec.load()
        protocol = RunConfig(preset=args.preset, steps_per_task=args.steps_per_task).protocol()
        resolved = algorithm_config(spec, args.preset, args.overrides, protocol.steps_per_task)
        print(f"{algo}: {cls.__name__}, config {cls.Config.__name__}, preset {args.preset!r}"
              f"{', variant overrides ' + str(spec.overrides) if spec.overrides else ''}")
        print(describe(cls.Config, resolved))
    return 0


#: What may go with --reevaluate: the evaluation-time changes, where the result goes, the display.
REEVALUATE_OPTIONS = frozenset({"reevaluate", "overrides", "eval_episodes", "out", "publish", "no_progress"})
#: What may go with --resume: options that change neither the run nor where it lives.
RESUME_OPTIONS = frozenset({"resume", "previous_checkpoint", "trust_checkpoint", "publish", "no_progress"})


def default_data_versions(configs: Sequence[RunConfig]) -> list[RunConfig]:
    """Without --data-version or --data-root, a Meta-World stream trains on the paper data version
    (what plain `corl-collect` makes), unless the default cache alone holds the stream's data (made
    with `--episodes N`, or the 50-episode cards): then that, said in one line with the flag that
    picks the other. A locomotion stream (Ant-dir, Cheetah-dir; plain corl-collect trains a SAC for
    those) takes the paper version where it holds the data, or where the paper cards roll every
    dataset out from committed actors (then the missing-data hint is minutes, not a SAC's hours)."""
    from corl_bench.collect.cli import cards_roll_out
    from corl_bench.data.cache import dataset_path, datasets_dir
    from corl_bench.data.versions import get_data_version
    from corl_bench.harness.runner import build_stream

    out: list[RunConfig] = []
    notes: dict[str, str] = {}
    for c in configs:
        if c.data_version is not None or c.data_root is not None:
            out.append(c)
            continue
        stream = build_stream(c)
        paper = dataclasses.replace(c, data_version="paper")
        have_paper = all(dataset_path(e.name, e.quality, paper.datasets_root()).exists() for e in stream)
        have_cache = all(dataset_path(e.name, e.quality, None).exists() for e in stream)
        pairs = [(e.name, e.quality) for e in stream]
        if any(e.task.suite != "metaworld" for e in stream) and not have_paper and (
                have_cache or not cards_roll_out(get_data_version("paper").cards, pairs)):
            out.append(c)  # locomotion keeps the default cache unless the paper version has or makes its data
            continue
        if have_paper or not have_cache:
            out.append(paper)
            if have_cache:
                notes[c.stream] = (f"{c.stream}: the paper data version; the data in {datasets_dir()} is picked with "
                                   "--data-version small")
        else:
            out.append(c)
            notes[c.stream] = (f"{c.stream}: the data in {datasets_dir()} (the only data there for it; "
                               f"the paper data version is made with corl-collect --env/--stream at the default size)")
    for line in notes.values():
        print(f"corl-run: {line}", flush=True)
    return out


def result_line(run_dir: Path) -> str:
    """One line with what a finished run scored: `finished cod on cw10 seed 0: P 0.96, F 0.00,
    FT 0.15 (FT paper -0.01), 57.7 min: DIR` (success streams; a return stream gives its mean return)."""
    import json

    try:
        m = json.loads((run_dir / "metrics.json").read_text())
        cfg = json.loads((run_dir / "config.json").read_text())
        wall = json.loads((run_dir / "summary.json").read_text()).get("wall_time_s")
    except (OSError, ValueError):
        return f"finished: {run_dir}"

    def num(key: str) -> str:
        v = m.get(key)
        return f"{v:.2f}" if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"

    head = f"finished {cfg.get('algo')} on {cfg.get('stream')} seed {cfg.get('seed')}: "
    if m.get("metric_kind") == "return" and not m.get("normalized"):
        body = f"mean return {num('mean_return')}, F {num('forgetting')}"
    else:
        body = f"P {num('performance')}, F {num('forgetting')}, FT {num('ft')} (FT paper {num('ft_paper')})"
    took = f", {wall / 60:.1f} min" if isinstance(wall, (int, float)) else ""
    return f"{head}{body}{took}: {run_dir}"


def resume_conflicts(args: argparse.Namespace, parser: argparse.ArgumentParser) -> list[str]:
    """The options given beside --resume that would change the run (--set, --algo, --seeds,
    --steps-per-task, ...): refused rather than silently ignored, since a resume continues the run
    as its config.json records it."""
    return options_beyond(args, parser, RESUME_OPTIONS) if args.resume else []


def options_beyond(args: argparse.Namespace, parser: argparse.ArgumentParser, allowed: frozenset[str]) -> list[str]:
    """The options given (not at their defaults) outside `allowed`, as the user typed them (`--set`
    for the overrides): what --resume and --reevaluate refuse rather than silently ignore."""
    given = [k for k, v in vars(args).items() if k not in allowed and v != parser.get_default(k)]
    return ["--" + ("set" if k == "overrides" else k.replace("_", "-")) for k in sorted(given)]


def _reevaluate(args: argparse.Namespace, out_given: bool) -> int:
    """`--reevaluate RUN_DIR [--set K=V ...] [--eval-episodes N] [--out DIR] [--publish DIR]`."""
    from corl_bench.harness.runner import launch_name, reevaluate, reevaluation_config

    if args.publish:
        from corl_bench.fsutil import check_writable_dir

        check_writable_dir(args.publish, "--publish")
    out = args.out if out_given else None
    cfg = reevaluation_config(args.reevaluate, args.overrides, args.eval_episodes, out)
    print(f"corl-run: re-evaluating {args.reevaluate} ({', '.join(args.overrides) or 'its own settings'}"
          f"{f', {args.eval_episodes} episodes per task' if args.eval_episodes else ''}) into {cfg.run_dir()}")
    d = reevaluate(args.reevaluate, args.overrides, args.eval_episodes, out, progress=not args.no_progress)
    print(result_line(d))
    if args.publish:
        from corl_bench.results import publish_run

        print(f"  published {publish_run(d, Path(args.publish) / launch_name(d))}")
    return 0


def _resume(args: argparse.Namespace) -> int:
    """`--resume RUN_DIR [--previous-checkpoint] [--publish DIR]`: a resumed run is published like a
    fresh one, under its own `<stream>/<algo>/<preset>-seed<seed>` name."""
    from corl_bench.harness.runner import is_finished, launch_name, resume

    if args.publish:
        from corl_bench.fsutil import check_writable_dir

        check_writable_dir(args.publish, "--publish")
    if is_finished(args.resume) and not args.previous_checkpoint:
        print(f"already finished, nothing to do: {args.resume}")
        d = Path(args.resume)
    else:
        d = resume(args.resume, progress=not args.no_progress, previous_checkpoint=args.previous_checkpoint,
                   trust_checkpoint=args.trust_checkpoint)
        print(result_line(d))
    if args.publish:
        from corl_bench.results import publish_run

        print(f"  published {publish_run(d, Path(args.publish) / launch_name(d))}")
    return 0


def _names(args: argparse.Namespace) -> tuple[list[str], list[str]]:
    """(algorithms, streams) of --algo and --stream; an unknown algorithm fails here, before any work."""
    from corl_bench.algorithms import get_algorithm
    from corl_bench.streams import NAMED_STREAMS

    algos = list(dict.fromkeys(a.strip() for a in args.algo.split(",") if a.strip()))
    for a in algos:
        get_algorithm(a)
    streams = [s.strip() for s in args.stream.split(";") if s.strip()]
    if len(streams) == 1 and all(s in NAMED_STREAMS for s in streams[0].split(",")) and "," in streams[0]:
        streams = streams[0].split(",")  # "cw10,cw4" means two named streams
    return algos, list(dict.fromkeys(streams))


def _check_options(args: argparse.Namespace) -> None:
    """Every option that needs no dataset, checked before the plan is printed (one line each)."""
    if args.jobs < 1:
        raise ValueError(f"--jobs {args.jobs}: give a number of runs at once >= 1")
    if args.collect < 0:
        raise ValueError(f"--collect {args.collect}: give a number of episodes >= 1")
    if args.obs_noise is not None:
        from corl_bench.harness.runner import parse_obs_noise

        parse_obs_noise(args.obs_noise)
    if args.data_version is not None and args.data_root is not None:
        raise ValueError(f"--data-version {args.data_version} chooses the datasets directory itself; "
                         "drop --data-root or --data-version")
    if args.data_version is not None and args.collect:
        raise ValueError(f"--collect makes small datasets; a --data-version's are made by corl-collect "
                         f"--data-version {args.data_version} (drop --collect)")
    if args.launcher == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ImportError('--launcher ray needs Ray: pip install "corl-bench[ray]" '
                              "(or use --launcher local)") from None
    from corl_bench.fsutil import check_writable_dir
    from corl_bench.harness.runner import check_device

    check_device(args.device)

    check_writable_dir(args.out, "--out")
    if args.publish:
        check_writable_dir(args.publish, "--publish")
    if args.collect:
        from corl_bench.data.cache import datasets_dir

        check_writable_dir(datasets_dir(args.data_root), "--data-root" if args.data_root else "the data cache")
    from corl_bench.harness.tracking import check_tracker

    for name in ("tensorboard", "wandb"):
        if getattr(args, name):
            check_tracker(name)
    if args.tag is not None and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}", args.tag):
        raise ValueError(f"--tag {args.tag!r}: use 1-64 letters, digits, '.', '_' or '-' (a folder name)")


WANDB_OPTIONS = {"wandb_project": "WANDB_PROJECT", "wandb_entity": "WANDB_ENTITY", "wandb_group": "WANDB_RUN_GROUP",
                 "wandb_tags": "WANDB_TAGS"}


def _wandb_environment(args: argparse.Namespace) -> None:
    """The --wandb-* options as W&B's own environment variables, which the runs (in this process,
    in --jobs workers, on Ray) read when they open their tracker."""
    import os

    given = [k for k in WANDB_OPTIONS if getattr(args, k, None)]
    if given and not args.wandb:
        raise ValueError(f"--{given[0].replace('_', '-')} goes with --wandb (add --wandb, or drop it)")
    for k in given:
        os.environ[WANDB_OPTIONS[k]] = str(getattr(args, k))


def _run_state(c: RunConfig) -> str:
    """`new`, `finished` or `resumes` (a checkpoint is there) for a run directory."""
    d = c.run_dir()
    if (d / "summary.json").exists() and (d / "metrics.json").exists():
        return "finished"
    return "resumes" if (d / "checkpoints" / "latest.pt").exists() else "new"


def print_runs(configs: Sequence[RunConfig], missing: Sequence[MissingData]) -> str:
    """`--print`: one line per run (directory, algorithm, stream, seed, overrides, state)."""
    lines = []
    for c in configs:
        extra = f"  --set {' '.join(c.overrides)}" if c.overrides else ""
        lines.append(f"  {_run_state(c):8s} {c.run_dir()}  ({c.algo}, {c.stream}, seed {c.seed}{extra})")
    states = [_run_state(c) for c in configs]
    lines.append(f"corl-run: --print: {len(configs)} run(s), {states.count('new')} new, "
                 f"{states.count('resumes')} to resume, {states.count('finished')} finished; "
                 f"{len(missing)} dataset(s) missing; nothing was run")
    return "\n".join(lines)


def _configs(args: argparse.Namespace) -> tuple[RunConfig, list[RunConfig]]:
    """(the base RunConfig, every run's RunConfig) of the command line, options checked."""
    from corl_bench.harness.launch import expand, unique_configs
    from corl_bench.harness.runner import RunConfig

    algos, streams = _names(args)
    seeds = parse_seeds(args.seeds)
    _check_options(args)
    base = RunConfig(preset=args.preset, overrides=tuple(args.overrides), quality=args.quality,
                     steps_per_task=args.steps_per_task, eval_episodes=args.eval_episodes,
                     evals_per_task=args.evals_per_task,
                     checkpoint_every=args.checkpoint_every, device=args.device, data_root=args.data_root,
                     data_version=args.data_version, obs_noise=args.obs_noise, mixed_data=args.mixed_data,
                     out=args.out, tensorboard=args.tensorboard, wandb=args.wandb, ft_p0=args.ft_p0,
                     experiment=getattr(args, "experiment", None))
    configs = expand(base, algos, streams, seeds, args.sweep, tag=args.tag)
    if not args.collect:  # --collect N asks for N episodes: the default cache's data, not the paper version
        configs = default_data_versions(configs)
    if args.reference:
        configs += reference_configs(base, algos, streams, seeds)
    return base, unique_configs(configs)


def _run_all(args: argparse.Namespace, defaulted: list[str]) -> int:
    """Check every input, print the plan, collect what --collect allows, launch, publish, report."""
    from corl_bench.harness.launch import check_configs, launch, needed_datasets

    base, configs = _configs(args)
    _wandb_environment(args)
    missing = check_configs(configs)  # every input checked; nothing is written before this passes
    print(describe_plan(configs, defaulted, args.launcher), flush=True)
    if args.print_runs:
        print(print_runs(configs, missing))
        return 0
    if missing:
        if not args.collect:
            versions = {c.data_version for c in configs}
            version = versions.pop() if len(versions) == 1 else args.data_version
            root = dataclasses.replace(base, data_version=version).datasets_root()
            print(_missing_message(missing, root, needed_datasets(configs), version, quick=args.data_version is None),
                  file=sys.stderr)
            return 2
        _collect(missing, args.collect, args.data_root, not args.no_progress)
    published: list[Path] = []

    def publish_one(d: Path) -> None:  # as each run finishes: a later failure loses nothing
        print(result_line(d), flush=True)
        if args.publish:
            published.extend(publish([d], args.out, args.publish))

    dirs = launch(configs, args.launcher, progress=not args.no_progress, jobs=args.jobs, on_done=publish_one)
    print(f"{len(dirs)} run(s) finished under {Path(args.out)}:")
    for d in dirs:
        print(f"  {d}")
    for d in published:
        print(f"  published {d}")
    print(f"leaderboard and plots: corl-report {args.out} --out {Path(args.out) / 'report'}")
    return 0


@pipe_safe
def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    record = None
    if args.config:  # the file's options first, then the command line's, which override them
        from corl_bench.harness.experiment import file_argv, last_set_wins

        given = list(sys.argv[1:] if argv is None else argv)
        try:
            from_file, record = file_argv(args.config, parser)
        except (ValueError, ImportError) as exc:
            print(f"corl-run: error: {' '.join(str(exc).split())}", file=sys.stderr)
            return 2
        args = parser.parse_args(from_file + given)
        args.overrides = last_set_wins(args.overrides)
    with_resume = resume_conflicts(args, parser)  # before the defaults below fill in what was not given
    out_given = args.out != parser.get_default("out")
    if args.reevaluate:
        extra = options_beyond(args, parser, REEVALUATE_OPTIONS)
        if extra:
            print(f"corl-run: error: --reevaluate evaluates the run as its config.json records it, so "
                  f"{', '.join(extra)} "
                  "cannot go with it (only --set of evaluation-time fields, --eval-episodes, --out, --publish)",
                  file=sys.stderr)
            return 2
    args.experiment = record
    from corl_bench.collect.collector import CollectionError
    from corl_bench.data.format import DatasetError
    from corl_bench.harness.checkpoint import CheckpointError
    from corl_bench.harness.identity import IdentityMismatch
    from corl_bench.harness.launch import RunProcessDied
    from corl_bench.harness.lock import RunDirectoryBusy
    from corl_bench.harness.runner import RunDirectoryMoved, RunFailed, RunStopped, TrainingDiverged
    from corl_bench.naming import UnknownNameError

    defaulted = [f"{k} {v}" for k, v, given in (("stream", "cw10", args.stream), ("preset", "cpu", args.preset),
                                                ("algo", "finetune", args.algo)) if given is None]
    args.stream = args.stream or "cw10"
    args.preset = args.preset or "cpu"
    args.algo = args.algo or "finetune"
    try:
        if args.list:
            return _print_list()
        if args.show_config:
            return _show_config(args)
        if args.previous_checkpoint and not args.resume:
            raise ValueError("--previous-checkpoint goes with --resume RUN_DIR")
        if args.trust_checkpoint and not args.resume:
            raise ValueError("--trust-checkpoint goes with --resume RUN_DIR")
        if args.reevaluate:  # --resume beside it was refused above with the other options
            return _reevaluate(args, out_given)
        if args.resume:
            if with_resume:
                raise ValueError(f"--resume continues the run exactly as its config.json records it, so "
                                 f"{', '.join(with_resume)} cannot go with it; for other settings start a new run "
                                 "(another --out or --tag)")
            return _resume(args)
        return _run_all(args, defaulted)
    except (UnknownNameError, ValueError, FileNotFoundError, FileExistsError, DatasetError, ImportError) as exc:
        print(f"corl-run: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except (CheckpointError, IdentityMismatch, RunDirectoryBusy, CollectionError) as exc:
        print(f"corl-run: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    except OSError as exc:  # a read-only, full or missing --out / data root, a checkpoint on a full disk
        if isinstance(exc, BrokenPipeError):
            raise  # a reader that closed stdout: pipe_safe ends quietly
        from corl_bench.fsutil import describe_os_error

        print(f"corl-run: error: {describe_os_error(exc)}{_resume_hint(exc.filename, argv)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"corl-run: interrupted; finished runs and the last checkpoint of each run in progress are kept. "
              f"Continue with: {_again(argv)}", file=sys.stderr)
        return 130
    except TrainingDiverged as exc:
        print(f"corl-run: training diverged: {exc}", file=sys.stderr)
        return 1
    except (RunFailed, RunStopped, RunDirectoryMoved) as exc:
        print(f"corl-run: error: {exc}", file=sys.stderr)
        return 1
    except RunProcessDied as exc:
        print(f"corl-run: {exc}", file=sys.stderr)
        return 1


def _again(argv: Sequence[str] | None) -> str:
    """The command line that continues this one (a killed run resumes from its checkpoint)."""
    import shlex

    args = list(sys.argv[1:] if argv is None else argv)
    if "--resume" in args:
        return "corl-run " + shlex.join(a for a in args if a != "--previous-checkpoint")
    return "corl-run " + shlex.join(args) + " (the same command: it resumes unfinished runs)"


def _resume_hint(filename: object, argv: Sequence[str] | None) -> str:
    """'; once fixed, continue with: ...' when the failing file lies in a run directory that has a checkpoint."""
    if not filename:
        return ""
    for d in Path(str(filename)).parents:
        if (d / "checkpoints").is_dir() and (d / "config.json").exists():
            return f"; once that is fixed, continue with: corl-run --resume {d}"
    return ""


def reference_configs(base: RunConfig, algos: Sequence[str], streams: Sequence[str],
                      seeds: Sequence[int]) -> list[RunConfig]:
    """Single-task runs of every distinct (task, quality) of the streams, stored under
    <out>/reference/<task>-<quality>/<algo>/<preset>-seed<k>: Continual World's AUC^b, with the same
    protocol (steps per task, evaluation schedule) as the continual runs."""
    from corl_bench.harness.runner import build_stream

    out = []
    for s in streams:
        stream = build_stream(dataclasses.replace(base, stream=s))
        for task, quality in dict.fromkeys(zip(stream.task_names, stream.qualities)):
            for algo in algos:
                for seed in seeds:
                    ref = dataclasses.replace(base, algo=algo, stream=task, seed=seed, quality=quality)
                    folder = ref.stream_dir().replace(task, f"{task}-{quality}", 1)
                    out.append(dataclasses.replace(ref, name=f"reference/{folder}/{algo}/{base.preset}-seed{seed}"))
    return out


def publish(dirs: Sequence[Path], out: str | Path, dest: str | Path) -> list[Path]:
    """Copy the small files of each finished run in `dirs` (run directories under `out`) to the
    same relative path under `dest` (`corl_bench.results.publish_run`)."""
    from corl_bench.results import publish_run

    root = Path(out).resolve()
    done = []
    for d in dirs:
        rel = Path(d).resolve().relative_to(root)
        done.append(publish_run(d, Path(dest) / rel))
    return done


if __name__ == "__main__":
    sys.exit(main())
