"""A fleet's vigil logs as Parquet tables, for analysis on an existing engine (DuckDB, Spark,
DataFusion) rather than by vigil (docs/OFFLINE.md).

    python -m vigil_tools.fleet LOG... --out DIR

writes, under DIR, one Parquet file per table, each with one row group per log file (files are
read one at a time, so memory is one log's worth of the exported channels, not the fleet's):

- ``results.parquet`` — every ``monitor`` result (one row per attempt and source);
- ``decisions.parquet`` — every router ``decision``;
- ``commands.parquet`` — every ``command`` header (the chunk itself stays in the log);
- ``episodes.parquet`` — every ``episode`` start and end, with the outcome;
- ``pooled.parquet`` — per-step per-role hidden-state means (``hidden_pooled`` channels), one row
  per (attempt, layer, role), the mean as a list of float32.

Columns are the contract's header fields, flattened: the common block's fields under their own
names (``episode``, ``step``, ``attempt``, ``source``, ``t_capture_ns``, ``t_publish_ns``,
``model_id``), fixed arrays as list columns, and every code field also as its name
(``source_name``, ``phase_name``, ``decision_name``, ``outcome_name``, …). Each row names its
``log`` (the file) and its ``robot`` (from the run record), so a fleet's files join on
(robot, log, episode, step, attempt).

    import duckdb
    duckdb.sql("SELECT outcome_name, count(*) FROM 'out/episodes.parquet' "
               "WHERE event_name = 'end' GROUP BY ALL")
"""

import argparse
import os
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

import vigil_ipc as ipc
from vigil_tools.log import load

#: Code fields and the contract enum that names them.
CODES = {
    "source": ipc.Source,
    "phase": ipc.Phase,
    "decision": ipc.Decision,
    "would_have": ipc.Decision,
    "verdict": ipc.Verdict,
    "stage": ipc.Stage,
    "event": ipc.EpisodeEvent,
    "outcome": ipc.Outcome,
    "judged_by": ipc.Judge,
}

TABLES = ("results", "decisions", "commands", "episodes", "pooled")


def _name(enum, v):
    try:
        return enum(int(v)).name.lower()
    except ValueError:
        return None


def _columns(headers: np.ndarray, prefix="") -> dict:
    """A structured array's fields as Arrow-ready columns (nested structs flattened)."""
    out = {}
    for name in headers.dtype.names:
        col = headers[name]
        key = name if name == "common" or not prefix else f"{prefix}{name}"
        if col.dtype.names:  # a nested struct
            sub = "" if name == "common" else f"{key}_"
            if col.ndim > 1:  # an array of structs (a decision's stage trail): kept whole
                out[key] = [
                    [{f: np.asarray(s[f]).tolist() for f in col.dtype.names} for s in row]
                    for row in col
                ]
                continue
            out.update(_columns(col, sub))
        elif col.ndim > 1:
            out[key] = [row.tolist() for row in col]
        else:
            out[key] = col
            if name in CODES:
                out[f"{key}_name"] = [_name(CODES[name], v) for v in col]
    return out


def _table(columns: dict, log: str, robot: str) -> pa.Table:
    n = len(next(iter(columns.values()))) if columns else 0
    data = {"robot": [robot] * n, "log": [log] * n}
    for k, v in columns.items():
        data[k] = pa.array(v) if not isinstance(v, np.ndarray) else v
    return pa.table(data)


def _pooled(channel, log, robot) -> pa.Table:
    headers = channel.headers
    rows = {k: [] for k in ("episode", "step", "attempt", "source", "layer", "t_capture_ns",
                            "role", "count", "mean")}
    for h, m in zip(headers, channel.messages):
        c = h["common"]
        for r in m.roles:
            rows["episode"].append(int(c["episode"]))
            rows["step"].append(int(c["step"]))
            rows["attempt"].append(int(c["attempt"]))
            rows["source"].append(int(c["source"]))
            rows["layer"].append(int(h["layer"]))
            rows["t_capture_ns"].append(int(c["t_capture_ns"]))
            rows["role"].append(r.role)
            rows["count"].append(int(r.count))
            rows["mean"].append(np.frombuffer(r.mean.data, dtype="<f4"))
    rows["mean"] = pa.array(rows["mean"], type=pa.list_(pa.float32()))
    rows["source_name"] = [_name(ipc.Source, v) for v in rows["source"]]
    return _table(rows, log, robot)


def _of(log, suffix):
    return [c for t, c in sorted(log.channels.items())
            if t.endswith(suffix) and c.metadata.get("vigil.kind") == "frame"]


def export(paths, out_dir):
    """Writes the tables for `paths` under `out_dir`; rows per table."""
    os.makedirs(out_dir, exist_ok=True)
    writers, counts = {}, {t: 0 for t in TABLES}

    def put(name, table):
        if table.num_rows == 0:
            return
        w = writers.get(name)
        if w is None:
            w = writers[name] = pq.ParquetWriter(os.path.join(out_dir, f"{name}.parquet"),
                                                 table.schema)
        elif table.schema != w.schema:
            table = table.cast(w.schema)
        w.write_table(table)
        counts[name] += table.num_rows

    try:
        for path in paths:
            log = load(path)
            robot = log.run.get("robot", "")
            name = os.path.basename(str(path))
            for table, suffix in (("results", "/monitor"), ("decisions", "/decision"),
                                  ("commands", "/command"), ("episodes", "/episode")):
                for c in _of(log, suffix):
                    put(table, _table(_columns(c.headers), name, robot))
            for t, c in sorted(log.channels.items()):
                if "/hidden_pooled/" in t:
                    put("pooled", _pooled(c, name, robot))
    finally:
        for w in writers.values():
            w.close()
    return counts


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m vigil_tools.fleet", description=__doc__.split("\n\n")[0])
    p.add_argument("logs", nargs="+", help="vigil logs (MCAP), one or many robots'")
    p.add_argument("--out", required=True, help="directory for the Parquet tables")
    a = p.parse_args(argv)
    for path in a.logs:
        if not os.path.isfile(path):
            print(f"{path}: no such file", file=sys.stderr)
            return 2
    counts = export(a.logs, a.out)
    print(" ".join(f"{k}={v}" for k, v in counts.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
