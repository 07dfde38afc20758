"""The one place that decides who is in control: the policy, the human, or nobody (paused).

The mapper feeds it every operator device's activity (moved beyond its deadzone, or its
dead-man or clutch held) and the control buttons; it answers with the source whose
commands the mapper applies. The operator takes over at any moment; control goes back to
the policy on the handback button, or once the operator has let go for `handback_s` (when
it is above 0). Each switch is noted with its reason, for the log and the control/source
topic."""

from __future__ import annotations

import dataclasses

from teledemo.processes.configs.mapper import Source, TakeoverConfig


@dataclasses.dataclass(frozen=True)
class Switch:
    """One change of who is in control."""

    old: Source
    new: Source
    why: str
    device: str = ""
    """The operator device that took over ("" otherwise)."""


class Arbiter:
    """Who is in control, from the operator's activity and buttons."""

    def __init__(self, cfg: TakeoverConfig):
        self.cfg = cfg
        self.source: Source = cfg.start
        self.human_device = ""
        """The operator device in control; "" while the human has control but no device
        has moved yet (a web page's take over, start: human): the first that moves is it."""
        self.last_active: float | None = None
        self.interventions = 0
        """Takeovers from the policy, counted."""
        self._switches: list[Switch] = []

    def _switch(self, new: Source, why: str, device: str = "") -> None:
        if new == self.source:
            return
        if self.source == "policy" and new == "human":
            self.interventions += 1
        self._switches.append(Switch(self.source, new, why, device))
        self.source = new
        if new == "human":
            self.human_device = device

    def take_switches(self) -> list[Switch]:
        switches, self._switches = self._switches, []
        return switches

    def activity(self, device: str, active: bool, now: float) -> None:
        """An operator device's state: `active` when it moves beyond its deadzone or its
        dead-man or clutch is held. Activity takes over at any moment, paused too."""
        if not active:
            return
        if self.source == "human" and not self.human_device:
            self.human_device = device
        if self.source != "human" or device == self.human_device:
            self.last_active = now
        if self.source != "human":
            self._switch("human", f"{device} moved", device)

    def button(self, action: str, device: str, now: float) -> None:
        """A control button: takeover, handback, pause, resume or pause_toggle. `device`:
        the operator device it is on, "" for one that is not a device (a web page)."""
        if action == "takeover":
            self.last_active = now
            self._switch("human", f"{device or 'a page'}: take over", device)
        elif action == "handback" or action == "resume":
            self._switch("policy", f"{device}: {action}")
        elif action == "pause":
            self._switch("paused", f"{device}: pause")
        elif action == "pause_toggle":
            new: Source = "policy" if self.source == "paused" else "paused"
            self._switch(new, f"{device}: {'resume' if new == 'policy' else 'pause'}")
        else:
            raise ValueError(f"unknown control action {action!r}")

    def update(self, now: float) -> Source:
        """The source for this moment: back to the policy once the operator has let go for
        handback_s."""
        if self.last_active is None:
            self.last_active = now  # the operator has been idle since the start, not before
        idle = now - self.last_active
        if self.source == "human" and self.cfg.handback_s > 0 and idle >= self.cfg.handback_s:
            self._switch("policy", f"{self.human_device} let go for {idle:.1f} s")
        return self.source
