"""``hild identify``: estimate the plant's parameters from a recording and write them as a nominal model."""

from __future__ import annotations

import argparse
import json
import stat
import sys
from pathlib import Path

from hild import extras
from hild.cli.common import Progress, bounded_float, check_output, write_output
from hild.commission.identify import METHODS, IdentifyOptions, identify
from hild.commission.model import model_toml
from hild.commission.plot import plot_identification
from hild.commission.recording import read_recording
from hild.commission.report import estimate_rows, estimate_table, fit_table, summary
from hild.errors import ConfigError
from hild.model.params import PlantParams
from hild.model.scenario import load_nominal_file, load_scenario


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "identify",
        help="estimate the plant (m, B, K, flow gain, beta_e/V_t, C_t, valve lag, noise, and a specimen's "
        "stiffness when the recording has the load cell's force) from a recording",
        description="Identify the plant from a recording (.csv, .parquet, candump .log with --dbc, .rrd): "
        "checks "
        "it, fits the motion equation by equation error and the pressure parameters by output error on the "
        "simulated response, estimates the noise (and, with a force column f_N, the specimen's stiffness, "
        "damping and softening), and writes a model file whose [nominal] table (and [specimen]) scenarios and "
        "controllers read.",
    )
    p.add_argument("recording", type=Path, metavar="RECORDING")
    p.add_argument(
        "--nominal",
        default=None,
        metavar="SCENARIO|FILE",
        help="where A, V_t, rho, w, k_sv and u_max come from: a scenario's nominal model or a file with "
        "a [nominal] table (default: the project's parameter set)",
    )
    p.add_argument(
        "--mass",
        type=bounded_float(0.0, 1e5, "kg"),
        default=None,
        metavar="KG",
        help="the moving mass, if known (at most 1e5)",
    )
    p.add_argument(
        "--supply-pressure",
        type=bounded_float(0.0, 1e8, "Pa"),
        default=None,
        metavar="PA",
        help="the supply pressure, if known, at most 1e8 (default: the median of p1 + p2)",
    )
    p.add_argument(
        "--method",
        choices=METHODS,
        default="combined",
        help="combined (default): motion by equation error, pressure by output error; ee; oe",
    )
    p.add_argument(
        "--segment",
        type=bounded_float(0.0, 600.0, "s"),
        default=1.0,
        metavar="S",
        help="segment length of the simulated response [s], at most 600 (default: 1)",
    )
    p.add_argument(
        "--accept-poor-fit",
        action="store_true",
        help="keep a model whose simulated position misses the recording by more than 20%% rms",
    )
    p.add_argument("--dbc", type=Path, default=None, metavar="DBC", help="DBC for a candump .log recording")
    p.add_argument(
        "--rig", default=None, metavar="NAME", help="rig whose telemetry to read from an .rrd holding several"
    )
    p.add_argument("--out", type=Path, default=None, metavar="MODEL.toml", help="write the model file")
    p.add_argument("--plot", type=Path, default=None, metavar="FIT.png", help="measured against model response")
    p.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the estimates as JSON")
    p.add_argument(
        "--truth",
        default=None,
        metavar="SCENARIO",
        help="compare with a scenario's true plant and noise (for simulated recordings)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def _base(spec: str | None) -> PlantParams:
    if spec is None:
        return PlantParams()
    path = Path(spec)
    if path.is_file():
        return load_nominal_file(path)
    return load_scenario(spec).nominal


#: Largest recording read [bytes]: reading one takes about twice its size in memory (a 1 GB CSV: 2.2 GB); 256 MiB
#: is about an hour at 1 kHz as CSV (time, command, position, P1, P2) and ~20 min as a candump log. Longer
#: recordings: Parquet (compressed), or several shorter ones.
MAX_RECORDING_BYTES = 256 * 2**20


def check_recording_file(path: Path) -> None:
    """:class:`ConfigError` unless ``path`` is a regular file of at most :data:`MAX_RECORDING_BYTES` (a FIFO or
    a device is not opened; an oversized file is not read)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return  # the reader names it ("does not exist")
    except OSError as err:
        raise ConfigError(f"recording {path}: cannot be read: {err.strerror}") from err
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"recording {path}: not a regular file (a FIFO, a device or a directory is not read)")
    if st.st_size > MAX_RECORDING_BYTES:
        raise ConfigError(
            f"recording {path}: {st.st_size} bytes, more than the {MAX_RECORDING_BYTES // 2**20} MiB bound of a "
            "recording (reading one takes about twice its size in memory): record as Parquet, or shorter runs"
        )


def run(args: argparse.Namespace) -> int:
    for opt, suffix in (("out", ".toml"), ("plot", ".png"), ("json", ".json")):
        check_output(f"--{opt}", getattr(args, opt), (suffix,))
    if args.plot is not None:
        extras.require("--plot", "commission", ("matplotlib",))
    kind = args.recording.suffix.lower()
    if kind in (".parquet", ".rrd"):
        extras.require(f"a {kind} recording", "commission", ("pyarrow",) if kind == ".parquet" else ("rerun",))
    options: dict[str, object] = {"dbc": args.dbc} if args.dbc is not None else {}
    if args.rig is not None:
        if args.recording.suffix.lower() != ".rrd":
            raise ConfigError(f"--rig {args.rig}: only for an .rrd recording, not {args.recording.name}")
        options["rig"] = args.rig
    check_recording_file(args.recording)
    rec = read_recording(args.recording, **options)
    base = _base(args.nominal)
    progress = Progress(1, "identify", quiet=args.quiet)
    ident = identify(
        rec,
        base,
        IdentifyOptions(
            method=args.method,
            mass=args.mass,
            supply_pressure=args.supply_pressure,
            max_nrmse_y=None if args.accept_poor_fit else 0.2,
            segment_s=args.segment,
        ),
        progress=lambda what: progress.show(what),
    )
    progress.advance("done")
    progress.close()
    truth = noise = truth_specimen = None
    if args.truth is not None:
        sc = load_scenario(args.truth)
        truth, truth_specimen = sc.truth, sc.specimen
        noise = {"position": sc.noise.position, "input": sc.noise.input, "pressure": sc.noise.pressure}
    rows = estimate_rows(ident, truth, noise, truth_specimen)
    print(f"{ident.source}: {ident.samples} samples at {ident.rate:g} Hz, method {ident.method}, {ident.wall_s:.1f} s")
    print(estimate_table(rows))
    print()
    print("fit on the simulated response (segments from the measured state):")
    print(fit_table(ident))
    snr = ", ".join(f"{k} {v[0]:.3g} / {v[1]:.3g}" for k, v in ident.snr.items())
    print(f"excitation per band, SNR of position / load pressure: {snr}")
    if ident.specimen is not None:
        fs = ident.specimen
        kept = [n for n, key in (("damping", "specimen_c"), ("softening", "specimen_softening")) if fs.resolved(key)]
        print(
            f"specimen from the load cell's force: k_s {fs.k:.6g} N/m, residual {fs.nrmse_force:.3g} of the force "
            f"rms; in the model: stiffness{''.join(', ' + n for n in kept)} (a term whose interval holds 0 is "
            "left out)"
        )
    if args.out is not None:
        write_output("--out", args.out, model_toml(ident, f"identified from {args.recording.name}"))
        print(f"wrote {args.out}", file=sys.stderr)
    if args.plot is not None:
        plot_identification(ident, rec, args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    if args.json is not None:
        write_output("--json", args.json, json.dumps(summary(ident) | {"rows": rows}, indent=2, default=float) + "\n")
    return 0
