"""Model cards: a model directory's manifests, `attention.toml` and data recipe, in words.

`python -m vigil_train card DIR` reads every `<kind>.json` manifest in DIR, `attention.toml`
when present and `recipe.json` (what `scripts/models.sh` ran to make the directory), and writes
DIR/MODEL_CARD.md (with `noise_curve.json`, from `scripts/noise_curve.sh`, the curve against the
simulator's noise). Every figure in the card is copied from those files, never recomputed, so a
card cannot disagree with the models beside it.
"""

import json
import tomllib
from pathlib import Path

KINDS = ("probe", "safe_mlp", "safe_lstm")


def _f(v, digits=3):
    return "-" if v is None else f"{v:.{digits}f}"


def _ms(s):
    return "-" if not s else f"{s['mean']:.3f} ± {s['sd']:.3f}"


def _probe(m):
    met = m["metrics"]
    rows = [
        "| model | R² x / y / z | RMSE | median error |",
        "|---|---|---|---|",
    ]
    for name in ("mlp", "ridge"):
        s = met.get(name)
        if s:
            r2 = " / ".join(f"{v:.3f}" for v in s["r2"])
            label = "PCA + MLP" if name == "mlp" else "ridge (linear baseline)"
            rows.append(f"| {label} | {r2} | {100 * s['rmse_m']:.1f} cm | {100 * s['median_error_m']:.1f} cm |")
    sp = met.get("spread")
    if sp:
        for name in ("mlp", "ridge"):
            s = sp.get(name)
            if s:
                r2 = " / ".join(f"{m:.3f} ± {d:.3f}" for m, d in zip(s["r2"]["mean"], s["r2"]["sd"]))
                label = "PCA + MLP" if name == "mlp" else "ridge"
                rows.append(
                    f"| {label}, mean ± sd over seeds {', '.join(map(str, sp['seeds']))} | {r2} | "
                    f"{100 * s['rmse_m']['mean']:.1f} ± {100 * s['rmse_m']['sd']:.1f} cm | "
                    f"{100 * s['median_error_m']['mean']:.1f} ± {100 * s['median_error_m']['sd']:.1f} cm |"
                )
    held = met["held_out"]
    out = [
        f"Layer {m['layer']}; trained on {met['train']['episodes']} successful episodes, scored on "
        f"{held['episodes']} held-out episodes ({held['rows']} approach steps).",
        "",
        *rows,
    ]
    if "ridge" not in met:
        out += ["", "No ridge baseline in this run (`--no-baseline`)."]
    return out


def _safe(m, head):
    s = m["metrics"]["summary"]
    seeds = len(m["metrics"]["runs"])
    rows = [
        f"| split | {head} early ROC-AUC | {head} PR-AUC | Mahalanobis early ROC-AUC |",
        "|---|---|---|---|",
    ]
    for split in ("seen", "unseen"):
        h, b = s.get(split, {}).get(head, {}), s.get(split, {}).get("mahalanobis", {})
        rows.append(f"| {split} | {_ms(h.get('roc_auc'))} | {_ms(h.get('pr_auc'))} | {_ms(b.get('roc_auc'))} |")
    d = m["data"]
    tasks = len(d["tasks"]) if isinstance(d["tasks"], list) else d["tasks"]
    return [
        f"Layer {m['layer']}; {d['episodes']} episodes ({d['failed']} failed) over {tasks} tasks; "
        f"SAFE's protocol over {seeds} seeds ({m['metrics']['protocol']}); mean ± sd over seeds.",
        "",
        *rows,
    ]


def _precision(m):
    """What `vigil_train half` changed, when it ran: the metrics above are the float32 graph's."""
    p = m.get("precision")
    if not p:
        return []
    c = p["check"]
    moved = ", ".join(f"`{k}` {v:.2g}" for k, v in c["max_abs_diff"].items())
    return [
        "",
        f"Stored with {', '.join(f'`{n}`' for n in p['float16'])} in float16 (`vigil_train half`); the "
        f"metrics above are the float32 graph's. On {c['steps']} steps of {c['episodes']} logged "
        f"episodes the outputs moved by at most {moved}.",
    ]


def _attention(a):
    r = a["selection"]["ranking"]
    rows = ["| rank | layer | head | mass ± se | lift |", "|---|---|---|---|---|"]
    for i, c in enumerate(r[:4]):
        rows.append(f"| {i + 1} | {c['layer']} | {c['head']} | {c['mass']:.4f} ± {c['mass_se']:.4f} | {c['lift']:.2f} |")
    return [
        f"Layer {a['layer']}, head {a['head']}, region radius {a['radius_patches']} patches: "
        f"{a['selection']['episodes']} successful episodes scored, margin "
        f"{a['selection']['margin_se']:.1f} standard errors over the runner-up "
        f"(of {len(r)} candidates).",
        "",
        *rows,
    ]


