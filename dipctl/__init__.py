"""dipctl: explicit MPC vs LQR for the double inverted pendulum on a cart."""

__version__ = "0.1.0"
