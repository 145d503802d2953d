"""simbench: a closed-loop testbed for uncertainty-aware online mapping and motion prediction."""

__version__ = "0.1.0"
