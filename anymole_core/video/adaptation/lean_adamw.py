"""AdamW for ICAdapt without a full fp32 gradient set in ``p.grad`` or a full fp32 moment set.

The update is torch.optim.AdamW's (decoupled weight decay, bias correction, eps outside the square
root, the same operation order as its single-tensor path) after torch.nn.utils.clip_grad_norm_'s
global-norm clip. What changes is where the numbers live:

- a post-accumulate-grad hook takes each parameter's gradient as soon as autograd has finished it,
  adds it to that parameter's gradient store and drops ``p.grad``, so autograd never holds more than
  the gradients it is still finishing;
- the store is fp32 (the same sums torch's accumulation makes) or bf16 with stochastic rounding;
- the moments are fp32, bf16 or 8-bit blocks (float8 e4m3 codes with one fp32 scale per 256
  values, the second moment kept as its square root), rounded stochastically so that repeated small
  EMA increments (1 - beta2 = 1e-3 is below half a bf16 ulp) are not lost to round-to-nearest;
- the update runs parameter by parameter in chunks of ``CHUNK`` values, so its temporaries are a few
  MB, not a model-sized multiple as with torch's foreach implementation.

Why a gradient store at all: accumulation over micro-batches needs every micro-batch's gradient until
the last one, and the global-norm clip needs the whole gradient's norm before any parameter may move.
Only with one micro-batch and no clip can the update run inside the hook ("fused"), with no store.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator, Literal, Optional, Sequence

import torch
from torch import Tensor, nn

Precision = Literal["fp32", "bf16", "8bit"]
CHUNK = 1 << 22     # values per update chunk (a multiple of BLOCK)
BLOCK = 256         # values per 8-bit block (one fp32 scale each)
F8 = torch.float8_e4m3fn
F8_MAX = 448.0      # largest finite float8 e4m3fn


# ----------------------------------------------------------------------------- stochastic rounding


def round_bf16(x: Tensor, gen: torch.Generator) -> Tensor:
    """fp32 -> bf16, rounded up or down with probability by distance (E[result] = x).

    Adds 16 random low bits to the fp32 pattern and truncates: the carry reaches the kept bits
    with probability equal to the dropped fraction. The sign bit is untouched, so it works on
    magnitudes for negative values too."""
    bits = x.detach().float().contiguous().view(torch.int32)
    noise = torch.randint(0, 1 << 16, bits.shape, generator=gen, dtype=torch.int32, device=bits.device)
    return ((bits + noise) & -65536).view(torch.float32).to(torch.bfloat16)


def round_f8(y: Tensor, gen: torch.Generator) -> Tensor:
    """fp32 with |y| <= 448 -> float8 e4m3fn, stochastically rounded between its two neighbours.

    In the binade [2^(e-1), 2^e) e4m3's spacing is 2^(e-4) (3 mantissa bits), 2^-9 below the
    normal range; the lower neighbour is the value floored to that grid, the upper one a step above
    (both exact in e4m3, so the final cast rounds nothing)."""
    a = y.abs()
    _, e = torch.frexp(a)
    ulp = torch.ldexp(torch.ones_like(a), (e - 4).clamp_(min=-9))
    lo = torch.floor(a / ulp) * ulp
    up = torch.rand(a.shape, generator=gen, device=a.device) < (a - lo) / ulp
    return torch.where(up, lo + ulp, lo).clamp_(max=F8_MAX).copysign(y).to(F8)


# ----------------------------------------------------------------------------- stores


class Store:
    """One tensor's worth of values (a moment or a gradient store) in some precision.

    ``get(lo, hi)`` gives fp32 values of the flat range, ``put(lo, hi, x)`` stores them; ranges are
    multiples of BLOCK except at the end."""

    def __init__(self, n: int, precision: Precision, device: torch.device, sqrt: bool = False):
        self.n, self.precision, self.sqrt = n, precision, sqrt
        if precision == "fp32":
            self.data = torch.zeros(n, dtype=torch.float32, device=device)
        elif precision == "bf16":
            self.data = torch.zeros(n, dtype=torch.bfloat16, device=device)
        elif precision == "8bit":
            nb = -(-n // BLOCK)
            self.data = torch.zeros(nb * BLOCK, dtype=F8, device=device)
            self.scale = torch.zeros(nb, dtype=torch.float32, device=device)
        else:
            raise ValueError(f"unknown precision {precision!r}: use fp32, bf16 or 8bit")

    @classmethod
    def wrap_fp32(cls, t: Tensor) -> "Store":
        """An fp32 store that owns ``t`` (flattened) without copying it."""
        s = cls.__new__(cls)
        s.n, s.precision, s.sqrt, s.data = t.numel(), "fp32", False, t.reshape(-1)
        return s

    @property
    def nbytes(self) -> int:
        extra = self.scale.numel() * 4 if self.precision == "8bit" else 0
        return self.data.numel() * self.data.element_size() + extra

    def get(self, lo: int, hi: int) -> Tensor:
        if self.precision == "fp32":
            return self.data[lo:hi]
        if self.precision == "bf16":
            return self.data[lo:hi].float()
        b0, b1 = lo // BLOCK, -(-hi // BLOCK)
        codes = self.data[b0 * BLOCK:b1 * BLOCK].float().view(b1 - b0, BLOCK)
        x = (codes * (self.scale[b0:b1, None] / F8_MAX)).reshape(-1)[: hi - lo]
        return x * x if self.sqrt else x

    def put(self, lo: int, hi: int, x: Tensor, gen: torch.Generator) -> None:
        if self.precision == "fp32":
            if x.data_ptr() != self.data[lo:hi].data_ptr():
                self.data[lo:hi] = x
            return
        if self.precision == "bf16":
            self.data[lo:hi] = round_bf16(x, gen)
            return
        if self.sqrt:
            x = x.sqrt()
        b0, b1 = lo // BLOCK, -(-hi // BLOCK)
        pad = (b1 - b0) * BLOCK - (hi - lo)
        blocks = torch.nn.functional.pad(x, (0, pad)).view(b1 - b0, BLOCK)
        scale = blocks.abs().amax(dim=1)
        self.scale[b0:b1] = scale
        y = blocks * (F8_MAX / torch.where(scale > 0, scale, 1.0))[:, None]
        self.data[b0 * BLOCK:b1 * BLOCK] = round_f8(y.clamp_(-F8_MAX, F8_MAX), gen).reshape(-1)


def chunks(n: int) -> Iterator[tuple[int, int]]:
    for lo in range(0, n, CHUNK):
        yield lo, min(lo + CHUNK, n)


# ----------------------------------------------------------------------------- the optimiser


@dataclass(frozen=True)
class LeanSettings:
    lr: float = 1e-5
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    weight_decay: float = 0.01        # torch.optim.AdamW's default, as the research code
    max_grad_norm: float = 0.0        # > 0: clip_grad_norm_ over all parameters first
    moments: Precision = "fp32"
    grad_store: Literal["fp32", "bf16"] = "fp32"
    seed: int = 0                     # stochastic rounding


class LeanAdamW:
    """AdamW whose gradients go through post-accumulate-grad hooks into compact stores.

    Use::

        opt = LeanAdamW(params, LeanSettings(...))
        with opt.attached():
            for step ...:
                for k in range(accum):
                    opt.micro_batch(k, accum)
                    loss_k.backward()
                opt.step()
    """

    def __init__(self, params: Sequence[nn.Parameter], settings: LeanSettings = LeanSettings()):
        self.params = [p for p in params if p.requires_grad]
        for p in self.params:
            if p.dtype != torch.float32:
                raise TypeError(f"LeanAdamW keeps fp32 master weights; got a {p.dtype} parameter")
        self.s = settings
        self.gen = torch.Generator(device=self.params[0].device if self.params else "cpu").manual_seed(settings.seed)
        self.index = {id(p): i for i, p in enumerate(self.params)}
        self.steps = [0] * len(self.params)
        # moments allocated now, not at the first update (torch's way): interleaved with the gradient
        # stores being freed they fragment the heap (measured: +1.8 GiB resident at full size, glibc)
        self.m = [Store(p.numel(), settings.moments, p.device) for p in self.params]
        self.v = [Store(p.numel(), settings.moments, p.device, sqrt=True) for p in self.params]
        self.grads: dict[int, Store] = {}
        self.sq_norms: dict[int, Tensor] = {}
        self.k, self.accum = 0, 1
        self._handles: list = []

    # -- wiring -----------------------------------------------------------------------------------
    @contextmanager
    def attached(self) -> Iterator["LeanAdamW"]:
        """Hooks on every parameter for the duration (removed on exit, also on error)."""
        self._handles = [p.register_post_accumulate_grad_hook(self._hook) for p in self.params]
        try:
            yield self
        finally:
            for h in self._handles:
                h.remove()
            self._handles = []
            self.grads.clear()
            self.sq_norms.clear()

    @property
    def fused(self) -> bool:
        return self.accum == 1 and self.s.max_grad_norm <= 0

    def micro_batch(self, k: int, accum: int) -> None:
        """Say which micro-batch (0 .. accum-1) the next backward belongs to."""
        if k == 0:
            self.grads.clear()
            self.sq_norms.clear()
        self.k, self.accum = k, accum


    # -- hooks ------------------------------------------------------------------------------------
    def _hook(self, p: nn.Parameter) -> None:
        g, p.grad = p.grad, None
        i = self.index[id(p)]
        if self.fused:
            self._update(i, Store.wrap_fp32(g.detach()), None)
            return
        store = self.grads.get(i)
        if store is None:
            if self.s.grad_store == "fp32":
                store = Store.wrap_fp32(g.detach().float())
            else:
                store = Store(g.numel(), "bf16", g.device)
                flat = g.detach().reshape(-1)
                for lo, hi in chunks(store.n):
                    store.put(lo, hi, flat[lo:hi].float(), self.gen)
            self.grads[i] = store
        else:
            flat = g.detach().reshape(-1)
            for lo, hi in chunks(store.n):
                store.put(lo, hi, store.get(lo, hi) + flat[lo:hi], self.gen)
        del g
        if self.k == self.accum - 1 and self.s.max_grad_norm > 0:
            self.sq_norms[i] = self._norm(store)

    @staticmethod
    def _norm(store: Store) -> Tensor:
        if store.precision == "fp32":
            return torch.linalg.vector_norm(store.data, 2)
        parts = torch.stack([torch.linalg.vector_norm(store.get(lo, hi), 2) for lo, hi in chunks(store.n)])
        return torch.linalg.vector_norm(parts, 2)

    # -- the update -------------------------------------------------------------------------------
    def clip_coef(self) -> Optional[Tensor]:
        """clip_grad_norm_'s factor min(1, max_norm / (norm + 1e-6)), None without clipping."""
        if self.s.max_grad_norm <= 0 or not self.sq_norms:
            return None
        total = torch.linalg.vector_norm(torch.stack([self.sq_norms[i] for i in sorted(self.sq_norms)]), 2)
        return torch.clamp(self.s.max_grad_norm / (total + 1e-6), max=1.0)

    def step(self) -> None:
        """Apply the update to every parameter that received a gradient (after the last micro-batch)."""
        if self.fused:
            return
        coef = self.clip_coef()
        for i in sorted(self.grads):
            self._update(i, self.grads.pop(i), coef)
        self.sq_norms.clear()

    def _update(self, i: int, grad: Store, coef: Optional[Tensor]) -> None:
        p = self.params[i]
        s = self.s
        self.steps[i] += 1
        b1, b2 = s.betas
        step = float(self.steps[i])
        step_size = s.lr / (1 - b1 ** step)
        bc2_sqrt = (1 - b2 ** step) ** 0.5
        flat = p.data.view(-1)
        m, v = self.m[i], self.v[i]
        with torch.no_grad():
            for lo, hi in chunks(p.numel()):
                g = grad.get(lo, hi)
                if coef is not None:
                    g = g * coef
                w = flat[lo:hi]
                w.mul_(1 - s.lr * s.weight_decay)
                mc = m.get(lo, hi).lerp_(g, 1 - b1)
                vc = v.get(lo, hi).mul_(b2).addcmul_(g, g, value=1 - b2)
                w.addcdiv_(mc, (vc.sqrt() / bc2_sqrt).add_(s.eps), value=-step_size)
                m.put(lo, hi, mc, self.gen)
                v.put(lo, hi, vc, self.gen)
