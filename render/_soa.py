"""Vector helpers for the component-first layout used in the hot loops.

A vector field over N points is an array of shape (3, N) (or (3, ...)):
component k of every point is the contiguous array ``v[k]``. XLA on CPU
vectorises these element-wise expressions far better than the same maths on
(N, 3) arrays, whose minor axis of 3 defeats SIMD (measured ~5x on an edge
sum). A constant vector of shape (3,) mixes freely with a field in
:func:`dot` and :func:`cross`; to scale a constant direction by a field use
:func:`along`, since ``s * n`` would broadcast the wrong axes.
"""

from __future__ import annotations

import jax.numpy as jnp


def dot(a, b):
    """a . b over the leading component axis."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    """a x b over the leading component axis, shape (3, ...)."""
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def along(s, n):
    """The field s * n: scalar field s (...) times a direction n (3,) or (3, ...)."""
    return jnp.stack([s * n[0], s * n[1], s * n[2]])


def column(v):
    """A constant vector (3,) as a field of shape (3, 1) that broadcasts over points."""
    return jnp.asarray(v)[:, None]
