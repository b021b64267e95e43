"""bigrasp: the `bigrasp-pipeline` command (Rust, via pyo3) over the JAX/MJX kernels."""
