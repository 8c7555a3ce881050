"""Composition: one learner plus plugins as one algorithm (`PluginHost.compose`), with one config
(`compose_config`), one set of presets (`merge_presets`), and the refusals a part declares
(`refusal`, `what_composes`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, ClassVar

import torch

from corl_bench.algorithms import (
    AlgorithmSpec,
    CompositionError,
    PluginSpec,
    get_algorithm,
    get_plugin,
    list_algorithms,
    list_plugins,
)
from corl_bench.learner.kinds import ReplayPlugin
from corl_bench.learner.plugin import Plugin

if TYPE_CHECKING:
    from corl_bench.data.dataset import OfflineDataset



# ------------------------------------------------------------------------ configs and presets
def _copy_field(f: dataclasses.Field) -> tuple[str, Any, dataclasses.Field]:
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        new = dataclasses.field(default_factory=f.default_factory, metadata=f.metadata)  # type: ignore[misc]
    else:
        new = dataclasses.field(default=f.default, metadata=f.metadata)
    return f.name, f.type, new


def compose_config(name: str, base: type, parts: Sequence[type], *, module: str,
                   owners: Sequence[str] = (), base_owner: str = "the learner") -> type:
    """One frozen dataclass: `base` (a learner's config, which it subclasses) with every field of
    each of `parts` (the plugins' own configs) after its own, checked by every part when made: the
    base's `__post_init__`, then each part built from its fields (so a value a part refuses alone
    is refused in the composition, with the same message). Two parts with one field are refused,
    naming their `owners` (one per part; `base_owner` for the base's fields)."""
    seen = {f.name: base_owner for f in dataclasses.fields(base)}
    fields = []
    for k, part in enumerate(parts):
        owner = owners[k] if k < len(owners) else part.__name__
        for f in dataclasses.fields(part):
            if f.name in seen:
                raise CompositionError(f"{name}: {seen[f.name]} and {owner} both have the setting {f.name!r} "
                                       "(two methods of the same kind)")
            seen[f.name] = owner
            fields.append(_copy_field(f))
    base_check = getattr(base, "__post_init__", None)
    own = [(part, [f.name for f in dataclasses.fields(part)]) for part in parts]

    def __post_init__(self: Any) -> None:
        if base_check is not None:
            base_check(self)
        for part, names in own:
            part(**{n: getattr(self, n) for n in names})

    return dataclasses.make_dataclass(name, fields, bases=(base,), frozen=True,
                                      namespace={"__module__": module, "__post_init__": __post_init__,
                                                 "__doc__": base.__doc__})


def merge_presets(config: type, learner: dict[str, dict[str, Any]], plugins: Sequence[type[Plugin]],
                  learner_name: str = "the learner") -> dict[str, Any]:
    """The named presets of a learner running `plugins`, as instances of `config`: each preset of
    the learner (its field values over the config's defaults), then each plugin's values for that
    preset in order. The one way every model's presets are made; a value for a field its part does
    not own is refused (never dropped)."""
    names = {f.name for f in dataclasses.fields(config)}
    out = {}
    for preset, values in learner.items():
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"{learner_name}'s preset {preset!r} sets {unknown}, not fields of {config.__name__}")
        merged = dict(values)
        for plugin in plugins:
            kw = plugin.preset_overrides().get(preset, {})
            own = {f.name for f in dataclasses.fields(plugin.Config)} if plugin.Config is not None else set()
            foreign = sorted(set(kw) - own)
            if foreign:
                raise ValueError(f"{plugin.__name__}.preset_overrides sets {foreign} in preset {preset!r}: a plugin's "
                                 f"presets set only its own fields ({sorted(own)})")
            merged.update(kw)
        out[preset] = config(**merged)
    return out


# ------------------------------------------------------------------------------- composition
#: The refusal of a learner that trains on every task at once (a joint learner's default).
JOINT_REFUSAL = "trains on every task at once: there is nothing earlier to protect"
#: The refusal of a learner that changes itself rather than going through the plugin hooks.
OWN_WAY_REFUSAL = "changes the learner itself (its network or its training), not through the plugin hooks"


def refusal(spec: AlgorithmSpec) -> str | None:
    """Why the registry entry `spec` cannot be the learner of an `a+b` composition (None: it can):
    what its class declares (`PluginHost.refusal_reason`)."""
    c = spec.load()
    if not (isinstance(c, type) and issubclass(c, PluginHost)):
        return "is not built on the learner core's plugin hooks"
    return c.refusal_reason


def what_composes() -> str:
    """The registry's learners that take plugins and its plugins (with the models they fit), for
    a refusal's message: derived from the registry, never written by hand."""
    plugins = list_plugins()
    learners = []
    for n in list_algorithms():
        if n in plugins:
            continue
        try:
            if refusal(get_algorithm(n)) is None:
                learners.append(f"{n} ({get_algorithm(n).load().model})")
        except (ImportError, AttributeError, CompositionError):
            continue
    described = []
    for n in plugins:
        try:
            models = get_plugin(n).load().models
        except (ImportError, AttributeError):
            continue
        try:
            mixes = issubclass(cls := get_plugin(n).load(), ReplayPlugin) and cls.mixes_rows()
        except (ImportError, AttributeError):
            mixes = False
        described.append(f"{n} (learners that mix rows only)" if models is None and mixes
                         else n if models is None else f"{n} ({', '.join(models)} only)")
    return f"one learner of {', '.join(learners)} plus any plugins of {', '.join(described)}"


class PluginHost:
    """Mixin of a learner that runs `plugins` (a tuple of `Plugin` classes, in order).

    A learner class sets `model` (which plugins fit it) and `refusal_reason` (None: `compose` may
    give it plugins; else why not). `init_plugins()` at the end of the constructor makes the
    plugin objects; `run_plugins(hook)` calls a hook of each."""

    #: The plugins this learner runs, in order (`compose` sets them).
    plugins: ClassVar[tuple[type[Plugin], ...]] = ()
    #: Why this learner takes no plugins (None: it takes them), shown when a composition is refused.
    refusal_reason: ClassVar[str | None] = OWN_WAY_REFUSAL
    #: The model plugins see, declared by each learner (its tag); `Plugin.models` must name it.
    model: ClassVar[str] = ""
    #: True for a learner that mixes a replay's rows into its batch (`ReplayPlugin.replay_rows`);
    #: a learner that takes whole batches only refuses such a replay.
    mixes_replay_rows: ClassVar[bool] = False
    #: A class that trains on every task at once (there is nothing earlier to protect).
    joint: ClassVar[bool] = False
    #: Plugins the learner attaches itself, as its own config says (CoD's rehearsal), and why a
    #: composition may not add them again.
    builtin_plugins: ClassVar[tuple[type[Plugin], ...]] = ()
    builtin_why: ClassVar[str] = ""

    plugin_objects: list[Plugin]

    def init_plugins(self) -> None:
        self.plugin_objects = [p(self) for p in self.plugins]

    def plugin(self, name: str) -> Plugin:
        """The running plugin called `name` (e.g. `algo.plugin("ewc").importance`)."""
        for p in self.plugin_objects:
            if p.name == name:
                return p
        raise KeyError(f"{type(self).__name__} runs no plugin {name!r}; it runs "
                       f"{[p.name for p in self.plugin_objects] or 'none'}")

    def run_plugins(self, hook: str, *args: Any) -> None:
        for p in self.plugin_objects:
            getattr(p, hook)(*args)

    def plugin_penalty(self) -> torch.Tensor | None:
        """The sum of the plugins' penalties (None when none adds one)."""
        total = None
        for p in self.plugin_objects:
            term = p.penalty()
            if term is not None:
                total = term if total is None else total + term
        return total

    def plugin_batch_source(self) -> tuple[int, OfflineDataset] | None:
        """The first plugin's `batch_source` that names one (at most one plugin replays)."""
        for p in self.plugin_objects:
            source = p.batch_source()
            if source is not None:
                return source
        return None

    def plugin_after_backward(self) -> dict[str, float]:
        logs: dict[str, float] = {}
        for p in self.plugin_objects:
            logs.update(p.after_backward())
        return logs

    def plugin_after_step(self) -> dict[str, float]:
        logs: dict[str, float] = {}
        for p in self.plugin_objects:
            logs.update(p.after_step() or {})
        return logs

    def plugins_state(self) -> dict[str, Any]:
        return {p.name: p.extra_state() for p in self.plugin_objects}

    def load_plugins_state(self, state: dict[str, Any]) -> None:
        for p in self.plugin_objects:
            key = next((k for k in (p.name, *p.former_names) if k in state), p.name)
            p.load_extra_state(state[key])

    def plugins_kept_fraction(self) -> float:
        return float(sum(p.kept_data_fraction for p in self.plugin_objects))

    @classmethod
    def compose(cls, name: str, parts: Sequence[AlgorithmSpec | PluginSpec]) -> AlgorithmSpec:
        """The registry entry of `name` = "a+b+...": the one learner among `parts` (registry
        entries; `get_algorithm` puts a plugin's learner first when none is named) running the
        plugins of the other parts, in order, with one config holding every part's fields
        (`compose_config`). Refused with the reason when the learner declares one, two learners
        are named, a part is not a plugin, a plugin does not fit the learner, two parts both choose
        the replayed rows, or two parts share a setting."""
        learners = [p for p in parts if isinstance(p, AlgorithmSpec)]
        for spec in learners:
            why = refusal(spec)
            if why:
                raise CompositionError(f"{name}: {spec.name} {why}; what composes: {what_composes()}")
        if len(learners) > 1:
            raise CompositionError(f"{name}: {' and '.join(s.name for s in learners)} are two learners; "
                                   "name one learner and plugin methods")
        base_spec = learners[0]
        base = base_spec.load()
        plugins: list[type[Plugin]] = list(base.plugins)
        part_of = {p: base_spec.name for p in plugins}  # plugin -> the registry part naming it
        for part in parts:
            if part is base_spec:
                continue
            p = part.load()
            if not (isinstance(p, type) and issubclass(p, Plugin)):
                raise CompositionError(f"{name}: {part.name} is not a plugin of the learner core")
            if p in base.builtin_plugins:
                raise CompositionError(f"{name}: {part.name} does not fit the {base.model} learner: {base.builtin_why}")
            if p in plugins:
                raise CompositionError(f"{name}: {part.name} is named twice")
            if p.models is not None and base.model not in p.models:
                raise CompositionError(f"{name}: {part.name} does not fit the {base.model} learner"
                                       f"{': ' + p.models_why if p.models_why else ''}")
            if issubclass(p, ReplayPlugin) and p.mixes_rows() and not base.mixes_replay_rows:
                raise CompositionError(f"{name}: {part.name} mixes replayed rows into the batch, and the "
                                       f"{base.model} learner takes whole batches only (a batch_source replay)")
            plugins.append(p)
            part_of[p] = part.name
        replayers = [part_of[p] for p in plugins if issubclass(p, ReplayPlugin)]
        if len(replayers) > 1:
            raise CompositionError(f"{name}: {' and '.join(replayers)} both choose the replayed rows of a step; "
                                   "combine at most one replay method with others")
        added = [p for p in plugins if p not in base.plugins and p.Config is not None]
        title = "".join(part.title().replace("-", "") for part in name.split("+"))
        config = compose_config(f"{title}Config", base.Config, [p.Config for p in added], module=base.__module__,
                                owners=[part_of[p] for p in added], base_owner=base_spec.name)
        described = " + ".join(part_of[p] for p in plugins) or "nothing"
        learner = type(title, (base,), {"plugins": tuple(plugins), "Config": config, "__module__": base.__module__,
                                        "__doc__": f"{base.__name__} + {described} (composed)"})
        named = [p.strip() for p in name.split("+")]
        alone = [p for p in parts if not isinstance(p, AlgorithmSpec)]
        if base_spec.name not in named and len(alone) == 1:   # a plugin named alone: its own description
            description = f"{alone[0].describe().rstrip('.')} (a plugin, on {base_spec.name})"
        else:
            description = f"{base_spec.name} + {described}"
        return AlgorithmSpec(name, learner, dict(base_spec.overrides), description)


