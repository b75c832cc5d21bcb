"""The attention layer's tap: pre-RoPE Q and K from the projections, the model's own cos/sin
and mask from the attention block's arguments, and the rotated keys the cache holds.

During the forwards a hook only keeps references (the projections' outputs and cos/sin are
new tensors every forward, never written in place by transformers), so the model's step pays
almost nothing; `frames()` at the end of the step gathers the visual keys and emitting
queries, rotates the queries with the model's own `apply_rotary_pos_emb`, decides once whether
vigil's own rotation reproduces the model's, and takes every emitting query's log-sum-exp in
one batched product over the step's keys."""

import math
import sys

import torch

from ._rows import Ranges, TapError, deviation, heads, ranges_text, vigil_rotate


def rope_theta(config, attn):
    """The config's RoPE base θ and type for this block (per layer type where the family has
    several: Gemma 3)."""
    params = getattr(config, "rope_parameters", None) or {}
    if "rope_theta" not in params and getattr(config, "layer_types", None):
        params = params.get(config.layer_types[attn.layer_idx], {}) or {}
    theta = params.get("rope_theta", getattr(config, "rope_theta", None))
    return theta, params.get("rope_type", "default")


def check_args(attn, cameras, emitting):
    """Refuses an attention tap that could not give the model's attention, before any hook is
    registered."""
    if getattr(attn.config, "attn_logit_softcapping", None):
        raise TapError("attention logit soft-capping (Gemma 2) changes the scores: vigil's M_t "
                       "and vision share would not be the model's attention")
    if not cameras or len(cameras) > 4:
        raise TapError("the attention tap needs one to four cameras")
    if emitting is None or not 0 <= emitting[0] < emitting[1]:
        raise TapError(f"emitting=(start, end) must be a non-empty range, got {emitting}")
    seen = set()
    for c in cameras:
        if c.rows <= 0 or c.cols <= 0 or c.first_token < 0:
            raise TapError(f"camera {c}: empty patch grid or negative first token")
        if seen & set(c.tokens):
            raise TapError(f"camera {c} overlaps another camera's tokens")
        seen |= set(c.tokens)
    cfg = attn.config
    n_kv = getattr(cfg, "num_key_value_heads", None) or cfg.num_attention_heads
    if cfg.num_attention_heads % n_kv:
        raise TapError(f"{cfg.num_attention_heads} query heads do not group onto {n_kv} KV heads")


