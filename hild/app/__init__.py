"""Composition: the start-up path, the embedded hild sim run, commissioning runs through the daemon."""
