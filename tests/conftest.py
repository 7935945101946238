"""Accuracy is checked in float64; tests that check float32 behaviour ask for it explicitly.
Commands run in-process keep off the user's compilation cache (test_compilation points one at
a temporary folder)."""

import os

import jax

jax.config.update("jax_enable_x64", True)
os.environ["JAXPOSE_COMPILE_CACHE"] = "off"
