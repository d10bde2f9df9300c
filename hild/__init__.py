"""hild: hardware-in-the-loop controller daemon for electro-hydraulic servo actuators."""

__version__ = "0.1.0"
