"""SAC training throughput (stable-baselines3) on a locomotion task: env steps/s while learning.

    python benchmarks/bench_sac.py [--task ant-dir-10] [--steps 2000] [--learning-starts 1000]

Times SB3's SAC as the collector trains it (MLP 256x256, batch 256, one gradient step per env
step, one torch thread) against variants that change how the same work is done or how much of
it there is:
- `train_freq=8`: the same updates per env step, done 8 at a time (less per-step overhead);
- `2 envs (subprocess)`: two environments stepped in parallel processes, 2 updates per vector step;
- `UTD 0.5, batch 512`: half the gradient steps, each on twice the batch (the same samples per
  env step, fewer optimizer steps: a change to the algorithm, so it needs its own learning curve);
- `2 torch threads`: the reference with two intra-op threads.
`--updates N` times the gradient step alone instead: SB3's `train()` against the same update written
in plain torch (`lean_update_rate`), in alternating rounds, to show what SB3's bookkeeping costs and
so whether a leaner SAC would pay. Only the steps after `learning_starts` are timed (random-action
warm-up excluded). The reference
runs first and last; its rate is the mean of the two, to cancel drift on a shared machine, and each
variant's ratio is against it. Also the bare environment's steps/s with random actions. Prints JSON
(each configuration also as one line on stderr as soon as it is measured).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import numpy as np

from corl_bench.machine import cpu_model


def env_rate(task: str, steps: int, seed: int) -> float:
    """The environment alone: uniform random actions, resets included."""
    from corl_bench.tasks import get_task

    env = get_task(task).make_env(seed)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        _o, _r, term, trunc, _i = env.step(rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def sac_rate(task: str, steps: int, learning_starts: int, seed: int, *, n_envs: int = 1, threads: int = 1,
             **hp: Any) -> dict[str, float]:
    """Env steps/s and gradient steps/s of SB3 SAC over `steps` env steps after `learning_starts`."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from corl_bench.tasks import get_task

    torch.set_num_threads(threads)
    spec = get_task(task)
    env = spec.make_env(seed) if n_envs == 1 else SubprocVecEnv(
        [lambda i=i: get_task(task).make_env(seed + i) for i in range(n_envs)], start_method="spawn")

    class Clock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.t0: float | None = None
            self.n0 = 0
            self.updates0 = 0

        def _on_step(self) -> bool:
            if self.t0 is None and self.num_timesteps >= learning_starts:
                self.t0, self.n0 = time.perf_counter(), self.num_timesteps
                self.updates0 = self.model._n_updates
            return True

    clock = Clock()
    model = SAC("MlpPolicy", env, seed=seed, device="cpu", verbose=0, buffer_size=learning_starts + steps + 10,
                learning_starts=learning_starts, **hp)
    model.learn(total_timesteps=learning_starts + steps, callback=clock)
    wall = time.perf_counter() - clock.t0
    env.close()
    torch.set_num_threads(1)
    return {"env_steps_per_s": round((model.num_timesteps - clock.n0) / wall, 1),
            "gradient_steps_per_s": round((model._n_updates - clock.updates0) / wall, 1)}


def sb3_update_rate(task: str, updates: int, fill: int, seed: int, rounds: int = 1) -> list[float]:
    """SB3 SAC's gradient steps/s alone (`model.train`, batch 256, 256x256 nets), its buffer first
    filled with `fill` random-action steps; one rate per round."""
    import torch
    from stable_baselines3 import SAC

    from corl_bench.tasks import get_task

    torch.set_num_threads(1)
    model = SAC("MlpPolicy", get_task(task).make_env(seed), seed=seed, device="cpu", verbose=0,
                buffer_size=fill + 10, learning_starts=fill)
    model.learn(total_timesteps=fill)  # random actions only: learning starts after `fill`
    model.train(gradient_steps=10, batch_size=model.batch_size)  # warm-up
    rates = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        model.train(gradient_steps=updates, batch_size=model.batch_size)
        rates.append(updates / (time.perf_counter() - t0))
    return rates


