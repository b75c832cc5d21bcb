#!/usr/bin/env python3
"""What `vigil_tools.hooks` costs the VLA's process per step, at OpenVLA's shapes, on CPU.

A one-block Llama decoder with OpenVLA's attention shape (hidden 4096, 32 heads × 128, 32 KV
heads, bf16) runs the step a robot runs: a prefill of BOS + 256 patches + 20 prompt tokens,
then 7 greedy decode steps with the KV cache. Three configurations: `pooled` — the hidden state
of tokens 1…277 pooled in f32 and published (one `hidden` frame); `full` — that layer's rows
0…276 sent as they are (bf16, 2.3 MB; the sidecar pools them); `pooled_and_attention` —
that plus the 256 visual keys and the 7 emitting queries with their log-sum-exp (one `k_vis`
of 2.1 MB and one `q_act`). Per step, from the taps' own
clock (`Taps.cost_ns`): the time inside the hooks, the time of `publish()` (checks, host copy,
three loans and sends), and their sum — beside a floor measured in the same run: `np.copyto`
of the published bytes once (what any publisher of these tensors pays at least). The model's
own forward is not counted (it is the VLA's work, with or without vigil).

One subscriber per service is attached, so a frame really goes somewhere. Prints one JSON
object: p50 / p99 / p99.9 / max µs per case (hdrhistogram).

  .venv-torch/bin/python perf/hooks_cost.py [--steps 200]
"""

import argparse
import contextlib
import json
import os
import platform
import sys
import tempfile
import time

os.environ.setdefault("VIGIL_IOX2_ROOT", tempfile.mkdtemp(prefix="vigil-hooks-"))
os.environ.setdefault("VIGIL_IOX2_PREFIX", f"ph{os.getpid()}_")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import transformers  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from python_publisher import quantiles  # noqa: E402

from vigil_tools import Publisher, Subscriber, create_node  # noqa: E402
from vigil_tools.hooks import Camera, attach  # noqa: E402

# The model's step is not what is measured: on 2 cores its threads compete with the taps' own
# work for the same cores, as on a robot computer where the VLA runs on the GPU.

PATCHES, PROMPT_TEXT, ACTIONS = 256, 20, 7
PROMPT = 1 + PATCHES + PROMPT_TEXT


def model():
    torch.manual_seed(0)
    cfg = transformers.LlamaConfig(vocab_size=256, hidden_size=4096, intermediate_size=256,
                                   num_hidden_layers=1, num_attention_heads=32,
                                   num_key_value_heads=32, head_dim=128,
                                   max_position_embeddings=512)
    m = transformers.LlamaForCausalLM(cfg).to(torch.bfloat16).eval()
    m.config._attn_implementation = "sdpa"  # what a deployment runs; the taps need no weights
    return m


def run_step(m, ids, taps, i):
    """One robot step (prefill + decode), tapped or not; its wall time."""
    t0 = time.perf_counter_ns()
    with (taps.step(episode=1, step=i) if taps else contextlib.nullcontext()), torch.no_grad():
        m.generate(ids, attention_mask=torch.ones_like(ids), max_new_tokens=ACTIONS,
                   do_sample=False, pad_token_id=0)
    return time.perf_counter_ns() - t0


def measure(m, configs, subs, steps, ids):
    """The configurations interleaved step by step (each sees the same machine state): per
    step the taps' own clock (time in the hooks, in publish(), their sum) and the whole
    step's wall time, whose median beside the untapped one's is the overhead as the VLA
    sees it (allocator and cache effects included). Every configuration's taps stay attached
    for the whole run; outside its own steps a tap's hooks return at once (the untapped steps
    pay those idle calls: a few µs)."""
    stats = {name: {"hooks": [], "publish": [], "taps_total": [], "step": []}
             for name in configs}
    taps_of = {name: make() for name, make in configs.items()}  # idle outside their steps
    warm = max(2, steps // 20)
    for i in range(steps + warm):
        for name, taps in taps_of.items():
            wall = run_step(m, ids, taps, i)
            for s in subs:
                s.drain()
            if i >= warm:  # the first steps check RoPE and size the ports
                st = stats[name]
                st["step"].append(wall)
                if taps is not None:
                    st["hooks"].append(taps.cost_ns["hooks"])
                    st["publish"].append(taps.cost_ns["publish"])
                    st["taps_total"].append(taps.cost_ns["hooks"] + taps.cost_ns["publish"])
    for taps in taps_of.values():
        if taps is not None:
            taps.detach()
    out = {}
    base = float(np.median(stats["untapped"]["step"]))
    for name, st in stats.items():
        out[name] = {k: quantiles(v) for k, v in st.items() if v}
        out[name]["step_median_minus_untapped_us"] = (float(np.median(st["step"])) - base) / 1e3
    return out


def floor(arrays, steps):
    """np.copyto of the published bytes once, per step."""
    srcs = [np.ones_like(a) for a in arrays]
    out = []
    for _ in range(steps):
        t0 = time.perf_counter_ns()
        for dst, src in zip(arrays, srcs):
            np.copyto(dst, src)
        out.append(time.perf_counter_ns() - t0)
    return quantiles(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    m = model()
    pub = Publisher(prefix="perf")
    node = create_node("perf-hooks-sub")
    for signal, layer in (("hidden", 1), ("k_vis", 1), ("q_act", 1)):
        pub.open(signal, layer, max_payload=4 << 20)  # a full hidden frame is 2.3 MB
    subs = [Subscriber(s, prefix="perf", layer=1, node=node, port_name=f"s{s}")
            for s in ("hidden", "k_vis", "q_act")]
    pub.wait_for_subscribers(1, timeout=30)
    ids = torch.randint(1, 256, (1, PROMPT), generator=torch.Generator().manual_seed(1))
    out = {"steps": args.steps, "cpu": platform.processor() or platform.machine(),
           "torch": torch.__version__, "transformers": transformers.__version__,
           "threads": torch.get_num_threads()}
    attach_kw = dict(checkpoint="openvla-shaped", hidden_layers=[1], tokens=(1, PROMPT))
    attention_kw = dict(attention_layer=1, cameras=[Camera(0, 1, 16, 16)],
                        emitting=(PROMPT - 1, PROMPT + ACTIONS - 1))
    configs = {
        "untapped": lambda: None,
        # Pooled features only: one layer's hidden state pooled over tokens 1…277.
        "pooled": lambda: attach(m, pub, **attach_kw),
        # The same layer's rows 0…276 sent as they are (bf16, 2.3 MB): the sidecar pools them.
        "full": lambda: attach(m, pub, checkpoint="openvla-shaped", hidden_layers=[1],
                               tokens=(0, PROMPT), pooling="none"),
        # Pooled features and the attention taps.
        "pooled_and_attention": lambda: attach(m, pub, **attach_kw, **attention_kw),
    }
    out.update(measure(m, configs, subs, args.steps, ids))
    out["pooled"]["floor_copy_once"] = floor([np.empty(4096, np.float32)], args.steps)
    out["full"]["floor_copy_once"] = floor([np.empty((PROMPT, 4096), np.uint16)], args.steps)
    out["pooled_and_attention"]["floor_copy_once"] = floor(
        [np.empty((PATCHES, 32, 128), np.uint16), np.empty((ACTIONS, 32, 128), np.uint16),
         np.empty((ACTIONS, 32), np.float32), np.empty(4096, np.float32)], args.steps)
    print(json.dumps(out, indent=1))
    pub.close()


if __name__ == "__main__":
    main()
