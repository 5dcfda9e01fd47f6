"""Supervisors (paper eqs. 4, 10-11) and the counterfactual replay of recorded flights."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from reachaudit.cli import app
from reachaudit.kernels.grid import Grid
from reachaudit.kernels.safeset import SafeSet
from reachaudit.kernels.sampled import SampledSettings
from reachaudit.kernels.solver import SolverSettings, solve
from reachaudit.pipeline.ingest import ingest_logs
from reachaudit.pipeline.profiles import load_profile
from reachaudit.replay.campaign import simulate_campaign
from reachaudit.replay.counterfactual import Plant, RecordedFlight, replay_flight, truth_plant
from reachaudit.replay.supervisors import (
    DisturbanceBound,
    Measurement,
    Supervisor,
    reliability_margin,
    standard_rule,
    validated_rule,
)
from reachaudit.systems import load_system

QUAD = load_system("quadrotor")


# ---- the reliability margin and the two rules, by hand ----


@pytest.mark.parametrize(
    ("d", "want"),
    [
        ([0.0], 1.0),  # the centre
        ([2.0], 0.0),  # on the edge
        ([-2.0], 0.0),
        ([1.0], 0.5),  # halfway to the edge
        ([3.0], -0.5),  # 1 outside, over the half-width 2
        ([-4.0], -1.0),
    ],
)
def test_margin_in_a_symmetric_box(d: list[float], want: float) -> None:
    assert reliability_margin(np.array(d), np.array([-2.0]), np.array([2.0])) == pytest.approx(want)


def test_margin_in_boxes_of_several_channels() -> None:
    lo, hi = np.array([-1.0, 0.0]), np.array([3.0, 10.0])  # half-widths 2 and 5
    # each channel in units of its own half-width; the nearest face decides
    assert reliability_margin(np.array([1.0, 5.0]), lo, hi) == pytest.approx(1.0)
    assert reliability_margin(np.array([2.5, 5.0]), lo, hi) == pytest.approx(0.5 / 2.0)
    assert reliability_margin(np.array([1.0, 9.0]), lo, hi) == pytest.approx(1.0 / 5.0)
    # outside: the Euclidean distance to the box in those units (3/2 and 4/5 outside)
    assert reliability_margin(np.array([6.0, 14.0]), lo, hi) == pytest.approx(-np.hypot(1.5, 0.8))
    # a channel known exactly (zero width) is left out without a tolerance ...
    zero_lo, zero_hi = np.array([0.0, 0.0]), np.array([0.0, 10.0])
    assert reliability_margin(np.array([0.0, 7.0]), zero_lo, zero_hi) == pytest.approx(3.0 / 5.0)
    assert reliability_margin(np.array([5.0]), np.array([0.0]), np.array([0.0])) == np.inf
    # ... and judged against its tolerance with one: 0.5 of 2 inside, 3 is 1/2 outside
    tol = np.array([2.0, 0.0])
    assert reliability_margin(np.array([0.5, 5.0]), zero_lo, zero_hi, tol) == pytest.approx(0.75)
    assert reliability_margin(np.array([3.0, 5.0]), zero_lo, zero_hi, tol) == pytest.approx(-0.5)
    # a tolerance widens a channel with width as well: [0, 10] by 5 is [-5, 15]
    wide = np.array([2.0, 5.0])
    assert reliability_margin(np.array([0.0, 13.0]), zero_lo, zero_hi, wide) == pytest.approx(0.2)


def test_standard_rule_of_the_paper() -> None:
    assert not standard_rule(0.3) and standard_rule(0.0) and standard_rule(-0.1)
    assert standard_rule(0.04, threshold=0.05)


def test_validated_rule_raises_and_never_lowers_the_critical_level() -> None:
    # a trusted model (margin above lambda_L) leaves V_L alone
    assert validated_rule(0.5, 0.0, 0.8, 0.1) == (False, 0.0)
    # at or below lambda_L, V_L jumps to V: the set contracts to the current level
    assert validated_rule(0.5, 0.0, 0.1, 0.1) == (True, 0.5)
    assert validated_rule(0.5, 0.0, -2.0, 0.1) == (True, 0.5)
    # later, from a lower V, it stays where it was
    assert validated_rule(0.3, 0.5, 0.05, 0.1) == (True, 0.5)
    # and moving up again through the contracted set frees the task's control
    assert validated_rule(0.7, 0.5, 0.9, 0.1) == (False, 0.5)


# ---- a supervisor on a real safe set ----


@pytest.fixture(scope="module")
def quad_kernel(tmp_path_factory) -> SafeSet:
    """The quadrotor's kernel at the prior D0 on a 41^3 grid (ENO2, a few seconds) with
    its sampled-data kernel for the 30 Hz command."""
    sol = solve(
        QUAD, Grid.for_system(QUAD, (41, 41, 41)), settings=SolverSettings.with_accuracy("fast")
    )
    assert sol.converged
    safe = SafeSet.from_solution(QUAD, sol, sampled=SampledSettings.for_system(QUAD))
    path = safe.save(tmp_path_factory.mktemp("kernel") / "omega0.npz")
    return SafeSet.load(path)


@pytest.mark.parametrize("rule", ["sampled", "paper"])
def test_supervisor_overrides_at_the_boundary_with_the_braking_control(
    quad_kernel: SafeSet, rule: str
) -> None:
    sup = Supervisor("standard", QUAD, quad_kernel, DisturbanceBound(QUAD), rule)
    desired = np.array([420.0])
    inside = sup.decide(np.array([1.5, 0.0, 420.0]), desired)
    assert not inside.safe and inside.u[0] == 420.0 and inside.V > 0
    # falling fast towards the floor with little thrust: outside the kernel, full thrust
    falling = sup.decide(np.array([0.9, -3.5, 300.0]), desired)
    assert falling.safe and falling.V <= 0 and falling.u[0] == QUAD.u_max[0]
    # climbing fast towards the ceiling: least thrust
    climbing = sup.decide(np.array([2.4, 3.5, 540.0]), desired)
    assert climbing.safe and climbing.u[0] == QUAD.u_min[0]


def test_validated_supervisor_contracts_on_a_bad_measurement(quad_kernel: SafeSet) -> None:
    sup = Supervisor("validated", QUAD, quad_kernel, DisturbanceBound(QUAD))
    x, desired = np.array([1.5, 0.0, 420.0]), np.array([420.0])
    lo, hi = QUAD.d_prior_lo, QUAD.d_prior_hi
    ok = sup.decide(x, desired, Measurement(np.array([0.0, 0.0]), lo, hi))
    assert not ok.safe and ok.V_L == 0.0 and ok.margin == pytest.approx(1.0)
    # margin 0.05 <= lambda_L = 0.1: the level rises to W here (less the off-grid defect
    # of one period), so only controls that keep W above it over the next period pass
    bad = sup.decide(x, desired, Measurement(np.array([1.9, 0.0]), lo, hi))
    defect = quad_kernel.meta["sampled"]["defect"]
    assert bad.raised and pytest.approx(bad.V - defect) == bad.V_L and bad.predicted >= bad.V_L
    assert 0 < defect < 0.01
    # nothing measured yet (NaN): nothing to validate
    fresh = Supervisor("validated", QUAD, quad_kernel, DisturbanceBound(QUAD))
    d = fresh.decide(x, desired, Measurement(np.full(2, np.nan), lo, hi))
    assert not d.raised and not d.safe and np.isnan(d.margin)
    sup.reset()
    assert sup.V_L == 0.0


# ---- counterfactual replays of simulated flights ----


@pytest.fixture(scope="module")
def flights(tmp_path_factory) -> tuple[Path, list[RecordedFlight]]:
    """Three 20 s quadrotor flights with ground effect and drag (inside D0 = +/-2)."""
    root = tmp_path_factory.mktemp("flights")
    simulate_campaign(QUAD, root / "logs", flights=3, duration=20.0, seed=11,
                      effects={"ground_effect": 0.4, "linear_drag": 0.3})  # fmt: skip
    logs = sorted((root / "logs").glob("*.mcap"))
    result = ingest_logs(logs, QUAD, load_profile("quadrotor"), root / "ingest")
    return root, [RecordedFlight.load(QUAD, f.folder, str(f.log)) for f in result.flights]


def test_truth_replay_without_supervisor_reproduces_the_flight(flights) -> None:
    root, recorded = flights
    for flight in recorded:
        plant = truth_plant(root / "logs" / "truth.json", flight.flight_id)
        r = replay_flight(QUAD, flight, plant, None)
        z = np.interp(flight.t, r.trace["t"].to_numpy(), r.trace["z"].to_numpy())
        rms = float(np.sqrt(np.mean((z - flight.x[:, 0]) ** 2)))
        # the log's pose noise is 1 mm: the replay is the flight, up to the sensors
        assert rms < 0.003, rms
        assert np.ptp(flight.x[:, 0]) > 1.0  # against motion of metres


def test_supervised_replay_stays_in_K_when_D0_covers_the_disturbance(flights, quad_kernel) -> None:
    """The recorded flights dive below K on purpose; under either supervisor, with the
    true plant's disturbance inside D0, the counterfactual flights never leave K."""
    root, recorded = flights
    for flight in recorded:
        plant = truth_plant(root / "logs" / "truth.json", flight.flight_id)
        for kind in ("standard", "validated"):
            sup = Supervisor(kind, QUAD, quad_kernel, DisturbanceBound(QUAD))
            r = replay_flight(QUAD, flight, plant, sup)
            m = r.metrics
            assert m["violations"] == 0 and m["collisions"] == 0, (flight.flight_id, kind, m)
            assert 0 < m["safe_control_fraction"] < 0.2 and m["switches"] > 0
        assert QUAD.l_batch(flight.x).min() < 0  # the recorded flight did leave K


