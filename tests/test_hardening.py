"""Hostile and faulty input: Hub manifests naming paths outside the cache, mixed-seed resumes, an
existing dataset of other settings, two collectors at once, tampered metadata, header damage, a
full or read-only disk, temporaries left by killed runs, and the small messages."""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from corl_bench.collect import collect_dataset
from corl_bench.collect import collector as collector_mod
from corl_bench.collect.cli import main as collect_main
from corl_bench.collect.collector import CollectionError, SettingsMismatchError
from corl_bench.data.format import (
    METADATA_CHECKSUM_ATTR,
    DatasetError,
    _canonical_arrays,
    data_checksum,
    metadata_checksum,
    read_dataset,
    read_metadata,
    rebuild_hint,
    write_dataset,
)
from corl_bench.data.loaders import load_dataset
from corl_bench.data_cli import main as data_main
from corl_bench.envs import episode_seed
from corl_bench.fsutil import remove_stale_temporaries
from tests.conftest import make_synthetic
from tests.test_data_cli import FakeHub


def _seeds(path) -> list[int]:
    return read_dataset(path).episode_index["seed"].tolist()


def _one_line(err: str) -> bool:
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith(("INFO ", "WARNING "))]
    return len(lines) == 1 and "Traceback" not in err


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.fixture(scope="module")
def small_root(tmp_path_factory):
    r = tmp_path_factory.mktemp("hardening")
    collect_dataset("reach-v3", "expert", episodes=2, root=r, progress=False)
    return r


# --------------------------------------------------------------------------- 1: hostile manifests
def _hostile(entry: dict, victim: Path) -> dict[str, object]:
    """Manifest bodies (or raw bytes) that must be refused whole."""
    def one(key: str, **change) -> dict:
        return {"format": "corl-bench-manifest", "version": 1, "datasets": {key: dict(entry, **change)}}

    return {
        "absolute file": one("reach-v3/expert", file=str(victim)),
        "file escaping the staging folder": one("reach-v3/expert", file="../../../victim"),
        "file escaping by two": one("reach-v3/expert", file="../../victim"),
        "key escaping the root": one("../expert", file="../expert.hdf5", card="../expert.md"),
        "key with an absolute task": one(f"{victim.parent}/expert", file=f"{victim.parent}/expert.hdf5"),
        "unknown task": one("nope-v3/expert", file="nope-v3/expert.hdf5", card="nope-v3/expert.md"),
        "unknown quality": one("reach-v3/weird", file="reach-v3/weird.hdf5", card="reach-v3/weird.md"),
        "card escaping": one("reach-v3/expert", card="../../../victim"),
        "file of another dataset": one("reach-v3/expert", file="push-v3/expert.hdf5"),
        "bad checksum field": one("reach-v3/expert", sha256="../../victim"),
        "datasets not a table": {"format": "corl-bench-manifest", "datasets": ["reach-v3/expert"]},
        "not a manifest": {"datasets": {}},
        "not JSON": b"{not json",
    }


