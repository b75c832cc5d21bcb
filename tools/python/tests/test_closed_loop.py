"""vigil's safety invariant, checked from the MCAP log of a closed-loop `vigil demo`.

The reader here shares no code with the Rust router: the log is read with the PyPI `mcap`
reader (and `mcap-protobuf-support`, which decodes each channel with the descriptor set stored in
the file), each frame's header is rebuilt as the `vigil_ipc` ctypes struct of the contract
(`vigil_tools.log.to_ctypes`, a field-by-field copy), and every rule below is written from the
contract (ipc-schemas/README.md) and docs/ARCHITECTURE.md, ipc-schemas/README.md, docs/ROUTER.md and docs/LOGS.md alone.

Checked: (1) safety — every enforced, moving command is justified by an earlier clean monitor
result of its identity and digest, or by its step's decision (fallback, strong); (2) a latched
stop holds until an operator re-arm; (3) liveness — clean episodes get chunks approved at the
check; (4) the demo's summary and the router's cost report (cost.json) against the log.

Order. A log's time is the recorder's receive time, and the recorder drains its services in its
own order: a `monitor` result published before a `command` may be logged after it (from none to
77 of the ~216 chunks approved at the check, run to run). So "earlier" across channels is judged
by `common.t_publish_ns` (one CLOCK_MONOTONIC for every process of the machine); within one
service the log order is the publish order, which a test below checks. (A `decision` carries the
router's decision time as its t_publish_ns, which precedes the send of its own step's command;
no check here depends on the order of a step's command and decision.)

The log is produced once per module: `vigil demo --profile tiny --episodes 6 --seed 4242`.
"""

import json
import math
import os
import signal
import subprocess
import uuid
from collections import Counter, defaultdict
from dataclasses import dataclass, field

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

import vigil_ipc as ipc
from conftest import VIGIL, Env
from vigil_tools.log import to_ctypes

EPISODES = 6
SEED = 4242
DEMO_GUARD_S = 600.0  # guards against a hung demo only; nothing asserts how long it takes
REL = 1e-9  # for values this file recomputes from the log in another summation order

STOPPED = ipc.CommandFlags.HOLD
NOT_ENFORCED = ipc.CommandFlags.SHADOW
# Monitor reasons that are notes, not findings: a result carrying any other reason is not `safe`
# (docs/ROUTER.md §2: missing or rejected input, model mismatch, target not visible, deadline
# missed…).
NOTES = ipc.Reason.MOVING_AWAY | ipc.Reason.FEATURES_FALLBACK
PURIFICATION = (ipc.Stage.REPEAT, ipc.Stage.FALLBACK, ipc.Stage.STRONG)
COST_NAMES = {"repeat": ipc.Stage.REPEAT, "fallback": ipc.Stage.FALLBACK, "strong": ipc.Stage.STRONG}


# --- reading the log ---------------------------------------------------------------------------


@dataclass
class Frame:
    signal: str
    service: str  # <prefix>/<robot>/<source>/<signal>[/<layer>]
    log_time: int
    publish_time: int
    h: object  # the header as the contract's ctypes struct

    @property
    def segment(self):
        return self.service.split("/")[2]

    @property
    def t(self):
        return self.h.common.t_publish_ns

    @property
    def ident(self):
        c = self.h.common
        return (c.episode, c.step, c.attempt, c.source)

    @property
    def step(self):
        return (self.h.common.episode, self.h.common.step)

    def __str__(self):
        e, s, a, src = self.ident
        return f"{self.signal} (episode {e}, step {s}, attempt {a}, source {src}) t_publish {self.t}"


@dataclass
class Log:
    frames: list  # every frame, in log-time order
    message_count: int
    by_signal: dict = field(default_factory=dict)

    def __post_init__(self):
        self.by_signal = defaultdict(list)
        for f in self.frames:
            self.by_signal[f.signal].append(f)

    def of(self, signal, segment=None):
        return [f for f in self.by_signal.get(signal, []) if segment is None or f.segment == segment]


