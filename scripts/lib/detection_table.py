"""Markdown tables of a `vigil calibrate --report` file: each rule's clean rates (per step, per
episode) and held-out detection per group, every trigger alone at its threshold, the SAFE band,
and all of them together as the sidecar runs the file (`any`)."""
import json
import sys


def pct(i):
    if not i or i["n"] == 0:
        return "–"
    return "%.0f%% [%.0f–%.0f]" % (100 * i["rate"], 100 * i["low"], 100 * i["high"])


def table(path):
    r = json.load(open(path))
    rules = r["evaluation"]["rules"]
    names = [x["rule"] for x in rules]
    lines = [
        "| | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
        "| clean steps, mean per episode | " + " | ".join(
            "–" if x["clean_step_rate"] is None else "%.1f%%" % (100 * x["clean_step_rate"])
            for x in rules) + " |",
        "| clean episodes alarmed | " + " | ".join(pct(x["clean_episodes"]) for x in rules) + " |",
        "| ROC-AUC | " + " | ".join(
            "–" if x["roc_auc"] is None else "%.2f" % x["roc_auc"] for x in rules) + " |",
    ]
    groups = sorted({g for x in rules for g in x["groups"]} - {"clean"})
    for g in groups:
        lines.append("| %s (%d) | " % (g, rules[0]["groups"][g]["detected"]["n"]) + " | ".join(
            pct(x["groups"][g]["detected"]) for x in rules) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table(sys.argv[1]))
