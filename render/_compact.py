"""Work on the points that need it: compaction into fixed-size chunks.

Under jit every array has a static shape, so "only the points that need the
expensive kernel" is done by gathering their indices to the front (a prefix
sum, no sort), running the kernel over fixed-size chunks of them, and
skipping the chunks past the last needed point with a conditional (and
the whole of it where no point needs the kernel). The
conditional's predicate depends on the primal values only, so it stays a
conditional under ``vmap`` of tangents (``jax.jvp`` per direction).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def compacted_map(need, kernel, chunk, dtype):
    """kernel(rows) over the indices of the points where ``need``, in chunks
    of ``chunk`` rows; 0 elsewhere. (N,) -> (N,).

    Args:
        need: (N,) bool.
        kernel: function of int indices (chunk,) returning (chunk,) values;
            the empty slots of the last chunk repeat a needed point.
        chunk: rows per kernel call (static).
        dtype: the result's dtype.
    """
    n = need.shape[0]
    chunk = max(1, min(chunk, n))
    chunks = -(-n // chunk)
    slots = chunks * chunk

    def compacted():
        position = jnp.cumsum(need.astype(jnp.int32)) - 1
        count = position[-1] + 1
        first = jnp.argmax(need).astype(jnp.int32)
        order = jnp.full(slots, first, jnp.int32).at[jnp.where(need, position, slots)].set(
            jnp.arange(n, dtype=jnp.int32), mode="drop")

        def body(args):
            index, rows = args
            return jax.lax.cond(index * chunk < count, lambda: kernel(rows), lambda: jnp.zeros(chunk, dtype))

        values = jax.lax.map(body, (jnp.arange(chunks, dtype=jnp.int32), order.reshape(chunks, chunk)))
        # Back to the points by a gather (cheaper than a scatter on the CPU).
        return jnp.where(need, values.reshape(slots)[jnp.clip(position, 0, slots - 1)], 0.0)

    return jax.lax.cond(jnp.any(need), compacted, lambda: jnp.zeros(n, dtype))
