"""Sim-to-real gap diagnosis: which effect, its parameters, held-out judgement, guards."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from reachaudit.cli import app
from reachaudit.gap_validate import OUTSIDE, ValidationSettings, validate
from reachaudit.pipeline import derivatives
from reachaudit.pipeline.effects import candidates
from reachaudit.pipeline.gap import (
    EffectSelector,
    SelectionSettings,
    alarm,
    diagnose,
    load_flights,
    prediction,
)  # fmt: skip
from reachaudit.pipeline.ingest import ingest_logs
from reachaudit.pipeline.profiles import load_profile
from reachaudit.replay.campaign import simulate_campaign
from reachaudit.replay.controllers import AltitudeTracking
from reachaudit.replay.simulator import simulate_flight, with_simulator_settings
from reachaudit.systems import load_system

ROOT = Path(__file__).resolve().parents[1] / "data" / "sample"
QUAD = load_system("quadrotor")


def _diagnose(system, root: Path, flights: int, effects: dict, seed: int, **kw) -> dict:
    simulate_campaign(system, root / "logs", flights, 30.0, effects, seed=seed, **kw)
    logs = sorted(p for p in (root / "logs").iterdir() if p.name != "truth.json")
    base = load_system(system.name)
    ingested = ingest_logs(logs, base, load_profile(base.name), root / "ingest")
    return diagnose(base, load_flights(base, ingested)).doc


def test_no_effect_selects_nothing(tmp_path: Path) -> None:
    doc = _diagnose(QUAD, tmp_path, 3, {}, seed=31)
    assert doc["selected"] == []


def test_an_effect_outside_the_library_is_flagged_not_explained() -> None:
    doc = validate(QUAD, ValidationSettings(seeds=1, cases=("outside_library",)))
    (run,) = doc["runs"]
    assert run["correct"], run  # unexplained on its channel, no effect claims most of it
    assert doc["settings"] == SelectionSettings().as_dict()  # what it judged with


def test_a_command_logged_a_millisecond_late_raises_no_alarm_under_turbulence() -> None:
    """Cart-pole, pivot damping withheld (validation seed 0): the command's 1 ms transport
    latency is too small a share of the turbulent force residual to be selected as a
    timing shift, yet left in it put +-0.13 N bins where the command changes fast (pole
    horizontal) and raised a false force alarm; gaps are judged after the correction."""
    doc = validate(load_system("cartpole"), ValidationSettings(seeds=1, cases=("pivot_damping",)))
    (run,) = doc["runs"]
    assert run["selected"] == ["pivot_damping"]
    assert run["false_alarms"] == [] and run["correct"], run


def test_a_bin_judged_on_its_own_correlation_uses_that_estimate_s_degrees_of_freedom(
    tmp_path: Path,
) -> None:
    """Cart-pole, no effect (the validation's `none` case, seed 33): a force bin of 531
    samples has its error from its own Bartlett-weighted correlation (a window of 8 lags
    of 15 samples: 3 n / window = 13 degrees of freedom, against 31 effective samples);
    at |z| = 4.2 that is no alarm, and with Student's t on the effective samples it
    raised one."""
    cartpole = load_system("cartpole")
    simulate_campaign(cartpole, tmp_path / "logs", 3, 30.0, {}, seed=1000 + 33)
    logs = sorted(p for p in (tmp_path / "logs").iterdir() if p.name != "truth.json")
    ingested = ingest_logs(logs, cartpole, load_profile("cartpole"), tmp_path / "ingest")
    doc = diagnose(cartpole, load_flights(cartpole, ingested)).doc
    assert doc["selected"] == []
    assert not any(alarm(ch) for ch in doc["channels"].values()), doc["verdict"]


def test_guard_command_logged_one_sample_late(tmp_path: Path) -> None:
    """A 10 ms (one sample) transport delay on every topic's log time, no effect: the
    diagnosis finds the shift and names no effect (not actuator lag, not delay)."""
    late = with_simulator_settings(QUAD, {"latency": {"transport": 0.01}})
    doc = _diagnose(late, tmp_path, 3, {}, seed=32)
    assert doc["selected"] == []
    assert doc["channels"]["rotor"]["timing_shift_s"] == pytest.approx(-0.01, abs=0.003)


def test_guard_features_are_smoothed_like_the_residual(tmp_path: Path) -> None:
    """The residual is L(xdot) - L(h + g u), so an effect appears as L(effect): each
    candidate's feature is its value through the same kernel, segment by segment."""
    sample = tmp_path / "ingest"
    logs = sorted((ROOT / "quadrotor").glob("*.mcap"))[:1]
    (flight,) = load_flights(QUAD, ingest_logs(logs, QUAD, load_profile("quadrotor"), sample))
    ground = next(c for c in candidates(QUAD) if c.name == "ground_effect")
    p = np.array([0.4])
    raw, smooth = ground.raw(flight, p), ground.feature(flight, p)
    seg = flight.segment == flight.segment[0]
    want = derivatives.filt(raw[seg], flight.sigma[int(flight.segment[0])], flight.dt, 0)
    np.testing.assert_allclose(smooth[seg], want)
    assert np.max(np.abs(smooth - raw)) > 0.05  # near the floor the kernel matters


def test_the_effect_selector_is_an_estimator_over_flights(tmp_path: Path) -> None:
    """fit, then selected_ / params_ / predict / to_json agree with each other; its
    settings are honoured (a gain no effect can reach selects nothing)."""
    logs = sorted((ROOT / "quadrotor").glob("*.mcap"))
    flights = load_flights(QUAD, ingest_logs(logs, QUAD, load_profile("quadrotor"), tmp_path))
    selector = EffectSelector(QUAD, "accel").fit(flights)
    names = [k.name for k in selector.selected_]
    assert set(names) == {"ground_effect", "linear_drag"}
    np.testing.assert_allclose(
        selector.predict(flights[1]), prediction(selector.selected_, selector.params_, flights[1])
    )
    report = selector.to_json()
    for cand, p in selector.fitted():
        fitted = dict(zip(cand.param_names, p, strict=True))
        assert report["params"][cand.name] == pytest.approx(fitted, abs=1e-5)
    assert selector.effect_params()["ground_effect"]["r"] == pytest.approx(0.4, abs=0.04)
    strict = EffectSelector(QUAD, "accel", settings=SelectionSettings(min_gain=0.99))
    assert not strict.fit(flights).selected_


def test_guard_contact_and_saturation_samples_are_left_out(tmp_path: Path) -> None:
    ingested = ingest_logs(sorted((ROOT / "quadrotor").glob("*.mcap"))[:1], QUAD,
                           load_profile("quadrotor"), tmp_path)  # fmt: skip
    (flight,) = load_flights(QUAD, ingested)
    import polars as pl

    table = pl.read_parquet(next(tmp_path.glob("*/residuals.parquet")))
    flagged = table["flag"].is_in(["contact", "saturation"]).to_numpy()
    assert flagged.any() and not np.any(flight.valid & flagged)


def test_guard_an_effect_in_a_region_never_flown_is_not_excited(tmp_path: Path) -> None:
    """Hovering at 1.5 m: a ground effect there is a near-constant offset that cannot be
    told from a bias, so it is reported as not excited and never selected."""
    from reachaudit.pipeline.logwriters import write_log
    from reachaudit.replay.campaign import EPOCH_NS
    from reachaudit.replay.sensors import SENSORS

    hold = (np.array([0.0, 30.0, 60.0]), np.array([1.5, 1.5, 1.5]))
    logs = []
    for i in range(2):
        rng = np.random.default_rng(i)
        ctrl = AltitudeTracking(QUAD, QUAD.simulator["gains"], rng, 30.0, reference=hold)
        truth = simulate_flight(QUAD, {"ground_effect": 0.5}, 30.0, seed=40 + i,
                                controller=ctrl, initial=np.array([1.5, 0.0, 420.0]))  # fmt: skip
        msgs = SENSORS["quadrotor_default"](QUAD, truth, rng, EPOCH_NS + i * 10**12)
        logs.append(write_log(msgs, tmp_path / f"hover{i}.mcap", "mcap", {}))
    ingested = ingest_logs(logs, QUAD, load_profile("quadrotor"), tmp_path / "ingest")
    doc = diagnose(QUAD, load_flights(QUAD, ingested)).doc
    ground = next(e for e in doc["effects"] if e["name"] == "ground_effect")
    assert not ground["excited"] and "ground_effect" not in doc["selected"]


@pytest.fixture(scope="module")
def validations() -> dict[str, dict]:
    """Both systems' validations, 20 seeds per case (opt-in tests, about 17 minutes)."""
    return {
        name: validate(load_system(name), ValidationSettings(seeds=20))
        for name in ("quadrotor", "cartpole")
    }


@pytest.mark.slow
def test_validation_names_each_withheld_effect_in_most_seeds(validations) -> None:
    """The issue's bar (opt-in): each effect alone, none, a pair, one outside."""
    for name, doc in validations.items():
        for case in doc["confusion"]:
            runs = [r for r in doc["runs"] if r["case"] == case]
            key = "correct" if case == "outside_library" else "selection_correct"
            assert np.mean([r[key] for r in runs]) >= 0.8, (name, case, doc["confusion"][case])


def _false_alarm_rates(doc: dict) -> dict[str, float]:
    """Per channel: the share of the runs whose plant has no effect there that alarm
    there."""
    system = load_system(doc["system"])

    def acting(run: dict) -> set[str]:
        if run["case"] == "outside_library":
            return {OUTSIDE[doc["system"]][0]}
        return {system.effect(n).channel_name for n in run["effects"]}

    channels = next(iter(doc["false_alarms"].values()))
    return {
        ch: float(np.mean([ch in r["false_alarms"] for r in doc["runs"] if ch not in acting(r)]))
        for ch in channels
    }


@pytest.mark.slow
def test_quadrotor_false_alarms_per_channel(validations) -> None:
    rates = _false_alarm_rates(validations["quadrotor"])
    assert rates["rotor"] <= 0.05, rates
    # 3 of 40 on these seeds (two seeds' turbulence; 95% interval 1.6-20%): the rate
    # itself is measured over 100 seeds below
    assert rates["accel"] <= 0.1, rates


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "cases"), [("quadrotor", ("none", "actuator_lag")), ("cartpole", ("none",))]
)
def test_false_alarm_rate_over_100_seeds_is_at_most_5_percent(name: str, cases: tuple) -> None:
    """The issue's calibration bar on a sample that can show it (opt-in, about 4 to 8
    minutes each on two cores): every channel without an effect alarms in at most 5% of
    100 seeds."""
    doc = validate(load_system(name), ValidationSettings(seeds=100, cases=cases))
    rates = _false_alarm_rates(doc)
    assert max(rates.values()) <= 0.05, rates


