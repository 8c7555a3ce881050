"""Streams: contents, order, settings, lazy loading, custom streams."""

from __future__ import annotations

import numpy as np
import pytest

import corl_bench
from corl_bench.data.format import write_dataset
from corl_bench.naming import UnknownNameError
from tests.conftest import make_synthetic

CW10 = ["hammer-v3", "push-wall-v3", "faucet-close-v3", "push-back-v3", "stick-pull-v3",
        "handle-press-side-v3", "push-v3", "shelf-place-v3", "window-close-v3", "peg-unplug-side-v3"]


def test_named_streams():
    assert {"cw10", "cw20", "cw10-ord2", "cw10-ord3", "cw4", "ant-dir-4", "cheetah-dir-2", "ticorl-push",
            "dicorl-4"} <= set(corl_bench.list_streams())
    s = corl_bench.make_stream("cw10")
    assert s.task_names == CW10 and s.setting == "mixed" and set(s.qualities) == {"expert"}
    assert corl_bench.make_stream("cw20").task_names == CW10 + CW10
    cw4 = corl_bench.make_stream("cw4")
    assert cw4.task_names == CW10[:4] and set(cw4.qualities) == {"medium"}
    ant = corl_bench.make_stream("ant-dir-4")
    assert ant.task_names == ["ant-dir-10", "ant-dir-15", "ant-dir-19", "ant-dir-25"] and ant.setting == "CICORL"
    assert ant.metric == "return"
    assert corl_bench.make_stream("cw10-ord3").task_names[0] == "stick-pull-v3"
    assert corl_bench.make_stream("ticorl-push").setting == "TICORL"
    assert corl_bench.make_stream("dicorl-4").setting == "DICORL"
    info = s.info()
    assert info.conditions.shape == (10, 50) and len({tuple(c) for c in info.conditions}) == 10


def test_unknown_stream():
    with pytest.raises(UnknownNameError, match="cw10"):
        corl_bench.make_stream("cw11")


def test_custom_stream_order_and_quality():
    s = corl_bench.make_stream(["push-v3", "reach-v3", "door-open-v3"], quality="medium", setting="DICORL")
    assert s.task_names == ["push-v3", "reach-v3", "door-open-v3"] and s.setting == "DICORL"
    a = corl_bench.make_stream(["push-v3", "reach-v3", "door-open-v3"], order_seed=1)
    b = corl_bench.make_stream(["push-v3", "reach-v3", "door-open-v3"], order_seed=1)
    assert a.task_names == b.task_names and sorted(a.task_names) == sorted(s.task_names)
    with pytest.raises(ValueError, match="different dimensions"):
        corl_bench.make_stream(["push-v3", "ant-dir-10"])


def test_lazy_loading(isolated_cache):
    s = corl_bench.make_stream(["push-v3", "reach-v3"])
    write_dataset(make_synthetic(task="push-v3", obs_dim=39, act_dim=4),
                  isolated_cache / "datasets" / "push-v3" / "expert.hdf5")
    first = s[0].dataset()  # only the first task's file exists: loading is lazy
    assert first.obs_dim == 39 and first is s[0].dataset()
    with pytest.raises(FileNotFoundError, match="corl-collect --env reach-v3"):
        s[1].dataset()
    assert np.array_equal([e.index for e in s], [0, 1])


def test_one_task_and_comma_joined_names_are_streams():
    one = corl_bench.make_stream("faucet-close-v3")
    assert one.task_names == ["faucet-close-v3"] and one.name == "faucet-close-v3" and len(one) == 1
    assert one.qualities == ["expert"] and one.setting == "mixed"
    assert corl_bench.make_stream("faucet-close-v3", quality="medium").qualities == ["medium"]
    two = corl_bench.make_stream("push-v3,window-close-v3")
    assert two.task_names == ["push-v3", "window-close-v3"] and two.name == "push-v3,window-close-v3"
    assert corl_bench.make_stream("ant-dir-10").setting == "CICORL"
    with pytest.raises(UnknownNameError, match="faucet-close-v3"):
        corl_bench.make_stream("faucet-clos-v3")
    with pytest.raises(UnknownNameError, match="unknown stream .rech-v3."):
        corl_bench.make_stream("push-v3,rech-v3")
