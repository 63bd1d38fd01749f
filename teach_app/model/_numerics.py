"""The speed tricks of the learning core, in one place, each with why it is there.

Every trick here keeps results equal (to the last bit, or below what float64 resolves) and was
measured before it was kept; ``docs/performance.md`` has the numbers.

- **Undispatched numpy calls** (:data:`dot`, :data:`copyto`): numpy's ``__array_function__``
  dispatch (NEP 18) is a Python-level step of about 0.1 us per call, as much as the product
  itself on the tiny arrays of a recursion step or a control step, which run hundreds of times
  a fit or a rollout. The ``_implementation`` attribute is numpy's own undispatched function;
  where a numpy build lacks it the dispatched function is used. Pass ``out`` positionally
  (keyword parsing costs per call too).
- **Flushing** (:data:`FLUSH`, :func:`flushed_exp`, :func:`flush`): transition entries, scaled
  emissions and posteriors below ``FLUSH`` cannot matter at float64 precision; products of them
  would decay into subnormal numbers, on which the recursion's and the M-step's matmuls crawl
  (measured: late iterations 25% slower, the moments 5x). ``exp`` itself is about 10x slower on
  ``-inf`` and on arguments whose result underflows, so arguments are clamped just below the
  flush level first. The flush is a multiply by the mask: masked assignments (``putmask``,
  ``copyto(where=)``) are several times slower on such irregular masks.
- **Small products** (:data:`SMALL_PRODUCT`): OpenBLAS computes products of at most 10^6
  multiply-adds with its small-matrix kernels, which skip copying (packing) the operands. The
  features' products (a few states, ~100 features, many samples) are nearly twice as fast in
  blocks of samples of at most this size.
"""

from __future__ import annotations

import numpy as np

#: ``np.dot(a, b, out)`` without the NEP 18 dispatch.
dot = getattr(np.dot, "_implementation", np.dot)
#: ``np.copyto(dst, src)`` without the NEP 18 dispatch.
copyto = getattr(np.copyto, "_implementation", np.copyto)

#: Entries of a transition matrix, of a scaled emission (relative to the sample's best state)
#: or of a posterior below this are set to zero.
FLUSH = 1e-100
LOG_FLUSH = float(np.log(FLUSH))

#: Multiply-adds of the largest product OpenBLAS runs with its small-matrix kernels.
SMALL_PRODUCT = 1_000_000


def flushed_exp(log_values: np.ndarray) -> np.ndarray:
    """``exp`` in place of ``log_values`` (values <= 0), entries below :data:`FLUSH` set to zero."""
    np.maximum(log_values, LOG_FLUSH - 1.0, out=log_values)
    np.exp(log_values, out=log_values)
    return flush(log_values)


def flush(values: np.ndarray) -> np.ndarray:
    """Entries of ``values`` below :data:`FLUSH` set to zero, in place."""
    return np.multiply(values, values >= FLUSH, out=values)
