"""jsoft: learned soft-tissue dynamics for parametric human bodies, in JAX (after SoftSMPL, EG 2020)."""
from jsoft import body, errors

__version__ = "0.1.0"
__all__ = ["body", "errors"]
