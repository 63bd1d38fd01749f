"""The start state of a reproduction given only part of it (docs/method.md 3).

A reproduction starts from a point the person gives: a position. An orientation model (the
WAM's racket, P = 6) needs a whole start state, position and orientation. The hand's
orientation as the robot happens to stand is no good choice: after a stroke that turned the
racket the hand holds the stroke's *end* orientation, and a start that combines the start
position with the end orientation lies where no demonstration ever was. The orientation
dimensions of such a model are narrow (a few milliradians where the teacher held the face
still), so the forward variable takes that start for a state near the end, the start offset
carries the whole difference, and the reproduction ends centimetres away or never comes to
rest (measured on scripted drags: up to 22 cm; docs/method.md 3).

:func:`expected_start` completes the given coordinates with what the model expects there: the
Gaussian mixture regression of the other position coordinates on the given ones, over the
states weighted by their initial probabilities times the density of the given coordinates (the
states where demonstrations start; a state with no initial probability counts only where no
start state is near, with a floor of :data:`_MIN_PRIOR`). Each state's regression is followed
at most :data:`MAX_SIGMAS` standard deviations from its centre: beyond, it extrapolates
(measured: 2.4 rad of turn for a start 11 cm from the demonstrations' starts; with the cap
0.4 rad). The plain state means would not do: the start state spans the first part of a turn,
and its mean orientation is 0.18 rad from the demonstrations' start orientation (measured),
which brought some reproductions 1 cm farther from the demonstration's end. So a reproduction
from a demonstration's start position starts with nearly that demonstration's orientation
(within 0.02-0.12 rad, measured), and one from elsewhere with the orientation the
demonstrations had nearby.
"""

from __future__ import annotations

import numpy as np

from teach_app.model.control import Reproducer
from teach_app.model.gaussian import log_density_prec, normalise_log, precision_cholesky, regression
from teach_app.model.hmm import HMM

#: The regression is followed this many standard deviations of a state's given coordinates
#: from its centre, no farther (a far start gets the orientation of the nearest such point).
MAX_SIGMAS = 2.0
#: Initial probabilities below this share of the largest are no start state (log of zero).
_MIN_PRIOR = 1e-12


def world_model(reproducer: Reproducer) -> HMM:
    """The (first) model the reproducer steps on, with its states in world coordinates."""
    if reproducer.fused is not None:
        return reproducer.fused.world
    name, model = next(iter(reproducer.models.items()))
    return reproducer.frames[name].model_to_world(model, reproducer.pos_dims, reproducer.vel_dims)


def expected_start(reproducer: Reproducer, given: np.ndarray) -> np.ndarray:
    """``(P,)`` or ``(B, P)`` start states whose first ``G`` position coordinates are ``given
    (G,)`` or ``(B, G)`` (world; e.g. the position, m) and whose other ``P - G`` are the
    regression on them of the reproducer's (first) model over its start states (e.g. rotation
    vectors, rad, in the model's coordinates; see the module docstring). ``ValueError`` unless
    ``0 < G <= P``; ``G = P`` returns a copy of ``given``."""
    given = np.asarray(given, dtype=np.float64)
    single = given.ndim == 1
    x = np.atleast_2d(given)
    pos = list(reproducer.pos_dims)
    g = x.shape[1]
    if not 0 < g <= len(pos):
        raise ValueError(f"give 1 to {len(pos)} start coordinates, got {g}")
    if g == len(pos):
        return given.copy()
    model = world_model(reproducer)
    in_dims, out_dims = pos[:g], pos[g:]
    priors = np.asarray(model.priors, dtype=np.float64)
    log_prior = np.log(np.maximum(priors, _MIN_PRIOR * priors.max()))
    mu = model.means[:, in_dims]
    prec, log_det = precision_cholesky(model.covs[:, in_dims][:, :, in_dims])  # (one factorisation for both)
    weights, _ = normalise_log(log_prior[None] + log_density_prec(x, mu, prec, log_det))  # (B, K)
    a, b, _ = regression(model.means, model.covs, in_dims, out_dims)
    d = x[:, None, :] - mu[None]  # (B, K, G)
    m = np.linalg.norm(np.einsum("nkg,kgh->nkh", d, prec), axis=-1)  # (B, K) Mahalanobis
    near = mu[None] + d * np.minimum(1.0, MAX_SIGMAS / np.maximum(m, 1e-300))[..., None]
    rest = np.einsum("nk,nko->no", weights, np.einsum("koi,nki->nko", a, near) + b[None])
    out = np.hstack([x, rest])
    return out[0] if single else out
