"""JAX kernels of bigrasp: vmapped MJX tasks and jitted learners."""

import os as _os

from jax_kernels import runtime as _runtime

# Before any backend starts (they start lazily, at the first array), so that scripts and
# notebooks that import the kernels without `runtime.configure` get it too.
_os.environ["XLA_FLAGS"] = _runtime._xla_flags_with_cpu_workaround(_os.environ.get("XLA_FLAGS", ""))