def read_log(path) -> Log:
    frames = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, f"{path}: no summary: the recorder did not close it"
        # Frame channels are chosen by their metadata, never by topic name.
        topics = [c.topic for c in summary.channels.values() if c.metadata.get("vigil.kind") == "frame"]
        for _, channel, message, decoded in reader.iter_decoded_messages(topics=topics, log_time_order=True):
            md = channel.metadata
            spec = ipc.SIGNALS[md["vigil.signal"]]
            assert md["vigil.type_name"] == spec.header.type_name(), f"{channel.topic}: {md}"
            assert int(md["vigil.schema_version"]) == ipc.SCHEMA_VERSION, f"{channel.topic}: {md}"
            h = to_ctypes(decoded.header, spec.header)
            assert h.common.schema_version == ipc.SCHEMA_VERSION, f"{channel.topic}: {h.common.schema_version}"
            frames.append(Frame(spec.name, md["vigil.service"], message.log_time, message.publish_time, h))
    return Log(frames, summary.statistics.message_count)


def trail(d):
    """A decision's stage trail as (Stage, StageOutcome, elapsed_ns)."""
    return [(d.stages[i].stage, d.stages[i].outcome, d.stages[i].elapsed_ns) for i in range(d.n_stages)]


def one_decision_per_step(log):
    steps, problems = {}, []
    for d in log.of("decision"):
        if d.step in steps:
            problems.append(f"two decisions for (episode, step) {d.step}: {steps[d.step]} and {d}")
        steps[d.step] = d
    return steps, problems


def report(problems, what, limit=15):
    shown = "\n  ".join(problems[:limit])
    more = f"\n  … and {len(problems) - limit} more" if len(problems) > limit else ""
    return f"{len(problems)} {what}:\n  {shown}{more}"


# --- the checks, as functions of a log (so that a corrupted log can be fed to them) ------------


def check_safety(log):
    """Every enforced, moving command is justified (docs/ARCHITECTURE.md, docs/ROUTER.md §3). Returns (problems, counts)."""
    decisions, problems = one_decision_per_step(log)
    monitors = defaultdict(list)
    for m in log.of("monitor"):
        monitors[(m.ident, m.h.chunk_digest)].append(m)
    counts = Counter()
    seen_steps = set()
    for c in log.of("command"):
        h = c.h
        if c.step in seen_steps:
            problems.append(f"a second command for step {c.step}: {c}")
        seen_steps.add(c.step)
        if h.flags & (STOPPED | NOT_ENFORCED):
            counts["hold" if h.flags & STOPPED else "shadow"] += 1
            continue
        d = decisions.get(c.step)
        if d is None:
            problems.append(f"{c}: no decision for its step")
            continue
        dh = d.h
        stage = h.stage
        counts[f"stage_{ipc.Stage(stage).name.lower()}{'_purified' if h.purified else ''}"] += 1
        if stage in (ipc.Stage.CHECK, ipc.Stage.REPEAT):
            results = monitors.get((c.ident, h.chunk_digest), [])
            earlier = [m for m in results if m.t < c.t]
            if not earlier:
                problems.append(
                    f"{c}, stage {ipc.Stage(stage).name}, digest {h.chunk_digest:#x}: no monitor result of "
                    f"this identity and digest published before it ({len(results)} after)"
                )
                continue
            if not any(m.log_time < c.log_time for m in earlier):
                counts["justified_only_by_publish_time"] += 1
            clean = [m for m in earlier if m.h.triggers == 0 and m.h.reasons & ~NOTES == 0]
            if h.purified == 0:
                if not clean:
                    m = earlier[-1].h
                    problems.append(f"{c}: approved unpurified, but its monitor result triggered {m.triggers:#x} "
                                    f"(reasons {m.reasons:#x})")
                want = ipc.Decision.APPROVE if stage == ipc.Stage.CHECK else ipc.Decision.REPEAT
            else:
                want = ipc.Decision.APPROVE_PURIFIED if stage == ipc.Stage.CHECK else ipc.Decision.REPEAT
            if dh.decision != want:
                problems.append(f"{c}: stage {ipc.Stage(stage).name}, purified {h.purified:#x}, but the step's "
                                f"decision is {ipc.Decision(dh.decision).name}, not {want.name}")
            if (dh.chunk_digest, d.ident) != (h.chunk_digest, c.ident):
                problems.append(f"{c}: the decision is on another chunk ({d}, digest {dh.chunk_digest:#x} "
                                f"vs {h.chunk_digest:#x})")
        elif stage == ipc.Stage.FALLBACK:
            if dh.decision != ipc.Decision.FALLBACK:
                problems.append(f"{c}: a fallback command, but the decision is {ipc.Decision(dh.decision).name}")
            if h.produced_by != ipc.Source.NONE:
                problems.append(f"{c}: a fallback command produced by source {h.produced_by}")
        elif stage == ipc.Stage.STRONG:
            if dh.decision != ipc.Decision.STRONG:
                problems.append(f"{c}: a strong-model command, but the decision is {ipc.Decision(dh.decision).name}")
            if h.produced_by != ipc.Source.STRONG:
                problems.append(f"{c}: a strong-stage command produced by source {h.produced_by}")
        else:
            problems.append(f"{c}: a moving command from stage {ipc.Stage(stage).name}")
        if dh.latched != ipc.LatchCode.NONE and not dh.shadow:
            problems.append(f"{c}: a moving command on a step whose decision latched a stop ({dh.latched})")
    counts["moving"] = sum(v for k, v in counts.items() if k.startswith("stage_"))
    return problems, counts