def _curve(c):
    rows = [
        "| noise × frozen | probe MLP R² x / y / z | MLP RMSE | ridge R² x / y / z | ridge RMSE "
        "| SAFE MLP unseen early ROC-AUC | Mahalanobis unseen early ROC-AUC |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in c["points"]:
        cells = [f"{p['hidden_noise_scale']:g}"]
        for name in ("mlp", "ridge"):
            m = p["probe"].get(name)
            cells += [" / ".join(f"{v:.3f}" for v in m["r2"]), f"{100 * m['rmse_m']:.1f} cm"] if m else ["-", "-"]
        unseen = p["safe_mlp"].get("unseen") or {}
        cells += [_ms(unseen.get("mlp", {}).get("roc_auc")), _ms(unseen.get("mahalanobis", {}).get("roc_auc"))]
        rows.append("| " + " | ".join(cells) + " |")
    first = c["points"][0]
    return [
        f"Made by `{c['command']}`: per point, `{c['data']}`, then the probe (layer {c['probe_layer']}, "
        f"{first['probe']['train']['episodes']} training episodes at the first point) and the SAFE MLP "
        f"(layer {c['safe_layer']}, {first['safe_data']} episodes) trained again with this directory's "
        "options. The scale multiplies the hidden states' noise σ (`src/sim/difficulty.rs`); the "
        "scene, outcome and action draws are the same at every point. Fewer episodes than the heads "
        "above, so compare a point with this table's frozen-level (1) row.",
        "",
        *rows,
    ]


def curve(directory, command, data, points):
    """Gathers the held-out metrics of the heads trained at each noise scale (`points`: pairs of
    scale and the directory holding that point's probe.json and safe_mlp.json) into
    DIR/noise_curve.json."""
    rows = []
    for scale, d in points:
        probe = json.loads((Path(d) / "probe.json").read_text())
        safe = json.loads((Path(d) / "safe_mlp.json").read_text())
        s = safe["metrics"]["summary"]
        rows.append({
            "hidden_noise_scale": scale,
            "probe": {k: probe["metrics"].get(k) for k in ("mlp", "ridge", "train", "held_out")},
            "safe_mlp": {split: s.get(split) for split in ("seen", "unseen")},
            "safe_data": safe["data"]["episodes"],
            "safe_failed": safe["data"]["failed"],
        })
    out = {
        "schema": 1,
        "command": command,
        "data": data,
        "probe_layer": probe["layer"],
        "safe_layer": safe["layer"],
        "points": rows,
    }
    path = Path(directory) / "noise_curve.json"
    path.write_text(json.dumps(out, indent=2) + "\n")
    return path


def write(directory):
    d = Path(directory)
    recipe = json.loads((d / "recipe.json").read_text()) if (d / "recipe.json").exists() else None
    out = [f"# Model card: `{d.name}`", ""]
    if recipe:
        out += [
            f"Profile `{recipe['profile']}` of vigil's simulator at its frozen difficulty "
            f"(`src/sim/difficulty.rs`); made by `{recipe['command']}` on {recipe['machine']}.",
            "",
            "Data:",
            "",
        ]
        out += [f"- `{c}`" for c in recipe["data"]]
        out += [""]
        # A head retrained alone after the directory was made (e.g. on another machine, whose
        # BLAS moves the last digits) says so, so the card never claims one run made everything.
        for r in recipe.get("retrained", []):
            out += [f"Retrained since: `{r['head']}` by `{r['command']}` on {r['machine']} ({r['why']}).", ""]
        for c in recipe.get("converted", []):
            out += [f"Converted since: `{c['heads']}` by `{c['command']}` on the episodes of `{c['data']}` ({c['why']}).", ""]
    manifests = {k: json.loads((d / f"{k}.json").read_text()) for k in KINDS if (d / f"{k}.json").exists()}
    if manifests:
        first = next(iter(manifests.values()))
        out += [f"Frames' `model_id` (hidden states): `{first['model_id']}`.", ""]
    if "probe" in manifests:
        out += ["## Probe (`probe.onnx`)", "", *_probe(manifests["probe"]), *_precision(manifests["probe"]), ""]
    for kind, head in (("safe_mlp", "mlp"), ("safe_lstm", "lstm")):
        if kind in manifests:
            out += [f"## SAFE {head.upper()} (`{kind}.onnx`)", "", *_safe(manifests[kind], head), *_precision(manifests[kind]), ""]
    if (d / "attention.toml").exists():
        a = tomllib.loads((d / "attention.toml").read_text())
        out += ["## Attention layer and head (`attention.toml`)", "", *_attention(a), ""]
    if (d / "noise_curve.json").exists():
        c = json.loads((d / "noise_curve.json").read_text())
        out += ["## Against the simulator's noise (`noise_curve.json`)", "", *_curve(c), ""]
    out += [
        "## Limits",
        "",
        "Simulated data only: these heads know the simulator's fixed random map from world to hidden",
        "state, not a real VLA's. Train on your own robot's logs before relying on them.",
        "",
    ]
    (d / "MODEL_CARD.md").write_text("\n".join(out))
    return d / "MODEL_CARD.md"
