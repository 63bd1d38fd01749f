"""The "Teach" panel: robot choice, recording switches, the status line."""

from __future__ import annotations

from typing import TYPE_CHECKING

import viser

if TYPE_CHECKING:
    from teach_app.server.app import TeachingServer

from teach_app import ROBOTS
from teach_app.server.panels.confirm import unless_unsaved


class TeachPanel:
    """"Robot" dropdown (asks before discarding unsaved work), "Record drags", "Start/Stop
    demonstration", and the "Status" line."""

    def __init__(self, app: TeachingServer) -> None:
        self.app = app
        gui = app.server.gui
        with gui.add_folder("Teach", order=0):
            self.robot = gui.add_dropdown("Robot", ROBOTS, initial_value=ROBOTS[0],
                                          hint="Each robot has its own session.")
            self.record = gui.add_checkbox("Record drags", True,
                                           hint="Each drag of the hand's gizmo, start to end, is one demonstration.")
            self.start = gui.add_button("Start demonstration", hint="Record several drags as one demonstration.")
            self.stop = gui.add_button("Stop demonstration", disabled=True)
            self.status = gui.add_text("Status", initial_value="", disabled=True, multiline=True)
        self.robot.on_update(self._on_robot)
        self.record.on_update(self._on_record)
        self.start.on_click(lambda e: e.client is not None and app.demonstrating.start(e.client_id))
        self.stop.on_click(lambda e: e.client is not None and app.demonstrating.stop(e.client_id))

    def refresh(self) -> None:
        app = self.app
        if app.rig is not None:
            self.robot.value = app.robot
        self.record.value = app.record_drags
        self.start.disabled = app.demonstrating.recording
        self.stop.disabled = not app.demonstrating.recording
        self.status.value = app.status

    def _on_record(self, event: viser.GuiEvent) -> None:
        if event.client is not None:
            self.app.set_record_drags(self.record.value)

    def _on_robot(self, event: viser.GuiEvent) -> None:
        if event.client is None:  # Our own refresh() setting the value.
            return
        wanted = self.robot.value
        self.robot.value = self.app.robot  # until the switch is done (or asked and cancelled)
        unless_unsaved(self.app, event.client, f"Switch to {wanted}?", "switch",
                       lambda discard: self.app.select_robot(wanted, discard=discard))
