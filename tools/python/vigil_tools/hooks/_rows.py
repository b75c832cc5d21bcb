"""Small pieces the taps share: where a forward's tokens fall in the tapped ranges, vigil's own
RoPE (to check it against the model's), and host views of tensors."""

import numpy as np
import torch


class TapError(RuntimeError):
    """A tap that cannot give the tensor it was asked for (wrong layer, range or model)."""


class Ranges:
    """Contiguous ranges of sequence indices, laid end to end in one buffer, and which of
    their rows this step has seen."""

    def __init__(self, ranges):
        self.ranges = [(int(lo), int(hi)) for lo, hi in ranges]
        self.n = sum(hi - lo for lo, hi in self.ranges)
        self.seen = np.zeros(self.n, dtype=bool)

    @property
    def indices(self):
        return [s for lo, hi in self.ranges for s in range(lo, hi)]

    def overlaps(self, start, t):
        """(local lo, local hi, buffer offset) of each range's part in tokens start…start+t."""
        out, offset = [], 0
        for lo, hi in self.ranges:
            a, b = max(lo, start), min(hi, start + t)
            if a < b:
                out.append((a - start, b - start, offset + a - lo))
            offset += hi - lo
        return out

    def mark(self, offset, n):
        self.seen[offset:offset + n] = True

    def missing(self):
        return [s for s, f in zip(self.indices, self.seen) if not f]


def heads(t, n):
    """[B, T, n·d] or [B, T, n, d] → [T, n, d] (batch 1)."""
    if t.shape[0] != 1:
        raise TapError(f"vigil taps one observation per step; the batch is {t.shape[0]}")
    return t[0].reshape(t.shape[1], n, -1)


def vigil_rotate(x, pos, theta):
    """vigil's half-split RoPE (src/kernels/rope.rs) of x [r, h, d] at positions [r], in f64."""
    d = x.shape[-1]
    inv = torch.tensor(float(theta), dtype=torch.float64) ** (
        -torch.arange(0, d // 2, dtype=torch.float64) * 2.0 / d)
    ang = pos.to(torch.float64)[:, None] * inv.to(pos.device)[None, :]
    cos, sin = ang.cos()[:, None, :], ang.sin()[:, None, :]
    x = x.to(torch.float64)
    a, b = x[..., : d // 2], x[..., d // 2:]
    return torch.cat([a * cos - b * sin, b * cos + a * sin], dim=-1)


def deviation(ours, theirs):
    """Largest |ours − theirs|, and whether it is within the model dtype's rounding."""
    err = float((ours - theirs.to(torch.float64)).abs().max())
    eps = torch.finfo(theirs.dtype).eps
    return err, err <= 8 * eps * max(1.0, float(theirs.abs().max())) + 1e-5


def ranges_text(indices):
    """[3, 4, 5, 9] → '3..6, 9..10' for messages."""
    out, run = [], None
    for s in indices:
        if run and s == run[1]:
            run[1] += 1
        else:
            if run:
                out.append(run)
            run = [s, s + 1]
    if run:
        out.append(run)
    return ", ".join(f"{a}..{b}" for a, b in out)


def first_tensor(args, kwargs):
    """A block's hidden states: its first positional argument or output, or `hidden_states`."""
    if isinstance(args, torch.Tensor):
        return args
    if args:
        return args[0] if isinstance(args[0], torch.Tensor) else args[0][0]
    return kwargs["hidden_states"]


def host(t, pinned):
    """`t` in host memory: as it is on the CPU, else through a pinned buffer kept in `pinned`
    (one per shape and dtype), copied without waiting; the caller synchronises once."""
    if t.device.type == "cpu":
        return t.contiguous()
    key = (tuple(t.shape), t.dtype)
    buf = pinned.get(key)
    if buf is None:
        buf = pinned[key] = torch.empty(t.shape, dtype=t.dtype, pin_memory=True)
    buf.copy_(t, non_blocking=True)
    return buf


def as_numpy(t):
    """A host tensor as (numpy array, dtype name for the publisher): bf16 travels as its bits."""
    if t.dtype == torch.bfloat16:
        return t.view(torch.uint16).numpy(), "bf16"
    return t.numpy(), None
