"""``bench fidelity --suite person``'s reference for "K at the top of the range": what held-out
demonstrations prefer, fitted with HMM's own regularisation (not the selection's)."""

from __future__ import annotations

from teach_app.bench._synthetic import reaching
from teach_app.bench.fidelity import CANDIDATES, HELDOUT, HELDOUT_REG, heldout_preference
from teach_app.model import select_n_states
from teach_app.model.selection import REG


def test_heldout_preference_is_each_held_out_criterions_best_k_at_hmms_own_regularisation():
    demos = reaching(3, seed=4)
    preferred = heldout_preference(demos, 0.01)
    assert set(preferred) == set(HELDOUT) and HELDOUT_REG != REG
    for criterion, k in preferred.items():
        scores = select_n_states(demos, CANDIDATES, criterion=criterion, dt=0.01, reg=HELDOUT_REG)[1]
        assert k == min(scores, key=scores.get) and k in CANDIDATES
