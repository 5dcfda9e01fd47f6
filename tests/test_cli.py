"""The command line contract of CLI.md: options, outputs, exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from reachaudit import __version__
from reachaudit.cli import app

DATA = Path(__file__).resolve().parents[1] / "data"

runner = CliRunner()


def test_version_and_help() -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.stdout.strip() == f"reachaudit {__version__}"
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in ("simulate", "ingest", "learn", "kernel", "replay", "audit", "gap", "demo"):
        assert command in result.stdout
    result = runner.invoke(app, ["simulate", "--help"])
    assert "Example:" in result.stdout and "--effect" in result.stdout


def test_gap_validate_is_a_command_with_its_own_options() -> None:
    gap = runner.invoke(app, ["gap", "--help"])
    validate = runner.invoke(app, ["gap", "validate", "--help"])
    assert gap.exit_code == 0 and validate.exit_code == 0
    assert "--seeds" not in gap.stdout and "--safety" in gap.stdout
    assert "--seeds" in validate.stdout and "gap validate" in validate.stdout
    assert "--safety" not in validate.stdout


def test_simulate_writes_logs_truth_and_json_summary(tmp_path) -> None:
    out = tmp_path / "logs"
    result = runner.invoke(
        app,
        [
            "simulate",
            "--system",
            "cartpole",
            "--flights",
            "2",
            "--duration",
            "3",
            "--effect",
            "coulomb_friction=1.2",
            "--effect",
            "actuator_delay.tau=0.02",
            "--format",
            "ros2-db3",
            "--seed",
            "4",
            "--out",
            str(out),
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert len(summary["logs"]) == 2
    truth = json.loads((out / "truth.json").read_text())
    assert truth["flights"][0]["effects"] == {
        "coulomb_friction": {"mu": 1.2},
        "actuator_delay": {"tau": 0.02},
    }
    assert (out / "cartpole_s4_f001" / "metadata.yaml").exists()


def test_effects_from_gap_json(tmp_path) -> None:
    gap = tmp_path / "gap.json"
    gap.write_text(
        json.dumps(
            {
                "selected": ["linear_drag"],
                "effects": [
                    {"name": "linear_drag", "params": {"c": 0.25}},
                    {"name": "bias", "params": {"c": 0.1}},
                ],
            }
        )
    )
    out = tmp_path / "logs"
    result = runner.invoke(
        app,
        ["simulate", "--duration", "2", "--effects-from", str(gap), "--out", str(out)],
    )
    assert result.exit_code == 0, result.output
    truth = json.loads((out / "truth.json").read_text())
    assert truth["flights"][0]["effects"] == {"linear_drag": {"c": 0.25}}


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--effect", "wind=3"], "no effect 'wind'"),
        (["--effect", "bias"], "NAME=VALUE"),
        (["--effect", "bias=much"], "is not a number"),
        (["--system", "blimp"], "neither a built-in"),
        (["--format", "csv"], "unknown format 'csv'"),
        (["--bag-compression", "zip"], "use none, lz4 or bz2"),
    ],
)
def test_bad_simulate_usage_exits_2_with_a_message(tmp_path, args, message) -> None:
    result = runner.invoke(app, ["simulate", "--duration", "1", "--out", str(tmp_path), *args])
    assert result.exit_code == 2
    assert message in " ".join(result.output.split())


def test_config_file_supplies_options(tmp_path) -> None:
    cfg = tmp_path / "run.toml"
    out = tmp_path / "logs"
    cfg.write_text(f'[simulate]\nseed = 9\nduration = 2.0\nout = "{out}"\n')
    result = runner.invoke(app, ["--config", str(cfg), "simulate"])
    assert result.exit_code == 0, result.output
    assert json.loads((out / "truth.json").read_text())["seed"] == 9


def test_an_unreadable_config_file_exits_2_naming_it(tmp_path) -> None:
    cfg = tmp_path / "run.toml"
    cfg.write_text("[simulate\nseed = ")
    result = runner.invoke(app, ["--config", str(cfg), "simulate", "--out", str(tmp_path / "x")])
    assert result.exit_code == 2
    assert f"cannot read config {cfg}" in " ".join(result.output.split())
    assert not (tmp_path / "x").exists()


def test_unknown_paper_figure_says_which_exist_and_exits_2() -> None:
    result = runner.invoke(app, ["paper", "fig2", "--out", "x"])
    assert result.exit_code == 2
    assert "use fig1, fig3, fig4 or fig5" in result.output


def test_paper_fig1_then_replay_a_recorded_run_under_the_learned_policy(tmp_path) -> None:
    """A short fig1 (one seed, 10 s, a coarse kernel) writes the figure, its JSON (CLI.md)
    and the policies; a bundled cart-pole log then replays with a learned policy as the
    desired controller, under both supervisors."""
    out = tmp_path / "fig1"
    args = ["paper", "fig1", "--out", str(out), "--seeds", "1", "--duration", "10",
            "--grid", "17,17,16,17"]  # fmt: skip
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "fig1.json").read_text())
    for mode in ("with_safety", "without_safety"):
        assert len(doc[mode]["safe_control_fraction"]) == 1 and len(doc[mode]["final_cost"]) == 1
        assert doc[mode]["mean_final_cost"] == doc[mode]["final_cost"][0]
    assert (out / "fig1.png").stat().st_size > 0 and (out / "fig1.pdf").stat().st_size > 0
    policy = out / "policies" / "with_safety_seed0.json"
    log = DATA / "sample" / "cartpole" / "cartpole_s7_f001.bag"
    replay = tmp_path / "replay"
    result = runner.invoke(app, ["replay", str(log), "--system", "cartpole", "--safe-set",
                                 str(out / "omega0.npz"), "--policy", str(policy),
                                 "--out", str(replay)])  # fmt: skip
    assert result.exit_code in (0, 1), result.output
    doc = json.loads((replay / "replay.json").read_text())
    assert doc["settings"]["policy"]["theta"] == json.loads(policy.read_text())["theta"]
    assert set(next(iter(doc["flights"].values()))) == {"recorded", "standard", "validated"}
    bad = runner.invoke(app, ["replay", str(log), "--system", "quadrotor", "--safe-set",
                              str(out / "omega0.npz"), "--policy", str(policy),
                              "--out", str(tmp_path / "r2")])  # fmt: skip
    assert bad.exit_code == 2 and "not 'quadrotor'" in bad.output


def test_audit_of_unreadable_logs_says_which_and_exits_2(tmp_path) -> None:
    bad = tmp_path / "broken.mcap"
    bad.write_bytes(b"not an mcap file")
    result = runner.invoke(app, ["audit", str(bad), "--out", str(tmp_path / "a")])
    assert result.exit_code == 2
    assert "broken.mcap" in result.output and not (tmp_path / "a" / "report.html").exists()


def test_console_script_is_installed() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "reachaudit", "--version"], capture_output=True, text=True
    )
    assert done.returncode == 0 and __version__ in done.stdout


def test_the_choices_are_the_librarys_names() -> None:
    """The CLI's choice Enums hold exactly the names the library accepts."""
    from reachaudit import options as cli
    from reachaudit.core.executors import EXECUTORS
    from reachaudit.kernels.solver import SolverSettings
    from reachaudit.replay.counterfactual import DESIRED, PLANTS
    from reachaudit.replay.supervisors import RULES, SUPERVISORS

    def values(enum) -> set[str]:
        return {m.value for m in enum}

    assert values(cli.ExecutorKind) == set(EXECUTORS)
    assert values(cli.Rule) == set(RULES)
    assert values(cli.SupervisorChoice) == {*SUPERVISORS, "both"}
    assert values(cli.PlantKind) == set(PLANTS)
    assert values(cli.Desired) == set(DESIRED)
    for accuracy in cli.Accuracy:
        SolverSettings.with_accuracy(accuracy)
    for dtype in cli.Precision:
        SolverSettings.with_accuracy("fast", dtype=dtype)
    assert cli.grid_shape("41,41,31") == (41, 41, 31)
    for bad in ("41,x", "2,41"):
        with pytest.raises(typer.BadParameter):
            cli.grid_shape(bad)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--plant", "learned-mean"], "needs --plant-model"),
        (["--policy", "p.json", "--desired", "recorded"], "replaces the task controller"),
        (["--rule", "sampled", "--threshold", "0.1"], "--threshold is for --rule paper"),
    ],
)
def test_replay_inputs_that_do_not_go_together_exit_2_before_any_work(
    tmp_path, extra: list[str], message: str
) -> None:
    log = next((DATA / "sample" / "quadrotor").glob("*.mcap"))
    args = ["replay", str(log), "--safe-set", "none.npz", "--out", str(tmp_path / "r"), *extra]
    result = runner.invoke(app, args)
    assert result.exit_code == 2 and message in result.output, result.output
    assert not (tmp_path / "r" / "ingest").exists()  # refused before ingesting


