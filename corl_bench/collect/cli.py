"""`corl-collect`: collect offline datasets into the corl-bench cache."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import shlex
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from corl_bench.cliutil import ArgumentParser, pipe_safe
from corl_bench.collect.medium import BAND_EPISODES, CALIBRATION_EPISODES
from corl_bench.data.cache import QUALITIES
from corl_bench.data.versions import DATA_VERSIONS, get_data_version
from corl_bench.suites import list_suites
from corl_bench.suites.base import SCRIPTED_EXPERTS

#: A chunk (the unit an interrupt can lose) is sized to about this many seconds of rollouts.
CHUNK_SECONDS = 10.0

EPILOG = """\
examples:
  corl-collect --env push-wall-v1 --quality expert          # v1 name -> push-wall-v3, the paper data version
  corl-collect --env hammer-v3 --quality medium --episodes 200 --workers 2
  corl-collect --stream cw4                                  # the stream's quality (medium)
  corl-collect --suite metaworld --quality expert --episodes 50
  corl-collect --stream ant-dir-4 --sac-shared --sac-steps 200000   # one goal-conditioned SAC
  corl-collect --env ant-dir-10 --quality medium             # SAC checkpoints from mid to end of training
  corl-collect --env ant-dir-10 --quality medium --sac-medium-band 0.3:0.7   # returns 0.3-0.7 of the paper

