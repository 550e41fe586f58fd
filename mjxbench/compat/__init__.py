"""Narrow shims that let third-party libraries run on the JAX version this project pins."""
