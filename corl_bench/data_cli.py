"""`corl-data`: list, inspect, verify, describe (cards), reproduce, publish, download, export and import
datasets."""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from corl_bench.cliutil import ArgumentParser, pipe_safe
from corl_bench.data.cache import QUALITIES, dataset_path, datasets_dir, list_cached
from corl_bench.data.format import DatasetError, read_dataset, read_metadata

EPILOG = """\
examples:
  corl-data list
  corl-data info push-wall-v3 --quality expert
  corl-data verify --all                      # non-zero exit if any file fails its checksum
  corl-data card --all --out data_cards       # cards, histograms, manifest and summary README
  corl-data reproduce push-wall-v3 expert     # re-collect a card's dataset, compare its sha256
  corl-data push YOUR-ORG/YOUR-REPO           # datasets + cards + manifest, one commit, to your Hub repo
  corl-data pull hf://YOUR-ORG/YOUR-REPO --env push-wall-v3 --quality expert
  corl-data export push-wall-v3 --quality expert --format minari   # -> Minari corl-bench/push-wall-v3/expert-v0
  corl-data import corl-bench/push-wall-v3/expert-v0 --format minari --out /tmp/back.hdf5
  corl-data import D4RL/door/human-v2 --format minari --task my-door --quality expert --out door.hdf5

Datasets are read from the cache ($CORL_BENCH_HOME/datasets, default ~/.cache/corl-bench/datasets)
or --root. No public corl-bench repository on the Hugging Face Hub exists yet: push and pull take
your own. Minari datasets live under $MINARI_DATASETS_PATH (default ~/.minari/datasets) or
--minari-root; Minari is optional: pip install "corl-bench[minari]".
Hub commands take --endpoint (default $CORL_BENCH_HF_ENDPOINT, else huggingface_hub's $HF_ENDPOINT)
and --token (default: the token of `hf auth login`).
"""


def _note_aliases(fn):
    def wrapped(*a, **k):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = fn(*a, **k)
        for w in caught:
            print(f"note: {w.message}", file=sys.stderr)
        return out

    return wrapped


@_note_aliases
def _targets(args: argparse.Namespace) -> list[Path]:
    """Files named by TASK/PATH arguments (+ --quality), or every cached one with --all."""
    from corl_bench.tasks import get_task

    if getattr(args, "all", False):
        return [p for _t, _q, p in list_cached(args.root)]
    out = []
    for item in args.items:
        p = Path(item)
        if p.suffix in (".hdf5", ".h5") or p.is_file():
            out.append(p)
            continue
        quals = [args.quality] if args.quality else [q for q in QUALITIES if dataset_path(get_task(item).name, q,
                                                                                          args.root).exists()]
        if not quals:
            quals = ["expert"]
        out += [dataset_path(get_task(item).name, q, args.root) for q in quals]
    return out


def cmd_list(args: argparse.Namespace) -> int:
    """The cached datasets with their statistics, each checked against its checksums (headers only with
    --quick); exit 1 naming the fix when any fails."""
    rows = list_cached(args.root)
    if not rows:
        print(f"no datasets in {datasets_dir(args.root)} (make one: corl-collect --env TASK --quality QUALITY)")
        return 0
    print(f"{'task':32} {'quality':8} {'episodes':>8} {'transitions':>11} {'success':>7} {'return':>16} "
          f"{'MB':>7}  {'policy':8} check")
    failed = []
    for task, quality, path in rows:
        try:
            m = read_metadata(path) if args.quick else read_dataset(path, verify=True).metadata
        except DatasetError as exc:
            failed.append((path, " ".join(str(exc).split())))
            print(f"{task:32} {quality:8} {'FAILED: see below':>64}")
            continue
        s = m.get("statistics", {})
        succ = f"{s.get('mean_success', 0):.3f}" if m.get("suite") == "metaworld" else "-"
        ret = f"{s.get('return_mean', 0):.1f}±{s.get('return_std', 0):.1f}"
        print(f"{task:32} {quality:8} {m.get('episodes', '?'):>8} {m.get('transitions', '?'):>11} {succ:>7} "
              f"{ret:>16} {path.stat().st_size / 1e6:7.1f}  {m.get('policy', {}).get('kind', '?'):8} "
              f"{'header ok' if args.quick else 'ok'}")
    for path, why in failed:
        print(f"FAILED {path}: {why}", file=sys.stderr)
    if failed:
        print(f"corl-data list: {len(failed)} of {len(rows)} datasets failed their checks", file=sys.stderr)
        return 1
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    paths = _targets(args)
    for p in paths:
        try:
            meta = read_metadata(p)
        except DatasetError as exc:
            print(f"corl-data: {exc}", file=sys.stderr)
            return 1
        if args.json:
            print(json.dumps(meta, indent=1))
            continue
        print(f"{p}")
        for key in ("task", "quality", "suite", "episodes", "transitions", "obs_dim", "act_dim", "seed",
                    "command", "sha256", "created"):
            print(f"  {key:12} {meta.get(key)}")
        for key in ("statistics", "policy", "calibration", "successful_only", "sac_training", "collection",
                    "versions"):
            if meta.get(key):
                print(f"  {key:12} {json.dumps(meta[key])}")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    paths = _targets(args)
    if not paths:
        hint = "" if args.all or args.items else " (name tasks or files, or pass --all for every cached dataset)"
        print(f"corl-data: nothing to verify in {datasets_dir(args.root)}{hint}", file=sys.stderr)
        return 1
    bad = 0
    for p in paths:
        try:
            ds = read_dataset(p, verify=True)
            meta = ds.metadata
            note = "" if ds.metadata_checksummed else "  (metadata without a checksum: written by an older corl-bench)"
            print(f"ok   {p}  sha256 {meta['sha256'][:16]}  {meta['episodes']} episodes{note}")
        except DatasetError as exc:
            bad += 1
            print(f"FAIL {p}: {exc}", file=sys.stderr)
    if bad:
        print(f"corl-data verify: {bad} of {len(paths)} datasets failed", file=sys.stderr)
        return 1
    return 0


