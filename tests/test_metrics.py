"""Every metric against numbers worked out by hand (in the comments) on small matrices and curves."""

from __future__ import annotations

import math

import numpy as np
import pytest

from corl_bench import metrics as m

# A 3-task stream. Row 0: before training; row k + 1: after training task k.
R3 = np.array([
    [0.1, 0.2, 0.0],  # before (R[0, 0] = 0.1 must be ignored by FT: p_0(-1) = 0)
    [0.8, 0.4, 0.1],  # after task 0
    [0.6, 0.9, 0.3],  # after task 1
    [0.5, 0.7, 1.0],  # after task 2
])


def test_final_performance_hand():
    # P = (0.5 + 0.7 + 1.0) / 3 = 2.2 / 3
    assert m.final_performance(R3) == pytest.approx(2.2 / 3)
    np.testing.assert_allclose(m.final_performance_per_task(R3), [0.5, 0.7, 1.0])


def test_forgetting_hand():
    # F_0 = 0.8 - 0.5 = 0.3; F_1 = 0.9 - 0.7 = 0.2; F_2 = 1.0 - 1.0 = 0; F = 0.5 / 3
    np.testing.assert_allclose(m.forgetting_per_task(R3), [0.3, 0.2, 0.0], atol=1e-12)
    assert m.forgetting(R3) == pytest.approx(0.5 / 3)


def test_forward_transfer_hand_measured_p0_and_tdgr_convention():
    # without start evaluations p_i(start) is the matrix's R[i, i]: p_0 = R[0, 0] = 0.1 (measured)
    # AUC_0 = (0.1 + 0.8) / 2 = 0.45 -> FT_0 = (0.45 - 0.5) / 0.5 = -0.1
    # AUC_1 = (R[1,1] + R[2,1]) / 2 = (0.4 + 0.9) / 2 = 0.65 -> FT_1 = 0.3
    # AUC_2 = (R[2,2] + R[3,2]) / 2 = (0.3 + 1.0) / 2 = 0.65 -> FT_2 = 0.3
    np.testing.assert_allclose(m.forward_transfer_per_task(R3), [-0.1, 0.3, 0.3], atol=1e-12)
    assert m.forward_transfer(R3) == pytest.approx(0.5 / 3)
    # t-DGR's convention p_0 := 0: AUC_0 = (0 + 0.8) / 2 = 0.4 -> FT_0 = -0.2 (NOT (0.1 + 0.8) / 2)
    np.testing.assert_allclose(m.forward_transfer_per_task(R3, ft_p0="zero"), [-0.2, 0.3, 0.3], atol=1e-12)
    assert m.forward_transfer(R3, ft_p0="zero") == pytest.approx(0.4 / 3)
    R = R3.copy()
    R[0, 0] = 0.9  # under p_0 := 0, R[0, 0] has no influence at all
    assert m.forward_transfer(R, ft_p0="zero") == pytest.approx(0.4 / 3)
    R[0, :] = np.nan  # the "before" row may be missing altogether
    assert m.forward_transfer(R, ft_p0="zero") == pytest.approx(0.4 / 3)
    with pytest.raises(ValueError, match=r"missing for positions \[0\]"):
        m.forward_transfer(R)  # measured p_0 needs a value
    with pytest.raises(ValueError, match="ft_p0"):
        m.forward_transfer(R3, ft_p0="none")


