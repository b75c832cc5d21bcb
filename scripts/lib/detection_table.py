"""Markdown table of a `vigil calibrate --report` file: each monitor alone at α, and all of
them combined at the shipped thresholds (each at α/k)."""
import json
import sys


def pct(i):
    return "%.0f%% [%.0f–%.0f]" % (100 * i["rate"], 100 * i["low"], 100 * i["high"])


def table(path):
    r = json.load(open(path))
    alone = {g["group"]: g["rate"] for g in r["each_monitor_alone"]["evaluation"]}
    lines = [
        "| group | episodes | probe alone | attention alone | SAFE alone | combined (shipped) |",
        "|---|---|---|---|---|---|",
    ]
    for g in r["evaluation"]:
        a, c = alone[g["group"]], g["rate"]
        lines.append("| %s | %d | %s | %s | %s | %s |" % (
            g["group"], c["episodes"], pct(a["probe"]), pct(a["attention"]), pct(a["safe"]), pct(c["any"])))
    return "\n".join(lines)


if __name__ == "__main__":
    print(table(sys.argv[1]))