class AttentionTap:
    """Hooks on one attention block; `frames()` gives its `k_vis` and `q_act` tensors. The
    emitting queries may come from another stack's block of the same index attending over the
    same cache (π0's action expert over the VLM's prefix): `attn_q`; the visual keys always
    come from `attn`."""

    def __init__(self, taps, attn, layer, cameras, emitting, rope, attn_q=None):
        cfg = attn.config
        self.taps, self.layer, self.cameras = taps, layer, list(cameras)
        self.attn_k, self.attn_q = attn, attn if attn_q is None else attn_q
        if self.attn_q is not attn:
            qc = self.attn_q.config
            same = (qc.num_attention_heads, getattr(qc, "num_key_value_heads", None),
                    self.attn_q.head_dim) == (cfg.num_attention_heads,
                                              getattr(cfg, "num_key_value_heads", None),
                                              attn.head_dim)
            if not same or float(self.attn_q.scaling) != float(attn.scaling):
                raise TapError("the query stack's attention must have the key stack's heads, "
                               "head_dim and scaling (one attention over both, as in π0)")
        self.index = getattr(self.attn_q, "layer_idx", layer - 1)
        self.n_heads = cfg.num_attention_heads
        self.n_kv = getattr(cfg, "num_key_value_heads", None) or self.n_heads
        self.scaling = float(attn.scaling)
        self.theta, rope_type = rope_theta(cfg, attn)
        uses_rope = bool(getattr(attn, "use_rope", True))  # SmolLM 3's NoPE layers: False
        module = sys.modules[type(attn).__module__]
        self.apply_rope = getattr(module, "apply_rotary_pos_emb", None) if uses_rope else None
        if uses_rope and self.apply_rope is None:
            raise TapError(f"{type(attn).__name__}: no apply_rotary_pos_emb in its module")
        # Rotated unless vigil's own rotation (half-split, base θ) is checked to be the model's.
        self.rope_applied = not (uses_rope and rope_type == "default" and self.theta)
        self.rope_reason = ("no RoPE in this layer" if not uses_rope else
                            f"rope_type {rope_type!r}" if rope_type != "default" else None)
        if rope == "model":
            self.rope_applied, self.rope_reason = True, "rope='model'"
        elif rope == "vigil" and self.rope_applied:
            raise TapError(f"vigil cannot rotate this model's RoPE itself ({self.rope_reason}): "
                           "use rope='auto' to publish rotated Q and K")
        self.strict = rope == "vigil"
        self.checked = self.rope_applied
        self.k = Ranges((c.tokens.start, c.tokens.stop) for c in self.cameras)
        self.q = Ranges([emitting])
        self.qk, self.kw = {}, {}
        self.reset()

        def source(a, which):  # after q_norm / k_norm where the family has them
            norm = getattr(a, f"{which}_norm", None)
            return norm if isinstance(norm, torch.nn.Module) else getattr(a, f"{which}_proj")

        timed = taps.timed
        self.handles = [
            source(self.attn_q, "q").register_forward_hook(
                timed(lambda m, a, out: self._keep("q", out))),
            source(attn, "k").register_forward_hook(timed(lambda m, a, out: self._keep("k", out))),
        ]
        for a in {id(attn): attn, id(self.attn_q): self.attn_q}.values():
            self.handles += [a.register_forward_pre_hook(timed(self._on_in), with_kwargs=True),
                             a.register_forward_hook(timed(self._on_out), with_kwargs=True)]

    def set_emitting(self, emitting):
        if emitting is None or not 0 <= emitting[0] < emitting[1]:
            raise TapError(f"emitting=(start, end) must be a non-empty range, got {emitting}")
        if (int(emitting[0]), int(emitting[1])) != self.q.ranges[0]:
            self.q = Ranges([emitting])

    def reset(self):
        self.k.seen[:] = False
        self.q.seen[:] = False
        # Buffer offset → the part there (a forward without cache repeats the whole sequence:
        # its rows replace the earlier forward's).
        self.k_parts, self.q_parts, self.keys, self.error = {}, {}, None, None

    # -- during the forwards: references only ------------------------------------------------

    def _keep(self, which, out):
        if self.taps.active:
            self.qk[which] = out

    def _on_in(self, module, args, kwargs):
        if self.taps.active:
            self.kw[id(module)] = kwargs

    def _on_out(self, module, args, kwargs, out):
        keys_side, queries_side = module is self.attn_k, module is self.attn_q
        cur = self.taps.cur if keys_side else self.taps.cur_q
        if not self.taps.active or cur is None:
            return
        start, t, pos = cur
        kw = self.kw[id(module)]
        cos_sin = kw.get("position_embeddings") if self.apply_rope is not None else None
        if keys_side:
            k = heads(self.qk.pop("k"), self.n_kv)
            for lo, hi, at in self.k.overlaps(start, t):
                self.k_parts[at] = (at, k[lo:hi], pos[lo:hi], lo + start)
                self.k.mark(at, hi - lo)
        if not queries_side:
            return
        q = heads(self.qk.pop("q"), self.n_heads)
        keys = self._cache_keys(kw, start + t)
        if keys is None:
            if start != 0 or not keys_side:
                self.error = TapError(
                    f"layer {self.layer}: the cache does not hold every key the queries "
                    "attended to (a sliding-window or offloaded cache, or a query stack run "
                    "without the prefix's cache?): the log-sum-exp needs them all")
                return
            keys = (k, cos_sin)  # a forward over the whole sequence: rotated in frames()
        self.keys = keys
        mask = kw.get("attention_mask")
        for lo, hi, at in self.q.overlaps(start, t):
            cs = None if cos_sin is None else (cos_sin[0][:, lo:hi], cos_sin[1][:, lo:hi])
            m = mask[0, 0, lo:hi] if isinstance(mask, torch.Tensor) and mask.dim() == 4 else None
            self.q_parts[at] = (at, q[lo:hi], pos[lo:hi], cs, m)
            self.q.mark(at, hi - lo)

    def _cache_keys(self, kw, seq_end):
        """This layer's rotated keys in the cache after this forward's update, when they are
        every key up to seq_end (a dynamic or full cache)."""
        cache = kw.get("cache", kw.get("past_key_values"))
        layers = getattr(cache, "layers", ())
        keys = getattr(layers[self.index], "keys", None) if len(layers) > self.index else None
        if keys is None or keys.dim() != 4 or keys.shape[2] != seq_end:
            return None
        return keys[0]  # [kv heads, S, d]

    # -- at the end of the step --------------------------------------------------------------

    def _rotate(self, x, cos_sin):
        """x [r, heads, d] rotated by the model's own function with its cos/sin rows."""
        if cos_sin is None:
            return x
        rows = x.transpose(0, 1)[None]  # the model's [B, heads, T, d] layout
        rot, _ = self.apply_rope(rows, rows[:, :1], *cos_sin)
        return rot[0].transpose(0, 1)

    @torch.no_grad()
    def frames(self, seq_len):
        """((K, K positions), (Q, Q positions, log-sum-exp)) as published, on the device."""
        if self.error is not None:
            raise self.error
        for what, rows in (("visual keys", self.k), ("emitting queries", self.q)):
            missing = rows.missing()
            if missing:
                raise TapError(f"{what} at sequence indices {ranges_text(missing)} never ran "
                               f"through layer {self.layer} (the step's sequence has {seq_len} "
                               "tokens)")
        keys = self.keys
        if isinstance(keys, tuple):  # no cache: this forward's keys, rotated now
            k_all, cos_sin = keys
            keys = self._rotate(k_all, cos_sin).transpose(0, 1)
        parts = [self.k_parts[at] for at in sorted(self.k_parts)]
        k_pre = torch.cat([p[1] for p in parts])
        k_pos = torch.cat([p[2] for p in parts]).to(torch.int32)
        k_rot = torch.cat([keys[:, s:s + p[1].shape[0]] for p in parts
                           for s in [p[3]]], dim=1).transpose(0, 1)
        qs = [self.q_parts[at] for at in sorted(self.q_parts)]
        q_pre = torch.cat([p[1] for p in qs])
        q_pos = torch.cat([p[2] for p in qs]).to(torch.int32)
        cos_sin = None if qs[0][3] is None else \
            tuple(torch.cat([p[3][i] for p in qs], dim=1) for i in (0, 1))
        q_rot = self._rotate(q_pre, cos_sin)  # every emitting row in one call
        if not self.checked:
            self._check(k_pre, k_rot, k_pos, q_pre, q_rot, q_pos)
        lse = self._log_sum_exp(q_rot, keys, qs)
        if self.rope_applied:
            return (k_rot, k_pos), (q_rot, q_pos, lse)
        return (k_pre, k_pos), (q_pre, q_pos, lse)

    def _check(self, k_pre, k_rot, k_pos, q_pre, q_rot, q_pos):
        """Once: does vigil's rotation of the pre-RoPE rows give the model's rotated rows?"""
        for what, pre, rot, pos in (("keys", k_pre, k_rot, k_pos),
                                    ("queries", q_pre, q_rot, q_pos)):
            err, ok = deviation(vigil_rotate(pre, pos, self.theta), rot)
            if not ok:
                self.rope_reason = (
                    f"vigil's half-split RoPE with base {self.theta} at the model's position "
                    f"ids differs from the model's rotated {what} by {err:.2g} ({rot.dtype})")
                if self.strict:
                    raise TapError(f"rope='vigil': {self.rope_reason}")
                self.rope_applied = True
                break
        self.checked = True

    def _log_sum_exp(self, q_rot, keys, qs):
        """ln Σ_j exp(scaling · q·k_j) over every key each emitting query attended to, for all
        of them at once: causal by sequence index, under the mask of the forward each query
        ran in. Query head h reads key head h // group."""
        keys, q = keys.to(torch.float32), q_rot.to(torch.float32)
        s_len, group, n = keys.shape[1], self.n_heads // self.n_kv, q.shape[0]
        scores = torch.einsum("rkgd,ksd->rkgs", q.reshape(n, self.n_kv, group, -1), keys)
        scores = scores.reshape(n, self.n_heads, s_len) * self.scaling
        # A query's row of its forward's 4-D mask where the model had one (prefix-LM and
        # block masks are not causal); causal by sequence index where it had none.
        seq = torch.tensor(self.q.indices, device=q.device)
        allowed = torch.arange(s_len, device=q.device)[None, :] <= seq[:, None]
        for at, rows, _, _, m in qs:
            if m is None:
                continue
            r, w = rows.shape[0], min(m.shape[-1], s_len)
            m = m[:, :w] if m.dtype == torch.bool else m[:, :w] > torch.finfo(m.dtype).min / 2
            allowed[at:at + r, :w] = m
            allowed[at:at + r, w:] = False
        return torch.logsumexp(scores.masked_fill(~allowed[:, None, :], -math.inf), dim=-1)
