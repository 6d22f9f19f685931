"""Test configuration: float64 everywhere, named tolerances in one place."""

import jax

jax.config.update("jax_enable_x64", True)
