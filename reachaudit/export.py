"""``reachaudit export``: an audit's flights as MCAP files that Foxglove and PlotJuggler
open beside the original log.

One file per audited flight, ``DIR/<flight>.mcap``, ROS 2 CDR with standard message
types, on the log's own clock (the ingest's first time stamp plus the flight's time), so
it lines up with the recorded log when both are opened:

* ``/recorded/state/<state>``, ``/recorded/control/<control>``: the flight as logged
  (``std_msgs/msg/Float64``);
* per supervisor ``<run>`` (``standard``, ``validated``), the counterfactual replay:
  ``/<run>/state/<state>``, ``/<run>/control/<control>`` (applied), ``/<run>/desired/
  <control>`` (what the flight's controller asked for), ``/<run>/W`` (the value the
  supervisor switched on: ``W``, or ``V`` under the paper's rule), ``/<run>/V_L`` (the
  critical level), ``/<run>/safe_control`` (``std_msgs/msg/Bool``: u* applied), and per
  disturbance channel ``/<run>/disturbance/<channel>`` (measured) with the bound
  ``/<run>/D_lo/<channel>``, ``/<run>/D_hi/<channel>``;
* ``/<run>/events``: each exit from K and collision as an ``rcl_interfaces/msg/Log``
  (level ERROR for a collision, WARN for an exit), its cause and detail in the text;
* ``/audit/summary``: the flight's sentence and verdicts as one ``std_msgs/msg/String``
  at the start (the ingest's first time stamp); an MCAP metadata record
  ``reachaudit.flight`` with the same.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from .compare import load_audit
from .core.errors import InputError
from .core.outputs import safe_name
from .core.runs import RESERVED
from .pipeline.logwriters import write_log
from .pipeline.messages import Message
from .replay.supervisors import SUPERVISORS

#: Levels of rcl_interfaces/msg/Log.
WARN, ERROR = 30, 40


def _series(topic: str, t_ns: np.ndarray, values: np.ndarray, kind: str = "Float64"
            ) -> list[Message]:  # fmt: skip
    """One message per finite sample of ``values`` at ``t_ns`` on ``topic``."""
    msgtype = f"std_msgs/msg/{kind}"
    cast = bool if kind == "Bool" else float
    keep = np.ones(len(values), bool) if kind == "Bool" else np.isfinite(values)
    return [Message(topic, msgtype, int(t), fields={"data": cast(v)})
            for t, v in zip(t_ns[keep], values[keep], strict=True)]  # fmt: skip


def _event(run: str, t0_ns: int, e: dict[str, Any]) -> Message:
    t_ns = t0_ns + round(float(e["t"]) * 1e9)
    text = (f"{e['kind']} at {float(e['t']):.2f} s, {float(e['depth']):.3g} deep: "
            f"{e['cause']}: {e['detail']}")  # fmt: skip
    return Message(
        f"/{run}/events", "rcl_interfaces/msg/Log", t_ns,
        fields={"stamp": {"sec": t_ns // 10**9, "nanosec": t_ns % 10**9},
                "level": ERROR if e["kind"] == "collision" else WARN,
                "name": f"reachaudit/{run}", "msg": text},
    )  # fmt: skip


def flight_messages(audit: Any, fid: str) -> tuple[list[Message], dict[str, str]]:
    """The messages of flight ``fid`` of the audit folder ``audit`` and the metadata."""
    system = audit.system
    flight, _ = audit.flight(fid)
    ingest = json.loads((audit.path / "ingest" / "ingest.json").read_text())
    report = next((f for f in ingest["flights"] if f["flight_id"] == fid), None)
    if report is None:
        raise InputError(f"{audit.path}: flight {fid} is not in ingest/ingest.json")
    t0 = int(report["start_ns"])
    rule = (
        json.loads((audit.path / "manifest.json").read_text())
        .get("settings", {})
        .get("rule", "sampled")
    )
    value = "W" if rule == "sampled" else "V"
    signals = pl.read_parquet(audit.path / "ingest" / fid / "signals.parquet")
    t_rec = t0 + np.round(signals["t"].to_numpy() * 1e9).astype(np.int64)
    out: list[Message] = []
    for name in (*system.state_names, *system.control_names):
        if name in signals.columns:
            group = "state" if name in system.state_names else "control"
            out += _series(f"/recorded/{group}/{name}", t_rec, signals[name].to_numpy())
    for run in SUPERVISORS:
        trace = flight.traces.get(run)
        if trace is None:
            continue
        t = t0 + np.round(trace["t"].to_numpy() * 1e9).astype(np.int64)
        for name in system.state_names:
            out += _series(f"/{run}/state/{name}", t, trace[name].to_numpy())
        for name in system.control_names:
            out += _series(f"/{run}/control/{name}", t, trace[name].to_numpy())
            if f"{name}_desired" in trace.columns:
                out += _series(f"/{run}/desired/{name}", t, trace[f"{name}_desired"].to_numpy())
        out += _series(f"/{run}/{value}", t, trace["V"].to_numpy())
        out += _series(f"/{run}/V_L", t, trace["V_L"].to_numpy())
        out += _series(f"/{run}/safe_control", t, trace["safe"].to_numpy(), "Bool")
        for c in system.channel_names:
            for col, topic in ((f"d_meas_{c}", "disturbance"), (f"D_lo_{c}", "D_lo"),
                               (f"D_hi_{c}", "D_hi")):  # fmt: skip
                if col in trace.columns:
                    out += _series(f"/{run}/{topic}/{c}", t, trace[col].to_numpy())
        out += [_event(run, t0, e) for e in flight.metrics.get(run, {}).get("events", [])]
    meta = {"flight_id": fid, "name": flight.name, "sentence": flight.sentence,
            "verdicts": json.dumps(flight.verdicts), "system": system.name,
            "audit": str(audit.path), "log": flight.log}  # fmt: skip
    out.append(Message("/audit/summary", "std_msgs/msg/String", t0,
                       fields={"data": json.dumps(meta)}))  # fmt: skip
    return out, meta


def run_export(folder: Path, out: Path) -> dict[str, Any]:
    """Write ``out/<flight>.mcap`` for every audited flight of the audit in ``folder``;
    what was written, per flight (path, topics, messages, verdicts)."""
    audit = load_audit(folder)
    if not audit.flights:
        raise InputError(f"{folder}: the audit replayed no flight; nothing to export")
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Any] = {}
    for fid in audit.flights:
        messages, meta = flight_messages(audit, fid)
        path = out / f"{safe_name(fid, reserved=RESERVED)}.mcap"
        write_log(messages, path, "mcap", {k: str(v) for k, v in meta.items()})
        written[fid] = {
            "mcap": str(path), "messages": len(messages),
            "topics": sorted({m.topic for m in messages}), "sentence": meta["sentence"],
            "verdicts": json.loads(meta["verdicts"]),
        }  # fmt: skip
    return written
