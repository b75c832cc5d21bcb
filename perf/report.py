#!/usr/bin/env python3
"""perf/RESULTS.md from the harnesses' JSON (scripts/perf.sh runs them into one directory).

  report.py --machine      this machine as JSON (CPU model, SIMD level, cores, memory, load)
  report.py --check DIR    the smoke run's files parse and hold what they should (CI)
  report.py DIR            the markdown report on stdout

Standard library only: it runs before any virtual environment exists.
"""

import datetime
import json
import os
import platform
import subprocess
import sys
from pathlib import Path



def table_rows(text):
    """The data rows of the markdown tables in `text`, as lists of cells."""
    rows = []
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.strip().startswith("|") and cells and cells[0] not in ("profile", "") \
                and not cells[0].startswith("---"):
            rows.append(cells)
    return rows

def machine():
    info = {}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and "cpu" not in info:
            info["cpu"] = value.strip()
        if key == "flags" and "flags" not in info:
            info["flags"] = set(value.split())
    flags = info.pop("flags", set())
    info["simd"] = "AVX-512" if "avx512f" in flags else ("AVX2" if "avx2" in flags else "below AVX2")
    info["fma_f16c"] = {"fma": "fma" in flags, "f16c": "f16c" in flags}
    info["cores"] = os.cpu_count()
    try:
        mem = next(l for l in Path("/proc/meminfo").read_text().splitlines() if l.startswith("MemTotal"))
        info["memory_gib"] = round(int(mem.split()[1]) / 2**20, 1)
    except (OSError, StopIteration, ValueError):
        pass
    info["kernel"] = platform.release()
    info["load_average"] = os.getloadavg()
    try:
        info["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                        text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        info["commit"] = None
    info["date"] = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return info


def load(path):
    p = Path(path)
    if not p.exists():
        return None
    text = p.read_text().strip()
    if p.suffix == ".jsonl":
        return [json.loads(l) for l in text.splitlines() if l.strip()]
    return json.loads(text) if text else None


def check(d):
    """The smoke run: each harness wrote what it measures."""
    kernels = load(d / "kernels.json")
    assert kernels and all(k["p50_us"] > 0 for k in kernels), "kernel_latency wrote no cases"
    heads = load(d / "heads.jsonl")
    assert heads and {h["head"] for h in heads}, "heads_latency wrote no heads"
    side = load(d / "sidecar.json")
    assert side["rows"] and all(r["results"] > 0 for r in side["rows"]), "sidecar_latency saw no result"
    soak = load(d / "soak.json")
    row = soak["rows"][0]
    assert row["steps"]["steps"] > 0 and row["floor_event_round_trip"]["count"] > 0, "the soak ran no step"
    assert not soak["soak_failures"], soak["soak_failures"]
    py = load(d / "python.json")
    assert py and all("p50_us" in c for c in py["cases"].values()), py
    print(f"perf smoke: {len(kernels)} kernel cases, {len(heads)} heads, sidecar "
          f"{side['rows'][0]['results']} results, soak {row['steps']['steps']} steps "
          f"({row['steps']['late']} late), RSS of vigil's processes flat")


def f(v, digits=0):
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return f"{v:,.{digits}f}".replace(",", " ")


def q3(p):
    """p50 / p99 / p99.9 (µs) of a quantiles object."""
    return " / ".join(f(p[k]) for k in ("p50_us", "p99_us", "p999_us"))


def section(L, heading, text, cols, rows):
    """A `## heading`, an optional paragraph, and a table of `rows` under `cols`."""
    L += [f"## {heading}", ""] + ([text, ""] if text else [])
    L += ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    L += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows] + [""]


def met(ok):
    return "–" if ok is None else ("**met**" if ok else "missed")


def floor_cpu_text(run, cpu):
    """The floor's CPU per round trip (one wake-up, receive, publish) beside a process's per step."""
    floor = run.get("floor_cpu_us_per_round_trip")
    if floor is None:
        return "–"
    ratio = f" ({f(cpu / max(floor, 1e-9), 1)}×)" if cpu is not None else ""
    return f"one raw wake-up + receive + publish costs {f(floor)} µs CPU{ratio}"


