"""Moving datasets to and from a Hugging Face Hub dataset repo, checksum-verified.

Repo layout (what `push_datasets` uploads in one commit):
  README.md, manifest.json, <task>/<quality>.md, <task>/<quality>_returns.png   (as `write_cards`)
  <task>/<quality>.hdf5                                                          (the data)
  <task>/<quality>.policy.zip, .policy.json                                      (SAC provenance, if any)
  <task>/<quality>_actors.pt                     (the SAC actors that made the data, as the committed cards)

A download is accepted only if (1) the bytes hash to the manifest's `file_sha256`, (2) the file's
own data checksum verifies, (3) that checksum equals the manifest's `sha256`, and (4) the card's
`corl_bench.sha256`, when the card is there, agrees as well. Every name the remote repo provides
(manifest keys, files, cards) must be a known `task/quality` whose files are `<task>/<quality>.hdf5`
and `.md`, or the whole manifest is refused before anything is downloaded. Files are downloaded
into a staging folder of this pull under the datasets root and renamed into place (under the
dataset's lock) only after these checks, so a bad download never lands under the final name.
Policy files (`.policy.zip`) are pulled as provenance only: SB3 loads them with pickle, so never
load one that came from a pull. The actors file is plain tensors (`torch.load(weights_only=True)`
runs no code); with it a pulled SAC dataset can be re-collected (`corl-collect --sac-actors`).
The endpoint is `endpoint=`, else `$CORL_BENCH_HF_ENDPOINT`,
else huggingface_hub's own (`$HF_ENDPOINT`, default https://huggingface.co).
"""

from __future__ import annotations

import contextlib
import fnmatch
import logging
import os
import re
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from corl_bench.data.cache import QUALITIES, dataset_lock, dataset_path, datasets_dir, list_cached
from corl_bench.data.cards import MANIFEST_FORMAT, MANIFEST_NAME, dataset_key, file_sha256, read_manifest, write_cards
from corl_bench.data.format import DatasetError, read_dataset
from corl_bench.fsutil import install_file, pid_alive

log = logging.getLogger(__name__)

PREFIX = "hf://"
STAGING = ".hub-staging"
#: SAC provenance files beside a dataset, under the same suffix in the cache and in the repo.
POLICY_FILES = (".policy.zip", ".policy.json")
#: Files a pull puts beside a dataset: (name in the repo after `<task>/<quality>`, local suffix after
#: the cache file's stem). The actors file is published by the card writer, under the card's name for it.
SIDECARS = tuple((s, s) for s in POLICY_FILES) + (("_actors.pt", ".actors.pt"),)


def parse_source(source: str) -> tuple[str, str | None]:
    """`hf://org/repo[@revision]` (or `org/repo`) -> (repo_id, revision)."""
    s = source[len(PREFIX):] if source.startswith(PREFIX) else source
    repo, _, rev = s.partition("@")
    repo = repo.strip("/")
    if repo.count("/") != 1 or not all(repo.split("/")):
        raise ValueError(f"a Hub source looks like hf://ORG/REPO[@REVISION], got {source!r}")
    return repo, rev or None


