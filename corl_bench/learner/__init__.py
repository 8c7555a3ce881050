"""The learner core: what every trainable model of the project shares, and its plugin hooks.

A package split by role, each file a reader's unit: `plugin` (the `Learner` protocol and the
`Plugin` base: what a method author reads), `kinds` (the bases of the kinds of method:
`RegularizerPlugin`, `ReplayPlugin` and the `Batch` a replay returns), `compose` (composition,
configs, presets, refusals), `taskio` (per-task I/O, task bookkeeping, seeds) and `core`
(`LearnerCore`). docs/writing-a-method.md is the page a method author reads.

Two models stand on it: the behaviour-cloning policy (`corl_bench_baselines.bc.BCLearner`) and
the diffusion planner (`cod.agent.CoD`). Both take from here
- `derive_seeds`: the one way a run's seed becomes the learner's independent streams;
- `TaskBook`: which tasks are in progress, the step counters and the one resume protocol;
- `TaskIO`: the stream's per-task input and output (per-task normalizers, condition vectors, the
  action box, each task's normalized data range) and the one act path: check the observations,
  normalize them, and turn the model's normalized actions into clipped actions;
- `LearnerCore`: what both models inherit: the plugin host, the one `begin_task` / `end_task`,
  the one `update()` (the order in which every model draws its batch, steps its optimizer and
  calls the plugins; a model supplies `backward`), the random streams (`np_rng`, `train_gen`),
  the one checkpoint skeleton and the one way presets are made (`merge_presets`), with small
  model hooks; both models name the same things alike (`network`, `optimizer`, `torch_device`,
  `np_rng`, `train_gen`) and hooks of one name have one signature;
- `corl_bench.nn.ema.WarmupEMA`: the evaluated weights of a model that keeps an EMA (the planner,
  the generative replays' generators);
- `Plugin`: a continual-learning method as a registry entry of its own (the `corl_bench.plugins`
  entry-point group or `register_plugin`, `corl_bench.algorithms`) whose config holds only its
  own fields; `PluginHost.compose` makes `a+b+c` one learner running plugins, with one config
  (`compose_config`), or refuses with the reason a part declares.

A plugin reaches the learner only through the names of the `Learner` protocol below, so one
plugin (rehearsal, EWC, L2, MAS, SI, A-GEM) runs on either model: `cod` is the planner with the
rehearsal plugin (`cod.rehearsal.RehearsalPlugin`, CoD's method), `il-rehearsal` the BC policy
with the same plugin, named by the registry. A plugin that needs one model's batches or policy
(the generative replays' labelled BC rows) says so in `Plugin.models`. The core's code names no
algorithm, variant, model or field of a downstream package: what it shows users (what composes)
is read from the registry.
"""

from corl_bench.learner.compose import (
    JOINT_REFUSAL,
    OWN_WAY_REFUSAL,
    PluginHost,
    compose_config,
    merge_presets,
    refusal,
    what_composes,
)
from corl_bench.learner.core import STATE_FORMAT, LearnerCore
from corl_bench.learner.kinds import Batch, RegularizerPlugin, ReplayPlugin
from corl_bench.learner.plugin import Learner, Plugin, overrides
from corl_bench.learner.taskio import TaskBook, TaskIO, derive_seeds

__all__ = ["JOINT_REFUSAL", "OWN_WAY_REFUSAL", "STATE_FORMAT", "Batch", "Learner", "LearnerCore", "Plugin",
           "PluginHost", "RegularizerPlugin", "ReplayPlugin", "TaskBook", "TaskIO", "compose_config", "derive_seeds",
           "merge_presets", "overrides", "refusal", "what_composes"]
