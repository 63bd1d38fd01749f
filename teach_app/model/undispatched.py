"""numpy functions without their ``__array_function__`` dispatch (NEP 18's ``_implementation``).

The dispatch is a Python-level step of about 0.1 us per call: as much as the product itself
on the tiny arrays of a recursion step or a control step, called hundreds of times a fit or
a rollout. Same results; positional ``out`` (keyword parsing costs per call too).
"""

from __future__ import annotations

import numpy as np

dot = getattr(np.dot, "_implementation", np.dot)
copyto = getattr(np.copyto, "_implementation", np.copyto)
