"""Half-precision input projections: `python -m vigil_train half DIR --log LOG...`.

A head's first wide MatMul — the whitened PCA projection z = (h̄ − μ) P, P of D × k floats with
D the hidden size (4096 for openvla) — is most of the bytes a step reads: 1–2 MB per head in
float32, which the sidecar reads from memory at every step because the VLA's tensors evict it
from the caches between steps. Stored as float16 it is half that. The graph then reads
`Cast(h̄ − μ → float16) → MatMul(P₁₆) → Cast(→ float32)`: both backends run it (tract with its
f16-weight GEMV, ONNX Runtime's CPU MatMul for float16), every other node stays float32.

A streaming LSTM head's own weights — ONNX's `LSTM` operator over one step, W and R of
4H × (k + H) floats, 1.5 MB for openvla's — are the rest of those bytes; ONNX Runtime's `LSTM` is
float32 only, so with `--lstm` a large one (≥ `min_rows` × 256 values) is first written out as
its step: one MatMul of [x, h] by [W | R]ᵀ, the gates and the cell's update in float32
(`unroll_lstm`), whose MatMul is then stored in float16 like a projection. Off by default: on
openvla's shipped LSTM it moved p_fail by up to 3.4e-3 (2.8e-3 with the projection alone) and
the sidecar's CPU per step in the 50 Hz system by nothing measurable (1 047 → 1 038 µs, three
runs each, 2-core AMD EPYC; perf/README.md).

Data flow: each `<kind>.json` manifest in DIR → its ONNX graph → (`--lstm`) a large LSTM's step
written out, then every MatMul whose second input is a float32 initialiser with at least `min_rows`
rows, or that step's, is rewritten as above (the graph's inputs, outputs and names stay) → both graphs run with ONNX Runtime on the log's pooled
features of the head's layer, streaming heads through each episode with their state → the
largest difference of each output is written to the manifest's `precision` block, with the new
ONNX file's SHA-256. A head with no such MatMul is left as it is; a converted one is not
converted again. The same input gives the same bytes.
"""

import json
import os

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from vigil_tools.dataset import episodes, log_files

from . import TrainError, manifest
from .card import KINDS
from .onnx_graph import save

MIN_ROWS = 1024
# An LSTM is converted when its W and R hold at least this many values per `min_rows` row: at the
# default, 1 MB of float32 (openvla's and pi0's SAFE LSTM: 4 × 256 × (128 + 256) = 393 216).
LSTM_VALUES_PER_ROW = 256


HOW = (
    "each named initialiser stored in float16; its MatMul's input cast to float16 and its output back to float32; "
    "a `.WR` initialiser is an LSTM's [W | R] transposed, its step written out as that MatMul on [x, h], the gates "
    "(ONNX's order i, o, f, c) and the cell's update in float32; every other node float32"
)


def _default_lstm(node):
    """Whether an LSTM node has ONNX's default semantics, the only ones `unroll_lstm` writes out:
    forward, sigmoid/tanh/tanh, no clip, no coupled input-forget gate, layout 0, no peepholes and
    no sequence lengths, and its full-sequence output unused."""
    attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
    plain = set(attrs) <= {"hidden_size", "direction"} and attrs.get("direction", b"forward") in (b"forward", "forward")
    inputs = list(node.input) + [""] * (8 - len(node.input))
    return plain and inputs[4] == "" and inputs[7] == "" and inputs[5] and inputs[6] and node.output[0] == ""


