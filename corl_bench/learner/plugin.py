"""What a method author reads: the `Learner` protocol (every name a plugin may use of the learner
it rides on) and the `Plugin` base with its hooks, in the order the core calls them. Their
docstrings are the reference; docs/architecture.md says how the rest fits."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np
import torch

if TYPE_CHECKING:
    from corl_bench.data.dataset import OfflineDataset



# ------------------------------------------------------------------------------------- plugins
class Learner(Protocol):
    """What a plugin may use of the learner it rides on (both models provide all of it)."""

    config: Any
    seed: int
    task: int                 # the task being trained (the last one begun)
    step_in_task: int         # updates since it began
    torch_device: torch.device
    np_rng: np.random.Generator     # the learner's data-order generator (batches, rehearsal choices)
    train_gen: torch.Generator      # the learner's training-noise generator
    network: torch.nn.Module        # the trained network (what regularizers hold and A-GEM projects)
    optimizer: torch.optim.Optimizer

    def importance(self, kind: str, i: int, data: OfflineDataset, samples: int,
                   chunk: int) -> dict[str, torch.Tensor]:
        """Per-parameter importance of task i, keyed like `network.named_parameters()`:
        'fisher' (empirical diagonal Fisher of the training loss), 'fisher-exact' (under the
        model's own Gaussian, where it has one) or 'mas' (sensitivity of the squared output norm),
        each the mean over `samples` rows of task i's data, `chunk` per-sample gradients at a time."""
        ...

    def memory_loss(self, memory: Any, n: int) -> tuple[torch.Tensor, Any]:
        """(differentiable training loss of the current network on `n` rows drawn uniformly from
        `memory`, a `corl_bench.rehearsal.RehearsalBuffer`, those rows): A-GEM's reference gradient."""
        ...


class Plugin:
    """A continual-learning method as a plugin of a learner (`PluginHost`), and a registry entry of
    its own (the `corl_bench.plugins` entry-point group, or `corl_bench.algorithms.register_plugin`).

    It sees the learner's hooks, keeps its own state (`extra_state`, saved under `name`), and reads
    its settings from the learner's config, which holds every field of its `Config` (a frozen
    dataclass of this plugin's own fields only, checked in its `__post_init__`)."""

    #: Name of the method inside a learner (the key of its state in the checkpoint).
    name: ClassVar[str] = ""
    #: Keys its state had in older checkpoints (still read).
    former_names: ClassVar[tuple[str, ...]] = ()
    #: A frozen dataclass of this method's own settings (None: it has none).
    Config: ClassVar[type | None] = None
    #: The registry name of the learner this plugin runs on when named alone (`ewc` = this learner
    #: with the plugin); a registration (`PluginSpec.learner`) may say it instead.
    learner: ClassVar[str] = ""
    #: The models (`PluginHost.model`, each learner declares its own) this plugin can ride on;
    #: None: every model.
    models: ClassVar[tuple[str, ...] | None] = None
    #: Why not on the other models (shown when a composition is refused).
    models_why: ClassVar[str] = ""
    #: The field of `Config` holding the fraction of each finished task's episodes this method
    #: keeps (its memory, recorded in every run's config.json); None: it keeps no data.
    memory_field: ClassVar[str | None] = None
    #: Log keys that show this method at work: from the second task on, every update's logs hold
    #: at least one of them (which one may depend on the model).
    log_keys: ClassVar[tuple[str, ...]] = ()

    def __init__(self, learner: Any) -> None:
        self.learner = learner

    @property
    def config(self) -> Any:
        return self.learner.config

    @classmethod
    def preset_overrides(cls) -> dict[str, dict[str, Any]]:
        """This method's own fields per preset ({preset: {field: value}}), merged over the
        learner's preset by `merge_presets`; a field not in `Config` is refused there."""
        return {}

    @property
    def kept_data_fraction(self) -> float:
        """Fraction of each finished task's episodes this method keeps: its config's
        `memory_field` (known before training, so the run's config.json records it)."""
        if self.memory_field is None:
            return 0.0
        value = float(getattr(self.config, self.memory_field))
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{self.memory_field} = {value} is no fraction of each task's episodes (0 to 1)")
        return value

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "replays" in cls.__dict__:
            raise TypeError(f"{cls.__name__} sets `replays`: no flag makes a method replay; derive from "
                            "corl_bench.learner.ReplayPlugin instead")
        replay = any(k.__name__ == "ReplayPlugin" and k.__module__ == "corl_bench.learner.kinds" for k in cls.__mro__)
        if not replay and (overrides(cls, Plugin, "batch_source") or hasattr(cls, "replay_rows")):
            raise TypeError(f"{cls.__name__} chooses the rows of a step (batch_source or replay_rows) but is no "
                            "ReplayPlugin: derive from corl_bench.learner.ReplayPlugin, which makes the learner "
                            "use them")
        if cls.memory_field is not None:
            field = getattr(cls.Config, "__dataclass_fields__", {}).get(cls.memory_field)
            if field is None:
                raise TypeError(f"{cls.__name__}.memory_field {cls.memory_field!r} is not a field of its Config")
            if field.type not in (float, "float"):
                raise TypeError(f"{cls.__name__}.memory_field {cls.memory_field!r} must be a float field: the fraction "
                                "of each finished task's episodes kept (a memory of fixed size is no fraction)")

    def num_parameters(self) -> int:
        """Parameters of the networks this method adds (a generator, a dynamics model)."""
        return 0

    # hooks, in the order one task and one update call them (the learner's own hooks of the same
    # names, in `LearnerCore`, have the same signatures and call these)
    def on_begin_task(self, i: int, data: OfflineDataset) -> None:
        """Task i starts (not when its data is handed back after a resume). `data` is the task's
        `OfflineDataset`: D4RL-style arrays (`observations`, `actions`, `rewards`, ... in raw
        units), `sample_transitions(n, rng)`, `select_episodes(...)`, `normalizer()`."""

    def on_resume_task(self, i: int, data: OfflineDataset) -> None:
        """Task i's data is handed back after `load_state_dict`."""

    def before_update(self) -> None:
        """First thing in every update, before the batch is drawn."""

    def batch_source(self) -> tuple[int, OfflineDataset] | None:
        """Where this step's whole batch comes from instead of the current task's data: (task,
        data the learner samples with that task's condition and normalizer), or None."""
        return None

    def penalty(self) -> torch.Tensor | None:
        """A term added to the step's training loss (None: none)."""
        return None

    def after_backward(self) -> dict[str, float]:
        """Between `backward()` and the optimizer step: may change `.grad`; returns extra logs."""
        return {}

    def after_step(self) -> dict[str, float] | None:
        """Right after the optimizer step (a generative replay trains its generator here); may
        return extra logs."""

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        """Task i ends, with its data, before the learner releases it."""

    def extra_state(self) -> dict[str, Any]:
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        pass


def overrides(cls: type, base: type, hook: str) -> bool:
    """True when `cls` implements `hook` itself rather than inheriting `base`'s."""
    return getattr(cls, hook, None) is not getattr(base, hook, None)