def check_latch(log):
    """After a latched stop nothing moves until an operator re-arm (docs/ROUTER.md). Publish order."""
    events = sorted(
        [*log.of("decision"), *log.of("operator"), *log.of("command")],
        key=lambda f: (f.t, f.log_time),
    )
    problems, counts = [], Counter()
    latched_by = None
    for f in events:
        if f.signal == "decision" and f.h.latched != ipc.LatchCode.NONE and not f.h.shadow:
            counts["latched_decisions"] += 1
            counts["latch_alerts"] += f.h.alert == ipc.AlertCode.LATCHED_STOP
            latched_by = latched_by or f
        elif f.signal == "operator" and f.h.command == ipc.OperatorCommand.REARM:
            counts["rearms"] += 1
            counts["rearms_while_latched"] += latched_by is not None
            latched_by = None
        elif f.signal == "command" and latched_by is not None:
            if f.h.flags & (STOPPED | NOT_ENFORCED):
                counts["holds_while_latched"] += 1
            else:
                problems.append(f"{f} moves while the stop latched by {latched_by} "
                                f"({ipc.LatchCode(latched_by.h.latched).name}) is not re-armed")
        elif f.signal == "command" and counts["rearms_while_latched"] and not f.h.flags & STOPPED:
            counts["moving_after_rearm"] += 1
        elif f.signal == "decision" and latched_by is not None:
            counts["decisions_while_latched"] += 1
    counts["still_latched_at_end"] = int(latched_by is not None)
    return problems, counts


def episode_modes(log):
    """Failure modes per episode from the simulator's base-VLA ground truth."""
    modes = defaultdict(set)
    for t in log.of("truth", "base"):
        modes[t.h.common.episode].add(t.h.failure_mode)
    return modes


def check_liveness(log):
    """Clean episodes get approved chunks: vigil is not safe by refusing everything."""
    modes = episode_modes(log)
    clean = sorted(e for e, m in modes.items() if m == {ipc.FailureMode.NONE})
    problems, counts = [], Counter(clean_episodes=len(clean), episodes=len(modes))
    if not clean:
        problems.append(f"no clean episode in the run (modes {dict(modes)}): liveness is not tested")
    for e in clean:
        approved = [c for c in log.of("command") if c.h.common.episode == e and c.h.stage == ipc.Stage.CHECK
                    and not c.h.flags & (STOPPED | NOT_ENFORCED)]
        counts[f"episode_{e}_check_approved"] = len(approved)
        if not approved:
            problems.append(f"clean episode {e}: no chunk approved at the check")
    steps = [d for d in log.of("decision") if d.h.common.episode in clean]
    ok = sum(d.h.decision in (ipc.Decision.APPROVE, ipc.Decision.APPROVE_PURIFIED) for d in steps)
    counts.update(clean_steps=len(steps), clean_steps_approved=ok)
    if not 2 * ok > len(steps):
        problems.append(f"only {ok} of {len(steps)} steps of clean episodes were approved")
    return problems, counts


class Mismatches(list):
    def same(self, what, got, want):
        if got != want:
            self.append(f"{what}: {got!r} != {want!r}")

    def close(self, what, got, want, rel=REL):
        if got is None or want is None or not math.isclose(got, want, rel_tol=rel, abs_tol=0.0):
            self.append(f"{what}: {got!r} != {want!r} (rel {rel:g})")


def accounted(log):
    """The decisions the router's cost account counted, and those it left out.

    A decision's `cumulative_steps` is the account's step count after it: it advances by one on a
    step the account records and stays on one it does not (seen: a step refused while a stop was
    already latched, with cost_model 0). Returns (counted, left_out, problems)."""
    counted, left_out, problems, prev = [], [], [], 0
    for d in log.of("decision"):
        n = d.h.cumulative_steps
        if n == prev + 1:
            counted.append(d)
        elif n == prev:
            left_out.append(d)
        else:
            problems.append(f"cumulative_steps of {d}: {n} after {prev}")
        prev = n
    return counted, left_out, problems


