"""The start offset of a reproduction (``Reproducer(start_offset=True)``).

Demonstrations started apart stay apart for most of the motion and meet on the goal: their
variability is an offset from the start that shrinks to the goal. A reproduction from a new
start keeps its offset from the model's start (the forward variable's state centres there)
and lets it go in proportion to the distance to the goal still to go under the forward
variable. Everything here is computed once per model or once per rollout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def chain_ends(trans: np.ndarray, finals: np.ndarray | None) -> np.ndarray:
    """``(K,)``: for each state, the state where its chain ends, following the likeliest
    transition to another state until a final state (``HMM.finals``; without them, the
    stickiest state) or a state already visited. Motion alternatives end on their own goals."""
    k = len(trans)
    succ = (trans - np.diag(np.diag(trans))).argmax(1)
    if finals is not None and np.max(finals) > 0:
        final = np.asarray(finals) >= 0.5 * np.max(finals)
    else:
        final = np.diag(trans) >= np.diag(trans).max() - 1e-9
    ends = np.empty(k, dtype=int)
    for i in range(k):
        j, seen = i, {i}
        while not final[j] and succ[j] not in seen:
            j = int(succ[j])
            seen.add(j)
        ends[i] = j
    return ends


def goal_distances(mu_x: np.ndarray, trans: np.ndarray, finals: np.ndarray | None) -> np.ndarray:
    """``(K,)``: each state's centre's distance to the goal of its chain, per axis in units of
    the states' spread (unit-free, and fair to mixed coordinates such as metres and radians)."""
    goals = mu_x[chain_ends(trans, finals)]
    scale = mu_x.std(0) + 1e-12 * (np.abs(mu_x).max() + 1.0)
    return np.linalg.norm((mu_x - goals) / scale, axis=1)


@dataclass
class StartFrame:
    """The start offset of a batch of reproductions (``start_offset``): ``delta (B, P)`` the start
    minus the forward variable's state centres there, ``s (B,)`` the share of it left and
    ``shift = s delta``, ``inv_r0 (B,)`` 1 / the expected distance to the goal at the start."""

    delta: np.ndarray
    s: np.ndarray
    shift: np.ndarray
    inv_r0: np.ndarray

    @classmethod
    def at(cls, bank, x0: np.ndarray, to_goal: np.ndarray) -> StartFrame:
        """At start points ``x0 (B, P)`` of a control bank (``control._StateBank``), with
        :func:`goal_distances` ``to_goal (K,)``."""
        h0 = bank.weights(x0, None)[0]
        delta = x0 - h0 @ bank.mu_x
        return cls(delta=delta, s=np.ones(len(x0)), shift=delta.copy(), inv_r0=1.0 / np.maximum(h0 @ to_goal, 1e-12))
