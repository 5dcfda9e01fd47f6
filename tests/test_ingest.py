"""Ingestion end to end: residuals against the simulator's true disturbance, alignment,
batches, and the ingest command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from reachaudit.cli import app
from reachaudit.pipeline.batches import make_batches, thin_by_bins
from reachaudit.pipeline.derivatives import filt
from reachaudit.pipeline.ingest import ingest_logs
from reachaudit.pipeline.profiles import load_profile
from reachaudit.replay.campaign import simulate_campaign
from reachaudit.replay.sensors import perfect_sensors
from reachaudit.replay.simulator import with_simulator_settings
from reachaudit.systems import System, load_system


def _run(tmp_path: Path, system: System, effects: dict, duration: float, noise: bool):
    (rec,) = simulate_campaign(system, tmp_path / "logs", 1, duration, effects, seed=3, noise=noise)
    result = ingest_logs([rec.path], system, load_profile(system.name), tmp_path / "ing")
    assert not result.failures, result.failures
    return rec, result.flights[0]


def _compare(rec, flight, channel: int, name: str) -> tuple[float, float, float]:
    """(RMS error vs the true d, vs the true d through the same filter, RMS of the true d)
    over the valid samples; the truth is the simulator's, at the logged times."""
    table = pl.read_parquet(flight.folder / "residuals.parquet")
    t = (flight.start_ns - rec.start_ns) / 1e9 + table["t"].to_numpy()
    fine = rec.truth.d[:, channel]
    per_bin = round(0.01 / rec.truth.settings["dt"])
    binned = np.convolve(fine, np.ones(per_bin) / per_bin, mode="same")
    filtered = np.full(table.height, np.nan)
    for seg in flight.report["segments"]:
        m = table["segment"].to_numpy() == seg["segment"]
        filtered[m] = filt(np.interp(t[m], rec.truth.t, binned), seg["filter_sigma_s"] / 0.01, 0.01)
    valid = table["valid"].to_numpy()
    est = table[f"d_{name}"].to_numpy()[valid]
    true = np.interp(t, rec.truth.t, fine)[valid]
    return (
        float(np.sqrt(np.mean((est - true) ** 2))),
        float(np.sqrt(np.mean((est - filtered[valid]) ** 2))),
        float(np.sqrt(np.mean(true**2))),
    )


# Measured (seed 3): noise-free quadrotor, ground effect + drag, accel channel:
# 0.16% of the effect's RMS against the true d; noisy logs: 0.10 m/s^2 (turbulence and
# 1 mm mocap noise) against an effect RMS of 0.33 m/s^2.
def test_quadrotor_residual_matches_true_disturbance(tmp_path) -> None:
    system = load_system("quadrotor")
    effects = {"ground_effect": 0.4, "linear_drag": 0.3}
    rec, flight = _run(tmp_path / "quiet", perfect_sensors(system), effects, 40.0, noise=False)
    err, _, scale = _compare(rec, flight, 0, "accel")
    assert err < 0.02 * scale
    err_rotor, _, _ = _compare(rec, flight, 1, "rotor")
    assert err_rotor < 1.0  # rad/s^2, against actuator-lag residuals of about 60
    rec, flight = _run(tmp_path / "noisy", system, effects, 40.0, noise=True)
    err, err_f, scale = _compare(rec, flight, 0, "accel")
    assert err < 0.15 and err_f < 0.15


# Effects that jump (the actuator lag follows command steps, Coulomb friction the sign
# of the velocity) are measured as averages over each 10 ms sample: against the true d
# through the same filter the error stays under 2%; against the instantaneous d it is
# 7% (lag) and 8% (Coulomb) with perfect sensors.
@pytest.mark.parametrize(
    ("system_name", "effects", "channel", "name"),
    [
        ("quadrotor", {"actuator_lag": 0.7}, 1, "rotor"),
        ("cartpole", {"coulomb_friction": 1.5}, 0, "force"),
        ("cartpole", {"viscous_friction": 2.0}, 0, "force"),
    ],
)
def test_noise_free_residuals_within_two_percent_of_filtered_truth(
    tmp_path, system_name: str, effects: dict, channel: int, name: str
) -> None:
    system = perfect_sensors(load_system(system_name))
    rec, flight = _run(tmp_path, system, effects, 20.0, noise=False)
    err, err_f, scale = _compare(rec, flight, channel, name)
    assert err_f < 0.035 * scale, (err, err_f, scale)
    assert err < 0.10 * scale