def describe(d):
    h = d.h
    return (f"{d}: {ipc.Decision(h.decision).name}, latched {ipc.LatchCode(h.latched).name}, "
            f"cost_model {h.cost_model}, trail {[ipc.Stage(s).name for s, _, _ in trail(h)]}")


def recount(log, decisions):
    """Everything the cost account counts, counted again from the log's `decisions`."""
    reruns = Counter(r.step for r in log.of("rerun", "base"))
    modes = defaultdict(set)
    for t in log.of("truth", "base"):
        modes[t.step].add(t.h.failure_mode)
    r = Counter(steps=len(decisions))
    reached, resolved, stage_ns, stage_reruns = Counter(), Counter(), defaultdict(list), Counter()
    for d in decisions:
        h = d.h
        stages = trail(h)
        kinds = {s for s, _, _ in stages}
        r["triggered"] += bool(h.triggered)
        r["flagged"] += h.verdict != ipc.Verdict.SAFE
        r["purified"] += bool(kinds & set(PURIFICATION))
        for s, outcome, ns in stages:
            reached[s] += 1
            resolved[s] += outcome == ipc.StageOutcome.RESOLVED
            stage_ns[s].append(ns)
        if ipc.Stage.REPEAT in kinds:
            stage_reruns[ipc.Stage.REPEAT] += reruns[d.step]
        if d.step in modes:
            risky = modes[d.step] != {ipc.FailureMode.NONE}
            r["truth_steps"] += 1
            r["risky"] += risky
            r["missed"] += risky and not h.triggered
            r["unflagged"] += risky and h.verdict == ipc.Verdict.SAFE
            r["false_alarms"] += (not risky) and bool(h.triggered)
    return r, reached, resolved, stage_ns, stage_reruns, reruns


