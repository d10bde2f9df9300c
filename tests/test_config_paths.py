"""Paths inside a daemon config are read from the config file's own folder, whatever the working directory
(systemd starts the daemon in ``/``); names without ``.toml`` or ``/`` are the shipped files."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from hild.app.programs import program_folders
from hild.cli import build_parser
from hild.cli.sim import config_from_args
from hild.daemon.config import NAME_OR_PATH_KEYS, PATH_KEYS, load_config, paths_beside
from hild.errors import ConfigError
from hild.paths import config_dir

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def rig_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A config folder as docs/commissioning.md has it (scenario, model, gains beside the config), and the
    working directory somewhere else."""
    folder = tmp_path / "etc-hild"
    (folder / "gains").mkdir(parents=True)
    shutil.copy(config_dir() / "scenarios" / "paper.toml", folder / "rig1.toml")
    shutil.copy(config_dir() / "gains" / "tuned.toml", folder / "gains" / "rig1-gains.toml")
    shutil.copy(config_dir() / "hild.dbc", folder / "rig.dbc")
    (folder / "rig.toml").write_text(
        '[rig]\nruns_dir = "runs"\nprograms_dir = "programs"\ndrive_dir = "drives"\n'
        '[can]\ndbc = "rig.dbc"\n'
        '[control]\nmodel = "rig1.toml"\ngains = "gains/rig1-gains.toml"\n'
        '[reference]\nscenario = "./rig1.toml"\ntrajectory = "square"\n'
        '[safety]\nfault_file = "state/rig.fault"\n'
        '[sim]\nscenario = "rig1.toml"\n'
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    return folder


def test_relative_paths_in_a_config_are_read_from_its_folder(rig_folder: Path) -> None:
    cfg = load_config(rig_folder / "rig.toml")
    assert cfg.control.model == str(rig_folder / "rig1.toml")
    assert cfg.model.name == cfg.trajectories.name == "paper"  # the copy beside the config, loaded
    assert cfg.control.gains == str(rig_folder / "gains" / "rig1-gains.toml")
    assert cfg.gains.name == "rig1-gains"
    assert cfg.reference.scenario == str(rig_folder / "rig1.toml")
    assert cfg.sim.scenario == str(rig_folder / "rig1.toml")
    assert cfg.can.dbc == rig_folder / "rig.dbc"
    assert cfg.safety.fault_file == str(rig_folder / "state" / "rig.fault")
    assert cfg.rig.runs_dir == str(rig_folder / "runs")
    assert program_folders(cfg) == (rig_folder / "programs", rig_folder / "drives")


def test_a_config_named_by_a_relative_path_reads_its_files_from_its_folder(rig_folder: Path) -> None:
    os.chdir(rig_folder.parent)
    cfg = load_config(Path(rig_folder.name) / "rig.toml")
    assert Path(cfg.control.model) == rig_folder / "rig1.toml"
    assert Path(cfg.control.model).is_absolute()  # still the same file after a change of directory


def test_names_stay_shipped_and_absolute_paths_stay_as_given(tmp_path: Path) -> None:
    shipped_tuned = config_dir() / "gains" / "tuned.toml"
    f = tmp_path / "c.toml"
    f.write_text(f'[control]\nmodel = "paper"\ngains = "{shipped_tuned}"\n[safety]\nfault_file = ""\n')
    cfg = load_config(f)
    assert (cfg.control.model, cfg.model.name) == ("paper", "paper")
    assert cfg.control.gains == str(shipped_tuned)
    assert cfg.safety.fault_file == "" and cfg.rig.runs_dir == "" and cfg.can.dbc == config_dir() / "hild.dbc"


def test_a_missing_relative_file_is_named_in_the_config_folder(rig_folder: Path) -> None:
    (rig_folder / "rig1.toml").unlink()
    with pytest.raises(ConfigError) as err:
        load_config(rig_folder / "rig.toml")
    assert f"scenario file {str(rig_folder / 'rig1.toml')!r} does not exist" in str(err.value)


def test_every_path_key_is_joined_and_nothing_else() -> None:
    folder = Path("/etc/hild")
    raw: dict[str, dict[str, object]] = {}
    for section, key in PATH_KEYS:
        raw.setdefault(section, {})[key] = f"sub/{key}.x"
    for section, key in NAME_OR_PATH_KEYS:
        raw.setdefault(section, {})[key] = "realistic"  # a shipped name
    raw["rig"]["name"] = "sub/not-a-path"
    raw["remote"]["tls_ca"] = 7  # not a string: left for the model to refuse by its own value
    raw["safety"]["fault_file"] = "x" * 5000  # too long: the same
    paths_beside(raw, folder)
    for section, key in PATH_KEYS:
        if (section, key) not in (("remote", "tls_ca"), ("safety", "fault_file")):
            assert raw[section][key] == f"/etc/hild/sub/{key}.x"
    assert all(raw[s][k] == "realistic" for s, k in NAME_OR_PATH_KEYS)
    left = (raw["rig"]["name"], raw["remote"]["tls_ca"], raw["safety"]["fault_file"])
    assert left == ("sub/not-a-path", 7, "x" * 5000)
    raw = {"control": "not a table", "sim": {"scenario": "/abs/plant.toml"}}
    paths_beside(raw, folder)
    assert raw == {"control": "not a table", "sim": {"scenario": "/abs/plant.toml"}}


@pytest.mark.parametrize(
    ("section", "key"), [("rig", "runs_dir"), ("rig", "programs_dir"), ("rig", "drive_dir"), ("safety", "fault_file")]
)
def test_a_path_with_a_nul_character_is_refused_by_the_config_check_naming_its_key(
    tmp_path: Path, section: str, key: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """TOML writes a NUL as \\u0000; no file name holds one (the OS calls refuse it with a ValueError), so such a
    path passed the check and ended the daemon's start (a fault file's probe, the runs folder, a program's folder)
    in a traceback. It is refused where the config is checked, by key, as any other bad value."""
    from hild.cli import main

    f = tmp_path / "c.toml"
    f.write_text(f'[{section}]\n{key} = "state/x\\u0000y"\n')
    assert main(["check-config", str(f)]) == 2
    err = capsys.readouterr().err
    assert f"{section}.{key} = " in err and "NUL" in err and "Traceback" not in err, err


def test_a_command_line_path_is_read_from_the_working_directory(rig_folder: Path) -> None:
    """``hild sim --scenario plant.toml`` names a file where the operator stands, not beside the config."""
    shutil.copy(config_dir() / "scenarios" / "realistic.toml", Path.cwd() / "plant.toml")
    argv = ["sim", "--config", str(rig_folder / "rig.toml"), "--scenario", "plant.toml", "--duration", "1"]
    cfg = config_from_args(build_parser(load="sim").parse_args(argv))
    assert cfg.sim.scenario == "plant.toml"
    assert cfg.control.model == str(rig_folder / "rig1.toml")


def test_check_config_from_the_root_directory(rig_folder: Path) -> None:
    """As systemd runs it: the working directory is ``/``."""
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    env["PYTHONPATH"] = str(ROOT)
    proc = subprocess.run(
        [sys.executable, "-m", "hild", "check-config", str(rig_folder / "rig.toml")],
        cwd="/", env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert f"{rig_folder / 'rig.toml'}: ok" in proc.stdout + proc.stderr


def test_hild_sim_the_emulator_reads_its_configs_paths_beside_the_config_too(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``hild-sim --config`` loads ``[can]`` and ``[sim]`` itself: a relative ``sim.scenario`` is the file beside
    the config, as ``hild run`` reads the same config."""
    from hild.cli.emulator import read_config

    rig = tmp_path / "rig"
    rig.mkdir()
    (rig / "plant.toml").write_text((config_dir() / "scenarios" / "realistic.toml").read_text())
    (rig / "emu.toml").write_text('[sim]\nscenario = "plant.toml"\n')
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    _can, sim, _source = read_config(str(rig / "emu.toml"))
    assert sim.scenario == str(rig / "plant.toml")


def test_an_excitation_configs_gain_set_path_is_read_from_its_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``[excite] gains = "rig1-gains.toml"`` is the file beside the excitation config, as a daemon config's
    ``control.gains`` is: not one in whatever folder ``hild excite`` was started from (``--check`` passed, then
    ``--simulate`` or ``--sim`` failed after the plan, or took another file of that name)."""
    from hild.commission.config import load_config as load_excite
    from hild.commission.experiment import safe_controller
    from hild.model.scenario import load_scenario

    rig = tmp_path / "rig"
    rig.mkdir()
    shutil.copy(config_dir() / "gains" / "tuned.toml", rig / "rig1-gains.toml")
    text = (config_dir() / "excite.toml").read_text()
    assert 'gains = "tuned"' in text
    (rig / "excite.toml").write_text(text.replace('gains = "tuned"', 'gains = "rig1-gains.toml"'))
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    v = load_excite(rig / "excite.toml").values
    assert v["gains"] == str(rig / "rig1-gains.toml")
    sc = load_scenario("realistic")
    safe_controller(v["controller"], v["gains"], v["gain_scale"], sc.nominal, sc.rate)  # loads that file
    assert load_excite("excite").values["gains"] == "tuned"  # a name stays a shipped gain set


def test_hild_sim_of_a_rigs_config_keeps_none_of_the_rigs_records(tmp_path: Path) -> None:
    """A rig's config rehearsed in ``hild sim``: its faults do not latch the rig, its reset could not clear the
    rig's latch, and its program runs do not join the rig's (where a resume would count them as the specimen's).
    The same keys in a config on the virtual bus are kept: that is how the restart interlock is rehearsed."""
    from hild.app.embedded import simulate_in_loop
    from hild.model.scenario import load_scenario
    from sim_target.faults import parse_fault
    from tests.fakeclock import FakeClock

    state, runs = tmp_path / "state", tmp_path / "runs"
    state.mkdir()
    text = (config_dir() / "rig.toml").read_text()
    for old, new in (("/var/lib/hild/rig1.fault", str(state / "rig1.fault")), ("/var/lib/hild/runs", str(runs))):
        assert text.count(old) == 1
        text = text.replace(old, new)
    rig = tmp_path / "rig.toml"
    rig.write_text(text)
    assert load_config(rig).safety.fault_file == str(state / "rig1.fault")  # the rig's own, where it runs
    cfg = config_from_args(build_parser(load="sim").parse_args(["sim", "--config", str(rig), "--duration", "1"]))
    assert (cfg.can.interface, cfg.safety.fault_file, cfg.rig.runs_dir) == ("virtual", "", "")
    from hild.cli.excite import _daemon_config

    excite = _daemon_config(build_parser(load="excite").parse_args(["excite", "--sim", "--config", str(rig)]), "sim")
    assert (excite.can.interface, excite.safety.fault_file, excite.rig.runs_dir) == ("virtual", "", "")
    clock = FakeClock(read_cost_ns=2_000, keep_sleeps=False)
    run = simulate_in_loop(cfg, load_scenario(cfg.sim.scenario), faults=[parse_fault("silent:position:at=0.1")],
                           clock=clock, sleep=clock.sleep)  # fmt: skip
    assert run.report.fault == "POSITION_STALE"
    assert list(state.iterdir()) == [] and not runs.exists()  # no latch, no run file, no runs
    sim = tmp_path / "sim.toml"
    sim.write_text((config_dir() / "sim.toml").read_text().replace("[safety]\n", f"[safety]\nfault_file = "
                                                                   f"{str(state / 'sim.fault')!r}\n", 1))  # fmt: skip
    cfg = config_from_args(build_parser(load="sim").parse_args(["sim", "--config", str(sim), "--duration", "1"]))
    assert cfg.safety.fault_file == str(state / "sim.fault")
