"""The real recordings end to end (docs/cases/): ingest, identify, audit and gap with the
bundled profiles and systems, as a user runs them. Skipped where ../shared is absent.

The kernels run on coarse grids to keep the suite short; the case pages give the
figures on the systems' own grids, with their commands.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from reachaudit.cli import app
from reachaudit.compare import load_audit

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
PX4 = REAL / "px4_pyulog_sample_log_small.ulg"
HYDRA = REAL / "jsk_hydra_2015-01-12-17-06-03.bag"
CUB = REAL / "cognipilot_cubs2_cub_stabilize_2025_11_13.mcap"
JAY = REAL / "ethz_jay_sysid_2017-04-10-10-09-32.bag"
#: Coarse grids: quadrotor_thrust (z, vz, thr) and the cart-pole.
THRUST_GRID, CART_GRID = "23,21,12", "17,17,16,17"

pytestmark = pytest.mark.skipif(not REAL.is_dir(), reason=f"no real logs at {REAL}")
runner = CliRunner()


def _run(*args: str) -> int:
    result = runner.invoke(app, [*args, "--executor", "serial"])
    assert result.exit_code in (0, 1, 2), result.output
    return result.exit_code


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


@pytest.fixture(scope="module")
def px4(tmp_path_factory) -> dict[str, object]:
    """The PX4 hop: identify, then audit and gap on the identified system."""
    out = tmp_path_factory.mktemp("px4")
    codes = {"identify": _run("identify", str(PX4), "--system", "quadrotor_thrust",
                              "--profile", "px4-thrust", "--out", str(out / "id"))}  # fmt: skip
    system = str(out / "id" / "quadrotor_thrust.toml")
    codes["audit"] = _run("audit", str(PX4), "--system", system, "--profile", "px4-thrust",
                          "--grid", THRUST_GRID, "--out", str(out / "audit"))  # fmt: skip
    codes["gap"] = _run("gap", str(PX4), "--system", system, "--profile", "px4-thrust",
                        "--no-safety", "--out", str(out / "gap"))  # fmt: skip
    return {"out": out, "codes": codes}


def test_px4_hop_audits_end_to_end_without_rotor_speeds(px4) -> None:
    """No ESC telemetry, no reference topic: one flight audited on identified
    parameters, the recorded flight judged against K, both supervisors replayed on the
    recorded commands, and the report says so."""
    out: Path = px4["out"]  # type: ignore[assignment]
    assert px4["codes"]["identify"] == 0
    summary = _json(out / "audit" / "summary.json")
    assert summary["flights_audited"] == 1
    (fid,) = summary["flights"]
    verdicts = summary["flights"][fid]
    assert set(verdicts) == {"recorded", "standard", "validated"}
    assert all(v["verdict"] in ("PASS", "WARN", "FAIL") for v in verdicts.values())
    assert "recorded commands were replayed" in verdicts["standard"]["reason"]
    assert summary["flight_info"][fid]["audited"] is True
    replay = _json(out / "audit" / "replay.json")
    assert replay["flights"][fid]["standard"]["desired"] == "recorded"
    manifest = _json(out / "audit" / "manifest.json")
    assert manifest["system"]["source"].endswith("id/quadrotor_thrust.toml")
    html = (out / "audit" / "report.html").read_text()
    assert "As recorded, the flight" in html and "would have" in html
    assert "not flight (the profile&#39;s exclude rules): landed 0.00-2.35 s" in html


def test_px4_hop_gap_writes_gap_json(px4) -> None:
    out: Path = px4["out"]  # type: ignore[assignment]
    assert px4["codes"]["gap"] in (0, 1)
    doc = _json(out / "gap" / "gap.json")
    # bias and thrust gain take a sixth of the gap, at the ends of their ranges: a partial
    # fit, not its cause; the gap is unexplained and the verdict says both
    accel = doc["channels"]["accel"]
    assert px4["codes"]["gap"] == 1 and accel["selected"] == []
    partial = accel["partial"]
    assert set(partial["effects"]) == {"bias", "thrust_gain"}, partial
    assert partial["share_of_gap"] < 0.5 and partial["at_bound"]
    assert "would take" in doc["verdict"] and "not its shape" in doc["verdict"]


def test_px4_hop_under_the_rotor_speed_model_is_not_audited_and_says_why(tmp_path) -> None:
    """The paper's model needs the rotor speed, which this PX4 log does not carry: exit
    2, flights_audited 0, the reason names the variable, the topic and the remedy; the
    recorded flight is still judged against K; the report never says no replay left K."""
    out = tmp_path / "audit"
    code = _run("audit", str(PX4), "--system", "quadrotor", "--profile", "px4-quadrotor",
                "--grid", "21,21,11", "--out", str(out))  # fmt: skip
    assert code == 2
    summary = _json(out / "summary.json")
    assert summary["flights_audited"] == 0 and not summary["unsafe"]
    (fid,) = summary["flight_info"]
    info = summary["flight_info"][fid]
    assert info["audited"] is False
    assert "esc_status" in info["reason"] and "[variables.w]" in info["reason"]
    assert "quadrotor_thrust" in info["reason"]
    assert summary["flights"][fid]["recorded"]["verdict"] in ("PASS", "WARN", "FAIL")
    assert summary["headline"].startswith("No flight audited")
    html = (out / "report.html").read_text()
    assert "No flight audited" in html and "No supervised replay left K" not in html
    assert load_audit(out).flights == {}  # compare sees no flight it could draw


def test_an_audit_of_only_unreadable_logs_writes_a_summary_that_says_so(tmp_path) -> None:
    bad = tmp_path / "broken.ulg"
    bad.write_bytes(PX4.read_bytes()[:200])
    out = tmp_path / "audit"
    assert _run("audit", str(bad), "--system", "quadrotor_thrust", "--profile", "px4-thrust",
                "--out", str(out)) == 2  # fmt: skip
    summary = _json(out / "summary.json")
    assert summary["flights_audited"] == 0 and summary["flights"] == {}
    assert "broken.ulg" in summary["headline"]
    assert summary["flight_info"][str(bad)]["audited"] is False


def test_hydra_audits_and_its_millimetre_exits_are_warnings_not_failures(tmp_path) -> None:
    """The Hydra joints as a cart-pole: audited, gap diagnosed; exits of a few mm are
    within the grid's resolution and make no FAIL (exit code 1 only for a FAIL)."""
    code = _run("audit", str(HYDRA), "--system", "cartpole", "--profile", "jsk-hydra",
                "--grid", CART_GRID, "--no-reports", "--out", str(tmp_path / "audit"))  # fmt: skip
    summary = _json(tmp_path / "audit" / "summary.json")
    assert summary["flights_audited"] == 1
    (per,) = summary["flights"].values()
    for kind, v in per.items():
        depths = [e["depth"] for e in v["events"] if e["kind"] == "exit"]
        (info,) = summary["flight_info"].values()
        if depths and max(depths) <= info["exit_tolerance"]["tolerance"]:
            assert v["verdict"] == "WARN", (kind, v)
    assert code == (1 if summary["unsafe"] else 0)
    assert _run("gap", str(HYDRA), "--system", "cartpole", "--profile", "jsk-hydra",
                "--no-safety", "--out", str(tmp_path / "gap")) in (0, 1)  # fmt: skip
    assert (tmp_path / "gap" / "gap.json").is_file()


