"""Probe the commands with hostile and mistaken input, as a first-time user (or an attacker) would:
damaged checkpoints, two runs in one directory, hostile HDF5 and Minari files, a hostile results
tree, bad options and unwritable places. Each trial runs a real command in a fresh process and is
classified: refused cleanly (non-zero exit, one line on stderr, no traceback), accepted (exit 0),
or a traceback. Prints one JSON object with the counts and every trial.

    python benchmarks/probe_hardening.py [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

BIN = Path(sys.executable).parent  # the commands as users type them, from this environment


def cli(command: str, *args: str, cwd: Path, env: dict, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / command), *args], capture_output=True, text=True, cwd=cwd, env=env,
                          timeout=timeout)


def classify(p: subprocess.CompletedProcess) -> str:
    err = p.stderr
    if "Traceback" in err:
        return "traceback"
    if p.returncode == 0:
        return "accepted"
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith(("INFO ", "WARNING ", "warning: "))]
    return "refused cleanly" if len(lines) <= 1 else "refused with a report"  # verify/list: a line per file


class Probe:
    """The trials of one probe: each runs a command in a fresh process in `work` and is classified."""

    def __init__(self, work: Path) -> None:
        self.work = work
        self.env = {**os.environ, "CORL_BENCH_HOME": str(work / "home"), "CORL_BENCH_THREADS": "1",
                    "MINARI_DATASETS_PATH": str(work / "minari")}
        self.data = work / "data"
        self.trials: list[dict] = []
        self.family = ""
        self.smoke = ["--algo", "finetune", "--stream", "push-v3,window-close-v3", "--preset", "smoke",
                      "--steps-per-task", "40", "--eval-episodes", "1", "--checkpoint-every", "10", "--data-root",
                      str(self.data), "--no-progress"]

    def cli(self, command: str, *args: str) -> subprocess.CompletedProcess:
        return cli(command, *args, cwd=self.work, env=self.env)

    def record(self, name: str, p: subprocess.CompletedProcess, expect: str, extra_ok: bool = True,
               seconds: float = 0.0) -> None:
        got = classify(p)
        self.trials.append({"family": self.family, "trial": name, "outcome": got, "expected": expect,
                            "as_expected": bool(got == expect and extra_ok), "seconds": round(seconds, 1),
                            "line": (p.stderr.strip().splitlines() or [""])[-1][:220]})

    def trial(self, name: str, command: str, *a: str, expect: str = "refused cleanly", after=None) -> None:
        t = time.perf_counter()
        p = self.cli(command, *a)
        self.record(name, p, expect, after is None or after(), time.perf_counter() - t)

    def setup(self) -> None:
        assert self.cli("corl-collect", "--env", "push-v3,window-close-v3", "--episodes", "3", "--out",
                        str(self.data), "--no-progress").returncode == 0

    def run_directories(self) -> None:
        """Two runs into one directory; damaged checkpoints and the way back."""
        work = self.work
        first = subprocess.Popen([str(BIN / "corl-run"), *self.smoke, "--out", "busy", "--steps-per-task", "400",
                                  "--set", "lr=0.5"], cwd=work, env=self.env, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.PIPE, text=True)
        time.sleep(0.3)
        second = self.cli("corl-run", *self.smoke, "--out", "busy", "--steps-per-task", "400")
        _, err = first.communicate(timeout=600)
        first_done = subprocess.CompletedProcess(first.args, first.returncode, "", err)
        # on a busy machine the later command may reach the lock first: one of the two must run and
        # the other be refused in one line, whichever it is
        runs = sorted((first_done, second), key=lambda q: classify(q) != "accepted")
        self.record("two corl-runs into one --out, 0.3 s apart (the one refused)", runs[1], "refused cleanly",
                    extra_ok=classify(runs[0]) == "accepted")
        d = work / "ck" / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
        for damage in ("one flipped bit", "truncated", "a pickle payload"):
            shutil.rmtree(work / "ck", ignore_errors=True)
            assert self.cli("corl-run", *self.smoke, "--out", "ck").returncode == 0
            (d / "summary.json").unlink()
            ck = d / "checkpoints" / "latest.pt"
            b = bytearray(ck.read_bytes())
            if damage == "one flipped bit":
                b[len(b) // 2] ^= 1
                ck.write_bytes(bytes(b))
            elif damage == "truncated":
                ck.write_bytes(bytes(b[:1000]))
            else:
                ck.write_bytes(pickle.dumps({"harness": {}}))
            self.trial(f"--resume of a checkpoint with {damage}", "corl-run", "--resume", str(d), "--no-progress")
        self.trial("--resume --previous-checkpoint after the damage", "corl-run", "--resume", str(d),
                   "--previous-checkpoint", "--no-progress", expect="accepted")

    def hdf5_files(self) -> None:
        """Hostile HDF5 files through corl-data verify and list."""
        work = self.work
        def hdf5_variant(name: str, change) -> Path:
            p = work / "hostile" / name / "push-v3" / "expert.hdf5"
            p.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(self.data / "push-v3" / "expert.hdf5", p)
            with h5py.File(p, "a") as f:
                change(f)
            return p

        def replace(key, make):
            def go(f):
                a = make(f[key])
                del f[key]
                f[key] = a if isinstance(a, np.ndarray) else a
            return go

        variants = {
            "a non-UTF-8 array name": lambda f: f["infos"].create_dataset(b"bad\xff\xfe",
                                                                          data=np.zeros(len(f["rewards"]))),
            "observations declared (2^40, 39)": lambda f: (
                f.__delitem__("observations"), f.create_dataset("observations", shape=(2**40, 39), dtype="f4")),
            "complex rewards": replace("rewards", lambda a: a[()].astype(np.complex64)),
            "string actions": replace("actions", lambda a: np.array([b"x"] * len(a))),
            "a 5-D observation array": replace("observations", lambda a: a[()].reshape(len(a), -1, 1, 1, 1)),
            "a missing array": lambda f: f.__delitem__("terminals"),
        }
        for name, change in variants.items():
            p = hdf5_variant(name.replace(" ", "_"), change)
            self.trial(f"corl-data verify: {name}", "corl-data", "verify", str(p), expect="refused with a report")
            self.trial(f"corl-data list: {name}", "corl-data", "list", "--root", str(p.parent.parent),
                       expect="refused with a report")

    def minari_datasets(self) -> None:
        """Hostile Minari datasets through corl-data import and export."""
        work = self.work
        if self.cli("corl-data", "export", str(self.data / "push-v3" / "expert.hdf5"), "--format",
                    "minari").returncode == 0:
            src = work / "minari" / "corl-bench" / "push-v3" / "expert-v0"

            def minari_variant(name: str, change) -> Path:
                v = work / "minari-hostile" / name
                shutil.rmtree(v, ignore_errors=True)
                shutil.copytree(src, v)
                change(v)
                return v

            def h5(fn):
                def go(v):
                    with h5py.File(v / "data" / "main_data.hdf5", "a") as h:
                        fn(h)
                return go

            def meta(fn):
                def go(v):
                    p = v / "data" / "metadata.json"
                    m = json.loads(p.read_text())
                    fn(m)
                    p.write_text(json.dumps(m))
                return go

            def nan_obs(h):
                o = h["episode_0/observations"][()].astype(np.float64)
                o[3, 2] = np.nan
                del h["episode_0/observations"]
                h["episode_0/observations"] = o

            mv = {"NaN observations": h5(nan_obs),
                  "an infinite reward": h5(lambda h: (lambda r: (h.__delitem__("episode_0/rewards"),
                                                                 h.__setitem__("episode_0/rewards", np.where(
                                                                     np.arange(r.size) == 2, np.inf, r))))(
                      h["episode_0/rewards"][()])),
                  "a NaN return": h5(lambda h: h["episode_0"].attrs.__setitem__("return", np.nan)),
                  "complex observations": h5(lambda h: (lambda o: (h.__delitem__("episode_0/observations"),
                                                                   h.__setitem__("episode_0/observations",
                                                                                 o.astype(np.complex64) + 1j)))(
                      h["episode_0/observations"][()])),
                  "a seed of 2^63": h5(lambda h: h["episode_0"].attrs.__setitem__("seed", np.uint64(2**63))),
                  "metadata that is a JSON list": meta(lambda m: m.__setitem__("corl_bench_metadata", "[1]")),
                  "10^12 episodes claimed": meta(lambda m: m.__setitem__("total_episodes", 10**12)),
                  "metadata nested 100k deep": meta(lambda m: m.__setitem__("corl_bench_metadata",
                                                                            "[" * 100_000 + "]" * 100_000))}
            for name, change in mv.items():
                v = minari_variant(name.replace(" ", "_").replace("^", ""), change)
                out = work / "imported" / f"{v.name}.hdf5"
                self.trial(f"Minari import: {name}", "corl-data", "import", str(v), "--format", "minari", "--out",
                           str(out), after=lambda o=out: not o.exists())
            outside = work / "escape-v0"
            self.trial("Minari export --dataset-id ../../escape-v0", "corl-data", "export",
                       str(self.data / "push-v3" / "expert.hdf5"), "--format", "minari", "--dataset-id",
                       "../../escape-v0", after=lambda: not outside.exists())

    def results_tree(self) -> None:
        """A hostile results tree through corl-report."""
        work = self.work
        assert self.cli("corl-run", *self.smoke, "--out", "rep").returncode == 0
        rd = work / "rep" / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
        cfg0 = json.loads((rd / "config.json").read_text())
        for name, algo in (("a name with | and a newline", "a|b\n## injected"), ("a 1 MB name", "a" * 1_000_000)):
            (rd / "config.json").write_text(json.dumps({**cfg0, "algo": algo}))
            outdir = work / f"report-{len(self.trials)}"
            self.trial(f"corl-report: {name}", "corl-report", str(rd), "--out", str(outdir),
                       after=lambda o=outdir: not o.exists())
        (rd / "config.json").write_text("[" * 100_000 + "]" * 100_000)
        self.trial("corl-report: config.json nested 100k deep", "corl-report", str(rd), "--no-plots",
                   expect="refused with a report")  # the skipped run, then "no complete runs"
        (rd / "config.json").write_text(json.dumps(cfg0))

    def resume_identity(self) -> None:
        """Hardening III, 1-6: checkpoints from another run, markers removed, config.json edited,
        data changed under a paused run, options given with --resume."""
        work = self.work

        def paused(out: str, *extra: str) -> Path:
            shutil.rmtree(work / out, ignore_errors=True)
            p = self.cli("corl-run", *self.smoke, "--out", out, "--steps-per-task", "400", "--checkpoint-every", "50",
                         *extra)
            assert p.returncode == 0, p.stderr
            d = next((work / out).rglob("summary.json")).parent
            (d / "summary.json").unlink()  # as if killed: the checkpoints stay
            return d

        def log_whole(d: Path) -> bool:
            try:
                [json.loads(x) for x in (d / "log.jsonl").read_text().splitlines()]
            except ValueError:
                return False
            return True

        d = paused("id-a")
        for name, change in (("latest.json removed", lambda m: m.unlink()), ("latest.json emptied",
                                                                              lambda m: m.write_text("{}"))):
            shutil.copyfile(d / "checkpoints" / "latest.json", work / "marker.bak")
            change(d / "checkpoints" / "latest.json")
            self.trial(f"--resume with {name}", "corl-run", "--resume", str(d), "--no-progress")
            shutil.copyfile(work / "marker.bak", d / "checkpoints" / "latest.json")
        for name, extra in (("lr=0.5", ("--set", "lr=0.5")), ("seed 1", ("--seeds", "1"))):
            src = paused("id-b", *extra)
            d = paused("id-a")
            for f in ("latest.pt", "latest.json"):
                shutil.copyfile(src / "checkpoints" / f, d / "checkpoints" / f)
            self.trial(f"--resume of a checkpoint copied from a run with {name}", "corl-run", "--resume", str(d),
                       "--no-progress", after=lambda d=d: log_whole(d))
        d = paused("id-a")
        cfg = json.loads((d / "config.json").read_text())
        cfg["run_config"]["overrides"] = ["lr=0.01"]
        (d / "config.json").write_text(json.dumps(cfg))
        self.trial("--resume after config.json's overrides were edited", "corl-run", "--resume", str(d),
                   "--no-progress")
        for flag in (("--set", "lr=0.5"), ("--algo", "ewc"), ("--seeds", "1"), ("--steps-per-task", "9")):
            self.trial(f"--resume with {flag[0]}", "corl-run", "--resume", str(d), *flag, "--no-progress")
        data2 = work / "data2"
        shutil.rmtree(data2, ignore_errors=True)
        shutil.copytree(self.data, data2)
        smoke2 = [a if a != str(self.data) else str(data2) for a in self.smoke]
        shutil.rmtree(work / "id-c", ignore_errors=True)
        assert self.cli("corl-run", *smoke2, "--out", "id-c", "--steps-per-task", "400").returncode == 0
        d = work / "id-c" / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
        (d / "summary.json").unlink()
        self.cli("corl-collect", "--env", "push-v3", "--episodes", "3", "--seed", "1", "--force", "--out", str(data2),
                 "--no-progress")
        self.trial("--resume after the data was re-collected", "corl-run", "--resume", str(d), "--no-progress")

    def datasets_iii(self) -> None:
        """Hardening III, 7-12: empty datasets, indexes that lie, D4RL files with the Minari checks."""
        work = self.work
        from corl_bench.data.format import FORMAT_NAME, FORMAT_VERSION, data_checksum, metadata_checksum

        def lying(name: str, change) -> Path:
            with h5py.File(self.data / "push-v3" / "expert.hdf5", "r") as f:
                arrays = {k: f[k][()] for k in ("observations", "actions", "rewards", "terminals", "timeouts")}
                arrays.update({f"infos/{k}": f["infos"][k][()] for k in f["infos"]})
                eps = {k: f["episodes"][k][()] for k in f["episodes"]}
                meta = json.loads(f.attrs["metadata"])
            change(arrays, eps)
            meta.update(sha256=data_checksum(arrays, eps), transitions=len(arrays["observations"]),
                        episodes=len(eps["start"]))
            text = json.dumps(meta)
            p = work / "lying" / name / "push-v3" / "expert.hdf5"
            p.parent.mkdir(parents=True, exist_ok=True)
            with h5py.File(p, "w") as f:
                for k, v in arrays.items():
                    f.create_dataset(k, data=v)
                for k, v in eps.items():
                    f.create_dataset(f"episodes/{k}", data=v)
                f.attrs.update(format=FORMAT_NAME, format_version=FORMAT_VERSION, sha256=meta["sha256"],
                               metadata=text, metadata_sha256=metadata_checksum(text))
            return p

        def empty(a, e):
            for d in (a, e):
                for k in list(d):
                    d[k] = d[k][:0]

        for name, change in (("an empty dataset", empty),
                             ("episodes/success of length 1", lambda a, e: e.__setitem__("success", e["success"][:1])),
                             ("episodes/return of length 2", lambda a, e: e.__setitem__("return", e["return"][:2]))):
            p = lying(name.replace(" ", "_").replace("/", "-"), change)
            self.trial(f"corl-data verify: {name}", "corl-data", "verify", str(p), expect="refused with a report")
            self.trial(f"corl-data card: {name}", "corl-data", "card", str(p))
        n = 6

        def d4rl(name: str, **arrays) -> Path:
            p = work / "d4rl" / f"{name.replace(' ', '_')}.hdf5"
            p.parent.mkdir(parents=True, exist_ok=True)
            base = {"observations": np.zeros((n, 39), np.float32), "actions": np.zeros((n, 4), np.float32),
                    "rewards": np.zeros(n, np.float32), "timeouts": np.array([0, 0, 1, 0, 0, 1], bool)}
            base.update(arrays)
            with h5py.File(p, "w") as f:
                for k, v in base.items():
                    if isinstance(v, tuple):
                        f.create_dataset(k, shape=v, dtype="f4", compression="gzip", chunks=True)
                    else:
                        f.create_dataset(k, data=v)
            return p

        for name, arrays in (("observations declared (2^31, 39), gzip", {"observations": (2**31, 39)}),
                             ("NaN observations", {"observations": np.full((n, 39), np.nan, np.float32)}),
                             ("complex actions", {"actions": np.zeros((n, 4), np.complex64) + 1j}),
                             ("3-D observations", {"observations": np.zeros((n, 39, 2), np.float32)}),
                             ("an empty file", {k: v[:0] for k, v in {
                                 "observations": np.zeros((n, 39), np.float32), "actions": np.zeros((n, 4), np.float32),
                                 "rewards": np.zeros(n, np.float32), "timeouts": np.zeros(n, bool)}.items()})):
            src = d4rl(name, **arrays)
            out = work / "d4rl-out" / f"{src.stem}.hdf5"
            self.trial(f"D4RL import: {name}", "corl-data", "import", str(src), "--format", "d4rl", "--out", str(out),
                       after=lambda o=out: not o.exists())

    def reports_iii(self) -> None:
        """Hardening III, 13-16: markup through recorded names, CSV formulas, values out of range, a FIFO."""
        work = self.work
        rd = work / "rep" / "push-v3+window-close-v3" / "finetune" / "smoke-seed0"
        if not rd.exists():
            assert self.cli("corl-run", *self.smoke, "--out", "rep").returncode == 0
        cfg0 = json.loads((rd / "config.json").read_text())
        cfg = json.loads(json.dumps(cfg0))
        cfg["machine"]["cpu"] = "<script>alert(1)</script>"
        cfg["algo"] = "[click](javascript:alert(1))"
        (rd / "config.json").write_text(json.dumps(cfg))
        t = time.perf_counter()
        p = self.cli("corl-report", str(rd), "--no-plots")
        import re

        self.record("corl-report: <script> in machine.cpu, a javascript: link in the algorithm name", p, "accepted",
                    "<script>" not in p.stdout and not re.search(r"(?<!\\)\]\(javascript:", p.stdout),
                    time.perf_counter() - t)
        (rd / "config.json").write_text(json.dumps({**cfg0, "algo": '=HYPERLINK("http://x","y")'}))
        p = self.cli("corl-report", str(rd), "--no-plots", "--format", "csv")
        self.record("corl-report --format csv: an algorithm named =HYPERLINK(...)", p, "accepted",
                    "\n=HYPERLINK" not in p.stdout)
        (rd / "config.json").write_text(json.dumps(cfg0))
        (rd / "metrics.json").unlink(missing_ok=True)
        os.mkfifo(rd / "metrics.json")
        try:
            p = self.cli("corl-report", str(rd), "--no-plots")
            self.record("corl-report: a FIFO named metrics.json (no hang)", p, "refused with a report")
        except subprocess.TimeoutExpired:
            self.trials.append({"family": self.family, "trial": "corl-report: a FIFO named metrics.json (no hang)",
                                "outcome": "hang", "expected": "refused with a report", "as_expected": False})
        (rd / "metrics.json").unlink()
        self.trial("corl-report --decimals -1", "corl-report", str(rd), "--decimals", "-1")

    def numbers_iii(self) -> None:
        """Hardening III, 17-19: network widths, seeds, episode counts."""
        for width in ("(0,)", "(-4,)", "(100000000,)"):
            self.trial(f"corl-run --set hidden_sizes={width}", "corl-run", *self.smoke, "--out", "bad", "--set",
                       f"hidden_sizes={width}")
        for name, extra in (("--seed -1", ["--seed", "-1"]), ("--seed 2^64", ["--seed", str(2**64)]),
                            ("--episodes 10^12", ["--episodes", "1000000000000"])):
            self.trial(f"corl-collect {name}", "corl-collect", "--env", "push-v3", *extra, "--out",
                       str(self.work / "never"), "--no-progress", after=lambda: not (self.work / "never").exists())

    def options(self) -> None:
        """Bad options and unwritable places."""
        work = self.work
        blocker = work / "a-file"
        blocker.write_text("not a directory")
        bad = {"--seeds 0-1000000": ["--seeds", "0-1000000"], "--seeds -1": ["--seeds", "-1"],
               "--set batch_size=100000000": ["--set", "batch_size=100000000"], "--device cuda (CPU torch)":
               ["--device", "cuda"], "--out under a file": ["--out", str(blocker / "x")],
               "--publish under a file": ["--publish", str(blocker / "x")], "--obs-noise 0.1": ["--obs-noise", "0.1"],
               "--tag ../x": ["--tag", "../x"]}
        for name, extra in bad.items():
            self.trial(f"corl-run {name}", "corl-run", *self.smoke, "--out", "bad", *extra,
                       after=lambda: not (work / "bad").exists())
        self.trial("corl-run --collect with a data root under a file", "corl-run", "--algo", "finetune", "--stream",
                   "reach-v3", "--preset", "smoke", "--data-root", str(blocker / "d"), "--collect", "2",
                   "--no-progress")
        self.trial("corl-report --out under a file", "corl-report", str(work / "rep"), "--out", str(blocker / "r"))
        self.trial("corl-collect --qualty expert (a typo)", "corl-collect", "--qualty", "expert")
        self.trial("corl-collect --data-version paper --episodes 30", "corl-collect", "--stream", "cw4",
                   "--data-version", "paper", "--episodes", "30")
        self.trial("corl-run --algo codd", "corl-run", "--algo", "codd")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--keep", help="work in this directory and keep it (default: a temporary one)")
    ap.add_argument("--only", help="comma-separated families to run (default: all), e.g. resume_identity")
    args = ap.parse_args()
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="corl-probe-"))
    work.mkdir(parents=True, exist_ok=True)
    probe = Probe(work)
    probe.setup()
    parts = (probe.run_directories, probe.hdf5_files, probe.minari_datasets, probe.results_tree, probe.options,
             probe.resume_identity, probe.datasets_iii, probe.reports_iii, probe.numbers_iii)
    if args.only:
        parts = tuple(p for p in parts if p.__name__ in args.only.split(","))
    for part in parts:
        probe.family = part.__name__
        part()
    counts: dict[str, int] = {}
    families: dict[str, dict[str, int]] = {}
    for t in probe.trials:
        counts[t["outcome"]] = counts.get(t["outcome"], 0) + 1
        fam = families.setdefault(t["family"], {"trials": 0, "as_expected": 0})
        fam["trials"] += 1
        fam["as_expected"] += int(t["as_expected"])
    print(json.dumps({"trials": len(probe.trials), "counts": counts, "families": families,
                      "as_expected": sum(t["as_expected"] for t in probe.trials),
                      "tracebacks": counts.get("traceback", 0), "details": probe.trials}, indent=1))
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
