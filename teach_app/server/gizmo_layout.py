"""Gizmos easy to grab: sizes that keep them apart and scale with the robot, a start point placed
where every gizmo can be large, the person's size factor, and hiding them.

A gizmo of scale ``s`` (world metres: its arrows are ``s`` long) fills a ball of radius about
``s`` around its centre. The camera frames the scene's radius ``R`` (``scene/rig.py``), so a
gizmo's size on the screen is ``s / R``: every size here is a share of ``R`` (HOAP-3's scene is
0.3 m, the WAM's 0.4 m: the same gizmos on the screen). Each kind has a preferred size
(:data:`PREFERRED`); when a session is shown, every gizmo is shrunk to at most :data:`SHARE`
times the distance to the nearest other gizmo, so no two overlap (``s_a + s_b <= 2 * SHARE * d
< d``), and never below :data:`SMALLEST_SHARE` of ``R``. The default start point of a
reproduction (the demonstrations' mean start) is moved, by at most :data:`START_BUDGET` of
``R``, to where the smallest gizmo is largest (:func:`place_start`; the least move that does as
well): the feeding scene's mean start lies between the plate and the spoon's rest pose, 8 and 11
cm from them, where it left every gizmo 3 cm (a tenth of the scene) -- a start a few
centimetres off is reproduced as well, and one that crowds a gizmo cannot be grabbed. The "Gizmo
size" factor scales every size; "Show gizmos" off turns their handles off (the nodes stay, so
what hangs on them -- the WAM's ball on its stick -- stays visible).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from teach_app.server.guards import in_range

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer

#: A gizmo is at most this share of the distance to its nearest neighbour.
SHARE = 0.45
#: Smallest automatic size, as a share of the scene radius (smaller is hard to grab).
SMALLEST_SHARE = 0.1
#: Preferred size per kind of gizmo, as a share of the scene radius, and its bounds (m).
PREFERRED = {"effector": (0.35, 0.02, 0.3), "landmark": (0.25, 0.02, 0.2), "start": (0.2, 0.02, 0.15)}
#: The default start point moves at most this share of the scene radius (:func:`place_start`).
START_BUDGET = 0.3
#: How many of the best places for the start gizmo are tried for the robot's reach.
REACH_TRIES = 12
#: The "Gizmo size" factor's range.
FACTOR_RANGE = (0.25, 3.0)


def preferred_size(kind: str, scene_radius: float) -> float:
    """The preferred scale (m) of a gizmo of ``kind`` in a scene of ``scene_radius`` (m)."""
    share, lo, hi = PREFERRED[kind]
    return float(np.clip(share * scene_radius, lo, hi))


def smallest_size(scene_radius: float) -> float:
    """The smallest automatic size (m) in a scene of ``scene_radius`` (m)."""
    return SMALLEST_SHARE * float(scene_radius)


def fit_sizes(centres: Mapping[str, np.ndarray], preferred: Mapping[str, float], *, share: float = SHARE,
              smallest: float = 0.0) -> dict[str, float]:
    """Each gizmo's size: its ``preferred`` size, at most ``share`` times the distance from its
    ``centre (3,)`` to the nearest other centre, at least ``smallest``."""
    names = list(centres)
    if len(names) < 2:
        return {n: float(preferred[n]) for n in names}
    points = np.array([np.asarray(centres[n], dtype=float) for n in names])  # (G, 3)
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    nearest = d.min(axis=1)
    return {n: float(max(min(preferred[n], share * nearest[i]), smallest)) for i, n in enumerate(names)}


def _directions(n: int) -> np.ndarray:
    """``(n, 3)`` unit vectors spread evenly over the sphere (Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (1.0 + 5.0 ** 0.5) * k
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


#: Candidate offsets of :func:`place_start`, as shares of its budget: the point itself, then 10
#: shells of 200 directions.
_OFFSETS = np.concatenate([np.zeros((1, 3)), (np.linspace(0.1, 1.0, 10)[:, None, None]
                                              * _directions(200)[None]).reshape(-1, 3)])


def start_candidates(point: np.ndarray, others: np.ndarray, preferred_others: np.ndarray, preferred: float,
                     budget: float, *, share: float = SHARE) -> np.ndarray:
    """``(N, 3)`` places for a start gizmo at most ``budget`` (m) from ``point (3,)``, best
    first: by the smallest of the sizes :func:`fit_sizes` would give there -- the start's
    (``preferred``) and those of the gizmos at ``others (G, 3)`` (``preferred_others (G,)``),
    largest first (in steps of 0.1 mm) -- then by the distance from ``point``."""
    point = np.asarray(point, dtype=float)
    others = np.asarray(others, dtype=float).reshape(-1, 3)
    pref = np.asarray(preferred_others, dtype=float).reshape(-1)
    if not len(others) or budget <= 0:
        return point[None].copy()
    cand = point + budget * _OFFSETS  # (N, 3)
    d = np.linalg.norm(cand[:, None] - others[None], axis=-1)  # (N, G)
    between = np.linalg.norm(others[:, None] - others[None], axis=-1)
    np.fill_diagonal(between, np.inf)
    nearest = np.minimum(between.min(axis=1)[None], d)  # (N, G): each other gizmo's nearest
    sizes = np.minimum(pref[None], share * nearest).min(axis=1)
    smallest = np.minimum(sizes, np.minimum(preferred, share * d.min(axis=1)))  # (N,)
    order = np.lexsort((np.linalg.norm(cand - point, axis=1), -np.floor(smallest / 1e-4)))
    return cand[order]


def place_start(point: np.ndarray, others: np.ndarray, preferred_others: np.ndarray, preferred: float,
                budget: float, *, share: float = SHARE) -> np.ndarray:
    """The best of :func:`start_candidates`: ``point (3,)`` moved by at most ``budget`` (m) to
    where the smallest gizmo is largest; of the places that do as well, the nearest."""
    return start_candidates(point, others, preferred_others, preferred, budget, share=share)[0].copy()


class GizmoLayout:
    """Sizes and visibility of the app's gizmos (effectors, landmarks, the start point).

    Attributes:
        factor: the person's "Gizmo size" factor (1 = the automatic sizes).
        visible: "Show gizmos".
        sizes: gizmo node name -> automatic size (m), before the factor.
    """

    def __init__(self, app: TeachingServer) -> None:
        self.app = app
        self.factor = 1.0
        self.visible = True
        self.sizes: dict[str, float] = {}
        self._shown: tuple[int, str] | None = None
        self._flags: dict[str, tuple[bool, bool, bool]] = {}  # name -> the gizmo's own handles
        app.on_change(self._on_app_change)

    def handles(self) -> dict[str, Any]:
        """Gizmo node name -> handle, for every gizmo of the scene."""
        app = self.app
        out: dict[str, Any] = {}
        if app.scene is not None:
            out.update({h.name: h for h in app.scene.effector_gizmos.values()})
            out.update({h.name: h for h in app.scene.landmark_gizmos.values()})
        start = getattr(app.reproducing, "start_gizmo", None)
        if start is not None:
            out[start.name] = start
        return out

    def kind(self, name: str) -> str:
        return "landmark" if name.startswith("/landmarks/") else "start" if name == "/gizmos/start" else "effector"

    def start_point(self, point: np.ndarray, reachable: Callable[[np.ndarray], bool] | None = None) -> np.ndarray:
        """Where the start gizmo goes for a default start ``point (3,)``: the first of
        :func:`start_candidates` (among the effectors' and landmarks' gizmos, within
        :data:`START_BUDGET` of the radius) that is ``reachable`` (of the best
        :data:`REACH_TRIES`; else ``point``, where the demonstrations started)."""
        point = np.asarray(point, dtype=float)
        handles = {n: h for n, h in self.handles().items() if self.kind(n) != "start"}
        if not handles or self.app.rig is None:
            return point.copy()
        radius = self._radius()
        centres = np.array([np.asarray(h.position, dtype=float) for h in handles.values()])
        pref = np.array([preferred_size(self.kind(n), radius) for n in handles])
        candidates = start_candidates(point, centres, pref, preferred_size("start", radius), START_BUDGET * radius)
        for p in candidates[:REACH_TRIES]:
            if reachable is None or reachable(p):
                return p.copy()
        return point.copy()

    def _radius(self) -> float:
        from teach_app.server.scene.rig import scene_extent

        return scene_extent(self.app.rig)[1]

    def layout(self) -> dict[str, float]:
        """Size every gizmo for where they are now (see the module docstring); returns the
        sizes applied (m, with the factor)."""
        handles = self.handles()
        if not handles or self.app.rig is None:
            return {}
        radius = self._radius()
        preferred = {n: preferred_size(self.kind(n), radius) for n in handles}
        self.sizes = fit_sizes({n: np.asarray(h.position, dtype=float) for n, h in handles.items()}, preferred,
                               smallest=smallest_size(radius))
        return self._apply(handles)

    def set_factor(self, factor: float) -> None:
        self.factor = in_range(factor, FACTOR_RANGE, "the gizmo size factor")
        self._apply(self.handles())

    def set_visible(self, visible: bool) -> None:
        self.visible = bool(visible)
        self._apply(self.handles())

    def _apply(self, handles: Mapping[str, Any]) -> dict[str, float]:
        applied = {}
        with self.app.server.atomic():
            for name, h in handles.items():
                if name not in self._flags:
                    self._flags[name] = (bool(h.disable_axes), bool(h.disable_sliders), bool(h.disable_rotations))
                size = self.sizes.get(name, float(h.scale)) * self.factor
                if abs(float(h.scale) - size) > 1e-9:
                    h.scale = size
                axes, sliders, rotations = (True, True, True) if not self.visible else self._flags[name]
                if (bool(h.disable_axes), bool(h.disable_sliders), bool(h.disable_rotations)) != (axes, sliders, rotations):
                    h.disable_axes, h.disable_sliders, h.disable_rotations = axes, sliders, rotations
                applied[name] = size
        return applied

    def _on_app_change(self) -> None:
        app = self.app
        if app.session is None or app.rig is None:
            return
        shown = (id(app.session), app.robot)
        if shown != self._shown:  # another session or robot: lay its gizmos out
            self._shown = shown
            self._flags = {n: f for n, f in self._flags.items() if n in self.handles()}
            self.layout()
