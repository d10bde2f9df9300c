"""Telemetry of the hild daemon: one row per control cycle to Zenoh, and ``hild view`` to plot it in Rerun.

In the control process: :class:`~hild.telemetry.ring.TelemetryRing` (``write`` one row per cycle) and
:class:`~hild.telemetry.publisher.TelemetryPublisher` (``service`` once per cycle, ``status``, ``event``,
``close`` after the valve is safe). Elsewhere: :mod:`hild.telemetry.view` (the viewer process) and
:func:`hild.telemetry.ingest.write_rrd` (a recording after a run). Importing this package imports neither
Zenoh nor Rerun; the row and batch layout is in :mod:`hild.telemetry.schema` and ``docs/telemetry.md``.
"""