@pytest.mark.slow
def test_cartpole_false_alarms_per_channel_are_at_most_5_percent(validations) -> None:
    rates = _false_alarm_rates(validations["cartpole"])
    assert max(rates.values()) <= 0.05, rates


@pytest.mark.parametrize(
    "fmt",
    [
        "bag",
        pytest.param("mcap-ros1", marks=pytest.mark.slow),
        pytest.param("mcap-json", marks=pytest.mark.slow),
        pytest.param("ros2-db3", marks=pytest.mark.slow),
        pytest.param("ros2-mcap", marks=pytest.mark.slow),
    ],
)
def test_diagnosis_reads_every_container(fmt: str, tmp_path: Path) -> None:
    """The diagnosis works on ingested tables, whatever container the logs came in."""
    doc = _diagnose(QUAD, tmp_path, 2, {"linear_drag": 0.4}, seed=33, fmt=fmt)
    assert doc["selected"] == ["linear_drag"]
    assert doc["channels"]["accel"]["params"]["linear_drag"]["c"] == pytest.approx(0.4, abs=0.05)


REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
CUB = REAL / "cognipilot_cubs2_cub_stabilize_2025_11_13.mcap"


@pytest.mark.skipif(not CUB.exists(), reason="needs ../shared/data/real")
def test_real_fixed_wing_with_a_simple_vertical_model(tmp_path: Path) -> None:
    """A real recording with a user's system file: it runs, finds the gap where the
    vehicle flares near its lowest altitude, and claims no simple effect explains it."""
    here = Path(__file__).parent
    system = str(here / "systems" / "vertical.toml")
    profile = str(here / "profiles" / "cognipilot_cub_vertical.toml")
    args = ["gap", str(CUB), "--system", system, "--profile", profile, "--out", str(tmp_path)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 1, res.output  # a significant gap left unexplained
    doc = json.loads((tmp_path / "gap.json").read_text())
    accel = doc["channels"]["accel"]
    assert accel["significant_gap"] and doc["selected"] == []
    assert "trajectory" not in doc  # no [simulator] in this system file
    assert (tmp_path / "gap.html").exists()


def test_gap_validate_command_writes_the_confusion_table(tmp_path: Path) -> None:
    args = ["gap", "validate", "--system", "quadrotor", "--seeds", "1", "--flights", "2",
            "--duration", "20", "--case", "bias", "--out", str(tmp_path)]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "validation.json").read_text())
    assert doc["confusion"] == {"bias": {"bias": 1}} or "thrust_gain" in str(doc["confusion"])
    assert doc["correct_fraction"]["bias"] == 1.0
    html = (tmp_path / "validation.html").read_text()
    assert "Confusion table" in html and "bias" in html


