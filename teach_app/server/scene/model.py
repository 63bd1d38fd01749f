"""The model in the scene: one ``/model/<frame>`` node per fitted frame, at its landmark's pose,
holding all K Gaussians of that frame as ellipsoids in one ``/model/<frame>/gaussians`` node."""

from __future__ import annotations

import colorsys
from collections.abc import Mapping
from typing import Any

import numpy as np
import trimesh
import viser

from teach_app.poses import matrix_to_quat
from teach_app.server.scene.nodes import set_pose

#: Ellipsoids are drawn at this many standard deviations.
N_STD = 1.5
#: Opacity of the ellipsoids: all plain, and while a state is lit (the lit one, the others).
OPACITY, LIT, UNLIT = 0.6, 0.95, 0.35
_SPHERE = trimesh.creation.icosphere(subdivisions=2, radius=1.0)


def state_color(i: int) -> tuple[int, int, int]:
    """A distinct RGB colour for state ``i`` (golden-ratio hues, offset from the demos')."""
    r, g, b = colorsys.hsv_to_rgb((0.55 + 0.618034 * i) % 1.0, 0.65, 0.9)
    return int(r * 255), int(g * 255), int(b * 255)


def ellipsoids(means: np.ndarray, covs: np.ndarray, n_std: float = N_STD) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Instance ``positions (K, 3)``, ``wxyzs (K, 4)`` and per-axis ``scales (K, 3)`` that turn a
    unit sphere into the ``n_std`` ellipsoids of ``means (K, 3)``, ``covs (K, 3, 3)``."""
    eigval, eigvec = np.linalg.eigh(0.5 * (covs + np.swapaxes(covs, 1, 2)))
    flip = np.linalg.det(eigvec) < 0
    eigvec[flip, :, 0] *= -1.0  # a proper rotation (det +1)
    return means.copy(), matrix_to_quat(eigvec), n_std * np.sqrt(np.maximum(eigval, 1e-12))


class ModelView:
    """The ``/model/<frame>`` nodes of the shown models (one thread draws them: the modeling worker)."""

    def __init__(self, server: viser.ViserServer) -> None:
        self._server = server
        self._nodes: dict[str, tuple[Any, Any]] = {}  # frame -> (frame node, gaussians node)

    def show(self, models: Mapping[str, Any], poses: Mapping[str, np.ndarray]) -> None:
        """Draw ``models`` (frame -> fitted model with ``means``, ``covs``, ``n_states`` and the
        fit's ``settings["pos_dims"]``), each frame at ``poses[frame] (4, 4)``; others go."""
        scene = self._server.scene
        for frame in [f for f in self._nodes if f not in models]:
            self._remove(frame)
        for frame, r in models.items():
            pos = r.settings.get("pos_dims", [0, 1, 2])[:3]
            positions, wxyzs, scales = ellipsoids(r.means[:, pos], r.covs[:, pos][:, :, pos])
            colors = np.array([state_color(i) for i in range(r.n_states)], dtype=np.uint8)
            self._remove(frame)
            node = scene.add_frame(f"/model/{frame}", show_axes=False)
            set_pose(node, poses[frame])
            mesh = scene.add_batched_meshes_simple(
                f"/model/{frame}/gaussians", vertices=np.asarray(_SPHERE.vertices, dtype=np.float32),
                faces=np.asarray(_SPHERE.faces, dtype=np.uint32), batched_wxyzs=wxyzs.astype(np.float32),
                batched_positions=positions.astype(np.float32), batched_scales=scales.astype(np.float32),
                batched_colors=colors, batched_opacities=np.full(r.n_states, OPACITY, dtype=np.float32),
                opacity=1.0, cast_shadow=False, receive_shadow=False, lod="off")
            self._nodes[frame] = (node, mesh)

    @property
    def frames(self) -> list[str]:
        """The frames drawn."""
        return list(self._nodes)

    def place(self, frame: str, pose: np.ndarray) -> None:
        """Move ``frame``'s node (its ellipsoids are children) to ``pose (4, 4)``: an orientation
        and a position message."""
        entry = self._nodes.get(frame)
        if entry is not None:
            set_pose(entry[0], pose)

    def highlight(self, frame: str, n_states: int, state: int | None) -> None:
        """Light up ``state`` of ``frame``'s ``n_states`` ellipsoids (None: all plain)."""
        entry = self._nodes.get(frame)
        if entry is None:
            return
        opacity = np.full(n_states, UNLIT if state is not None else OPACITY)
        if state is not None and state < n_states:
            opacity[state] = LIT
        entry[1].batched_opacities = opacity

    def _remove(self, frame: str) -> None:
        nodes = self._nodes.pop(frame, None)
        for node in reversed(nodes or ()):  # the child first: a client may not drop it with its parent
            node.remove()
