"""Shipped configuration: scenarios, gains, daemon configs, the CAN DBC and the systemd unit."""
