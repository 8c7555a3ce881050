"""The method author's API (docs/writing-a-method.md): the page's three example methods run alone
and composed through the harness; a replay that replays nothing cannot be made or fails here;
memory is declared and recorded; the composition table says what the plugins declare."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import helpers
import numpy as np
import pytest
from test_baselines import make_info, make_task_data, tiny
from test_harness import data_root  # noqa: F401 -- the harness tests' two-task data, collected once

from corl_bench import algorithms as registry
from corl_bench.algorithms import CompositionError, get_algorithm, get_plugin, list_plugins
from corl_bench.harness.runner import RunConfig, run
from corl_bench.learner import Plugin, RegularizerPlugin, ReplayPlugin

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "docs" / "examples"))

from methods.anchor_l2 import AnchorPlugin  # noqa: E402
from methods.episodic_replay import EpisodicReplayPlugin  # noqa: E402
from methods.gaussian_replay import GaussianReplayPlugin  # noqa: E402

EXAMPLES = {"anchor": AnchorPlugin, "episodic-replay": EpisodicReplayPlugin, "gaussian-replay": GaussianReplayPlugin}
STREAM = "push-v3,window-close-v3"


@pytest.fixture
def examples(monkeypatch):
    """The page's examples registered in this process, as an outside package's entry points would."""
    monkeypatch.setattr(registry, "_PLUGINS", dict(registry._PLUGINS))
    for name, cls in EXAMPLES.items():
        registry.register_plugin(name, cls)
    return EXAMPLES


def replayed_on_second_task(name: str, steps: int = 8) -> int:
    """Rows a replay method's learner trained on that the replay chose, over `steps` updates of
    the second task of a small two-task stream."""
    algo = tiny(get_algorithm(name).load(), make_info(2), steps_per_task=steps)
    for i in range(2):
        data = make_task_data(i)
        algo.begin_task(i, None, data)
        for _ in range(steps):
            algo.update()
        algo.end_task(i, None, data)
    return algo.replayed_rows


# ------------------------------------------------------------------- the examples run
@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_each_example_runs_alone_and_beside_ewc_through_the_harness(name, examples, data_root, tmp_path):  # noqa: F811
    """`finetune+X` and `X+ewc` train and evaluate end to end, X visibly at work on task 1, and the
    memory a method declares is what config.json records."""
    for algo in (f"finetune+{name}", f"{name}+ewc"):
        cfg = RunConfig(algo=algo, stream=STREAM, preset="smoke", steps_per_task=4, eval_episodes=1,
                        evals_per_task=1, data_root=data_root, out=str(tmp_path / algo))
        d = run(cfg, progress=False)
        logs = [json.loads(line) for line in (d / "log.jsonl").read_text().splitlines()]
        second = [e for e in logs if e.get("event") == "update" and e.get("task") == 1]
        assert second and all(any(k in e for k in EXAMPLES[name].log_keys) for e in second), algo
        kept = json.loads((d / "config.json").read_text())["kept_data_fraction"]
        assert kept == (0.1 if name == "episodic-replay" else 0.0), (algo, kept)


def test_the_examples_are_one_of_each_kind_and_their_refusals_come_from_their_declarations(examples):
    assert issubclass(AnchorPlugin, RegularizerPlugin)
    assert issubclass(EpisodicReplayPlugin, ReplayPlugin) and EpisodicReplayPlugin.mixes_rows()
    assert EpisodicReplayPlugin.models == ("bc",)
    assert issubclass(GaussianReplayPlugin, ReplayPlugin) and GaussianReplayPlugin.models == ("bc",)
    get_algorithm("cod+anchor")   # a regularizer of the learner protocol's names runs on the planner too
    with pytest.raises(CompositionError, match="episodic-replay does not fit the diffusion learner: it mixes rows"):
        get_algorithm("cod+episodic-replay")

    class AnyModel(EpisodicReplayPlugin):   # no models declared: the kind refuses the planner itself
        name, models = "any-model-replay", None

    registry.register_plugin("any-model-replay", AnyModel)
    with pytest.raises(CompositionError, match="mixes replayed rows into the batch.*whole batches only"):
        get_algorithm("cod+any-model-replay")
    with pytest.raises(CompositionError, match="labels its generated states"):
        get_algorithm("cod+gaussian-replay")
    with pytest.raises(CompositionError, match="both choose the replayed rows"):
        get_algorithm("episodic-replay+gaussian-replay")


# ------------------------------------------------------------- replay is a class, not a flag
def test_every_registered_replay_method_replays_rows(examples):
    """Each registered replay (the page's, the project's, a third party's) trains on rows it chose."""
    replays = [n for n in list_plugins() if issubclass(get_plugin(n).load(), ReplayPlugin)]
    assert {"il-rehearsal", "dgr", "tdgr", "cril", "episodic-replay", "gaussian-replay"} <= set(replays)
    for name in replays:
        if get_plugin(name).alone_on() == "finetune":
            assert replayed_on_second_task(name) > 0, name


def test_a_replay_that_replays_nothing_is_caught(monkeypatch):
    """Before: a replay plugin without `replays = True` was skipped silently and every test passed."""
    with pytest.raises(TypeError, match="replays nothing"):
        type("Idle", (ReplayPlugin,), {"name": "idle"})
    with pytest.raises(TypeError, match="no flag makes a method replay"):
        type("Flagged", (Plugin,), {"name": "flagged", "replays": True})
    with pytest.raises(TypeError, match="derive from corl_bench.learner.ReplayPlugin"):
        type("Hidden", (Plugin,), {"name": "hidden", "batch_source": lambda self: None})

    class Lazy(EpisodicReplayPlugin):   # a replay whose rows never come: the check above fails on it
        name = "lazy"

        def replay_rows(self) -> int:
            return 0

    monkeypatch.setattr(registry, "_PLUGINS", dict(registry._PLUGINS))
    registry.register_plugin("lazy", Lazy)
    assert replayed_on_second_task("lazy") == 0


def test_memory_is_declared_by_a_config_field():
    with pytest.raises(TypeError, match="not a field of its Config"):
        type("Forgetful", (Plugin,), {"name": "forgetful", "memory_field": "keep"})

    @dataclasses.dataclass(frozen=True)
    class Sized:
        reservoir_size: int = 2000

    with pytest.raises(TypeError, match="must be a float field"):   # before: recorded as 1.0
        type("Reservoir", (Plugin,), {"name": "reservoir", "Config": Sized, "memory_field": "reservoir_size"})
    algo = tiny(get_algorithm("finetune+il-rehearsal").load(), make_info(2), rehearsal_fraction=0.25)
    assert algo.kept_data_fraction == 0.25   # before any training: what config.json records


# --------------------------------------------------------------------- the composition table
def test_the_composition_table_says_what_the_plugins_declare():
    """docs/baselines.md's table is the registry's declarations, cell by cell."""
    from test_harness import _composition_table

    cells = _composition_table()
    assert cells and {p for _, p, _ in cells} >= {n for n in list_plugins() if n in helpers.BUILTIN_PLUGINS}
    wrong = [(learner, p, allowed) for learner, p, allowed in cells if helpers.fits(learner, p) != allowed]
    assert not wrong, wrong


def test_the_page_covers_every_hook_and_its_examples():
    page = (REPO / "docs" / "writing-a-method.md").read_text()
    hooks = [n for n in vars(Plugin) if n.startswith(("on_", "before_", "after_")) or n in
             ("batch_source", "penalty", "extra_state", "load_extra_state")]
    assert all(f"`{h}" in page for h in hooks), [h for h in hooks if f"`{h}" not in page]
    assert all(f"methods/{m}.py" in page for m in ("anchor_l2", "episodic_replay", "gaussian_replay"))
    assert np.all([f"`{k}`" in page for k in ("memory_field", "models", "models_why", "log_keys", "replay_rows")])