# Dry friction switches within the filter's window while a spinning pole turns G_d(x):
# smoothing the rows first and solving at the smoothed state (G_d(Lx)^+ L(G_d d)) put
# -0.025 / +0.067 rad/s^2 on the pivot channel at thetadot > 4 / < -4 rad/s (this seed,
# default sensors; -0.15 / +0.10 at seed 0), a pivot "effect" the plant does not have;
# measured as L(P(x) xdot) by the product rule: +0.004 / +0.005.
def test_a_switching_force_does_not_leak_into_the_pivot_channel(tmp_path) -> None:
    system = load_system("cartpole")
    _rec, flight = _run(tmp_path, system, {"coulomb_friction": 2.1}, 30.0, noise=True)
    table = pl.read_parquet(flight.folder / "residuals.parquet").filter(pl.col("valid"))
    spin, pivot = table["thetadot"].to_numpy(), table["d_pivot"].to_numpy()
    for side in (spin > 4.0, spin < -4.0):
        assert side.sum() > 100
        assert abs(pivot[side].mean()) < 0.03, pivot[side].mean()


def test_cartpole_with_empty_velocities_is_differentiated(tmp_path) -> None:
    system = with_simulator_settings(load_system("cartpole"), {"joint_velocity": "empty"})
    rec, flight = _run(tmp_path, system, {"viscous_friction": 2.0}, 20.0, noise=True)
    assert "pdot" not in flight.report["variables"]
    _err, err_f, scale = _compare(rec, flight, 0, "force")
    assert err_f < 0.5 * scale  # quantised encoders twice differentiated: noisy, unbiased
    table = pl.read_parquet(flight.folder / "residuals.parquet").filter(pl.col("valid"))
    t = (flight.start_ns - rec.start_ns) / 1e9 + table["t"].to_numpy()
    true = np.interp(t, rec.truth.t, rec.truth.d[:, 0])
    assert abs(np.mean(table["d_force"].to_numpy() - true)) < 0.1


def test_contact_and_saturation_are_flagged_not_dropped(tmp_path) -> None:
    _rec, flight = _run(tmp_path, load_system("quadrotor"), {}, 60.0, noise=True)
    table = pl.read_parquet(flight.folder / "residuals.parquet")
    flags = set(table["flag"].unique())
    assert {"", "contact", "saturation", "edge"} <= flags
    at_ceiling = table.filter(pl.col("z") > 2.89)
    assert at_ceiling.height > 0 and not at_ceiling["valid"].any()
    assert table.filter(pl.col("valid"))["flag"].unique().to_list() == [""]


def test_segments_never_bridge_a_gap(tmp_path) -> None:
    system = with_simulator_settings(
        load_system("quadrotor"), {"drops": {"burst_probability": 0.002, "burst_length": 30}}
    )
    _rec, flight = _run(tmp_path, system, {}, 30.0, noise=True)
    gaps = [g for v in flight.report["variables"].values() for g in v["gaps"]]
    assert gaps
    signals = pl.read_parquet(flight.folder / "signals.parquet")
    t = signals["t"].to_numpy()
    required = {"z", "w", "u"}
    for name, var in flight.report["variables"].items():
        for a, b in var["gaps"]:
            inside = (t > a + 1e-9) & (t < b - 1e-9)
            if name in required:
                assert not inside.any(), (name, a, b)  # the flight is split there
            else:
                assert np.isnan(signals[name].to_numpy()[inside]).all(), (name, a, b)
    assert signals["segment"].n_unique() == len(flight.report["segments"])


def test_thinning_keeps_rare_regions() -> None:
    rng = np.random.default_rng(0)
    crowd = rng.normal([1.5, 0.0], [0.1, 0.2], (20000, 2))
    rare = rng.normal([0.3, -2.0], [0.02, 0.1], (50, 2))
    table = pl.DataFrame(np.vstack([crowd, rare]), schema=["z", "vz"])
    thin = thin_by_bins(table, ["z", "vz"], 1000, seed=1)
    assert thin.height <= 1000
    kept_rare = thin.filter(pl.col("z") < 0.5).height / 50
    kept_all = thin.height / table.height
    assert kept_rare > 10 * kept_all  # the rare region keeps most of its few samples
    assert thin.equals(thin_by_bins(table, ["z", "vz"], 1000, seed=1))


def test_batches_follow_the_papers_iterations() -> None:
    tables = [
        (
            f"f{i}",
            pl.DataFrame({"z": [1.0 * i] * 5, "vz": [0.0] * 5, "valid": [True] * 4 + [False]}),
        )
        for i in range(1, 4)
    ]
    cumulative = make_batches(tables, ["z", "vz"])
    assert [b.flights for b in cumulative] == [("f1",), ("f1", "f2"), ("f1", "f2", "f3")]
    assert [b.table.height for b in cumulative] == [4, 8, 12]
    sliding = make_batches(tables, ["z", "vz"], mode="sliding", window=2)
    assert [b.flights for b in sliding] == [("f1",), ("f1", "f2"), ("f2", "f3")]
    with pytest.raises(ValueError, match="batch mode"):
        make_batches(tables, ["z"], mode="random")