def _endpoint(endpoint: str | None) -> str | None:
    return endpoint or os.environ.get("CORL_BENCH_HF_ENDPOINT") or None


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def push_datasets(repo_id: str, paths: Sequence[str | os.PathLike] | None = None, *,
                  root: str | os.PathLike | None = None, endpoint: str | None = None, token: str | None = None,
                  private: bool = False, commit_message: str | None = None, include_policies: bool = True,
                  extra_files: Sequence[str | os.PathLike] = ()) -> str:
    """Upload datasets (default: every dataset in the cache) with fresh cards and a manifest.

    Each dataset is verified first; a damaged one stops the push. `extra_files` (e.g.
    data_cards/scripted_success.json) are placed at the repo root. Returns the commit URL.
    """
    from huggingface_hub import HfApi

    files = [Path(p) for p in paths] if paths else [p for _t, _q, p in list_cached(root)]
    if not files:
        raise DatasetError(f"no datasets to push under {datasets_dir(root)}")
    api = HfApi(endpoint=_endpoint(endpoint), token=token)
    with tempfile.TemporaryDirectory(prefix="corl-push-") as tmp:
        stage = Path(tmp)
        for extra in extra_files:
            shutil.copyfile(extra, stage / Path(extra).name)
        for f in files:
            meta = read_dataset(f, verify=True).metadata  # refuse to publish a damaged file
            task, quality = dataset_key(meta, f)
            rel = Path(task) / f"{quality}.hdf5"
            _link_or_copy(f, stage / rel)
            if include_policies:
                for suffix in POLICY_FILES:
                    side = f.with_name(f.stem + suffix)
                    if side.exists():
                        _link_or_copy(side, stage / rel.with_name(rel.stem + suffix))
        # cards from the cached files, so the card writer finds each one's actors file beside it
        # and publishes it as <task>/<quality>_actors.pt
        write_cards(files, stage, merge=False)
        api.create_repo(repo_id, repo_type="dataset", private=private, exist_ok=True)
        info = api.upload_folder(repo_id=repo_id, repo_type="dataset", folder_path=str(stage),
                                 commit_message=commit_message or f"corl-bench: {len(files)} datasets")
    return str(getattr(info, "commit_url", info))


def _hub_error(exc: Exception, what: str) -> DatasetError:
    """A Hub failure (missing repo or file, HTTP error) as a one-line `DatasetError`."""
    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return DatasetError(f"cannot download {what} ({type(exc).__name__}: {first[:200]})")


def _hub_errors() -> tuple[type[BaseException], ...]:
    from huggingface_hub.errors import EntryNotFoundError, HfHubHTTPError

    return HfHubHTTPError, EntryNotFoundError


def _download(repo_id: str, filename: str, revision: str | None, endpoint: str | None, token: str | None,
              local_dir: Path, force: bool = False) -> Path:
    from huggingface_hub import hf_hub_download

    try:
        out = Path(hf_hub_download(repo_id, filename, repo_type="dataset", revision=revision, endpoint=endpoint,
                                   token=token, local_dir=str(local_dir), force_download=force))
    except _hub_errors() as exc:
        raise _hub_error(exc, f"{filename} from {repo_id}") from exc
    return _inside(local_dir, out, filename)


def _inside(base: Path, path: Path, name: str) -> Path:
    """`path`, if it is a regular file under `base` (no link, no way out); else `DatasetError`."""
    try:
        inside = path.resolve().is_relative_to(base.resolve())
    except OSError:
        inside = False
    if not inside or path.is_symlink() or not path.is_file():
        raise DatasetError(f"refusing {name!r}: the download is not a plain file inside {base}")
    return path


_HEX64 = re.compile(r"[0-9a-f]{64}")


def _entry_problem(key: Any, entry: Any, tasks: set[str]) -> str | None:
    """Why a manifest entry cannot be used, or None: every name in it comes from the remote repo."""
    if not isinstance(key, str) or key.count("/") != 1:
        return "is not TASK/QUALITY"
    task, quality = key.split("/")
    if task not in tasks:
        return "names no known task"
    if quality not in QUALITIES:
        return f"names no known quality ({', '.join(QUALITIES)})"
    if not isinstance(entry, dict):
        return "is not a table"
    if entry.get("file") != f"{key}.hdf5":
        return f"has file {str(entry.get('file'))[:80]!r}, not {key}.hdf5"
    if entry.get("card", f"{key}.md") != f"{key}.md":
        return f"has card {str(entry.get('card'))[:80]!r}, not {key}.md"
    for field in ("sha256", "file_sha256"):
        if not isinstance(entry.get(field), str) or not _HEX64.fullmatch(entry[field]):
            return f"has no valid {field}"
    return None


