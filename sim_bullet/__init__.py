"""Everything that exists only in simulation: world, dynamics, sensors, scenarios, rendering, benchmark."""

__version__ = "0.1.0"