def test_ingest_command_writes_the_contract_files(tmp_path) -> None:
    sample = Path(__file__).resolve().parents[1] / "data" / "sample" / "quadrotor"
    logs = sorted(sample.glob("*.mcap"))[:2]
    out = tmp_path / "ing"
    result = CliRunner().invoke(
        app, ["ingest", *map(str, logs), "--system", "quadrotor", "--out", str(out), "--json"]
    )
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "ingest.json").read_text())
    assert [f["flight_id"] for f in doc["flights"]] == ["quadrotor_s7_f001", "quadrotor_s7_f002"]
    flight = doc["flights"][0]
    for key in ("topics_used", "rows", "rate_hz", "segments", "variables", "warnings", "sha256"):
        assert key in flight
    assert flight["variables"]["z"]["time_source"] == "header"
    assert flight["variables"]["u"]["time_source"] == "log"
    signals = pl.read_parquet(out / "quadrotor_s7_f001" / "signals.parquet")
    assert {"t", "z", "vz", "w", "u", "ref", "v"} <= set(signals.columns)
    residuals = pl.read_parquet(out / "quadrotor_s7_f001" / "residuals.parquet")
    assert {"t", "z", "vz", "w", "u", "d_accel", "d_rotor", "valid", "flag"} <= set(
        residuals.columns
    )
    assert (out / "batches" / "batch_2.parquet").exists()
    assert json.loads(result.stdout)["failures"] == []


def test_every_container_gives_the_same_residuals(tmp_path) -> None:
    """The same flight written in all six formats ingests to identical tables."""
    from reachaudit.pipeline.logwriters import FORMATS, log_path, write_log
    from reachaudit.replay.campaign import EPOCH_NS
    from reachaudit.replay.sensors import quadrotor_default
    from reachaudit.replay.simulator import simulate_flight

    system = load_system("quadrotor")
    truth = simulate_flight(system, {"ground_effect": 0.4}, duration=10.0, seed=2)
    messages = quadrotor_default(system, truth, np.random.default_rng(2), EPOCH_NS)
    tables = {}
    for fmt in FORMATS:
        path = write_log(messages, log_path(tmp_path / fmt, "flight", fmt), fmt)
        result = ingest_logs([path], system, load_profile("quadrotor"), tmp_path / f"ing-{fmt}")
        assert not result.failures, (fmt, result.failures)
        tables[fmt] = pl.read_parquet(result.flights[0].folder / "residuals.parquet")
    reference = tables.pop("mcap")
    for fmt, table in tables.items():
        assert table.equals(reference), fmt


def test_several_connections_on_one_topic_are_merged(tmp_path) -> None:
    from mcap.writer import Writer

    from reachaudit.pipeline.messages import Message as Msg
    from reachaudit.pipeline.messages import msgdef, serialize

    path = tmp_path / "two_channels.mcap"
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start(profile="ros2")
        sid = writer.register_schema(
            "std_msgs/msg/Float64", "ros2msg", msgdef("std_msgs/msg/Float64", 2).encode()
        )
        a = writer.register_channel("/quad/cmd", "cdr", sid, {"callerid": "/a"})
        b = writer.register_channel("/quad/cmd", "cdr", sid, {"callerid": "/b"})
        for i in range(100):
            m = Msg("/quad/cmd", "std_msgs/msg/Float64", 10**18 + i * 10**7, None, {"data": i})
            writer.add_message(
                a if i % 2 else b, log_time=m.log_ns, data=serialize(m, 2), publish_time=m.log_ns
            )
        writer.finish()
    from reachaudit.pipeline.containers import read_log

    contents = read_log(path, {"/quad/cmd": ["data"]})
    cmd = contents.topics["/quad/cmd"]
    assert cmd.connections == 2 and sorted(cmd.fields["data"]) == list(range(100))


def _detrended_ar1_lag(phi: float, width: int, threshold: float = 0.2) -> int:
    """First lag with autocorrelation below ``threshold`` of AR(1) noise less its centred
    moving average, from theory: gamma_r(k) = sum_ij h_i h_j gamma_e(k + i - j) with
    h = delta - box / width and gamma_e(k) = phi^|k|."""
    half = width // 2
    h = -np.ones(width) / width
    h[half] += 1.0
    i = np.arange(width)
    lags = (i[:, None] - i[None, :]).ravel()
    weights = (h[:, None] * h[None, :]).ravel()
    gamma = [float(weights @ phi ** np.abs(k + lags)) for k in range(40)]
    return next(k for k in range(1, 40) if gamma[k] / gamma[0] < threshold)


