"""Learning from a session: per-frame training data, the fit, the background worker.

:mod:`teach_app.learning.training_data` (each demonstration in each landmark's frame),
:mod:`teach_app.learning.fitting` (the pure fit: one model per frame, K by selection or fixed;
``fit_session`` also stores the models in the session),
:mod:`teach_app.learning.worker` (:class:`Learner`: the fit in a spawn process, with progress
and cancellation).
"""

from __future__ import annotations

from teach_app.learning.fitting import FitCancelled, FitResult, fit_frames, fit_session, store_results
from teach_app.learning.worker import Learner

__all__ = ["FitCancelled", "FitResult", "Learner", "fit_frames", "fit_session", "store_results"]
