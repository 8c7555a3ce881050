"""corl-data: list, info, verify (a flipped byte fails), cards (front matter = the data), and Hub
push/pull through a loopback HTTP server that answers like the Hub (no network)."""

from __future__ import annotations

import base64
import hashlib
import json
import re
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import unquote, urlparse

import h5py
import numpy as np
import pytest
import yaml

from corl_bench.collect import collect_dataset
from corl_bench.data.format import DatasetError, read_dataset, read_metadata
from corl_bench.data.loaders import load_dataset
from corl_bench.data_cli import main as data_main


class FakeHub:
    """A loopback stand-in for the Hub's dataset-repo endpoints (create, preupload, commit,
    repo info, tree, resolve), storing files in memory."""

    def __init__(self):
        self.repos: dict[str, dict[str, bytes]] = {}
        self.commits: dict[str, str] = {}
        self.requests: list[tuple[str, str]] = []
        self.tamper: dict[str, bytes] = {}  # path -> bytes served instead (a corrupted mirror)
        hub = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *a):
                pass

            def _send(self, code, body=b"", headers=None, ctype="application/json"):
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                for k, v in (headers or {}).items():
                    self.send_header(k, v)
                self.end_headers()
                if self.command != "HEAD":
                    self.wfile.write(body)

            def _json(self, obj, code=200):
                self._send(code, json.dumps(obj).encode())

            def _body(self):
                n = int(self.headers.get("Content-Length") or 0)
                return self.rfile.read(n) if n else b""

            def do_POST(self):
                path = urlparse(self.path).path
                hub.requests.append(("POST", path))
                body = self._body()
                if path == "/api/repos/create":
                    d = json.loads(body)
                    rid = f"{d.get('organization') or 'user'}/{d['name']}" if "/" not in d["name"] else d["name"]
                    hub.repos.setdefault(rid, {})
                    hub.commits.setdefault(rid, "0" * 40)
                    return self._json({"url": f"{hub.url}/datasets/{rid}"})
                if path == "/api/validate-yaml":
                    return self._json({})
                m = re.fullmatch(r"/api/datasets/([^/]+/[^/]+)/(preupload|commit)/(.+)", path)
                if not m or m.group(1) not in hub.repos:
                    return self._json({"error": "Repository not found"}, 404)
                rid, op = m.group(1), m.group(2)
                if op == "preupload":
                    files = json.loads(body)["files"]
                    return self._json({"files": [{"path": f["path"], "uploadMode": "regular", "shouldIgnore": False}
                                                 for f in files]})
                for line in body.splitlines():
                    item = json.loads(line)
                    if item["key"] == "file":
                        hub.repos[rid][item["value"]["path"]] = base64.b64decode(item["value"]["content"])
                    elif item["key"] == "deletedFile":
                        hub.repos[rid].pop(item["value"]["path"], None)
                oid = hashlib.sha1(json.dumps(sorted((k, hashlib.sha1(v).hexdigest()) for k, v in
                                                     hub.repos[rid].items())).encode()).hexdigest()
                hub.commits[rid] = oid
                return self._json({"commitUrl": f"{hub.url}/datasets/{rid}/commit/{oid}", "commitOid": oid})

            def _file(self, rid, fpath):
                data = hub.tamper.get(fpath, hub.repos[rid].get(fpath))
                return data

            def do_HEAD(self):
                self.do_GET()

            def do_GET(self):
                path = unquote(urlparse(self.path).path)
                hub.requests.append((self.command, path))
                m = re.fullmatch(r"/api/datasets/([^/]+/[^/]+)(?:/revision/([^/]+))?", path)
                if m:
                    rid = m.group(1)
                    if rid not in hub.repos:
                        return self._json({"error": "Repository not found"}, 404)
                    return self._json({"id": rid, "sha": hub.commits[rid], "private": False,
                                       "siblings": [{"rfilename": p} for p in sorted(hub.repos[rid])]})
                m = re.fullmatch(r"/api/datasets/([^/]+/[^/]+)/tree/([^/]+)(?:/(.*))?", path)
                if m:
                    rid, sub = m.group(1), (m.group(3) or "").strip("/")
                    files = hub.repos.get(rid, {})
                    out = [{"type": "file", "path": p, "size": len(b), "oid": hashlib.sha1(b).hexdigest()}
                           for p, b in sorted(files.items()) if not sub or p.startswith(sub + "/")]
                    return self._json(out)
                m = re.fullmatch(r"/datasets/([^/]+/[^/]+)/resolve/([^/]+)/(.+)", path)
                if m:
                    rid, fpath = m.group(1), m.group(3)
                    data = self._file(rid, fpath) if rid in hub.repos else None
                    if data is None:
                        return self._send(404, b'{"error":"Entry not found"}', {"X-Error-Code": "EntryNotFound"})
                    etag = hashlib.sha1(hub.repos[rid][fpath]).hexdigest()
                    return self._send(200, data, {"X-Repo-Commit": hub.commits[rid], "ETag": f'"{etag}"'},
                                      ctype="application/octet-stream")
                return self._json({"error": f"not handled: {path}"}, 404)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """Two small real datasets: reach expert (scripted) and push medium (given perturbation)."""
    r = tmp_path_factory.mktemp("datasets")
    collect_dataset("reach-v3", "expert", episodes=3, root=r, progress=False)
    collect_dataset("push-v3", "medium", episodes=4, strength=0.6, root=r, progress=False)
    return r


