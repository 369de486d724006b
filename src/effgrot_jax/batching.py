"""Applying a function to a large batch in fixed-size chunks (bounded memory, one compiled shape)."""

from __future__ import annotations

from collections.abc import Callable

import jax
import numpy as np


def map_in_chunks(fn: Callable, x, chunk_size: int, pad: bool = True):
    """``fn`` over the rows of ``x`` (N, ...) in chunks of ``min(N, chunk_size)`` rows; outputs
    (a pytree of arrays with a leading row axis) concatenated as numpy arrays.

    ``pad``: the last chunk is padded by repeating its last row, so ``fn`` sees one shape and
    compiles once; the padded rows' outputs are dropped. Only valid when ``fn`` treats rows
    independently (an encoder, queries under query isolation).
    """
    if chunk_size < 1:
        raise ValueError(f"`chunk_size` must be >= 1, got {chunk_size}")
    x = np.asarray(x)
    if len(x) == 0:
        raise ValueError("`x` is empty: nothing to map over")
    size = min(chunk_size, len(x))
    outputs = []
    for start in range(0, len(x), size):
        chunk = x[start : start + size]
        rows = len(chunk)
        if pad and rows < size:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], size - rows, axis=0)])
        outputs.append(jax.tree.map(lambda y, rows=rows: np.asarray(y)[:rows], fn(chunk)))
    return jax.tree.map(lambda *ys: np.concatenate(ys), *outputs)
