"""Remote control through a real daemon: `hild sim` with `[remote]` on (mutual TLS, operators listed) comes up in
standby, an operator's `hild ctl --zenoh-connect ... start` starts it, a viewer's certificate changes nothing, and
the daemon's events name the certificate's common name. Loopback only, multicast scouting off."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from hild.paths import config_dir
from tests.telemetry_support import free_port
from tests.tls_support import Authority

ROOT = Path(__file__).resolve().parents[1]


def _config(tmp_path: Path, port: int) -> tuple[Path, dict[str, Path]]:
    lab = Authority(tmp_path / "lab", "lab-ca")
    rig, op, viewer = lab.issue("localhost", "rig"), lab.issue("op1"), lab.issue("viewer1")
    text = (config_dir() / "sim.toml").read_text().replace("autostart = true", "autostart = false")
    # a rig's soft start: READY leaves the valve null, so the emulated piston drifts under its load for the
    # seconds the operator takes (the viewer's refused try alone waits 2 s), and a start must ramp in from there
    text = text.replace("soft_start = 0.0", "soft_start = 1.0")
    assert "autostart = false" in text and "soft_start = 1.0" in text
    text += (
        f'\n[remote]\nenabled = true\nlisten = ["tls/localhost:{port}"]\ntls_ca = "{lab.path}"\n'
        f'tls_cert = "{rig.cert}"\ntls_key = "{rig.key}"\noperators = ["op1"]\n'
    )
    path = tmp_path / "remote.toml"
    path.write_text(text)
    files = {"ca": lab.path, "op_cert": op.cert, "op_key": op.key, "viewer_cert": viewer.cert, "viewer_key": viewer.key}
    return path, files


def _ctl(
    port: int, files: dict[str, Path], who: str, *command: str, tries: int = 8
) -> subprocess.CompletedProcess[str]:
    """``hild ctl`` over the TLS session; a session that could not be opened at all (the TLS handshake past its
    timeout on a loaded machine: nothing was sent) is tried again, up to ``tries`` times, so that what is
    asserted is the daemon's answer, not the host's load (a viewer's refusal looks the same: it gets one try)."""
    args = ["--zenoh-connect", f"tls/localhost:{port}", "--ca", str(files["ca"]), "--rig", "sim", "--timeout", "4"]
    args += ["--cert", str(files[f"{who}_cert"]), "--key", str(files[f"{who}_key"])]
    for _ in range(tries):
        done = subprocess.run(
            [sys.executable, "-m", "hild", "ctl", *args, *command],
            capture_output=True,
            text=True,
            timeout=60,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            check=False,
        )
        if "Unable to connect" not in done.stdout + done.stderr:
            break
    return done


def test_an_operator_starts_a_standby_daemon_remotely_and_a_viewer_cannot(tmp_path: Path) -> None:
    port = free_port()
    cfg, files = _config(tmp_path, port)
    out = tmp_path / "run.json"
    argv = ["-v", "sim", "--config", str(cfg), "--telemetry", "--duration", "1", "--json", str(out)]
    daemon = subprocess.Popen(
        [sys.executable, "-m", "hild", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        deadline = time.monotonic() + 60
        status = None
        while time.monotonic() < deadline:  # the daemon's session comes up (imports, TLS)
            status = _ctl(port, files, "op", "status")
            if status.returncode == 0 and "READY" in status.stdout:
                break
            time.sleep(0.5)
        assert status is not None and status.returncode == 0 and "READY" in status.stdout, status
        refused = _ctl(port, files, "viewer", "start", tries=1)
        assert refused.returncode == 3  # the access control answers a viewer nothing at all
        started = _ctl(port, files, "op", "start")
        assert started.returncode == 0 and "accepted" in started.stdout, started
        _out, stderr = daemon.communicate(timeout=120)
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait()
    assert daemon.returncode == 0, stderr
    run = json.loads(out.read_text())
    sup = run["supervisor"]
    assert [e["to"] for e in sup["events"]] == ["READY", "ACTIVE", "STOPPED"]
    assert sup["events"][1]["t_s"] > 0.5  # it waited in READY for the operator, not autostart
    assert "cert CN op1 (zenoh)" in stderr  # the journal line of the accepted command names the certificate


def test_remote_off_is_the_default() -> None:
    from hild.daemon.config import load_config

    assert load_config("sim").remote.enabled is False and load_config("rig").remote.enabled is False
