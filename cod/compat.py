"""Checkpoints of the planner family written in older layouts (formats 1 to 3, before the learner
core's skeleton), read into today's: the one place that knows the planner's past, so the agent
reads as the planner alone. Tested on the old formats (tests/test_cod.py)."""

from __future__ import annotations

from typing import Any

from corl_bench.learner import STATE_FORMAT

#: The planner's own checkpoint layouts before the learner core's skeleton (`upgrade_state` reads
#: them): 3 the rehearsal buffer in the plugins' state; 2 the task book's counters; 1 neither.
OLD_FORMATS = (1, 2, 3)


#: What a legacy checkpoint (formats 1 to 3) held at its top level for the skeleton; the rest of
#: its keys were the planner's own (`own_state`).
_LEGACY_SKELETON = ("format", "model", "optimizer", "rng", "train_gen", "sample_gen", "normalizers", "data_low",
                    "data_high", "task", "step_in_task", "total_steps", "active_tasks", "plugins", "buffer",
                    "task_open", "global_step")


def config_record_without_variant_flags(record: dict[str, Any], joint: bool, lora: bool,
                                        fields: set[str]) -> dict[str, Any]:
    """A config record of a checkpoint written while `multitask` and `lora` were flags of one
    config (formats 1 to 3), as the variant classes' configs have it now: the flags dropped once
    they agree with this planner (`joint`, `lora`), `lora_rank` kept only where the config has it.
    A checkpoint of another variant is refused."""
    record = dict(record)
    saved_joint, saved_lora = bool(record.pop("multitask", joint)), bool(record.pop("lora", lora))
    if (saved_joint, saved_lora) != (joint, lora):
        raise ValueError(f"checkpoint of another variant (multitask={saved_joint}, lora={saved_lora}) than this "
                         f"planner's (multitask={joint}, lora={lora})")
    if "lora_rank" not in fields:
        record.pop("lora_rank", None)
    return current_config_record(record, fields)


def upgrade_planner_state(state: dict[str, Any], *, joint: bool, fields: set[str],
                          rehearsal_name: str | None) -> dict[str, Any]:
    """A checkpoint of the planner's own layouts (formats 1 to 3) in today's: format 1 had no task
    book (task, task_open, global_step), formats 1 and 2 kept the rehearsal buffer at the top level
    (moved under `rehearsal_name`, the running rehearsal plugin, if any), and all three kept
    `multitask` and `lora` in the config (`fields`: today's config fields; a config with
    `lora_rank` is a LoRA planner's). Any other state is returned as it is."""
    fmt = state.get("format")
    if fmt not in OLD_FORMATS:
        return state
    plugins = dict(state.get("plugins", {}))
    book = {k: state[k] for k in ("task", "step_in_task", "total_steps", "active_tasks") if k in state}
    if fmt == 1:  # before the task book: one open task, or every begun one (multitask)
        task = int(state["task"])
        open_tasks = list(range(task + 1)) if joint else [task]
        book.update(total_steps=state["global_step"], active_tasks=open_tasks if state["task_open"] else [])
    if fmt in (1, 2) and rehearsal_name is not None:  # the buffer was the planner's own
        plugins[rehearsal_name] = {"buffer": state["buffer"]}
    own = {k: v for k, v in state.items() if k not in _LEGACY_SKELETON}
    own["config"] = config_record_without_variant_flags(own["config"], joint, "lora_rank" in fields, fields)
    io = {k: state[k] for k in ("normalizers", "data_low", "data_high") if k in state}
    generators = {"train_gen": state["train_gen"], "sample_gen": state["sample_gen"]}
    return {"format": STATE_FORMAT, "network": state["model"], "optimizer": state["optimizer"],
            "np_rng": state["rng"], "generators": generators, **io, **book, "plugins": plugins, "own": own}


#: Fields the configs of cod-multitask and cod-lora carried, unused, until their rehearsal was
#: declared where it means something (the sequential planner's `CoDConfig` alone).
_FORMER_REHEARSAL_FIELDS = ("rehearsal", "rehearsal_every", "rehearsal_fraction", "rehearsal_where")


def current_config_record(record: dict[str, Any], fields: set[str]) -> dict[str, Any]:
    """A checkpoint's config record without the rehearsal fields this planner's config no longer has."""
    return {k: v for k, v in record.items() if k in fields or k not in _FORMER_REHEARSAL_FIELDS}
