"""JAX kernels of bigrasp: vmapped MJX tasks and jitted learners."""
