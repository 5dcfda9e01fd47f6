"""The sentences a reviewer reads first, one per flight and one per audit.

A flight's sentence says what the recorded flight did (stayed in K, or left it n times,
for how long and how deep, with the depth's unit) and what each supervisor would have
done with it. The audit's headline counts the same. summary.json, the HTML and PDF
reports, JUnit and ``--json`` carry these sentences word for word.

**The exit-code rule** (:data:`EXIT_RULE`): exit 1 when a recorded flight or a
supervised replay FAILs (either is a safety finding); the summary says which
(``recorded_unsafe``, ``supervised_unsafe``). Colours follow the verdicts: FAIL red, WARN
amber, PASS green, the recorded flight's verdict beside the supervisors'.
"""

from __future__ import annotations

from typing import Any

#: The supervisors, in the order the sentences name them.
SUPERVISOR_NAMES = {"standard": "the standard supervisor", "validated": "the validated supervisor"}
EXIT_RULE = (
    "Exit code 1 when a recorded flight or a supervised replay FAILs (summary.json's "
    "recorded_unsafe and supervised_unsafe say which); 2 when a log could not be read or "
    "a flight not replayed and nothing FAILed; 0 otherwise."
)


def _times(n: int) -> str:
    return "once" if n == 1 else "twice" if n == 2 else f"{n} times"


def depth_text(depth: float, unit: str) -> str:
    """A depth outside K with two significant digits and its unit (``0.19 m``); below
    a micro-unit, ``< 1e-06``."""
    if depth < 1e-6:
        return f"< 1e-06 {unit}".rstrip()
    return f"{depth:.2g} {unit}".rstrip()


def _exits(m: dict[str, Any], unit: str, duration: float | None) -> str:
    """``left K 16 times (12 s of 60 s outside, 0.19 m deep at most)``, or ``''``."""
    v = int(m.get("violations", 0))
    if not v:
        return ""
    of = f" of {duration:.0f} s" if duration else ""
    return (f"left K {_times(v)} ({m.get('time_outside_K', 0.0):.2g} s{of} outside, "
            f"{depth_text(float(m.get('worst_depth', 0.0)), unit)} deep at most)")  # fmt: skip


def recorded_phrase(
    m: dict[str, Any] | None, unit: str, duration: float | None, verdict: str = "FAIL"
) -> str:
    """What the flight as logged did, against K (``verdict``: its PASS, WARN or FAIL; a
    WARN's exits lie within what the evidence resolves)."""
    if m is None:
        return "the recorded flight could not be judged against K"
    if verdict == "WARN" and m.get("violations") and not m.get("collisions"):
        return (f"the recorded flight touched the edge of K {_times(int(m['violations']))} "
                f"(no deeper than {depth_text(float(m.get('worst_depth', 0.0)), unit)}, "
                "within what the evidence resolves)")  # fmt: skip
    exits = _exits(m, unit, duration)
    parts = [exits] if exits else []
    c = int(m.get("collisions", 0))
    if c:
        parts.append(f"collided {_times(c)}")
    return "the recorded flight " + (" and ".join(parts) if parts else "stayed in K")


def supervisor_phrase(kind: str, m: dict[str, Any], verdict: str, unit: str) -> str:
    """What one supervisor would have done with the flight (``verdict`` its PASS, WARN or
    FAIL)."""
    who = SUPERVISOR_NAMES.get(kind, kind)
    v, c = int(m.get("violations", 0)), int(m.get("collisions", 0))
    if verdict == "FAIL" or c:
        exits = _exits(m, unit, None)
        parts = ([exits] if exits else []) + ([f"collided {_times(c)}"] if c else [])
        return f"{who} would also have " + " and ".join(parts)
    text = f"{who} would have kept it in K"
    if v:
        text = (f"{who} would have kept it within the evidence's resolution of K (exits no "
                f"deeper than {depth_text(float(m.get('worst_depth', 0.0)), unit)})")  # fmt: skip
    notes = []
    k = int(m.get("contractions", 0))
    if k:
        notes.append(f"contracting {_times(k)}")
    share = float(m.get("safe_control_fraction", 0.0))
    if share > 0.5:
        notes.append(f"on its safe control {share:.0%} of the time")
    return text + (", " + " and ".join(notes) if notes else "")


