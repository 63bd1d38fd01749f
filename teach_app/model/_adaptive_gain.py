"""The adaptive position gain of the extended controller (docs/method.md section 3).

The gain is ``kP = kp_max * fraction``, the fraction growing from 0 where a state explains the
position best to 1 where the model explains it worst: it follows the log-likelihood
``L(x) = max_k log N(x; mu_k^x, Sigma_k^x)`` within its range over the workspace, as
``clip((L_top - L(x)) / R, 0, 1)``. Two shapes (``Reproducer(gain=...)``):

- "paper": ``L_top = L_max``, ``R = L_max - L_min``, W the demonstrations' box (the states'
  2-sigma boxes) enlarged by half per axis;
- "margin" (the default with one model, docs/peers.md): ``L_top = L_max - GAIN_MARGIN`` (no
  pull within two standard deviations of the best state: the demonstrations' own spread is
  not an error), ``R = GAIN_REACH (L_max - L_min)``, W the box of the states' centres (the
  region the demonstrations cover). The paper's form made the gain 0.3 % of ``kp_max`` half a
  second after a 5 cm push (13 of 24 pushed reaches never came back within 1 cm).

Both cost the same per step: ``L_top`` and ``1 / R`` are two constants of the bank.
"""

from __future__ import annotations

import numpy as np

from teach_app.model.gaussian import LOG_2PI, precision_cholesky
from teach_app.model.hmm import HMM

#: The default shape with one model. With landmark frames each frame keeps "paper" (measured:
#: the margin gain passes A up to 3.2 cm off in the first 5 layouts of ``bench fidelity``,
#: against 1.2 cm).
GAIN = "margin"
#: 2 nats: a position two standard deviations from the best state's centre.
GAIN_MARGIN = 2.0
#: A quarter: the measured balance of LASA's shapes (a weak pull near the data) and a push's
#: recovery (a strong one off it); docs/peers.md has the variants.
GAIN_REACH = 0.25


def log_likelihood_range(model: HMM, pos: list[int], workspace: tuple[np.ndarray, np.ndarray] | None,
                         gain: str = GAIN, n_samples: int = 4096) -> tuple[float, float]:
    """``(L_min, L_max)`` of L(x) = max_k log N(x; mu_k^x, Sigma_k^x): L_max at the best state's
    centre, L_min over the workspace box (corners plus a seeded uniform sample); by default the
    box of ``gain``'s shape (see the module's docstring)."""
    mu = model.means[:, pos]
    cov = model.covs[:, pos][:, :, pos]
    prec, log_det = precision_cholesky(cov)
    log_norm = log_det - 0.5 * len(pos) * LOG_2PI
    if workspace is None and gain == "margin":
        lo, hi = mu.min(0), mu.max(0)
    elif workspace is None:
        # The demonstrations' box, approximated by the states' 2-sigma boxes, enlarged by half
        # its size per axis (docs/method.md section 3).
        sd = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
        lo, hi = (mu - 2 * sd).min(0), (mu + 2 * sd).max(0)
        lo, hi = lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo)
    else:
        lo, hi = (np.asarray(w, dtype=np.float64) for w in workspace)
    p = len(pos)
    corners = lo + (hi - lo) * ((np.arange(2 ** p)[:, None] >> np.arange(p)) & 1)
    inside = lo + (hi - lo) * np.random.default_rng(0).random((n_samples, p))
    pts = np.concatenate([corners, inside])
    # Whitened per state, (x - mu_k) L_k, for every state in one matmul.
    k = len(mu)
    z = pts @ prec.transpose(1, 0, 2).reshape(p, k * p)
    z -= np.einsum("kp,kpq->kq", mu, prec).reshape(-1)
    z *= z
    like = (log_norm - 0.5 * (z @ np.repeat(np.eye(k), p, axis=0))).max(1)  # (sums per state)
    return float(like.min()), float(log_norm.max())


def gain_fraction(l_top: float, inv_range: float, like: np.ndarray) -> np.ndarray:
    """``(L_top - L(x)) / R`` clipped to [0, 1] for ``like = L(x) (B,)``, with
    ``inv_range = 1 / R``: 0 on a state's centre, 1 far away."""
    fraction = (l_top - like) * inv_range
    return np.minimum(np.maximum(fraction, 0.0, out=fraction), 1.0, out=fraction)