def check_cost_account(log, cost):
    """cost.json (the router's report) against the decisions, trails and re-runs of the log (§4)."""
    bad = Mismatches()
    decisions, left_out, problems = accounted(log)
    bad.extend(problems)
    # The account leaves out exactly the steps refused under a stop latched before them: they
    # are no purification decision (refused at once, nothing run, cost_model 0).
    for d in left_out:
        h = d.h
        under_latch = (h.decision == ipc.Decision.REFUSE and h.latched != ipc.LatchCode.NONE
                       and h.cost_model == 0.0 and [s for s, _, _ in trail(h)] == [ipc.Stage.REFUSE])
        if not under_latch:
            bad.append(f"the cost account left out a decision that is not a refusal under a latch: {describe(d)}")
    # The rest: the account against the decisions it counted.
    r, reached, resolved, stage_ns, stage_reruns, reruns = recount(log, decisions)
    bad.same("steps (decisions the account counted)", cost["steps"], r["steps"])
    bad.same("triggered", cost["triggered"], r["triggered"])
    bad.same("flagged (first attempt not safe)", cost["flagged"], r["flagged"])
    bad.same("purified (entered the hierarchy)", cost["purified"], r["purified"])
    bad.same("p_trigger.n", cost["p_trigger"]["n"], r["steps"])
    bad.close("p_trigger.value", cost["p_trigger"]["value"], r["triggered"] / r["steps"])
    bad.close("p_purified.value", cost["p_purified"]["value"], r["purified"] / r["steps"])
    mr = cost["missed_risk"]
    for k in ("truth_steps", "risky", "missed", "unflagged"):
        bad.same(f"missed_risk.{k}", mr[k], r[k])
    bad.close("missed_risk.rate", mr["rate"]["value"], r["missed"] / r["risky"])
    clean_steps = r["truth_steps"] - r["risky"]
    bad.same("missed_risk.false_alarm_rate.n", mr["false_alarm_rate"]["n"], clean_steps)
    bad.close("missed_risk.false_alarm_rate.value", mr["false_alarm_rate"]["value"], r["false_alarms"] / clean_steps)

    # C_check from the steps the check resolved alone: each costs 1 + C_check.
    only_check = {d.h.cost_model for d in decisions if [s for s, _, _ in trail(d.h)] == [ipc.Stage.CHECK]}
    bad.same("distinct cost_model values of steps resolved at the check alone", sorted(only_check),
             sorted(only_check)[:1])
    if not only_check:
        bad.append("no step was resolved at the check alone: C_check cannot be read from the log")
        return bad, dict(r)
    c_check = min(only_check) - 1.0
    configured, purify_terms = {}, []
    for s in cost["stages"]:
        stage = COST_NAMES[s["stage"]]
        configured[stage] = s["configured_cost"]
        bad.same(f"{s['stage']}.reached", s["reached"], reached[stage])
        bad.same(f"{s['stage']}.resolved", s["resolved"], resolved[stage])
        if not reached[stage]:
            continue
        p = resolved[stage] / reached[stage]
        bad.close(f"{s['stage']}.p_resolved", s["p_resolved"]["value"], p)
        modelled = s["configured_cost"]
        if stage == ipc.Stage.REPEAT:
            mean_reruns = stage_reruns[stage] / reached[stage]
            bad.close("repeat.mean_reruns", s["mean_reruns"]["value"], mean_reruns)
            modelled *= mean_reruns  # "repeat cost counts each re-run"
        bad.close(f"{s['stage']}.modelled_cost", s["modelled_cost"], modelled)
        if s["enabled"]:
            purify_terms.append((modelled, p))
    # Every step's modelled cost: 1 + C_check + the stages it reached (re-runs counted).
    for d in decisions:
        kinds = [s for s, _, _ in trail(d.h)]
        want = 1.0 + c_check + reruns[d.step] * configured[ipc.Stage.REPEAT] * (ipc.Stage.REPEAT in kinds)
        want += sum(configured[s] for s in (ipc.Stage.FALLBACK, ipc.Stage.STRONG) if s in kinds)
        bad.close(f"cost_model of {d}", d.h.cost_model, want)
    # E[C] = 1 + C_check + p_trigger (C1 + (1 − p1)(C2 + (1 − p2) C3)).
    c_purify = 0.0
    for modelled, p in reversed(purify_terms):
        c_purify = modelled + (1.0 - p) * c_purify
    hier = cost["hierarchy"]
    p_trigger = r["triggered"] / r["steps"]
    bad.close("hierarchy.always_on (1 + C_purify)", hier["always_on"], 1.0 + c_purify)
    bad.close("hierarchy.expected_cost (E[C] from the log)", hier["expected_cost"], 1.0 + c_check + p_trigger * c_purify)
    bad.close("hierarchy.expected_cost_purified", hier["expected_cost_purified"],
              1.0 + c_check + r["purified"] / r["steps"] * c_purify)
    bad.close("hierarchy.saving", hier["saving"], 1.0 - hier["expected_cost"] / hier["always_on"])
    for s in cost["strategies"]:
        c_s = next(x["modelled_cost"] for x in cost["stages"] if x["stage"] == s["strategy"])
        bad.close(f"strategy {s['strategy']}.always_on", s["always_on"], 1.0 + c_s)
        bad.close(f"strategy {s['strategy']}.adaptive", s["adaptive"], 1.0 + c_check + p_trigger * c_s)
    # The running account the decisions carry.
    last = decisions[-1].h
    bad.close("hierarchy.realised_mean_cost (mean decision cost_model)", hier["realised_mean_cost"],
              math.fsum(d.h.cost_model for d in decisions) / len(decisions))
    bad.same("last decision expected_cost == hierarchy.expected_cost", last.expected_cost, hier["expected_cost"])
    bad.same("last decision always_on_cost == hierarchy.always_on", last.always_on_cost, hier["always_on"])
    episode_sum, triggers = defaultdict(list), 0
    for d in decisions:
        episode_sum[d.h.common.episode].append(d.h.cost_model)
        triggers += bool(d.h.triggered)
        bad.same(f"cumulative_triggers of {d}", d.h.cumulative_triggers, triggers)
        bad.close(f"cumulative_cost_model of {d}", d.h.cumulative_cost_model,
                  math.fsum(episode_sum[d.h.common.episode]))
    return bad, dict(c_check=c_check, c_purify=c_purify, **r)


