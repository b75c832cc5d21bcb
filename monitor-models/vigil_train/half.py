"""Half-precision input projections: `python -m vigil_train half DIR --log LOG...`.

A head's first wide MatMul — the whitened PCA projection z = (h̄ − μ) P, P of D × k floats with
D the hidden size (4096 for openvla) — is most of the bytes a step reads: 1–2 MB per head in
float32, which the sidecar reads from memory at every step because the VLA's tensors evict it
from the caches between steps. Stored as float16 it is half that. The graph then reads
`Cast(h̄ − μ → float16) → MatMul(P₁₆) → Cast(→ float32)`: both backends run it (tract with its
f16-weight GEMV, ONNX Runtime's CPU MatMul for float16), every other node stays float32.

Data flow: each `<kind>.json` manifest in DIR → its ONNX graph → every MatMul whose second
input is a float32 initialiser with at least `min_rows` rows is rewritten as above (the graph's
inputs, outputs and names stay) → both graphs run with ONNX Runtime on the log's pooled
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


def _wide_matmuls(graph, min_rows):
    """(node index, initialiser) of each MatMul whose right operand is a float32 constant with at
    least `min_rows` rows."""
    inits = {i.name: i for i in graph.initializer}
    found = []
    for k, node in enumerate(graph.node):
        if node.op_type != "MatMul" or len(node.input) != 2:
            continue
        init = inits.get(node.input[1])
        if init is not None and init.data_type == TensorProto.FLOAT and len(init.dims) == 2 and init.dims[0] >= min_rows:
            found.append((k, init))
    return found


def halve(model, min_rows=MIN_ROWS):
    """A copy of `model` with each wide projection in float16 (see the module's doc), and the
    names of the initialisers it converted ([] when there were none)."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    found = _wide_matmuls(g, min_rows)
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


def convert(dir, logs, min_rows=MIN_ROWS, max_episodes=50):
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
        after, names = halve(before, min_rows)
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
            "how": "each named initialiser stored in float16; its MatMul's input cast to float16 and its output back to float32; every other node float32",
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
