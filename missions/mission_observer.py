"""The executor run beside an AUTO.MISSION flight as its observer: it gives the same setpoints,
windows and step events the verdict needs while the autopilot flies the uploaded mission.
"""

from __future__ import annotations


import numpy as np

from tiltsil.clock import s_to_us



class MissionObserver:
    """The executor's part for ``--via mission``: the autopilot flies the uploaded items; this
    follows its progress (MISSION_CURRENT, MAVSDK ``mission_progress``) and gives the setpoint
    of the current item (level attitude) and the step events, in the executor's shape. A step
    is done when the autopilot moves past its item; the land item when the vehicle is on the
    ground after the last item; a step fails when its item is not passed within its timeout
    (sim time)."""

    def __init__(self, mission, meta):
        from .executor import MissionEvent

        self._Ev = MissionEvent
        self.mission = mission
        self.meta = meta
        self.events: list = []
        self.failures: list[str] = []
        self.done = False
        self.current = 0  # set from the progress stream
        self._k = -1
        self._t_item = 0
        self._t0: int | None = None
        self._q = np.array([1.0, 0.0, 0.0, 0.0])

    @property
    def step_index(self) -> int:
        return self.meta[self._k][0] if 0 <= self._k < len(self.meta) else len(self.mission.steps)

    def update(self, tel):
        from .executor import SetpointInfo

        from tiltsil.setpoint import PoseSetpoint

        t = tel.time_us
        if self._t0 is None:
            self._t0 = t
        cur = min(self.current, len(self.meta))
        if self._k < 0:
            self._k = 0
            self._t_item = t
            self.events.append(self._Ev(t, self.meta[0][0], self.meta[0][1], "start"))
        while self._k < cur and not self.done:
            i, kind, _ = self.meta[self._k]
            self.events.append(self._Ev(t, i, kind, "done", f"item {self._k} passed"))
            self._k += 1
            self._t_item = t
            if self._k < len(self.meta):
                self.events.append(self._Ev(t, self.meta[self._k][0], self.meta[self._k][1], "start"))
        if not self.done and self._k >= len(self.meta) - 1:
            last_kind = self.meta[-1][1]
            if (last_kind != "land" and cur >= len(self.meta)) or (last_kind == "land" and cur >= len(self.meta) - 1
                                                                   and tel.on_ground and t > self._t_item):
                if self._k < len(self.meta):
                    i, kind, _ = self.meta[self._k]
                    self.events.append(self._Ev(t, i, kind, "done", "touchdown" if kind == "land" else "last item"))
                    self._k = len(self.meta)
                self.done = True
                self.events.append(self._Ev(t, len(self.mission.steps), "", "mission_done"))
        if not self.done and self._k < len(self.meta):
            st = self.mission.steps[self.meta[self._k][0]]
            tmo = getattr(st, "timeout_s", None)
            if tmo is not None and t - self._t_item > s_to_us(tmo) and not any(f.startswith(f"steps[{self.meta[self._k][0]}]") for f in self.failures):
                self.failures.append(f"steps[{self.meta[self._k][0]}] ({st.kind}): item {self._k} not passed within {tmo:g} s")
        k = min(self._k, len(self.meta) - 1)
        sp = PoseSetpoint(position_ned=self.meta[k][2].copy(), quat=self._q)
        return SetpointInfo(setpoint=sp, step_index=self.step_index, step_kind=self.meta[k][1] if not self.done else "done",
                            euler_ref_rad=np.zeros(3), attitude_constant_since_us=self._t0, waypoint_reached_since_us=None,
                            done=self.done)
