"""What the report panels show: display decimation that keeps every extremum and event,
the u* stretches, and a flight's panels built from its traces."""

from __future__ import annotations

import itertools
import json
from types import SimpleNamespace

import numpy as np
import polars as pl
import pytest

from reachaudit.reports.interactive import script_json
from reachaudit.reports.panels import decimate, flight_panels, intervals
from reachaudit.systems import load_system

QUAD = load_system("quadrotor")


def test_decimation_keeps_every_bucket_s_extrema_and_a_one_tick_exit() -> None:
    """100 000 samples to about 1500: the one-sample spike (an exit one tick long) and,
    per bucket, the least and greatest value of each column are kept, checked bucket by
    bucket against a plain loop over the raw samples."""
    rng = np.random.default_rng(3)
    n = 100_000
    t = np.linspace(0.0, 600.0, n)
    a = np.sin(t) + 0.05 * rng.standard_normal(n)
    b = np.cos(3 * t)
    a[54_321] = -5.0  # one tick deep outside
    b[:10] = np.nan
    forced = np.array([7, 99_998])
    idx = decimate([a, b], most=1500, keep=forced)
    assert np.all(np.diff(idx) > 0) and idx[0] == 0 and idx[-1] == n - 1
    assert 54_321 in idx and set(forced) <= set(idx)
    assert len(idx) < 0.06 * n
    edges = np.linspace(0, n, 1500 // 2 + 1).astype(int)
    kept = np.zeros(n, dtype=bool)
    kept[idx] = True
    for lo, hi in itertools.pairwise(edges):
        for y in (a, b):
            part = y[lo:hi]
            if np.isnan(part).all():
                continue
            shown = part[kept[lo:hi]]
            assert np.nanmax(shown) == np.nanmax(part) and np.nanmin(shown) == np.nanmin(part)


def test_a_short_trace_is_not_decimated() -> None:
    assert np.array_equal(decimate([np.arange(10.0)], most=10), np.arange(10))


def test_u_star_stretches_run_to_the_next_sample() -> None:
    t = np.arange(8) * 0.5
    mask = np.array([0, 1, 1, 0, 0, 1, 0, 1], dtype=bool)
    assert intervals(t, mask) == [(0.5, 1.5), (2.5, 3.0), (3.5, 3.5)]
    assert intervals(t, np.zeros(8, dtype=bool)) == []


def _trace(n: int, rng: np.random.Generator) -> pl.DataFrame:
    t = np.arange(n) * 0.02
    safe = (np.sin(t / 3.0) > 0.9).astype(bool)
    raised = np.zeros(n, dtype=bool)
    raised[[1234, min(17_000, n - 1)]] = True
    return pl.DataFrame(
        {
            "t": t,
            "z": 1.5 + np.sin(t / 5.0) + 0.01 * rng.standard_normal(n),
            "vz": np.cos(t / 5.0) / 5.0,
            "w": np.full(n, 430.0),
            "u": 400 + 20 * np.sin(t),
            "ref": 1.5 + np.sin(t / 5.0),
            "safe": safe,
            "V": np.sin(t / 7.0),
            "V_L": np.zeros(n),
            "margin": np.zeros(n),
            "raised": raised,
            "predicted": np.zeros(n),
            "u_desired": 400 + 25 * np.sin(t),
            "d_meas_accel": 0.1 * rng.standard_normal(n),
            "D_lo_accel": np.full(n, -0.5),
            "D_hi_accel": np.full(n, 0.5),
            "d_meas_rotor": np.zeros(n),
            "D_lo_rotor": np.zeros(n),
            "D_hi_rotor": np.zeros(n),
        }
    )


def test_a_long_flight_s_panels_keep_its_events_contractions_and_u_star() -> None:
    """A 20 000-tick re-run with a one-tick dip outside K: the panels hold far fewer
    samples, yet the dip, both contractions and every u* stretch of the full trace."""
    rng = np.random.default_rng(0)
    n = 20_000
    trace = _trace(n, rng)
    trace = trace.with_columns(
        pl.when(pl.int_range(n) == 9_876).then(0.1).otherwise(pl.col("z")).alias("z")
    )
    exit_t = float(trace["t"][9_876])
    event = {
        "kind": "exit",
        "t": exit_t,
        "depth": 0.4,
        "cause": "disturbance_outside_D",
        "detail": "d left D(x)",
        "duration": 0.02,
    }
    flight = SimpleNamespace(
        flight_id="f1",
        name="f1",
        omega=0,
        verdicts={"validated": "FAIL"},
        traces={
            "validated": trace,
            "standard": trace.drop([c for c in trace.columns if c.startswith("d_meas")]),
        },
        metrics={"validated": {"events": [event]}, "standard": {"events": []}},
    )
    panels = flight_panels(QUAD, flight, None, most=1500)
    run = panels.runs["validated"]
    assert run.data.height < n / 2
    assert float(run.data["z"].min()) == pytest.approx(0.1)
    (e,) = run.events
    assert e["value"] == pytest.approx(0.1) and e["cause"] == "disturbance_outside_D"
    assert list(run.raised) == [trace["t"][1234], trace["t"][17_000]]
    assert run.safe == intervals(trace["t"].to_numpy(), trace["safe"].to_numpy())
    on = set(np.flatnonzero(np.diff(trace["safe"].to_numpy().astype(int))))
    shown = set(np.round(run.data["t"].to_numpy().astype(float) / 0.02).astype(int))
    assert all(k in shown and k + 1 in shown for k in on)  # each switch is drawn
    assert {"d_meas_accel", "D_lo_accel"} <= set(run.data.columns)
    assert "d_meas_accel" not in panels.runs["standard"].data.columns
    assert panels.K is not None and panels.K[0] == pytest.approx(0.5, abs=0.01)


def test_figure_json_cannot_close_its_script_element() -> None:
    hostile = {"name": "</script><script>alert(1)</script>&"}
    text = script_json(hostile)
    assert "<" not in text and ">" not in text and "&" not in text
    assert json.loads(text) == hostile


def test_the_figures_pass_bokeh_s_own_checks() -> None:
    """The report skips Bokeh's document check for speed; here it runs, on a flight's
    figure and the overview's kinds of glyph, and finds nothing."""
    from bokeh.core.validation import check_integrity

    from reachaudit.reports.flight_view import flight_figure

    rng = np.random.default_rng(0)
    trace = _trace(3000, rng)
    flight = SimpleNamespace(
        flight_id="f1",
        name="f1",
        omega=0,
        verdicts={},
        traces={
            "validated": trace,
            "standard": trace,
            "recorded": trace.select(["t", "z", "vz", "ref"]),
        },
        metrics={
            "validated": {
                "events": [
                    {
                        "kind": "collision",
                        "t": 3.0,
                        "depth": 0.1,
                        "cause": "other",
                        "detail": "",
                        "duration": 0.1,
                    }
                ]
            }
        },
    )
    layout = flight_figure(flight_panels(QUAD, flight, None))
    issues = check_integrity(list(layout.references()))
    assert issues.error == [] and issues.warning == []
