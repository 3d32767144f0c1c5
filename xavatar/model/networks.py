"""Implicit MLPs (IDR/IGR style): positional encoding, weight norm, Softplus(β=100), skip
connection, conditioning at a chosen layer, geometric initialisation (seed §2.1)."""

import math

import torch
from torch import Tensor, nn
from torch.nn.utils.parametrizations import weight_norm


class PositionalEncoding(nn.Module):
    """x (…, d) → (…, d·(1 + 2F)): identity + sin/cos at frequencies 2^0 … 2^(F−1)."""

    def __init__(self, in_dim: int, frequencies: int) -> None:
        super().__init__()
        self.in_dim, self.frequencies = in_dim, frequencies
        self.register_buffer("bands", 2.0 ** torch.arange(frequencies), persistent=False)

    @property
    def out_dim(self) -> int:
        return self.in_dim * (1 + 2 * self.frequencies)

    def forward(self, x: Tensor) -> Tensor:
        if self.frequencies == 0:
            return x
        xb = x[..., None, :] * self.bands[:, None]  # (…, F, d)
        return torch.cat([x, torch.sin(xb).flatten(-2), torch.cos(xb).flatten(-2)], dim=-1)


class ImplicitMLP(nn.Module):
    """f(x, cond) with ``depth`` hidden layers of ``width``.

    Args:
        in_dim: raw input size (3 for points); encoded with ``frequencies`` PE bands.
        out_dim: output size.
        cond_dim: raw condition size (0 = none); embedded to ``cond_embed`` by a linear layer
            when ``cond_embed > 0`` (X-Avatar's ``lin_p0``), and concatenated at layer 0.
        skip: hidden layer index where the encoded input is re-injected (None = no skip).
        geometric_init: "occupancy" (logit > 0 inside a sphere of radius ~1), "sdf", or None.
        return_features: forward also returns (condition embedding, last hidden activation).
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        width: int,
        depth: int,
        frequencies: int = 0,
        cond_dim: int = 0,
        cond_embed: int = 0,
        skip: int | None = None,
        geometric_init: str | None = None,
        use_weight_norm: bool = True,
        beta: float = 100.0,
    ) -> None:
        super().__init__()
        self.encoding = PositionalEncoding(in_dim, frequencies)
        enc = self.encoding.out_dim
        self.cond_dim = cond_dim
        self.embed = nn.Linear(cond_dim, cond_embed) if cond_dim and cond_embed > 0 else None
        cond_width = cond_embed if self.embed is not None else cond_dim
        self.cond_width = cond_width
        self.skip = skip
        dims = [enc + cond_width] + [width] * depth + [out_dim]
        layers = []
        for i in range(depth + 1):
            out = dims[i + 1]
            if skip is not None and i + 1 == skip:
                out = width - enc  # the skip layer concatenates the encoded input
            lin = nn.Linear(dims[i], out)
            if geometric_init:
                self._geometric_init(lin, i, depth, enc, in_dim, geometric_init)
            layers.append(weight_norm(lin) if use_weight_norm else lin)
        self.layers = nn.ModuleList(layers)
        self.activation = nn.Softplus(beta=beta)

    def _geometric_init(self, lin: nn.Linear, i: int, depth: int, enc: int, raw: int, kind: str):
        out_dim, in_dim = lin.weight.shape
        with torch.no_grad():
            if i == depth:  # last layer: a sphere
                sign = -1.0 if kind == "occupancy" else 1.0
                lin.weight.normal_(sign * math.sqrt(math.pi) / math.sqrt(in_dim), 1e-4)
                lin.bias.fill_(1.0 if kind == "occupancy" else -1.0)
                return
            lin.bias.zero_()
            lin.weight.normal_(0.0, math.sqrt(2) / math.sqrt(out_dim))
            if i == 0:
                lin.weight[:, raw:] = 0.0  # only raw xyz drives layer 0 (PE and condition off)
            elif self.skip is not None and i == self.skip:
                lin.weight[:, -(enc - raw) :] = 0.0  # re-injected PE columns off, xyz kept

    def forward(
        self, x: Tensor, cond: Tensor | None = None, return_features: bool = False
    ) -> Tensor | tuple[Tensor, Tensor, Tensor]:
        """x (…, in_dim), cond (…, cond_dim) broadcastable → (…, out_dim)."""
        enc = self.encoding(x)
        embedded = None
        h = enc
        if self.cond_dim:
            embedded = self.embed(cond) if self.embed is not None else cond
            h = torch.cat([h, embedded.expand(*enc.shape[:-1], -1)], dim=-1)
        last = h
        for i, layer in enumerate(self.layers):
            if self.skip is not None and i == self.skip:
                h = torch.cat([h, enc], dim=-1) / math.sqrt(2)
            h = layer(h)
            if i < len(self.layers) - 1:
                h = self.activation(h)
                last = h
        if return_features:
            return h, embedded, last.detach()
        return h
