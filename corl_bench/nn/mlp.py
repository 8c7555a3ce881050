"""The multilayer perceptron of the project's models: the BC policy, the Decision Diffuser's
inverse dynamics, CRIL's dynamics model; its layers initialized from an explicit generator."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "relu": F.relu, "tanh": torch.tanh, "elu": F.elu, "mish": F.mish, "gelu": F.gelu,
}


def init_linear_(weight: torch.Tensor, bias: torch.Tensor | None, generator: torch.Generator) -> None:
    """PyTorch's default Linear initialization, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), drawn from
    `generator` instead of the global RNG."""
    bound = 1.0 / float(np.sqrt(weight.shape[1]))
    with torch.no_grad():
        weight.uniform_(-bound, bound, generator=generator)
        if bias is not None:
            bias.uniform_(-bound, bound, generator=generator)


def make_linear(in_dim: int, out_dim: int, generator: torch.Generator) -> nn.Linear:
    layer = torch.nn.utils.skip_init(nn.Linear, in_dim, out_dim)
    init_linear_(layer.weight, layer.bias, generator)
    return layer


#: The widest hidden layer a config may ask for (a 10^8-wide layer is an allocation error, not a network).
MAX_WIDTH = 65_536


class MLP(nn.Module):
    """in -> hidden... -> out; optional LayerNorm + tanh after the first layer.

    `layer_factory(in_dim, out_dim, generator)` builds each linear layer (VCL passes its
    mean-field Gaussian layer); keyword arguments of `forward` are handed to every layer.
    """

    def __init__(self, in_dim: int, out_dim: int, hidden_sizes: tuple[int, ...], activation: str,
                 layer_norm: bool, generator: torch.Generator,
                 layer_factory: Callable[[int, int, torch.Generator], nn.Module] = make_linear) -> None:
        super().__init__()
        if not all(isinstance(h, int) and 1 <= h <= MAX_WIDTH for h in hidden_sizes):
            raise ValueError(f"hidden_sizes must be layer widths in 1..{MAX_WIDTH:,}; got {tuple(hidden_sizes)}")
        sizes = (in_dim, *hidden_sizes, out_dim)
        self.linears = nn.ModuleList(layer_factory(a, b, generator) for a, b in zip(sizes[:-1], sizes[1:]))
        self.norm = nn.LayerNorm(sizes[1]) if layer_norm else None
        self.activation_name = activation

    def forward(self, x: torch.Tensor, **layer_kwargs: Any) -> torch.Tensor:
        act = ACTIVATIONS[self.activation_name]
        last = len(self.linears) - 1
        for k, lin in enumerate(self.linears):
            x = lin(x, **layer_kwargs) if layer_kwargs else lin(x)
            if k < last:
                x = torch.tanh(self.norm(x)) if (k == 0 and self.norm is not None) else act(x)
        return x
