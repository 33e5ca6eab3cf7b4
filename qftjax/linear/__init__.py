"""Linear systems: the transfer-function pytree, discretisation kernels, margins, time responses."""