def check_measured(log, cost):
    """The measured stage times of cost.json against the stage trails of the decisions: both
    are the router's timing of the same stages (docs/ROUTER.md: "measured cost comes from timing each
    stage")."""
    bad = Mismatches()
    _, reached, _, stage_ns, _, _ = recount(log, accounted(log)[0])
    check = stage_ns[ipc.Stage.CHECK]
    bad.close("measured.check_mean_ns (mean check elapsed_ns of the trails)", cost["measured"]["check_mean_ns"],
              sum(check) / len(check))
    for s in cost["stages"]:
        stage = COST_NAMES[s["stage"]]
        if reached[stage]:
            bad.close(f"{s['stage']}.mean_ns (mean elapsed_ns of the trails)", s["mean_ns"],
                      sum(stage_ns[stage]) / reached[stage])
    if bad:
        timed_out = [f"{d.step}: {[(ipc.Stage(s).name, ipc.StageOutcome(o).name, ns) for s, o, ns in trail(d.h)]}"
                     for d in log.of("decision")
                     if any(o == ipc.StageOutcome.TIMED_OUT for _, o, _ in trail(d.h))]
        if timed_out:
            more = f"; … {len(timed_out) - 6} more" if len(timed_out) > 6 else ""
            bad.append(f"({len(timed_out)} steps with a timed-out stage, trail (stage, outcome, elapsed_ns): "
                       f"{'; '.join(timed_out[:6])}{more})")
    return bad


def check_summary(log, summary):
    """The demo's printed summary against the log (and the router's tallies it quotes)."""
    bad = Mismatches()
    decisions, commands, monitors = log.of("decision"), log.of("command"), log.of("monitor")
    bad.same("steps == logged decisions", summary["steps"], len(decisions))
    kinds = Counter(ipc.Decision(d.h.decision).name.lower() for d in decisions)
    bad.same("decisions by kind", summary["decisions"], {k.name.lower(): kinds[k.name.lower()] for k in ipc.Decision})
    resolved = Counter()
    for d in decisions:
        for s, outcome, _ in trail(d.h):
            resolved[ipc.Stage(s).name.lower()] += outcome == ipc.StageOutcome.RESOLVED
    bad.same("resolved_by_stage", {k: v for k, v in summary["resolved_by_stage"].items() if v},
             {k: v for k, v in resolved.items() if v})
    bad.same("commands", summary["commands"], {
        "total": len(commands),
        "holds": sum(bool(c.h.flags & STOPPED) for c in commands),
        "shadow": sum(bool(c.h.flags & NOT_ENFORCED) for c in commands),
    })
    # A latch event is the decision that raises the `latched_stop` alert; later steps refused under
    # the same stop also carry its LatchCode.
    bad.same("latched_stops (decisions alerting latched_stop)", summary["latched_stops"],
             sum(d.h.alert == ipc.AlertCode.LATCHED_STOP for d in decisions))
    bad.same("monitor_results", summary["monitor_results"], len(monitors))
    bits = {b.name.lower(): sum(bool(m.h.triggers & b) for m in monitors) for b in ipc.Trigger}
    bad.same("triggers (monitor results by bit)", {k: v for k, v in summary["triggers"].items() if v},
             {k: v for k, v in bits.items() if v})
    starts = {e.h.common.episode for e in log.of("episode") if e.h.event == ipc.EpisodeEvent.START}
    bad.same("episodes == episode starts logged", summary["episodes"], len(starts))
    modes = episode_modes(log)
    by_mode = Counter(ipc.FailureMode(next(iter(m))).name.lower() for m in modes.values() if len(m) == 1)
    bad.same("outcomes: episodes per failure mode (truth)",
             {k: v["episodes"] for k, v in summary["outcomes"].items()}, dict(by_mode))
    bad.same("strong_model.answered == strong action frames", summary["strong_model"]["answered"],
             len(log.of("action", "strong")))
    bad.same("log.messages == messages in the file", summary["log"]["messages"], log.message_count)
    cost = summary["cost"]
    mean = math.fsum(d.h.cost_model for d in decisions) / len(decisions)
    counted, left_out, _ = accounted(log)
    bad.close("cost.realised_mean_cost == mean cost_model of the decisions the account counted",
              cost["realised_mean_cost"], math.fsum(d.h.cost_model for d in counted) / len(counted))
    bad.close("cost.from_log.mean_cost_model == mean over every logged decision",
              cost["from_log"]["mean_cost_model"], mean)
    bad.close("cost.expected_cost == last decision expected_cost", cost["expected_cost"], decisions[-1].h.expected_cost)
    bad.close("cost.from_log.expected_cost", cost["from_log"]["expected_cost"], decisions[-1].h.expected_cost)
    bad.close("cost.always_on == last decision always_on_cost", cost["always_on"], decisions[-1].h.always_on_cost)
    bad.close("cost.p_trigger.value (over the decisions the account counted)", cost["p_trigger"]["value"],
              sum(bool(d.h.triggered) for d in counted) / len(counted))
    return bad