def unroll_lstm(graph, min_values):
    """Writes each one-step LSTM node of `graph` (a streaming head's: sequence length 1) whose W
    and R are float32 initialisers with at least `min_values` values as that step's products:
    gates = [x, h] [W | R]ᵀ + (Wb + Rb) — one MatMul on a new initialiser `<W>.WR` of
    (k + H) × 4H — split into i, o, f, c̃ (ONNX's gate order), c' = σ(f) c + σ(i) tanh(c̃),
    h' = σ(o) tanh(c'). The state outputs keep their names and shapes. Returns the names of the
    new initialisers, whose MatMuls `halve` then stores in float16 (ONNX's LSTM operator is
    float32 only in ONNX Runtime)."""
    inits = {i.name: i for i in graph.initializer}
    made = []
    for k in reversed(range(len(graph.node))):
        node = graph.node[k]
        if node.op_type != "LSTM" or not _default_lstm(node):
            continue
        w, r = inits.get(node.input[1]), inits.get(node.input[2])
        b = inits.get(node.input[3]) if len(node.input) > 3 and node.input[3] else None
        if w is None or r is None or w.data_type != TensorProto.FLOAT or r.data_type != TensorProto.FLOAT:
            continue
        W, R = numpy_helper.to_array(w)[0], numpy_helper.to_array(r)[0]  # [4H, k], [4H, H]
        if W.size + R.size < min_values:
            continue
        H4, k_in = W.shape
        H = H4 // 4
        B = numpy_helper.to_array(b)[0] if b is not None else np.zeros(8 * H, np.float32)
        x, h, c = node.input[0], node.input[5], node.input[6]
        h_out, c_out = node.output[1], node.output[2]
        p = node.name or f"lstm_{k}"
        wr = f"{w.name}.WR"
        graph.initializer.extend([
            numpy_helper.from_array(np.concatenate([W, R], axis=1).T.astype(np.float32), wr),
            numpy_helper.from_array((B[: 4 * H] + B[4 * H :]).astype(np.float32)[None], f"{p}.bias"),
            numpy_helper.from_array(np.array([1, k_in], np.int64), f"{p}.row_x"),
            numpy_helper.from_array(np.array([1, H], np.int64), f"{p}.row_h"),
            numpy_helper.from_array(np.array([1, 1, H], np.int64), f"{p}.state_shape"),
        ])
        n = lambda op, ins, outs, **a: helper.make_node(op, ins, outs, name=f"{p}.{outs[0]}", **a)  # noqa: E731
        steps = [
            n("Reshape", [x, f"{p}.row_x"], [f"{p}.x"]),
            n("Reshape", [h, f"{p}.row_h"], [f"{p}.h"]),
            n("Reshape", [c, f"{p}.row_h"], [f"{p}.c"]),
            n("Concat", [f"{p}.x", f"{p}.h"], [f"{p}.xh"], axis=1),
            n("MatMul", [f"{p}.xh", wr], [f"{p}.gates_wr"]),
            n("Add", [f"{p}.gates_wr", f"{p}.bias"], [f"{p}.gates"]),
            n("Split", [f"{p}.gates"], [f"{p}.gi", f"{p}.go", f"{p}.gf", f"{p}.gc"], axis=1),
            n("Sigmoid", [f"{p}.gi"], [f"{p}.i"]),
            n("Sigmoid", [f"{p}.go"], [f"{p}.o"]),
            n("Sigmoid", [f"{p}.gf"], [f"{p}.f"]),
            n("Tanh", [f"{p}.gc"], [f"{p}.g"]),
            n("Mul", [f"{p}.f", f"{p}.c"], [f"{p}.fc"]),
            n("Mul", [f"{p}.i", f"{p}.g"], [f"{p}.ig"]),
            n("Add", [f"{p}.fc", f"{p}.ig"], [f"{p}.c_new"]),
            n("Tanh", [f"{p}.c_new"], [f"{p}.tc"]),
            n("Mul", [f"{p}.o", f"{p}.tc"], [f"{p}.h_new"]),
            n("Reshape", [f"{p}.h_new", f"{p}.state_shape"], [h_out]),
            n("Reshape", [f"{p}.c_new", f"{p}.state_shape"], [c_out]),
        ]
        del graph.node[k]
        for j, step in enumerate(steps):
            graph.node.insert(k + j, step)
        for name in (node.input[1], node.input[2]) + ((node.input[3],) if b is not None else ()):
            if not any(name in m.input for m in graph.node):
                graph.initializer.remove(inits[name])
        made.append(wr)
    return made


def _wide_matmuls(graph, min_rows, also=()):
    """(node index, initialiser) of each MatMul whose right operand is a float32 constant with at
    least `min_rows` rows, or one of the initialisers named in `also`."""
    inits = {i.name: i for i in graph.initializer}
    found = []
    for k, node in enumerate(graph.node):
        if node.op_type != "MatMul" or len(node.input) != 2:
            continue
        init = inits.get(node.input[1])
        if init is None or init.data_type != TensorProto.FLOAT or len(init.dims) != 2:
            continue
        if init.dims[0] >= min_rows or init.name in also:
            found.append((k, init))
    return found


