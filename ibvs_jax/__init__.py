"""ibvs_jax: a differentiable JAX simulator of direct IBVS contour following."""

__version__ = "0.1.0"