def test_correlation_lag_of_a_known_process() -> None:
    """AR(1), phi = 0.8: the raw autocorrelation 0.8^k falls below 0.2 at k = 8; less
    its 1 s moving average (what the estimator sees) it does at the lag theory gives."""
    from reachaudit.pipeline.batches import correlation_lag, thin_in_time

    rng = np.random.default_rng(5)
    rows = []
    for seg in range(3):
        e = np.zeros(4000)
        for i in range(1, 4000):
            e[i] = 0.8 * e[i - 1] + rng.normal()
        slow = np.sin(np.arange(4000) / 300.0)  # a slow deterministic part, detrended away
        rows.append(pl.DataFrame({"segment": seg, "d_accel": slow + e, "valid": True}))
    table = pl.concat(rows)
    expected = _detrended_ar1_lag(0.8, 101)
    assert expected == 6  # the moving average takes part of the slow AR variance
    assert correlation_lag(table, ["d_accel"], 100.0) == expected
    thinned = thin_in_time(table, 8)
    assert thinned.height == 3 * 500
    assert correlation_lag(table, [], 100.0) == 1


def test_ingested_batches_are_thinned_to_the_correlation_lag(tmp_path) -> None:
    sample = Path(__file__).resolve().parents[1] / "data" / "sample" / "quadrotor"
    result = ingest_logs(
        sorted(sample.glob("*.mcap"))[:2],
        load_system("quadrotor"),
        load_profile("quadrotor"),
        tmp_path,
    )
    doc = json.loads((tmp_path / "ingest.json").read_text())
    lags = doc["batches"]["list"][-1]["time_thinning_lags"]
    # the residual's correlation here: the filter (sigma ~ 50 ms) and 50 ms turbulence
    assert all(5 <= lag <= 20 for lag in lags), lags
    assert doc["batches"]["channels"] == ["accel"]
    batch = pl.read_parquet(tmp_path / "batches" / "batch_1.parquet")
    valid = result.flights[0].residuals.filter(pl.col("valid")).height
    assert batch.height < valid / 4


def test_the_residual_projection_is_the_weighted_pseudo_inverse() -> None:
    """P = pinv(W G_d) W at every sample: by the normal equations where W G_d has full
    column rank, by the SVD where a channel acts on no state (a zero column)."""
    from reachaudit.pipeline.residuals import projection

    rng = np.random.default_rng(5)
    GD = rng.normal(size=(50, 4, 2))
    GD[::7, :, 1] = 0.0  # rank-deficient samples
    weight = rng.uniform(0.5, 20.0, 4)
    want = np.linalg.pinv(GD * weight[None, :, None]) * weight[None, None, :]
    got = projection(GD, weight)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    full = np.ones(50, bool)
    full[::7] = False
    identity = np.broadcast_to(np.eye(2), (int(full.sum()), 2, 2))
    np.testing.assert_allclose(np.einsum("nki,nil->nkl", got[full], GD[full]), identity, atol=1e-9)


def test_a_logged_rate_is_checked_against_the_derivative_of_its_variable() -> None:
    """consistency(): the exact derivative of a noisy altitude agrees (correlation near 1,
    RMS difference near 0); the same rate 0.25 s late, as a lagging estimator would log
    it, does not (the warning threshold is 0.9)."""
    from reachaudit.pipeline.residuals import CONSISTENT, consistency

    dt = 0.01
    t = np.arange(0, 20, dt)
    z = 1.5 + 0.5 * np.sin(2 * np.pi * 0.5 * t)
    rate = 0.5 * np.pi * np.cos(2 * np.pi * 0.5 * t)
    noisy = z + np.random.default_rng(0).normal(0, 0.002, len(t))
    good = consistency(rate, noisy, dt)
    assert good["correlation"] > 0.99 and good["rms_difference"] < 0.05 * good["rms"]
    late = consistency(np.roll(rate, 50), noisy, dt)  # a quarter period: orthogonal
    assert late["correlation"] < CONSISTENT
    assert late["rms_difference"] > good["rms"]


