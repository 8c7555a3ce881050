"""Tests of Continual Diffuser (cod/): the U-Net, the diffusion process and samplers, rehearsal,
the variants and checkpoints. Tiny U-Nets and synthetic datasets built here; the paper-size test
only builds the model."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
import torch
from helpers import stream_info

from cod.agent import CoD, CoDConfig, NarrowNetworkWarning
from cod.variants import CoDLoRA, CoDMultitask
from corl_bench.algorithms import StreamInfo, get_algorithm
from corl_bench.data.dataset import OfflineDataset
from corl_bench.harness.checkpoint import load_checkpoint, save_checkpoint
from corl_bench.nn.diffusion import GaussianDiffusion, cosine_betas, ddim_grid
from corl_bench.nn.unet import TemporalUnet

OBS, ACT = 3, 2


def make_dataset(n_ep: int = 8, ep_len: int = 24, seed: int = 0, obs_shift: float = 0.0,
                 obs_dim: int = OBS, act_dim: int = ACT) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    n = n_ep * ep_len
    obs = (rng.normal(size=(n, obs_dim)) + obs_shift).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32)
    rew = rng.normal(size=n).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[ep_len - 1::ep_len] = True
    return OfflineDataset({"observations": obs, "actions": act, "rewards": rew, "timeouts": timeouts})


def make_info(num_tasks: int = 3, obs_dim: int = OBS, act_dim: int = ACT) -> StreamInfo:
    return stream_info(num_tasks, obs_dim, act_dim, conditions=np.eye(num_tasks) + 0.5, prefix="t", metric="return")


def tiny(**kw) -> CoDConfig:
    base = dict(steps_per_task=6, batch_size=4, grad_accum=1, horizon=8, dim=8, dim_mults=(1, 2),
                diffusion_steps=10, sampling_steps=2, ema_every=1, ema_start=0, precision="fp32")
    base.update(kw)
    return CoDConfig(**base)


class LossSpy:
    """Wraps `GaussianDiffusion.loss` of an agent to record the windows and conditions it sees."""

    def __init__(self, agent: CoD) -> None:
        self.calls: list[tuple[torch.Tensor, torch.Tensor]] = []
        self._loss = agent.diffusion.loss
        agent.diffusion.loss = self  # type: ignore[method-assign]

    def __call__(self, x0, cond, keep, gen, slots=None):
        self.calls.append((x0.detach().clone(), cond.detach().clone()))
        return self._loss(x0, cond, keep, gen, slots)


# ------------------------------------------------------------------ model
def test_paper_unet_shapes_and_parameter_count():
    net = TemporalUnet(39 + 4, 50, dim=128, dim_mults=(1, 4, 8))
    n = sum(p.numel() for p in net.parameters())
    assert 55e6 < n < 65e6, n
    widths = [b.block1.conv.out_channels for b in net.residual_blocks()]
    assert widths == [128, 128, 512, 512, 1024, 1024, 1024, 1024, 512, 512, 128, 128]
    assert net.time_mlp[1].in_features == 128 and net.downs[0][0].emb[1].in_features == 256
    with torch.no_grad():
        out = net(torch.randn(2, 48, 43), torch.tensor([0, 199]), torch.randn(2, 50), torch.ones(2))
    assert out.shape == (2, 48, 43)
    net.add_lora(1, 64)
    extra = sum(p.numel() for p in net.lora_parameters(0))
    assert 0.05 < extra / n < 0.15


def test_cosine_schedule_and_ddim_grid():
    b = cosine_betas(200)
    ab = np.cumprod(1 - b)
    assert b.shape == (200,) and b.max() == pytest.approx(0.999) and np.all(np.diff(ab) < 0)
    assert list(ddim_grid(200, 10)) == list(range(180, -1, -20))
    assert list(ddim_grid(200, 200)) == list(range(199, -1, -1))
    assert list(ddim_grid(200, 10, "trailing")) == list(range(199, 0, -20))
    assert list(ddim_grid(100, 1, "trailing")) == [99] and list(ddim_grid(100, 1)) == [0]
    assert list(ddim_grid(200, 200, "trailing")) == list(range(199, -1, -1))
    with pytest.raises(ValueError, match="spacing"):
        ddim_grid(200, 10, "middle")
    with pytest.raises(ValueError):
        ddim_grid(200, 201)


class Recorder(torch.nn.Module):
    """A noise-prediction model that remembers its inputs (and returns a fixed function of them)."""

    def __init__(self, inner: torch.nn.Module) -> None:
        super().__init__()
        self.inner, self.inputs = inner, []

    def forward(self, x, t, cond, mask=None, slots=None):
        self.inputs.append(x.detach().clone())
        return self.inner(x, t, cond, mask, slots)


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_inpainted_first_state_exact_through_sampling(sampler):
    torch.manual_seed(0)
    rec = Recorder(TemporalUnet(OBS + ACT, 2, dim=8, dim_mults=(1, 2)))
    diff = GaussianDiffusion(rec, OBS, ACT, num_steps=10)
    first = torch.randn(4, OBS) * 3
    out = diff.sample(first, torch.randn(4, 2), 8, torch.Generator().manual_seed(1), sampler=sampler, steps=5)
    assert len(rec.inputs) == (10 if sampler == "ddpm" else 5)
    for x in rec.inputs:  # every denoising step sees the observed state (CFG batch: twice)
        assert torch.equal(x[:4, 0, :OBS], first) and torch.equal(x[4:, 0, :OBS], first)
    assert torch.equal(out[:, 0, :OBS], first)
    assert not torch.equal(out[:, 1, :OBS], first)
    # training: the noisy input's first state is the clean state
    rec.inputs.clear()
    x0 = torch.randn(5, 8, OBS + ACT)
    diff.loss(x0, torch.randn(5, 2), torch.ones(5), torch.Generator().manual_seed(0))
    assert torch.equal(rec.inputs[0][:, 0, :OBS], x0[:, 0, :OBS])
    assert not torch.allclose(rec.inputs[0][:, 1:], x0[:, 1:])


def test_guidance_is_one_batched_pass_and_weight_one_is_conditional():
    torch.manual_seed(0)
    rec = Recorder(TemporalUnet(OBS + ACT, 2, dim=8, dim_mults=(1, 2)))
    diff = GaussianDiffusion(rec, OBS, ACT, num_steps=10)
    x, t, c = torch.randn(3, 8, OBS + ACT), torch.tensor([1, 5, 9]), torch.randn(3, 2)
    with torch.no_grad():
        cond = rec.inner(x, t, c, torch.ones(3))
        uncond = rec.inner(x, t, c, torch.zeros(3))
        assert not torch.allclose(cond, uncond, atol=1e-4)
        rec.inputs.clear()
        g12 = diff.guided_output(x, t, c, 1.2)
        assert len(rec.inputs) == 1 and rec.inputs[0].shape[0] == 6  # both passes in one forward
        torch.testing.assert_close(g12, uncond + 1.2 * (cond - uncond), atol=1e-5, rtol=1e-5)
        rec.inputs.clear()
        g1 = diff.guided_output(x, t, c, 1.0)
        assert len(rec.inputs) == 1 and rec.inputs[0].shape[0] == 3  # w = 1 needs the conditional pass only
        torch.testing.assert_close(g1, cond, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(diff.guided_output(x, t, c, 0.0), uncond, atol=1e-5, rtol=1e-5)


def test_eps_and_x0_modes_agree_on_the_forward_identity():
    """x_t = sqrt(ab) x0 + sqrt(1 - ab) eps: an eps-model that outputs the true noise and an
    x0-model that outputs the true window give the same (x0, eps) pair at every step."""
    torch.manual_seed(0)
    net = TemporalUnet(OBS + ACT, 2, dim=8, dim_mults=(1, 2))
    de, dx = GaussianDiffusion(net, OBS, ACT, 20, "eps"), GaussianDiffusion(net, OBS, ACT, 20, "x0")
    x0, noise = torch.randn(4, 8, OBS + ACT), torch.randn(4, 8, OBS + ACT)
    for t in (0, 7, 19):
        xt = de.sqrt_ab[t] * x0 + de.sqrt_1m_ab[t] * noise
        x0_e, eps_e = de.x0_eps(xt, t, noise)
        x0_x, eps_x = dx.x0_eps(xt, t, x0)
        torch.testing.assert_close(x0_e, x0, atol=2e-3, rtol=1e-3)
        torch.testing.assert_close(eps_x, noise, atol=2e-3, rtol=1e-3)
        torch.testing.assert_close(x0_e, x0_x, atol=2e-3, rtol=1e-3)
    with pytest.raises(ValueError, match="prediction"):
        GaussianDiffusion(net, OBS, ACT, 20, "v")


def test_x0_loss_targets_the_window_not_the_noise():
    """With prediction='x0' a network that outputs the clean window has zero loss; with 'eps' it does not."""
    x0 = torch.randn(4, 8, OBS + ACT)

    class Oracle(torch.nn.Module):
        def forward(self, x, t, cond, mask=None, slots=None):
            return x0

    gen = torch.Generator().manual_seed(0)
    ones = torch.ones(4)
    assert float(GaussianDiffusion(Oracle(), OBS, ACT, 20, "x0").loss(x0, torch.zeros(4, 1), ones, gen)) == 0.0
    assert float(GaussianDiffusion(Oracle(), OBS, ACT, 20, "eps").loss(x0, torch.zeros(4, 1), ones, gen)) > 0.5


def test_ddpm_equals_ddim_eta_one_on_the_full_grid():
    torch.manual_seed(0)
    diff = GaussianDiffusion(TemporalUnet(OBS + ACT, 2, dim=8, dim_mults=(1, 2)), OBS, ACT, num_steps=10)
    first, c = torch.randn(3, OBS), torch.randn(3, 2)
    lo, hi = -torch.full((3, OBS + ACT), 2.0), torch.full((3, OBS + ACT), 2.0)
    a = diff.sample(first, c, 8, torch.Generator().manual_seed(3), sampler="ddpm", x0_low=lo, x0_high=hi)
    b = diff.sample(first, c, 8, torch.Generator().manual_seed(3), sampler="ddim", steps=10, eta=1.0,
                    x0_low=lo, x0_high=hi)
    torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    d = diff.sample(first, c, 8, torch.Generator().manual_seed(3), sampler="ddim", steps=10, eta=0.0,
                    x0_low=lo, x0_high=hi)
    assert not torch.allclose(a, d, atol=1e-3)


def test_no_clamping_of_states_to_the_action_range():
    """States come out in their own data range, far outside the (normalized) action range."""
    torch.manual_seed(0)
    diff = GaussianDiffusion(TemporalUnet(OBS + ACT, 2, dim=8, dim_mults=(1, 2)), OBS, ACT, num_steps=10)
    lo = torch.tensor([[-6.0] * OBS + [-1.0] * ACT]).repeat(16, 1)
    out = diff.sample(torch.zeros(16, OBS), torch.randn(16, 2), 8, torch.Generator().manual_seed(0),
                      steps=5, x0_low=lo, x0_high=-lo)
    states, acts = out[:, 1:, :OBS], out[:, :, OBS:]
    assert states.abs().max() > 1.5 and states.abs().max() <= 6.0 + 1e-5
    assert acts.abs().max() <= 1.0 + 1e-5
    free = diff.sample(torch.zeros(16, OBS), torch.randn(16, 2), 8, torch.Generator().manual_seed(0), steps=5)
    assert free.abs().max() > 6.0  # without bounds nothing is clipped at all


@pytest.mark.parametrize("prediction,sampler", [("eps", "ddpm"), ("x0", "ddpm"), ("x0", "ddim")])
def test_loss_falls_and_samples_reproduce_a_tiny_datasets_windows(prediction, sampler):
    horizon, steps = 8, np.arange(8)
    wins = []
    for k in range(2):  # two windows, told apart by their first state
        ang = math.pi * k
        obs = np.stack([np.cos(ang + 0.3 * steps), np.sin(ang + 0.3 * steps), 0.1 * steps], -1)
        act = np.stack([np.cos(ang + 0.3 * steps) * (1 if k else -1), 0.2 * np.ones(8)], -1)
        wins.append(np.concatenate([obs, act], -1))
    X = torch.tensor(np.stack(wins), dtype=torch.float32)
    torch.manual_seed(0)
    diff = GaussianDiffusion(TemporalUnet(OBS + ACT, 1, dim=32, dim_mults=(1,)), OBS, ACT, num_steps=20,
                             prediction=prediction)
    opt = torch.optim.Adam(diff.model.parameters(), 3e-3)
    gen = torch.Generator().manual_seed(0)
    lo = X.reshape(-1, OBS + ACT).min(0).values.expand(16, -1)
    hi = X.reshape(-1, OBS + ACT).max(0).values.expand(16, -1)
    first, target = X[:, 0, :OBS].repeat(8, 1), X.repeat(8, 1, 1)

    def sample_error() -> float:
        out = diff.sample(first, torch.zeros(16, 1), horizon, gen, guidance=1.0, sampler=sampler, steps=5,
                          eta=0.0, x0_low=lo, x0_high=hi)
        return float((out - target).abs().mean())

    before = sample_error()
    losses = []
    for _ in range(300):
        idx = torch.randint(0, 2, (16,), generator=gen)
        loss = diff.loss(X[idx], torch.zeros(16, 1), torch.ones(16), gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    after = sample_error()
    assert np.mean(losses[-30:]) < 0.2 * np.mean(losses[:30])
    assert after < 0.2 and after < 0.3 * before, (before, after)


# ------------------------------------------------------------ the agent
def test_act_shapes_clipping_and_mixed_tasks():
    info = make_info(3)
    agent = CoD(info, tiny(), seed=0)
    data = make_dataset()
    agent.begin_task(0, None, data)
    out = agent.update()
    assert {"loss", "rehearsal_transitions"} <= set(out) and math.isfinite(out["loss"])
    agent.normalizers.act_std[:] = 50.0  # unnormalized plans overshoot the box by far
    a = agent.act(np.random.default_rng(0).normal(size=(5, OBS)).astype(np.float32), np.array([0, 1, 2, 0, 1]))
    assert a.shape == (5, ACT) and a.dtype == np.float32
    assert np.all(a >= -1) and np.all(a <= 1) and np.any(np.abs(a) == 1.0)


def _run_task(agent: CoD, i: int, data: OfflineDataset, steps: int) -> list[dict]:
    agent.begin_task(i, None, data)
    logs = [agent.update() for _ in range(steps)]
    agent.end_task(i, None, data)
    return logs


def test_rehearsal_schedule_tasks_buffer_and_conditions():
    info = make_info(3)
    cfg = tiny(rehearsal_every=3, rehearsal_fraction=0.25)
    agent = CoD(info, cfg, seed=0)
    spy = LossSpy(agent)
    datas = [make_dataset(n_ep=8, seed=i, obs_shift=100.0 * (i + 1)) for i in range(3)]
    logs0 = _run_task(agent, 0, datas[0], 6)
    assert all(lg["rehearsal"] == 0 and lg["batch_task"] == 0 for lg in logs0)
    buf = agent.rehearsal.buffer[0]  # xi of task 0's data: 2 of 8 episodes, a quarter of the transitions
    assert buf.num_episodes == 2 and buf.num_transitions == datas[0].num_transitions // 4
    assert agent.rehearsal.buffer.tasks == [0]
    logs1 = _run_task(agent, 1, datas[1], 12)
    assert [lg["rehearsal"] for lg in logs1] == [float((s + 1) % 3 == 0) for s in range(12)]
    assert [lg["batch_task"] for lg in logs1] == [0.0 if (s + 1) % 3 == 0 else 1.0 for s in range(12)]
    assert all(lg["rehearsal_transitions"] == buf.num_transitions for lg in logs1)
    spy.calls.clear()
    logs2 = _run_task(agent, 2, datas[2], 60)
    rehearsed = [lg["batch_task"] for lg in logs2 if lg["rehearsal"]]
    assert len(rehearsed) == 20 and set(rehearsed) == {0.0, 1.0}  # only previous tasks, both drawn
    assert all(lg["batch_task"] == 2 for lg in logs2 if not lg["rehearsal"])
    for lg, (x0, cond) in zip(logs2, spy.calls, strict=True):
        k = int(lg["batch_task"])
        assert torch.allclose(cond, torch.from_numpy(info.conditions[k]).expand_as(cond))
        # normalized with that task's own normalizer (means differ by 100 between tasks)
        assert x0[..., :OBS].abs().mean() < 3.0
    assert agent.rehearsal.buffer.num_transitions == sum(d.num_transitions // 4 for d in datas)


def test_no_rehearsal_variant_and_multitask_sample_every_task():
    info = make_info(3)
    datas = [make_dataset(seed=i) for i in range(3)]
    cfg = get_algorithm("cod-norehearsal").make_config("smoke")
    assert cfg.rehearsal is False
    agent = CoD(info, dataclasses.replace(cfg, horizon=8, steps_per_task=4), seed=0)
    for i in range(3):
        logs = _run_task(agent, i, datas[i], 4)
        assert all(lg["rehearsal"] == 0 and lg["batch_task"] == i for lg in logs)
    assert agent.rehearsal is None and agent.kept_data_fraction == 0.0

    mt = get_algorithm("cod-multitask").make_config("smoke")
    agent = CoDMultitask(info, dataclasses.replace(mt, batch_size=60, horizon=8), seed=0)
    assert agent.trains_jointly
    spy = LossSpy(agent)
    for i in range(3):
        agent.begin_task(i, None, datas[i])
    agent.update()
    rows = {tuple(r.tolist()) for r in spy.calls[0][1]}
    assert rows == {tuple(c.tolist()) for c in info.conditions}


def test_return_conditioning_uses_scaled_return_to_go():
    info = make_info(2)
    cfg = get_algorithm("cod-rcr").make_config("smoke")
    assert cfg.condition == "return"
    agent = CoD(info, dataclasses.replace(cfg, horizon=8), seed=0)
    assert agent.network.cond_mlp[0].in_features == 1
    spy = LossSpy(agent)
    data = make_dataset()
    agent.begin_task(0, None, data)
    agent.update()
    cond = spy.calls[0][1]
    scale = np.abs(data.returns_to_go).max()
    assert cond.shape == (cfg.batch_size, 1) and cond.abs().max() <= 1.0 + 1e-6
    assert np.isin(np.round(cond.numpy()[:, 0] * scale, 3), np.round(data.returns_to_go, 3)).all()
    assert agent.act(data.observations[:2], np.array([0, 1])).shape == (2, ACT)


def test_lora_leaves_base_weights_and_old_tasks_unchanged_to_the_bit():
    info = make_info(3)
    cfg = dataclasses.replace(get_algorithm("cod-lora").make_config("smoke"), horizon=8, ema_every=1,
                              ema_start=0, ema_decay=0.5)
    agent = CoDLoRA(info, cfg, seed=0)
    assert agent.network.lora_slots == 2 and not agent.uses_rehearsal
    datas = [make_dataset(seed=i) for i in range(3)]
    _run_task(agent, 0, datas[0], 5)
    base = [p.detach().clone() for p in agent.network.base_parameters()]
    ema_base = [p.detach().clone() for p in agent.ema.module.base_parameters()]
    slot0 = [p.detach().clone() for p in agent.network.lora_parameters(0)]
    slot1 = [p.detach().clone() for p in agent.network.lora_parameters(1)]
    obs = datas[0].observations[:4]
    gen_state = agent.sample_gen.get_state()
    before = agent.act(obs, np.zeros(4, np.int64))
    _run_task(agent, 1, datas[1], 8)
    assert all(torch.equal(a, b) for a, b in zip(base, agent.network.base_parameters(), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(ema_base, agent.ema.module.base_parameters(), strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(slot0, agent.network.lora_parameters(0), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(slot1, agent.network.lora_parameters(1), strict=True))
    agent.sample_gen.set_state(gen_state)
    np.testing.assert_array_equal(agent.act(obs, np.zeros(4, np.int64)), before)
    agent.sample_gen.set_state(gen_state)
    assert not np.array_equal(agent.act(obs, np.ones(4, np.int64)), before)  # task 1 has its adapter


def _check_plain(obj, path="state"):
    if isinstance(obj, dict):
        for k, v in obj.items():
            assert isinstance(k, (str, int)), f"{path}: key {k!r}"
            _check_plain(v, f"{path}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _check_plain(v, f"{path}[{i}]")
    else:
        assert obj is None or isinstance(obj, (torch.Tensor, np.ndarray, bool, int, float, str)), \
            f"{path}: {type(obj)}"


@pytest.mark.parametrize("variant", ["cod", "cod-lora"])
def test_state_dict_round_trip_gives_identical_actions_and_updates(variant, tmp_path):
    info = make_info(3)
    rehearsal = {"rehearsal_every": 2} if variant == "cod" else {}   # cod-lora has no rehearsal
    cfg = dataclasses.replace(get_algorithm(variant).make_config("smoke"), horizon=8, ema_every=2, ema_start=4,
                              **rehearsal)
    datas = [make_dataset(seed=i) for i in range(3)]
    cls = get_algorithm(variant).load()
    a = cls(info, cfg, seed=1)
    _run_task(a, 0, datas[0], 5)
    a.begin_task(1, None, datas[1])
    for _ in range(3):
        a.update()
    state = a.state_dict()
    _check_plain(state)
    save_checkpoint(tmp_path / "ckpt.pt", {"algo": state})  # the harness's format (weights_only load)
    state = load_checkpoint(tmp_path / "ckpt.pt")["algo"]

    b = cls(info, cfg, seed=99)  # a different seed: everything must come from the state
    b.begin_task(1, None, datas[1])  # the harness's resume order: begin_task, then load_state_dict
    b.load_state_dict(state)
    obs = np.concatenate([datas[0].observations[:3], datas[1].observations[:3]])
    ti = np.array([0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(a.act(obs, ti), b.act(obs, ti))
    la, lb = [a.update() for _ in range(4)], [b.update() for _ in range(4)]
    assert la == lb and any(lg["rehearsal"] for lg in la) != (variant == "cod-lora")
    for pa, pb in zip(a.network.parameters(), b.network.parameters(), strict=True):
        assert torch.equal(pa, pb)
    np.testing.assert_array_equal(a.act(obs, ti), b.act(obs, ti))

    c = cls(info, cfg, seed=99)  # a fresh agent without the state acts differently
    c.begin_task(1, None, datas[1])
    assert not np.array_equal(c.act(obs, ti), b.act(obs, ti))


def test_bf16_autocast_trains_and_acts_on_cpu():
    info = make_info(2)
    agent = CoD(info, tiny(precision="bf16"), seed=0)
    dtypes = []
    for net in (agent.network, agent.ema.module):
        net.register_forward_hook(lambda mod, inp, out: dtypes.append(out.dtype))
    data = make_dataset()
    logs = _run_task(agent, 0, data, 3)
    assert all(math.isfinite(lg["loss"]) for lg in logs)
    a = agent.act(data.observations[:3], np.zeros(3, np.int64))
    assert a.shape == (3, ACT) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
    assert len(dtypes) == 3 + 2 and set(dtypes) == {torch.bfloat16}  # 3 updates, 2 sampling steps


def test_auto_precision_measures_once_per_machine_and_size_and_skips_cpus_without_bf16(monkeypatch):
    from corl_bench.nn import precision

    calls = []

    def probe(train_gain: float, sample_gain: float):
        def run():
            calls.append(1)
            return {"train_fp32_s": train_gain, "train_bf16_s": 1.0, "sample_fp32_s": sample_gain,
                    "sample_bf16_s": 1.0}
        return run

    cpu = torch.device("cpu")
    assert precision.choose("fp32", cpu, "k", probe(9, 9)) == {"train": False, "sample": False}
    assert precision.choose("bf16", cpu, "k", probe(0, 0)) == {"train": True, "sample": True}
    monkeypatch.setattr(precision, "cpu_bf16_instructions", lambda: False)
    assert precision.choose("auto", cpu, "k", probe(9, 9)) == {"train": False, "sample": False}
    assert not calls  # no bf16 instructions: nothing is timed
    monkeypatch.setattr(precision, "cpu_bf16_instructions", lambda: True)
    assert precision.choose("auto", cpu, "net-a", probe(1.0, 1.8)) == {"train": False, "sample": True}
    assert precision.choose("auto", cpu, "net-a", probe(9, 0)) == {"train": False, "sample": True}  # cached
    assert len(calls) == 1
    assert precision.choose("auto", cpu, "net-b", probe(1.5, 0.5)) == {"train": True, "sample": False}
    assert len(calls) == 2
    with pytest.raises(ValueError, match="precision"):
        precision.choose("fp16", cpu, "k", probe(1, 1))


def test_auto_precision_probe_leaves_the_agent_untouched(monkeypatch):
    """The timing runs on a copy: weights and random streams are those of an fp32 agent."""
    from corl_bench.nn import precision

    monkeypatch.setattr(precision, "cpu_bf16_instructions", lambda: True)
    monkeypatch.setenv("CORL_BENCH_AUTOCAST_PROBE_S", "0.01")
    auto, plain = CoD(make_info(2), tiny(precision="auto"), seed=3), CoD(make_info(2), tiny(), seed=3)
    assert set(auto.autocast) == {"train", "sample"}
    for a, b in zip(auto.network.state_dict().values(), plain.network.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert torch.equal(auto.train_gen.get_state(), plain.train_gen.get_state())


def test_precision_choice_follows_the_setting_in_force(monkeypatch):
    """A planner built at fp32 and switched to 'auto' uses the machine's measured choice, made once
    per setting, not the choice forced at construction."""
    from corl_bench.nn import precision

    calls = []

    def fake_choose(p, device, key, probe):
        calls.append(p)
        return {"train": p != "fp32", "sample": False}

    monkeypatch.setattr(precision, "choose", fake_choose)
    agent = CoD(make_info(2), tiny(precision="fp32"), seed=0)
    assert calls == ["fp32"] and agent.autocast == {"train": False, "sample": False}
    agent.config = dataclasses.replace(agent.config, precision="auto")
    assert agent.autocast == {"train": True, "sample": False}
    assert agent.autocast["train"] is True and calls == ["fp32", "auto"]  # measured once, then remembered


def test_presets_and_registry_variants():
    presets = CoD.presets()
    assert set(presets) >= {"smoke", "cpu", "paper", "authors"}
    p, au = presets["paper"], presets["authors"]
    assert (p.dim, p.dim_mults, p.horizon, p.diffusion_steps, p.steps_per_task) == (128, (1, 4, 8), 48, 200, 250_000)
    assert (p.batch_size, p.grad_accum, p.guidance, p.cond_dropout) == (32, 2, 1.2, 0.25)
    assert (p.rehearsal_every, p.rehearsal_fraction) == (2, 0.1)
    assert (au.rehearsal_every, au.rehearsal_fraction) == (14, 0.01)
    assert presets["cpu"].dim < p.dim and presets["smoke"].steps_per_task < presets["cpu"].steps_per_task
    # the variants that train differently are subclasses, as DD and MTDiff are; no flag selects them
    assert get_algorithm("cod").load() is CoD
    assert get_algorithm("cod-lora").load() is CoDLoRA and get_algorithm("cod-multitask").load() is CoDMultitask
    assert not {"lora", "multitask", "lora_rank"} & {f.name for f in dataclasses.fields(CoDConfig)}
    lora = CoDLoRA.presets()
    from cod.agent import DiffuserConfig

    planner = [f.name for f in dataclasses.fields(DiffuserConfig)]   # the variants' fields: no rehearsal ones
    assert (lora["paper"].lora_rank, lora["smoke"].lora_rank) == (64, 4) and lora["cpu"] == CoDLoRA.Config(
        **{n: getattr(presets["cpu"], n) for n in planner})
    assert CoDMultitask.presets()["cpu"] == DiffuserConfig(**{n: getattr(presets["cpu"], n) for n in planner})
    assert CoDMultitask.joint and not CoD.joint
    for variant in (CoDLoRA, CoDMultitask):   # rehearsal only where it means something
        assert not {"rehearsal", "rehearsal_every", "rehearsal_fraction"} & {f.name for f in
                                                                            dataclasses.fields(variant.Config)}
    for f in dataclasses.fields(CoDLoRA.Config):
        assert f.metadata.get("doc"), f.name
    with pytest.raises(ValueError):
        CoD(make_info(2), tiny(horizon=6, dim_mults=(1, 2, 4)))
    with pytest.raises(ValueError, match="lora_rank"):
        dataclasses.replace(lora["smoke"], lora_rank=0)
    with pytest.raises(ValueError, match="prediction"):
        CoD(make_info(2), tiny(prediction="noise"))


def test_actions_per_plan_executes_queued_plan_actions_per_episode():
    info = make_info(2)
    agent = CoD(info, tiny(actions_per_plan=3), seed=0)
    data = make_dataset()
    _run_task(agent, 0, data, 2)
    planned = []
    real_plan = agent.plan

    def spy(obs, ti, k):
        out = real_plan(obs, ti, k)
        planned.append((len(obs), out))
        return out

    agent.plan = spy  # type: ignore[method-assign]
    obs, ti = data.observations[:4], np.zeros(4, np.int64)
    agent.reset_episodes(np.ones(4, bool))
    a0 = agent.act_episodes(obs, ti, np.arange(4))
    assert len(planned) == 1 and planned[0][0] == 4
    np.testing.assert_array_equal(a0, planned[0][1][:, 0])
    a1 = agent.act_episodes(obs[[1, 3]], ti[[1, 3]], np.array([1, 3]))  # a subset: no new plan
    np.testing.assert_array_equal(a1, planned[0][1][[1, 3], 1])
    agent.reset_episodes(np.array([False, True, False, False]))  # episode 1 starts again
    a2 = agent.act_episodes(obs, ti, np.arange(4))
    assert len(planned) == 2 and planned[1][0] == 1  # only episode 1 replans
    np.testing.assert_array_equal(a2[[0, 2]], planned[0][1][[0, 2], 1])
    np.testing.assert_array_equal(a2[1], planned[1][1][0, 0])
    np.testing.assert_array_equal(a2[3], planned[0][1][3, 2])
    a3 = agent.act_episodes(obs, ti, np.arange(4))
    assert len(planned) == 3 and planned[2][0] == 1  # only episode 3 has used up its 3 actions
    np.testing.assert_array_equal(a3[0], planned[0][1][0, 2])
    np.testing.assert_array_equal(a3[3], planned[2][1][0, 0])
    agent.config = dataclasses.replace(agent.config, actions_per_plan=2)  # a changed k starts afresh
    agent.reset_episodes(np.ones(4, bool))
    a4 = agent.act_episodes(obs, ti, np.arange(4))
    assert len(planned) == 4 and planned[3][0] == 4 and planned[3][1].shape == (4, 2, ACT)
    np.testing.assert_array_equal(a4, planned[3][1][:, 0])
    with pytest.raises(ValueError, match="actions_per_plan"):
        CoD(info, tiny(actions_per_plan=9))


def test_state_condition_feeds_the_first_state_to_the_condition_in_training_and_acting():
    info = make_info(2)
    agent = CoD(info, tiny(state_condition=True), seed=0)
    assert agent.cond_in == info.cond_dim + OBS
    seen = []
    agent.network.register_forward_hook(lambda mod, inp, out: seen.append((inp[0].detach(), inp[2].detach())))
    data = make_dataset()
    _run_task(agent, 0, data, 1)
    x, cond = seen[-1]
    torch.testing.assert_close(cond[:, -OBS:], x[:, 0, :OBS])  # the inpainted first state, in the condition
    seen.clear()
    agent.ema.module.register_forward_hook(lambda mod, inp, out: seen.append((inp[0].detach(), inp[2].detach())))
    obs = data.observations[:3]
    agent.act(obs, np.zeros(3, np.int64))
    x, cond = seen[-1]
    torch.testing.assert_close(cond[:, -OBS:], x[:, 0, :OBS])
    first = torch.from_numpy(agent.normalizers.normalize_obs(obs, np.zeros(3, int)))
    torch.testing.assert_close(cond[:3, -OBS:], first)  # rows 3-5: the unconditional half of guidance


def test_a_unet_narrower_than_the_transition_warns_and_names_the_fix():
    info = make_info(2, obs_dim=39, act_dim=4)
    with pytest.warns(NarrowNetworkWarning, match="dim=32 is below the window's 43 channels.*dim=64"):
        CoD(info, tiny(dim=32))
    with warnings.catch_warnings():
        warnings.simplefilter("error", NarrowNetworkWarning)
        CoD(info, tiny(dim=48))


def test_lora_routes_each_row_through_its_own_adapter():
    torch.manual_seed(0)
    net = TemporalUnet(OBS + ACT, 2, dim=8, dim_mults=(1, 2))
    net.add_lora(2, 2)
    with torch.no_grad():
        for p in net.lora_parameters():
            p.normal_()
    x, t, c = torch.randn(3, 8, OBS + ACT), torch.tensor([1, 2, 3]), torch.randn(3, 2)
    slots = torch.tensor([-1, 0, 1])
    with torch.no_grad():
        mixed = net(x, t, c, torch.ones(3), slots)
        base = net(x, t, c, torch.ones(3))
        for i in range(3):
            alone = net(x[i:i + 1], t[i:i + 1], c[i:i + 1], torch.ones(1), slots[i:i + 1])
            torch.testing.assert_close(mixed[i:i + 1], alone, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(mixed[0], base[0], atol=1e-5, rtol=1e-5)  # task 0: the base alone
    assert not torch.allclose(mixed[1:], base[1:], atol=1e-3)


@pytest.mark.parametrize("variant", ["cod", "cod-multitask"])
def test_resume_with_load_state_dict_before_begin_task(variant):
    info = make_info(2)
    cfg = dataclasses.replace(get_algorithm(variant).make_config("smoke"), horizon=8)
    datas = [make_dataset(seed=i) for i in range(2)]
    cls = get_algorithm(variant).load()
    a = cls(info, cfg, seed=1)
    tasks = [0, 1] if a.trains_jointly else [0]
    for i in tasks:
        a.begin_task(i, None, datas[i])
    for _ in range(3):
        a.update()
    b = cls(info, cfg, seed=7)
    b.load_state_dict(a.state_dict())
    for i in tasks:  # re-attaching the data of the task(s) in progress keeps the counters
        b.begin_task(i, None, datas[i])
    assert (b.step_in_task, b.total_steps) == (a.step_in_task, a.total_steps) == (3, 3)
    assert [a.update() for _ in range(3)] == [b.update() for _ in range(3)]


def test_lr_schedule_warms_up_decays_per_task_and_reaches_the_optimizer():
    from cod.agent import lr_at

    cfg = CoDConfig(steps_per_task=101, lr=1e-3, lr_warmup=10, lr_decay="cosine", lr_final=0.1)
    lrs = [lr_at(cfg, s) for s in range(101)]
    cosine_at_9 = 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.09))
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3 * cosine_at_9)
    assert all(a >= b for a, b in zip(lrs[9:], lrs[10:]))  # monotone after the warm-up
    assert lrs[-1] == pytest.approx(1e-4) and lr_at(cfg, 500) == pytest.approx(1e-4)  # floor, never below
    assert lr_at(CoDConfig(lr=3e-4), 12345) == 3e-4  # the paper's constant rate
    with pytest.raises(ValueError, match="lr_decay"):
        CoDConfig(lr_decay="linear")
    agent = CoD(make_info(1), tiny(steps_per_task=4, lr_decay="cosine", lr_final=0.5), seed=0)
    agent.begin_task(0, None, make_dataset())
    seen = []
    for _ in range(4):
        agent.update()
        seen.append(agent.optimizer.param_groups[0]["lr"])
    assert seen == pytest.approx([lr_at(agent.config, s) for s in range(4)])


# ---------------------------------------------------------------- plugins on the planner (learner core)
def _composed(name: str, info: StreamInfo, seed: int = 1, **kw):
    spec = get_algorithm(name)
    cfg = dataclasses.replace(spec.make_config("smoke"), horizon=8, dim=8, precision="fp32", **kw)
    return spec.build(info, cfg, seed=seed)


def test_cod_plus_ewc_consolidates_penalizes_and_resumes_exactly(tmp_path):
    """`cod+ewc`: after task 0 the U-Net has a non-zero Fisher and the anchor of task 1's start;
    task 1's steps log the penalty, whose gradient reaches the live weights; a checkpoint taken in
    task 1 continues bit for bit."""
    info = make_info(3)
    datas = [make_dataset(seed=i) for i in range(3)]
    a = _composed("cod+ewc", info, reg_lambda=50.0, importance_samples=16, importance_chunk=8)
    assert [p.name for p in a.plugin_objects] == ["ewc", "rehearsal"]
    assert a.kept_data_fraction == a.config.rehearsal_fraction
    assert all("penalty" not in lg for lg in _run_task(a, 0, datas[0], 4))
    ewc = a.plugin("ewc")
    assert ewc.consolidated == 1 and sum(float(v.sum()) for v in ewc.importance.values()) > 0
    a.begin_task(1, None, datas[1])
    assert all(torch.equal(ewc.anchor[n], p.detach()) for n, p in a.network.named_parameters())
    logs = [a.update() for _ in range(2)]
    assert all(lg["penalty"] > 0 for lg in logs[1:])
    state = save_checkpoint(tmp_path / "c.pt", {"algo": a.state_dict()})
    b = _composed("cod+ewc", info, seed=7, reg_lambda=50.0, importance_samples=16, importance_chunk=8)
    b.begin_task(1, None, datas[1])
    b.load_state_dict(load_checkpoint(state)["algo"])
    assert [a.update() for _ in range(3)] == [b.update() for _ in range(3)]


def test_cod_fisher_is_the_mean_squared_per_window_gradient_of_the_denoising_loss():
    """The vmapped importance equals a plain loop: one window at a time, `loss_at` with the same
    timestep and noise, autograd, squared (or absolute for MAS), averaged."""
    info = make_info(2)
    data = make_dataset(seed=3)
    for kind in ("fisher", "mas"):
        agent = CoD(info, tiny(), seed=2)
        agent.begin_task(0, None, data)
        state = agent.np_rng.bit_generator.state, agent.train_gen.get_state()
        got = agent.importance(kind, 0, data, 6, 4)
        agent.np_rng.bit_generator.state, _ = state
        agent.train_gen.set_state(state[1])
        x0, cond, t, noise, _ = agent._loss_rows([(0, data.sample_sequences(6, 8, agent.np_rng))])
        want = {n: torch.zeros_like(p) for n, p in agent.network.named_parameters()}
        for k in range(6):
            one = torch.ones(1)
            if kind == "fisher":
                value = agent.diffusion.loss_at(x0[k:k + 1], cond[k:k + 1], one, t[k:k + 1], noise[k:k + 1])
            else:
                xt = agent.diffusion.noised(x0[k:k + 1], t[k:k + 1], noise[k:k + 1])
                value = (agent.network(xt, t[k:k + 1], cond[k:k + 1], one, None) ** 2).sum()
            grads = torch.autograd.grad(value, list(agent.network.parameters()))
            for (n, _), g in zip(agent.network.named_parameters(), grads, strict=True):
                want[n] += (g.abs() if kind == "mas" else g ** 2) / 6
        scale = max(float(v.abs().max()) for v in want.values())
        for n in want:  # conv biases before a one-channel GroupNorm have zero gradient up to rounding
            torch.testing.assert_close(got[n], want[n], rtol=1e-4, atol=1e-5 * scale)
    with pytest.raises(ValueError, match="not defined for the diffusion planner"):
        agent.importance("fisher-exact", 0, data, 4, 4)


def test_cod_plus_agem_projects_against_the_memory_and_keeps_both_memories():
    info = make_info(2)
    datas = [make_dataset(seed=i) for i in range(2)]
    a = _composed("cod-norehearsal+agem", info, memory_batch_size=6)
    assert a.kept_data_fraction == a.config.memory_fraction  # rehearsal off: A-GEM's memory only
    both = _composed("cod+agem", info)
    assert both.kept_data_fraction == pytest.approx(both.config.rehearsal_fraction + both.config.memory_fraction)
    _run_task(a, 0, datas[0], 3)
    logs = _run_task(a, 1, datas[1], 6)
    assert all("agem_dot" in lg for lg in logs)
    x0, _, rows = a.plugin("agem").last_memory_batch
    assert x0.shape == (6, 8, OBS + ACT) and set(rows.tolist()) == {0}   # windows of task 0, from the memory


def test_the_rehearsal_buffer_is_the_plugins_state_and_a_planner_without_plugins_has_none():
    state = CoD(make_info(2), tiny(), seed=0).state_dict()
    assert "buffer" not in state and list(state["plugins"]) == ["rehearsal"]
    bare = CoD(make_info(2), tiny(rehearsal=False), seed=0)
    assert bare.state_dict()["plugins"] == {} and bare.plugin_objects == [] and bare.rehearsal is None


def _planner_format(state: dict, fmt: int, lora: bool = False, joint: bool = False) -> dict:
    """`state` (today's layout) as the planner wrote it in its own format `fmt` (1 to 3, before the
    core's skeleton): weights under `model`, `rng`, the generators and its own keys at the top level,
    `multitask`/`lora` as config flags; formats 1 and 2 with the buffer at the top level, format 1
    without the task book's counters."""
    own = dict(state["own"])
    config = {**own.pop("config"), "multitask": joint, "lora": lora}
    config.setdefault("lora_rank", 64)
    old = {k: v for k, v in state.items() if k not in ("format", "network", "np_rng", "generators", "own", "plugins")}
    old.update(own, format=fmt, config=config, model=state["network"], rng=state["np_rng"], **state["generators"])
    old.setdefault("opt_scope", "all")
    if state["plugins"]:
        old["plugins"] = state["plugins"]
    if fmt in (1, 2):
        old.update(buffer=old.pop("plugins")["rehearsal"]["buffer"])
    if fmt == 1:
        old = {k: v for k, v in old.items() if k not in ("total_steps", "active_tasks")}
        old.update(task_open=True, global_step=state["total_steps"])
    return old


@pytest.mark.parametrize("fmt", [1, 2, 3])
def test_older_checkpoint_formats_still_load(fmt):
    """Checkpoints written before the task book (format 1: task, task_open, global_step), before
    the rehearsal plugin (formats 1 and 2: the buffer at the top level) and before the core's
    skeleton (formats 1 to 3: the planner's own keys, the variant flags in the config) resume into
    the same training as the current format."""
    info = make_info(2)
    datas = [make_dataset(seed=i) for i in range(2)]
    a = CoD(info, tiny(), seed=1)
    _run_task(a, 0, datas[0], 3)
    a.begin_task(1, None, datas[1])
    a.update()
    state = a.state_dict()
    old = _planner_format(state, fmt)
    b, c = CoD(info, tiny(), seed=5), CoD(info, tiny(), seed=5)
    for agent, st in ((b, state), (c, old)):
        agent.begin_task(1, None, datas[1])
        agent.load_state_dict(st)
    assert c.rehearsal.buffer.num_transitions == a.rehearsal.buffer.num_transitions > 0
    assert [b.update() for _ in range(2)] == [c.update() for _ in range(2)]
    assert (c.total_steps, c.book.active) == (b.total_steps, [1])
    with pytest.raises(ValueError, match="another variant"):   # a CoD-LoRA checkpoint is refused by CoD
        CoD(info, tiny(), seed=5).load_state_dict(_planner_format(state, fmt, lora=True))


def test_a_lora_checkpoint_of_the_planners_own_format_resumes_its_adapters_bit_for_bit():
    info = make_info(3)
    cfg = dataclasses.replace(get_algorithm("cod-lora").make_config("smoke"), horizon=8)
    datas = [make_dataset(seed=i) for i in range(3)]
    a = CoDLoRA(info, cfg, seed=1)
    _run_task(a, 0, datas[0], 3)
    a.begin_task(1, None, datas[1])
    a.update()
    old = _planner_format(a.state_dict(), 3, lora=True)
    assert old["opt_scope"] == "slot:0" and old["config"]["lora_rank"] == 4
    b = CoDLoRA(info, cfg, seed=5)
    b.begin_task(1, None, datas[1])
    b.load_state_dict(old)
    assert b.opt_scope == "slot:0" and [a.update() for _ in range(2)] == [b.update() for _ in range(2)]


@pytest.mark.parametrize("bad, match", [({"rehearsal_every": 0}, "upsilon"), ({"rehearsal_fraction": 0.0}, "xi"),
                                        ({"rehearsal_fraction": 1.5}, "xi"),
                                        ({"rehearsal_where": "mid"}, "head or tail")])
def test_rehearsal_settings_are_checked_alike_on_both_models(bad, match):
    """The planner's config and IL-rehearsal's refuse the same bad rehearsal settings, with one message."""
    ILRehearsalConfig = get_algorithm("il-rehearsal").load().Config

    for config in (CoDConfig, ILRehearsalConfig):
        with pytest.raises(ValueError, match=match):
            config(**bad)
    with pytest.raises(ValueError, match="batch_size"):   # the BC fields are still checked beside them
        ILRehearsalConfig(batch_size=0)