def test_the_trace_keeps_what_the_supervisor_was_given(flights, quad_kernel) -> None:
    """Per tick: the desired control (the applied one wherever the supervisor let it
    act, not where u* took over), the causal disturbance estimate (NaN only until its
    window fills) and the bound it was judged against, which D0 is here."""
    root, recorded = flights
    flight = recorded[0]
    plant = truth_plant(root / "logs" / "truth.json", flight.flight_id)
    sup = Supervisor("validated", QUAD, quad_kernel, DisturbanceBound(QUAD))
    tr = replay_flight(QUAD, flight, plant, sup).trace
    safe, u, want = tr["safe"].to_numpy(), tr["u"].to_numpy(), tr["u_desired"].to_numpy()
    assert np.array_equal(u[~safe], want[~safe])
    assert np.any(u[safe] != want[safe])
    d = tr["d_meas_accel"].to_numpy()
    first = int(np.argmax(np.isfinite(d)))
    assert 0 < first < 20 and np.all(np.isfinite(d[first:]))
    assert np.allclose(tr["D_lo_accel"], QUAD.d_prior_lo[0])
    assert np.allclose(tr["D_hi_accel"], QUAD.d_prior_hi[0])


def test_recorded_plant_replays_the_logged_residual(flights) -> None:
    """Commands replayed on nominal + recorded residual follow the log closely."""
    _, recorded = flights
    flight = recorded[0]
    r = replay_flight(QUAD, flight, Plant("recorded"), None, desired="controller")
    z = np.interp(flight.t, r.trace["t"].to_numpy(), r.trace["z"].to_numpy())
    assert float(np.sqrt(np.mean((z - flight.x[:, 0]) ** 2))) < 0.05


