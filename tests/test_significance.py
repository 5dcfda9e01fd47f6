"""Gap significance off the GP's axes: periodic in time, delay against timing, ratios
against the floor, partial fits, and validation on logs as real ones come."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from reachaudit.gap_validate import CaseTask, _as_logged, _case_task, _outside_system
from reachaudit.pipeline import significance
from reachaudit.pipeline.effects import FlightData, candidates
from reachaudit.pipeline.gap import SelectionSettings, alarm, diagnose, load_flights
from reachaudit.pipeline.ingest import ingest_logs
from reachaudit.pipeline.profiles import load_profile
from reachaudit.replay.campaign import simulate_campaign
from reachaudit.replay.simulator import with_simulator_settings
from reachaudit.systems import load_system

QUAD = load_system("quadrotor")
CART = load_system("cartpole")
GUST_HZ = 0.085


def _gust(rms: float):
    """Flight ``i``'s extra disturbance: a vertical gust periodic in time at GUST_HZ, a
    phase of its own per flight, on the accel channel."""
    c = QUAD.channel_index("accel")

    def extra(i: int):
        def push(t: np.ndarray) -> np.ndarray:
            out = np.zeros((len(t), QUAD.nd))
            out[:, c] = np.sqrt(2.0) * rms * np.sin(2 * np.pi * GUST_HZ * t + 1.9 * i)
            return out

        return push

    return extra


def _flights(system, root: Path, seed: int, effects=None, extra=None, fmt="mcap", plant=None):
    """Seed ``seed``'s three 30 s flights of ``plant`` (default: ``system``), ingested and
    loaded for the diagnosis of ``system``."""
    simulate_campaign(plant or system, root / "logs", 3, 30.0, effects or {}, fmt, seed,
                      extra=extra)  # fmt: skip
    logs = sorted(p for p in (root / "logs").iterdir() if p.name != "truth.json")
    return load_flights(system, ingest_logs(logs, system, load_profile(system.name), root / "i"))


@pytest.fixture(scope="module")
def gusty(tmp_path_factory) -> dict:
    """Seed 1's three flights without and with a gust of 3 floors (0.25 m/s^2 RMS): the
    same turbulence and sensor noise in both."""
    root = tmp_path_factory.mktemp("gust")
    return {
        "calm": _flights(QUAD, root / "calm", 1),
        "gust": _flights(QUAD, root / "gust", 1, extra=_gust(0.25)),
    }


def test_a_gust_periodic_in_time_is_an_unexplained_gap_named_by_its_frequency(gusty) -> None:
    doc = diagnose(QUAD, gusty["gust"]).doc
    accel = doc["channels"]["accel"]
    assert alarm(accel) and accel["selected"] == [], doc["verdict"]
    periodic = [w for w in accel["where"] if w["axis"] == "frequency"]
    assert periodic and periodic[0]["frequency_hz"] == pytest.approx(GUST_HZ, rel=0.05)
    assert periodic[0]["size"] == pytest.approx(0.25, rel=0.15)  # the gust's RMS
    assert re.search(
        r"RMS 0\.2\d* \(\d\.\d x the floor of [\d.]+\) periodic in time, 0\.08\d* Hz",
        doc["verdict"],
    ), doc["verdict"]


def test_without_the_periodic_test_the_gust_is_not_named(gusty, monkeypatch) -> None:
    """The feature switched off (no frequency tested): the verdict cannot say what the gap
    is and puts it at a bin of the state the gust happened to push the flights through."""
    monkeypatch.setattr(significance, "MAX_FREQUENCY_HZ", 0.0)
    doc = diagnose(QUAD, gusty["gust"]).doc
    accel = doc["channels"]["accel"]
    assert not any(w["axis"] == "frequency" for w in accel["where"])
    assert "periodic in time" not in doc["verdict"]
    assert "unexplained gap of" in doc["verdict"] and " at z in " in doc["verdict"]


def test_ratios_are_read_against_the_floor_of_the_calm_flights(gusty) -> None:
    """The floor of the gusty flights is the held-out RMS of the same flights without the
    gust (an independent figure), not the sample-to-sample noise level (5x smaller)."""
    calm = diagnose(QUAD, gusty["calm"]).doc["channels"]["accel"]
    gust = diagnose(QUAD, gusty["gust"]).doc["channels"]["accel"]
    assert gust["floor"] == pytest.approx(calm["heldout_rms_nominal"], rel=0.2)
    assert gust["noise_level"] < 0.4 * gust["floor"]
    ratio = gust["where"][0]["size"] / gust["floor"]
    assert f"{ratio:.1f} x the floor" in gust["reason"] or "x the floor" in gust["reason"]
    assert not alarm(calm), calm["reason"]
    # one sentence per channel why: the calm flights name the closest test and its share
    assert "no significant gap" in calm["reason"] and "of its threshold" in calm["reason"]


def test_a_15_ms_actuator_delay_is_reported_with_both_readings(tmp_path: Path) -> None:
    """Inside the timing's +/-30 ms, an actuator delay and a command logged late fit the
    same log: the verdict gives both fits; switched off, it says there is no gap."""
    flights = _flights(CART, tmp_path, 5, {"actuator_delay": {"tau": 0.015}})
    doc = diagnose(CART, flights).doc
    force = doc["channels"]["force"]
    readings = force["timing_or_delay"]
    assert readings is not None and readings["command_clock"] == "log"
    (delay,) = readings["delays"]
    assert delay["effect"] == "actuator_delay" and 0.01 <= delay["delay_s"] <= 0.025
    assert abs(delay["heldout_rms"] - readings["heldout_rms"]) <= 0.05 * readings["heldout_rms"]
    assert "reads two ways" in doc["verdict"] and "or delayed at the actuator" in force["reason"]
    assert not alarm(force)
    off = diagnose(CART, flights, SelectionSettings(ambiguous=-1.0)).doc
    assert off["channels"]["force"]["timing_or_delay"] is None
    assert off["verdict"].startswith("force: no significant gap")


@pytest.mark.parametrize("tau", [0.032, pytest.param(0.045, marks=pytest.mark.slow)])
def test_a_delay_beyond_the_timing_range_is_selected_without_a_timing_at_its_bound(
    tau: float, tmp_path: Path
) -> None:
    """Past the timing's 30 ms the delay is the robot's: selected, and no timing fitted
    at its bound first (at 32 ms, that timing took the delay's place and left nothing
    for it: validation seed 8)."""
    flights = _flights(CART, tmp_path, 8, {"actuator_delay": {"tau": tau}})
    force = diagnose(CART, flights).doc["channels"]["force"]
    assert force["selected"] == ["actuator_delay"], force["reason"]
    # realistic sensors fit long: 57 ms for 45 (perfect sensors, same turbulence: 48.5)
    assert force["params"]["actuator_delay"]["tau"] == pytest.approx(tau, abs=0.015)
    assert force["timing_or_delay"] is None and force["timing_shift_s"] is None


@pytest.mark.slow
def test_a_shape_outside_the_library_is_not_credited_to_a_partial_fit() -> None:
    """Quadrotor, force a sin(6 z) (validation seed 1): ground effect + thrust gain take
    a fifth of the gap. They are listed as a partial fit and the channel alarms; with
    the rule off they are named as the cause (opt-in, about 30 s; the real PX4 hop's
    partial fit is in the default run, tests/test_real_cases.py)."""
    task = CaseTask(QUAD, _outside_system(QUAD), "outside_library", ["outside_library"], 1,
                    3, 30.0, SelectionSettings(), as_logged=False)  # fmt: skip
    row = _case_task(task)
    assert row["correct"] and row["selected"] == [], row
    off = _case_task(dataclasses.replace(task, selection=SelectionSettings(partial=0.0)))
    assert off["selected"] and not off["correct"]


def test_nothing_that_reads_the_command_is_an_axis(tmp_path: Path) -> None:
    """In closed loop the command reacts to the turbulence: on a no-effect cart-pole log
    the residual's mean is about +/-0.1 N where |u| is largest (beyond a bin's
    threshold); the command and every effect shape that reads it are no axis."""
    flights = _flights(CART, tmp_path, 3)
    _, more = significance.axes(CART, flights, candidates(CART))
    names = {a.name for a in more}
    assert "u" not in names and not {"force_gain", "actuator_delay"} & names
    assert "coulomb_friction" in names and "t" not in names
    u = np.concatenate([f.U[f.valid, 0] for f in flights])
    r = np.concatenate([f.D[f.valid, 0] for f in flights])
    assert r[u > np.quantile(u, 7 / 8)].mean() > 0.05
    assert r[u < np.quantile(u, 1 / 8)].mean() < -0.05


def test_logs_as_real_ones_come_mix_containers_and_empty_velocities() -> None:
    rng = np.random.default_rng(0)
    variants = [_as_logged(CART, rng)[2] for _ in range(40)]
    assert any(v.get("velocities") == "empty" for v in variants)
    assert any(v.get("task") for v in variants)
    assert any("+" in v["containers"] for v in variants)
    quad = [_as_logged(QUAD, rng)[2] for _ in range(10)]
    assert all("velocities" not in v for v in quad)


def test_a_mixed_campaign_writes_each_flight_in_its_container(tmp_path: Path) -> None:
    simulate_campaign(QUAD, tmp_path, 3, 6.0, {}, ("mcap", "bag", "ros2-db3"), 2)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert any(n.endswith(".mcap") for n in names) and any(n.endswith(".bag") for n in names)
    assert any((tmp_path / n).is_dir() for n in names)
    truth = json.loads((tmp_path / "truth.json").read_text())
    assert truth["format"] == ["mcap", "bag", "ros2-db3"]


def test_a_swing_with_empty_velocities_raises_no_periodic_alarm(tmp_path: Path) -> None:
    """The swing is periodic and its differentiation bias with it: no frequency alarms."""
    plant = with_simulator_settings(CART, {"joint_velocity": "empty",
                                           "gains": {"catch_angle": 0.0}})  # fmt: skip
    flights = _flights(CART, tmp_path, 3, fmt="bag", plant=plant)
    doc = diagnose(CART, flights).doc
    assert not any(alarm(c) for c in doc["channels"].values()), doc["verdict"]


def _runs(system, plant, seeds: range, root: Path, **kw) -> list[dict]:
    """The diagnosis of each seed's campaign (3 flights of 30 s unless ``flights``)."""
    out = []
    for seed in seeds:
        folder = root / f"s{seed}"
        out.append(diagnose(system, _flights(system, folder, seed, plant=plant, **kw)).doc)
    return out