def flight_sentence(
    metrics: dict[str, dict[str, Any]],
    verdicts: dict[str, str],
    unit: str,
    duration: float | None,
) -> str:
    """One sentence: the recorded flight, then each supervisor that replayed it."""
    parts = [recorded_phrase(metrics.get("recorded"), unit, duration,
                             verdicts.get("recorded", "FAIL"))]  # fmt: skip
    parts += [supervisor_phrase(k, metrics[k], verdicts.get(k, "PASS"), unit)
              for k in SUPERVISOR_NAMES if k in metrics]  # fmt: skip
    text = "; ".join(parts)
    return text[0].upper() + text[1:] + "."


def _count(n: int, total: int, noun: str = "") -> str:
    """``all 3 flights``, ``1 of 3 flights``, ``the flight`` (``noun`` singular)."""
    plural = f"{noun}s" if noun and total != 1 else noun
    if total == 1:
        return f"the {noun}".strip() if n == 1 else f"0 of 1 {noun}".strip()
    every = "both" if total == 2 else f"all {total}"
    return (f"{every} {plural}" if n == total else f"{n} of {total} {plural}").strip()


def audit_headline(
    recorded: list[str],
    supervised: dict[str, list[str]],
    audited: int,
    total: int,
    not_audited: list[str],
) -> str:
    """The audit's first line, from the recorded flights' verdicts (every flight judged
    against K), each supervisor's verdicts over the replayed flights, how many flights
    were replayed of how many read, and why the others were not."""
    if audited == 0:
        return "No flight audited: " + ("; ".join(not_audited) or "no log was given")
    failed = sum(v == "FAIL" for v in recorded)
    judged = sum(v in ("PASS", "WARN", "FAIL") for v in recorded)
    if failed:
        head = f"As recorded, {_count(failed, judged, 'flight')} left K"
    else:
        head = f"As recorded, {_count(judged, judged, 'flight')} stayed in K"
    parts = [head]
    for kind, verdicts in supervised.items():
        who = SUPERVISOR_NAMES.get(kind, kind)
        bad = sum(v == "FAIL" for v in verdicts)
        warn = sum(v == "WARN" for v in verdicts)
        n = len(verdicts)
        kept = _count(n - bad, n, "flight") if n > 1 else ("it" if not bad else "none")
        text = (f"{who} would have kept {kept} in K"
                + ((" (with a warning)" if n == 1 else f" ({warn} with a warning)") if warn
                   else "")
                + (f"; {bad} would still have left K or collided" if bad else ""))  # fmt: skip
        parts.append(text)
    line = ". ".join(p[0].upper() + p[1:] for p in parts) + "."
    if not_audited:
        line += f" {len(not_audited)} of {total} flight(s) not replayed: see below."
    return line


def calibration_line(report: dict[str, Any]) -> str:
    """One line of a batch's calibration (its report): per channel the held-out coverage
    at the table's multiplier with its interval, and the whole-flight probability."""
    doc = report.get("conformal")
    if doc is None:
        return "no later flight to calibrate it on"
    J, parts = len(doc["flights"]), []
    for channel, c in doc["channels"].items():
        mult = report["multipliers"][channel]
        cov = c["held_out"] if report["bound"] == "per-sample" else c["at_m"]
        cal = "" if c["multiplier"] is None else f" (calibrated per sample: {c['multiplier']:.3g})"
        held = ("no held-out coverage (one more later flight needed)" if cov is None else
                f"{cov['fraction']:.1%} of samples inside [{cov['low']:.1%}, {cov['high']:.1%}]"
                f" over {cov['effective_samples']:.0f} effective samples"
                + (" (each later flight judged by the others' multiplier)"
                   if report["bound"] == "per-sample" else ""))  # fmt: skip
        parts.append(f"{channel}: m = {mult:.3g}{cal}, {held}")
    if report["bound"] == "whole-flight":
        whole = f"a new flight stays inside throughout with probability >= {doc['coverage']:g}"
    else:
        m = doc["m"]
        k = sum(v <= m for v in doc["whole_flight_scores"])
        whole = f"{k} of {J} stayed inside mu +/- {m:g} sigma throughout"
    later = f"{J} later flight{'s' * (J != 1)}"
    return f"{'; '.join(parts)}; {whole} ({later}, bound {report['bound']})"
