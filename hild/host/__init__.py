"""The host: real-time set-up, host check, systemd notify, signals, the fault latch."""
