"""The temporal U-Net of Continual Diffuser (Hu et al. 2024), with optional per-task LoRA adapters.

Architecture as described in the paper and the authors' code (which builds on Janner et al.'s
Diffuser U-Net): a 1-D U-Net over the time axis of a `[obs | act]` window. Each level has two
residual temporal blocks (Conv1d kernel 5 -> GroupNorm(8) -> Mish, twice, plus a 1x1 residual
convolution when the width changes); downsampling by Conv1d(k3, s2, p1), upsampling by
ConvTranspose1d(k4, s2, p1), two middle blocks, skip concatenation, and a head of one Conv1d block
and a 1x1 convolution. The embedding is a sinusoidal time embedding passed through an MLP
(dim -> 4 dim -> dim), concatenated with a condition embedding (task vector or return, through an
MLP to `dim`); every residual block adds `Linear(Mish(embedding))` to its first convolution's
output. The condition embedding is multiplied by a 0/1 mask per row, which is how condition
dropout and the unconditional pass of classifier-free guidance are expressed.

Written for this project from the paper's description; no code was copied. Deviations:
- LoRA adapters (for CoD-LoRA) are a small module of this file (`ConvLoRA`), not `peft`: every
  adapter of every task exists from construction (so the optimizer, EMA copy and state dict have a
  fixed structure) and one forward routes each batch row through its own task's adapter, which
  the batched, multi-task `act()` needs during training and evaluation alike.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F


class SinusoidalPosEmb(nn.Module):
    """The transformer sinusoidal embedding of a (float) diffusion timestep."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"sinusoidal embedding needs an even dim, got {dim}")
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32)
                          / max(half - 1, 1))
        args = t.float()[:, None] * freqs[None, :]
        return torch.cat([args.sin(), args.cos()], dim=-1)


Routes = list[tuple[int, torch.Tensor]]


def routes_of(slots: torch.Tensor | None) -> Routes | None:
    """`(slot, row indices)` for every adapter slot >= 0 present in `slots` [B] (None: no LoRA)."""
    if slots is None:
        return None
    return [(int(s), (slots == s).nonzero(as_tuple=True)[0]) for s in torch.unique(slots).tolist() if s >= 0]


