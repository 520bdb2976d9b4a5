"""Everything that exists only in simulation: world, dynamics, sensors, scenarios, rendering, benchmark."""

__version__ = "0.1.0"


def make_env(scenario, **overrides):
    """The swarm environment of one training area as a PettingZoo ParallelEnv (see `pettingzoo_env`)."""
    from .pettingzoo_env import make_env as _make_env

    return _make_env(scenario, **overrides)