def test_hostile_manifests_are_refused_before_anything_is_touched(small_root, tmp_path, capsys):
    victim = tmp_path / "victim"
    with FakeHub() as hub:
        assert data_main(["push", "org/h", "--root", str(small_root), "--endpoint", hub.url, "--token", "t",
                          "--cards", str(tmp_path / "none")]) == 0
        entry = json.loads(hub.repos["org/h"]["manifest.json"])["datasets"]["reach-v3/expert"]
        for what, body in _hostile(entry, victim).items():
            victim.write_text("precious")
            dest = tmp_path / "dest"
            dest.mkdir(exist_ok=True)
            before = sorted(p.name for p in tmp_path.iterdir())
            hub.tamper["manifest.json"] = body if isinstance(body, bytes) else json.dumps(body).encode()
            for how in (["--all"], ["--pattern", "*"], ["--env", "reach-v3"]):
                hub.requests.clear()
                capsys.readouterr()
                rc = data_main(["pull", "hf://org/h", "--root", str(dest), "--endpoint", hub.url, *how])
                err = capsys.readouterr().err
                assert rc == 1, (what, how, err)
                assert victim.read_text() == "precious", what
                assert any(m in err for m in ("refusing its manifest", "not a readable manifest",
                                              "not a corl-bench manifest")), (what, err)
                assert _one_line(err), (what, how, err)
                fetched = [p for _m, p in hub.requests if "/resolve/" in p]
                assert all(p.endswith("/manifest.json") for p in fetched), (what, fetched)
                assert not list(dest.rglob("*.hdf5")), what
                assert sorted(p.name for p in tmp_path.iterdir()) == before, what
        # the intact manifest still works, and the staging folder is cleaned
        hub.tamper.clear()
        assert data_main(["pull", "hf://org/h", "--all", "--root", str(tmp_path / "ok"), "--endpoint", hub.url]) == 0
        assert (tmp_path / "ok" / "reach-v3" / "expert.hdf5").exists()
        assert not [p for p in (tmp_path / "ok" / ".hub-staging").iterdir()]


def test_pull_of_a_file_whose_metadata_names_another_task(small_root, tmp_path, capsys):
    """A repo that serves push-v3 data under reach-v3/expert (consistent checksums) is refused."""
    src = tmp_path / "src"
    shutil.copytree(small_root, src)
    f = src / "reach-v3" / "expert.hdf5"
    _rewrite_metadata(f, task="push-v3")
    from corl_bench.data.cards import write_cards

    with FakeHub() as hub:
        # `corl-data push` places files by their metadata: publish by hand under the reach-v3 name
        cards = tmp_path / "cards"
        write_cards([f], cards)
        hub.repos["org/x"] = {"manifest.json": (cards / "manifest.json").read_bytes().replace(b"push-v3", b"reach-v3"),
                              "reach-v3/expert.hdf5": f.read_bytes()}
        hub.commits["org/x"] = "1" * 40
        rc = data_main(["pull", "hf://org/x", "--env", "reach-v3", "--root", str(tmp_path / "d"),
                        "--endpoint", hub.url])
        err = capsys.readouterr().err
        assert rc == 1 and "holds push-v3/expert, not reach-v3/expert" in err and _one_line(err)
        assert not (tmp_path / "d" / "reach-v3" / "expert.hdf5").exists()


def test_pull_into_a_read_only_root_is_one_line(small_root, tmp_path, capsys, monkeypatch):
    dest = tmp_path / "ro"
    real_mkdir = Path.mkdir

    def ro_mkdir(self, *a, **k):
        if str(self).startswith(str(dest)):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
        return real_mkdir(self, *a, **k)

    with FakeHub() as hub:
        assert data_main(["push", "org/h", "--root", str(small_root), "--endpoint", hub.url, "--token", "t",
                          "--cards", str(tmp_path / "none")]) == 0
        monkeypatch.setattr(Path, "mkdir", ro_mkdir)
        capsys.readouterr()
        rc = data_main(["pull", "hf://org/h", "--all", "--root", str(dest), "--endpoint", hub.url])
    err = capsys.readouterr().err
    assert rc == 1 and "Read-only file system" in err and str(dest) in err and _one_line(err)


# --------------------------------------------------------------------------- 2, 7: mixed seeds, full disk
def _full_disk_on_final_write(monkeypatch):
    real = h5py.File

    def full(name, mode="r", *a, **k):
        if mode == "w":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(name, mode, *a, **k)

    monkeypatch.setattr(h5py, "File", full)


