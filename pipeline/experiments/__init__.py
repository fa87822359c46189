"""Measurements of the whole: the quality table, the renderer benchmarks (``dist-bench``) and
what they need (a decoder fitted to an analytic field)."""