defaults: expert 5000 episodes (Meta-World) / 1000 (Ant-dir; 999 for goal 19 and Cheetah-dir, the paper's
own counts), medium 2000, random 1000,
200 steps each (an expert Meta-World dataset: 1,000,000 transitions, about 180 MB). Before it
starts, corl-collect says each dataset's size and the estimated time (from one episode rolled out
here first). Policy: Meta-World's scripted expert (metaworld.policies) where one exists, SAC
(stable-baselines3) otherwise; medium Meta-World data perturbs the scripted expert with a strength
calibrated so the dataset's mean success lies in 0.3-0.8. Meta-World data at the default sizes is
the paper data version, with the corrected experts, and goes to
$CORL_BENCH_HOME/versions/paper/datasets/<task>/<quality>.hdf5, the same data as its cards in
data_cards/paper/ (--data-version small: the 50-episode cards). With --episodes N (or for Ant-dir
and Cheetah-dir) files go to $CORL_BENCH_HOME/datasets/<task>/<quality>.hdf5 (default
~/.cache/corl-bench). A killed run resumes
from its saved chunks when started again with the same options; a chunk holds about 10 s of
rollouts (at most 25 episodes), so an interrupt loses about that much per worker. An existing dataset collected
with other settings (--seed, --episodes, ...) is an error that names them; --force replaces it.
"""


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="corl-collect", description=__doc__, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    what = p.add_argument_group("what to collect (one of --env, --all, --suite, --stream)")
    what.add_argument("--env", action="append", metavar="TASK",
                      help="task name (v1/v2 Meta-World names map to v3); repeat or comma-separate for several")
    what.add_argument("--all", action="store_true", help="every registered task (filtered by --suite if given)")
    what.add_argument("--suite", choices=list_suites(), help="every task of a suite")
    what.add_argument("--stream", help="every task of a named stream (cw10, cw4, ant-dir-4, ...), "
                                       "with the stream's quality unless --quality is given")
    what.add_argument("--quality", choices=QUALITIES, help="expert (default), medium or random")
    how = p.add_argument_group("how")
    how.add_argument("--episodes", type=int, help="episodes per dataset (default: the paper's counts, see below)")
    how.add_argument("--policy", choices=("scripted", "sac", "random"),
                     help="behaviour policy (default: scripted for Meta-World, sac for locomotion, random for "
                          "--quality random)")
    how.add_argument("--scripted-expert", choices=SCRIPTED_EXPERTS, default=None,
                     help="metaworld (default; a --data-version's own otherwise): Meta-World's scripted experts, "
                          "as the first cards use; "
                          "corrected: corl-bench's fixes for the four that often fail (push-back, box-close, "
                          "peg-insert-side, stick-pull; success 0.62-0.88 -> 1.00 on 100 episodes), "
                          "Meta-World's elsewhere")
    how.add_argument("--seed", type=int, default=0,
                     help="base seed; episode k is seeded episode_seed(seed, k) (default: 0)")
    how.add_argument("--workers", type=int, default=1,
                     help="worker processes per dataset; the data does not depend on it (default: 1)")
    how.add_argument("--chunk-size", type=int, default=None,
                     help="episodes per saved chunk, the unit of resuming (default: a partial collection's own "
                          "when resuming, else about 10 s of rollouts at the rate measured here, 1-25 episodes)")
    how.add_argument("--out", help="a datasets root directory, or one *.hdf5 file for a single dataset "
                                   "(default: the cache)")
    how.add_argument("--data-version", choices=list(DATA_VERSIONS),
                     help="collect a named data version into its own folder of the cache, with its sizes and "
                          "experts: small (50 episodes, Meta-World's experts: the first cards) or paper (5,000 "
                          "expert / 2,000 medium episodes, corrected experts; $CORL_BENCH_HOME/versions/paper); "
                          "Ant-dir and Cheetah-dir datasets whose cards there were rolled out from committed SAC "
                          "actors are rolled out from those again (run it in the repository checkout)")
    how.add_argument("--force", action="store_true", help="replace an existing dataset; partial work of other "
                                                          "settings is dropped, of the same settings resumed")
    how.add_argument("--launcher", choices=("local", "ray"), default="local",
                     help="local (default): datasets one after another here; ray: one Ray task per dataset "
                          '(pip install "corl-bench[ray]")')
    how.add_argument("--ray-address", help="Ray cluster address (default: start a local cluster)")
    how.add_argument("--no-progress", action="store_true", help="no progress bars")
    how.add_argument("--successful-only", action="store_true",
                     help="expert data of the episodes that succeeded: episodes 0, 1, ... are rolled out until "
                          "--episodes of them succeed, and those are kept (for experts that sometimes fail)")
    med = p.add_argument_group("medium data from the scripted expert")
    med.add_argument("--calibration-episodes", type=int, default=CALIBRATION_EPISODES,
                     help="episodes per bisection step of the perturbation calibration (default: "
                          f"{CALIBRATION_EPISODES}, what the committed medium cards used)")
    med.add_argument("--strength", type=float, help="use this perturbation strength in [0, 1] (no calibration)")
    sac = p.add_argument_group("SAC (stable-baselines3)")
    sac.add_argument("--sac-steps", type=int, default=1_000_000, help="training env steps (default: 1000000)")
    sac.add_argument("--sac-checkpoint-every", type=int, help="checkpoint period in steps (default steps/20)")
    sac.add_argument("--sac-learning-starts", type=int, help="random steps before learning (default "
                                                             "min(10000, steps/10))")
    sac.add_argument("--sac-medium-pool", metavar="START:END",
                     help="medium data: draw each episode's policy from the checkpoints saved between these "
                          "fractions of training (default 0.5:1, the paper's rule; e.g. 0.1:0.4 when training "
                          "converges early and the second half is already expert)")
    sac.add_argument("--sac-medium-band", metavar="LO:HI",
                     help="medium data: draw each episode's policy from the checkpoints whose own mean return "
                          "(stochastic actions, --sac-band-episodes episodes) lies in these fractions of the "
                          "paper's expert return for the task, e.g. 0.3:0.7 (Ant-dir, Cheetah-dir); over all of "
                          "training unless --sac-medium-pool narrows it")
    sac.add_argument("--sac-band-episodes", type=int, default=BAND_EPISODES,
                     help=f"episodes per checkpoint for --sac-medium-band (default {BAND_EPISODES})")
    sac.add_argument("--sac-actors", metavar="FILE.pt",
                     help="roll out the SAC actors of this file (a card's <quality>_actors.pt) instead of "
                          "training: re-collects that card's data without its SAC")
    sac.add_argument("--no-sac-save-buffer", action="store_true",
                     help="do not save the replay buffer with checkpoints (a resumed run refills it with the "
                          "policy's own actions, as long as the first warm-up, before learning again)")
    sac.add_argument("--sac-hp", action="append", default=[], metavar="KEY=VALUE",
                     help="SB3 SAC keyword (VALUE parsed as JSON, else a string), e.g. batch_size=128 or "
                          "'policy_kwargs={\"net_arch\": [128, 128]}'; repeatable")
    sac.add_argument("--sac-shared", action="store_true",
                     help="train one goal-conditioned SAC over all selected tasks (one suite) instead of one each")
    sac.add_argument("--sac-tasks", metavar="TASK,TASK,...",
                     help="the tasks one goal-conditioned SAC trains over (must include each collected task); "
                          "how a dataset's recorded command names its shared SAC")
    return p



def parse_fraction_pair(text: str, labels: tuple[str, str], example: str, most: float | None) -> tuple[float, float]:
    """'A:B' as a pair of fractions, 0 <= A < B (and B <= `most` if given); ValueError naming the rule."""
    a, b = labels
    try:
        lo, hi = (float(x) for x in text.split(":"))
    except ValueError:
        raise ValueError(f"expected {a}:{b} {example}, got {text!r}") from None
    if not (0.0 <= lo < hi and math.isfinite(hi)) or (most is not None and hi > most):
        raise ValueError(f"expected 0 <= {a} < {b}{f' <= {most:g}' if most is not None else ''}, got {text!r}")
    return lo, hi

def _resolve_tasks(args: argparse.Namespace) -> tuple[list[str], list[str]]:
    """(task names, qualities) selected by the arguments; alias notes printed once."""
    from corl_bench.streams import make_stream
    from corl_bench.tasks import get_task, list_tasks

    chosen = [bool(args.env), args.all, bool(args.suite) and not args.all, bool(args.stream)]
    if sum(chosen) != 1:
        raise SystemExit("corl-collect: choose exactly one of --env, --all, --suite, --stream")
    quality = args.quality
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if args.env:
            names = [get_task(n.strip()).name for e in args.env for n in e.split(",") if n.strip()]
            qualities = [quality or "expert"] * len(names)
        elif args.stream:
            stream = make_stream(args.stream)
            names = stream.task_names
            qualities = [quality] * len(names) if quality else stream.qualities
        else:
            names = list_tasks(args.suite)
            qualities = [quality or "expert"] * len(names)
    for w in caught:
        print(f"note: {w.message}", file=sys.stderr)
    seen, tasks, quals = set(), [], []
    for n, q in zip(names, qualities):  # cw20 repeats tasks: collect each once
        if (n, q) not in seen:
            seen.add((n, q))
            tasks.append(n)
            quals.append(q)
    return tasks, quals


def _summary(path: Path) -> str:
    from corl_bench.data.format import read_metadata

    m = read_metadata(path)
    s = m.get("statistics", {})
    parts = [f"{m['episodes']} episodes", f"{m['transitions']} transitions"]
    if m.get("suite") == "metaworld":
        parts.append(f"mean success {s.get('mean_success', 0):.3f}")
    parts.append(f"return {s.get('return_mean', 0):.1f} +- {s.get('return_std', 0):.1f} "
                 f"[{s.get('return_min', 0):.1f}, {s.get('return_max', 0):.1f}]")
    cal = m.get("calibration")
    if cal and "trace" in cal:
        parts.append(f"perturbation strength {cal['strength']:.3f} (calibrated success "
                     f"{cal['calibrated_success']:.2f})")
    parts.append(f"policy {m.get('policy', {}).get('kind')}")
    parts.append(f"sha256 {m['sha256'][:16]}")
    return f"{m['task']}/{m['quality']}: " + ", ".join(parts)


def _parse_hp(items: list[str]) -> dict:
    import json

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise SystemExit(f"corl-collect: --sac-hp expects KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def dataset_size(task: str, quality: str, episodes: int | None = None) -> tuple[int, int, float]:
    """(episodes, transitions, MB) of a dataset as collected: every episode runs to the task's time
    limit at most (the transitions are an upper bound), at the format's bytes per transition
    (float32 observation, action and reward, three flags) and per episode (index, final observation)."""
    from corl_bench.collect.collector import default_episodes
    from corl_bench.tasks import get_task

    spec = get_task(task)
    n = int(episodes if episodes is not None else default_episodes(spec, quality))
    transitions = n * spec.max_episode_steps
    size = transitions * (4 * (spec.obs_dim + spec.act_dim + 1) + 3) + n * (4 * spec.obs_dim + 33)
    return n, transitions, size / 1e6


def measure_rate(task: str, policy: str, seed: int = 0) -> float:
    """Env steps per second of one episode of `policy` (scripted or random; a random-action
    episode stands in for SAC, whose network costs more) rolled out here, the environment built first."""
    from corl_bench.collect.policies import PolicySpec, make_policy
    from corl_bench.collect.rollout import run_episode
    from corl_bench.envs import episode_seed
    from corl_bench.tasks import get_task

    env = get_task(task).make_env(seed)
    try:
        pol = make_policy(PolicySpec("scripted" if policy == "scripted" else "random", task),
                          env.action_space.low, env.action_space.high)
        t0 = time.perf_counter()
        ep = run_episode(env, pol, episode_seed(seed, 0))
        return ep.length / max(time.perf_counter() - t0, 1e-6)
    finally:
        env.close()


def _fmt_time(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _partial_state(target: Path) -> tuple[int | None, int]:
    """(chunk size, episodes saved) of the partial collection beside `target` (None, 0 when none)."""
    partial = target.parent / f".partial-{target.stem}"
    if not partial.is_dir():
        return None, 0
    try:
        size = json.loads((partial / "config.json").read_text()).get("chunk_size")
    except (OSError, ValueError, AttributeError):
        size = None
    saved = 0
    for c in partial.glob("chunk-*.npz"):
        m = re.fullmatch(r"chunk-(\d+)-(\d+)\.npz", c.name)
        saved += int(m.group(2)) - int(m.group(1)) if m else 0
    return (int(size) if isinstance(size, int) and size > 0 else None), saved


@dataclass
class _Plan:
    task: str
    quality: str
    policy: str
    target: Path
    episodes: int
    transitions: int
    mb: float
    saved: int
    chunk_size: int | None


def _plan(tasks: list[str], qualities: list[str], args: argparse.Namespace, before: dict) -> list[_Plan]:
    """What will be collected: every dataset that is absent (or replaced with --force)."""
    from corl_bench.collect.collector import _resolve_target, default_policy, existing_conflict
    from corl_bench.collect.launchers import Job

    plans, conflicts = [], []
    kinds = [args.policy or default_policy(t, q) for t, q in zip(tasks, qualities)]
    for t, q, kind in zip(tasks, qualities, kinds):
        target = _resolve_target(t, q, None, args.out)[0]
        if before.get(target) is not None and not args.force:
            # kept as it is when it matches; every one that would be refused is named now, before any work
            same = [Job(t2, q2) for t2, q2, k2 in zip(tasks, qualities, kinds) if (k2, q2) == (kind, q)
                    and _actors_for(args, t2, q2) == _actors_for(args, t, q)]
            kw = {k: v for k, v in _job_options(args, {}, kind, q, same).items() if k != "policy"}
            what = existing_conflict(t, q, episodes=args.episodes, policy=kind, seed=args.seed, out=args.out, **kw)
            if what:
                conflicts.append(f"{t}/{q} ({what}) at {target}")
            continue
        n, transitions, mb = dataset_size(t, q, args.episodes)
        chunk, saved = _partial_state(target)
        plans.append(_Plan(t, q, kind, target, n, transitions, mb, min(saved, n), chunk))
    if conflicts:
        raise SystemExit(f"corl-collect: {len(conflicts)} dataset(s) of this request already exist with other "
                         f"settings: {'; '.join(conflicts[:6])}{' ...' if len(conflicts) > 6 else ''}. Nothing was "
                         "collected. Add --force to replace them (or --out DIR to collect the new ones elsewhere)")
    return plans


def _announce(plans: list[_Plan], args: argparse.Namespace) -> dict[Path, int]:
    """Print the size and estimated time of the collection before it starts; returns the chunk size
    of each planned dataset: --chunk-size, else its partial collection's (a resume keeps its chunks),
    else about `CHUNK_SECONDS` of rollouts at the measured rate (SAC: the collector's default)."""
    from corl_bench.collect.collector import DEFAULT_CHUNK_SIZE
    from corl_bench.tasks import get_task

    if not plans:
        return {}
    check_room(plans)
    rates: dict[tuple[str, str], float] = {}
    for pl in plans:
        key = (get_task(pl.task).suite, pl.policy)
        if key not in rates:
            rates[key] = measure_rate(pl.task, pl.policy, args.seed)
    parallel = max(1, min(args.workers, os.cpu_count() or 1))
    total_s, total_mb, chunks, lost = 0.0, 0.0, {}, 0.0
    print(f"corl-collect: {len(plans)} dataset(s) to collect:")
    for pl in plans:
        rate = rates[(get_task(pl.task).suite, pl.policy)]
        steps_per_ep = get_task(pl.task).max_episode_steps
        secs = (pl.episodes - pl.saved) * steps_per_ep / rate / parallel
        total_s += secs
        total_mb += pl.mb
        chunk = args.chunk_size or pl.chunk_size
        if chunk is None:
            chunk = DEFAULT_CHUNK_SIZE if pl.policy == "sac" else \
                max(1, min(DEFAULT_CHUNK_SIZE, int(CHUNK_SECONDS * rate / steps_per_ep)))
        chunks[pl.target] = chunk
        lost = max(lost, chunk * steps_per_ep / rate)
        notes = []
        if pl.saved:
            notes.append(f"{pl.saved} episodes already saved by an interrupted run: resuming")
        actors = _actors_for(args, pl.task, pl.quality)
        if pl.policy == "sac" and actors is not None:
            whose = f"the actors of {Path(actors).name}" if args.sac_actors is not None else \
                f"its card's committed actors {actors}"
            notes.append(f"rolling out {whose} (no training); SAC rollouts take longer than this random-action "
                         "estimate")
        elif pl.policy == "sac":
            notes.append(f"after training SAC for {args.sac_steps:,} steps, the longest part (its own bar shows "
                         "its rate); SAC rollouts take longer than this random-action estimate")
        elif pl.quality == "medium" and args.strength is None:
            n_cal = min(args.calibration_episodes, pl.episodes)  # the collector never calibrates on more than it keeps
            notes.append(f"after calibrating the perturbation (a few rounds of {n_cal} episodes"
                         + (f": --calibration-episodes {args.calibration_episodes} capped at --episodes {pl.episodes}"
                            if n_cal < args.calibration_episodes else "") + ")")
        print(f"  {pl.task}/{pl.quality}: {pl.episodes:,} episodes, {pl.transitions:,} transitions (at most), about "
              f"{pl.mb:,.0f} MB, about {_fmt_time(secs)} ({pl.policy} policy, chunks of {chunk} episodes)"
              + "".join(f"; {n}" for n in notes) + f" -> {pl.target}")
    measured = ", ".join(f"{r:,.0f} env steps/s ({suite}, {pol})" for (suite, pol), r in rates.items())
    print(f"in all about {total_mb:,.0f} MB and {_fmt_time(total_s)} at {measured} measured here, {parallel} "
          f"worker(s). An interrupt (Ctrl-C) loses at most the chunk in progress per worker (about "
          f"{_fmt_time(lost)}); the same command resumes.", flush=True)
    return chunks


#: Seeds are what Gymnasium accepts: [0, 2^32 - 1]. Episodes per dataset: at most ten million.
MAX_SEED = 2**32 - 1
MAX_EPISODES = 10_000_000


def check_room(plans: list[_Plan]) -> None:
    """SystemExit (one line, before any work) when the planned datasets cannot fit: all of them
    on the free disk of their folders, the largest in this machine's memory (a dataset is held
    whole when it is written)."""
    import shutil

    from corl_bench.data.checks import available_memory

    need: dict[str, float] = {}
    for pl in plans:
        folder = Path(pl.target).parent
        while not folder.exists() and folder != folder.parent:
            folder = folder.parent
        need[str(folder)] = need.get(str(folder), 0.0) + pl.mb
        if pl.mb * 1e6 > available_memory():
            raise SystemExit(f"corl-collect: {pl.task}/{pl.quality} at {pl.episodes:,} episodes would be about "
                             f"{pl.mb:,.0f} MB, more than this machine's memory ({available_memory() / 1e6:,.0f} "
                             "MB): collect fewer --episodes")
    for folder, mb in need.items():
        free = shutil.disk_usage(folder).free / 1e6
        if mb > free:
            raise SystemExit(f"corl-collect: the datasets would take about {mb:,.0f} MB, {folder} has {free:,.0f} MB "
                             "free: free disk space or collect fewer --episodes")


def _check_args(args: argparse.Namespace, tasks: list[str], qualities: list[str]) -> None:
    """Every argument checked before any work (SystemExit with one line naming the option)."""
    from corl_bench.collect.collector import default_policy
    from corl_bench.collect.policies import has_scripted_policy
    from corl_bench.tasks import get_task

    def bad(msg: str) -> None:
        raise SystemExit(f"corl-collect: {msg}")

    for flag, value, lo, hi in (("--seed", args.seed, 0, MAX_SEED), ("--episodes", args.episodes, 1, MAX_EPISODES),
                                ("--workers", args.workers, 1, 1024), ("--chunk-size", args.chunk_size, 1, 100_000)):
        if value is not None and value < lo:
            bad(f"{flag} must be >= {lo}, got {value} (allowed: {lo:,}..{hi:,})")
        if value is not None and value > hi:
            bad(f"{flag} must be <= {hi:,}, got {value:,} (allowed: {lo:,}..{hi:,})")
    args.version_defaulted = False
    if (args.data_version is None and args.episodes is None and args.out is None and args.scripted_expert is None
            and all(get_task(t).suite == "metaworld" for t in tasks)):
        # Meta-World at the default sizes is the paper data version: the same episodes, corrected experts and
        # sha256 as its committed cards (data_cards/paper/); other sizes stay explicit (--episodes N, --data-version)
        args.data_version, args.version_defaulted = "paper", True
    explicit_expert = args.scripted_expert is not None
    if args.data_version is not None:
        if args.out is not None:
            bad(f"--data-version {args.data_version} chooses the datasets folder itself; drop --out or --data-version")
        version = get_data_version(args.data_version)
        if args.scripted_expert is not None and args.scripted_expert != version.scripted_expert:
            bad(f"--data-version {version.name} is collected with --scripted-expert {version.scripted_expert}; "
                f"drop --scripted-expert {args.scripted_expert}")
        if args.episodes is not None and version.episodes is not None and args.episodes != version.episodes:
            bad(f"--data-version {version.name} has {version.episodes} episodes per dataset; drop --episodes")
        if args.episodes is not None and version.episodes is None:
            bad(f"--data-version {version.name} has the paper's episode counts; drop --episodes {args.episodes}")
        args.out = str(version.root())
        args.episodes = version.episodes
        args.scripted_expert = version.scripted_expert
    if args.scripted_expert is None:
        args.scripted_expert = "metaworld"
    args.card_actors = {}
    if args.data_version is not None and args.sac_actors is None and args.policy in (None, "sac"):
        args.card_actors = card_actors(get_data_version(args.data_version).cards, tasks, qualities)

    for opt, value, low in (("--episodes", args.episodes, 1), ("--workers", args.workers, 1),
                            ("--chunk-size", args.chunk_size, 1), ("--sac-steps", args.sac_steps, 1),
                            ("--calibration-episodes", args.calibration_episodes, 1),
                            ("--sac-checkpoint-every", args.sac_checkpoint_every, 1),
                            ("--sac-learning-starts", args.sac_learning_starts, 0)):
        if value is not None and value < low:
            bad(f"{opt} must be >= {low}, got {value}")
    if args.strength is not None and not 0.0 <= args.strength <= 1.0:
        bad(f"--strength must be in [0, 1], got {args.strength}")
    for t, q in zip(tasks, qualities):
        if args.policy and (q == "random") != (args.policy == "random"):
            bad(f"random data comes from the random policy and only from it: {t}/{q} with --policy {args.policy} "
                "(use --quality random with --policy random)")
        if args.policy == "scripted" and not has_scripted_policy(t):
            bad(f"{t} has no scripted expert (only Meta-World tasks do); use --policy sac")
        kind = args.policy or default_policy(t, q)
        if explicit_expert and args.scripted_expert != "metaworld" and kind != "scripted":
            bad(f"--scripted-expert chooses the scripted expert, but {t}/{q} is collected with --policy {kind}")
        if args.successful_only and (q != "expert" or get_task(t).metric != "success"):
            bad(f"--successful-only keeps the expert episodes that succeeded: {t}/{q} is not expert data of a task "
                "with a success signal (Meta-World)")
    pairs = (("sac_medium_pool", ("START", "END"), "fractions of training such as 0.1:0.4", 1.0),
             ("sac_medium_band", ("LO", "HI"), "fractions of the paper's expert return such as 0.3:0.7", None))
    for name, labels, example, most in pairs:
        if getattr(args, name) is None:
            continue
        flag = "--" + name.replace("_", "-")
        try:
            setattr(args, f"{name}_pair", parse_fraction_pair(getattr(args, name), labels, example, most))
        except ValueError as e:
            bad(f"{flag}: {e}")
        if "medium" not in qualities:
            bad(f"{flag} chooses the checkpoints of medium data; add --quality medium")
    if args.sac_band_episodes < 1:
        bad(f"--sac-band-episodes must be at least 1, got {args.sac_band_episodes}")
    if args.sac_actors is not None:
        from corl_bench.collect.collector import default_policy
        from corl_bench.collect.sac import read_actors

        if len(tasks) != 1 or len(set(qualities)) != 1:
            bad("--sac-actors holds the policies of one card: collect one task and quality with it")
        if (args.policy or default_policy(tasks[0], qualities[0])) != "sac":
            bad("--sac-actors rolls out SAC actors: add --policy sac")
        try:
            read_actors(args.sac_actors)
        except ValueError as e:
            bad(f"--sac-actors: {e}")
    _parse_hp(args.sac_hp)
    args.sac_task_names = None
    if args.sac_tasks:
        try:
            args.sac_task_names = [get_task(t.strip()).name for t in args.sac_tasks.split(",") if t.strip()]
        except KeyError as exc:
            bad(f"--sac-tasks: {exc.args[0] if exc.args else exc}")
        outside = [t for t in tasks if t not in args.sac_task_names]
        if outside:
            bad(f"--sac-tasks must include every collected task; {outside} are not in it")
    if args.launcher == "ray":
        from corl_bench.collect.launchers import RAY_MISSING

        try:
            import ray  # noqa: F401
        except ImportError:
            bad(RAY_MISSING)


def card_actors(cards: str, tasks: list[str], qualities: list[str]) -> dict[tuple[str, str], str]:
    """{(task, quality): actors file} for each SAC dataset whose card in `cards` (a folder with
    manifest.json, relative to the working directory) was collected from committed SAC actors that
    are there: a data version's Ant-dir or Cheetah-dir experts are then rolled out from those, as
    the card's command does, instead of training a SAC for hours."""
    from corl_bench.collect.collector import default_policy
    from corl_bench.data.cards import read_manifest
    from corl_bench.data.errors import DatasetError

    manifest = Path(cards) / "manifest.json"
    try:
        entries = read_manifest(manifest)["datasets"] if manifest.exists() else {}
    except DatasetError:  # an unreadable manifest names no actors: a SAC is trained
        return {}
    found, parser = {}, build_parser()
    for t, q in zip(tasks, qualities):
        cmd = entries.get(f"{t}/{q}", {}).get("command")
        argv = shlex.split(cmd) if isinstance(cmd, str) else []
        if default_policy(t, q) != "sac" or argv[:1] != ["corl-collect"]:
            continue
        try:  # the card's command read by corl-collect's own parser, as corl-data reproduce reads it
            actors = parser.parse_args(argv[1:]).sac_actors
        except SystemExit:
            continue
        if actors is not None and Path(actors).exists():
            found[(t, q)] = actors
    return found


def cards_roll_out(cards: str, pairs: Sequence[tuple[str, str]]) -> bool:
    """Whether every (task, quality) of `pairs` (repeats counted once) is rolled out from its card's
    committed SAC actors in `cards` (`card_actors`), so that no SAC has to be trained for them."""
    unique = sorted(set(pairs))
    return len(card_actors(cards, [t for t, _ in unique], [q for _, q in unique])) == len(unique)


def _actors_for(args: argparse.Namespace, task: str, quality: str) -> str | None:
    """The SAC actors a dataset is rolled out from: --sac-actors, else its card's (`card_actors`)."""
    return args.sac_actors if args.sac_actors is not None else getattr(args, "card_actors", {}).get((task, quality))


def _job_options(args: argparse.Namespace, opts: dict, kind: str, quality: str, jobs: list) -> dict:
    """The collector's keyword options for one group of datasets (one policy kind and quality)."""
    kw = dict(opts, policy=kind)
    if args.successful_only:
        kw["successful_only"] = True
    if kind == "scripted" and args.scripted_expert != "metaworld":
        kw["scripted_expert"] = args.scripted_expert
    if kind == "scripted" and quality == "medium":
        kw["calibration_episodes"] = args.calibration_episodes
        if args.strength is not None:
            kw["strength"] = args.strength
    if kind == "sac":
        kw.update(sac_steps=args.sac_steps, sac_checkpoint_every=args.sac_checkpoint_every,
                  sac_learning_starts=args.sac_learning_starts, sac_save_buffer=not args.no_sac_save_buffer)
        if args.sac_hp:
            kw["sac_hyperparameters"] = _parse_hp(args.sac_hp)
        actors = {_actors_for(args, j.task, quality) for j in jobs}  # one file per group (see main)
        if len(actors) == 1 and None not in actors:
            kw["sac_actors"] = actors.pop()
        if args.sac_medium_pool is not None and quality == "medium":
            kw["sac_medium_pool"] = args.sac_medium_pool_pair
        if args.sac_medium_band is not None and quality == "medium":
            kw["sac_medium_band"] = args.sac_medium_band_pair
            kw["sac_band_episodes"] = args.sac_band_episodes
        if args.sac_task_names:
            kw["sac_tasks"] = args.sac_task_names
        elif args.sac_shared and len(jobs) > 1:
            kw["sac_tasks"] = [j.task for j in jobs]
    return kw


@pipe_safe
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    for noisy in ("matplotlib", "h5py"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    try:
        tasks, qualities = _resolve_tasks(args)
    except KeyError as exc:  # unknown names
        print(f"corl-collect: {exc}", file=sys.stderr)
        return 2
    if args.out and Path(args.out).suffix in (".hdf5", ".h5") and len(tasks) > 1:
        print("corl-collect: --out FILE.hdf5 names one dataset; give a directory for several", file=sys.stderr)
        return 2
    try:
        _check_args(args, tasks, qualities)
    except SystemExit as exc:  # exit status 1, as when the collector refused them (unknown names: 2)
        print(exc, file=sys.stderr)
        return 1
    if getattr(args, "version_defaulted", False):
        print(f"corl-collect: the paper data version (the paper's episode counts, corl-bench's corrected experts; "
              f"{args.out}); --data-version small for the 50-episode cards, --episodes N for another size",
              flush=True)
    from corl_bench.collect.collector import DEFAULT_CHUNK_SIZE, _identity, _resolve_target, default_policy
    from corl_bench.collect.launchers import Job, collect_many
    from corl_bench.data.cache import datasets_dir
    from corl_bench.fsutil import describe_os_error
    from corl_bench.tasks import get_task

    out = args.out
    if out is None and args.launcher == "ray":
        out = str(datasets_dir().resolve())  # Ray workers keep the environment Ray started with: name the place
    opts: dict = {"episodes": args.episodes, "policy": args.policy, "seed": args.seed, "workers": args.workers,
                  "out": out, "force": args.force, "progress": not args.no_progress, "mismatch": "error"}

    # what is there before: a dataset returned unchanged was kept, not written
    before = {}
    for t, q in zip(tasks, qualities):
        target = _resolve_target(t, q, None, args.out)[0]
        before[target] = _identity(target)
    try:
        chunks = _announce(_plan(tasks, qualities, args, before), args)
    except SystemExit as exc:  # the plan does not fit the disk or memory: one line, nothing collected
        print(exc, file=sys.stderr)
        return 1
    except OSError as exc:
        if isinstance(exc, BrokenPipeError):
            raise  # a reader that closed stdout: pipe_safe ends quietly
        print(f"corl-collect: {describe_os_error(exc)}", file=sys.stderr)
        return 1

    # group the datasets by policy and quality (and suite: a shared SAC spans one suite)
    jobs_by_kind: dict[tuple, list[Job]] = {}
    for t, q in zip(tasks, qualities):
        kind = args.policy or default_policy(t, q)
        actors = _actors_for(args, t, q) if kind == "sac" else None  # a card's actors roll out one dataset
        jobs_by_kind.setdefault((kind, q, get_task(t).suite, actors), []).append(Job(t, q))
    paths: list[Path] = []
    try:
        for (kind, quality, _suite, _actors), jobs in jobs_by_kind.items():
            kw = _job_options(args, opts, kind, quality, jobs)
            by_chunk: dict[int, list[Job]] = {}
            for j in jobs:
                target = _resolve_target(j.task, j.quality, None, args.out)[0]
                by_chunk.setdefault(chunks.get(target, args.chunk_size or DEFAULT_CHUNK_SIZE), []).append(j)
            for chunk, group in by_chunk.items():
                paths += collect_many(group, launcher=args.launcher, ray_address=args.ray_address,
                                      **dict(kw, chunk_size=chunk))
    except (RuntimeError, ValueError) as exc:
        print(f"corl-collect: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    except OSError as exc:
        if isinstance(exc, BrokenPipeError):
            raise  # a reader that closed stdout: pipe_safe ends quietly
        print(f"corl-collect: {describe_os_error(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("corl-collect: interrupted; the finished chunks are kept: run the same command again to resume",
              file=sys.stderr)
        return 130
    for p in paths:
        old = before.get(p)
        if old is not None and _identity(p) == old:
            print(f"kept {p} (it exists with these settings and verifies; --force rebuilds it)")
        else:
            print(f"wrote {p}")
        print(f"  {_summary(p)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