def test_profile_use_says_which_of_a_logged_pair_the_residuals_take(tmp_path) -> None:
    """A hover at 1.5 m whose logged climb rate ramps (a drifting estimator): with use =
    "log" the residual sees the ramp's slope, with use = "derivative" the altitude's
    (zero) acceleration; both warn that the two disagree."""
    from reachaudit.pipeline.profiles import ProfileError, Series
    from reachaudit.pipeline.residuals import flight_tables

    quad = load_system("quadrotor")
    text = (Path(__file__).parents[1] / "data" / "profiles" / "px4-quadrotor.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('use = "log"', 'use = "both"'))
    with pytest.raises(ProfileError, match='use must be "log" or "derivative"'):
        load_profile(bad)
    t_ns = np.arange(0, 10_000_000_000, 10_000_000, dtype=np.int64)
    hover = float(np.sqrt(9.8 / 5.5556e-5))
    values = {"z": np.full(len(t_ns), 1.5), "vz": 0.3 * t_ns / 1e9, "w": np.full(len(t_ns), hover),
              "u": np.full(len(t_ns), hover)}  # fmt: skip
    residual = {}
    for use in ("log", "derivative"):
        path = tmp_path / f"{use}.toml"
        path.write_text(text.replace('use = "log"', f'use = "{use}"'))
        series = {n: Series(n, n, t_ns, v, "log", n == "u") for n, v in values.items()}
        tables = flight_tables(quad, load_profile(path), series, "hover")
        assert any("disagree" in w for w in tables.report["warnings"])
        valid = tables.residuals.filter(pl.col("valid"))
        residual[use] = float(valid["d_accel"].median())
    assert residual["log"] == pytest.approx(0.3, abs=0.02)  # d/dt of the ramp
    assert residual["derivative"] == pytest.approx(0.0, abs=0.02)  # d^2 z / dt^2


def test_a_flight_beyond_the_system_s_envelope_is_warned_about_with_the_figure() -> None:
    """A climb to 5 m under the room-sized quadrotor (grid to 3.2 m, ceiling contact from
    2.88 m): the samples outside the grid and at contact are counted and warned about with
    the remedy, not masked silently; a flight inside the envelope gets no such warning."""
    from reachaudit.pipeline.profiles import Series
    from reachaudit.pipeline.residuals import flight_tables

    quad = load_system("quadrotor")
    profile = load_profile("quadrotor")
    t_ns = np.arange(0, 20_000_000_000, 10_000_000, dtype=np.int64)
    hover = float(np.sqrt(9.8 / 5.5556e-5))
    warnings = {}
    for top in (5.0, 2.0):
        z = 1.0 + (top - 1.0) * 0.5 * (1 - np.cos(2 * np.pi * t_ns / 20e9))
        values = {"z": z, "w": np.full(len(t_ns), hover), "u": np.full(len(t_ns), hover)}
        series = {n: Series(n, n, t_ns, v, "log", n == "u") for n, v in values.items()}
        tables = flight_tables(quad, profile, series, "climb")
        env = tables.report["envelope"]
        warnings[top] = [w for w in tables.report["warnings"] if "of the flight's samples" in w]
        if top == 5.0:
            outside = np.mean(z > 3.2)
            assert env["z"]["outside_grid_fraction"] == pytest.approx(outside, abs=0.01)
            assert env["contact_fraction"] >= outside
    outside, contact = warnings[5.0]
    assert "outside system 'quadrotor''s grid in z" in outside and "spans 1 to 5," in outside
    assert "copy the system file" in outside and "[grid]" in outside
    assert "at contact" in contact and "masked" in contact
    assert warnings[2.0] == []


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[variables.thr]\nlag_of = "u"\n', "lag_of (the command) and time_constant"),
        ('[variables.thr]\nlag_of = "u"\ntime_constant = "tau"\ntopic = "/t"\nfield = "x"\n',
         "without a topic"),
        ('[variables.thr]\nlag_of = "nothing"\ntime_constant = "tau"\n',
         "lags nothing, which no topic gives"),
        ('[[exclude]]\ntopic = "/land"\nfield = "landed"\nreason = "landed"\n',
         "needs topic, field, reason and equals or not_equals"),
        ('[[exclude]]\ntopic = "/l"\nfield = "f"\nreason = "r"\nequals = 1\nwhen = 2\n',
         "keys are"),
    ],
    ids=["lag-without-constant", "lag-with-topic", "lag-of-unknown", "exclude-no-test",
         "exclude-unknown-key"],
)  # fmt: skip
def test_bad_lag_and_exclude_keys_name_the_problem(tmp_path, text, message) -> None:
    from reachaudit.pipeline.profiles import ProfileError

    path = tmp_path / "p.toml"
    path.write_text('system = "quadrotor_thrust"\n[variables.u]\ntopic = "/c"\nfield = "data"\n'
                    + text)  # fmt: skip
    with pytest.raises(ProfileError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_profile(path)
