"""Calibration: a type file (model, noise, reference, classifier spreads) from healthy logs of one APU type."""
