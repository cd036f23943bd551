"""Benchmarks behind ``daisyd bench``, one module each."""