def halve(model, min_rows=MIN_ROWS, lstm=False):
    """A copy of `model` with each wide projection in float16 and, with `lstm`, each large LSTM's
    step (≥ `min_rows × LSTM_VALUES_PER_ROW` values) written out with its products in float16
    (see the module's doc), and the names of the initialisers it converted ([] when there were
    none)."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    lstms = unroll_lstm(g, min_rows * LSTM_VALUES_PER_ROW) if lstm else []
    found = _wide_matmuls(g, min_rows, also=lstms)
    # Back to front, so the indices of the nodes not yet rewritten hold.
    for k, init in reversed(found):
        node = g.node[k]
        x, out = node.input[0], node.output[0]
        w = numpy_helper.to_array(init).astype(np.float16)
        if not np.isfinite(w).all():
            raise TrainError(f"{init.name}: a weight does not fit in float16 (|w| > 65504)")
        init.CopyFrom(numpy_helper.from_array(w, init.name))
        node.input[0], node.output[0] = f"{x}.f16", f"{out}.f16"
        g.node.insert(k + 1, helper.make_node("Cast", [f"{out}.f16"], [out], to=TensorProto.FLOAT, name=f"{node.name}.to_f32"))
        g.node.insert(k, helper.make_node("Cast", [x], [f"{x}.f16"], to=TensorProto.FLOAT16, name=f"{node.name}.to_f16"))
    onnx.checker.check_model(m, full_check=True)
    return m, [init.name for _, init in found]


class _Session:
    """One head's graph in ONNX Runtime, called one step at a time like the sidecar calls it."""

    def __init__(self, model, man):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        self.s = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
        self.input = man["inputs"][0]["name"]
        self.state = man.get("state")
        self.outputs = [o["name"] for o in man["outputs"]]
        self.reset()

    def reset(self):
        shapes = {i.name: i.shape for i in self.s.get_inputs()}
        names = self.state["inputs"] if self.state else []
        self.carry = {n: np.zeros(shapes[n], np.float32) for n in names}

    def step(self, x):
        out = self.s.run(self.outputs, {self.input: x[None].astype(np.float32), **self.carry})
        if self.state:
            named = dict(zip(self.outputs, out))
            self.carry = {i: named[o] for i, o in zip(self.state["inputs"], self.state["outputs"])}
        return out


def compare(before, after, man, eps):
    """The largest absolute difference of each non-state output between the two graphs over the
    episodes' steps, and the number of steps."""
    a, b = _Session(before, man), _Session(after, man)
    state_out = set((man.get("state") or {}).get("outputs", []))
    worst = {o: 0.0 for o in a.outputs if o not in state_out}
    rows = 0
    for feats in eps:
        a.reset()
        b.reset()
        for x in feats:
            for name, ya, yb in zip(a.outputs, a.step(x), b.step(x)):
                if name in worst:
                    worst[name] = max(worst[name], float(np.abs(ya.astype(np.float64) - yb).max()))
            rows += 1
    return worst, rows


def convert(dir, logs, min_rows=MIN_ROWS, max_episodes=50, lstm=False):
    """Converts every head in `dir` (see the module's doc); returns {kind: what was done}."""
    files = [f for log in logs for f in log_files(log)]
    done = {}
    for kind in KINDS:
        mpath = os.path.join(dir, f"{kind}.json")
        if not os.path.exists(mpath):
            continue
        with open(mpath) as f:
            man = json.load(f)
        opath = os.path.join(dir, man["onnx"])
        if manifest.sha256_file(opath) != man["onnx_sha256"]:
            raise TrainError(f"{opath}: its SHA-256 is not the manifest's: convert the file the manifest describes")
        if man.get("precision"):
            done[kind] = "already converted"
            continue
        before = onnx.load(opath)
        after, names = halve(before, min_rows, lstm)
        if not names:
            done[kind] = f"no MatMul with {min_rows} or more rows: left in float32"
            continue
        eps = []
        for ep in episodes(files, layer=man["layer"], tokens=man.get("tokens"), source=man.get("source", "base")):
            eps.append(ep.features.astype(np.float32))
            if len(eps) >= max_episodes:
                break
        if not eps:
            raise TrainError(f"the logs hold no episode with layer {man['layer']}'s pooled features to check {kind} on")
        if eps[0].shape[1] != man["inputs"][0]["shape"][-1]:
            raise TrainError(f"the logs' layer {man['layer']} has {eps[0].shape[1]} features, {kind} reads {man['inputs'][0]['shape'][-1]}")
        worst, rows = compare(before, after, man, eps)
        save(after, opath)
        man["onnx_sha256"] = manifest.sha256_file(opath)
        man["precision"] = {
            "float16": names,
            "how": HOW,
            "check": {
                "what": "largest |float32 graph - this graph| per output, ONNX Runtime, one step at a time (streaming heads through each episode)",
                "steps": rows,
                "episodes": len(eps),
                "data": manifest.data_record(files)["hash"],
                "max_abs_diff": worst,
            },
        }
        manifest.write(mpath, man)
        done[kind] = {"float16": names, "steps": rows, "max_abs_diff": worst}
    return done
