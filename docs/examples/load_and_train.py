"""Load a corl-bench dataset and train a behaviour-cloning policy on it in plain PyTorch, then
evaluate it in the task's own environment.  python docs/examples/load_and_train.py [--smoke]"""
import sys

import numpy as np
import torch

import corl_bench
from corl_bench.collect import collect_dataset

smoke = "--smoke" in sys.argv
task = "reach-v3"
collect_dataset(task, "expert", episodes=5 if smoke else 50, progress=False)  # kept if it is already there
ds = corl_bench.load_dataset(task, "expert")                  # D4RL arrays, episodes, a normalizer
norm = ds.normalizer()                                        # per-dimension mean/std of obs and actions
obs = torch.as_tensor(norm.normalize_obs(ds.observations))
act = torch.as_tensor(norm.normalize_act(ds.actions))
policy = torch.nn.Sequential(torch.nn.Linear(ds.obs_dim, 256), torch.nn.ReLU(), torch.nn.Linear(256, ds.act_dim))
opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
gen = torch.Generator().manual_seed(0)
for _ in range(50 if smoke else 3000):
    rows = torch.randint(len(obs), (256,), generator=gen)
    loss = torch.nn.functional.mse_loss(policy(obs[rows]), act[rows])
    opt.zero_grad()
    loss.backward()
    opt.step()
env = corl_bench.get_task(task).make_env(seed=123)             # evaluation seeds unlike the data's
successes = []
for episode in range(2 if smoke else 10):
    o, _ = env.reset(seed=10_000 + episode)
    success, done = False, False
    while not done:
        with torch.no_grad():
            a = norm.unnormalize_act(policy(torch.as_tensor(norm.normalize_obs(o[None]), dtype=torch.float32)).numpy())
        o, _, term, trunc, info = env.step(np.clip(a[0], -1, 1))
        success, done = success or info.get("success", 0) >= 1, term or trunc
    successes.append(success)
print(f"{task}: final BC loss {loss.item():.4f}, success {np.mean(successes):.2f} over {len(successes)} episodes")
