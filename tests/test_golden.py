"""Behaviour preserved to the bit: the golden files of `benchmarks/golden.py` (docs/architecture.md).

The bit-for-bit comparison itself runs inside the harness test of each algorithm's smoke run
(`test_every_registered_algorithm_runs`), which is the golden run: one run serves both checks.
Floats differ between vector instruction sets, so only a file recorded on this machine's CPU
model with its instruction sets proves anything; with none, the comparison is not made and the
test below says so.
"""

from __future__ import annotations

import json

import helpers
import pytest
import torch

from corl_bench.machine import VECTOR_FLAGS, cpu_model, cpu_vector_isa, vector_isa

FILES = sorted(helpers.golden().GOLDEN_DIR.glob("*.json"))


def test_golden_files_name_their_machine_and_hold_whole_runs():
    """Each file names the machine, instruction sets and torch it was recorded with, and holds whole
    runs (12 updates and a matrix) of the algorithms it holds; those added to it later say at which
    revision (`added`)."""
    assert FILES, "no golden file under benchmarks/golden/"
    for f in FILES:
        doc = json.loads(f.read_text())
        assert doc["machine"] and doc["torch"] and doc["stream"] == "push-v3,window-close-v3"
        assert doc.get("isa") is not None, f"{f.name}: name the instruction sets it was recorded with"
        assert doc["algorithms"], f.name
        for algo, g in doc["algorithms"].items():
            assert len(g["updates"]) == 12 and g["matrix"], algo
        assert set(doc.get("added", {})) <= set(doc["algorithms"]), f.name


@pytest.mark.parametrize("path", FILES, ids=lambda f: f.name)
def test_a_golden_file_checks_what_it_holds_and_notes_the_rest(path):
    """A file checks the algorithms it holds (every one of them still registered); a registered
    algorithm it lacks (a new method, a third-party plugin) is not an error: the skip says which
    and how to add them."""
    from corl_bench.algorithms import list_algorithms

    held = set(json.loads(path.read_text())["algorithms"])
    registered = set(list_algorithms())
    assert held <= registered, f"{path.name} holds algorithms no longer registered: {sorted(held - registered)}"
    missing = sorted(registered - held)
    if missing:
        pytest.skip(f"{path.name} holds no golden run of {', '.join(missing)} (unchecked to the bit there); on its "
                    f"machine: python benchmarks/golden.py --record benchmarks/golden/{path.name} "
                    f"--algo {','.join(missing)}")


def test_golden_record_adds_an_algorithm_to_an_existing_file(tmp_path, monkeypatch):
    """`--record FILE --algo X` on an existing file keeps what it holds, adds X with the revision,
    and refuses a file of another machine; `--check` of an algorithm a file lacks fails, saying so."""
    golden = helpers.golden()
    here = golden.this_machine()
    path = tmp_path / "g.json"
    kept = {"matrix": [[0.0]], "start": None, "updates": [{"loss": 1.0}] * 12}
    path.write_text(json.dumps({**here, "torch": torch.__version__, "stream": golden.STREAM,
                                "algorithms": {"kept": kept}}))
    monkeypatch.setattr(golden, "golden_of", lambda algo, root, out: {**kept, "updates": [{"loss": 2.0}] * 12})
    monkeypatch.setattr("corl_bench.collect.collect_dataset", lambda *a, **k: None)
    assert golden.main(["--record", str(path), "--algo", "new"]) == 0
    doc = json.loads(path.read_text())
    assert set(doc["algorithms"]) == {"kept", "new"} and doc["algorithms"]["kept"] == kept
    assert set(doc["added"]) == {"new"} and doc["machine"] == here["machine"]
    assert golden.main(["--check", str(path), "--algo", "absent"]) == 1
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**doc, "machine": "another CPU"}))
    assert golden.main(["--record", str(other), "--algo", "new"]) == 2


def test_a_golden_file_applies_to_this_machine():
    """Say so (a skip, with the command) where no golden file was recorded on this CPU model:
    the harness smoke runs then check completeness only, not bit-identity."""
    if not helpers.golden().matching_files():
        pytest.skip(f"no golden file was recorded on {cpu_model()!r} ({cpu_vector_isa()}) with torch "
                    f"{torch.__version__}: "
                    "python benchmarks/golden.py --record benchmarks/golden/<machine>-<commit>.json")


def test_the_harness_smoke_run_is_the_golden_run():
    """Both checks share one run only because it is the same run: the golden config, and logging
    every step changes the protocol in nothing else and is undone afterwards."""
    import dataclasses

    from corl_bench.harness import runner

    golden = helpers.golden()
    cfg = golden.golden_config("finetune", "/data", "/out")
    assert (cfg.stream, cfg.seed, cfg.preset, cfg.steps_per_task, cfg.eval_episodes, cfg.evals_per_task) == \
        (golden.STREAM, 0, "smoke", 6, 1, 2)
    before = runner.PROTOCOLS["smoke"]
    with golden.every_step_logged():
        during = runner.PROTOCOLS["smoke"]
        assert during.log_every == 1 and dataclasses.replace(during, log_every=before.log_every) == before
    assert runner.PROTOCOLS["smoke"] is before


def test_the_instruction_sets_tell_two_cpus_of_one_model_name_apart(monkeypatch):
    """'AMD EPYC' has been seen with AVX2 only and with AVX-512 and bf16; their floats differ, so
    a golden file applies only where both the model and the flags that pick kernels agree."""
    golden = helpers.golden()
    isa = vector_isa("fpu sse2 avx2 fma avx512f avx512bw avx512_vnni avx512_bf16")
    assert isa == "avx2+avx512f+avx512_vnni+avx512_bf16"
    assert vector_isa("fpu sse2") == "" and vector_isa(None) is None
    here = cpu_vector_isa()
    assert here is None or set(filter(None, here.split("+"))) <= set(VECTOR_FLAGS)
    monkeypatch.setattr(golden, "this_machine", lambda: {"machine": "AMD EPYC", "isa": isa})
    assert golden.same_machine({"machine": "AMD EPYC", "isa": isa})
    assert not golden.same_machine({"machine": "AMD EPYC", "isa": "avx2"})
    assert not golden.same_machine({"machine": "AMD EPYC"})  # a file that does not say: never assumed
    assert not golden.same_machine({"machine": "Intel(R) Xeon(R) Processor", "isa": isa})