def cmd_card(args: argparse.Namespace) -> int:
    from corl_bench.data.cards import write_cards

    paths = _targets(args)
    if not paths:
        print(f"corl-data: no datasets in {datasets_dir(args.root)}", file=sys.stderr)
        return 1
    try:
        entries = write_cards(paths, args.out, merge=not args.no_merge)
    except DatasetError as exc:
        print(f"corl-data: {exc}", file=sys.stderr)
        return 1
    out = Path(args.out)
    for p in paths:
        print(f"card for {p}")
    print(f"wrote {len(paths)} cards, {out / 'manifest.json'} ({len(entries)} datasets) and {out / 'README.md'}")
    return 0


def cmd_push(args: argparse.Namespace) -> int:
    from corl_bench.data.hub import push_datasets

    paths = _targets(args) if (args.items or args.all) else None
    extra = [p for p in (Path(args.cards) / "scripted_success.json",) if p.exists()] if args.cards else []
    try:
        url = push_datasets(args.repo_id.removeprefix("hf://"), paths, root=args.root, endpoint=args.endpoint,
                            token=args.token, private=args.private, commit_message=args.message, extra_files=extra)
    except DatasetError as exc:
        print(f"corl-data: {exc}", file=sys.stderr)
        return 1
    print(f"pushed to {args.repo_id}: {url}")
    return 0


@_note_aliases
def _pull_tasks(args: argparse.Namespace) -> list[tuple[str, str]]:
    from corl_bench.tasks import get_task

    return [(get_task(t).name, args.quality or "expert") for e in args.env for t in e.split(",") if t.strip()]


def cmd_pull(args: argparse.Namespace) -> int:
    from corl_bench.data.hub import pull_all, pull_dataset

    try:
        if args.all or args.pattern:
            paths = pull_all(args.source, root=args.root, patterns=args.pattern or ["*"], endpoint=args.endpoint,
                             token=args.token)
        elif args.env:
            paths = [pull_dataset(args.source, t, q, root=args.root, endpoint=args.endpoint, token=args.token,
                                  force=args.force) for t, q in _pull_tasks(args)]
        else:
            print("corl-data pull: give --env TASK [--quality Q], --pattern 'TASK/QUALITY', or --all",
                  file=sys.stderr)
            return 2
    except DatasetError as exc:
        print(f"corl-data: {exc}", file=sys.stderr)
        return 1
    for p in paths:
        print(f"pulled {p} (verified)")
    return 0



