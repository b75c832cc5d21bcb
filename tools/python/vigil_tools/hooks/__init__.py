"""Taps for a PyTorch VLA: forward hooks on a transformers decoder that publish, per step, what
vigil's monitors read — pooled (or full) hidden states, and the visual keys and emitting queries
of the attention layer with their positions and log-sum-exp — exactly as the model computed
them (docs/ATTACH.md).

    taps = attach(model, publisher, checkpoint="openvla-7b", hidden_layers=[16],
                  tokens=(1, 257), attention_layer=16,
                  cameras=[Camera(index=0, first_token=1, rows=16, cols=16)],
                  emitting=(prompt_len - 1, prompt_len + 6))
    with taps.step(episode=e, step=t):
        model.generate(...)            # or one forward pass
    publisher.action(chunk, ..., model_id=taps.action_model_id)

Data flow. A pre-hook on the first decoder block learns where this forward's tokens sit in the
step's sequence (the cache's length before it: 0 for a prefill or a forward without cache) and
the position ids the model uses. A hook on block ℓ − 1 sees `hidden_states[ℓ]` (ℓ = 0: the
first block's input, so multimodal `inputs_embeds` count; the last layer: the final norm's
output, as transformers' `output_hidden_states` gives it) and keeps a reference to the rows of
`tokens`. The attention layer's hooks (`_attention`) keep references to its pre-RoPE Q and K
(after `q_norm` / `k_norm` where the family has them: Gemma 3, Qwen 3), cos/sin and mask. No
hook computes or copies: the model's forwards run as without vigil.

`publish()` (the end of `step()`) checks that every tapped row ran through the model, pools
in f32 on the model's device, gathers the keys and queries, rotates the queries with the
model's own `apply_rotary_pos_emb`, takes each emitting query's natural-log log-sum-exp over
every key it attended to (the cache after the step, or the forward's own keys) under the
block's mask and `scaling`, copies each frame's tensor to host memory once (through pinned
buffers on a GPU, one synchronisation) and sends one frame per signal. GQA/MQA come from the
config: query head h reads key head h // (n_heads / n_kv_heads).

RoPE. vigil rotates pre-RoPE Q/K itself (`rope_applied` 0, half-split, base θ) only when that
reproduces the model's rotation, checked on the first step against the model's own rotated
rows (within the model dtype's rounding: bf16 models round cos/sin, so they are published
rotated). Scaled variants (llama3, linear, YaRN, …), partial rotary and NoPE layers are
published rotated (`rope_applied` 1): exact for every variant, since the rotation is the
model's own. `rope="vigil"` refuses to fall back, `rope="model"` always sends rotated rows;
`rope_reason` says why they are rotated.

A wrong layer index, token range or camera table is a `TapError` at `attach` or at `publish`,
never a frame of the wrong tensor. Batch size 1 (one observation per step).
"""

import contextlib
import dataclasses
import time

try:
    import torch
except ImportError as e:  # pragma: no cover - the extra is optional
    raise ImportError("vigil_tools.hooks needs PyTorch: pip install 'vigil-tools[torch]'") from e

import vigil_ipc as ipc

from ._attention import AttentionTap, check_args
from ._rows import TapError, as_numpy, first_tensor, host

__all__ = ["Camera", "TapError", "Taps", "attach", "find_decoder"]


@dataclasses.dataclass(frozen=True)
class Camera:
    """One camera's patch tokens: `rows × cols` tokens from sequence index `first_token`,
    row-major, for `context`'s camera `index`."""

    index: int
    first_token: int
    rows: int
    cols: int

    @property
    def tokens(self):
        return range(self.first_token, self.first_token + self.rows * self.cols)


