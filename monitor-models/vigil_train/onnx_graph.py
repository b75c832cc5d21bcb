"""Small ONNX graphs built with `onnx.helper`: an affine input normalisation, a chain of dense
layers and an affine output, all in float32 with fixed input and output names and shapes.

Written by hand rather than through a converter so the graph holds exactly the operators the
Rust side's two backends (tract and ONNX Runtime) both run — Sub, MatMul, Add, Mul, Relu,
Tanh, Sigmoid, Reshape, LSTM — and so a user can read it in Netron. Opset 17, IR version 8.
"""

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 17
IR_VERSION = 8
ACTIVATIONS = {"relu": "Relu", "tanh": "Tanh", "logistic": "Sigmoid", "identity": None}


class Graph:
    """Accumulates nodes and initialisers; each `op` returns the name of its output."""

    def __init__(self):
        self.nodes, self.inits, self.n = [], [], 0

    def const(self, name, array):
        self.inits.append(numpy_helper.from_array(np.asarray(array, dtype=np.float32), name))
        return name

    def ints(self, name, values):
        """An int64 initialiser (shapes, axes)."""
        self.inits.append(numpy_helper.from_array(np.asarray(values, dtype=np.int64), name))
        return name

    def node(self, kind, inputs, outputs, **attrs):
        """A node with several (or optional, "") inputs and outputs."""
        self.n += 1
        self.nodes.append(helper.make_node(kind, inputs, outputs, name=f"{kind.lower()}_{self.n}", **attrs))

    def op(self, kind, *inputs, name=None):
        out = name or f"t{self.n + 1}"
        self.node(kind, list(inputs), [out])
        return out

    def dense(self, x, w, b, activation, prefix, name=None):
        """x @ w + b, then the activation (the last layer may name its output)."""
        act = ACTIVATIONS[activation]
        y = self.op("MatMul", x, self.const(f"{prefix}.weight", w))
        y = self.op("Add", y, self.const(f"{prefix}.bias", b), name=None if act else name)
        return self.op(act, y, name=name) if act else y

    def model(self, inputs, outputs, doc):
        """`inputs`/`outputs`: lists of (name, shape)."""
        vi = lambda n, s: helper.make_tensor_value_info(n, TensorProto.FLOAT, list(s))  # noqa: E731
        g = helper.make_graph(self.nodes, "vigil", [vi(*i) for i in inputs], [vi(*o) for o in outputs], self.inits)
        m = helper.make_model(
            g, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="vigil_train", doc_string=doc
        )
        m.ir_version = IR_VERSION
        onnx.checker.check_model(m, full_check=True)
        return m


def save(model, path):
    """Writes `model` deterministically (same weights, same bytes)."""
    with open(path, "wb") as f:
        f.write(model.SerializeToString(deterministic=True))
