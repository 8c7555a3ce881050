"""VCL: variational continual learning on the BC learner (a mean-field Gaussian MLP policy).

Paper: Nguyen, Li, Bui, Turner, "Variational Continual Learning", ICLR 2018; recipe as in
Wolczyk et al., "Continual World", NeurIPS 2021.
Reference implementation: github.com/awarelab/continual_world, `continualworld/methods/vcl.py`
(TensorFlow, SAC actor).

Every weight and bias of every linear layer is a Gaussian N(mu, exp(logvar)); the posterior
log-variance starts at -6 and the first prior is N(0, 1). Training samples one set of weights per
step by reparameterization (noise from the learner's own `torch.Generator`). At the start of every
task after the first, prior <- current posterior, and the loss is
`MSE + kl_weight * KL(q || prior) / N_t`, N_t the number of transitions of the task being trained
(the KL of the per-datapoint ELBO). No KL on the first task. `act` uses the posterior mean.
LayerNorm parameters (with `layer_norm=True`) are deterministic and frozen after the first task,
as in Continual World.

Deliberate deviations from Continual World: a deterministic-mean BC policy instead of SAC's
Gaussian actor; one shared output head (the task condition is in the input) instead of one head
per task; the KL is divided by the task's dataset size (CW adds lambda * KL unscaled; with
`kl_weight = N_t` this is the same), because an unscaled KL over ~2e5 weights with posterior
variance e^-6 dwarfs a per-element MSE and freezes the network.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from corl_bench.config import doc_field
from corl_bench.data.dataset import OfflineDataset
from corl_bench.learner import OWN_WAY_REFUSAL

from .bc import MLP, BCConfig, BCLearner


def gaussian_kl(mu_q: torch.Tensor, logvar_q: torch.Tensor, mu_p: torch.Tensor,
                logvar_p: torch.Tensor) -> torch.Tensor:
    """KL(N(mu_q, e^logvar_q) || N(mu_p, e^logvar_p)) summed over elements."""
    return 0.5 * (logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p) ** 2) / logvar_p.exp() - 1.0).sum()


class BayesLinear(nn.Module):
    """A mean-field Gaussian linear layer with its prior held in buffers."""

    def __init__(self, in_dim: int, out_dim: int, generator: torch.Generator, *,
                 logvar_init: float = -6.0, prior_logvar: float = 0.0) -> None:
        super().__init__()
        bound = 1.0 / float(np.sqrt(in_dim))
        self.w_mu = nn.Parameter(torch.empty(out_dim, in_dim).uniform_(-bound, bound, generator=generator))
        self.b_mu = nn.Parameter(torch.empty(out_dim).uniform_(-bound, bound, generator=generator))
        self.w_logvar = nn.Parameter(torch.full((out_dim, in_dim), float(logvar_init)))
        self.b_logvar = nn.Parameter(torch.full((out_dim,), float(logvar_init)))
        self.register_buffer("prior_w_mu", torch.zeros(out_dim, in_dim))
        self.register_buffer("prior_b_mu", torch.zeros(out_dim))
        self.register_buffer("prior_w_logvar", torch.full((out_dim, in_dim), float(prior_logvar)))
        self.register_buffer("prior_b_logvar", torch.full((out_dim,), float(prior_logvar)))

    def forward(self, x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        if generator is None:
            return F.linear(x, self.w_mu, self.b_mu)
        eps_w = torch.randn(self.w_mu.shape, generator=generator, device=self.w_mu.device)
        eps_b = torch.randn(self.b_mu.shape, generator=generator, device=self.b_mu.device)
        w = self.w_mu + (0.5 * self.w_logvar).exp() * eps_w
        b = self.b_mu + (0.5 * self.b_logvar).exp() * eps_b
        return F.linear(x, w, b)

    def kl(self) -> torch.Tensor:
        return (gaussian_kl(self.w_mu, self.w_logvar, self.prior_w_mu, self.prior_w_logvar)
                + gaussian_kl(self.b_mu, self.b_logvar, self.prior_b_mu, self.prior_b_logvar))

    @torch.no_grad()
    def set_prior_to_posterior(self) -> None:
        self.prior_w_mu.copy_(self.w_mu)
        self.prior_b_mu.copy_(self.b_mu)
        self.prior_w_logvar.copy_(self.w_logvar)
        self.prior_b_logvar.copy_(self.b_logvar)


@dataclass(frozen=True)
class VCLConfig(BCConfig):
    kl_weight: float = doc_field(1.0, "lambda: the loss adds lambda * KL(q || prior) / (transitions of the task).")
    posterior_logvar_init: float = doc_field(-6.0, "Initial log-variance of every posterior weight.")
    prior_logvar: float = doc_field(0.0, "Log-variance of the first prior N(0, e^prior_logvar) (0: N(0, 1)).")


class VCL(BCLearner):
    """Variational continual learning: mean-field Gaussian BC with KL to the previous posterior."""

    Config = VCLConfig
    refusal_reason = OWN_WAY_REFUSAL   # Bayesian layers with sampled weights: another network, not hooks on it

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.kl_scale = 0.0   # kl_weight / N_t on tasks after the first, else 0

    def build_policy(self, in_dim: int, out_dim: int, generator: torch.Generator) -> nn.Module:
        c = self.config

        def factory(a: int, b: int, g: torch.Generator) -> BayesLinear:
            return BayesLinear(a, b, g, logvar_init=c.posterior_logvar_init, prior_logvar=c.prior_logvar)

        return MLP(in_dim, out_dim, tuple(c.hidden_sizes), c.activation, c.layer_norm, generator,
                   layer_factory=factory)

    def bayes_layers(self) -> list[BayesLinear]:
        return [m for m in self.network.modules() if isinstance(m, BayesLinear)]

    def kl(self) -> torch.Tensor:
        """KL(q || prior) summed over every Gaussian parameter of the policy."""
        return torch.stack([layer.kl() for layer in self.bayes_layers()]).sum()

    def on_begin_task(self, i: int, data: OfflineDataset) -> None:
        if i > 0:
            for layer in self.bayes_layers():
                layer.set_prior_to_posterior()
            self.kl_scale = self.config.kl_weight / max(data.num_transitions, 1)
        else:
            self.kl_scale = 0.0

    def forward_train(self, x: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return self.network(x, generator=self.train_gen)

    def forward_eval(self, x: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        return self.network(x)

    def penalty(self) -> torch.Tensor | None:
        if self.kl_scale == 0.0:
            return None
        return self.kl_scale * self.kl()

    def after_backward(self) -> dict[str, float]:
        if self.task > 0 and self.network.norm is not None:
            for p in self.network.norm.parameters():
                p.grad = None
        return {}

    def own_state(self) -> dict[str, Any]:
        return {"kl_scale": self.kl_scale}

    def load_own_state(self, state: dict[str, Any]) -> None:
        self.kl_scale = float(state["kl_scale"])