def test_full_disk_on_the_final_write_keeps_the_old_file_and_the_chunks(tmp_path, monkeypatch, capsys, caplog):
    root = tmp_path / "d"
    target = collect_dataset("reach-v3", "expert", episodes=2, root=root, progress=False)
    old = target.read_bytes()
    with monkeypatch.context() as m:
        _full_disk_on_final_write(m)
        rc = collect_main(["--env", "reach-v3", "--episodes", "3", "--chunk-size", "1", "--seed", "1", "--force",
                           "--out", str(root), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and _one_line(err), err
    assert f"{target}: No space left on device" in err and "the 3 saved chunks" in err and "is untouched" in err
    assert target.read_bytes() == old
    assert len(list((target.parent / ".partial-expert").glob("chunk-*.npz"))) == 3
    assert not list(target.parent.glob(".*.tmp"))
    # the same command again resumes the saved chunks (--force does not drop work of the same settings)
    with caplog.at_level(logging.INFO):
        rc = collect_main(["--env", "reach-v3", "--episodes", "3", "--chunk-size", "1", "--seed", "1", "--force",
                           "--out", str(root), "--no-progress"])
    assert rc == 0
    assert "resuming reach-v3/expert: 3 of 3" in caplog.text
    assert _seeds(target) == [episode_seed(1, k) for k in range(3)]


def test_full_disk_during_a_chunk_write(tmp_path, monkeypatch, capsys, caplog):
    root = tmp_path / "d"
    real, calls = np.savez, []

    def savez(*a, **k):
        calls.append(1)
        if len(calls) > 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(*a, **k)

    cmd = ["--env", "reach-v3", "--episodes", "4", "--chunk-size", "1", "--out", str(root), "--no-progress"]
    with monkeypatch.context() as m:
        m.setattr(np, "savez", savez)
        rc = collect_main(cmd)
    err = capsys.readouterr().err
    partial = root / "reach-v3" / ".partial-expert"
    assert rc == 1 and _one_line(err), err
    assert "chunk-0000002-0000003.npz: No space left on device" in err and "the 2 saved chunks" in err
    assert sorted(p.name for p in partial.iterdir()) == ["chunk-0000000-0000001.npz", "chunk-0000001-0000002.npz",
                                                         "config.json"]
    with caplog.at_level(logging.INFO):
        assert collect_main(cmd) == 0
    assert "resuming reach-v3/expert: 2 of 4" in caplog.text
    assert _seeds(root / "reach-v3" / "expert.hdf5") == [episode_seed(0, k) for k in range(4)]


def test_read_only_cache_is_one_line_and_an_existing_dataset_is_still_served(tmp_path, monkeypatch, capsys):
    root = tmp_path / "ro"
    target = collect_dataset("reach-v3", "expert", episodes=1, root=root, progress=False)
    real_mkdir, real_open = Path.mkdir, os.open

    def ro_mkdir(self, *a, **k):
        if str(self).startswith(str(root)):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
        return real_mkdir(self, *a, **k)

    def ro_open(path, flags, *a, **k):
        if str(path).startswith(str(root)) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real_open(path, flags, *a, **k)

    monkeypatch.setattr(Path, "mkdir", ro_mkdir)
    monkeypatch.setattr(os, "open", ro_open)
    assert collect_main(["--env", "reach-v3", "--episodes", "1", "--out", str(root), "--no-progress"]) == 0
    assert f"kept {target}" in capsys.readouterr().out
    rc = collect_main(["--env", "push-v3", "--episodes", "1", "--out", str(root), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and "Read-only file system" in err and str(root / "push-v3") in err and _one_line(err), err


def _partial_of(root: Path, seed: int, monkeypatch, episodes: int = 3) -> Path:
    """A partial collection with every chunk saved, left by a failed final write."""
    with monkeypatch.context() as m:
        _full_disk_on_final_write(m)
        with pytest.raises(CollectionError, match="No space left on device"):
            collect_dataset("reach-v3", "expert", episodes=episodes, chunk_size=1, seed=seed, root=root,
                            progress=False)
    return root / "reach-v3" / ".partial-expert"


def test_a_resume_never_mixes_two_seeds(tmp_path, monkeypatch, caplog):
    seed0 = _partial_of(tmp_path / "s0", 0, monkeypatch)
    ref = collect_dataset("reach-v3", "expert", episodes=3, chunk_size=3, seed=1, root=tmp_path / "ref",
                          progress=False)
    # (a) the other writer's chunks in our partial dir (what a race between two writers left)
    root = tmp_path / "race"
    partial = _partial_of(root, 1, monkeypatch)
    for c in seed0.glob("chunk-*.npz"):
        shutil.copy(c, partial / c.name)
    with caplog.at_level(logging.WARNING):
        p = collect_dataset("reach-v3", "expert", episodes=3, chunk_size=1, seed=1, root=root, progress=False)
    assert caplog.text.count("other settings") == 3
    assert _seeds(p) == [episode_seed(1, k) for k in range(3)]
    a, b = read_dataset(p), read_dataset(ref)
    np.testing.assert_array_equal(a.observations, b.observations)
    # (b) a partial dir without its settings file: its chunks are not reused blindly
    caplog.clear()
    root = tmp_path / "nocfg"
    (root / "reach-v3").mkdir(parents=True)
    shutil.copytree(seed0, root / "reach-v3" / ".partial-expert")
    (root / "reach-v3" / ".partial-expert" / "config.json").unlink()
    with caplog.at_level(logging.WARNING):
        p = collect_dataset("reach-v3", "expert", episodes=3, chunk_size=1, seed=1, root=root, progress=False)
    assert "no readable config.json" in caplog.text and "discarding them" in caplog.text
    assert _seeds(p) == [episode_seed(1, k) for k in range(3)]
    # (c) on assembly every chunk is checked again: a chunk of seed 0 written during a seed-1 run
    real = collector_mod.rollout_chunk
    monkeypatch.setattr(collector_mod, "rollout_chunk",
                        lambda env, pol, seed, eps, cb=None: real(env, pol, 0, eps, cb))
    with pytest.raises(CollectionError, match="seeds are not those of seed 1"):
        collect_dataset("reach-v3", "expert", episodes=2, chunk_size=1, seed=1, root=tmp_path / "c", progress=False)
    assert not (tmp_path / "c" / "reach-v3" / "expert.hdf5").exists()


# --------------------------------------------------------------------------- 3: other settings
def test_an_existing_dataset_of_other_settings_is_named_not_returned(tmp_path, capsys, caplog):
    root = tmp_path / "d"
    target = collect_dataset("reach-v3", "expert", episodes=1, root=root, progress=False)
    data = target.read_bytes()
    base = ["--env", "reach-v3", "--out", str(root), "--no-progress"]
    rc = collect_main(base + ["--episodes", "1", "--seed", "1"])
    err = capsys.readouterr().err
    assert rc == 1 and "seed 0 (asked 1)" in err and "--force" in err and str(target) in err
    rc = collect_main(base + ["--episodes", "2"])
    assert rc == 1 and "episodes 1 (asked 2)" in capsys.readouterr().err
    assert target.read_bytes() == data
    assert collect_main(base + ["--episodes", "1"]) == 0
    assert f"kept {target}" in capsys.readouterr().out
    # the API refuses it by default, as the CLI does (Hardening III), and keeps it with a warning on request
    with pytest.raises(SettingsMismatchError, match="seed 0"):
        collect_dataset("reach-v3", "expert", episodes=1, seed=2, root=root, progress=False)
    with caplog.at_level(logging.WARNING):
        assert collect_dataset("reach-v3", "expert", episodes=1, seed=2, root=root, progress=False,
                               mismatch="warn") == target
    assert "seed 0 (asked 2)" in caplog.text
    with pytest.raises(SettingsMismatchError, match="policy"):  # refused before any SAC training
        collect_dataset("reach-v3", "expert", episodes=1, policy="sac", sac_steps=10, root=root, progress=False,
                        mismatch="error")
    # a file written before settings were recorded is compared by its seed, episodes and policy
    ds = read_dataset(target)
    ds.metadata.pop("settings")
    write_dataset(ds, target)
    rc = collect_main(base + ["--episodes", "1", "--seed", "1"])
    assert rc == 1 and "seed 0 (asked 1)" in capsys.readouterr().err
    assert collect_main(base + ["--episodes", "1", "--seed", "1", "--force"]) == 0
    assert f"wrote {target}" in capsys.readouterr().out
    assert _seeds(target) == [episode_seed(1, 0)]


# --------------------------------------------------------------------------- 4: two collectors
def test_two_concurrent_collectors_of_one_dataset(tmp_path, capsys):
    root = tmp_path / "d"
    args = ["--env", "reach-v3", "--episodes", "8", "--chunk-size", "1", "--out", str(root), "--no-progress"]
    partial = root / "reach-v3" / ".partial-expert"
    first = subprocess.Popen([sys.executable, "-m", "corl_bench.collect.cli", *args], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 240
        while time.time() < deadline and not list(partial.glob("chunk-*.npz")):
            assert first.poll() is None, first.communicate()
            time.sleep(0.02)
        rc = collect_main(args)
        err = capsys.readouterr().err
        assert rc == 1 and "another process is already collecting" in err and _one_line(err), err
        with pytest.raises(DatasetError, match="another process"):
            collect_dataset("reach-v3", "expert", episodes=8, chunk_size=1, seed=1, root=root, progress=False,
                            force=True)
        out, err = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.send_signal(signal.SIGKILL)
            first.wait()
    assert first.returncode == 0, err
    target = root / "reach-v3" / "expert.hdf5"
    assert _seeds(target) == [episode_seed(0, k) for k in range(8)]
    assert collect_main(args) == 0 and f"kept {target}" in capsys.readouterr().out


# --------------------------------------------------------------------------- 5: metadata under a checksum
def _rewrite_metadata(path: Path, keep_checksum: bool = False, drop_checksum: bool = False, **changes) -> None:
    with h5py.File(path, "a") as f:
        meta = json.loads(f.attrs["metadata"])
        meta.update(changes)
        text = json.dumps(meta)
        f.attrs["metadata"] = text
        if drop_checksum:
            if METADATA_CHECKSUM_ATTR in f.attrs:
                del f.attrs[METADATA_CHECKSUM_ATTR]
        elif not keep_checksum:
            f.attrs[METADATA_CHECKSUM_ATTR] = metadata_checksum(text)


def test_data_checksum_is_the_one_cards_record():
    """The arrays' sha256 did not change when the metadata got its own checksum."""
    arrays, episodes = _canonical_arrays(make_synthetic())
    assert data_checksum(arrays, episodes) == "b785e5ba84bdad376c37eafbca8a531a1ba57879562ced7f863a9a9d35245cef"


def test_tampered_metadata_is_refused(small_root, tmp_path, capsys):
    root = tmp_path / "d"
    shutil.copytree(small_root, root)
    f = root / "reach-v3" / "expert.hdf5"
    good = f.read_bytes()
    assert read_dataset(f).metadata_checksummed
    # a rewritten metadata block with a zeroed sha256 (its checksum left stale)
    _rewrite_metadata(f, keep_checksum=True, sha256="0" * 64)
    with pytest.raises(DatasetError, match="metadata fails its checksum"):
        read_dataset(f)
    with pytest.raises(DatasetError, match="metadata fails its checksum"):
        read_metadata(f)
    assert data_main(["verify", str(f)]) == 1
    assert "FAIL" in capsys.readouterr().err
    # the same with the checksum recomputed: the metadata must still name the data's sha256
    _rewrite_metadata(f, sha256="0" * 64)
    with pytest.raises(DatasetError, match="metadata names data sha256 000000000000"):
        read_dataset(f)
    # consistent metadata that says push-v3: load_dataset("reach-v3") refuses it, corl-collect rebuilds it
    f.write_bytes(good)
    _rewrite_metadata(f, task="push-v3")
    read_dataset(f)  # a valid file, just not reach-v3's
    with pytest.raises(DatasetError, match="holds push-v3/expert, not reach-v3/expert"):
        load_dataset("reach-v3", root=root)
    with pytest.raises(DatasetError, match="holds push-v3"):
        load_dataset("reach-v3", path=f)
    collect_dataset("reach-v3", "expert", episodes=2, root=root, progress=False)
    assert read_metadata(f)["task"] == "reach-v3"
    # counts and dims are checked against the data
    f.write_bytes(good)
    _rewrite_metadata(f, obs_dim=7)
    with pytest.raises(DatasetError, match="obs_dim 7, the data has 39"):
        read_dataset(f)
    # a file from before metadata checksums: loads (noted by verify), but its sha256 must still agree
    f.write_bytes(good)
    with h5py.File(f, "a") as h:
        del h.attrs[METADATA_CHECKSUM_ATTR]
    assert not read_dataset(f).metadata_checksummed
    assert data_main(["verify", str(f)]) == 0
    assert "older corl-bench" in capsys.readouterr().out
    _rewrite_metadata(f, drop_checksum=True, sha256="0" * 64)
    with pytest.raises(DatasetError, match="metadata names data sha256"):
        read_dataset(f)


# --------------------------------------------------------------------------- 6: header damage
def _raw_read(path: Path) -> None:
    """What read_dataset asks h5py, without its error handling."""
    with h5py.File(path, "r") as f:
        if "metadata" in f.attrs:
            json.loads(f.attrs["metadata"])
        f.attrs.get("format"), f.attrs.get("format_version"), f.attrs.get("sha256")
        for k in ("observations", "actions", "rewards", "terminals", "timeouts"):
            f[k][()]
        if "infos" in f:
            [f["infos"][k][()] for k in f["infos"]]
        [f["episodes"][k][()] for k in f["episodes"]]


def test_header_damage_is_reported_not_raised(tmp_path, capsys):
    p = tmp_path / "push-v3" / "expert.hdf5"
    ds0 = make_synthetic(lengths=(50, 50))
    write_dataset(ds0, p)
    raw = p.read_bytes()
    with h5py.File(p, "r") as f:
        data_start = min(f[k].id.get_offset() for k in ("observations", "actions", "rewards"))
    bad = tmp_path / "bad.hdf5"
    kinds = {"accepted": 0, "refused": 0}
    for off in range(0, data_start, 3):
        b = bytearray(raw)
        b[off] ^= 0x10
        bad.write_bytes(bytes(b))
        try:
            ds = read_dataset(bad)
        except DatasetError:
            kinds["refused"] += 1
            continue
        kinds["accepted"] += 1
        np.testing.assert_array_equal(ds.observations, ds0.observations)
        assert ds.metadata["task"] == "push-v3"
    assert kinds["refused"] > 0
    # one that h5py reports as a RuntimeError: corl-data verify says FAIL, corl-collect rebuilds
    target = tmp_path / "d" / "reach-v3" / "expert.hdf5"
    collect_dataset("reach-v3", "expert", episodes=1, root=tmp_path / "d", progress=False)
    good = target.read_bytes()
    damaged = None
    for off in range(0, min(len(good), 8192)):
        for mask in (0x01, 0x10, 0x80):
            b = bytearray(good)
            b[off] ^= mask
            target.write_bytes(bytes(b))
            try:
                _raw_read(target)
            except RuntimeError:
                damaged = bytes(b)
                break
            except Exception:
                continue
        if damaged:
            break
    assert damaged is not None
    with pytest.raises(DatasetError, match="corrupted or truncated"):
        read_dataset(target)
    assert data_main(["verify", str(target)]) == 1
    err = capsys.readouterr().err
    assert "FAIL" in err and "Traceback" not in err
    p2 = collect_dataset("reach-v3", "expert", episodes=1, root=tmp_path / "d", progress=False)
    assert read_dataset(p2).num_episodes == 1


# --------------------------------------------------------------------------- 8: stale temporaries
def test_stale_temporaries_are_removed_on_the_next_run(tmp_path):
    root = tmp_path / "d"
    d = root / "reach-v3"
    partial = d / ".partial-expert"
    partial.mkdir(parents=True)
    dead = _dead_pid()
    stale = [d / f".expert.hdf5.{dead}.tmp", d / f".expert.hdf5.{dead}.0badcafe.tmp",
             partial / f".chunk-0000000-0000001.npz.{dead}.tmp", partial / ".config.json.tmp"]
    for s in stale:
        s.write_bytes(b"x" * 1000)
    other = d / f".random.hdf5.{os.getpid()}.12345678.tmp"  # another dataset, a live writer: not ours
    other.write_bytes(b"y")
    collect_dataset("reach-v3", "expert", episodes=1, root=root, progress=False)
    assert not any(s.exists() for s in stale) and other.exists()
    # without the lock only temporaries of dead processes go
    live = d / f".random.hdf5.{os.getpid()}.abcdef12.tmp"
    live.write_bytes(b"z")
    gone = d / f".random.hdf5.{dead}.abcdef12.tmp"
    gone.write_bytes(b"z")
    assert remove_stale_temporaries(d) == [gone]
    assert live.exists() and other.exists()


def test_stale_hub_staging_of_a_dead_pull_is_removed(small_root, tmp_path):
    dest = tmp_path / "dest"
    stale = dest / ".hub-staging" / f"{_dead_pid()}-abc" / "reach-v3"
    stale.mkdir(parents=True)
    (stale / "expert.hdf5").write_bytes(b"half a download")
    with FakeHub() as hub:
        assert data_main(["push", "org/h", "--root", str(small_root), "--endpoint", hub.url, "--token", "t",
                          "--cards", str(tmp_path / "none")]) == 0
        assert data_main(["pull", "hf://org/h", "--env", "reach-v3", "--root", str(dest), "--endpoint", hub.url]) == 0
    assert list((dest / ".hub-staging").iterdir()) == []


# --------------------------------------------------------------------------- 10: small messages
def test_rebuild_hint_outside_the_cache_layout(tmp_path, isolated_cache):
    meta = {"task": "push-v3", "quality": "expert", "episodes": 3, "seed": 0}
    assert rebuild_hint(meta, isolated_cache / "datasets" / "push-v3" / "expert.hdf5") == \
        "corl-collect --env push-v3 --quality expert --episodes 3 --seed 0 --force"
    assert rebuild_hint(meta, tmp_path / "root" / "push-v3" / "expert.hdf5") == \
        f"corl-collect --env push-v3 --quality expert --episodes 3 --seed 0 --out {tmp_path / 'root'} --force"
    assert rebuild_hint(meta, tmp_path / "d.hdf5").endswith(f"--out {tmp_path / 'd.hdf5'} --force")
    hint = rebuild_hint(None, tmp_path / "d.hdf5")  # nothing tells the task: say so, do not guess 'tmp'
    assert hint == f"corl-collect --env TASK --quality QUALITY --out {tmp_path / 'd.hdf5'} --force"
    assert rebuild_hint({"task": "rm -rf ~", "quality": "expert"}, None).startswith("corl-collect --env TASK ")
    p = tmp_path / "elsewhere.hdf5"
    write_dataset(make_synthetic(), p)
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2:] = b"\0" * (len(raw) - len(raw) // 2)
    p.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match=f"--out {p}"):
        read_dataset(p)


def test_pickle_importer_message_names_the_real_option(tmp_path):
    from corl_bench.data.importers import import_cod_pickle

    with pytest.raises(PermissionError) as err:
        import_cod_pickle(tmp_path / "x.pkl")
    assert "--trusted" not in str(err.value) and "trusted=True" in str(err.value)


def test_cards_refuse_metadata_that_names_no_known_task(small_root, tmp_path, capsys):
    """A card's path comes from the file's metadata: '../..' there must not write outside --out."""
    f = tmp_path / "src" / "reach-v3" / "expert.hdf5"
    f.parent.mkdir(parents=True)
    shutil.copy(small_root / "reach-v3" / "expert.hdf5", f)
    _rewrite_metadata(f, task="../../escaped")
    rc = data_main(["card", str(f), "--out", str(tmp_path / "cards")])
    err = capsys.readouterr().err
    assert rc == 1 and "names task '../../escaped'" in err and _one_line(err)
    assert not list(tmp_path.rglob("*escaped*"))


def test_checkpoints_and_run_files_are_fsynced_before_their_rename(tmp_path, monkeypatch):
    """Resume depends on the checkpoint surviving a crash, not only a kill: its bytes (and the run
    files') reach the disk before the rename makes them the current version."""
    import os as _os

    from corl_bench import results as res
    from corl_bench.harness.checkpoint import load_checkpoint, save_checkpoint

    events = []
    real_fsync, real_replace = _os.fsync, _os.replace
    monkeypatch.setattr(_os, "fsync", lambda fd: (events.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(_os, "replace", lambda a, b: (events.append("replace"), real_replace(a, b))[1])
    path = save_checkpoint(tmp_path / "ck" / "latest.pt", {"step": 3})
    assert load_checkpoint(path) == {"step": 3}
    assert events[:2] == ["fsync", "replace"]
    events.clear()
    res.write_summary(tmp_path / "run", {"wall_time_s": 1.0})
    assert events[:2] == ["fsync", "replace"]
    assert not [p for p in tmp_path.rglob("*.tmp*")]  # no temporaries left


def test_install_file_moves_and_falls_back_to_a_copy_across_filesystems(tmp_path, monkeypatch):
    from corl_bench import fsutil

    src, dst = tmp_path / "staged.bin", tmp_path / "d" / "final.bin"
    src.write_bytes(b"abc")
    fsutil.install_file(src, dst)
    assert dst.read_bytes() == b"abc" and not src.exists()
    src.write_bytes(b"second")
    real_replace = os.replace

    def cross_device(a, b):
        if Path(a) == src:
            raise OSError(errno.EXDEV, "Invalid cross-device link")
        return real_replace(a, b)

    monkeypatch.setattr(fsutil.os, "replace", cross_device)
    fsutil.install_file(src, dst)
    assert dst.read_bytes() == b"second" and not src.exists()
    assert [p.name for p in dst.parent.iterdir()] == ["final.bin"]  # no temporary left behind


@pytest.mark.parametrize(("argv", "hint"), [
    (["corl-collect", "--env", "push-wall-v3", "--qualty", "expert"], "Did you mean --quality?"),
    (["corl-collect", "--env", "push-wall-v3", "--quality", "exprt"], "Did you mean: expert?"),
    (["corl-data", "cards"], "Did you mean: card?"),
    (["corl-data", "reproduce", "hammer-v3", "expert", "--kep", "x"], "Did you mean --keep?"),  # a sub-command's
    (["corl-report", "results", "--normalise-returns"], "Did you mean --normalize-returns?"),
])
def test_a_mistyped_option_or_choice_is_one_line_with_the_closest_match(argv, hint, capsys):
    from corl_bench.collect.cli import main as collect
    from corl_bench.data_cli import main as data
    from corl_bench.results.cli import main as report

    main = {"corl-collect": collect, "corl-data": data, "corl-report": report}[argv[0]]
    with pytest.raises(SystemExit) as exc:
        main(argv[1:])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"{argv[0]}") and err.endswith(hint), err

