"""The pure model: spacecraft, integrator, plant, command generator, adaptive law and the discrete loop.

numpy/scipy, with the per-sample arithmetic in numba kernels (jit.py), no ROS import; built from the typed
configs of model.config. Plant, law and generator share one shape: ``reset()`` and ``update(t_ns, ...)`` at
integer-nanosecond sample times.
"""


class NonFiniteError(ValueError):
    """A non-finite number offered to the model, or one it would have produced (refused, state kept)."""


class ValidityError(ValueError):
    """The plant left the model's stated validity (e.g. |tip deflection| beyond its bound)."""