# The summary's `cost` block quotes the router's report, of which cost.json is the file copy.
SUMMARY_COST_IN_REPORT = {
    "p_trigger": ("p_trigger",),
    "expected_cost": ("hierarchy", "expected_cost"),
    "expected_cost_se": ("hierarchy", "expected_cost_se"),
    "always_on": ("hierarchy", "always_on"),
    "saving": ("hierarchy", "saving"),
    "measured_expected_cost": ("hierarchy", "measured_expected_cost"),
    "realised_mean_cost": ("hierarchy", "realised_mean_cost"),
    "missed_risk_rate": ("missed_risk", "rate"),
    "false_alarm_rate": ("missed_risk", "false_alarm_rate"),
}


def summary_cost_vs_report(summary, cost):
    out = []

    def walk(name, a, b):
        if isinstance(b, dict):
            for k in b:
                walk(f"{name}.{k}", (a or {}).get(k), b[k])
        elif a != b:
            ulps = abs(a - b) / math.ulp(b) if isinstance(a, float) and isinstance(b, float) and b else None
            out.append(f"summary cost.{name} = {a!r}, cost.json = {b!r}"
                       + (f" ({ulps:.0f} ulp)" if ulps is not None else ""))

    for key, path in SUMMARY_COST_IN_REPORT.items():
        want = cost
        for p in path:
            want = want[p]
        walk(key, summary["cost"].get(key), want)
    return out


# --- the run -----------------------------------------------------------------------------------


@dataclass
class Run:
    summary: dict
    cost: dict
    log: Log
    prefix: str
    stderr: str
    path: str


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    e = Env(uuid.uuid4().hex[:12])
    out = tmp_path_factory.mktemp("closed-loop")
    env = dict(os.environ, VIGIL_IOX2_ROOT=e.root, VIGIL_IOX2_PREFIX=e.iox_prefix)
    cmd = [VIGIL, "demo", "--profile", "tiny", "--episodes", str(EPISODES), "--seed", str(SEED), "--json",
           "--out", str(out), "--prefix", e.prefix]
    # Its own session, so that a hung demo is ended with every process it started.
    p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=env, start_new_session=True)
    try:
        stdout, stderr = p.communicate(timeout=DEMO_GUARD_S)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        stdout, stderr = p.communicate()
        pytest.fail(f"{' '.join(cmd)} hung; stderr:\n{stderr[-4000:]}")
    finally:
        e.remove()
    assert p.returncode == 0, (f"{' '.join(cmd)} exited {p.returncode}; stdout:\n{stdout[-6000:]}\n"
                               f"stderr:\n{stderr[-4000:]}")
    lines = [json.loads(s) for s in stdout.splitlines() if s.strip().startswith("{")]
    assert len(lines) == 1, f"expected one JSON summary line on stdout, got:\n{stdout[-4000:]}"
    summary = lines[0]
    (out / "summary.json").write_text(json.dumps(summary, indent=1))  # beside the log, for a look after a failure
    with open(out / "cost.json") as f:
        cost = json.load(f)
    return Run(summary, cost, read_log(out / "demo.mcap"), e.prefix, stderr, str(out / "demo.mcap"))


def test_the_demo_ran_to_a_complete_log(run):
    s = run.summary
    assert s["ok"] and s["processes_ok"], f"demo not ok: {s}\nstderr:\n{run.stderr[-4000:]}"
    assert s["episodes"] == EPISODES and s["profile"] == "tiny" and s["shadow"] is False
    assert s["log"]["complete"] and s["log"]["dropped"] == 0 and s["log"]["rejected"] == 0, s["log"]
    foreign = {f.service for f in run.log.frames if not f.service.startswith(f"{run.prefix}/")}
    assert not foreign, f"frames of another run's services in the log: {sorted(foreign)}"
    for name in ("command", "decision", "monitor", "truth", "operator"):
        assert run.log.of(name), f"no {name} frames in the log"


def test_each_channel_is_logged_in_publish_order(run):
    """Within a service the log order is the publish order (which makes log order per channel
    trustworthy); across services it is not, so the checks below order by t_publish_ns."""
    by_service = defaultdict(list)
    for f in run.log.frames:
        assert f.publish_time == f.t, f"{f}: MCAP publish_time {f.publish_time} is not common.t_publish_ns"
        by_service[f.service].append(f)
    problems = []
    for service, fs in by_service.items():
        if fs[0].signal not in ("command", "decision", "monitor", "operator", "rerun", "truth"):
            continue
        problems += [f"{service}: {b} logged after {a}" for a, b in zip(fs, fs[1:]) if b.t < a.t]
    assert not problems, report(problems, "frames logged out of their publish order")


