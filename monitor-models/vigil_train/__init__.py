"""Train vigil's monitor heads from vigil logs and export them as ONNX files with a manifest.

Labels come from the logs themselves (the tool position at the first gripper close, episode
outcomes), so the same commands work on a real robot's logs; `truth` is never read for
training. The ONNX file and its manifest (`manifest.py`, schema in `monitor-models/README.md`)
are the contract the Rust `heads` module loads, so a head trained elsewhere (PyTorch) works
as long as it keeps them.
"""

__version__ = "0.1.0"


class TrainError(ValueError):
    """The logs or the options cannot give a model (too few episodes, missing channel, …)."""
