"""TTSA3R / CUT3R in JAX."""