def validate_manifest(doc: Any, source: str) -> dict[str, dict[str, Any]]:
    """The manifest's datasets, once every remote-provided name in it (keys, files, cards) has been
    checked to be a known task and quality with files `<task>/<quality>.hdf5|.md`; anything else
    refuses the whole manifest before a dataset file is read, written or deleted."""
    from corl_bench.tasks import list_tasks

    datasets = doc.get("datasets") if isinstance(doc, dict) else None
    if not isinstance(datasets, dict):
        raise DatasetError(f"{source}: refusing its manifest: it has no 'datasets' table")
    tasks = set(list_tasks())
    for key, entry in datasets.items():
        problem = _entry_problem(key, entry, tasks)
        if problem:
            raise DatasetError(f"{source}: refusing its manifest (nothing was downloaded): entry {str(key)[:80]!r} "
                               f"{problem}")
    return datasets


@contextlib.contextmanager
def _staging(root: str | os.PathLike | None) -> Iterator[Path]:
    """A staging folder of this pull under `<root>/.hub-staging/` (removed afterwards), after removing
    those of pulls whose process is gone."""
    base = datasets_dir(root) / STAGING
    base.mkdir(parents=True, exist_ok=True)
    for old in base.iterdir():
        pid = old.name.split("-", 1)[0]
        if old.is_dir() and not old.is_symlink() and pid.isdigit() and not pid_alive(int(pid)):
            shutil.rmtree(old, ignore_errors=True)
    stage = Path(tempfile.mkdtemp(prefix=f"{os.getpid()}-", dir=base))
    try:
        yield stage
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _fetch_manifest(source: str, stage: Path, endpoint: str | None, token: str | None) -> dict[str, dict[str, Any]]:
    repo, rev = parse_source(source)
    path = _download(repo, MANIFEST_NAME, rev, _endpoint(endpoint), token, stage, force=True)
    try:
        doc = read_manifest(path)
    except DatasetError as exc:
        raise DatasetError(f"{source}: {exc}") from exc
    return validate_manifest(doc, source)


def fetch_manifest(source: str, *, root: str | os.PathLike | None = None, endpoint: str | None = None,
                   token: str | None = None) -> dict[str, Any]:
    """The manifest of a Hub repo (downloaded afresh and validated: see `validate_manifest`)."""
    with _staging(root) as stage:
        datasets = _fetch_manifest(source, stage, endpoint, token)
    return {"format": MANIFEST_FORMAT, "datasets": datasets}


def _card_sha(card_path: Path) -> str | None:
    from huggingface_hub import DatasetCard

    try:
        data = DatasetCard.load(card_path).data.to_dict()
    except Exception as exc:  # a card is YAML from the remote repo: any parse failure refuses it
        raise DatasetError(f"{card_path.name}: the card cannot be read ({type(exc).__name__})") from exc
    block = data.get("corl_bench")
    return block.get("sha256") if isinstance(block, dict) else None


def _verify_and_install(staged: Path, entry: dict[str, Any], card: Path | None, target: Path, key: str) -> None:
    """The four checks of the module docstring (and the metadata's task and quality), then an atomic
    rename to `target` under the dataset's lock."""
    name = entry["file"]
    task, quality = key.split("/")
    actual = file_sha256(staged)
    if actual != entry["file_sha256"]:
        raise DatasetError(f"downloaded {name} does not match the manifest: file sha256 {actual[:12]}..., "
                           f"manifest {entry['file_sha256'][:12]}... (damaged or truncated download)")
    ds = read_dataset(staged, verify=True, task=task, quality=quality)
    if ds.metadata.get("sha256") != entry["sha256"]:
        raise DatasetError(f"{name}: data sha256 {str(ds.metadata.get('sha256'))[:12]}... differs from the "
                           f"manifest's {entry['sha256'][:12]}...")
    if card is not None and card.exists():
        c = _card_sha(card)
        if c is not None and c != entry["sha256"]:
            raise DatasetError(f"{name}: the card says sha256 {str(c)[:12]}..., the manifest {entry['sha256'][:12]}...")
    install_file(staged, target)


