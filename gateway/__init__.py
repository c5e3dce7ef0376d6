"""apu-gateway: a CAN-bus gateway for gas turbine APUs.

Frames in (python-can), decoded through the DBC (cantools), estimated by an EKF,
diagnosed by a recursive Bayesian classifier, fault codes out (J1939 DM1), and
everything recorded to MCAP. See README.md for the layout.
"""

__version__ = "0.1.0"
