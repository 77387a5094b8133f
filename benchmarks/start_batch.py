"""The benchmarks' shared setup: B episodes at their start poses, stacked as one batch and one state."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def start_batch(ev, eps, pads=None):
    """(batch, state) of `eps` at their start poses, as host NumPy pytrees with a leading batch axis.

    `pads` are the padded shapes (`ev.env.pads`); by default those of `eps` themselves.
    """
    pads = ev.env.pads(eps) if pads is None else pads
    stack = lambda xs: jax.tree.map(lambda *a: np.stack(a), *xs)  # noqa: E731
    items = [jax.device_get(ev.env.load(e, i, pads)) for i, e in enumerate(eps)]
    state = stack([jax.device_get(ev.env.init(jax.tree.map(jnp.asarray, it), 0, i)) for i, it in enumerate(items)])
    return stack(items), state
