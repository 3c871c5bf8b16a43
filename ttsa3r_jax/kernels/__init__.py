"""Hand-written kernels for backends where XLA has no fused version (built on the user's machine)."""
