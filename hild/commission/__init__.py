"""Commissioning: excite the axis, identify the plant from the recording, tune the controllers on it."""