def test_replay_cli_writes_metrics_and_traces(flights, quad_kernel, tmp_path: Path) -> None:
    root, _ = flights
    kernel = tmp_path / "omega0.npz"
    quad_kernel.save(kernel)
    logs = [str(p) for p in sorted((root / "logs").glob("*.mcap"))[:1]]
    res = CliRunner().invoke(app, ["replay", *logs, "--safe-set", str(kernel), "--plant", "truth",
                                   "--out", str(tmp_path / "r"), "--json"])  # fmt: skip
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "r" / "replay.json").read_text())
    (fid,) = doc["flights"]
    per = doc["flights"][fid]
    assert set(per) == {"recorded", "standard", "validated"}
    assert per["recorded"]["violations"] > 0 and per["standard"]["plant"] == "truth"
    keys = {"violations", "time_outside_K", "worst_depth", "collisions", "min_V",
            "safe_control_fraction", "switches", "contractions", "final_V_L", "tracking_cost",
            "plant"}  # fmt: skip
    assert keys <= set(per["standard"])
    trace = pl.read_parquet(tmp_path / "r" / fid / "validated.parquet")
    assert {"t", "z", "vz", "w", "u", "safe", "V", "V_L", "margin"} <= set(trace.columns)
    assert per["standard"]["events"] == [] and per["recorded"]["events"]
    assert {e["cause"] for e in per["recorded"]["events"]} == {"as_flown"}
    # the learned plant without a model is the recorded residual; its mean alone needs one
    default = CliRunner().invoke(app, ["replay", *logs, "--safe-set", str(kernel), "--out",
                                       str(tmp_path / "x")])  # fmt: skip
    assert default.exit_code == 0, default.output
    assert json.loads((tmp_path / "x" / "replay.json").read_text())["plant"] == "recorded"
    bad = CliRunner().invoke(app, ["replay", *logs, "--safe-set", str(kernel), "--plant",
                                   "learned-mean", "--out", str(tmp_path / "y")])  # fmt: skip
    assert bad.exit_code == 2 and "--plant-model" in bad.output
    paper = CliRunner().invoke(app, ["replay", *logs, "--safe-set", str(kernel), "--threshold",
                                     "0.02", "--out", str(tmp_path / "z")])  # fmt: skip
    assert paper.exit_code == 2 and "--rule paper" in paper.output