def test_cognipilot_cub_fixed_wing_is_fitted_poorly_and_said_to_be(tmp_path) -> None:
    """A fixed-wing's altitude is not thrust-driven: identify reports a fit that explains
    little (R^2 well below 1) rather than a confident hover thrust; the audit runs."""
    assert _run("identify", str(CUB), "--system", "quadrotor_thrust", "--profile",
                "cognipilot-cub", "--out", str(tmp_path / "id")) == 0  # fmt: skip
    doc = _json(tmp_path / "id" / "identify.json")
    assert doc["quality"]["rows"]["xdot_vz"]["r2_identified"] < 0.5
    code = _run("audit", str(CUB), "--system", str(tmp_path / "id" / "quadrotor_thrust.toml"),
                "--profile", "cognipilot-cub", "--grid", THRUST_GRID, "--no-reports",
                "--out", str(tmp_path / "audit"))  # fmt: skip
    summary = _json(tmp_path / "audit" / "summary.json")
    assert summary["flights_audited"] >= 1 and code in (0, 1, 2)


def test_ethz_jay_without_altitude_is_not_audited_and_names_the_missing_topic(tmp_path) -> None:
    """The jay bag has thrust commands and an IMU but no position: not audited, with the
    variable and topic named, and not judged against K (K is on the altitude)."""
    out = tmp_path / "audit"
    code = _run("audit", str(JAY), "--system", "quadrotor_thrust", "--profile", "ethz-jay",
                "--grid", THRUST_GRID, "--out", str(out))  # fmt: skip
    assert code == 2
    summary = _json(out / "summary.json")
    assert summary["flights_audited"] == 0
    (info,) = summary["flight_info"].values()
    assert "z [m]" in info["reason"] and "/jay/mavros/local_position/pose" in info["reason"]
    (per,) = summary["flights"].values()
    assert per["recorded"]["verdict"] == "NOT JUDGED"
    assert "'z'" in per["recorded"]["reason"]


def test_gap_without_residuals_names_what_to_map(tmp_path) -> None:
    """gap on a log it cannot diagnose says which variable is missing and where the
    profile looks for it, instead of "no flight with residuals"."""
    result = runner.invoke(app, ["gap", str(JAY), "--system", "quadrotor_thrust", "--profile",
                                 "ethz-jay", "--out", str(tmp_path / "gap")])  # fmt: skip
    assert result.exit_code == 2
    text = " ".join(result.output.split())
    assert "no flight with residuals to diagnose" in text
    assert "z [m]" in text and "/jay/mavros/local_position/pose" in text
