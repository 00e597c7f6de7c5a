"""Flat parameter buffers: every parameter of a network group a view of one vector, and Adam on it.

With the parameters (and their gradients) laid out in one contiguous float32 vector each, the
optimiser step and the Polyak average of a whole network are one vector operation each:
:meth:`FlatAdam.step` is the public ``torch.optim.adam.adam`` (the kernel behind
``torch.optim.Adam(fused=True)``) on a single tensor, without the optimiser class's per-step
bookkeeping, and a target network's average is ``target.data.lerp_(online.data, tau)``.
The modules keep their ``nn.Parameter`` objects (state dicts, ``load_state_dict`` and autograd
work as before): only the storage they point at moves into the flat vector.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.optim.adam import adam


class FlatParameters:
    """The parameters ``params`` (in that order) moved into one flat vector ``data``, each
    ``params[i]`` a view of it, and a flat gradient vector ``grad`` with one view per parameter
    (``grads[i]``, shaped like ``params[i]``), written by whoever computes gradients."""

    def __init__(self, params: Sequence[nn.Parameter]) -> None:
        self.params = list(params)
        sizes = [p.numel() for p in self.params]
        dtypes = {p.dtype for p in self.params}
        if len(dtypes) != 1:
            raise ValueError(f"a flat buffer holds one dtype, got {sorted(map(str, dtypes))}")
        self.data = torch.empty(sum(sizes), dtype=dtypes.pop())
        self.grad = torch.zeros_like(self.data)
        self.grads: list[Tensor] = []
        offset = 0
        with torch.no_grad():
            for p, n in zip(self.params, sizes, strict=True):
                view = self.data[offset: offset + n].view_as(p)
                view.copy_(p)
                p.data = view  # the Parameter object stays; its storage is now the flat vector's
                self.grads.append(self.grad[offset: offset + n].view_as(p))
                offset += n

    def __len__(self) -> int:
        return int(self.data.numel())


class FlatAdam:
    """Adam (PyTorch's defaults: betas (0.9, 0.999), eps 1e-8, no weight decay) on a
    :class:`FlatParameters`, one fused step over the whole vector with the gradient in its
    ``grad``; bit for bit ``torch.optim.Adam(fused=True)`` on the same parameters."""

    def __init__(self, flat: FlatParameters, lr: float) -> None:
        self.flat, self.lr = flat, lr
        self.exp_avg = torch.zeros_like(flat.data)
        self.exp_avg_sq = torch.zeros_like(flat.data)
        self.step_count = torch.zeros((), dtype=torch.float32)

    def step(self) -> None:
        """One Adam step of every parameter, with the gradients in ``flat.grad``."""
        adam_steps([self], [self.flat.grad])

    def rebind(self, flat: FlatParameters) -> None:
        """Step ``flat`` from now on (the same parameters, moved: after a copy of the network)."""
        if len(flat) != len(self.flat):
            raise ValueError(f"{len(flat)} parameters, the moments hold {len(self.flat)}")
        self.flat = flat


def adam_steps(opts: Sequence[FlatAdam], grads: Sequence[Tensor]) -> None:
    """One Adam step of each optimiser in ``opts`` with the flat gradient ``grads[i]`` (any
    tensor of its vector's size), all in one fused call: the same bits as each ``step()`` alone
    (the kernel treats every tensor of the list on its own). The learning rate is the first's;
    a batch of clients shares its configuration."""
    if len({opt.lr for opt in opts}) > 1:
        raise ValueError("one fused Adam call needs one learning rate")
    adam([o.flat.data for o in opts], list(grads), [o.exp_avg for o in opts],
         [o.exp_avg_sq for o in opts], [], [o.step_count for o in opts], fused=True,
         amsgrad=False, beta1=0.9, beta2=0.999, lr=opts[0].lr, weight_decay=0.0, eps=1e-8,
         maximize=False)
