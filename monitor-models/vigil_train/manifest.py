"""The manifest beside every exported model (JSON, schema `vigil.model/1`, documented in
`monitor-models/README.md`): what the model reads (profile, layer, token range, `model_id`,
input and output names and shapes), how it was trained (data hashes, options), how well it did
(held-out metrics) and with what (framework versions). It holds no timestamp, so training twice
with one seed on the same logs writes the same bytes.
"""

import hashlib
import json
import os
import platform

SCHEMA = "vigil.model/1"


def sha256_file(path, chunk=1 << 20):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def data_record(files):
    """Each log file's name, size and SHA-256, and one hash over them all (in order)."""
    logs = [{"file": os.path.basename(p), "bytes": os.path.getsize(p), "sha256": sha256_file(p)} for p in files]
    joined = hashlib.sha256("".join(r["sha256"] for r in logs).encode()).hexdigest()
    return {"logs": logs, "hash": joined}


def versions():
    import numpy
    import onnx
    import sklearn

    from . import __version__

    return {
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "scikit-learn": sklearn.__version__,
        "onnx": onnx.__version__,
        "vigil_train": __version__,
    }


def model_id_text(model_id):
    """`model_id` as 16 hex digits: JSON numbers lose u64 precision in many readers."""
    return f"{model_id:016x}"


def action_model_id(ids):
    """The one `model_id` the episodes' action frames carry (None when no episode had any);
    a mix of several is an error: heads are trained beside one model's chunks."""
    ids = {i for i in ids if i is not None}
    if len(ids) > 1:
        listed = ", ".join(model_id_text(i) for i in sorted(ids))
        raise ValueError(f"the logs mix action frames of several models (model_id {listed}): train one at a time")
    return ids.pop() if ids else None


def with_action_model_id(m, action_id):
    """Adds `action_model_id` after `model_id` (the sidecar refuses a directory without it: it
    checks every chunk's model against it)."""
    out = {}
    for k, v in m.items():
        out[k] = v
        if k == "model_id" and action_id is not None:
            out["action_model_id"] = model_id_text(action_id)
    return out


def write(path, manifest):
    with open(path, "w") as f:
        json.dump(manifest, f, indent=2, sort_keys=False)
        f.write("\n")
