"""Shape-annotated array types used across parasim_jax (jaxtyping)."""

from jaxtyping import Array, ArrayLike, Bool, Float, Int, PyTree

State = Float[Array, "12"]
"""The 12-state vector ``[u, v, w, p, q, r, phi, theta, psi, X, Y, Z]`` (SI, rad)."""

Vector3 = Float[Array, "3"]
Scalar = Float[Array, ""]

__all__ = ["Array", "ArrayLike", "Bool", "Float", "Int", "PyTree", "State", "Vector3", "Scalar"]
