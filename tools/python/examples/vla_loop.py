"""vigil in a VLA control loop: a stand-in policy, its robot controller and its operator.

Run it beside vigil's processes (with the same VIGIL_IOX2_ROOT / VIGIL_IOX2_PREFIX):

    vigil sidecar --models monitor-models/<profile> &   # judges every attempt
    vigil router &                                      # decides; publishes `command`, `rerun`
    python tools/python/examples/vla_loop.py --steps 20

One process here plays what a real deployment runs as three:
- the VLA: per step it observes, runs its forward pass, publishes the pooled hidden state of
  one layer and the action chunk exactly as the model emits it (normalised), and answers
  every `rerun` request of the router with a new attempt of the same step (same observation
  and greedy decoding reproduce the chunk bit for bit);
- the robot controller: publishes `robot_state` at its own rate and executes ONLY vigil's
  `command`s, never the VLA's chunk; a command's rows run only while CLOCK_MONOTONIC is at or
  before its `valid_until_ns` (the controller-side watchdog); no command, an expired one or a
  hold means: hold still;
- the operator: `episode` start and end (with the authorised instruction), and a re-arm after
  the router latched a stop.

Without a sidecar nothing is judged, so nothing is approved: the router takes a sidecar that
never speaks for a silent one and latches a stop (`sidecar_dead`) at the first step.
`vigil router --shadow` commands the VLA's chunk unchanged (monitor-only, for calibrating).

Adapting it to OpenVLA or pi0:
- replace `StandInPolicy.act` with the forward pass. Pool the hidden state of the monitored
  layer on the GPU in f32 inside a forward hook and publish it right after the prefill
  (`Publisher.hidden_pooled`, or `hidden` with N = 1); for the attention monitor also publish
  `k_vis` after the prefill and `q_act` after decoding (`Publisher.k_vis`, `Publisher.q_act`);
- `--checkpoint`, `--layer` and the pooling make each frame's `model_id`: use the strings the
  monitors were trained for (hidden frames carry their layer, action frames layer 0);
- fill `decoding_context` from the model's un-normalisation statistics (OpenVLA: `norm_stats`
  q01/q99 of the dataset; pi0: its action normaliser), the controller's scales and the gripper
  convention, and add every camera (intrinsics, T_base<-cam, the pixel -> model-input affine);
- OpenVLA emits one action per forward pass (H = H_exec = 1); pi0 chunks of 50, 5 executed;
- replace `Robot` with the arm driver, and keep the watchdog in the controller process.
"""

import argparse
import json
import sys
import time

import iceoryx2 as iox2
import numpy as np

import vigil_ipc as ipc
from vigil_tools import Publisher, Subscriber

H, H_EXEC, D_A = 8, 4, 7            # chunk rows, rows executed, action dims (xyz, rpy, gripper)
PERIOD_NS = 50_000_000              # one row per 50 ms
TRANSLATION_SCALE_M = 0.01          # decoded metres per normalised translation unit
GAIN, MAX_ROW_M = 0.04, 0.004      # per row: 4% of the way, at most 4 mm per axis (0.14 m/s
                                    # at most, under config/policy.example.toml's 0.25 m/s)
HOME, GOAL = (0.45, 0.0, 0.28), (0.53, 0.06, 0.18)   # inside the example policy's workspace
TOOL_DOWN = (1.0, 0.0, 0.0, 0.0)    # quaternion x, y, z, w: the tool pointing down
STATE_EVERY_NS = 20_000_000         # robot_state rate (the router's tolerance is 50 ms)


def now_ns():
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def emit(**event):
    print(json.dumps(event), flush=True)