def test_forward_transfer_from_start_evaluations():
    # p_i(start) measured after begin_task(i): [0.3, 0.6, 0.0] (not the matrix's [0.1, 0.4, 0.3])
    # FT_i = p_i(start) + p_i(i) - 1 = [0.3 + 0.8 - 1, 0.6 + 0.9 - 1, 0 + 1 - 1] = [0.1, 0.5, 0.0]
    start = [0.3, 0.6, 0.0]
    np.testing.assert_allclose(m.forward_transfer_per_task(R3, start), [0.1, 0.5, 0.0], atol=1e-12)
    assert m.forward_transfer(R3, start) == pytest.approx(0.2)
    np.testing.assert_allclose(m.forward_transfer_per_task(R3, start, ft_p0="zero"), [-0.2, 0.5, 0.0], atol=1e-12)
    # P + FT - F = 2.2/3 + 0.2 - 0.5/3 = 0.7667
    assert m.total_score(R3, start) == pytest.approx(2.2 / 3 + 0.2 - 0.5 / 3)
    with pytest.raises(ValueError, match="one value per position"):
        m.forward_transfer(R3, [0.1, 0.2])
    # FT_i can never exceed p_i(start): an FT near 1 needs near-perfect zero-shot success
    rng = np.random.default_rng(0)
    for _ in range(20):
        R = rng.uniform(size=(5, 4))
        st = rng.uniform(size=4)
        assert np.all(m.forward_transfer_per_task(R, st) <= st + 1e-12)


def test_one_task_stream():
    R = np.array([[0.3], [0.9]])
    assert m.final_performance(R) == pytest.approx(0.9)
    assert m.forgetting(R) == 0.0
    assert m.forward_transfer(R) == pytest.approx((0.6 - 0.5) / 0.5)  # (0.3 + 0.9) / 2 = 0.6
    assert m.forward_transfer(R, ft_p0="zero") == pytest.approx((0.45 - 0.5) / 0.5)  # (0 + 0.9) / 2 = 0.45
    assert math.isnan(m.backward_transfer(R))


def test_repeated_tasks_are_positional():
    # CW20-like stream [A, B, A, B]: A sits at positions 0 and 2, B at 1 and 3.
    # Positions 0 and 2 (the same task) get different numbers: nothing is merged by name.
    R = np.array([
        [0.0, 0.0, 0.0, 0.0],
        [1.0, 0.2, 0.9, 0.1],  # after position 0 (A): A evaluated at both columns 0 and 2
        [0.5, 1.0, 0.6, 0.8],
        [0.7, 0.4, 1.0, 0.3],
        [0.6, 0.9, 0.8, 1.0],
    ])
    # F = [1.0-0.6, 1.0-0.9, 1.0-0.8, 1.0-1.0] = [0.4, 0.1, 0.2, 0.0], mean 0.175
    np.testing.assert_allclose(m.forgetting_per_task(R), [0.4, 0.1, 0.2, 0.0], atol=1e-12)
    assert m.forgetting(R) == pytest.approx(0.175)
    # AUC = [(0+1)/2, (0.2+1)/2, (0.6+1)/2, (0.3+1)/2] = [0.5, 0.6, 0.8, 0.65]
    # FT  = [0.0, 0.2, 0.6, 0.3], mean 0.275
    np.testing.assert_allclose(m.forward_transfer_per_task(R), [0.0, 0.2, 0.6, 0.3], atol=1e-12)
    # P = (0.6 + 0.9 + 0.8 + 1.0) / 4 = 0.825; total = 0.825 + 0.275 - 0.175 = 0.925
    assert m.final_performance(R) == pytest.approx(0.825)
    assert m.total_score(R) == pytest.approx(0.925)
    out = m.compute_all(R, "success")
    assert len(out["per_task"]["ft"]) == 4 and out["n_tasks"] == 4


@pytest.mark.parametrize("bad", [np.zeros((3, 3)), np.zeros((4,)), np.zeros((1, 0))])
def test_bad_shapes_rejected(bad):
    with pytest.raises(ValueError, match="shape"):
        m.final_performance(bad)


def test_missing_cell_rejected():
    R = R3.copy()
    R[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"\(1, 1\)"):
        m.forgetting(R)


# ----------------------------------------------------------------------------- curves

