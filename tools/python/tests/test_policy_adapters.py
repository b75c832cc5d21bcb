"""`tools/python/examples/policy_adapters.py`'s `PolicyServerVLA` (an openpi-style client:
the model runs in a server, out of reach of hooks) over real shared memory: the chunk the
server returned is published as it is, with the action frames' model_id, and the tapped
tensors a server's model returns as outputs are published as pooled `hidden` frames of their
layers. The LeRobot adapter needs torch: test_hooks_torch.py."""

import sys

import numpy as np

import vigil_ipc as ipc
from conftest import REPO
from vigil_tools import Publisher, Subscriber, create_node

sys.path.insert(0, str(REPO / "tools" / "python" / "examples"))
from policy_adapters import PolicyServerVLA  # noqa: E402


class StandInServer:
    """openpi's `WebsocketClientPolicy.infer` contract: observation dict → outputs dict."""

    def __init__(self, taps):
        self.taps, self.calls = taps, 0

    def infer(self, obs):
        self.calls += 1
        rng = np.random.default_rng(obs["seed"])
        out = {"actions": rng.uniform(-1, 1, (10, 7)).astype(np.float32)}
        if self.taps:
            out["vigil"] = {"hidden": {8: (rng.standard_normal(64).astype(np.float32), (1, 257))}}
        return out


def test_a_policy_servers_chunk_and_returned_taps_are_published(env):
    node = create_node("py-adapter-test")
    actions = Subscriber("action", prefix=env.prefix, node=node, port_name="a")
    hidden = Subscriber("hidden", prefix=env.prefix, layer=8, node=node, port_name="h")
    pub = Publisher(prefix=env.prefix)
    pub.open("action", max_payload=1 << 12)
    pub.open("hidden", 8, max_payload=1 << 12)
    pub.wait_for_subscribers(1, timeout=10)
    server = StandInServer(taps=True)
    vla = PolicyServerVLA(server, pub, checkpoint="pi0-libero", exec_horizon=5,
                          control_period_ns=20_000_000)
    chunks = [vla.act({"seed": s}, episode=1, step=s) for s in range(3)]
    got = actions.drain()
    assert [f.header.common.step for f in got] == [0, 1, 2]
    for f, chunk in zip(got, chunks):
        h = f.header
        assert np.array_equal(f.array(np.float32, (10, 7)), chunk)
        assert (h.chunk_len, h.exec_horizon, h.action_dim) == (10, 5, 7)
        assert h.common.model_id == ipc.model_id("pi0-libero", 0, "mean")
    rows = hidden.drain()
    assert len(rows) == 3
    for f in rows:
        h = f.header
        assert (h.pooled, h.n_tokens, h.dim, h.pooled_range.start, h.pooled_range.end) == \
            (1, 1, 64, 1, 257)
        assert h.common.model_id == ipc.model_id("pi0-libero", 8, "mean")
    pub.close()
