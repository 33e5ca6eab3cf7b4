"""Array type aliases shared by ``qftjax``, ``sims`` and ``optimize`` (annotations only).

Names (stable):

* ``ArrayLike`` -- what a function *accepts*: a ``jax.Array``, a NumPy array or scalar, or a
  Python number (``jax.typing.ArrayLike``). Use it for parameters.
* ``Array`` -- what a JAX computation *returns* or a field *holds* once converted (``jax.Array``).
* ``NDArray`` -- a NumPy array (``numpy.typing.NDArray``, generic in its dtype: write
  ``NDArray[np.float64]`` for a precise one, or plain ``NDArray`` for any dtype). Use it for
  host-side data (results, reports, files) that is never traced.

Shape convention: an annotation carries the type only; the shape goes in the docstring (or a
trailing comment) as a tuple of named axes, e.g. ``x: Array`` with "``x``: ``(B, n)``". Common
axis names: ``B`` batch (plants / parameter samples), ``F`` frequencies, ``T`` time samples,
``n`` state dimension, ``k`` polynomial coefficients (highest power first), ``P`` phase grid.
A scalar is ``()``.

Importing this module is cheap: it imports neither JAX nor NumPy. The aliases are defined for
the type checker only; at run time (``from __future__ import annotations`` leaves annotations
unevaluated) they are resolved lazily, on first attribute access, which then imports the library.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from typing import TypeAlias

    import jax
    import jax.typing
    from numpy.typing import NDArray as NDArray

    ArrayLike: TypeAlias = jax.typing.ArrayLike
    Array: TypeAlias = jax.Array
else:
    def __getattr__(name: str):
        # run-time access (typing.get_type_hints, documentation tools): import on first use
        if name == "ArrayLike":
            import jax.typing
            return jax.typing.ArrayLike
        if name == "Array":
            import jax
            return jax.Array
        if name == "NDArray":
            import numpy.typing
            return numpy.typing.NDArray
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = ["ArrayLike", "Array", "NDArray"]