def system_rows(runs):
    out = ["| profile | hidden | Hz (achieved) | steps | critical path p50 / p99 / p99.9 µs (CO-corrected) "
           "| decision path | whole step | floor: raw round trip | p99 ÷ floor p99 | sidecar CPU µs/step "
           "| router CPU µs/step | floor CPU µs/round trip | recorder CPU µs/step | peak RSS MB sidecar / router / recorder "
           "| wake-ups per step sidecar / router | late steps |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        s, p = r["steps"], r["processes"]
        cpu = lambda name: p.get(name, {}).get("cpu_us_per_step")
        rss = lambda name: p.get(name, {}).get("peak_rss_mb")
        crit = s["critical_path"]["corrected"]
        ratio = crit["p99_us"] / max(r["floor_event_round_trip"]["p99_us"], 1e-9)
        out.append(
            f"| {r['profile']} | {r['hidden']} | {f(r['target_hz'])} ({f(r['achieved_hz'], 1)}) | {s['steps']} "
            f"| {q3(crit)} | {q3(s['decision_path']['corrected'])} | {q3(s['whole_step']['corrected'])} "
            f"| {q3(r['floor_event_round_trip'])} | {f(ratio, 1)}× | {f(cpu('vigil sidecar'))} "
            f"| {f(cpu('vigil router'))} | {f(r.get('floor_cpu_us_per_round_trip'))} | {f(cpu('vigil record'))} "
            f"| {f(rss('vigil sidecar'))} / {f(rss('vigil router'))} / {f(rss('vigil record'))} "
            f"| {wakes_per_step(r, 'sidecar')} / {wakes_per_step(r, 'router')} | {s['late']} |")
    return out


def wakes_per_step(run, process):
    """How many times a process's loop was woken by frames per step of the demo, '–' for runs
    recorded before the demo reported it."""
    demo = run.get("demo", {})
    woken = ((demo.get("wakes") or {}).get(process) or {}).get("loop")
    steps = demo.get("steps")
    if woken is None or not steps:
        return "–"
    return f(woken / steps, 2)


def report(d):
    m = load(d / "machine.json") or machine()
    after = load(d / "machine-after.json") or {}
    kernels = load(d / "kernels.json") or []
    heads = load(d / "heads.jsonl") or []
    side = load(d / "sidecar.json")
    systems = []
    for name in ("system-openvla-pooled.json", "system-openvla-full.json", "system-pi0-pooled.json"):
        got = load(d / name)
        systems += got["rows"] if got else []
    envelope = load(d / "envelope.json")
    record = load(d / "record.json") or []
    replay = (d / "replay.md").read_text() if (d / "replay.md").exists() else None
    py = load(d / "python.json")

    L = [f"# vigil performance — {m['date']}", "",
         "Written by `scripts/perf.sh` (do not edit by hand: re-run it). Every figure below was measured in "
         "that one run, each beside the floor it is judged against, measured in the same run.", "",
         f"- **Machine**: `{m.get('cpu')}`, **{m['simd']}** (FMA {f(m['fma_f16c']['fma'])}, F16C "
         f"{f(m['fma_f16c']['f16c'])}), {m.get('cores')} cores, {m.get('memory_gib')} GiB, Linux {m.get('kernel')}; "
         f"load average {', '.join(f(x, 2) for x in m.get('load_average', []))} at the start, "
         f"{', '.join(f(x, 2) for x in after.get('load_average', []))} at the end (a shared VM: the tails show it).",
         f"- **Code**: commit `{m.get('commit')}`, release profile (opt-level 3, one codegen unit per crate — tract's graph crates at opt-level 1 in 16 units since 2026-12-25 — and no cross-crate LTO since 2026-12-24; Cargo.toml).",
         "- Latencies are p50 / p99 / p99.9 in µs from HdrHistogram; the system figures are also corrected "
         "for coordinated omission against the control period.", ""]

    # Targets first: the figure beside its target and floor.
    L += ["## Targets (issue 28) on this machine", "",
          "| target | figure | floor / bound | status |", "|---|---|---|---|"]
    ov50 = next((r for r in systems if r["profile"] == "openvla" and r["hidden"] == "pooled" and r["target_hz"] == 50), None)
    if ov50:
        p, s = ov50["processes"], ov50["steps"]
        side_cpu = p.get("vigil sidecar", {}).get("cpu_us_per_step")
        router_cpu = p.get("vigil router", {}).get("cpu_us_per_step")
        rss = sum(p.get(n, {}).get("peak_rss_mb", 0) for n in ("vigil sidecar", "vigil router"))
        crit = s["critical_path"]["corrected"]["p99_us"]
        floor = ov50["floor_event_round_trip"]["p99_us"]
        dec = s["decision_path"]["corrected"]["p99_us"]
        L += [f"| sidecar CPU ≤ 1 ms per step (openvla, 50 Hz) | {f(side_cpu)} µs | – | {met(side_cpu is not None and side_cpu <= 1000)} |",
              f"| router ≤ 50 µs per step | {f(router_cpu)} µs | {floor_cpu_text(ov50, router_cpu)} | {met(router_cpu is not None and router_cpu <= 50)} |",
              f"| RSS sidecar + router ≤ 200 MB | {f(rss)} MB (peaks) | – | {met(rss <= 200)} |",
              f"| critical path p99 ≤ 300 µs and ≤ 2× the raw round trip's p99 | {f(crit)} µs | round trip p99 {f(floor)} µs "
              f"({f(crit / max(floor, 1e-9), 1)}×) | {met(crit <= 300 and crit <= 2 * floor)} |",
              f"| decision path adds ≤ 100 µs p99 | {f(dec)} µs | – | {met(dec <= 100)} |"]
    by_case = {k["case"]: k for k in kernels}
    for k in kernels:
        name, ratio = k["case"], k.get("ratio_to_floor_p50")
        if ratio is None:
            continue
        bound = 2.0 if name.startswith("attention") else 1.5
        kind = "GEMM floor (matrixmultiply)" if name.startswith("attention") else "read once"
        # Kernels that write f32 are also shown against reading and writing the bytes once.
        floor_name = k.get("floor") or ""
        widen = (floor_name.startswith("read/") and not name.startswith("validate/")
                 and by_case.get("widen/" + floor_name[len("read/"):]))
        if widen:
            kind += f"; {f(k['p50_us'] / max(widen['p50_us'], 1e-9), 2)}× widen once (read + write f32)"
        L.append(f"| `{name}` ≤ {bound}× its floor | {f(k['p50_us'], 1)} µs p50 | {f(ratio, 2)}× {kind} | {met(ratio <= bound)} |")
    for h in heads:
        ratio = h["p99_us"] / max(h["p50_us"], 1e-9)
        L.append(f"| {h['head']} head ({h.get('dir', '')}, D {h['dim']}) p99 ≤ 2× p50 | p50 {f(h['p50_us'], 1)}, p99 {f(h['p99_us'], 1)} µs "
                 f"| {f(ratio, 1)}× | {met(ratio <= 2)} |")
    r50 = next((r for r in record if r["target_hz"] == 50), None)
    if r50:
        lost = r50["lost_in_shm"] + r50["dropped_queue"]
        L.append(f"| recorder keeps every frame at 50 Hz, openvla `--tensors all` | {lost} lost of {r50['frames_sent']} "
                 f"({f(r50['mb_per_s'])} MB/s) | write floor {f(r50['floor_write_mb_per_s'])} MB/s | {met(lost == 0)} (not inside the envelope) |")
    full, _, pooled = (replay or "").partition("Pooled-feature replay")
    for line in table_rows(full):
        prof, rate, mbs, floor = line[0], float(line[5]), float(line[6]), float(line[7])
        L.append(f"| attention replay within 1.5× reading the logged K once (`{prof}`, "
                 f"`--tensors all`, every monitor) | {f(rate)} results/s, {f(mbs)} MB/s | read once {f(floor)} MB/s "
                 f"({f(floor / max(mbs, 1e-9), 1)}× faster) | {met(floor <= 1.5 * mbs)} |")
    for line in table_rows(pooled):
        prof, rate = line[0], float(line[5])
        L.append(f"| pooled-feature replay ≥ 2 000 steps/s per core (`{prof}`, probe + SAFE from `--tensors pooled`) "
                 f"| {f(rate)} results/s | – | {met(rate >= 2000)} |")
    L += ["| zero heap allocations per step in the live path | tested: `tests/alloc` (`sidecar_no_alloc`, `router_no_alloc`, "
          "`no_alloc_kernels`) | – | tested, not timed |",
          ]
    if py:
        c = py["cases"]
        small = c.get("action 7x7 f32", {}).get("p50_us")
        bare = c.get("floor: iceoryx2 loan + send + notify (action's blocks)", {}).get("p50_us")
        L.append(f"| Python publisher ≤ 10 µs per small signal | {f(small, 1)} µs p50 (`action`) | bare iceoryx2 binding "
                 f"{f(bare, 1)} µs | {met(small is not None and small <= 10)} |")
        for case, size in (("hidden full 284x4096 bf16", "2.3 MB"), ("k_vis 256x32x128 bf16", "2.1 MB")):
            t, h, r, n = (c.get(k, {}).get("p50_us") for k in (
                case, f"floor: np.copyto {size}", f"floor: loan + memmove {size} + send + notify",
                f"{case}, nothing reads"))
            turn = py.get("samples_cycled", {}).get(size)
            w = c.get(f"floor: np.copyto {size} into {turn} arrays in turn", {}).get("p50_us")
            if None not in (t, h, r):
                cold = (f"; to a subscriber that never reads {f(n)} µs, np.copyto into {turn} arrays in turn "
                        f"{f(w)} µs ({f(n / w, 2)}×)") if n and w else ""
                L.append(f"| Python tensor write within 1.2× a numpy copy (`{case}`) | {f(t)} µs | numpy copy {f(h)} µs "
                         f"({f(t / h, 2)}×); loan + memmove {f(r)} µs ({f(t / r, 2)}×){cold} | {met(t <= 1.2 * h)} |")
    L.append("")

    if systems:
        L += ["## End to end as processes (`system_latency`)", "",
              "`vigil demo` (recorder `--tensors pooled`, sidecar with `monitor-models/<profile>`, router, the simulated VLA, "
              "robot and operator in closed loop; episodes with the frozen failure modes, so some steps escalate) at each "
              "rate for ~30 s. Per step, from the publish times in the run's own log: **critical path** = last VLA input "
              "→ sidecar result published; **decision path** = result → command (steps approved at once); **whole step** "
              "= first input → command (escalations included). Floor: a raw iceoryx2 event round trip to a process that "
              "answers at once, pinged on the same schedule during the run; its CPU per round trip (schedstat) is what the "
              "cheapest event-driven step — one wake-up, one receive, one publish — costs here. CPU per step from `/proc` (all threads), "
              "peak RSS = VmHWM. `hidden full` publishes every token of three layers (N ≈ 280 × 4096) and the sidecar "
              "pools them.", ""]
        L += system_rows(systems) + [""]
        L += ["Plots (`vigil hist --period-ms 20 --svg`, the processes' own stage histograms from the same logs): "
              "[openvla 50 Hz](plots/openvla-pooled-50hz.svg), [pi0 50 Hz](plots/pi0-pooled-50hz.svg).", ""]
    if envelope:
        L += ["## Embedded envelope (`system_latency --envelope`)", ""]
        rows = envelope["rows"]
        e0 = rows[0]["envelope"]
        L += [f"vigil's processes (recorder, sidecar, router, the demo's parent) and the floor's far side pinned to CPU "
              f"{e0['vigil_cpus']} under a memory cgroup ({e0['cgroup']}) of {e0['memory_mb']} MB; a CPU-bound stand-in "
              f"for the VLA's own work (register-bound FMAs) and the simulated VLA on CPU {e0['vla_cpus']}. The stand-in's "
              "rate alone (4 s before the run) and during the run gives the slowdown; the simulator's own CPU on that core "
              "is the VLA's share, not vigil's, and is shown beside it.", ""]
        L += system_rows(rows) + [""]
        L += ["| Hz | stand-in alone (iter/s) | during | slowdown | of which the simulated VLA's CPU share | memory limit hits |",
              "|---|---|---|---|---|---|"]
        for r in rows:
            e = r["envelope"]
            L.append(f"| {f(r['target_hz'])} | {f(e['standin_iters_per_s_alone'])} | {f(e['standin_iters_per_s_during'])} "
                     f"| {f(100 * (e['standin_slowdown'] or 0), 1)} % | {f(100 * e['simulator_cpu_share_on_vla_cpus'], 1)} % "
                     f"| {e['memory_limit_hits']} |")
        L.append("")
    soak = load(d / "soak.json")
    if soak:
        r = soak["rows"][0]
        mins = (r["steps"]["steps"] / max(r["achieved_hz"], 1e-9)) / 60
        L += [f"## Soak: the demo's system (tiny) at {f(r['target_hz'])} Hz for {f(mins, 1)} min", "",
              f"{r['steps']['steps']} steps, {r['demo']['dropped']} frames dropped, {r['demo']['rejected']} rejected, "
              f"{r['steps']['late']} late, {r['steps']['uncommanded_before_end']} without a command before the last. "
              "Checks (`system_latency --soak`, late steps included with `--strict-deadlines`, as scripts/perf.sh "
              "runs it): "
              + ("all held." if not soak["soak_failures"] else "**failed**: " + "; ".join(soak["soak_failures"])), "",
              "| process | RSS after the first fifth MB | at the end MB | peak MB | CPU µs/step |", "|---|---|---|---|---|"]
        for name, p in r["processes"].items():
            L.append(f"| {name} | {f(p['rss_mb_after_first_fifth'], 1)} | {f(p['rss_mb_at_end'], 1)} | {f(p['peak_rss_mb'], 1)} "
                     f"| {f(p['cpu_us_per_step'])} |")
        L += [""] + system_rows([r]) + [""]
    if side:
        L += ["## The sidecar alone (`sidecar_latency`)", "",
              "This process publishes the first 60 steps of an openvla episode back to back (hidden of three layers, "
              "`k_vis` and `q_act` of two, 4.2 MB each, then the action) to a `vigil sidecar` with the shipped heads; "
              "critical path = action sent → result published.", "",
              "| Hz | steps | results | critical path p50 / p99 / p99.9 µs | round trip | floor: raw round trip | sidecar CPU µs/step |",
              "|---|---|---|---|---|---|---|"]
        for r in side["rows"]:
            L.append(f"| {f(r['target_hz'])} | {r['steps']} | {r['results']} | {q3(r['critical_path'])} | {q3(r['round_trip'])} "
                     f"| {q3(r['floor_event_round_trip'])} | {f(r['sidecar_cpu_us_per_step'])} |")
        stages = (side.get("sidecar") or {}).get("latency") or {}
        if stages:
            L += ["", "The sidecar's own stages over the same run (p50 / p99 µs): " + "; ".join(
                f"{k} {f(v['p50_ns'] / 1e3)} / {f(v['p99_ns'] / 1e3)}" for k, v in stages.items()
                if isinstance(v, dict) and "p50_ns" in v) + "."]
        L.append("")
    if kernels:
        section(L, "Kernels (`kernel_latency`, 3000 calls after 300 warm-up, one thread)", "",
                ["case", "p50", "p99", "p99.9", "GB/s", "× floor (p50)", "floor"],
                [[f"`{k['case']}`", f(k['p50_us'], 1), f(k['p99_us'], 1), f(k['p999_us'], 1), f(k['gb_per_s'], 2),
                  f(k.get('ratio_to_floor_p50'), 2), k.get('floor') or '–'] for k in kernels])
    if heads:
        section(L, "Learned heads (`heads_latency`, tract, 3000 calls)", "",
                ["model dir", "head", "D", "p50", "p99", "p99.9", "floor p50 (copy D floats)", "Rust allocations / call"],
                [[h.get('dir', ''), h['head'], h['dim'], f(h['p50_us'], 1), f(h['p99_us'], 1), f(h['p999_us'], 1),
                  f(h['floor_p50_us'], 2), f(h['allocs_per_call'], 1)] for h in heads])
    if py:
        section(L, f"Python publisher (`perf/python_publisher.py`, {py['calls']} calls each)",
                "`vigil_tools.Publisher` per frame (loan, header, payload, send, notify), one subscriber attached that takes "
                "and releases each frame between calls (untimed; `nothing reads`: one that never does); the "
                "floors are the bare iceoryx2 Python binding's loan + send + notify, the same with one memmove of the "
                "tensor into the loaned sample, `np.copyto` into one preallocated (cache-warm) array, and `np.copyto` into as "
                "many arrays in turn as the publisher cycled through samples (the same footprint); the cases run "
                "interleaved, ten calls each in turn.",
                ["case", "p50 µs", "p99 µs", "p99.9 µs"],
                [[name, f(q.get('p50_us'), 1), f(q.get('p99_us'), 1), f(q.get('p999_us'), 1)]
                 for name, q in py["cases"].items()])
    if record:
        section(L, "Recorder (`record_throughput`, openvla `--tensors all`)", "",
                ["Hz", "frames sent", "lost in shm", "queue drops", "MB/s", "write floor MB/s", "recorder CPU %",
                 "latency p50 / p99 / p99.9 ms"],
                [[f(r['target_hz']), r['frames_sent'], r['lost_in_shm'], r['dropped_queue'], f(r['mb_per_s']),
                  f(r['floor_write_mb_per_s']), f(r['recorder_cpu_percent']),
                  f"{f(r['latency_p50_ms'], 2)} / {f(r['latency_p99_ms'], 2)} / {f(r['latency_p999_ms'], 2)}"]
                 for r in record])
    if replay:
        L += ["## Replay (`replay_throughput`)", "", replay.strip(), ""]
    return "\n".join(L) + "\n"


def main(argv):
    if argv[1:] == ["--machine"]:
        print(json.dumps(machine()))
    elif len(argv) == 3 and argv[1] == "--check":
        check(Path(argv[2]))
    elif len(argv) == 2:
        sys.stdout.write(report(Path(argv[1])))
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main(sys.argv)
