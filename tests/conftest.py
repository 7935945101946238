"""Accuracy is checked in float64; tests that check float32 behaviour ask for it explicitly."""

import jax

jax.config.update("jax_enable_x64", True)