class ConvLoRA(nn.Module):
    """Low-rank adapters of one Conv1d layer, one adapter per slot (task).

    The update of slot s is `B_s(A_s(x)) * alpha / rank` where `A_s` is a Conv1d with the base
    layer's kernel and padding (in -> rank) and `B_s` a 1x1 Conv1d (rank -> out), zero-initialized
    so a new adapter starts as the identity of the base layer. `forward(x, routes)` applies to the
    rows of each `(slot, rows)` route that slot's adapter (rows of no route get none): one small
    convolution per slot present in the batch (`routes_of(slots)` builds the routes).
    """

    def __init__(self, base: nn.Conv1d, num_slots: int, rank: int, alpha: float | None = None) -> None:
        super().__init__()
        if rank < 1:
            raise ValueError(f"LoRA rank must be >= 1, got {rank}")
        self.num_slots, self.rank = num_slots, rank
        self.scale = (alpha if alpha is not None else rank) / rank
        k = base.kernel_size[0]
        self.padding = base.padding[0]
        self.A = nn.ParameterList()
        self.B = nn.ParameterList()
        for _ in range(num_slots):
            a = torch.empty(rank, base.in_channels, k)
            nn.init.kaiming_uniform_(a, a=math.sqrt(5))
            self.A.append(nn.Parameter(a))
            self.B.append(nn.Parameter(torch.zeros(base.out_channels, rank)))

    def slot_parameters(self, slot: int) -> list[nn.Parameter]:
        return [self.A[slot], self.B[slot]]

    def forward(self, x: torch.Tensor, routes: Routes) -> torch.Tensor | None:
        out = None
        for s, rows in routes:
            h = F.conv1d(x[rows], self.A[s].to(x.dtype), padding=self.padding)
            h = torch.einsum("or,brl->bol", self.B[s].to(h.dtype), h) * self.scale
            if out is None:
                out = x.new_zeros((x.shape[0], h.shape[1], h.shape[2]), dtype=h.dtype)
            out = out.index_add(0, rows, h)
        return out


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish, with optional per-slot LoRA on the convolution."""

    def __init__(self, cin: int, cout: int, kernel: int, groups: int = 8) -> None:
        super().__init__()
        self.conv = nn.Conv1d(cin, cout, kernel, padding=kernel // 2)
        self.norm = nn.GroupNorm(groups, cout)
        self.act = nn.Mish()
        self.lora: ConvLoRA | None = None

    def add_lora(self, num_slots: int, rank: int) -> None:
        self.lora = ConvLoRA(self.conv, num_slots, rank)

    def forward(self, x: torch.Tensor, routes: Routes | None = None) -> torch.Tensor:
        h = self.conv(x)
        if self.lora is not None and routes:
            delta = self.lora(x, routes)
            if delta is not None:
                h = h + delta.to(h.dtype)
        return self.act(self.norm(h))


class ResidualTemporalBlock(nn.Module):
    """Two Conv1d blocks; the embedding is added after the first; 1x1 residual when widths differ."""

    def __init__(self, cin: int, cout: int, embed_dim: int, kernel: int = 5, groups: int = 8) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(cin, cout, kernel, groups)
        self.block2 = Conv1dBlock(cout, cout, kernel, groups)
        self.emb = nn.Sequential(nn.Mish(), nn.Linear(embed_dim, cout))
        self.residual = nn.Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def conv_blocks(self) -> tuple[Conv1dBlock, Conv1dBlock]:
        return self.block1, self.block2

    def forward(self, x: torch.Tensor, emb: torch.Tensor, routes: Routes | None = None) -> torch.Tensor:
        h = self.block1(x, routes) + self.emb(emb)[:, :, None]
        h = self.block2(h, routes)
        return h + self.residual(x)


class TemporalUnet(nn.Module):
    """Noise-prediction network eps(x_t, t, c) over windows `x` of shape [B, H, transition_dim].

    `cond` is [B, cond_dim] (a task condition vector, or a scaled return for CoD-RCR);
    `cond_mask` [B] multiplies the condition embedding (1 keep, 0 drop). `slots` [B] picks each
    row's LoRA adapter (-1: none) when adapters were added with `add_lora`.
    """

    def __init__(self, transition_dim: int, cond_dim: int, dim: int = 128,
                 dim_mults: tuple[int, ...] = (1, 4, 8), kernel: int = 5, groups: int = 8) -> None:
        super().__init__()
        self.transition_dim, self.cond_dim, self.dim = transition_dim, cond_dim, dim
        self.dim_mults = tuple(dim_mults)
        widths = [transition_dim] + [dim * m for m in dim_mults]
        in_out = list(zip(widths[:-1], widths[1:], strict=True))
        embed_dim = 2 * dim
        self.time_mlp = nn.Sequential(SinusoidalPosEmb(dim), nn.Linear(dim, 4 * dim), nn.Mish(),
                                      nn.Linear(4 * dim, dim))
        self.cond_mlp = nn.Sequential(nn.Linear(cond_dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))

        self.downs = nn.ModuleList()
        n = len(in_out)
        for i, (cin, cout) in enumerate(in_out):
            last = i == n - 1
            self.downs.append(nn.ModuleList([
                ResidualTemporalBlock(cin, cout, embed_dim, kernel, groups),
                ResidualTemporalBlock(cout, cout, embed_dim, kernel, groups),
                nn.Conv1d(cout, cout, 3, stride=2, padding=1) if not last else nn.Identity(),
            ]))
        mid = widths[-1]
        self.mid1 = ResidualTemporalBlock(mid, mid, embed_dim, kernel, groups)
        self.mid2 = ResidualTemporalBlock(mid, mid, embed_dim, kernel, groups)
        self.ups = nn.ModuleList()
        for cin, cout in reversed(in_out[1:]):
            self.ups.append(nn.ModuleList([
                ResidualTemporalBlock(2 * cout, cin, embed_dim, kernel, groups),
                ResidualTemporalBlock(cin, cin, embed_dim, kernel, groups),
                nn.ConvTranspose1d(cin, cin, 4, stride=2, padding=1),
            ]))
        self.head = Conv1dBlock(dim, dim, kernel, groups)
        self.out = nn.Conv1d(dim, transition_dim, 1)
        self.num_downsamples = n - 1
        self.lora_slots = 0

    # ----------------------------------------------------------------- LoRA
    def residual_blocks(self) -> list[ResidualTemporalBlock]:
        """The residual blocks of the down, middle and up paths (where LoRA adapters go)."""
        blocks = [b for level in self.downs for b in level[:2]]
        blocks += [self.mid1, self.mid2]
        blocks += [b for level in self.ups for b in level[:2]]
        return blocks

    def add_lora(self, num_slots: int, rank: int) -> None:
        """Give every Conv1d of the down, middle and up residual blocks `num_slots` adapters."""
        for block in self.residual_blocks():
            for cb in block.conv_blocks():
                cb.add_lora(num_slots, rank)
        self.lora_slots = num_slots

    def lora_parameters(self, slot: int | None = None) -> list[nn.Parameter]:
        """Adapter parameters of one slot (or of all slots)."""
        out = []
        for block in self.residual_blocks():
            for cb in block.conv_blocks():
                if cb.lora is None:
                    continue
                slots = range(cb.lora.num_slots) if slot is None else [slot]
                for s in slots:
                    out += cb.lora.slot_parameters(s)
        return out

    def base_parameters(self) -> list[nn.Parameter]:
        """Every parameter that is not a LoRA adapter."""
        lora_ids = {id(p) for p in self.lora_parameters()}
        return [p for p in self.parameters() if id(p) not in lora_ids]

    # -------------------------------------------------------------- forward
    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor,
                cond_mask: torch.Tensor | None = None, slots: torch.Tensor | None = None) -> torch.Tensor:
        if x.shape[1] % (2 ** self.num_downsamples):
            raise ValueError(f"horizon {x.shape[1]} must be divisible by {2 ** self.num_downsamples}")
        c = self.cond_mlp(cond)
        if cond_mask is not None:
            c = c * cond_mask[:, None].to(c.dtype)
        emb = torch.cat([self.time_mlp(t), c], dim=-1)
        routes = routes_of(slots) if self.lora_slots else None
        h = x.transpose(1, 2)
        skips = []
        for res1, res2, down in self.downs:
            h = res1(h, emb, routes)
            h = res2(h, emb, routes)
            skips.append(h)
            h = down(h)
        h = self.mid1(h, emb, routes)
        h = self.mid2(h, emb, routes)
        for res1, res2, up in self.ups:
            h = torch.cat([h, skips.pop()], dim=1)
            h = res1(h, emb, routes)
            h = res2(h, emb, routes)
            h = up(h)
        h = self.out(self.head(h))
        return h.transpose(1, 2)
