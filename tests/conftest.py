"""Tests run in float64 (library code never sets this; the caller does). Float32 paths are
exercised explicitly with float32 inputs."""
import jax

jax.config.update("jax_enable_x64", True)
