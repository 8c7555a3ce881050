"""`corl-collect`: collect offline datasets into the corl-bench cache."""

from __future__ import annotations

import argparse
import logging
import sys
import warnings
from pathlib import Path

from corl_bench.data.cache import QUALITIES

EPILOG = """\
examples:
  corl-collect --env push-wall-v1 --quality expert          # v1 name -> push-wall-v3, 5000 episodes
  corl-collect --env hammer-v3 --quality medium --episodes 200 --workers 2
  corl-collect --stream cw4                                  # the stream's quality (medium)
  corl-collect --suite metaworld --quality expert --episodes 50
  corl-collect --stream ant-dir-4 --sac-shared --sac-steps 200000   # one goal-conditioned SAC
  corl-collect --env ant-dir-10 --quality medium             # SAC checkpoints from mid to end of training

defaults: expert 5000 episodes (Meta-World) / 1000 (Ant-dir, Cheetah-dir), medium 2000, random 1000,
200 steps each. Policy: Meta-World's scripted expert (metaworld.policies) where one exists, SAC
(stable-baselines3) otherwise; medium Meta-World data perturbs the scripted expert with a strength
calibrated so the dataset's mean success lies in 0.3-0.8. Files go to
$CORL_BENCH_HOME/datasets/<task>/<quality>.hdf5 (default ~/.cache/corl-bench). A killed run resumes
from its saved chunks when started again with the same options. An existing dataset collected
with other settings (--seed, --episodes, ...) is an error that names them; --force replaces it.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="corl-collect", description=__doc__, epilog=EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    what = p.add_argument_group("what to collect (one of --env, --all, --suite, --stream)")
    what.add_argument("--env", action="append", metavar="TASK",
                      help="task name (v1/v2 Meta-World names map to v3); repeat or comma-separate for several")
    what.add_argument("--all", action="store_true", help="every registered task (filtered by --suite if given)")
    what.add_argument("--suite", choices=("metaworld", "ant-dir", "cheetah-dir"), help="every task of a suite")
    what.add_argument("--stream", help="every task of a named stream (cw10, cw4, ant-dir-4, ...), "
                                       "with the stream's quality unless --quality is given")
    what.add_argument("--quality", choices=QUALITIES, help="expert (default), medium or random")
    how = p.add_argument_group("how")
    how.add_argument("--episodes", type=int, help="episodes per dataset (default: the paper's counts, see below)")
    how.add_argument("--policy", choices=("scripted", "sac", "random"),
                     help="behaviour policy (default: scripted for Meta-World, sac for locomotion, random for "
                          "--quality random)")
    how.add_argument("--seed", type=int, default=0, help="base seed; episode k is seeded episode_seed(seed, k)")
    how.add_argument("--workers", type=int, default=1, help="worker processes per dataset (results do not "
                                                             "depend on it)")
    how.add_argument("--chunk-size", type=int, default=25, help="episodes per saved chunk (the resume unit)")
    how.add_argument("--out", help="a datasets root directory, or one *.hdf5 file for a single dataset "
                                   "(default: the cache)")
    how.add_argument("--force", action="store_true", help="replace an existing dataset; partial work of other "
                                                          "settings is dropped, of the same settings resumed")
    how.add_argument("--launcher", choices=("local", "ray"), default="local",
                     help="local: datasets one after another here; ray: one Ray task per dataset "
                          '(pip install "corl-bench[ray]")')
    how.add_argument("--ray-address", help="Ray cluster address (default: start a local cluster)")
    how.add_argument("--no-progress", action="store_true", help="no progress bars")
    med = p.add_argument_group("medium data from the scripted expert")
    med.add_argument("--calibration-episodes", type=int, default=40,
                     help="episodes per bisection step of the perturbation calibration")
    med.add_argument("--strength", type=float, help="use this perturbation strength in [0, 1] (no calibration)")
    sac = p.add_argument_group("SAC (stable-baselines3)")
    sac.add_argument("--sac-steps", type=int, default=1_000_000, help="training env steps")
    sac.add_argument("--sac-checkpoint-every", type=int, help="checkpoint period in steps (default steps/20)")
    sac.add_argument("--sac-learning-starts", type=int, help="random steps before learning (default "
                                                             "min(10000, steps/10))")
    sac.add_argument("--no-sac-save-buffer", action="store_true",
                     help="do not save the replay buffer with checkpoints (a resumed run restarts it empty)")
    sac.add_argument("--sac-hp", action="append", default=[], metavar="KEY=VALUE",
                     help="SB3 SAC keyword (VALUE parsed as JSON, else a string), e.g. batch_size=128 or "
                          "'policy_kwargs={\"net_arch\": [128, 128]}'; repeatable")
    sac.add_argument("--sac-shared", action="store_true",
                     help="train one goal-conditioned SAC over all selected tasks (one suite) instead of one each")
    return p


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
    from corl_bench.collect.launchers import Job, collect_many

    opts: dict = {"episodes": args.episodes, "policy": args.policy, "seed": args.seed, "workers": args.workers,
                  "out": args.out, "force": args.force, "progress": not args.no_progress,
                  "chunk_size": args.chunk_size, "mismatch": "error"}
    from corl_bench.collect.collector import _identity, _resolve_target, default_policy
    from corl_bench.fsutil import describe_os_error
    from corl_bench.tasks import get_task

    # what is there before: a dataset returned unchanged was kept, not written
    before = {}
    for t, q in zip(tasks, qualities):
        target = _resolve_target(t, q, None, args.out)[0]
        before[target] = _identity(target)

    # group the datasets by policy and quality (and suite: a shared SAC spans one suite)
    jobs_by_kind: dict[tuple, list[Job]] = {}
    for t, q in zip(tasks, qualities):
        kind = args.policy or default_policy(t, q)
        jobs_by_kind.setdefault((kind, q, get_task(t).suite), []).append(Job(t, q))
    paths: list[Path] = []
    try:
        for (kind, quality, _suite), jobs in jobs_by_kind.items():
            kw = dict(opts, policy=kind)
            if kind == "scripted" and quality == "medium":
                kw["calibration_episodes"] = args.calibration_episodes
                if args.strength is not None:
                    kw["strength"] = args.strength
            if kind == "sac":
                kw.update(sac_steps=args.sac_steps, sac_checkpoint_every=args.sac_checkpoint_every,
                          sac_learning_starts=args.sac_learning_starts, sac_save_buffer=not args.no_sac_save_buffer)
                if args.sac_hp:
                    kw["sac_hyperparameters"] = _parse_hp(args.sac_hp)
                if args.sac_shared and len(jobs) > 1:
                    kw["sac_tasks"] = [j.task for j in jobs]
            paths += collect_many(jobs, launcher=args.launcher, ray_address=args.ray_address, **kw)
    except (RuntimeError, ValueError) as exc:
        print(f"corl-collect: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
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