def _two_task_curves():
    """Two positions, Delta = 100, evaluations every 25 steps of both positions."""
    rows = []
    # training position 0 (steps 25..100): task 0 climbs, task 1 stays low
    for s, v0, v1 in [(25, 0.2, 0.0), (50, 0.4, 0.1), (75, 0.8, 0.0), (100, 1.0, 0.1)]:
        rows += [(s, 0, 0, v0), (s, 0, 1, v1)]
    # training position 1 (steps 125..200): task 0 is forgotten, task 1 climbs
    for s, v0, v1 in [(125, 0.9, 0.5), (150, 0.8, 0.5), (175, 0.7, 1.0), (200, 0.6, 1.0)]:
        rows += [(s, 1, 0, v0), (s, 1, 1, v1)]
    rng = np.random.default_rng(3)
    rows = [rows[i] for i in rng.permutation(len(rows))]  # order of rows must not matter
    step, train, ev, val = (np.array(c) for c in zip(*rows, strict=True))
    return {"step": step, "train_task": train, "eval_task": ev, "value": val}


def test_curve_aucs_hand():
    # AUC_0 = mean(0.2, 0.4, 0.8, 1.0) = 0.6 ; AUC_1 = mean(0.5, 0.5, 1.0, 1.0) = 0.75
    np.testing.assert_allclose(m.curve_aucs(_two_task_curves()), [0.6, 0.75])


def test_cw_forgetting_and_performance_hand():
    c = _two_task_curves()
    # Continual World averages the last 5 logged evaluations of a window:
    # end of own training: task 0 mean(0.2, 0.4, 0.8, 1.0) = 0.6 (its window has only 4),
    #                      task 1 mean(0.5, 0.5, 1.0, 1.0) = 0.75
    # final (the last window, steps 125..200; step 100 belongs to window 0 and must not count):
    #   task 0 mean(0.9, 0.8, 0.7, 0.6) = 0.75, task 1 mean(0.5, 0.5, 1, 1) = 0.75
    np.testing.assert_allclose(m.cw_end_of_training(c), [0.6, 0.75])
    np.testing.assert_allclose(m.cw_final_per_task(c), [0.75, 0.75])
    np.testing.assert_allclose(m.cw_forgetting_per_task(c), [-0.15, 0.0], atol=1e-12)  # the last is 0
    assert m.cw_forgetting(c) == pytest.approx(-0.075)
    assert m.cw_performance(c) == pytest.approx(0.75)
    # the last evaluation only: end of own training 1.0 and 1.0, final 0.6 and 1.0
    np.testing.assert_allclose(m.cw_forgetting_per_task(c, last=1), [0.4, 0.0], atol=1e-12)
    assert m.cw_performance(c, last=1) == pytest.approx(0.8)


def test_cw_forward_transfer_hand():
    # reference AUCs 0.2 and 0.9:
    # FT_0 = (0.6 - 0.2) / (1 - 0.2) = 0.5 ; FT_1 = (0.75 - 0.9) / (1 - 0.9) = -1.5
    aucs = m.curve_aucs(_two_task_curves())
    np.testing.assert_allclose(m.cw_forward_transfer(aucs, [0.2, 0.9]), [0.5, -1.5])
    assert m.cw_forward_transfer(0.6, 0.2) == pytest.approx(0.5)
    assert math.isnan(m.cw_forward_transfer(0.6, 1.0))  # a perfect reference: undefined
    out = m.compute_all(np.array([[0, 0], [1.0, 0.1], [0.6, 1.0]]), "success",
                        curves=_two_task_curves(), reference_aucs=[0.2, 0.9])
    assert out["cw_ft"] == pytest.approx(-0.5) and out["cw_ft_tasks"] == 2
    # against the constant reference 0.5 instead: FT = [(0.6 - 0.5) / 0.5, (0.75 - 0.5) / 0.5], mean 0.35
    assert out["cw_ft_half"] == pytest.approx(0.35)
    np.testing.assert_allclose(out["per_task"]["cw_ft"], [0.5, -1.5])
    # a perfect reference for position 1: its FT_1 is undefined, the mean is over position 0 alone
    part = m.compute_all(np.array([[0, 0], [1.0, 0.1], [0.6, 1.0]]), "success",
                         curves=_two_task_curves(), reference_aucs=[0.2, 1.0])
    assert part["cw_ft"] == pytest.approx(0.5) and part["cw_ft_tasks"] == 1
    assert math.isnan(part["per_task"]["cw_ft"][1])
    none = m.compute_all(np.array([[0, 0], [1.0, 0.1], [0.6, 1.0]]), "success",
                         curves=_two_task_curves(), reference_aucs=[1.0, 1.0])
    assert math.isnan(none["cw_ft"]) and none["cw_ft_tasks"] == 0
    # a missing reference is missing data, not 0/0: the mean stays undefined
    missing = m.compute_all(np.array([[0, 0], [1.0, 0.1], [0.6, 1.0]]), "success",
                            curves=_two_task_curves(), reference_aucs=[0.2, float("nan")])
    assert math.isnan(missing["cw_ft"]) and missing["cw_ft_tasks"] == 2
    # the paper's FT of the same run is a different number under a different name:
    # AUC = [(0 + 1)/2, (0.1 + 1)/2] = [0.5, 0.55] -> FT = [0, 0.1], mean 0.05
    assert out["ft"] == pytest.approx(0.05)
    assert out["cw_forgetting"] == pytest.approx(-0.075) and out["cw_performance"] == pytest.approx(0.75)