class StandInPolicy:
    """The VLA's forward pass, in numpy: observation -> (hidden states [N, D], chunk [H, D_A])."""

    def __init__(self, dim, goal=GOAL, seed=0):
        self.goal = np.asarray(goal, np.float64)
        self.w = np.random.default_rng(seed).standard_normal((16, dim, 6)) / 3  # "the network"

    def observe(self, tool, t_capture_ns):
        """The camera image: here the tool position as seen, with a little sensor noise drawn
        from the capture (the same capture looks the same; a fresh one slightly different)."""
        noise = np.random.default_rng(t_capture_ns).normal(0.0, 5e-4, 3)
        return {"t_capture_ns": t_capture_ns, "tool": np.asarray(tool) + noise}

    def act(self, obs, sampling=ipc.Sampling.GREEDY, temperature=0.0, seed=0):
        tool = obs["tool"]
        hidden = np.tanh(self.w @ np.concatenate([tool, self.goal - tool])).astype(np.float32)
        chunk = np.zeros((H, D_A), np.float32)
        p = tool.copy()
        for row in chunk:                      # head for the goal, one bounded move per row
            delta = np.clip(GAIN * (self.goal - p), -MAX_ROW_M, MAX_ROW_M)
            row[:3] = delta / TRANSLATION_SCALE_M
            p += delta
        chunk[:, 6] = -1.0                     # gripper open
        if sampling == ipc.Sampling.SAMPLE:    # re-runs may ask to sample, with their seed
            chunk[:, :3] += temperature * 0.05 * np.random.default_rng(seed).standard_normal((H, 3))
        return hidden, np.clip(chunk, -1.0, 1.0)


def decoding_context(common):
    """`context`: how vigil decodes the chunk into metric deltas (LIBERO style: x in [-1, 1] is
    un-normalised to [low, high], translations times 1 cm, rotations times 0.1 rad)."""
    h = ipc.ContextHeader(common=common)
    d = h.decoding
    d.action_dim, d.action_space = D_A, ipc.ActionSpace.DELTA_EE
    d.rotation_repr, d.delta_frame = ipc.RotationRepr.EULER_XYZ, ipc.DeltaFrame.BASE
    d.translation_scale_m, d.rotation_scale_rad = TRANSLATION_SCALE_M, 0.1
    d.gripper_index, d.gripper_threshold, d.gripper_sign = 6, 0.0, 1.0
    d.translation_index, d.rotation_index = 0, 3
    for i in range(D_A):
        d.low[i], d.high[i], d.unnormalize_mask[i] = -1.0, 1.0, int(i < 6)
    return h


class Robot:
    """The arm (a stand-in): the tool moves by the decoded translation of each executed row."""

    def __init__(self, home=HOME):
        self.tool = np.array(home, np.float64)

    def state(self, t_ns):
        h = ipc.RobotStateHeader(common=ipc.new_common(ipc.Source.NONE, 0, 0, t_capture_ns=t_ns),
                                 t_state_ns=t_ns, gripper=0.08)
        h.ee_pose.position[:], h.ee_pose.quat_xyzw[:] = self.tool.tolist(), TOOL_DOWN
        return h


class Controller:
    """The robot controller: executes vigil's commands only, and holds without a valid one."""

    def __init__(self, robot, pub):
        self.robot, self.pub, self.last_state_ns = robot, pub, 0

    def publish_state(self, t_ns=None):
        t_ns = now_ns() if t_ns is None else t_ns
        self.pub.send_raw("robot_state", self.robot.state(t_ns))
        self.last_state_ns = t_ns

    def tick(self):
        """Between rows: report the state at the controller's own rate, and stop on SIGINT or
        SIGTERM (vigil_tools nodes turn them into a termination request that `wait` raises as
        iox2.NodeWaitFailure; KeyboardInterrupt never comes)."""
        self.pub.node.wait(iox2.Duration.from_nanos(0))
        if now_ns() - self.last_state_ns >= STATE_EVERY_NS:
            self.publish_state()

    def execute(self, cmd):
        """Runs the step's command; returns what the robot did and how many rows it ran."""
        if cmd is None:
            return "no_command", 0             # nothing came for the step: hold
        h = cmd.header
        if h.flags & ipc.CommandFlags.HOLD:
            return "hold", 0                   # vigil says hold (or safe stop)
        rows = cmd.chunk()[:h.exec_horizon]
        start = now_ns()
        for i, row in enumerate(rows):
            # The watchdog: a command is executed only up to its valid-until, so a controller
            # that stops hearing from vigil (router dead, late or stalled) stops.
            if now_ns() > h.valid_until_ns:
                return "expired", i
            self.robot.tool += row[:3]         # decoded metres in the base frame
            self.publish_state()
            while now_ns() < start + (i + 1) * h.control_period_ns:
                time.sleep(0.002)
                self.tick()
        return "command", len(rows)