#: In the default run, one effect of each kind that can trip the writers: parameters the
#: residual cannot identify (battery sag's decay), the second channel of each system
#: (rotor, pivot) and an effect of the command (a delay); the others under -m slow.
DEFAULT_EFFECTS = {("quadrotor", "battery_sag"), ("quadrotor", "actuator_lag"),
                   ("cartpole", "pivot_damping"), ("cartpole", "actuator_delay")}  # fmt: skip
EVERY_EFFECT = [
    pytest.param(name, effect, marks=() if (name, effect) in DEFAULT_EFFECTS else pytest.mark.slow)
    for name in ("quadrotor", "cartpole") for effect in load_system(name).effects
]  # fmt: skip


@pytest.mark.parametrize(("name", "effect"), EVERY_EFFECT)
def test_gap_runs_end_to_end_with_every_effect_of_the_library(
    name: str, effect: str, tmp_path: Path
) -> None:
    """Whatever is selected, parameters the residual cannot identify included (battery
    sag's decay), gap writes gap.json, gap.html and gap.pdf and exits 0 or 1, never 2."""
    system = load_system(name)
    simulate_campaign(system, tmp_path / "logs", 2, 12.0, {effect: {}}, seed=5)
    logs = sorted(str(p) for p in (tmp_path / "logs").iterdir() if p.name != "truth.json")
    args = ["gap", *logs, "--system", name, "--no-safety", "--out", str(tmp_path / "gap")]
    res = CliRunner().invoke(app, args)
    assert res.exit_code in (0, 1), res.output
    for f in ("gap.json", "gap.html", "gap.pdf", "complete.json"):
        assert (tmp_path / "gap" / f).is_file(), f
    doc = json.loads((tmp_path / "gap" / "gap.json").read_text())
    for e in doc["effects"]:
        if e["selected"]:
            assert set(e["params"]) <= {p.name for p in system.effect(e["name"]).params}
