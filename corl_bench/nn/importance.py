"""Per-parameter importances from per-sample gradients (`torch.func`): the diagonal Fisher and
MAS's output sensitivity, for any network and any per-sample loss.

The regularizer plugins (EWC, MAS) ask their learner for importances; the BC policy and the
diffusion planner each say what one sample's loss (or output) is and call these."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import torch
from torch import nn
from torch.func import functional_call, grad, jacrev, vmap


def per_sample(fn: Callable, module: nn.Module, inputs: tuple[torch.Tensor, ...],
               chunk: int) -> Iterator[dict[str, torch.Tensor]]:
    """`vmap(fn)(params, buffers, *rows)` over the rows of `inputs`, `chunk` rows at a time;
    yields dicts name -> [chunk, *shape] (`fn` maps one row's tensors to a per-row value)."""
    params = {n: p.detach() for n, p in module.named_parameters()}
    buffers = {n: b.detach() for n, b in module.named_buffers()}
    batched = vmap(fn, in_dims=(None, None) + (0,) * len(inputs), randomness="error")
    n = inputs[0].shape[0]
    for s in range(0, n, chunk):
        yield batched(params, buffers, *(x[s:s + chunk] for x in inputs))


def mean_squared_grads(loss_of_row: Callable, module: nn.Module, inputs: tuple[torch.Tensor, ...], *,
                       chunk: int = 64, absolute: bool = False) -> dict[str, torch.Tensor]:
    """mean_i (d loss_i / d theta)^2 (the empirical diagonal Fisher when loss_i is a negative
    log-likelihood), or with `absolute` mean_i |d loss_i / d theta| (MAS with loss_i the squared
    output norm). `loss_of_row(params, buffers, *row)` computes one row's scalar with
    `functional_call(module, (params, buffers), ...)`."""
    total = {n: torch.zeros_like(p) for n, p in module.named_parameters()}
    for g in per_sample(grad(loss_of_row), module, inputs, chunk):
        for n in total:
            total[n] += (g[n].abs() if absolute else g[n] ** 2).sum(0)
    return {n: v / inputs[0].shape[0] for n, v in total.items()}


def fisher_diagonal(module: nn.Module, x: torch.Tensor, a: torch.Tensor, *, kind: str = "empirical",
                    chunk: int = 64) -> dict[str, torch.Tensor]:
    """Diagonal Fisher of a unit-variance Gaussian policy `N(module(x), I)` over rows of (x, a).
    empirical: mean_i (d/dtheta 0.5 ||f(x_i) - a_i||^2)^2;  exact: mean_i sum_d (df_d(x_i)/dtheta)^2.
    """
    if kind not in ("empirical", "exact"):
        raise ValueError(f"fisher must be 'empirical' or 'exact', got {kind!r}")

    def output(params, buffers, xi):
        return functional_call(module, (params, buffers), (xi[None],))[0]

    if kind == "empirical":
        def nll(params, buffers, xi, ai):
            return 0.5 * ((output(params, buffers, xi) - ai) ** 2).sum()

        return mean_squared_grads(nll, module, (x, a), chunk=chunk)
    total = {n: torch.zeros_like(p) for n, p in module.named_parameters()}
    for jac in per_sample(jacrev(output), module, (x,), chunk):
        for n in total:
            total[n] += (jac[n] ** 2).sum((0, 1))
    return {n: v / x.shape[0] for n, v in total.items()}


def mas_importance(module: nn.Module, x: torch.Tensor, *, chunk: int = 64) -> dict[str, torch.Tensor]:
    """MAS importance: mean_i |d ||f(x_i)||^2 / d theta|."""

    def sq_norm(params, buffers, xi):
        return (functional_call(module, (params, buffers), (xi[None],)) ** 2).sum()

    return mean_squared_grads(sq_norm, module, (x,), chunk=chunk, absolute=True)
