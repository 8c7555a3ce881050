"""Checkpoints of the BC family written before the learner core's skeleton, read into today's
layout: the one place that knows the BC learner's past (tested in tests/test_baselines.py)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from corl_bench.learner import STATE_FORMAT


def upgrade_bc_state(state: dict[str, Any], plugin_names: Sequence[str]) -> dict[str, Any]:
    """A BC checkpoint with no format key (`policy`, `torch_gen`, and `extra` holding the plugins'
    states, or the one plugin's state flat from before there were plugins, or a subclass's own)
    in today's layout, for a learner running the plugins `plugin_names`; any other state as is."""
    if "format" in state:
        return state
    extra = state["extra"]
    if not plugin_names:
        plugins, own = {}, extra
    elif "plugins" in extra:
        plugins, own = extra["plugins"], {}
    else:
        plugins, own = {plugin_names[0]: extra}, {}
    rest = {k: v for k, v in state.items() if k not in ("policy", "torch_gen", "extra")}
    return {**rest, "format": STATE_FORMAT, "network": state["policy"],
            "generators": {"train_gen": state["torch_gen"]}, "plugins": plugins, "own": own}