def lean_networks(obs_dim: int, act_dim: int, width: int = 256) -> tuple[Any, Any, Any]:
    """The plain reference's actor (mean and log-std from one head) and twin critics: the layer sizes
    of SB3's `MlpPolicy` SAC, so both do the same arithmetic."""
    from torch import nn

    def mlp(i: int, o: int) -> nn.Module:
        return nn.Sequential(nn.Linear(i, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(), nn.Linear(width, o))

    return mlp(obs_dim, 2 * act_dim), mlp(obs_dim + act_dim, 1), mlp(obs_dim + act_dim, 1)


def lean_update_rate(obs_dim: int, act_dim: int, updates: int, seed: int, rounds: int = 1,
                     batch: int = 256, width: int = 256) -> list[float]:
    """The same SAC update in plain torch (a reference for what SB3's bookkeeping costs): tanh-Gaussian
    actor, twin critics with Polyak-averaged targets (one fused lerp), learned entropy coefficient,
    Adam at 3e-4, the same layer sizes and batch, uniform samples of a random buffer."""
    import copy
    import math

    import torch

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    actor, q1, q2 = lean_networks(obs_dim, act_dim, width)
    q1_t, q2_t = copy.deepcopy(q1), copy.deepcopy(q2)
    online = list(q1.parameters()) + list(q2.parameters())
    target = list(q1_t.parameters()) + list(q2_t.parameters())
    log_alpha = torch.zeros(1, requires_grad=True)
    opt_actor = torch.optim.Adam(actor.parameters(), 3e-4)
    opt_critic = torch.optim.Adam(online, 3e-4)
    opt_alpha = torch.optim.Adam([log_alpha], 3e-4)
    n = 50_000
    obs, nxt = torch.randn(n, obs_dim), torch.randn(n, obs_dim)
    act, rew, done = torch.rand(n, act_dim) * 2 - 1, torch.randn(n), (torch.rand(n) < 0.01).float()
    half_log_2pi = 0.5 * math.log(2 * math.pi)

    def sample(o: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = actor(o).chunk(2, dim=-1)
        log_std = log_std.clamp(-20, 2)
        u = mu + log_std.exp() * torch.randn_like(mu)
        a = torch.tanh(u)
        logp = (-0.5 * ((u - mu) / log_std.exp()) ** 2 - log_std - half_log_2pi).sum(-1)
        return a, logp - torch.log1p(-a * a + 1e-6).sum(-1)

    def update() -> None:
        i = torch.randint(n, (batch,))
        o, a, r, no, d = obs[i], act[i], rew[i], nxt[i], done[i]
        pi, logp = sample(o)
        alpha_loss = -(log_alpha * (logp.detach() - act_dim)).mean()
        opt_alpha.zero_grad()
        alpha_loss.backward()
        opt_alpha.step()
        alpha = log_alpha.detach().exp()
        with torch.no_grad():
            na, nlogp = sample(no)
            x = torch.cat([no, na], -1)
            y = r + 0.99 * (1 - d) * (torch.minimum(q1_t(x), q2_t(x)).squeeze(-1) - alpha * nlogp)
        x = torch.cat([o, a], -1)
        critic_loss = 0.5 * (((q1(x).squeeze(-1) - y) ** 2).mean() + ((q2(x).squeeze(-1) - y) ** 2).mean())
        opt_critic.zero_grad()
        critic_loss.backward()
        opt_critic.step()
        xp = torch.cat([o, pi], -1)
        actor_loss = (alpha * logp - torch.minimum(q1(xp), q2(xp)).squeeze(-1)).mean()
        opt_actor.zero_grad()
        actor_loss.backward()
        opt_actor.step()
        with torch.no_grad():
            torch._foreach_lerp_(target, online, 0.005)

    for _ in range(10):
        update()
    rates = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(updates):
            update()
        rates.append(updates / (time.perf_counter() - t0))
    return rates


def updates_only(task: str, updates: int, seed: int, rounds: int) -> dict[str, Any]:
    """SB3's gradient step against the plain-torch one, alternating rounds (drift cancels)."""
    from corl_bench.tasks import get_task

    spec = get_task(task)
    sb3, lean = [], []
    for _ in range(rounds):
        sb3 += sb3_update_rate(task, updates, 1000, seed)
        lean += lean_update_rate(spec.obs_dim, spec.act_dim, updates, seed)
    med = lambda xs: float(np.median(xs))  # noqa: E731
    return {"updates_per_round": updates, "rounds": rounds,
            "sb3_gradient_steps_per_s": [round(x, 1) for x in sb3],
            "plain_torch_gradient_steps_per_s": [round(x, 1) for x in lean],
            "plain_over_sb3": round(med(lean) / med(sb3), 2)}


VARIANTS: list[tuple[str, dict[str, Any]]] = [
    ("train_freq=8, gradient_steps=8", {"train_freq": 8, "gradient_steps": 8}),
    ("2 envs (subprocess), gradient_steps=2", {"n_envs": 2, "train_freq": 1, "gradient_steps": 2}),
    ("UTD 0.5, batch 512", {"train_freq": 2, "gradient_steps": 1, "batch_size": 512}),
    ("2 torch threads", {"threads": 2}),
]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="ant-dir-10")
    p.add_argument("--steps", type=int, default=2000, help="timed env steps per configuration")
    p.add_argument("--learning-starts", type=int, default=1000, help="random-action steps first (not timed)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variants", type=lambda v: [x.strip() for x in v.split(";") if x.strip()], default=[],
                   help="only these variants, ';'-separated names as printed (default: all)")
    p.add_argument("--updates", type=int, metavar="N",
                   help="time the gradient step alone instead: SB3's train() against the same update in plain "
                        "torch, N updates per round, rounds alternating (--rounds)")
    p.add_argument("--rounds", type=int, default=3, help="with --updates: rounds of each (default 3)")
    args = p.parse_args(argv)
    if args.updates is not None:
        out = {"task": args.task, **updates_only(args.task, args.updates, args.seed, args.rounds),
               "machine": {"cpu": cpu_model(), "cpus": os.cpu_count(),
                           "load_average": [round(x, 2) for x in os.getloadavg()]}}
        print(json.dumps(out, indent=1))
        return 0
    if args.steps < 100 or args.learning_starts < 256:
        p.error("--steps must be >= 100 and --learning-starts >= 256 (one batch)")
    common = (args.task, args.steps, args.learning_starts, args.seed)
    t_start = time.time()
    unknown = sorted(set(args.variants) - {name for name, _ in VARIANTS})
    if unknown:
        p.error(f"unknown variant(s) {unknown}; choose from {[name for name, _ in VARIANTS]}")
    chosen = [v for v in VARIANTS if not args.variants or v[0] in args.variants]

    def measured(name: str, **kw: Any) -> dict[str, Any]:
        row = {"variant": name, **sac_rate(*common, **kw)}
        print(json.dumps(row), file=sys.stderr, flush=True)  # each row as it is measured
        return row

    ref_first = measured("reference (first)")
    rows = [measured(name, **kw) for name, kw in chosen]
    ref_last = measured("reference (last)")
    ref = (ref_first["env_steps_per_s"] + ref_last["env_steps_per_s"]) / 2
    for r in rows:
        r["ratio_to_reference"] = round(r["env_steps_per_s"] / ref, 2)
    out = {"task": args.task, "timed_steps": args.steps, "learning_starts": args.learning_starts,
           "environment_alone_steps_per_s": round(env_rate(args.task, args.steps, args.seed), 1),
           "reference": {"variant": "SB3 defaults (train_freq 1, gradient_steps 1, batch 256), 1 thread",
                         "env_steps_per_s": round(ref, 1),
                         "first": {k: v for k, v in ref_first.items() if k != "variant"},
                         "last": {k: v for k, v in ref_last.items() if k != "variant"}},
           "variants": rows,
           "machine": {"cpu": cpu_model(), "cpus": os.cpu_count(),
                       "load_average": [round(x, 2) for x in os.getloadavg()]},
           "seconds": round(time.time() - t_start, 1)}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
