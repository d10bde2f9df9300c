"""Bad command lines are refused before any work, with the documented exit code and a message naming the option,
the value and the limit: never a traceback, never unbounded work or memory.

Those refused by the argument checks run in this process; those refused after a config, scenario or DBC is
loaded each run as a process of their own with a timeout and an address-space limit (2 GB, far below what the
unbounded versions asked for: 19 GB, 746 GiB), four at a time, forked from one runner that made the imports they
share (``tests.fork_runner``; the limit covers the inherited address space too).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import pytest

from hild.cli import main
from tests.fork_runner import run_forked

ROOT = Path(__file__).resolve().parents[1]
MEMORY_LIMIT = 2 << 30
TIMEOUT_S = 120

NO_DIR = "/nonexistent-hild-dir"

#: Refused by the argument parser or the first checks, before anything is loaded or run: run in this process.
#: (id, argv, exit code, a fragment of the error line); ``{tmp}`` is a scratch directory.
ARGUMENTS: list[tuple[str, list[str], int, str]] = [
    ("unknown-command", ["nonsense"], 2, "invalid choice: 'nonsense'"),
    ("sim-duration", ["sim", "--duration", "1e9"], 2, "argument --duration: '1e9' is outside (0, 3600] s"),
    ("sim-duration-nan", ["sim", "--duration", "nan"], 2, "argument --duration: 'nan' is outside"),
    ("sim-rate", ["sim", "--rate", "1e9"], 2, "argument --rate: '1e9' is outside [100, 10000] Hz"),
    ("sim-seed", ["sim", "--seed", "-1"], 2, "argument --seed: '-1' is outside [0, 4294967295]"),
    ("sim-json-dir", ["sim", "--json", f"{NO_DIR}/x.json"], 2, f"directory {NO_DIR} does not exist"),
    ("sim-can-log-dir", ["sim", "--can-log", f"{NO_DIR}/x.log"], 2, f"directory {NO_DIR} does not exist"),
    ("sim-record-suffix", ["sim", "--record", "{tmp}/x.txt"], 2, "--record {tmp}/x.txt: expected a .rrd"),
    ("sim-recording-dir", ["sim", "--recording", f"{NO_DIR}/r.csv"], 2, f"directory {NO_DIR} does not"),
    ("sim-json-is-dir", ["sim", "--json", "{tmp}"], 2, "is a directory, expected a file path"),
    ("run-duration", ["run", "--duration", "1e9"], 2, "argument --duration: '1e9' is outside (0, 3600] s"),
    ("simulate-rate", ["simulate", "--rate", "1e9"], 2, "argument --rate: '1e9' is outside [10, 100000] Hz"),
    ("simulate-mc-huge", ["simulate", "--monte-carlo", "100000000"], 2, "is outside [1, 10000]"),
    ("simulate-seeds", ["simulate", "--seeds", "100000"], 2, "argument --seeds: '100000' is outside"),
    ("simulate-delay", ["simulate", "--delay", "1000000"], 2, "argument --delay: '1000000' is outside"),
    ("simulate-plot-suffix", ["simulate", "--plot", "{tmp}/x.jpg"], 2, "expected a .png path"),
    ("simulate-json-dir", ["simulate", "--json", f"{NO_DIR}/x"], 2, f"directory {NO_DIR} does not exist"),
    ("tune-plants-huge", ["tune", "--plants", "1000000000"], 2, "argument --plants: '1000000000' is outside"),
    ("tune-check-plants", ["tune", "--check-plants", "100000"], 2, "argument --check-plants"),
    ("tune-evaluations", ["tune", "--evaluations", "100000"], 2, "argument --evaluations"),
    ("tune-out-dir", ["tune", "--out", f"{NO_DIR}/g.toml"], 2, f"directory {NO_DIR} does not exist"),
    ("identify-mass", ["identify", "x.csv", "--mass", "1e9"], 2, "argument --mass: '1e9' is outside"),
    ("identify-out-dir", ["identify", "x.csv", "--out", f"{NO_DIR}/m.toml"], 2, f"directory {NO_DIR}"),
    ("excite-out-dir", ["excite", "--simulate", "--out", f"{NO_DIR}/r.csv"], 2, f"directory {NO_DIR}"),
    ("excite-seed", ["excite", "--check", "--seed", "-1"], 2, "argument --seed: '-1' is outside"),
    # an option that replaces a key of [excite] is bounded as the key is, and named (not the file's key)
    ("excite-duration-key", ["excite", "--check", "--duration", "5000"], 2,
     "argument --duration: '5000' is outside (0, 3600] s"),
    ("excite-amplitude", ["excite", "--check", "--amplitude", "1"], 2,
     "argument --amplitude: '1' is outside (0, 0.5] m"),
    ("excite-f-hi", ["excite", "--check", "--f-hi", "1e6"], 2, "argument --f-hi: '1e6' is outside (0, 1000] Hz"),
    ("excite-amplitude-v", ["excite", "--check", "--open-loop", "--amplitude-v", "20"], 2,
     "argument --amplitude-v: '20' is outside (0, 10] V"),
    ("report-out-suffix", ["report", "{tmp}/r.json", "--out", "{tmp}/r.txt"], 2, "--out {tmp}/r.txt: expected a .html"),
    ("report-pdf-dir", ["report", "{tmp}/r.json", "--pdf", f"{NO_DIR}/r.pdf"], 2, f"directory {NO_DIR} does not"),
    ("report-missing", ["report", f"{NO_DIR}/r.json", "--out", "{tmp}/r.html"], 2, f"{NO_DIR}/r.json: no such run"),
    ("report-hysteresis", ["report", "r.json", "--hysteresis", "nan"], 2, "argument --hysteresis: 'nan' is outside"),
    ("ctl-rig-path", ["ctl", "--rig", "../../etc", "status"], 2, "argument --rig: rig name '../../etc': expected"),
    ("ctl-rig-long", ["ctl", "--rig", "r" * 65, "status"], 2, "argument --rig: rig name"),
]

#: The viewer's options (``hild view``, the ``view`` extra): refused by the argument parser.
VIEW_ARGUMENTS: list[tuple[str, list[str], int, str]] = [
    ("view-duration", ["view", "--duration", "1e12"], 2, "argument --duration: '1e12' is outside (0, 3.16224e+07] s"),
    ("view-duration-nan", ["view", "--duration", "nan"], 2, "argument --duration: 'nan' is outside"),
    ("view-memory-garbage", ["view", "--memory-limit", "garbage"], 2, "argument --memory-limit: 'garbage' is not a"),
    ("view-memory-tiny", ["view", "--memory-limit", "1KB"], 2, "argument --memory-limit: '1KB' is below 64 MiB"),
    ("view-memory-share", ["view", "--memory-limit", "150%"], 2, "a share of the host's memory is 1% to 100%"),
    ("view-port", ["view", "--port", "70000"], 2, "argument --port: '70000' is outside [1, 65535]"),
    ("view-window", ["view", "--window", "1e9"], 2, "argument --window: '1e9' is outside (0, 3600] s"),
    ("view-flush", ["view", "--flush-ms", "inf"], 2, "argument --flush-ms: 'inf' is outside"),
]

#: Refused after a config, scenario or DBC is loaded, where the unchecked versions ran the daemon, hung,
#: allocated without bound or raised a traceback: each in a process of its own, time- and memory-bounded.
#: (id, argv after ``python -m``, exit code, a fragment of the error line)
PROCESSES: list[tuple[str, list[str], int, str]] = [
    ("sim-dbc-empty", ["hild", "sim", "--config", "{tmp}/empty-dbc.toml"], 2, "has no messages"),
    ("sim-dbc-garbage", ["hild", "sim", "--config", "{tmp}/garbage-dbc.toml"], 2, "can.dbc {tmp}/garbage.dbc"),
    ("sim-config-cycles", ["hild", "sim", "--config", "{tmp}/long.toml"], 2, "is 3.6e+06 cycles"),
    # a fault on a node the emulated plant does not have: refused as hild-sim refuses it, not a traceback
    ("sim-fault-no-node", ["hild", "sim", "--duration", "0.2", "--fault", "silent:rig_io:at=0.1"], 2,
     "faults act on rig_io, which the scenario does not send: configure [emulator.rig_io]"),
    ("run-json-dir", ["hild", "run", "--config", "vcan", "--json", f"{NO_DIR}/x"], 2, f"directory {NO_DIR} does"),
    ("run-cycles", ["hild", "run", "--config", "vcan", "--duration", "3600"], 2, "at most 1800000 cycles"),
    ("run-dbc-empty", ["hild", "run", "--config", "{tmp}/empty-dbc.toml"], 2, "has no messages"),
    ("simulate-steps", ["hild", "simulate", "--rate", "100000", "--duration", "600"], 2, "steps per run: at most"),
    ("simulate-mc-batch", ["hild", "simulate", "--monte-carlo", "10000"], 2, "samples per batch: at most"),
    ("tune-plants-batch", ["hild", "tune", "--plants", "10000", "--duration", "60"], 2, "samples per batch"),
    ("excite-duration", ["hild", "excite", "--check", "--duration", "3000"], 2, "is 3e+06 cycles"),
    ("hild-sim-rate", ["hild.cli.emulator", "--config", "sim", "--rate", "1e9"], 2, "'1e9' is outside [10, 100000] Hz"),
    ("hild-sim-duration", ["hild.cli.emulator", "--duration", "1e12"], 2, "argument --duration: '1e12' is outside"),
    ("hild-sim-duration-nan", ["hild.cli.emulator", "--duration", "nan"], 2, "argument --duration: 'nan' is"),
]


def _scratch(tmp: Path) -> Path:
    (tmp / "empty.dbc").write_text('VERSION ""\n')
    (tmp / "garbage.dbc").write_bytes(bytes(range(256)) * 4)
    loop = "[loop]\nduration = 1.0\n"
    (tmp / "empty-dbc.toml").write_text(f'[can]\ninterface = "virtual"\ndbc = "{tmp}/empty.dbc"\n{loop}')
    (tmp / "garbage-dbc.toml").write_text(f'[can]\ninterface = "virtual"\ndbc = "{tmp}/garbage.dbc"\n{loop}')
    (tmp / "long.toml").write_text('[can]\ninterface = "virtual"\n[loop]\nduration = 3600.0\n')
    return tmp


def _error_line(stderr: str) -> str:
    errors = [line for line in stderr.splitlines() if ": error: " in line]
    assert errors, stderr
    return errors[0]


@pytest.mark.parametrize(("name", "argv", "code", "message"), ARGUMENTS, ids=[c[0] for c in ARGUMENTS])
def test_a_bad_argument_is_refused_by_name_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, argv: list[str], code: int, message: str
) -> None:
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    try:
        got = main(argv)
    except SystemExit as exit_:  # argparse's refusal
        got = exit_.code
    out = capsys.readouterr()
    assert "Traceback" not in out.err + out.out
    assert message.replace("{tmp}", str(tmp_path)) in _error_line(out.err)
    assert got == code, out.err
    assert list(tmp_path.iterdir()) == []  # nothing written


@pytest.mark.parametrize(("name", "argv", "code", "message"), VIEW_ARGUMENTS, ids=[c[0] for c in VIEW_ARGUMENTS])
def test_a_bad_viewer_option_is_refused_by_name(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str, argv: list[str], code: int, message: str
) -> None:
    from hild import extras

    if extras.missing("view"):
        pytest.skip("hild view needs the view extra")
    test_a_bad_argument_is_refused_by_name_before_anything_runs(tmp_path, capsys, name, argv, code, message)


def test_a_good_memory_limit_is_passed_on_as_given() -> None:
    from hild.telemetry.config import memory_limit

    for text in ("2GiB", "2GB", "512MiB", "75%", "1.5GB", "4096MB"):
        assert memory_limit(text) == text


#: What the command lines of :data:`PROCESSES` import before their checks, loaded once by the runner that forks
#: each of them (``tests.fork_runner``); a module run as ``__main__`` itself (``hild.cli.emulator``) is not.
PRELOAD = ("hild.cli", "hild.cli.sim", "hild.cli.run", "hild.cli.simulate", "hild.cli.tune", "hild.cli.excite",
           "hild.app.rig", "sim_target.runner", "sim_target.emulator")  # fmt: skip


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """Every case run once, four at a time, each a process of its own forked by one runner that did the imports
    they share (``tests.fork_runner``: ``python -m`` semantics, the address-space limit set in the child)."""
    tmp = _scratch(tmp_path_factory.mktemp("cli-errors"))
    logs = tmp_path_factory.mktemp("cli-errors-out")
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    env["PYTHONPATH"] = str(ROOT)
    requests = [
        {"id": name, "argv": [a.replace("{tmp}", str(tmp)) for a in argv], "memory": MEMORY_LIMIT,
         "timeout": TIMEOUT_S, "stdout": str(logs / f"{name}.out"), "stderr": str(logs / f"{name}.err")}
        for name, argv, _, _ in PROCESSES
    ]  # fmt: skip
    out: dict[str, Any] = {"tmp": tmp}
    out.update(run_forked(requests, PRELOAD, 4, env, tmp, 4 * TIMEOUT_S))
    return out


@pytest.mark.parametrize(("name", "argv", "code", "message"), PROCESSES, ids=[c[0] for c in PROCESSES])
def test_a_bad_command_line_is_refused_by_name_in_bounded_time_and_memory(
    results: dict[str, Any], name: str, argv: list[str], code: int, message: str
) -> None:
    proc = results[name]
    message = message.replace("{tmp}", str(results["tmp"]))
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    assert message in _error_line(proc.stderr)
    assert proc.returncode == code, proc.stderr


def test_hild_sim_rehearses_the_config_own_control_and_reference_unless_an_option_names_them(tmp_path: Path) -> None:
    from hild.cli import build_parser
    from hild.cli.sim import config_from_args

    cfg_file = tmp_path / "rig-like.toml"
    cfg_file.write_text(
        '[can]\ninterface = "virtual"\n[loop]\nduration = 1.0\n'
        '[control]\ncontroller = "pid"\ngains = "paper"\nmodel = "paper"\n'
        '[reference]\nscenario = "paper"\ntrajectory = "square"\n'
    )

    def cfg(*argv: str) -> Any:
        return config_from_args(build_parser(load="sim").parse_args(["sim", "--config", str(cfg_file), *argv]))

    c = cfg()
    assert (c.control.controller, c.control.gains, c.control.model) == ("pid", "paper", "paper")
    assert (c.reference.scenario, c.reference.trajectory, c.sim.scenario) == ("paper", "square", "realistic")
    c = cfg("--controller", "eso-bsmc", "--gains", "tuned", "--trajectory", "sine")
    assert (c.control.controller, c.control.gains, c.control.model) == ("eso-bsmc", "tuned", "paper")
    assert (c.reference.scenario, c.reference.trajectory, c.sim.scenario) == ("paper", "sine", "realistic")
    # --scenario is the emulated plant alone: the controller keeps the config's model, the reference its scenario
    c = cfg("--scenario", "faults")
    assert (c.control.model, c.model.name, c.reference.scenario, c.trajectories.name) == ("paper",) * 4
    assert c.sim.scenario == "faults"


def test_hild_sim_refuses_a_can_log_of_a_run_until_stopped(tmp_path: Path) -> None:
    """The CAN log's frames are kept in memory until the run ends (some 3000 a second at 1 kHz): ``--ctl``
    without ``--duration`` runs until stopped, so the log would grow without bound; a timed run is bounded."""
    from hild.cli import build_parser
    from hild.cli.sim import config_from_args
    from hild.errors import ConfigError

    def cfg(*argv: str) -> Any:
        return config_from_args(build_parser(load="sim").parse_args(["sim", *argv]))

    log = str(tmp_path / "run.log")
    for argv in (("--ctl",), ("--ctl", "--program", "demo")):
        with pytest.raises(ConfigError, match=r"--can-log .*: a run until stopped .*--duration S"):
            cfg(*argv, "--can-log", log)
    assert cfg("--ctl", "--duration", "5", "--can-log", log).loop.duration == 5.0
    assert cfg("--program", "demo", "--can-log", log).loop.duration == 0.0  # ends when the program is home
    assert list(tmp_path.iterdir()) == []


def test_hild_sim_refuses_a_can_log_of_a_program_longer_than_a_timed_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A program may run for hours (up to 24 h): its CAN log is bounded as a timed run's rows are."""
    from hild.app import programs

    long = tmp_path / "long.toml"
    long.write_text('[program]\nname = "long"\n' + '[[segments]]\ntype = "hold"\nseconds = 3600.0\n')
    monkeypatch.setattr("hild.cli.sim.simulate_in_loop", lambda *a, **kw: pytest.fail("the run started"))
    try:
        code = main(["sim", "--program", str(long), "--can-log", str(tmp_path / "run.log")])
    finally:
        programs.close_worker()  # the checking worker this test started, by its own handle
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err, err
    assert "--can-log" in _error_line(err) and "program long runs 3600 s" in _error_line(err)
    assert not (tmp_path / "run.log").exists()