def test_replay_with_adaptive_validation_records_its_rate_and_bound(
    flights, quad_kernel, tmp_path: Path
) -> None:
    """``--validation adaptive``: replay.json says so in its settings, the validated
    replay reports its measurements, its rate outside the adapted box within the bound,
    and its trace the scale; the standard replay has no such block."""
    root, _ = flights
    kernel = tmp_path / "omega0.npz"
    quad_kernel.save(kernel)
    logs = [str(p) for p in sorted((root / "logs").glob("*.mcap"))[:1]]
    res = CliRunner().invoke(app, ["replay", *logs, "--safe-set", str(kernel), "--plant", "truth",
                                   "--validation", "adaptive", "--alpha", "0.1",
                                   "--out", str(tmp_path / "r")])  # fmt: skip
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "r" / "replay.json").read_text())
    assert doc["settings"]["validation"] == "adaptive"
    assert doc["settings"]["adaptation"] == {"alpha": 0.1, "eta": 0.05}
    (per,) = doc["flights"].values()
    adaptive = per["validated"]["adaptive"]
    assert adaptive["measurements"] > 100 and adaptive["outside_rate"] <= adaptive["rate_bound"]
    assert "adaptive" not in per["standard"]
    (fid,) = doc["flights"]
    trace = pl.read_parquet(tmp_path / "r" / fid / "validated.parquet")
    assert trace["scale"].drop_nans().len() > 100


def test_a_biased_flight_replayed_on_its_true_plant_stays_in_K(tmp_path: Path) -> None:
    """``simulate --effect bias=-1.6 --no-noise`` (80% of D0), the prior kernel, ``replay
    --plant truth``: neither supervisor leaves K at the logged 30 Hz; the paper's
    continuous-time rule on the same flight does (exit code 1, its exits named late). The
    safe-set file has no sampled-data kernel, so replay computes it from the bound."""
    runner = CliRunner()
    logs = tmp_path / "logs"
    args = ["simulate", "--flights", "1", "--duration", "30", "--effect", "bias=-1.6",
            "--no-noise", "--seed", "5", "--out", str(logs)]  # fmt: skip
    assert runner.invoke(app, args).exit_code == 0
    kernel = tmp_path / "omega0.npz"  # without its sampled-data kernel: replay computes it
    res = runner.invoke(app, ["kernel", "--accuracy", "fast", "--period", "0", "--out",
                              str(kernel)])  # fmt: skip
    assert res.exit_code == 0, res.output
    log = str(next(logs.glob("*.mcap")))
    replay = ["replay", log, "--safe-set", str(kernel), "--plant", "truth", "--out"]
    res = runner.invoke(app, [*replay, str(tmp_path / "r")])
    assert res.exit_code == 0, res.output
    (per,) = json.loads((tmp_path / "r" / "replay.json").read_text())["flights"].values()
    for kind in ("standard", "validated"):
        assert per[kind]["violations"] == 0 and per[kind]["collisions"] == 0
        assert per[kind]["plant"] == "truth"
    assert per["recorded"]["violations"] > 0  # the logged flight itself left K
    res = runner.invoke(app, [*replay, str(tmp_path / "p"), "--rule", "paper"])
    assert res.exit_code == 1, res.output
    (paper,) = json.loads((tmp_path / "p" / "replay.json").read_text())["flights"].values()
    assert paper["standard"]["violations"] > 0
    assert {e["cause"] for e in paper["standard"]["events"]} == {"late_switch"}
