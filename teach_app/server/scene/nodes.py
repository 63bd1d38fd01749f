"""Placing scene nodes."""

from __future__ import annotations

from typing import Any

import numpy as np

from teach_app.poses import matrix_to_quat


def set_pose(handle: Any, T: np.ndarray) -> None:
    """Place a scene node at the ``(4, 4)`` pose ``T`` (in its parent frame)."""
    handle.wxyz = matrix_to_quat(T[:3, :3])
    handle.position = T[:3, 3]