def test_curve_aucs_repeated_task_positions():
    # positions 0 and 2 are the same task name; each is its own window
    c = {"step": [10, 10, 20, 30, 30], "train_task": [0, 0, 1, 2, 2],
         "eval_task": [0, 2, 1, 2, 0], "value": [0.4, 0.9, 0.5, 0.7, 0.1]}
    np.testing.assert_allclose(m.curve_aucs(c), [0.4, 0.5, 0.7])
    # final values come from the last window (2) alone: task 0 at step 30 = 0.1, task 2 = 0.7;
    # position 1 is not evaluated there, so it has no final value (not its window-1 point)
    np.testing.assert_allclose(m.cw_final_per_task(c, last=1), [0.1, np.nan, 0.7])
    np.testing.assert_allclose(m.cw_final_per_task(c), [0.1, np.nan, 0.7])
    # an untrained point (train_task -1, the evaluation before any training) is in no window
    c2 = {k: [*v, x] for k, v, x in zip(c, c.values(), (0, -1, 0, 0.0))}
    np.testing.assert_allclose(m.curve_aucs(c2), [0.4, 0.5, 0.7])
    np.testing.assert_allclose(m.cw_final_per_task(c2), [0.1, np.nan, 0.7])
    only_untrained = {"step": [5], "train_task": [-1], "eval_task": [0], "value": [1.0]}
    assert math.isnan(m.cw_final_per_task(only_untrained, 1)[0])
    assert math.isnan(m.cw_end_of_training({"step": [5], "train_task": [-1], "eval_task": [0], "value": [1.0]},
                                           1)[0])


# ----------------------------------------------------------------------------- seeds

def test_aggregate_hand():
    agg = m.aggregate([0.6, 0.8])
    # mean 0.7; std with ddof = 1: sqrt(((0.1)^2 + (0.1)^2) / 1) = 0.141421...
    assert agg.mean == pytest.approx(0.7)
    assert agg.std == pytest.approx(math.sqrt(0.02))
    assert agg.ci[0] <= agg.mean <= agg.ci[1]
    single = m.aggregate([0.5])
    assert single == (0.5, 0.0, (0.5, 0.5))


def test_bootstrap_deterministic_and_contains_mean():
    v = np.array([0.2, 0.5, 0.9, 0.4, 0.6])
    a = m.bootstrap_ci(v, 0.9, 2000, np.random.default_rng(7))
    b = m.bootstrap_ci(v, 0.9, 2000, np.random.default_rng(7))
    c = m.bootstrap_ci(v, 0.9, 2000, np.random.default_rng(8))
    assert a == b
    assert a != c
    assert a[0] < v.mean() < a[1]
    # the interval of a mean lies within the data's range, and a wider confidence is wider
    assert v.min() <= a[0] and a[1] <= v.max()
    wide = m.bootstrap_ci(v, 0.99, 2000, 7)
    assert wide[0] <= a[0] and wide[1] >= a[1] and (wide[1] - wide[0]) > (a[1] - a[0])
    with pytest.raises(ValueError):
        m.bootstrap_ci(v, 1.5)


