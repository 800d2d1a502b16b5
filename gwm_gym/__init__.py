"""gwm-gym: Gymnasium dream environments driven by a Gaussian World Model."""

__version__ = "0.1.0"