def test_help_and_usage_errors_import_nothing_heavy() -> None:
    """``--help`` and a usage error answer at once: the command line imports no numerical
    or container library until a command runs (measured: ``reachaudit compare --help``
    0.4-0.7 s on 2 cores, where a usage error took 18-20 s when the stages were imported
    up front)."""
    code = (
        "import sys\nfrom typer.testing import CliRunner\nfrom reachaudit.cli import app\n"
        "for args in (['--help'], ['compare', '--help'], ['compare'], ['export', '--help']):\n"
        "    CliRunner().invoke(app, args)\n"
        "heavy = ('numba', 'polars', 'bokeh', 'sklearn', 'scipy', 'matplotlib', 'rosbags',\n"
        "         'mcap', 'pyulog', 'fpdf', 'numpy')\n"
        "print(sorted(m for m in heavy if m in sys.modules))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", done.stdout


def test_no_log_is_read_as_a_system_by_default(tmp_path) -> None:
    """Without --system: a log that names its system is read as that system (the bundled
    cart-pole bag as a cart-pole, not the quadrotor it used to default to); one that
    names none, with no profile, is a usage error that says what to give."""
    bag = DATA / "sample" / "cartpole" / "cartpole_s7_f001.bag"
    res = runner.invoke(app, ["ingest", str(bag), "--out", str(tmp_path / "i"), "--executor",
                              "serial", "--json"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "i" / "ingest.json").read_text())["system"] == "cartpole"
    ulog = Path(__file__).parent / "fuzz_corpus" / "px4_hop.ulg"
    res = runner.invoke(app, ["audit", str(ulog), "--out", str(tmp_path / "a")])
    said = " ".join(res.output.split())
    assert res.exit_code == 2 and "give --system" in said, res.output
    assert not (tmp_path / "a" / "ingest").exists()
