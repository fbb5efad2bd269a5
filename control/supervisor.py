"""Lost-target supervisor: TRACKING → COASTING → HOLD → GIVE_UP, re-acquisition, pilot take-over."""

from __future__ import annotations

import logging

from control.config import SupervisorConfig
from control.types import FollowState

log = logging.getLogger(__name__)


class Supervisor:
    """State machine driven by frame outcomes (``on_frame``) and time (``tick``).

    Loss times count from the capture time of the last good frame. A good frame has a confidence at
    or above ``min_confidence`` and passed the filter's gate (once lost, only frames at
    ``reacquire_confidence`` count); re-acquiring needs
    ``reacquire_frames`` good frames in a row at ``reacquire_confidence`` or an operator confirm.
    """

    def __init__(self, cfg: SupervisorConfig) -> None:
        self._cfg = cfg
        self.state = FollowState.ACQUIRING
        self.reason = "waiting for the target"
        self.t_last_good_s: float | None = None
        self.good_streak = 0
        self.confirm_pending = False

    def reset(self) -> None:
        self.state = FollowState.ACQUIRING
        self.reason = "waiting for the target"
        self.t_last_good_s = None
        self.good_streak = 0
        self.confirm_pending = False

    def _go(self, state: FollowState, reason: str) -> None:
        if state is not self.state:
            log.info("follow state %s -> %s: %s", self.state.value, state.value, reason)
        self.state = state
        self.reason = reason

    def confirm(self) -> None:
        """Operator confirmation: re-engage after a take-over, re-acquire on the next good frame."""
        if self.state is FollowState.TRACKING:
            # nothing to confirm; kept pending it would later bypass the GIVE_UP re-acquire rules
            return
        self.confirm_pending = True
        if self.state is FollowState.DISENGAGED:
            self._go(FollowState.ACQUIRING, "operator confirmed: waiting for the target")

    def disengage(self, reason: str) -> None:
        self.confirm_pending = False
        self.good_streak = 0
        self._go(FollowState.DISENGAGED, reason)

    def on_frame(
        self, t_s: float, good: bool, confidence: float, why: str = "", at_once: bool = True
    ) -> None:
        """One frame's outcome. A bad frame ends TRACKING ``at_once`` (the tracker says lost, the
        box left the image), or else counts as a missing one: ``tick`` leaves TRACKING after
        ``loss_timeout_s`` without a good frame."""
        if not good:
            self.good_streak = 0
            if at_once and self.state is FollowState.TRACKING:
                self._go(FollowState.COASTING, f"target lost ({why or 'bad frame'}): coasting")
            return
        confident = confidence >= self._cfg.reacquire_confidence
        if confident or self.state in (FollowState.TRACKING, FollowState.DISENGAGED):
            # once lost, only frames that count toward re-acquiring restart the loss clock
            self.t_last_good_s = t_s
        self.good_streak = self.good_streak + 1 if confident else 0
        if self.state in (FollowState.TRACKING, FollowState.DISENGAGED):
            return
        enough = self.good_streak >= self._cfg.reacquire_frames
        if self.state is FollowState.GIVE_UP and self._cfg.give_up_needs_confirm:
            enough = False
        if self.confirm_pending or enough:
            how = "operator confirmed" if self.confirm_pending else f"{self.good_streak} confident frames"
            # the operator vouches for this frame: the loss clock restarts even if it scored low
            self.t_last_good_s = t_s
            self.confirm_pending = False
            self._go(FollowState.TRACKING, f"target acquired ({how})")

    def on_invalid(self, why: str) -> None:
        """A malformed input: stop following (HOLD) until the target is re-acquired; loss timing
        still counts from the last good frame."""
        self.good_streak = 0
        if self.state in (FollowState.TRACKING, FollowState.COASTING):
            self._go(FollowState.HOLD, f"{why}: holding position")

    def tick(self, now_s: float) -> FollowState:
        if self.t_last_good_s is None:
            return self.state
        lost_for = now_s - self.t_last_good_s
        cfg = self._cfg
        if self.state is FollowState.TRACKING and lost_for > cfg.loss_timeout_s:
            self._go(FollowState.COASTING, f"no good frame for {lost_for:.2f} s: coasting")
        if self.state is FollowState.COASTING and lost_for >= cfg.coast_time_s:
            self._go(FollowState.HOLD, f"target lost for {lost_for:.1f} s: holding position")
        if self.state is FollowState.HOLD and lost_for >= cfg.give_up_time_s:
            self._go(FollowState.GIVE_UP, f"target lost for {lost_for:.1f} s: gave up, operator must confirm")
        return self.state

    def lost_for_s(self, now_s: float) -> float | None:
        return None if self.t_last_good_s is None else now_s - self.t_last_good_s

    def on_clock_reset(self, now_s: float) -> None:
        """The daemon's clock went backwards: hold, with loss timing restarted on the new clock."""
        self.good_streak = 0
        if self.t_last_good_s is not None:
            self.t_last_good_s = now_s - self._cfg.coast_time_s
        if self.state in (FollowState.TRACKING, FollowState.COASTING):
            self._go(FollowState.HOLD, "clock went backwards: holding until the target is re-acquired")
