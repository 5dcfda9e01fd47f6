"""``reachaudit identify``: nominal parameters fitted to logs, with honest intervals."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from reachaudit.jobs import run_identify
from reachaudit.pipeline import align
from reachaudit.pipeline.align import Clean
from reachaudit.pipeline.profiles import load_profile
from reachaudit.replay.campaign import simulate_campaign
from reachaudit.replay.simulator import with_simulator_settings
from reachaudit.systems import load_system

REPO = Path(__file__).resolve().parents[1]
REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
ULG = REAL / "px4_pyulog_sample_log_small.ulg"


def _identified(tmp_path_factory, latency_s: float) -> tuple[Path, Path]:
    """One 30 s quadrotor_thrust flight whose thrust is 8% stronger than nominal (hover
    thrust 0.5 / 1.08 = 0.463), its commands logged ``latency_s`` late, identified with
    the nominal model; the logs' folder and identify's."""
    logs = tmp_path_factory.mktemp("thrust_logs")
    nominal = load_system("quadrotor_thrust")
    plant = with_simulator_settings(
        nominal, {"latency": {"transport": latency_s, "transport_jitter": 0.0}}
    )
    simulate_campaign(plant, logs, 1, 30.0, {"thrust_gain": 0.08}, "mcap", 11)
    out = tmp_path_factory.mktemp("identified")
    run_identify(sorted(logs.glob("*.mcap")), nominal, load_profile("quadrotor_thrust"), out)
    return logs, out


@pytest.fixture(scope="module")
def thrust_off(tmp_path_factory) -> tuple[Path, Path]:
    """Commands logged when they were sent."""
    return _identified(tmp_path_factory, 0.0)


def test_identify_recovers_a_hover_thrust_8_percent_off_within_its_interval(thrust_off) -> None:
    """The true constants lie inside the stated 95% intervals, and the nominal hover
    thrust (the model before identification) does not: the interval can exclude."""
    _, out = thrust_off
    doc = json.loads((out / "identify.json").read_text())
    p = doc["parameters"]
    for name, value in {"thr_hover": 0.5 / 1.08, "tau": 0.05}.items():
        assert p[name]["identified"]
        lo, hi = p[name]["ci95"]
        assert lo <= value <= hi, (name, value, p[name])
    # no drag in the plant: cd is 0, on its bound, so it is kept at its nominal 0 or
    # identified with 0 inside its interval
    cd = p["cd"]
    assert cd["value"] == 0.0 if not cd["identified"] else cd["ci95"][0] <= 0.0 <= cd["ci95"][1]
    lo, hi = p["thr_hover"]["ci95"]
    assert not lo <= 0.5 <= hi
    assert hi - lo < 0.01  # a real estimate, not a range that holds anything
    assert doc["derived"]["kT"]["value"] == pytest.approx(9.8 * 1.08 / 0.5, rel=0.01)
    rows = doc["quality"]["rows"]["xdot_vz"]
    assert rows["rms_identified"] < 0.3 * rows["rms_nominal"]
    assert 0 < doc["quality"]["effective_samples"] < doc["quality"]["samples"]


def test_a_command_logged_late_shortens_the_motor_lag_by_that_delay(
    thrust_off, tmp_path_factory
) -> None:
    """What the interval cannot know: a command logged 5 ms after it was sent looks like
    a response 5 ms quicker, so tau comes out about 5 ms short (the hover thrust, a
    steady-state gain, does not move)."""
    late = json.loads((_identified(tmp_path_factory, 0.005)[1] / "identify.json").read_text())
    on_time = json.loads((thrust_off[1] / "identify.json").read_text())
    shift = on_time["parameters"]["tau"]["value"] - late["parameters"]["tau"]["value"]
    assert shift == pytest.approx(0.005, abs=0.0015)
    hover = [d["parameters"]["thr_hover"]["value"] for d in (late, on_time)]
    assert hover[0] == pytest.approx(hover[1], rel=0.003)


def test_identified_system_file_loads_and_carries_the_values(thrust_off) -> None:
    _, out = thrust_off
    doc = json.loads((out / "identify.json").read_text())
    system = load_system(str(out / "quadrotor_thrust.toml"))
    assert system.name == "quadrotor_thrust"
    for name, v in doc["parameters"].items():
        assert system.constants[name] == pytest.approx(v["value"], rel=1e-5)
    assert system.constants["kT"] == pytest.approx(9.8 / system.constants["thr_hover"])
    text = (out / "quadrotor_thrust.toml").read_text()
    assert text.startswith("# Identified by reachaudit")
    assert tomllib.loads(text)["identify"]["tau"] == {"min": 0.005, "max": 0.3}


def test_lag_of_samples_is_exact_for_a_ramp_and_lag_exact_for_steps() -> None:
    """Against the closed forms: a ramp u = t through a lag tau settles to t - tau
    (y = t - tau (1 - exp(-t/tau))); a step from 0 to 1 at t = 0.1 gives 1 - exp(-(t -
    0.1)/tau) after it."""
    tau = 0.05
    t = np.arange(0.0, 1.0, 0.01)
    y = align.lag_of_samples(t, t.copy(), tau)
    np.testing.assert_allclose(y, t - tau * (1 - np.exp(-t / tau)), atol=1e-12)
    steps = Clean("u", np.array([0.0, 0.1, 1.0]), np.array([0.0, 1.0, 1.0]), 0.1, [], True)
    tt = np.linspace(0.1, 0.9, 81)
    np.testing.assert_allclose(align.lag(steps, tt, tau), 1 - np.exp(-(tt - 0.1) / tau),
                               atol=1e-12)  # fmt: skip


@pytest.mark.skipif(not ULG.is_file(), reason=f"no real PX4 log at {ULG}")
def test_identify_on_the_real_px4_hop_reports_intervals_and_keeps_what_it_cannot_fit(
    tmp_path,
) -> None:
    """The PX4 hop (1.1 s off the ground, thrust 0.07-0.26 against MPC_THR_HOVER 0.45):
    every parameter gets an interval and a fit quality, and the fit says it cannot pin
    the hover thrust down and keeps the nominal rather than claim a value."""
    system = load_system("quadrotor_thrust")
    result = run_identify([ULG], system, load_profile("px4-thrust"), tmp_path)
    doc = json.loads((tmp_path / "identify.json").read_text())
    for v in doc["parameters"].values():
        interval = v["ci95"] if v["identified"] else v["when_free"]["ci95"]
        assert interval[0] < interval[1]
    assert doc["quality"]["samples"] > 50
    assert doc["quality"]["rows"]["xdot_vz"]["rms_identified"] >= 0
    hover = doc["parameters"]["thr_hover"]
    assert not hover["identified"] and not hover["when_free"]["excited"]
    assert hover["value"] == 0.5  # the nominal, in the system file written
    assert any("thr_hover is not excited" in w and "kept at its nominal" in w
               for w in result.fit.warnings)  # fmt: skip
    assert load_system(str(tmp_path / "quadrotor_thrust.toml")).constants["thr_hover"] == 0.5
    (flight,) = json.loads((tmp_path / "ingest" / "ingest.json").read_text())["flights"]
    assert {e["reason"] for e in flight["excluded"]} == {"landed", "disarmed"}


def test_a_10_hz_position_widens_the_intervals_and_still_holds_the_truth(tmp_path) -> None:
    """Positions logged at 10 Hz and resampled at 100 Hz carry a tenth of the samples: the
    effective count stays at or under the logged positions, and the hover thrust's wider
    interval still holds the truth (the effective count unbounded would claim about 3x
    more samples than were logged)."""
    text = (REPO / "data" / "systems" / "quadrotor_thrust.toml").read_text()
    slow = tmp_path / "slow.toml"
    slow.write_text(text.replace("pose = 100.0", "pose = 10.0"))
    logs = tmp_path / "logs"
    simulate_campaign(load_system(str(slow)), logs, 1, 30.0, {"thrust_gain": 0.08}, "mcap", 11)
    nominal = load_system("quadrotor_thrust")
    result = run_identify(sorted(logs.glob("*.mcap")), nominal, load_profile("quadrotor_thrust"),
                          tmp_path / "id")  # fmt: skip
    (flight,) = result.ingested.flights
    assert result.fit.quality["effective_samples"] <= flight.report["variables"]["z"]["kept"]
    hover = result.fit.parameters["thr_hover"]
    assert hover["identified"]
    assert hover["ci95"][0] <= 0.5 / 1.08 <= hover["ci95"][1]
