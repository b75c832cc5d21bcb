"""vigil beside a LeRobot policy or an openpi policy server: the VLA half of a control loop.

Each adapter's `act(observation, episode=, step=, attempt=)` runs the policy once, publishes
what vigil's monitors read, and returns the action chunk [H, d_a] as the policy emitted it —
which the loop must NOT execute: the arm executes only vigil's `command` frames
(`vla_loop.py` has the controller's side: commands, the watchdog, re-runs).

- `LeRobotVLA`: a LeRobot-style policy in this process (`predict_action_chunk(batch)` →
  [B, H, d_a], else `select_action(batch)` → [B, d_a]). With `taps` (`vigil_tools.hooks.attach`
  on its backbone) the hidden states and attention of the same forward are published too; a
  policy whose attention the hooks reach is one whose blocks run transformers' forward
  (LeRobot π0: `decoder=` its PaliGemma language model, `queries_decoder=` its action expert;
  docs/ATTACH.md says which do not).
- `PolicyServerVLA`: an openpi-style client (`client.infer(obs)` → {"actions": [H, d_a], …}):
  the model runs elsewhere, compiled, out of reach of hooks, so only actions are published —
  unless the server's model returns the tapped tensors as outputs (`result["vigil"]`, computed
  inside the jitted function as docs/ATTACH.md describes), which are published as they are.

    from policy_adapters import LeRobotVLA
    vla = LeRobotVLA(policy, Publisher(source="base"), taps=taps, exec_horizon=5,
                     control_period_ns=20_000_000, checkpoint="pi0-libero")
    chunk = vla.act(batch, episode=e, step=t)   # then wait for vigil's command (vla_loop.py)
"""

import contextlib
import time

import numpy as np

import vigil_ipc as ipc


class LeRobotVLA:
    """A LeRobot-style policy whose forward runs in this process."""

    def __init__(self, policy, publisher, *, exec_horizon, control_period_ns, taps=None,
                 checkpoint=None, action_space="delta_ee"):
        if taps is None and checkpoint is None:
            raise ValueError("name the checkpoint (the action frames' model_id) or pass taps")
        self.policy, self.pub, self.taps = policy, publisher, taps
        self.exec_horizon, self.period = int(exec_horizon), int(control_period_ns)
        self.action_space = action_space
        self.action_model_id = taps.action_model_id if taps is not None else \
            ipc.model_id(checkpoint, 0, "mean")

    def _chunk(self, batch):
        import torch

        with torch.no_grad():
            if hasattr(self.policy, "predict_action_chunk"):
                out = self.policy.predict_action_chunk(batch)  # [B, H, d_a]
            else:
                out = self.policy.select_action(batch)[:, None]  # [B, 1, d_a]
        if out.shape[0] != 1:
            raise ValueError(f"one observation per step; the policy returned {out.shape[0]}")
        return out[0].float().cpu().numpy()

    def act(self, batch, *, episode, step, attempt=0, t_capture_ns=None):
        """Runs the policy on `batch` (taps on), publishes its frames and the chunk."""
        t_capture_ns = time.monotonic_ns() if t_capture_ns is None else int(t_capture_ns)
        ident = dict(episode=episode, step=step, attempt=attempt, t_capture_ns=t_capture_ns)
        tapped = self.taps.step(**ident) if self.taps is not None else contextlib.nullcontext()
        with tapped:
            chunk = self._chunk(batch)
        self.pub.action(chunk, **ident, exec_horizon=min(self.exec_horizon, chunk.shape[0]),
                        control_period_ns=self.period, action_space=self.action_space,
                        model_id=self.action_model_id)
        return chunk


class PolicyServerVLA:
    """An openpi-style policy client: actions (and taps the server's model returns)."""

    def __init__(self, client, publisher, *, checkpoint, exec_horizon, control_period_ns,
                 action_space="delta_ee"):
        self.client, self.pub = client, publisher
        self.checkpoint = checkpoint
        self.exec_horizon, self.period = int(exec_horizon), int(control_period_ns)
        self.action_space = action_space
        self.action_model_id = ipc.model_id(checkpoint, 0, "mean")

    def act(self, obs, *, episode, step, attempt=0, t_capture_ns=None):
        """Asks the server for a chunk; publishes the returned taps, then the chunk.

        `result["vigil"]`, when the server returns it: {"hidden": {layer: (row [D] f32,
        (start, end))}, "k_vis": {layer, k, positions, cameras, rope_applied, ...},
        "q_act": {layer, q, positions, lse, softmax_scale, rope_applied, ...}} — the keyword
        arguments of `Publisher.k_vis` / `Publisher.q_act`."""
        t_capture_ns = time.monotonic_ns() if t_capture_ns is None else int(t_capture_ns)
        ident = dict(episode=episode, step=step, attempt=attempt, t_capture_ns=t_capture_ns)
        result = self.client.infer(obs)
        taps = result.get("vigil") or {}
        for layer, (row, span) in taps.get("hidden", {}).items():
            self.pub.hidden(layer, np.asarray(row, np.float32)[None], pooled_range=span,
                            model_id=ipc.model_id(self.checkpoint, layer, "mean"), **ident)
        for signal in ("k_vis", "q_act"):
            if signal in taps:
                kw = dict(taps[signal])
                layer = kw.pop("layer")
                mid = ipc.model_id(self.checkpoint, layer, "mean")
                getattr(self.pub, signal)(layer, kw.pop("k" if signal == "k_vis" else "q"),
                                          kw.pop("positions"), model_id=mid, **kw, **ident)
        chunk = np.ascontiguousarray(result["actions"], dtype=np.float32)
        if chunk.ndim != 2:
            raise ValueError(f"the server's actions must be [H, d_a], got {chunk.shape}")
        self.pub.action(chunk, **ident, exec_horizon=min(self.exec_horizon, chunk.shape[0]),
                        control_period_ns=self.period, action_space=self.action_space,
                        model_id=self.action_model_id)
        return chunk