def cmd_export(args: argparse.Namespace) -> int:
    """Write datasets in another library's format (Minari)."""
    from corl_bench.data.minari_io import export_minari

    paths = _targets(args)
    if not paths:
        print("corl-data export: name tasks or files, or pass --all", file=sys.stderr)
        return 2
    if args.dataset_id and len(paths) > 1:
        print("corl-data export: --dataset-id names one dataset; export several without it", file=sys.stderr)
        return 2
    if args.dataset_id:
        from corl_bench.data.minari_io import check_dataset_id

        check_dataset_id(args.dataset_id)
    for p in paths:
        d = export_minari(p, args.dataset_id, root=args.minari_root, author=args.author)
        print(f"exported {p} -> Minari dataset {d.relative_to(d.parents[2]) if len(d.parents) > 2 else d} at {d}")
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    """Read a dataset of another format into a verified corl-bench file (the cache, or --out)."""
    from corl_bench.data.cache import dataset_lock
    from corl_bench.data.format import write_dataset
    from corl_bench.tasks import get_task

    if args.format == "minari":
        from corl_bench.data.minari_io import import_minari

        ds = import_minari(args.source, task=args.task, quality=args.quality, root=args.minari_root,
                           allow_nonfinite=args.allow_nonfinite)
    else:
        from corl_bench.data.importers import import_d4rl_hdf5

        ds = import_d4rl_hdf5(args.source, task=args.task, quality=args.quality, allow_nonfinite=args.allow_nonfinite)
    task, quality = ds.metadata.get("task"), ds.metadata.get("quality")
    if args.out:
        target = Path(args.out)
    else:
        if not task or not quality:
            print(f"corl-data import: {args.source} does not say its task and quality: give --task and --quality "
                  "(or --out FILE)", file=sys.stderr)
            return 2
        spec = get_task(task)
        task = ds.metadata["task"] = spec.name
        if (spec.obs_dim, spec.act_dim) != (ds.obs_dim, ds.act_dim):
            print(f"corl-data import: {args.source} has observations of {ds.obs_dim} and actions of {ds.act_dim}, "
                  f"{task} has {spec.obs_dim} and {spec.act_dim}: not this task's data (write it elsewhere with "
                  "--out FILE)", file=sys.stderr)
            return 1
        target = dataset_path(task, quality, args.root)
    if target.exists() and not args.force:
        print(f"corl-data import: {target} exists; pass --force to replace it", file=sys.stderr)
        return 1
    target.parent.mkdir(parents=True, exist_ok=True)
    with dataset_lock(target, "importing"):
        write_dataset(ds, target)
    read_dataset(target, verify=True)
    print(f"imported {args.source} -> {target} ({ds.num_episodes} episodes, {ds.num_transitions} transitions)")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    """Re-collect a card's dataset with its recorded command; exit 0 on the card's sha256, 1 otherwise."""
    from corl_bench.collect.reproduce import reproduce
    from corl_bench.tasks import get_task

    manifest = Path(args.cards) / "manifest.json"
    if not manifest.exists():
        print(f"corl-data: no {manifest} (give the cards directory with --cards)", file=sys.stderr)
        return 2
    r = reproduce(get_task(args.task).name, args.quality, manifest, cache_root=args.root, keep=args.keep,
                  say=lambda line: print(line, flush=True))
    if r.sha256 is None:
        print(f"FAILED    re-collection did not finish ({r.note}):\n{r.log.strip()}", file=sys.stderr)
        return 1
    print(f"card      sha256 {r.card_sha256}")
    print(f"collected sha256 {r.sha256}")
    if r.matches:
        print(f"match: {r.key} re-collects to its card's bytes on this machine")
        return 0
    print(f"MISMATCH: {r.key} does not re-collect to its card's bytes; {r.difference}", file=sys.stderr)
    return 1


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="corl-data", description=__doc__, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    common = ArgumentParser(add_help=False)
    common.add_argument("--root", help="datasets root (default: $CORL_BENCH_HOME/datasets)")
    sub = p.add_subparsers(dest="command", required=True)

    def selection(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("items", nargs="*", metavar="TASK|PATH", help="task names or dataset files")
        sp.add_argument("--quality", choices=QUALITIES, help="quality of the named tasks (default: all cached)")
        sp.add_argument("--all", action="store_true", help="every cached dataset")

    sp = sub.add_parser("list", parents=[common], help="cached datasets, their statistics and checksum check; exit 1 "
                        "if any fails")
    sp.add_argument("--quick", action="store_true",
                    help="check headers and metadata only, not the data checksum (fast for many large files)")
    sp.set_defaults(fn=cmd_list)
    sp = sub.add_parser("info", parents=[common], help="a dataset's metadata (provenance, statistics, policy)")
    selection(sp)
    sp.add_argument("--json", action="store_true", help="the full metadata as JSON")
    sp.set_defaults(fn=cmd_info)
    sp = sub.add_parser("verify", parents=[common], help="check files against their sha256; exit 1 if any fails")
    selection(sp)
    sp.set_defaults(fn=cmd_verify)
    sp = sub.add_parser("card", parents=[common], help="write dataset cards, histograms, manifest and summary")
    selection(sp)
    sp.add_argument("--out", default="data_cards", help="cards directory (default data_cards)")
    sp.add_argument("--no-merge", action="store_true", help="drop manifest entries of datasets not given now")
    sp.set_defaults(fn=cmd_card)
    sp = sub.add_parser("reproduce", parents=[common],
                        help="re-collect a card's dataset with its recorded command and compare sha256; exit 1 "
                             "on a mismatch")
    sp.add_argument("task", help="the card's task")
    sp.add_argument("quality", choices=QUALITIES, help="the card's quality")
    sp.add_argument("--cards", default="data_cards", help="cards directory with manifest.json (default data_cards)")
    sp.add_argument("--keep", metavar="DIR", help="keep the re-collected file in DIR")
    sp.set_defaults(fn=cmd_reproduce)
    sp = sub.add_parser("push", parents=[common], help="upload datasets, cards and manifest to a Hub repo")
    sp.add_argument("repo_id", help="ORG/REPO (or hf://ORG/REPO)")
    selection(sp)
    sp.add_argument("--cards", default="data_cards", help="where scripted_success.json is taken from")
    sp.add_argument("--private", action="store_true", help="create the repo private")
    sp.add_argument("--message", help="commit message")
    sp.add_argument("--endpoint", help="Hub endpoint URL")
    sp.add_argument("--token", help="Hub token")
    sp.set_defaults(fn=cmd_push)
    sp = sub.add_parser("pull", parents=[common], help="download datasets from hf://ORG/REPO into the cache, verified")
    sp.add_argument("source", help="hf://ORG/REPO[@REVISION]")
    sp.add_argument("--env", action="append", default=[], metavar="TASK", help="task(s) to pull (repeatable)")
    sp.add_argument("--quality", choices=QUALITIES, help="quality of the --env tasks (default expert)")
    sp.add_argument("--pattern", action="append", metavar="GLOB", help="fnmatch over 'task/quality' keys")
    sp.add_argument("--all", action="store_true", help="every dataset of the repo")
    sp.add_argument("--force", action="store_true", help="download even if the cached file already matches")
    sp.add_argument("--endpoint", help="Hub endpoint URL")
    sp.add_argument("--token", help="Hub token")
    sp.set_defaults(fn=cmd_pull)
    sp = sub.add_parser("export", parents=[common], help="write datasets as Minari datasets (optional extra minari)")
    selection(sp)
    sp.add_argument("--format", choices=["minari"], default="minari", help="target format (default: minari)")
    sp.add_argument("--dataset-id", help="Minari dataset id (default: corl-bench/<task>/<quality>-v0)")
    sp.add_argument("--minari-root", help="Minari datasets directory (default: $MINARI_DATASETS_PATH, else "
                                          "~/.minari/datasets)")
    sp.add_argument("--author", help="author recorded in the Minari metadata (default: corl-bench)")
    sp.set_defaults(fn=cmd_export)
    sp = sub.add_parser("import", parents=[common], help="read a Minari dataset or a D4RL-style HDF5 file into a "
                        "corl-bench dataset (the cache, or --out)")
    sp.add_argument("source", help="a Minari dataset id or directory (--format minari), or a D4RL-style HDF5 file "
                                   "(--format d4rl)")
    sp.add_argument("--format", choices=["minari", "d4rl"], required=True, help="the source's format")
    sp.add_argument("--task", help="what the data is (default: what the source's metadata says)")
    sp.add_argument("--quality", help="its quality (default: what the source's metadata says)")
    sp.add_argument("--out", help="write this *.hdf5 file instead of the cache's <task>/<quality>.hdf5")
    sp.add_argument("--minari-root", help="Minari datasets directory (default: $MINARI_DATASETS_PATH, else "
                                          "~/.minari/datasets)")
    sp.add_argument("--force", action="store_true", help="replace an existing file")
    sp.add_argument("--allow-nonfinite", action="store_true",
                    help="import data with NaN or infinite values (refused by default); their counts are recorded in "
                         "the dataset's metadata and card")
    sp.set_defaults(fn=cmd_import)
    return p


def _line(exc: BaseException) -> str:
    """An error's message as one line."""
    return " ".join(str(exc).split())


@pipe_safe
def main(argv: list[str] | None = None) -> int:
    from corl_bench.fsutil import describe_os_error

    args = build_parser().parse_args(argv)
    try:
        return int(args.fn(args))
    except KeyError as exc:  # unknown task names (with suggestions)
        print(f"corl-data: {_line(exc)}", file=sys.stderr)
        return 2
    except DatasetError as exc:
        print(f"corl-data: {_line(exc)}", file=sys.stderr)
        return 1
    except ValueError as exc:  # e.g. a source that is not hf://ORG/REPO
        print(f"corl-data: {_line(exc)}", file=sys.stderr)
        return 2
    except ImportError as exc:  # an optional extra that is not installed
        print(f"corl-data: {_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:  # a read-only or full disk, a Hub that cannot be reached
        if isinstance(exc, BrokenPipeError):
            raise  # a reader that closed stdout: pipe_safe ends quietly
        print(f"corl-data: {describe_os_error(exc)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
