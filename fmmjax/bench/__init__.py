"""Benchmarks that print tables (``python -m fmmjax bench NAME``); never timed assertions.

:mod:`fmmjax.bench.timing` holds the one timer and the one machine line every table carries.
Nothing in the library or the lab imports from here.
"""
