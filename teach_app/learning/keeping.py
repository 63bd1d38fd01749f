"""Reproductions kept in the session: their names, storing them (and again once pushed while
played), the stored ones playable again, and the DMP the page may draw beside one
(step 3 of :mod:`teach_app.learning.reproduction`)."""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np

from teach_app.learning.training_data import frame_data, frame_effector, session_frames
from teach_app.model import DMP, TaskFrame
from teach_app.session import Reproduction, Session

if TYPE_CHECKING:
    from teach_app.learning.reproduction import Played

def reproduction_name(controller: str, taken: Iterable[str]) -> str:
    """"Reproduction <n> (<controller>)" with ``n`` one above the highest "Reproduction <n>" of
    the names ``taken`` (so a name never repeats, also after a removal)."""
    numbers = [int(m.group(1)) for name in taken if (m := re.match(r"Reproduction (\d+)\b", name))]
    return f"Reproduction {max(numbers, default=0) + 1} ({controller})"


def keep(session: Session, item: Played, *, taken: Iterable[str] = (), source: str | None = None) -> Reproduction:
    """Name ``item`` (beyond the session's reproductions and the names ``taken``), label its
    ``source`` (if given) and add it to the session; returns the stored record. Raises
    :class:`~teach_app.session.SessionError` when the session refuses it (the name is set)."""
    item.name = reproduction_name(item.controller, [*(r.name for r in session.reproductions), *taken])
    if source is not None:
        item.settings["source"] = source
    item.stored = session.add_reproduction(item.record())
    return item.stored


def update_stored(session: Session, item: Played) -> None:
    """After a pushed playback whose joint motion is all solved, the session keeps ``item`` as
    it was played (in the place of its record; nothing if the session no longer holds it)."""
    if not item.perturb or not item.q_valid.all():
        return
    reps = session.reproductions
    at = [j for j, r in enumerate(reps) if r is item.stored]
    if at:
        item.stored = reps[at[0]] = item.record().checked(session.robot)


def stored_items(session: Session, joint_names: list[str]) -> list[Played]:
    """The session's reproductions that hold a joint motion of ``joint_names``, playable as
    they were recorded (a push needs the model that made them: they have none)."""
    from teach_app.learning.reproduction import Played

    items = []
    for rec in session.reproductions:
        if len(rec.t) < 2 or set(rec.joints) != set(joint_names):
            continue  # no joint motion for this robot: nothing to play
        effector = rec.settings.get("effector")
        if effector is None:  # older records: the effector of their first frame
            try:
                effector = frame_effector(session, (rec.settings.get("frames") or session_frames(session))[0])
            except (ValueError, IndexError, KeyError):
                effector = ""
        n = len(rec.t)
        items.append(Played(rec.name, rec.t, rec.x[:, :3], None, np.stack([rec.joints[j] for j in joint_names], axis=1),
                            np.ones(n, bool), np.zeros(n), np.zeros(n), list(joint_names), rec.x[0, :3].copy(),
                            settings={**rec.settings, "effector": effector}, stored=rec))
    return items


def dmp_positions(session: Session, frame: str, pose: np.ndarray, x0: np.ndarray, n_steps: int,
                  n_kernels: int) -> np.ndarray:
    """``(n_steps + 1, 3)`` world positions of a DMP learned in ``frame`` (at ``pose (4, 4)``
    now) from the session's enabled demonstrations' positions, from the start ``x0 (3,)``."""
    data = frame_data(session, frame)
    tf = TaskFrame(pose[:3, 3], pose[:3, :3])
    dmp = DMP(max(n_kernels, 2)).fit([d[:, :3] for d in data.demos], data.dt)
    return tf.to_world(dmp.rollout(tf.to_local(x0), n_steps).x)
