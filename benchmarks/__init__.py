"""Measurements behind the docs, one module each, sharing helpers as a package.

Run one from the repository root as ``python -m benchmarks.NAME``; each module's docstring
gives its command line.
"""