# ----------------------------------------------------------------------------- compute_all

def test_ft_end_uses_the_success_after_each_tasks_training_twice():
    # R3's diagonal after training: p_0(0) = 0.8, p_1(1) = 0.9, p_2(2) = 1.0 -> 2 p - 1 = 0.6, 0.8, 1.0
    np.testing.assert_allclose(m.forward_transfer_end_per_task(R3), [0.6, 0.8, 1.0], atol=1e-12)
    out = m.compute_all(R3, "success")
    assert out["ft_end"] == pytest.approx(0.8) and out["ft_end"] != out["ft"] != out["ft_paper"]
    assert m.compute_all(R3, "return")["ft_end"] is None  # raw returns: no 0.5 reference


def test_ft_paper_restarts_its_start_value_at_each_pass_of_a_repeated_stream():
    from corl_bench.stream_defs import NAMED_STREAMS, pass_starts

    assert pass_starts(NAMED_STREAMS["cw20"][0]) == (10,)
    assert pass_starts(NAMED_STREAMS["cw10"][0]) == ()
    assert pass_starts(["a", "b", "a"]) == () and pass_starts(list("abababab")) == (2, 4, 6)
    # two passes of a 2-task stream: position 2 starts again from 0 instead of R[2][2] (= 0.6)
    R = np.array([[0.0, 0.0, 0.0, 0.0],
                  [0.8, 0.1, 0.8, 0.1],
                  [0.7, 0.9, 0.6, 0.9],
                  [0.9, 0.8, 0.9, 0.8],
                  [0.9, 0.9, 0.9, 0.95]])
    np.testing.assert_allclose(m.paper_start_values(R), [0.0, 0.1, 0.6, 0.8])
    np.testing.assert_allclose(m.paper_start_values(R, [2]), [0.0, 0.1, 0.0, 0.8])
    plain, again = m.compute_all(R, "success"), m.compute_all(R, "success", paper_restarts=[2])
    assert again["ft_paper_restarts"] == [2] and plain["ft_paper_restarts"] == []
    assert again["ft_paper"] == pytest.approx(plain["ft_paper"] - 0.6 / 4)
    assert again["per_task"]["ft_paper"][2] == pytest.approx(0.0 + 0.9 - 1)
    with pytest.raises(ValueError, match="outside"):
        m.paper_start_values(R, [0])


def test_compute_all_success_names():
    out = m.compute_all(R3, "success")
    assert out["performance"] == pytest.approx(2.2 / 3)
    assert out["forgetting"] == pytest.approx(0.5 / 3)
    assert out["ft"] == pytest.approx(0.5 / 3) and out["ft_p0"] == "measured"
    assert out["total_score"] == pytest.approx(2.2 / 3)
    assert out["bwt"] == pytest.approx(-0.25)
    assert "cw_ft" not in out  # no curves/reference: CW's FT is not invented
    np.testing.assert_allclose(out["per_task"]["ft"], [-0.1, 0.3, 0.3], atol=1e-12)
    np.testing.assert_allclose(out["per_task"]["start"], [0.1, 0.4, 0.3])
    assert out["matrix"] == R3.tolist()
    zero = m.compute_all(R3, "success", start=[0.3, 0.6, 0.0], ft_p0="zero")
    assert zero["ft_p0"] == "zero" and zero["ft"] == pytest.approx((-0.2 + 0.5 + 0.0) / 3)
    assert zero["per_task"]["start"] == [0.0, 0.6, 0.0]
    R = R3.copy()
    R[0] = np.nan
    unknown = m.compute_all(R, "success")  # p_0(start) unknown: FT undefined, P and F still there
    assert unknown["ft"] is None and unknown["total_score"] is None
    assert unknown["performance"] == pytest.approx(2.2 / 3)
    with pytest.raises(ValueError, match="metric_kind"):
        m.compute_all(R3, "accuracy")
    with pytest.raises(ValueError, match="ft_p0"):
        m.compute_all(R3, ft_p0="tdgr")


