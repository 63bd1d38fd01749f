"""Tests run with the BLAS threading of the ``teach-app`` command (one thread: see
``teach_app.limit_blas_threads``); it must be set before numpy is first imported."""

import teach_app

teach_app.limit_blas_threads()