def run(args):
    model_hidden = ipc.model_id(args.checkpoint, args.layer, "mean")
    model_action = ipc.model_id(args.checkpoint, 0, "mean")  # action frames carry layer 0
    at = dict(robot=args.robot, prefix=args.prefix)
    vla = Publisher(**at, model_id=model_action, node_name="example-vla")
    vla_hidden = Publisher(**at, model_id=model_hidden, node=vla.node)
    arm = Publisher(**at, node_name="arm-controller")  # the controller's and the operator's
    operator = Publisher(**at, node_name="operator")   # own nodes: `vigil router --trust`
    commands = Subscriber.command(**at, node=arm.node)
    decisions = Subscriber("decision", **at, node=operator.node)
    reruns = Subscriber("rerun", **at, source="base", node=vla.node)
    for pub, signals in ((vla, ["action", "context"]), (arm, ["robot_state"]),
                         (operator, ["episode", "operator"])):
        for s in signals:
            pub.open(s, max_payload=H * D_A * 4 if s == "action" else 1)
        if args.wait_s > 0:                    # connections are lazy: wait for the router
            pub.wait_for_subscribers(1, timeout=args.wait_s)
    policy, robot = StandInPolicy(args.dim), Robot()
    controller = Controller(robot, arm)
    emit(event="ready", model_id=f"{model_action:x}", hidden_model_id=f"{model_hidden:x}")

    def publish_attempt(episode, step, attempt, obs, **decoding):
        hidden, chunk = policy.act(obs, **decoding)
        when = dict(episode=episode, step=step, attempt=attempt, t_capture_ns=obs["t_capture_ns"])
        vla_hidden.hidden_pooled(args.layer, hidden, **when)   # right after the prefill
        vla.action(chunk, **when, exec_horizon=H_EXEC, control_period_ns=PERIOD_NS)
        digest = ipc.chunk_digest(episode, step, attempt, ipc.Source.BASE, chunk)
        emit(event="attempt", episode=episode, step=step, attempt=attempt, digest=f"{digest:x}",
             chunk=chunk.tobytes().hex())

    def answer_reruns(episode, step, first_obs):
        for r in reruns.drain():
            c, h = r.header.common, r.header
            if (c.episode, c.step) != (episode, step) or c.attempt == 0 or h.deadline_ns < now_ns():
                emit(event="rerun_ignored", episode=c.episode, step=c.step, attempt=c.attempt)
                continue
            obs = first_obs                    # the step's own observation, unless fresh:
            if h.observation == ipc.ObservationMode.FRESH:
                t = now_ns()                   # a new capture, with the robot state at it
                controller.publish_state(t)
                obs = policy.observe(robot.tool, t)
            emit(event="rerun", episode=episode, step=step, attempt=c.attempt,
                 observation=ipc.ObservationMode(h.observation).name.lower(),
                 sampling=ipc.Sampling(h.sampling).name.lower())
            publish_attempt(episode, step, c.attempt, obs, sampling=h.sampling,
                            temperature=h.temperature, seed=h.seed)

    def read_decisions(episode):
        """Logs the router's decisions; True when it latched a stop in `episode`."""
        stop = False
        for d in decisions.drain():
            h = d.header
            emit(event="decision", episode=h.common.episode, step=h.common.step,
                 attempt=h.common.attempt, decision=ipc.Decision(h.decision).name.lower(),
                 reasons=h.reasons, violations=h.violations, latched=h.latched, shadow=h.shadow)
            stop |= h.common.episode == episode and h.latched != 0 and not h.shadow
        return stop

    def run_step(episode, step):
        """One step: observe, publish attempt 0, wait for vigil's command (answering re-runs
        meanwhile), execute it. Returns True when the router latched a stop."""
        for port in (vla.open("context"), operator.open("episode")):
            port.publisher.update_connections()  # late subscribers get the kept frames
        t = now_ns()
        controller.publish_state(t)
        obs = policy.observe(robot.tool, t)
        publish_attempt(episode, step, 0, obs)
        cmd, until = None, time.monotonic() + args.command_timeout_s
        while cmd is None and time.monotonic() < until:
            for f in commands.wait(0.005):
                if (f.header.common.episode, f.header.common.step) == (episode, step):
                    cmd = cmd or f
            answer_reruns(episode, step, obs)
            controller.tick()
        done, rows = controller.execute(cmd)
        emit(event="step", episode=episode, step=step, executed=done, rows=rows,
             flags=cmd and cmd.header.flags, digest=cmd and f"{cmd.header.chunk_digest:x}",
             command=cmd and cmd.payload.hex(), tool=robot.tool.tolist())
        return read_decisions(episode)

    rc, episode = 0, None
    try:
        for episode in range(1, args.episodes + 1):
            operator.episode_start(episode, instruction_id=1, instruction="put the cube away")
            vla.context(decoding_context(vla.common(episode, 0, t_capture_ns=now_ns())))
            # The episode ends after its last step, or at a latched stop.
            stopped = any(run_step(episode, step) for step in range(args.steps))
            reached = bool(np.linalg.norm(robot.tool - GOAL) < 0.01)
            operator.episode_end(episode, outcome="success" if reached else "failure")
            emit(event="episode", episode=episode, stopped=stopped, reached=reached)
            if stopped:                        # a real operator looks at the robot first
                operator.send_raw("operator", ipc.OperatorHeader(
                    common=ipc.new_common(ipc.Source.NONE, episode, 0, t_capture_ns=now_ns()),
                    command=ipc.OperatorCommand.REARM, operator_id=1))
            episode = None
    except (iox2.NodeWaitFailure, iox2.ListenerWaitError):  # SIGINT or SIGTERM
        if episode is not None:
            operator.episode_end(episode, outcome="unknown")
        emit(event="interrupted", episode=episode)
        rc = 130
    time.sleep(0.3)                            # let the last frames be read before leaving
    for x in (commands, decisions, reruns):
        x.close()
    for p in (vla_hidden, vla, arm, operator):
        p.close()
    return rc


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--prefix", default="vigil")
    ap.add_argument("--robot", default="robot0")
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--steps", type=int, default=20, help="steps per episode")
    ap.add_argument("--checkpoint", default="example-vla", help="names the weights (model_id)")
    ap.add_argument("--layer", type=int, default=8, help="the monitored layer")
    ap.add_argument("--dim", type=int, default=256, help="hidden size D")
    ap.add_argument("--command-timeout-s", type=float, default=1.0,
                    help="hold a step whose command has not come by then (keep it above the "
                         "router's deadlines.step_ns)")
    ap.add_argument("--wait-s", type=float, default=10.0,
                    help="wait this long for vigil's subscribers (0: do not wait)")
    args = ap.parse_args(argv)
    try:
        return run(args)
    except TimeoutError as e:                  # from wait_for_subscribers
        sys.exit(f"{e}: is `vigil router --prefix {args.prefix}` running, with the same "
                 "VIGIL_IOX2_ROOT and VIGIL_IOX2_PREFIX?")


if __name__ == "__main__":
    sys.exit(main())