def find_decoder(model, decoder=None):
    """The module whose `layers` are the language model's decoder blocks. `decoder` may name it
    (a dotted path from `model`, or the module); otherwise the one stack of decoder blocks
    with token embeddings or RoPE is found."""
    if isinstance(decoder, torch.nn.Module):
        return decoder
    if isinstance(decoder, str):
        try:
            return model.get_submodule(decoder)
        except AttributeError as e:
            raise TapError(f"no module {decoder!r} in the model") from e
    found = []
    for name, m in model.named_modules():
        layers = getattr(m, "layers", None)
        if not isinstance(layers, torch.nn.ModuleList) or len(layers) == 0:
            continue
        attn = getattr(layers[0], "self_attn", None)
        if attn is None or not (hasattr(attn, "q_proj") and hasattr(attn, "k_proj")):
            continue
        # A language model's stack owns its token embeddings or RoPE; a vision tower's (SigLIP,
        # DINOv2) has neither. `is_causal` cannot tell them apart: PaliGemma's language model
        # is a prefix-LM, not causal.
        if hasattr(m, "embed_tokens") or hasattr(m, "rotary_emb"):
            found.append((name, m))
    if len(found) != 1:
        names = [n or "(the model)" for n, _ in found] or ["none"]
        raise TapError(f"{len(found)} language-model stacks found ({', '.join(names)}): "
                       "name the language model's with decoder=")
    return found[0][1]