def pull_dataset(source: str, task: str, quality: str = "expert", *, root: str | os.PathLike | None = None,
                 endpoint: str | None = None, token: str | None = None, force: bool = False) -> Path:
    """Download one dataset from `hf://org/repo` into the cache (verified) and return its path.

    A cached file whose data sha256 already equals the manifest's is kept (no download). The
    files published beside it (`SIDECARS`) are copied too; the policy zips as provenance only:
    never load them.
    """
    from corl_bench.tasks import get_task

    name = get_task(task).name
    target = dataset_path(name, quality, root)
    repo, rev = parse_source(source)
    ep = _endpoint(endpoint)
    with _staging(root) as stage:
        manifest = _fetch_manifest(source, stage, endpoint, token)
        key = f"{name}/{quality}"
        if key not in manifest:
            have = ", ".join(sorted(manifest)) or "nothing"
            raise DatasetError(f"{source} has no {key} dataset; it has: {have}")
        entry = manifest[key]
        if target.exists() and not force:
            try:
                if read_dataset(target, verify=True, task=name, quality=quality).metadata.get("sha256") == \
                        entry["sha256"]:
                    return target
            except DatasetError:
                pass
        card = None
        try:
            card = _download(repo, f"{key}.md", rev, ep, token, stage, force=True)
        except DatasetError as exc:  # the card is an extra check; the manifest is the authority
            log.info("no card for %s in %s (%s)", key, source, exc)
        staged = _download(repo, f"{key}.hdf5", rev, ep, token, stage, force=True)
        with dataset_lock(target, "pulling"):
            _verify_and_install(staged, entry, card, target, key)
            for remote, local in SIDECARS:  # provenance, when published
                try:
                    side = _download(repo, f"{key}{remote}", rev, ep, token, stage, force=True)
                except DatasetError:  # optional files
                    continue
                install_file(side, target.with_name(target.stem + local))
    return target


def pull_all(source: str, *, root: str | os.PathLike | None = None, patterns: Sequence[str] = ("*",),
             endpoint: str | None = None, token: str | None = None) -> list[Path]:
    """Download every dataset of a repo whose `task/quality` matches one of `patterns` (fnmatch),
    with one `snapshot_download(allow_patterns=...)`, each verified as in `pull_dataset`."""
    from huggingface_hub import snapshot_download

    repo, rev = parse_source(source)
    out = []
    with _staging(root) as stage:
        manifest = _fetch_manifest(source, stage, endpoint, token)
        keys = sorted(k for k in manifest if any(fnmatch.fnmatch(k, p) for p in patterns))
        if not keys:
            raise DatasetError(f"{source} has no dataset matching {list(patterns)}; it has: "
                               f"{', '.join(sorted(manifest)) or 'nothing'}")
        allow = [f"{k}{ext}" for k in keys for ext in (".hdf5", ".md", *(r for r, _ in SIDECARS))]
        try:
            snapshot_download(repo, repo_type="dataset", revision=rev, endpoint=_endpoint(endpoint), token=token,
                              local_dir=str(stage), allow_patterns=allow, force_download=True)
        except _hub_errors() as exc:
            raise _hub_error(exc, f"{repo}") from exc
        for k in keys:
            task, quality = k.split("/")
            target = dataset_path(task, quality, root)
            staged = _inside(stage, stage / f"{k}.hdf5", f"{k}.hdf5")
            with dataset_lock(target, "pulling"):
                _verify_and_install(staged, manifest[k], stage / f"{k}.md", target, k)
                for remote, local in SIDECARS:
                    if (stage / f"{k}{remote}").exists():
                        side = _inside(stage, stage / f"{k}{remote}", f"{k}{remote}")
                        install_file(side, target.with_name(target.stem + local))
            out.append(target)
    return out
