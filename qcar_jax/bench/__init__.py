"""Benchmarks of qcar_jax against other ways of doing the same job."""