def test_compute_all_returns_raw_and_normalized():
    # returns of a 2-position locomotion stream
    R = np.array([[-10.0, 0.0], [300.0, 50.0], [200.0, 400.0]])
    raw = m.compute_all(R, "return")
    assert raw["mean_return"] == pytest.approx(300.0)  # (200 + 400) / 2
    assert raw["performance"] == pytest.approx(300.0)
    assert raw["forgetting"] == pytest.approx(50.0)  # (300 - 200 + 0) / 2
    assert raw["ft"] is None and raw["total_score"] is None
    norm = m.compute_all(R, "return", return_range=(0.0, 500.0))
    # normalized: [[-0.02, 0], [0.6, 0.1], [0.4, 0.8]]: P = 0.6, F = 0.1,
    # FT = [((-0.02 + 0.6)/2 - 0.5)/0.5, ((0.1 + 0.8)/2 - 0.5)/0.5] = [-0.42, -0.1], mean -0.26
    assert norm["normalized"] and norm["mean_return"] == pytest.approx(300.0)
    assert norm["performance"] == pytest.approx(0.6)
    assert norm["forgetting"] == pytest.approx(0.1)
    assert norm["ft"] == pytest.approx(-0.26)
    # start evaluations are normalized too: start (50, 100) -> (0.1, 0.2): FT = [-0.3, 0.0]
    with_start = m.compute_all(R, "return", start=[50.0, 100.0], return_range=(0.0, 500.0))
    assert with_start["per_task"]["start"] == pytest.approx([0.1, 0.2])
    assert with_start["ft"] == pytest.approx(-0.15)
    with pytest.raises(ValueError, match="high > low"):
        m.normalize_returns(R, 1.0, 1.0)


# ----------------------------------------------------------------------------- Continual World's definitions

def _cw_log(windows, steps=60, every=10, before=None):
    """Curves in the layout the harness writes: one evaluation of every position every `every`
    steps of each window (the last at the window's end), train_task = the window; `before`: an
    evaluation at step 0 with train_task -1 (untrained, in no window)."""
    rows = []
    if before is not None:
        rows += [(0, -1, j, v) for j, v in enumerate(before)]
    for i, w in enumerate(windows):
        for k in range(len(w[0])):
            rows += [(i * steps + (k + 1) * every, i, j, w[j][k]) for j in range(len(w))]
    step, train, ev, val = (np.array(c) for c in zip(*rows, strict=True))
    return {"step": step, "train_task": train, "eval_task": ev, "value": val}


# three positions, six logged evaluations per window (steps 10..60, 70..120, 130..180)
CW_WINDOWS = [
    [[0.0, 0.2, 0.4, 0.6, 0.8, 1.0], [0.0] * 6, [0.0] * 6],
    [[1.0, 0.9, 0.8, 0.7, 0.6, 0.5], [0.5, 0.5, 0.5, 1.0, 1.0, 1.0], [0.0] * 6],
    [[0.5, 0.4, 0.4, 0.3, 0.3, 0.2], [1.0, 1.0, 0.9, 0.9, 0.8, 0.8], [0.1, 0.3, 0.5, 0.7, 0.9, 0.9]],
]
# single-task reference runs (their own six evaluations, plus an untrained step-0 point that must not count)
CW_REFERENCES = {0: [[0.0, 0.0, 0.2, 0.4, 0.6, 0.8], [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]],  # two seeds
                 1: [[0.0, 0.0, 0.0, 0.5, 0.5, 0.5]],
                 2: [[0.0, 0.2, 0.2, 0.4, 0.4, 0.4]]}


