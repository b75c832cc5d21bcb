"""Stream training data out of vigil logs, one episode at a time, in bounded memory.

`load` in `vigil_tools.log` holds a whole file; training reads thousands of episodes from one
file or a rotated set (`run_0000.mcap`, `run_0001.mcap`, …). `episodes` walks the files in
order, message by message in log-time order, and yields one `Episode` whenever its `episode`
end record arrives, so memory holds one episode (plus the latest robot state):

    for ep in episodes(log_files("data.mcap"), layer=16, tokens=(1, 257)):
        ep.features      # [steps, dim] float32: the layer's hidden mean over tokens [1, 257)
        ep.tool          # [steps, 3]: the tool position at each step's capture
        ep.gripper_closed, ep.success, ep.task_id
        ep.truth         # dict of [steps] arrays when the log has `truth` (diagnostics only)

Features come from the `hidden_pooled/<layer>` channel (the recorder's per-role means): the
roles that tile `tokens` exactly are recombined, weighted by their token counts, so any range
made of whole roles can be asked for; a VLA that pooled on its side offers its one `pooled`
range. The robot state of a step is the latest `robot_state` captured at or before the step's
`t_capture_ns` within `tolerance_ns` (the contract's rule, `vigil_ipc.robot_state_match`, the
one the live sidecar uses). Only the first attempt of each step is used (attempt 0,
what the robot executed when no router ran); re-run attempts are counted in `reruns`.
"""

import os
import re
from dataclasses import dataclass, field

import numpy as np
from mcap.reader import make_reader

import vigil_ipc as ipc

from .log import _records, check_channel, tensor


class DatasetError(ValueError):
    """The logs cannot give what was asked (missing channel, roles that do not tile, …)."""


def log_files(path) -> list:
    """The files of a log: `path` itself when it exists, else its rotated set
    (`stem_0000.ext`, `stem_0001.ext`, … in order). A directory gives its `*.mcap` files."""
    path = os.fspath(path)
    if os.path.isdir(path):
        files = sorted(os.path.join(path, f) for f in os.listdir(path) if f.endswith(".mcap"))
    elif os.path.exists(path):
        files = [path]
    else:
        stem, ext = os.path.splitext(path)
        d = os.path.dirname(stem) or "."
        pat = re.compile(re.escape(os.path.basename(stem)) + r"_(\d{4,})" + re.escape(ext) + "$")
        found = [(int(m.group(1)), f) for f in os.listdir(d) if (m := pat.match(f))]
        files = [os.path.join(d, f) for _, f in sorted(found)]
    if not files:
        raise DatasetError(f"no log at {path} (nor a rotated set {path!r} with _0000 inserted)")
    return files


@dataclass
class Episode:
    episode: int
    task_id: int
    instruction_id: int
    success: bool
    #: Outcome code of the end record (`vigil_ipc.Outcome`).
    outcome: int
    steps: np.ndarray
    features: np.ndarray
    tool: np.ndarray
    gripper_closed: np.ndarray
    #: Per-step truth fields (`failure_mode`, `phase`, `target`, `cause`, …) when logged.
    truth: dict = field(default_factory=dict)
    #: Re-run attempts seen (not in the arrays).
    reruns: int = 0
    #: Steps without a robot state within the tolerance (their `tool` is NaN).
    unmatched_state: int = 0
    #: The hidden frames' `model_id` (checkpoint, layer and pooling hashed, ipc-schemas/README.md).
    model_id: int = 0
    #: The action frames' `model_id` (the same checkpoint's layer-0 id), None when the logs
    #: have no action frames of the episode.
    action_model_id: int = None


def recombine(roles, tokens):
    """The mean over token range `tokens` = [start, end) from per-role means that tile it."""
    a, b = tokens
    inside = sorted((r for r in roles if a <= r.start and r.end <= b and r.count > 0), key=lambda r: r.start)
    at, total, acc = a, 0, None
    for r in inside:
        if r.start != at:
            break
        m = tensor(r.mean).astype(np.float64)
        acc = m * r.count if acc is None else acc + m * r.count
        total += r.count
        at = r.end
    if at != b or acc is None:
        have = ", ".join(f"{r.role} [{r.start}, {r.end})" for r in roles)
        raise DatasetError(f"tokens [{a}, {b}) are not a union of the logged roles ({have})")
    return (acc / total).astype(np.float32)


class _Builder:
    def __init__(self, episode):
        self.episode = episode
        self.rows = {}
        self.truth = {}
        self.reruns = 0
        self.model_ids = set()
        self.action_ids = set()


def _messages(files, topics):
    for path in files:
        with open(path, "rb") as f:
            _, _, it = _records(f, topics)
            checked = set()
            for schema, channel, message, decoded in it:
                if channel.topic not in checked:
                    check_channel(channel.topic, channel.metadata)
                    checked.add(channel.topic)
                yield channel.topic, decoded


def run_metadata(files) -> dict:
    """The `vigil.run` metadata record of the first of `files` (how the run was recorded: the
    sim's profile and seed, `--meta` values); {} when the file has none or no summary."""
    with open(files[0], "rb") as f:
        try:
            records = list(make_reader(f).iter_metadata())
        except Exception:  # no summary (a killed writer's file): metadata is not indexed
            return {}
    return next((dict(m.metadata) for m in records if m.name == "vigil.run"), {})


TRUTH_FIELDS = ("failure_mode", "phase", "target_object", "attended_object", "target", "intent", "cause")