def _flip_byte(path, key="observations"):
    with h5py.File(path, "r") as f:
        offset = f[key].id.get_offset()
    with open(path, "r+b") as fh:
        fh.seek(offset + 101)
        b = fh.read(1)
        fh.seek(offset + 101)
        fh.write(bytes([b[0] ^ 0x01]))


def test_list_and_info(root, capsys):
    assert data_main(["list", "--root", str(root)]) == 0
    out = capsys.readouterr().out
    assert "reach-v3" in out and "push-v3" in out and "medium" in out
    assert data_main(["info", "reach-v3", "--root", str(root)]) == 0
    out = capsys.readouterr().out
    assert "corl-collect --env reach-v3 --quality expert --episodes 3" in out
    assert data_main(["info", "push-v3", "--quality", "medium", "--json", "--root", str(root)]) == 0
    meta = json.loads(capsys.readouterr().out)
    assert meta["calibration"] == {"method": "given", "strength": 0.6}


def test_verify_passes_then_fails_on_a_flipped_byte(root, tmp_path, capsys):
    assert data_main(["verify", "--all", "--root", str(root)]) == 0
    assert capsys.readouterr().out.count("ok ") == 2
    bad = tmp_path / "reach-v3" / "expert.hdf5"
    bad.parent.mkdir()
    bad.write_bytes((root / "reach-v3" / "expert.hdf5").read_bytes())
    _flip_byte(bad)
    rc = data_main(["verify", str(bad)])
    err = capsys.readouterr().err
    assert rc == 1
    assert "FAIL" in err and "failed its checksum" in err and "corl-collect --env reach-v3" in err
    assert data_main(["verify", "--all", "--root", str(tmp_path)]) == 1


def _front_matter(text):
    assert text.startswith("---\n")
    return yaml.safe_load(text.split("---\n", 2)[1])


