"""jaxchute: a differentiable DEM simulator (Hertz contact with tangential history, as LIGGGHTS)
of granular flow down a half-pipe chute, in JAX."""

from jaxchute.config import ConfigError, load_config

__version__ = "0.1.0"
__all__ = ["ConfigError", "load_config", "simulate", "load_results", "configure", "__version__"]


def __getattr__(name):
    # jax loads only when a simulation is asked for, so the CLI's --help and config errors are fast.
    if name == "simulate":
        from jaxchute.engine import simulate

        return simulate
    if name == "configure":
        from jaxchute.runtime import configure

        return configure
    if name == "load_results":
        from jaxchute.results import load_results

        return load_results
    raise AttributeError(name)
