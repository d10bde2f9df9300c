"""A PNG of the Rerun viewer showing a live ``hild sim --telemetry`` run, made without a screen.

Starts, each by its own handle: a headless Rerun viewer bound to 127.0.0.1 (software rendering through
Mesa's llvmpipe/lavapipe Vulkan driver: ``apt-get install mesa-vulkan-drivers``), the daemon against the
embedded emulator (``hild sim --telemetry --rig sim1``, the realistic scenario's sine under ESO-BSMC, waiting
for its first subscriber), and ``hild view`` streaming to the viewer. While the run is live it asks the viewer
for a screenshot. The viewer gets a HOME of its own with analytics disabled. If the viewer cannot render, the
same rows (collected here over Zenoh) are drawn with matplotlib instead and the script says so.

    python benchmarks/rerun_screenshot.py --out docs/rerun-view.png
    python benchmarks/rerun_screenshot.py --sim-args "--trajectory step --controller pid"
"""

from __future__ import annotations

import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.harness import parser  # noqa: E402
from hild.telemetry.config import zenoh_config  # noqa: E402
from hild.telemetry.schema import decode_batch  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def end(p: subprocess.Popen[bytes] | None) -> None:
    """End a process this script started, and its children (the rerun wrapper starts the real binary)."""
    if p is None or p.poll() is not None:
        return
    try:
        import psutil

        kids = psutil.Process(p.pid).children(recursive=True)
    except Exception:  # psutil missing or the process already gone
        kids = []
    p.terminate()
    for k in kids:
        k.terminate()
    try:
        p.wait(timeout=10)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
    for k in kids:
        if k.is_running():
            k.kill()


def matplotlib_figure(rows: object, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    r = np.concatenate(rows)  # type: ignore[call-overload]
    t = r["t"]
    fig, ax = plt.subplots(4, 1, figsize=(12, 9), sharex=True)
    ax[0].plot(t, r["yd"] * 1e3, label="yd")
    ax[0].plot(t, r["y"] * 1e3, label="y")
    ax[0].plot(t, r["truth_y"] * 1e3, label="truth y")
    ax[0].set_ylabel("position [mm]")
    ax[1].plot(t, (r["yd"] - r["y"]) * 1e3, label="yd - y")
    ax[1].set_ylabel("error [mm]")
    ax[2].plot(t, r["p1"] * 1e-6, label="p1")
    ax[2].plot(t, r["p2"] * 1e-6, label="p2")
    ax[2].set_ylabel("pressure [MPa]")
    ax[3].plot(t, r["u"], label="u")
    ax[3].set_ylabel("u [V]")
    ax[3].set_xlabel("t [s]")
    for a in ax:
        a.legend(loc="upper right")
        a.grid(True)
    fig.tight_layout()
    fig.savefig(out, dpi=100)


def main(argv: list[str] | None = None) -> int:
    ap = parser(__doc__)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "rerun-view.png")
    ap.add_argument("--seconds", type=float, default=14.0, help="length of the live run (default 14)")
    ap.add_argument("--size", default="1920x1080")
    ap.add_argument("--sim-args", default="", help='more hild sim options, e.g. "--trajectory step"')
    a = ap.parse_args(argv)
    import zenoh

    out = a.out.resolve()
    home = Path(tempfile.mkdtemp(prefix="rerun-home-"))
    env = {"HOME": str(home), "PATH": str(Path(sys.executable).parent) + ":/usr/bin:/bin"}
    rerun = str(Path(sys.executable).with_name("rerun"))
    subprocess.run([rerun, "analytics", "disable"], env=env, check=True, capture_output=True, timeout=60)
    vport, zport = free_port(), free_port()
    url = f"rerun+http://127.0.0.1:{vport}/proxy"
    viewer = producer = hview = None
    rows: list[object] = []
    session = None
    try:
        viewer_cmd = [
            rerun,
            "--headless",
            "--bind",
            "127.0.0.1",
            "--port",
            str(vport),
            "--memory-limit",
            "1GiB",
            "--hide-welcome-screen",
            "--window-size",
            a.size,
        ]
        viewer = subprocess.Popen(viewer_cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        rig_cmd = [sys.executable, "-m", "hild", "sim", "--telemetry", "--rig", "sim1", "--duration", str(a.seconds),
                   "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--wait-subscriber", "60",
                   *shlex.split(a.sim_args)]  # fmt: skip
        producer = subprocess.Popen(rig_cmd, cwd=ROOT, stdout=subprocess.DEVNULL)
        t_end = time.monotonic() + 60
        while not port_open(zport):  # the daemon listens once it is set up, then waits for hild view
            if producer.poll() is not None or time.monotonic() > t_end:
                raise RuntimeError(f"hild sim did not start listening on 127.0.0.1:{zport}")
            time.sleep(0.1)
        view_cmd = [
            sys.executable,
            "-m",
            "hild.telemetry.view",
            "--rig",
            "sim1",
            "--zenoh-connect",
            f"tcp/127.0.0.1:{zport}",
            "--connect",
            url,
            "--duration",
            str(a.seconds + 60),
        ]
        hview = subprocess.Popen(view_cmd, cwd=ROOT, env={**env, "PYTHONPATH": str(ROOT)})
        # hild view must be the subscriber the daemon waits for: listen to the events first, and take the rows
        # (for the matplotlib fallback) only once the loop runs
        session = zenoh.open(zenoh_config("peer", [], [f"tcp/127.0.0.1:{zport}"]))
        events = session.declare_subscriber("hild/sim1/events", zenoh.handlers.FifoChannel(64))
        sub = None
        t_shot = None
        while t_shot is None or time.monotonic() < t_shot:
            if t_shot is None and events.try_recv() is not None:  # the first state change: the loop runs
                t_shot = time.monotonic() + a.seconds - 3.0  # three seconds before it ends
                sub = session.declare_subscriber("hild/sim1/telemetry", zenoh.handlers.FifoChannel(4096))
            while sub is not None and (s := sub.try_recv()) is not None:
                rows.append(decode_batch(s.payload.to_bytes())[1].copy())
            if producer.poll() is not None:
                raise RuntimeError("hild sim ended before the screenshot")
            time.sleep(0.01)
        try:
            from rerun.experimental import ViewerClient

            ViewerClient.connect(url).save_screenshot(str(out))
            print(f"viewer screenshot written to {out}")
        except Exception as err:  # the viewer could not render here
            print(f"the headless viewer gave no screenshot ({err}); drawing the same rows with matplotlib")
            matplotlib_figure(rows, out)
            print(f"matplotlib figure written to {out}")
        producer.wait(timeout=a.seconds + 60)
        hview.send_signal(signal.SIGTERM)
        hview.wait(timeout=30)
    finally:
        for p in (hview, producer, viewer):
            end(p)
        if session is not None:
            session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
