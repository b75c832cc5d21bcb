"""`vigil_tools.dataset` over logs written by `vigil sim --offline`: episodes stream out of one
file and out of a rotated set identically, with pooled features per configured token range,
robot state, outcomes and truth, and the probe label taken from the logs alone."""

import subprocess

import numpy as np
import pytest

import vigil_ipc as ipc
from vigil_tools.dataset import DatasetError, episodes, grasp_target, log_files, run_metadata

from conftest import VIGIL


def offline(out, *args):
    cmd = [VIGIL, "sim", "--offline", "--profile", "tiny", "--seed", "3", "--out", str(out), *args]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return done


def test_episodes_stream_from_one_file_and_from_a_rotated_set(tmp_path):
    one = tmp_path / "one.mcap"
    offline(one, "--episodes", "40", "--hidden", "full")
    rot = tmp_path / "rot.mcap"
    offline(rot, "--episodes", "40", "--hidden", "full", "--rotate-mb", "1")
    files = log_files(rot)
    assert len(files) > 1 and files[0].endswith("rot_0000.mcap")
    assert log_files(one) == [str(one)]
    # tiny: one BOS token, 16 visual, 4 prompt and 3 action tokens (profile.rs).
    visual = (1, 17)
    a = list(episodes([str(one)], layer=1, tokens=visual))
    b = list(episodes(files, layer=1, tokens=visual))
    assert [e.episode for e in a] == list(range(40))
    # A rotated set may cut an episode in two files; it streams the same.
    assert [e.episode for e in b] == [e.episode for e in a]
    for x, y in zip(a, b):
        assert np.array_equal(x.features, y.features) and np.array_equal(x.tool, y.tool)
    e = a[0]
    assert e.features.dtype == np.float32 and e.features.shape[0] == len(e.steps)
    assert e.unmatched_state == 0 and not np.isnan(e.tool).any()
    assert e.truth["failure_mode"].shape == e.steps.shape
    # What a trainer writes into its manifest: the frames' model_id and the run's profile.
    assert all(ep.model_id == ipc.model_id("vigil-sim-tiny", 1, "mean") for ep in a)
    assert run_metadata(files)["profile"] == "tiny" and run_metadata([str(one)])["seed"] == "3"
    # Outcomes from the end records agree with the simulator's truth.
    for ep in a:
        assert ep.success == (int(ep.truth["cause"][-1]) == ipc.Cause.SUCCESS)
    # The mean over the whole sequence is the count-weighted mean of all roles.
    everything = list(episodes([str(one)], layer=1, tokens=(0, 24)))[0].features
    parts = [list(episodes([str(one)], layer=1, tokens=r))[0].features for r in [(0, 1), (1, 17), (17, 24)]]
    weights = np.array([1, 16, 7], dtype=np.float64)
    mixed = sum(w * p.astype(np.float64) for w, p in zip(weights, parts)) / weights.sum()
    assert np.allclose(everything, mixed, atol=1e-5)


def test_the_probe_label_comes_from_the_logs_and_matches_truth(tmp_path):
    out = tmp_path / "d.mcap"
    offline(out, "--episodes", "60")
    labels = []
    for ep in episodes(log_files(out), layer=1):
        y = grasp_target(ep)
        if not ep.success:
            assert y is None
            continue
        # The tool closes within 1.5 cm of the grasp target (signals.rs), so the label lies
        # near the truth's target.
        labels.append(np.linalg.norm(y - np.asarray(ep.truth["target"][0], dtype=np.float32)))
    assert len(labels) > 20
    assert max(labels) < 0.05, labels


def test_bad_requests_name_what_is_missing(tmp_path):
    out = tmp_path / "d.mcap"
    offline(out, "--episodes", "3", "--hidden", "full")
    with pytest.raises(DatasetError, match="hidden_pooled/7"):
        list(episodes([str(out)], layer=7))
    with pytest.raises(DatasetError, match="tokens=\\(start, end\\)"):
        list(episodes([str(out)], layer=1))
    with pytest.raises(DatasetError, match="not a union"):
        list(episodes([str(out)], layer=1, tokens=(2, 10)))
    with pytest.raises(DatasetError, match="no log"):
        log_files(tmp_path / "absent.mcap")