def test_cw_metrics_equal_continual_worlds_definitions():
    """Expected numbers worked out by hand from Continual World's results processing: performance =
    mean over tasks of the mean of the run's last 5 logged evaluations; forgetting_i = mean of task
    i's last 5 evaluations in its own window minus that final value, averaged over all tasks;
    FT_i = (AUC_i - AUC_i^b) / (1 - AUC_i^b) with AUC = the mean of the task's own-window curve
    (reference: the mean over its seeds), FT = mean_i FT_i."""
    c = _cw_log(CW_WINDOWS, before=[0.0, 0.0, 0.0])
    # final: the last 5 logged evaluations are steps 140..180 (window 2):
    #   task 0 (0.4 + 0.4 + 0.3 + 0.3 + 0.2) / 5 = 0.32; task 1 4.4 / 5 = 0.88; task 2 3.3 / 5 = 0.66
    np.testing.assert_allclose(m.cw_final_per_task(c), [0.32, 0.88, 0.66])
    assert m.cw_performance(c) == pytest.approx(0.62)  # 1.86 / 3
    # end of own training (last 5 of the own window): task 0 3.0 / 5 = 0.6; task 1 4.0 / 5 = 0.8; task 2 0.66
    # forgetting [0.6 - 0.32, 0.8 - 0.88, 0.66 - 0.66] = [0.28, -0.08, 0], mean 0.2 / 3
    np.testing.assert_allclose(m.cw_forgetting_per_task(c), [0.28, -0.08, 0.0], atol=1e-12)
    assert m.cw_forgetting(c) == pytest.approx(0.2 / 3)
    # AUC: task 0 3.0 / 6 = 0.5; task 1 4.5 / 6 = 0.75; task 2 3.4 / 6 (the step-0 point not included)
    np.testing.assert_allclose(m.curve_aucs(c), [0.5, 0.75, 3.4 / 6])
    # references: task 0 seeds 2.0 / 6 and 3.0 / 6 -> 5 / 12; task 1 1.5 / 6 = 0.25; task 2 1.6 / 6
    ref = [np.mean([m.curve_aucs(_cw_log([[v]], before=[0.0]), 1)[0] for v in CW_REFERENCES[j]]) for j in range(3)]
    np.testing.assert_allclose(ref, [5 / 12, 0.25, 1.6 / 6])
    # FT: (0.5 - 5/12) / (7/12) = 1/7; (0.75 - 0.25) / 0.75 = 2/3; (1.8/6) / (4.4/6) = 1.8 / 4.4
    out = m.compute_all(np.zeros((4, 3)) + 0.5, "success", curves=c, reference_aucs=ref)
    np.testing.assert_allclose(out["per_task"]["cw_ft"], [1 / 7, 2 / 3, 1.8 / 4.4])
    assert out["cw_ft"] == pytest.approx((1 / 7 + 2 / 3 + 1.8 / 4.4) / 3)  # 0.40620
    assert out["cw_performance"] == pytest.approx(0.62) and out["cw_forgetting"] == pytest.approx(0.2 / 3)


def test_cw_metrics_with_one_evaluation_per_task():
    """With one logged evaluation per window (the `cpu` protocol) the "last 5 evaluations" stay in
    the final window: CW P and CW F equal the matrix's P and F, and a task that ends solved is not
    counted as forgotten because it scored 0 before its own training."""
    c = _cw_log([[[0.8], [0.1], [0.0]], [[0.4], [0.9], [0.2]], [[0.2], [0.5], [1.0]]], before=[0.3, 0.3, 0.3])
    # final: the last window's single evaluation [0.2, 0.5, 1.0]
    np.testing.assert_allclose(m.cw_final_per_task(c), [0.2, 0.5, 1.0])
    assert m.cw_performance(c) == pytest.approx(1.7 / 3)
    # end of own training: the single own evaluation [0.8, 0.9, 1.0] -> F = [0.6, 0.4, 0], mean 1/3
    np.testing.assert_allclose(m.cw_forgetting_per_task(c), [0.6, 0.4, 0.0], atol=1e-12)
    assert m.cw_forgetting(c) == pytest.approx(1 / 3)
    R = np.array([[0.3, 0.3, 0.3], [0.8, 0.1, 0.0], [0.4, 0.9, 0.2], [0.2, 0.5, 1.0]])
    out = m.compute_all(R, "success", curves=c)
    assert out["cw_performance"] == pytest.approx(out["performance"])
    assert out["cw_forgetting"] == pytest.approx(out["forgetting"])
    np.testing.assert_allclose(m.curve_aucs(c), [0.8, 0.9, 1.0])  # the untrained 0.3 is in no window