def episodes(files, layer, tokens=None, source="base", tolerance_ns=ipc.ROBOT_STATE_TOLERANCE_NS,
             require_outcome=True):
    """Yields each episode of `files` that has an end record (see the module docs).

    `tokens` is the [start, end) token range to pool over; None takes the one logged range of
    a VLA that pooled on its side. Raises `DatasetError` when the logs lack the hidden channel
    of `layer`, the robot state or episode records, or when `tokens` is not made of whole roles.
    """
    hidden_topic = f"/{source}/hidden_pooled/{layer}"
    truth_topic = f"/{source}/truth"
    action_topic = f"/{source}/action"
    topics = [hidden_topic, truth_topic, action_topic, "/shared/robot_state", "/shared/episode"]
    open_eps, seen = {}, set()
    states = []  # (t_capture_ns, position, closed), the last few
    yielded = 0
    for topic, m in _messages(files, topics):
        seen.add(topic)
        if topic == "/shared/robot_state":
            h = m.header
            t = h.common.t_capture_ns
            # A stream is kept in its own order, as the live sidecar keeps it (an older state
            # arriving after a newer one is not used).
            if states and t < states[-1][0]:
                continue
            states.append((t, tuple(h.ee_pose.position), bool(h.gripper_closed)))
            # More than an episode's steps: states are matched when the episode ends, since
            # frames of one step may share a log time and arrive in any order.
            del states[:-4096]
            continue
        c = m.header.common
        b = open_eps.get(c.episode)
        if topic == "/shared/episode":
            if m.header.event == ipc.EpisodeEvent.START:
                # A rotated file repeats the latched start of the episode under way.
                if b is None:
                    # One robot runs one episode at a time: an earlier one without an end
                    # record (a killed run) is dropped, so memory stays at one episode.
                    open_eps.clear()
                    open_eps[c.episode] = b = _Builder(c.episode)
            elif m.header.event == ipc.EpisodeEvent.END and b is not None:
                del open_eps[c.episode]
                ep = _finish(b, m.header, states, tolerance_ns)
                if ep is not None:
                    yielded += 1
                    yield ep
            continue
        if b is None:
            continue  # an episode whose start is not in the logs
        if topic == action_topic:
            b.action_ids.add(int(c.model_id))
            continue
        if c.attempt != 0:
            b.reruns += topic == hidden_topic
            continue
        if topic == hidden_topic:
            roles = list(m.roles)
            rng = tokens
            if rng is None:
                if len(roles) != 1:
                    raise DatasetError(
                        f"{hidden_topic} has roles {[r.role for r in roles]}: pass tokens=(start, end)"
                    )
                rng = (roles[0].start, roles[0].end)
            b.rows[c.step] = (recombine(roles, rng), c.t_capture_ns)
            b.model_ids.add(int(c.model_id))
        else:
            t = {k: getattr(m.header, k) for k in TRUTH_FIELDS}
            t["target"], t["intent"] = tuple(t["target"]), tuple(t["intent"])
            b.truth[c.step] = t
    if hidden_topic not in seen:
        raise DatasetError(f"the logs have no {hidden_topic} channel (record with --tensors pooled or all)")
    if require_outcome and "/shared/episode" not in seen:
        raise DatasetError("the logs have no /shared/episode records: episodes and outcomes are unknown")
    if require_outcome and yielded == 0:
        raise DatasetError("no episode of the logs has both its start and its end record")


def _state_at(states, times, t, tolerance_ns):
    """The step's state by the contract's rule (`vigil_ipc.robot_state_match`): the latest
    captured at or before `t`, within the tolerance, once the stream has passed `t`."""
    i, _ = ipc.robot_state_match(times, t, tolerance_ns)
    return None if i is None else (states[i][1], states[i][2])


def _finish(b, end, states, tolerance_ns):
    if not b.rows:
        return None
    for what, ids in (("hidden", b.model_ids), ("action", b.action_ids)):
        if len(ids) > 1:
            listed = ", ".join(f"{m:#018x}" for m in sorted(ids))
            raise DatasetError(f"episode {b.episode}: its {what} frames carry several model_ids ({listed})")
    steps = np.array(sorted(b.rows), dtype=np.uint64)
    lo = min(t for _, t in b.rows.values()) - tolerance_ns
    near = [s for s in states if s[0] >= lo]
    times = [s[0] for s in near]
    rows = [(b.rows[int(s)][0], _state_at(near, times, b.rows[int(s)][1], tolerance_ns))
            for s in steps]
    features = np.stack([r[0] for r in rows])
    tool = np.array([r[1][0] if r[1] else (np.nan,) * 3 for r in rows], dtype=np.float32)
    closed = np.array([bool(r[1] and r[1][1]) for r in rows])
    truth = {}
    if b.truth:
        for k in TRUTH_FIELDS:
            truth[k] = np.array([b.truth.get(int(s), {}).get(k, np.nan) for s in steps])
    return Episode(
        episode=int(b.episode),
        task_id=int(end.task_id),
        instruction_id=int(end.instruction_id),
        success=end.outcome == ipc.Outcome.SUCCESS,
        outcome=int(end.outcome),
        steps=steps,
        features=features,
        tool=tool,
        gripper_closed=closed,
        truth=truth,
        reruns=b.reruns,
        unmatched_state=sum(r[1] is None for r in rows),
        model_id=b.model_ids.pop(),
        action_model_id=b.action_ids.pop() if b.action_ids else None,
    )


def grasp_target(ep):
    """The probe's label from the logs alone: the tool position at the first step whose robot
    state reports the gripper closed, for a successful episode; None otherwise."""
    if not ep.success:
        return None
    idx = np.flatnonzero(ep.gripper_closed)
    return None if idx.size == 0 else ep.tool[idx[0]]