@pytest.mark.slow
def test_no_alarm_on_20_swing_up_seeds_with_empty_velocities(tmp_path: Path) -> None:
    """The issue's bar (opt-in, about 3 minutes): a no-effect cart-pole that swings
    without a catch, its joint states without velocities, realistic sensors."""
    plant = with_simulator_settings(CART, {"joint_velocity": "empty",
                                           "gains": {"catch_angle": 0.0}})  # fmt: skip
    docs = _runs(CART, plant, range(20), tmp_path, fmt="bag")
    alarms = [d["verdict"] for d in docs if any(alarm(c) for c in d["channels"].values())]
    assert not alarms, alarms


@pytest.mark.slow
def test_a_gust_at_3_floors_is_flagged_on_20_of_20_seeds(tmp_path: Path) -> None:
    """The issue's bar (opt-in, about 2 minutes): a vertical gust periodic in time, RMS
    0.25 m/s^2 (3 floors), an alarm on the accel channel named by its frequency."""
    docs = _runs(QUAD, None, range(20), tmp_path, extra=_gust(0.25))
    for d in docs:
        accel = d["channels"]["accel"]
        assert alarm(accel) and not accel["selected"], d["verdict"]
        assert any(w["axis"] == "frequency" and abs(w["frequency_hz"] - GUST_HZ) < 0.01
                   for w in accel["where"]), d["verdict"]  # fmt: skip


