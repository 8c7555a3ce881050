"""`LearnerCore`: what both models inherit (the plugin host, the per-task I/O, the task book, the
random streams, the one `begin_task` / `end_task`, the one `update()` and the one checkpoint
skeleton)."""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from corl_bench.algorithms import (
    Algorithm,
    StreamInfo,
)
from corl_bench.learner.compose import PluginHost, merge_presets
from corl_bench.learner.taskio import TaskBook, TaskIO

if TYPE_CHECKING:
    from corl_bench.data.dataset import OfflineDataset
    from corl_bench.tasks import TaskSpec



# -------------------------------------------------------------------------------- the core
#: The layout of `LearnerCore.state_dict` (1 to 3 were the planner's own layouts before the one
#: skeleton; the BC learner's had no format key; each model's `upgrade_state` still reads them).
STATE_FORMAT = 4


def _tensors(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in sd.items()}


class LearnerCore(PluginHost, Algorithm):
    """The learner core both models inherit: the plugin host, the per-task I/O (`io`), the task
    book (`book`), the random streams (`init_rngs`: `np_rng`, `train_gen`), the one `begin_task`
    / `end_task`, the one `update()`, the one checkpoint skeleton (`state_dict`) and the one way
    presets are made (`presets`). A model builds `network` and `optimizer` in its constructor,
    ends it with `init_plugins()`, and implements `backward(source)`; its small hooks are
    `check_task_data`, `fit_task`, `after_task`, `learner_presets`, `learning_rate`,
    `after_optimizer_step`, `finish_update`, `torch_generators`, `own_state` / `load_own_state`,
    `check_state` and `upgrade_state`."""

    network: torch.nn.Module
    optimizer: torch.optim.Optimizer
    np_rng: np.random.Generator
    train_gen: torch.Generator

    def __init__(self, info: StreamInfo, config: Any, *, device: str = "cpu", seed: int = 0) -> None:
        super().__init__(info, config, device=device, seed=seed)
        self.torch_device = torch.device(device)
        self.io = TaskIO(info)
        self.normalizers = self.io.normalizers
        self.book = TaskBook(joint=self.joint)
        #: rows trained on that a replay chose (a `batch_source` step counts its whole batch), since
        #: this object was made: not logged and not checkpointed, what shows a replay at work
        self.replayed_rows = 0

    def init_rngs(self, np_seed: int, train_seed: int) -> None:
        """The learner's data-order generator `np_rng` and training-noise generator `train_gen`
        (both saved with every checkpoint, with any others `torch_generators` names)."""
        self.np_rng = np.random.default_rng(int(np_seed))
        self.train_gen = torch.Generator(device=self.torch_device).manual_seed(int(train_seed))

    def torch_generators(self) -> dict[str, torch.Generator]:
        """The torch generators a checkpoint keeps, by name (a model adds its own, e.g. sampling)."""
        return {"train_gen": self.train_gen}

    # ---------------------------------------------------------------------- presets
    @classmethod
    def learner_presets(cls) -> dict[str, dict[str, Any]]:
        """This model's field values per preset (`smoke`, `cpu`, `paper`, ...) over its config's
        defaults; the plugins' values are merged over them (`presets`)."""
        return {"smoke": {}, "cpu": {}, "paper": {}}

    @classmethod
    def presets(cls) -> dict[str, Any]:
        return merge_presets(cls.Config, cls.learner_presets(), cls.plugins, cls.__name__)

    @property
    def trains_jointly(self) -> bool:
        return type(self).joint

    @property
    def kept_data_fraction(self) -> float:
        """Fraction of each finished task's episodes kept for later tasks (the memory budget):
        1.0 for a joint learner, which holds all data; else the sum of its plugins' memories."""
        if self.trains_jointly:
            return 1.0
        return float(min(1.0, self.plugins_kept_fraction()))

    # ---------------------------------------------------------------------- tasks
    def begin_task(self, i: int, task: TaskSpec | None, data: OfflineDataset) -> None:
        """Attach task `i`'s data; when it starts now, fit what the model keeps per task
        (`fit_task`) and run the plugins' `on_begin_task`; for a task in progress (a resume,
        before or after `load_state_dict`) only re-attach the data (`TaskBook`)."""
        self.io.check_data(i, data)
        self.check_task_data(i, data)
        if not self.book.begin(i, data):
            self.on_resume_task(i, data)
            return
        self.fit_task(i, data)
        self.on_begin_task(i, data)

    def end_task(self, i: int, task: TaskSpec | None, data: OfflineDataset) -> None:
        """The plugins' `on_end_task` (anchors, importances, memories), the model's `after_task`,
        then task `i`'s data is released."""
        self.on_end_task(i, data)
        self.after_task(i)
        self.book.end(i)

    def check_task_data(self, i: int, data: OfflineDataset) -> None:
        """Refuse data this model cannot train on (the planner: no episode as long as its window)."""

    def fit_task(self, i: int, data: OfflineDataset) -> None:
        """Task `i` starts: fit its normalizer (and whatever else the model keeps per task)."""
        self.io.fit(i, data.normalizer())

    def after_task(self, i: int) -> None:
        """After the plugins' end of task `i` (the planner's EMA copies)."""

    # ---------------------------------------------------------------- hooks (a method may override)
    def on_begin_task(self, i: int, data: OfflineDataset) -> None:
        """Task `i` starts (not when it is re-attached after a resume): the plugins' hook."""
        self.run_plugins("on_begin_task", i, data)

    def on_resume_task(self, i: int, data: OfflineDataset) -> None:
        """Task `i`'s data is handed back after `load_state_dict`: the plugins' hook."""
        self.run_plugins("on_resume_task", i, data)

    def on_end_task(self, i: int, data: OfflineDataset) -> None:
        """Task `i` ends, with its data, before it is released: the plugins' hook."""
        self.run_plugins("on_end_task", i, data)

    def before_update(self) -> None:
        """The start of every update, before the batch is drawn (PackNet prunes here)."""
        self.run_plugins("before_update")

    def penalty(self) -> torch.Tensor | None:
        """The term `backward` adds to the step's loss: the plugins' penalties (VCL: its KL)."""
        return self.plugin_penalty()

    def after_backward(self) -> dict[str, float]:
        """Between backward and the optimizer step: may change `.grad` (A-GEM projects, PackNet
        masks); returns extra logs."""
        return self.plugin_after_backward()

    def after_step(self) -> dict[str, float] | None:
        """Right after the optimizer step (a generative replay trains its generator here)."""
        return self.plugin_after_step()

    # ---------------------------------------------------------------------------- the update
    def update(self) -> dict[str, float]:
        """One optimizer step, in the one order every model and plugin sees:

            before_update()                   # plugins, PackNet's pruning
            source = plugin_batch_source()    # rehearsal: the whole batch from an earlier task
            zero_grad; logs, step = backward(source)   # the model: batch, loss + penalty(), backward
            after_backward()                  # A-GEM's projection, PackNet's masks
            learning rate; optimizer.step(); after_step()
            book.step(); after_optimizer_step()        # the counters, then the EMA
        """
        self.book.check_ready()
        self.before_update()
        source = self.plugin_batch_source()
        if source is not None:
            self.replayed_rows += int(self.config.batch_size)
        self.optimizer.zero_grad(set_to_none=True)
        logs, step = self.backward(source)
        extra = dict(self.after_backward())
        lr = self.learning_rate()
        if lr is not None:
            for group in self.optimizer.param_groups:
                group["lr"] = lr
        self.optimizer.step()
        extra.update(self.after_step() or {})
        self.book.step()
        self.after_optimizer_step()
        logs.update({k: float(v) for k, v in extra.items()})
        return self.finish_update(step, logs)

    def backward(self, source: tuple[int, OfflineDataset] | None) -> tuple[dict[str, float], Any]:
        """Draw this step's batch (from `source` when a plugin names one, else the task in
        progress), add `penalty()` to the loss and backpropagate; returns the step's logs and
        what `finish_update` gets (the BC batch, the planner's windows)."""
        raise NotImplementedError(f"{type(self).__name__} implements no backward()")

    def learning_rate(self) -> float | None:
        """This step's learning rate (None: leave the optimizer's as it is)."""
        return None

    def after_optimizer_step(self) -> None:
        """After the step counters advance (the planner's EMA)."""

    def finish_update(self, step: Any, logs: dict[str, float]) -> dict[str, float]:
        """The step's logs, after anything the model trains beside its network (DD's inverse dynamics)."""
        return logs

    # ---------------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        """The one checkpoint skeleton: network, optimizer, random streams, per-task I/O, task
        book, each plugin's state under its name, and the model's own (`own_state`); tensors,
        arrays and plain values only."""
        return {
            "format": STATE_FORMAT,
            "network": _tensors(self.network.state_dict()),
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "np_rng": copy.deepcopy(self.np_rng.bit_generator.state),
            "generators": {n: g.get_state().clone() for n, g in self.torch_generators().items()},
            **self.io.state_dict(),
            **self.book.state_dict(),
            "plugins": self.plugins_state(),
            "own": self.own_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore `state_dict()` (or an older layout, through `upgrade_state`); data handed over
        by `begin_task` before this call is kept, and the tasks in progress are resumed."""
        state = self.upgrade_state(state)
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"unknown {type(self).__name__} state format {state.get('format')!r}")
        self.check_state(state)
        self.network.load_state_dict(state["network"])
        self.load_own_state(state["own"])
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))  # never alias the caller's tensors
        self.np_rng.bit_generator.state = copy.deepcopy(state["np_rng"])
        for n, g in self.torch_generators().items():
            g.set_state(state["generators"][n].cpu())
        self.io.load_state_dict(state)
        self.book.load_state_dict(state)
        self.load_plugins_state(state["plugins"])
        for i in sorted(self.data):
            self.on_resume_task(i, self.data[i])

    def own_state(self) -> dict[str, Any]:
        """What this model keeps beside the skeleton (an EMA, per-task values, a second network)."""
        return {}

    def load_own_state(self, state: dict[str, Any]) -> None:
        """Restore `own_state()`; runs after the network and before the optimizer is loaded."""

    def check_state(self, state: dict[str, Any]) -> None:
        """Refuse a checkpoint this learner cannot continue (another variant's), before loading."""

    def upgrade_state(self, state: dict[str, Any]) -> dict[str, Any]:
        """A checkpoint of an older layout in the current one (the current: unchanged)."""
        return state

    # ---------------------------------------------------------------------- counters
    @property
    def task(self) -> int:
        """The task being trained (the last one begun)."""
        return self.book.task

    @property
    def step_in_task(self) -> int:
        """Updates since that task began."""
        return self.book.step_in_task

    @property
    def total_steps(self) -> int:
        """Updates since the stream began (CoD's EMA warm-up counts these)."""
        return self.book.total_steps

    @property
    def data(self) -> dict[int, OfflineDataset]:
        """The data of the tasks in progress (every begun task's for a joint learner)."""
        return self.book.data
