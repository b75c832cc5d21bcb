"""One simulated training log for the whole pytest run: the trainer tests share it instead of
simulating 160 episodes each."""

import pytest
import simlog


@pytest.fixture(scope="session")
def train_log(tmp_path_factory):
    """`simlog.TRAIN_EPISODES` episodes of `tiny` (seed `simlog.TRAIN_SEED`, no attention
    tensors), written once; tests read it and never write next to it."""
    root = tmp_path_factory.mktemp("train-log")
    return simlog.offline(root / "sim.mcap", simlog.TRAIN_EPISODES, seed=simlog.TRAIN_SEED)