def test_cards_match_the_data(root, tmp_path, capsys):
    from huggingface_hub import DatasetCard

    cards = tmp_path / "cards"
    assert data_main(["card", "--all", "--root", str(root), "--out", str(cards)]) == 0
    for task, quality in (("reach-v3", "expert"), ("push-v3", "medium")):
        path = root / task / f"{quality}.hdf5"
        ds = read_dataset(path)
        md = cards / task / f"{quality}.md"
        fm = _front_matter(md.read_text())
        assert fm["license"] == "mit" and "reinforcement-learning" in fm["task_categories"]
        c = fm["corl_bench"]
        ep = ds.episode_index
        assert c["episodes"] == ds.num_episodes and c["transitions"] == ds.num_transitions
        assert c["mean_success"] == pytest.approx(float(ep["success"].mean()))
        assert c["return_mean"] == pytest.approx(float(ep["return"].mean()))
        assert c["return_max"] == pytest.approx(float(ep["return"].max()))
        assert c["sha256"] == ds.metadata["sha256"]
        assert c["file_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
        assert c["obs_dim"] == 39 and c["act_dim"] == 4
        assert DatasetCard.load(md).data.to_dict()["corl_bench"]["episodes"] == ds.num_episodes
        png = cards / task / f"{quality}_returns.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size < 100_000
    medium = (cards / "push-v3" / "medium.md").read_text()
    assert "perturbation" in medium and "0.6" in medium
    # each card says what its quality means, in the paper and here
    assert "**What medium means.** In the paper: behaviour policies taken between the middle and the end" in medium
    assert "Here: Meta-World's scripted expert policy" in (cards / "reach-v3" / "expert.md").read_text()
    manifest = json.loads((cards / "manifest.json").read_text())
    assert set(manifest["datasets"]) == {"reach-v3/expert", "push-v3/medium"}
    readme = (cards / "README.md").read_text()
    _front_matter(readme)
    # the summary shows the paper's numbers beside ours: no reach-v1 in the paper; reach-v2 5000 / 1.0
    row = next(r for r in readme.splitlines() if r.startswith("| [reach-v3](reach-v3/expert.md) | expert |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1:3] == ["expert", "-"] and cells[4:7] == ["3", "600", "1.000"]
    assert cells[-2:] == ["-", "5000 / 1.0000"]
    push_row = next(r for r in readme.splitlines() if r.startswith("| [push-v3](push-v3/medium.md) |"))
    assert "scripted + perturbation 0.600" in push_row
    assert "## What each quality means" in readme and "| random | not part of the paper's benchmark" in readme
    # the card's load line reads the folder it was written for: plain in the default cards, with the
    # version's name in a version's cards folder (there plain load_dataset would look in the default cache)
    assert 'ds = load_dataset("reach-v3", "expert")  # or' in (cards / "reach-v3" / "expert.md").read_text()
    paper_cards = tmp_path / "data_cards" / "paper"
    assert data_main(["card", str(root / "reach-v3" / "expert.hdf5"), "--out", str(paper_cards)]) == 0
    line = next(s for s in (paper_cards / "reach-v3" / "expert.md").read_text().splitlines()
                if s.startswith("ds = load_dataset("))
    assert line.startswith('ds = load_dataset("reach-v3", "expert", data_version="paper")  # or')




def test_push_then_pull_through_a_loopback_hub(root, tmp_path, monkeypatch, capsys):
    with FakeHub() as hub:
        rc = data_main(["push", "org/corl", "--root", str(root), "--endpoint", hub.url, "--token", "t",
                        "--cards", str(tmp_path / "no-cards")])
        assert rc == 0, capsys.readouterr().err
        files = hub.repos["org/corl"]
        assert {"README.md", "manifest.json", "reach-v3/expert.hdf5", "reach-v3/expert.md",
                "reach-v3/expert_returns.png", "push-v3/medium.hdf5"} <= set(files)
        manifest = json.loads(files["manifest.json"])["datasets"]
        assert manifest["reach-v3/expert"]["file_sha256"] == hashlib.sha256(files["reach-v3/expert.hdf5"]).hexdigest()

        # pull one dataset by CLI into an empty cache: identical data
        new = tmp_path / "pulled"
        assert data_main(["pull", "hf://org/corl", "--env", "reach-v3", "--root", str(new),
                          "--endpoint", hub.url]) == 0
        a, b = read_dataset(new / "reach-v3" / "expert.hdf5"), read_dataset(root / "reach-v3" / "expert.hdf5")
        np.testing.assert_array_equal(a.observations, b.observations)
        assert a.metadata["sha256"] == b.metadata["sha256"]
        assert not list((new / ".hub-staging").rglob("*.hdf5"))  # staged files are moved or removed

        # load_dataset(source=...) goes through pull_dataset; the endpoint from the environment
        monkeypatch.setenv("CORL_BENCH_HF_ENDPOINT", hub.url)
        ds = load_dataset("push-v3", "medium", source="hf://org/corl")  # into the test's CORL_BENCH_HOME
        assert ds.num_episodes == 4 and ds.metadata["quality"] == "medium"

        # everything by pattern (snapshot_download with allow_patterns)
        every = tmp_path / "all"
        assert data_main(["pull", "hf://org/corl", "--all", "--root", str(every)]) == 0
        assert sorted(p.relative_to(every).as_posix() for p in every.glob("*/*.hdf5")) == \
            ["push-v3/medium.hdf5", "reach-v3/expert.hdf5"]

        # a damaged mirror: the download is refused and nothing lands under the final name
        broken = bytearray(files["reach-v3/expert.hdf5"])
        broken[len(broken) // 2] ^= 0xFF
        hub.tamper["reach-v3/expert.hdf5"] = bytes(broken)
        other = tmp_path / "other"
        rc = data_main(["pull", "hf://org/corl", "--env", "reach-v3", "--root", str(other)])
        assert rc == 1
        assert "does not match the manifest" in capsys.readouterr().err
        assert not (other / "reach-v3" / "expert.hdf5").exists()

        # a manifest that disagrees with the (intact) file's own checksum is refused too
        hub.tamper.clear()
        m = json.loads(files["manifest.json"])
        m["datasets"]["reach-v3/expert"]["sha256"] = "0" * 64
        hub.tamper["manifest.json"] = json.dumps(m).encode()
        from corl_bench.data.hub import pull_dataset

        with pytest.raises(DatasetError, match="differs from the manifest"):
            pull_dataset("hf://org/corl", "reach-v3", "expert", root=tmp_path / "third")
        with pytest.raises(DatasetError, match="has no reach-v3/random"):
            pull_dataset("hf://org/corl", "reach-v3", "random", root=tmp_path / "third")
    assert read_metadata(new / "reach-v3" / "expert.hdf5")["task"] == "reach-v3"


def test_push_and_pull_carry_the_actors_that_made_the_data(root, tmp_path, capsys):
    """A SAC dataset's `<quality>.actors.pt` is published once, under its card's name
    `<quality>_actors.pt`, and both pulls put it back beside the data (what re-collection needs)."""
    from corl_bench.data.format import write_dataset

    src = tmp_path / "src"
    write_dataset(read_dataset(root / "reach-v3" / "expert.hdf5"), src / "reach-v3" / "expert.hdf5",
                  {"actors_file": "expert.actors.pt"})
    actors = b"actors of reach-v3 expert"  # write_card copies the bytes; their contents do not matter here
    (src / "reach-v3" / "expert.actors.pt").write_bytes(actors)
    with FakeHub() as hub:
        assert data_main(["push", "org/a", "--root", str(src), "--endpoint", hub.url, "--token", "t",
                          "--cards", str(tmp_path / "no-cards")]) == 0, capsys.readouterr().err
        files = hub.repos["org/a"]
        assert files["reach-v3/expert_actors.pt"] == actors
        assert "reach-v3/expert.actors.pt" not in files  # once, under the card's name
        for args in (["--env", "reach-v3"], ["--all"]):
            new = tmp_path / f"pulled{len(args)}"
            assert data_main(["pull", "hf://org/a", *args, "--root", str(new), "--endpoint", hub.url]) == 0
            assert (new / "reach-v3" / "expert.actors.pt").read_bytes() == actors


def test_push_refuses_a_damaged_dataset(root, tmp_path):
    from corl_bench.data.hub import push_datasets

    bad = tmp_path / "reach-v3" / "expert.hdf5"
    bad.parent.mkdir()
    bad.write_bytes((root / "reach-v3" / "expert.hdf5").read_bytes())
    _flip_byte(bad)
    with FakeHub() as hub, pytest.raises(DatasetError, match="checksum"):
        push_datasets("org/x", [bad], endpoint=hub.url, token="t")
    assert "org/x" not in hub.repos


def test_parse_source():
    from corl_bench.data.hub import parse_source

    assert parse_source("hf://org/repo") == ("org/repo", None)
    assert parse_source("hf://org/repo@v1.0") == ("org/repo", "v1.0")
    with pytest.raises(ValueError):
        parse_source("hf://justone")


def test_list_flags_a_checksum_corrupted_file(root, tmp_path, capsys):
    """`list` checks every file's checksums (only the header with --quick) and exits 1 naming the fix."""
    bad_root = tmp_path / "copy"
    for task, quality in (("reach-v3", "expert"), ("push-v3", "medium")):
        (bad_root / task).mkdir(parents=True)
        (bad_root / task / f"{quality}.hdf5").write_bytes((root / task / f"{quality}.hdf5").read_bytes())
    assert data_main(["list", "--root", str(bad_root)]) == 0
    out = capsys.readouterr().out
    assert out.count(" ok\n") == 2
    _flip_byte(bad_root / "reach-v3" / "expert.hdf5")
    assert data_main(["list", "--root", str(bad_root)]) == 1
    captured = capsys.readouterr()
    rows = {ln.split()[0]: ln for ln in captured.out.splitlines()[1:]}
    assert "FAILED" in rows["reach-v3"] and rows["push-v3"].endswith(" ok")
    assert "failed its checksum" in captured.err and "corl-collect --env reach-v3" in captured.err
    assert "1 of 2 datasets failed" in captured.err
    assert data_main(["list", "--quick", "--root", str(bad_root)]) == 0  # headers only: the flip is in the data
    assert "header ok" in capsys.readouterr().out


def test_locomotion_rows_give_the_ratio_to_the_papers_expert_return_and_its_target():
    """Expert data is held to >= 0.8 of the paper's expert return for its goal, medium to 0.3-0.7."""
    from corl_bench.data.cards import paper_ratio, paper_reference

    ref = paper_reference("ant-dir-10", "expert")["locomotion"]["mean_return"]
    assert paper_ratio({"task": "ant-dir-10", "quality": "expert", "return_mean": 0.9 * ref}) == "0.90 (>= 0.8: met)"
    assert paper_ratio({"task": "ant-dir-10", "quality": "expert", "return_mean": 0.5 * ref}).endswith("below)")
    assert paper_ratio({"task": "ant-dir-10", "quality": "medium", "return_mean": 0.5 * ref}).endswith(": met)")
    assert paper_ratio({"task": "ant-dir-10", "quality": "medium", "return_mean": 0.8 * ref}).endswith("outside)")
    assert paper_ratio({"task": "reach-v3", "quality": "expert", "return_mean": 1.0}) == "-"