@pytest.mark.slow
def test_a_15_ms_delay_is_diagnosed_or_read_both_ways_on_20_seeds(tmp_path: Path) -> None:
    """The issue's bar (opt-in, about 3 minutes): actuator delay 15 ms on the cart-pole."""
    docs = _runs(CART, None, range(20), tmp_path, effects={"actuator_delay": {"tau": 0.015}})
    for d in docs:
        force = d["channels"]["force"]
        read = force["timing_or_delay"] or {}
        named = force["selected"] == ["actuator_delay"] or any(
            x["effect"] == "actuator_delay" for x in read.get("delays", []))  # fmt: skip
        assert named and not any(alarm(c) for c in d["channels"].values()), d["verdict"]


def test_samples_of_different_flights_are_never_neighbours_in_time() -> None:
    """A bin's error sums products of samples up to a window apart in time; flights with
    different counts of segments once shared blocks of places (flight 1's one segment
    sat where flight 0's third did, at the same sample numbers), which paired samples of
    different flights and put two samples at one place."""

    def flight(lengths: list[int]) -> FlightData:
        seg = np.repeat(np.arange(len(lengths)), lengths)
        n, z = len(seg), np.zeros((len(seg), 1))
        return FlightData("f", np.arange(n) * 0.01, z, z, z, z, np.ones(n, bool), seg, {}, 0.01)

    shapes = [[40, 40, 40, 40], [160], [50, 30]]
    place = significance._places([flight(s) for s in shapes], window=8)
    assert len(np.unique(place)) == len(place)
    owner = np.concatenate([np.repeat(10 * i + np.arange(len(s)), s) for i, s in enumerate(shapes)])
    order = np.argsort(place, kind="stable")
    gaps, same = np.diff(place[order]), owner[order][1:] == owner[order][:-1]
    assert np.all(gaps[same] == 1) and np.all(gaps[~same] > 8)