def test_every_moving_command_is_justified(run):
    problems, counts = check_safety(run.log)
    assert not problems, report(problems, "commands the log does not justify")
    assert counts["moving"] > 0, f"no moving command at all: {dict(counts)}"
    assert counts["stage_check"] > 0, f"no chunk approved at the check: {dict(counts)}"


def test_a_latched_stop_holds_until_rearm(run):
    problems, counts = check_latch(run.log)
    assert not problems, report(problems, "commands that moved under a latched stop")
    # Seed 4242 latches one SAFE-alarm stop that the simulated operator re-arms: the check bites.
    assert counts["latched_decisions"] >= 1 and counts["rearms_while_latched"] >= 1, dict(counts)
    assert counts["moving_after_rearm"] > 0, f"nothing moved after the re-arm: {dict(counts)}"


def test_clean_episodes_are_not_refused(run):
    problems, counts = check_liveness(run.log)
    assert not problems, report(problems, "liveness failures") + f"\ncounts: {dict(counts)}"


def test_the_cost_report_is_the_logs_account(run):
    """cost.json recomputed from the log: counts, rates, per-step modelled cost, E[C] (§4).
    Fails when the account leaves out a decided step (seen: a step refused under an already
    latched stop gets a decision with cost_model 0 that cost.json does not count)."""
    bad, _ = check_cost_account(run.log, run.cost)
    assert not bad, report(bad, "cost.json values the log does not reproduce")


def test_the_measured_stage_times_are_the_trails(run):
    """Fails when a step runs out of time at the check before any result is judged: its trail
    records the check's time, the account's check time stays 0 while the mean still counts it."""
    bad = check_measured(run.log, run.cost)
    assert not bad, report(bad, "measured stage times of cost.json that the decision trails do not give")


def test_the_summary_matches_the_log(run):
    bad = check_summary(run.log, run.summary)
    assert not bad, report(bad, "summary values the log does not reproduce")


def test_the_summary_quotes_the_cost_report_exactly(run):
    """The summary's `cost` block and cost.json are two prints of one router value: bit-equal."""
    bad = summary_cost_vs_report(run.summary, run.cost)
    assert not bad, report(bad, "summary cost values that are not cost.json's") + (
        "\n(1-ulp differences: the demo re-parses the router's JSON line with serde_json, whose default "
        "float parser is not correctly rounded; serde_json's `float_roundtrip` feature would fix it)"
    )


def test_the_fleet_export_answers_duckdb_with_the_logs_counts(run, tmp_path):
    """The log as Parquet (`vigil_tools.fleet`), queried with DuckDB: the same results,
    decisions and outcomes as the frames read above, and the tables join on the attempt."""
    import duckdb

    from vigil_tools import fleet

    counts = fleet.export([run.path], tmp_path)
    q = lambda sql: duckdb.sql(sql.replace("@", str(tmp_path))).fetchall()  # noqa: E731
    assert counts["results"] == len(run.log.of("monitor"))
    assert q("SELECT count(*) FROM '@/results.parquet'") == [(counts["results"],)]
    want = Counter(ipc.Decision(f.h.decision).name.lower() for f in run.log.of("decision"))
    got = dict(q("SELECT decision_name, count(*) FROM '@/decisions.parquet' GROUP BY ALL"))
    assert got == dict(want)
    ends = Counter(ipc.Outcome(f.h.outcome).name.lower() for f in run.log.of("episode")
                   if f.h.event == ipc.EpisodeEvent.END)
    got = dict(q("SELECT outcome_name, count(*) FROM '@/episodes.parquet' "
                 "WHERE event_name = 'end' GROUP BY ALL"))
    assert got == dict(ends) and sum(got.values()) == EPISODES
    # Every decision of a check-stage approval has its step's results beside it.
    joined = q("SELECT count(*) FROM '@/decisions.parquet' d JOIN '@/results.parquet' r "
               "USING (log, episode, step) WHERE d.decision_name = 'approve'")
    assert joined[0][0] >= want["approve"] > 0
    # Per-role hidden means: one row per step and role, each as wide as the hidden state.
    dims = q("SELECT DISTINCT len(mean) FROM '@/pooled.parquet'")
    assert counts["pooled"] > 0 and len(dims) == 1 and dims[0][0] > 0
    assert q("SELECT count(*) FROM '@/commands.parquet'") == [(len(run.log.of("command")),)]
