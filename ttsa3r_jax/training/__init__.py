"""Training CUT3R in JAX: the official objective, an optax/orbax trainer, and the trained default model."""