class Taps:
    """Hooks on one decoder; see the module's documentation. Made by `attach`.

    After each `publish()`, `cost_ns` is what the last step cost the VLA's process:
    {"hooks": time inside the hooks, "publish": pooling, gathering, the log-sum-exp, host
    copies and sends}."""

    def __init__(self, model, publisher, *, checkpoint, hidden_layers=(), tokens=None,
                 pooling="mean", attention_layer=None, cameras=(), emitting=None,
                 rope="auto", decoder=None, queries_decoder=None, pooling_name=None):
        self.publisher = publisher
        self.decoder = find_decoder(model, decoder)
        blocks = self.decoder.layers
        n = len(blocks)
        if pooling not in ("mean", "none"):
            raise TapError(f"pooling must be 'mean' or 'none', got {pooling!r}")
        if rope not in ("auto", "vigil", "model"):
            raise TapError(f"rope must be 'auto', 'vigil' or 'model', got {rope!r}")
        for layer in [*hidden_layers, *([] if attention_layer is None else [attention_layer])]:
            if not 0 <= layer <= n:
                raise TapError(f"layer {layer} outside 0..{n} (0 = the embeddings, "
                               f"{n} = the last of the decoder's {n} blocks)")
        if attention_layer == 0:
            raise TapError("layer 0 is the embeddings: it has no attention")
        if hidden_layers and tokens is None:
            raise TapError("hidden taps need tokens=(start, end): the sequence indices read")
        if tokens is not None and not 0 <= tokens[0] < tokens[1]:
            raise TapError(f"token range {tokens} is empty or negative")
        if pooling == "none" and hidden_layers and tokens[0] != 0:
            raise TapError("pooling='none' publishes rows 0..end (row = sequence index): "
                           "tokens must start at 0")
        q_blocks = None
        if queries_decoder is not None:
            if attention_layer is None:
                raise TapError("queries_decoder= without an attention tap")
            q_blocks = find_decoder(model, queries_decoder).layers
            if len(q_blocks) < attention_layer:
                raise TapError(f"the query stack has {len(q_blocks)} blocks, layer "
                               f"{attention_layer} asked")
        if attention_layer is not None:
            check_args(blocks[attention_layer - 1].self_attn, cameras, emitting)
        self.pooling, self.tokens = pooling, tokens
        name = pooling_name or pooling
        tapped = {*hidden_layers, *([attention_layer] if attention_layer else [])}
        self.model_ids = {layer: ipc.model_id(checkpoint, layer, name) for layer in tapped}
        self.action_model_id = ipc.model_id(checkpoint, 0, name)
        self.active, self.cost_ns = False, {"hooks": 0, "publish": 0}
        self.cur = self.cur_q = None  # (start, T, position ids) of each stack's forward
        self._hook_ns, self._pinned = 0, {}
        self._hidden = {layer: {} for layer in hidden_layers}
        self._error, self._seq_len = None, 0
        on = self.timed
        self._handles = [blocks[0].register_forward_pre_hook(on(self._on_forward),
                                                             with_kwargs=True)]
        for layer in hidden_layers:
            if layer == 0:
                self._handles.append(blocks[0].register_forward_pre_hook(
                    on(lambda m, a, kw, layer=layer: self._on_hidden(layer, first_tensor(a, kw))),
                    with_kwargs=True))
                continue
            # transformers' hidden_states[n] of an n-block stack is after the final norm.
            norm = getattr(self.decoder, "norm", None) if layer == n else None
            where = norm if isinstance(norm, torch.nn.Module) else blocks[layer - 1]
            self._handles.append(where.register_forward_hook(
                on(lambda m, a, out, layer=layer: self._on_hidden(layer, first_tensor(out, {})))))
        self.attention = None
        if attention_layer is not None:
            attn_q = None if q_blocks is None else q_blocks[attention_layer - 1].self_attn
            try:
                self.attention = AttentionTap(self, blocks[attention_layer - 1].self_attn,
                                              attention_layer, cameras, emitting, rope, attn_q)
            except TapError:
                self.detach()  # a refused tap leaves no hook behind on the model
                raise
            self._handles += self.attention.handles
        if q_blocks is not None:
            self._handles.append(q_blocks[0].register_forward_pre_hook(
                on(lambda m, a, kw: self._on_forward(m, a, kw, queries=True)), with_kwargs=True))

    @property
    def rope_applied(self):
        return self.attention is not None and self.attention.rope_applied

    @property
    def rope_reason(self):
        return None if self.attention is None else self.attention.rope_reason

    def timed(self, hook):
        """`hook`, adding its time to the step's cost."""

        def run(*args):
            t0 = time.perf_counter_ns()
            try:
                return hook(*args)
            finally:
                self._hook_ns += time.perf_counter_ns() - t0

        return run

    # -- during the forwards -----------------------------------------------------------------

    def _on_forward(self, module, args, kwargs, queries=False):
        if not self.active:
            return
        h = first_tensor(args, kwargs)
        if h.shape[0] != 1:
            self._error = TapError(f"vigil taps one observation per step; batch {h.shape[0]}")
            self.cur = self.cur_q = None
            return
        cache = kwargs.get("cache", kwargs.get("past_key_values"))
        start = int(cache.get_seq_length()) if cache is not None else 0
        t = h.shape[1]
        pos = kwargs.get("position_ids")
        pos = pos[0] if isinstance(pos, torch.Tensor) else \
            torch.arange(start, start + t, device=h.device)
        if queries:
            self.cur_q = (start, t, pos)
        else:
            self.cur = (start, t, pos)
            if self.attention is not None and self.attention.attn_q is self.attention.attn_k:
                self.cur_q = self.cur
        self._seq_len = max(self._seq_len, start + t)

    def _on_hidden(self, layer, h):
        if not self.active or self.cur is None:
            return
        start, t, _ = self.cur
        a, b = self.tokens
        lo, hi = max(a, start), min(b, start + t)
        if lo < hi:  # a reference: the block's output is a new tensor, never written again
            self._hidden[layer][lo] = h[0, lo - start:hi - start]

    # -- steps -------------------------------------------------------------------------------

    def begin(self, *, episode, step, attempt=0, t_capture_ns=None, tokens=None,
              emitting=None):
        """Starts a step: the forwards until `publish()` are this step's sequence. `tokens`
        and `emitting` replace the attach-time ranges from this step on (the prompt's length
        changes with the instruction: OpenVLA's emitting queries start at its last token)."""
        if tokens is not None:
            if not 0 <= tokens[0] < tokens[1] or (self.pooling == "none" and tokens[0] != 0):
                raise TapError(f"token range {tokens} is empty, negative or (pooling='none') "
                               "does not start at 0")
            self.tokens = tokens
        if emitting is not None:
            if self.attention is None:
                raise TapError("emitting= without an attention tap")
            self.attention.set_emitting(emitting)
        self._ident = dict(episode=episode, step=step, attempt=attempt,
                           t_capture_ns=time.monotonic_ns() if t_capture_ns is None
                           else int(t_capture_ns))
        for parts in self._hidden.values():
            parts.clear()
        if self.attention is not None:
            self.attention.reset()
        self.cur = self.cur_q = None
        self._seq_len, self._error, self._hook_ns = 0, None, 0
        self.active = True

    @contextlib.contextmanager
    def step(self, *, episode, step, attempt=0, t_capture_ns=None, tokens=None, emitting=None):
        """`with taps.step(...): model(...)` — publishes when the block ends without error."""
        self.begin(episode=episode, step=step, attempt=attempt, t_capture_ns=t_capture_ns,
                   tokens=tokens, emitting=emitting)
        try:
            yield self
        except BaseException:
            self.active = False
            raise
        self.publish()

    @torch.no_grad()
    def publish(self):
        """Checks that every tapped row was computed and sends one frame per signal."""
        self.active = False
        t0 = time.perf_counter_ns()
        if self._error is not None:
            raise self._error
        hidden = {layer: self._hidden_frame(layer, parts)
                  for layer, parts in self._hidden.items()}
        attention = self.attention.frames(self._seq_len) if self.attention else None
        # To host memory: every copy queued, then one wait.
        hidden = {layer: (host(t, self._pinned), extra) for layer, (t, extra) in hidden.items()}
        if attention is not None:
            attention = [[host(t, self._pinned) for t in part] for part in attention]
        if torch.cuda.is_initialized():  # the queued copies into pinned memory (untested here:
            torch.cuda.synchronize()      # no GPU on the machines this was built on)
        ident, pub = self._ident, self.publisher
        for layer, (t, extra) in hidden.items():
            arr, dtype = as_numpy(t)
            pub.hidden(layer, arr, dtype=dtype, model_id=self.model_ids[layer], **extra, **ident)
        if attention is not None:
            att = self.attention
            mid = self.model_ids[att.layer]
            style = dict(rope_applied=att.rope_applied, rope_style="half_split",
                         rope_base=float(att.theta or 10000.0))
            (k, k_pos), (q, q_pos, lse) = attention
            k, k_dtype = as_numpy(k)
            pub.k_vis(att.layer, k, k_pos.numpy(), dtype=k_dtype, model_id=mid,
                      cameras=[(c.index, c.rows, c.cols) for c in att.cameras], **style, **ident)
            q, q_dtype = as_numpy(q)
            pub.q_act(att.layer, q, q_pos.numpy(), dtype=q_dtype, lse=lse.numpy(),
                      softmax_scale=att.scaling, model_id=mid, **style, **ident)
        self.cost_ns = {"hooks": self._hook_ns, "publish": time.perf_counter_ns() - t0}

    def _hidden_frame(self, layer, parts):
        """A hidden layer's frame tensor (pooled in f32 on the device, or its rows)."""
        a, b = self.tokens
        got = sum(r.shape[0] for r in parts.values())
        if got != b - a:
            raise TapError(f"hidden layer {layer}: tokens {a}..{b} asked, {got} of them ran "
                           f"through the model (the step's sequence has {self._seq_len} tokens)")
        rows = [parts[lo] for lo in sorted(parts)]
        if self.pooling == "mean":
            total = sum(r.sum(dim=0, dtype=torch.float32) for r in rows)
            return (total / (b - a))[None], {"pooled_range": (a, b)}
        vis = (0, 0)
        if self.attention is not None:
            cams = self.attention.cameras
            vis = (cams[0].first_token, cams[-1].tokens.stop)
        # One part (a prefill): its rows as they are, copied once, into the loaned sample.
        return (rows[0] if len(rows) == 1 else torch.cat(rows)), {"visual": vis}

    def detach(self):
        """Removes every hook."""
        for h in self._handles:
            h.remove()
        self._handles.clear()
        self.active = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.detach()


def attach(model, publisher, **options):
    """Registers vigil's taps on `model`'s decoder (see `Taps` and the module's documentation).

    checkpoint: the string the frames' `model_id` hashes (`<checkpoint>|<layer>|<pooling>`);
    hidden_layers, tokens=(start, end), pooling="mean" | "none"; attention_layer, cameras
    (a list of `Camera`), emitting=(start, end) sequence indices of the emitting queries;
    rope="auto" | "vigil" | "model"; decoder= the decoder stack when there are several;
    queries_decoder= the stack whose block of the attention layer emits the actions when it
    is not the decoder's own (π0's action expert, run over the VLM prefix's cache)."""
    return Taps(model, publisher, **options)
