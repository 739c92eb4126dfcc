"""Embedded-style controller firmware: sees only CAN frames (via bus.codec) and a fixed-rate tick.

``receive`` is the RX interrupt: it runs the length check and the E2E Profile 1 check (EncoderRx; the rules
are in docs/safety.md), counts faults and keeps the latest usable measurement (OK, OKSOMELOST, INITIAL) with
its arrival time. ``tick`` is the periodic task; it first ends the E2E check's cycle (NONEWDATA when no
encoder frame reached the check since the previous tick), then runs the state machine (docs/safety.md,
"Interlocks", is the full table):

    INIT --valid frame, inside the arm envelope--> RUN --no valid frame for timeout_s--> SAFE
    SAFE --rearm_frames good in a row, inside the arm envelope--> RUN
    INIT, RUN, SAFE --measured |phi| > trip_phi_rad or |x| > trip_x_m--> FAULT (latched for the rest of the run)

"In a row" means no bad frame and no gap longer than timeout_s between them (a stale tick or a late frame
restarts the count). The arm envelope is |phi| <= arm_phi_rad and |x| <= arm_x_m, inside the trip envelope.

In INIT and SAFE the command is 0 N with Mode = SAFE, in FAULT 0 N with Mode = FAULT. On the first arm the
observers start as ``observer_init`` says (zero: the paper's start-up, or the measurement); on a re-arm after
SAFE always at the measurement (xh1 = phi / x, derivatives 0), so that the command resumes at the law's value.
In RUN: observers, law, non-finite -> 0 N and a fault (observers restarted), saturation at +-u_max. Every tick
returns the ForceCommand frame; every status_period_s the ControllerStatus frame too (state, fault counters,
trip reason). Gains are turned into plain-float closures once; the tick uses no numpy.

The cart velocity comes from the cart encoder through ``cart_velocity``: the differentiator (Hoicd on x),
the backward difference, or "auto" (the differentiator with an observer, the difference without).
"""
from __future__ import annotations

import math
import time
from typing import Any, Callable

from bus.codec import (E2E_P01STATUS_INITIAL, E2E_P01STATUS_OK, E2E_P01STATUS_OKSOMELOST, E2E_P01STATUS_REPEATED,
                       E2E_P01STATUS_WRONGCRC, E2E_P01STATUS_WRONGSEQUENCE, MODE_FAULT, MODE_RUN, MODE_SAFE,
                       RX_BAD_LENGTH,
                       RX_STATUS_NAMES, CodecConfig, EncoderRx, ForceTx, FrameLayout, StatusTx)
from controller.design import validate_gains
from controller.laws import LAWS, OBSERVER_INITS, OBSERVERS, check_choice, make_law
from controller.observers import BackwardDifference, Eso, Hoicd
from controller.errors import ConfigError

STATE_INIT, STATE_RUN, STATE_SAFE, STATE_FAULT = 0, 1, 2, 3
STATE_NAMES = ("init", "run", "safe", "fault")
#: Trip reasons, a bit mask (ControllerStatus.TripReason): |phi| and |x| beyond the trip envelope.
TRIP_NONE, TRIP_PHI, TRIP_X = 0, 1, 2
TRIP_REASON_NAMES = ("none", "phi", "x", "phi+x")
CART_VELOCITIES = ("auto", "hoicd", "difference")
#: Default envelopes (docs/safety.md, "Interlocks", gives the reasons).
TRIP_PHI_RAD, TRIP_X_M, ARM_PHI_RAD, ARM_X_M = math.pi / 2, 20.0, 0.4, 1.5
#: The firmware's SecOC freshness values by name (last accepted, last sent), as a node keeps them between runs.
FRESHNESS_NAMES = ("rx:EncoderAngle", "tx:ForceCommand", "tx:ControllerStatus")


def check_options(*, law: str, observer: str, observer_init: str, cart_velocity: str, period_s: float,
                  u_max: float, timeout_s: float, status_period_s: float, trip_phi_rad: float, trip_x_m: float,
                  arm_phi_rad: float, arm_x_m: float, rearm_frames: int) -> None:
    """The firmware's options, checked the same way for the Python and the C firmware; ConfigError by name."""
    check_choice("controller.law", law, LAWS)
    check_choice("controller.observer", observer, OBSERVERS)
    check_choice("observer_init", observer_init, OBSERVER_INITS)
    check_choice("controller.cart_velocity", cart_velocity, CART_VELOCITIES)
    for name, value in (("period_s", period_s), ("u_max", u_max), ("timeout_s", timeout_s),
                        ("status_period_s", status_period_s), ("trip_phi_rad", trip_phi_rad),
                        ("trip_x_m", trip_x_m), ("arm_phi_rad", arm_phi_rad), ("arm_x_m", arm_x_m)):
        if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ConfigError(f"controller.{name} must be a positive number, got {value!r}")
    for arm, trip, a, b in (("arm_phi_rad", "trip_phi_rad", arm_phi_rad, trip_phi_rad),
                            ("arm_x_m", "trip_x_m", arm_x_m, trip_x_m)):
        if not a < b:
            raise ConfigError(f"controller.{arm} ({a!r}) must be less than controller.{trip} ({b!r}): the arm "
                              f"envelope lies inside the trip envelope")
    if isinstance(rearm_frames, bool) or not isinstance(rearm_frames, int) or rearm_frames < 1:
        raise ConfigError(f"controller.rearm_frames must be a positive integer, got {rearm_frames!r}")


class Firmware:
    """The controller node's firmware.

    Parameters
    ----------
    gains : a gains document (controller.design); validated once.
    law, observer : one of controller.laws.LAWS / OBSERVERS ("none": backward difference of phi).
    period_s : tick period (also the observers' sample time).
    codec : quantisation and counter settings shared with the plant side.
    u_max : output saturation, N.
    timeout_s : SAFE after this long without a valid encoder frame.
    rearm_frames : consecutive good frames needed to leave SAFE, with no gap longer than timeout_s between them.
    clock : time source for frame arrival and ticks without `t` (default time.monotonic).
    status_period_s : period of the ControllerStatus heartbeat.
    observer_init : "zero" (the paper) or "measured" (xh1 = first measurement); the first arm only.
    cart_velocity : how x_dot is estimated from the cart encoder: "hoicd" (the differentiator on x),
        "difference" (backward difference) or "auto" (the differentiator when an observer is selected,
        the backward difference when observer is "none").
    trip_phi_rad, trip_x_m : the trip envelope: a measured |phi| or |x| beyond it latches FAULT.
    arm_phi_rad, arm_x_m : the arm envelope (inside the trip envelope): arming, first or after SAFE, only
        while the measured |phi| and |x| are within it.
    secoc : a :class:`bus.secoc.SecOCConfig`: every frame sent is secured, and an EncoderAngle frame that fails
        authentication is refused before the E2E check (counted in ``secoc_status``; it breaks a run of good
        frames and never refreshes the timeout, as a CRC failure).
    """

    # Slots: more than 30 instance attributes would leave CPython 3.11's shared-key instance dictionary (slower
    # attribute access in tick() and receive()); __dict__ keeps the object open to extra attributes.
    __slots__ = ("law", "observer", "period_s", "u_max", "timeout_s", "rearm_frames", "status_period_s",
                 "observer_init", "trip_phi_rad", "trip_x_m", "arm_phi_rad", "arm_x_m", "cart_velocity", "_clock",
                 "_law", "_phi_obs", "_x_obs", "_enc_id", "_force_id", "_status_id", "_rx", "_force_tx",
                 "_status_tx", "state", "phi_meas", "x_meas", "phi_dot_hat", "x_dot_hat", "u_cmd", "crc_errors",
                 "counter_errors", "length_errors", "timeouts", "tick_overruns", "frames_ok", "frames_rejected",
                 "nonfinite_faults", "trips", "trip_reason", "t_trip", "arm_refusals", "_t_valid", "_good_run",
                 "_t_last_tick", "_t_status", "_secure_rx", "_secure_force", "_secure_status", "__dict__")

    def __init__(self, gains: dict[str, Any], *, law: str = "integrated", observer: str = "hoicd",
                 period_s: float = 1e-3, codec: CodecConfig | None = None, u_max: float = 100.0,
                 timeout_s: float = 0.02, rearm_frames: int = 10, clock: Callable[[], float] | None = None,
                 status_period_s: float = 0.1, observer_init: str = "zero",
                 cart_velocity: str = "auto", trip_phi_rad: float = TRIP_PHI_RAD, trip_x_m: float = TRIP_X_M,
                 arm_phi_rad: float = ARM_PHI_RAD, arm_x_m: float = ARM_X_M, secoc: Any = None) -> None:
        check_options(law=law, observer=observer, observer_init=observer_init, cart_velocity=cart_velocity,
                      period_s=period_s, u_max=u_max, timeout_s=timeout_s, status_period_s=status_period_s,
                      trip_phi_rad=trip_phi_rad, trip_x_m=trip_x_m, arm_phi_rad=arm_phi_rad, arm_x_m=arm_x_m,
                      rearm_frames=rearm_frames)
        gains = validate_gains(gains)
        self.law, self.observer, self.period_s = law, observer, float(period_s)
        self.u_max, self.timeout_s, self.rearm_frames = float(u_max), float(timeout_s), rearm_frames
        self.status_period_s, self.observer_init = float(status_period_s), observer_init
        self.trip_phi_rad, self.trip_x_m = float(trip_phi_rad), float(trip_x_m)
        self.arm_phi_rad, self.arm_x_m = float(arm_phi_rad), float(arm_x_m)
        if cart_velocity == "auto":
            cart_velocity = "hoicd" if observer != "none" else "difference"
        self.cart_velocity = cart_velocity  # resolved: "hoicd" or "difference"
        self._clock = clock or time.monotonic
        self._law = make_law(law, gains)
        p = gains["plant"]
        if observer == "hoicd":
            self._phi_obs = Hoicd(period_s)
        elif observer == "eso":
            self._phi_obs = Eso(period_s, m_p=p["m_p"], m_c=p["m_c"], l=p["l"])
        else:
            self._phi_obs = BackwardDifference(period_s)
        self._x_obs = Hoicd(period_s) if cart_velocity == "hoicd" else BackwardDifference(period_s)
        layout = FrameLayout.load(codec)
        self._enc_id, self._force_id, self._status_id = layout.encoder_id, layout.force_id, layout.status_id
        self._rx, self._force_tx, self._status_tx = EncoderRx(layout), ForceTx(layout), StatusTx(layout)
        self.state = STATE_INIT
        self.phi_meas = self.x_meas = self.phi_dot_hat = self.x_dot_hat = self.u_cmd = 0.0
        self.crc_errors = self.counter_errors = self.length_errors = self.timeouts = self.tick_overruns = 0
        self.frames_ok = self.frames_rejected = self.nonfinite_faults = 0
        self.trips = 0                 # latched trips (0 or 1 in a run)
        self.trip_reason = TRIP_NONE   # TRIP_PHI | TRIP_X of the trip
        self.t_trip = math.nan         # tick time of the trip
        self.arm_refusals = 0          # ticks that would have armed but the measurement was outside the arm envelope
        self._t_valid = -math.inf
        self._good_run = 0
        self._t_last_tick: float | None = None
        self._t_status: float | None = None
        self._secure_rx = self._secure_force = self._secure_status = None
        if secoc is not None:
            self._secure_rx = secoc.rx("EncoderAngle", layout.encoder_dlc)
            self._secure_force = secoc.tx("ForceCommand", layout.force_dlc)
            self._secure_status = secoc.tx("ControllerStatus", layout.status_dlc)

    def receive(self, can_id: int, data: bytes, t: float | None = None) -> None:
        """RX interrupt: check an incoming frame (other IDs are ignored); `t` defaults to the clock."""
        if can_id != self._enc_id:
            return
        if self._secure_rx is not None:
            authentic = self._secure_rx.verify(data)
            if authentic is None:
                self.frames_rejected += 1
                self._good_run = 0
                return
            data = authentic
        status = self._rx.unpack(data)
        if status == E2E_P01STATUS_OK or status == E2E_P01STATUS_OKSOMELOST or status == E2E_P01STATUS_INITIAL:
            self.phi_meas, self.x_meas = self._rx.phi, self._rx.x
            if t is None:
                t = self._clock()
            if t - self._t_valid > self.timeout_s + 1e-9:  # a gap longer than the timeout ends the run
                self._good_run = 0
            self._t_valid = t
            self.frames_ok += 1
            self._good_run += 1
            return
        self.frames_rejected += 1
        self._good_run = 0
        if status == E2E_P01STATUS_WRONGCRC:
            self.crc_errors += 1
        elif status == E2E_P01STATUS_REPEATED or status == E2E_P01STATUS_WRONGSEQUENCE:
            self.counter_errors += 1
        elif status == RX_BAD_LENGTH:
            self.length_errors += 1

    def _arm(self, first: bool) -> None:
        # observer_init="zero" is the paper's start-up only; a re-arm after SAFE starts the observers at the
        # measurement, or the error x_meas - xh1 would kick the derivative estimates and the command to +-u_max
        zero = first and self.observer_init == "zero"
        y_phi = 0.0 if zero else self.phi_meas
        y_x = 0.0 if zero else self.x_meas
        self._phi_obs.reset(y_phi)
        self._x_obs.reset(y_x)
        self.u_cmd = 0.0
        self.state = STATE_RUN

    def _inside_arm_envelope(self) -> bool:
        return abs(self.phi_meas) <= self.arm_phi_rad and abs(self.x_meas) <= self.arm_x_m

    def tick(self, t: float | None = None) -> list[tuple[int, bytes]]:
        """One control period at time t (default the clock); returns the frames to send."""
        if t is None:
            t = self._clock()
        last = self._t_last_tick
        if last is not None and t - last > 1.5 * self.period_s:
            self.tick_overruns += 1
        self._t_last_tick = t
        self._rx.end_cycle()  # NONEWDATA when no encoder frame reached the E2E check since the last tick
        stale = t - self._t_valid > self.timeout_s + 1e-9  # tolerance: times are sums of float periods
        state = self.state
        if stale:  # re-arming needs rearm_frames good frames with no silence longer than the timeout
            self._good_run = 0
        if state != STATE_FAULT and self.frames_ok > 0:  # the interlock, on the latest usable measurement
            reason = TRIP_NONE
            if abs(self.phi_meas) > self.trip_phi_rad:
                reason = reason | TRIP_PHI
            if abs(self.x_meas) > self.trip_x_m:
                reason = reason | TRIP_X
            if reason != TRIP_NONE:
                self.state, state = STATE_FAULT, STATE_FAULT
                self.trips += 1
                self.trip_reason = reason
                self.t_trip = t
        if state == STATE_RUN and stale:
            self.state, state = STATE_SAFE, STATE_SAFE
            self.timeouts += 1
        elif state == STATE_INIT and self.frames_ok > 0 and not stale:
            if self._inside_arm_envelope():
                self._arm(first=True)
                state = STATE_RUN
            else:
                self.arm_refusals += 1
        elif state == STATE_SAFE and self._good_run >= self.rearm_frames and not stale:
            if self._inside_arm_envelope():
                self._arm(first=False)
                state = STATE_RUN
            else:
                self.arm_refusals += 1
        if state == STATE_RUN:
            u = self._run()
            mode = MODE_RUN
        else:
            self.u_cmd = u = 0.0
            mode = MODE_FAULT if state == STATE_FAULT else MODE_SAFE
        force = self._force_tx.pack(u, mode)
        secure = self._secure_force
        out = [(self._force_id, force if secure is None else secure.protect(force))]
        if self._t_status is None or t >= self._t_status:
            status = self._status_tx.pack(state, self.crc_errors, self.counter_errors, self.timeouts,
                                          self.tick_overruns, self.trip_reason)
            out.append((self._status_id, status if secure is None else self._secure_status.protect(status)))
            self._t_status = t + self.status_period_s
        return out

    def secoc_status(self) -> dict[str, int] | None:
        """EncoderAngle authentication results (ok, mac_failed, freshness_failed); None without SecOC."""
        return None if self._secure_rx is None else self._secure_rx.status()

    def _secoc_ends(self) -> tuple[Any, ...]:
        return self._secure_rx, self._secure_force, self._secure_status

    def secoc_freshness(self) -> dict[str, int]:
        """The SecOC freshness values to keep between runs (:class:`bus.secoc.FreshnessStore`)."""
        return {name: end.fv for name, end in zip(FRESHNESS_NAMES, self._secoc_ends())}

    def restore_secoc_freshness(self, values: dict[str, int]) -> None:
        """Resume the freshness values of an earlier run (names as :meth:`secoc_freshness` gives them)."""
        for name, end in zip(FRESHNESS_NAMES, self._secoc_ends()):
            end.fv = values.get(name, 0)

    def counters(self) -> dict[str, Any]:
        """The firmware's counters and interlock state (metrics.json ``firmware``)."""
        out: dict[str, Any] = {k: getattr(self, k) for k in (
            "crc_errors", "counter_errors", "length_errors", "timeouts", "frames_ok", "frames_rejected",
            "nonfinite_faults", "tick_overruns", "trips", "arm_refusals")}
        out["state"] = STATE_NAMES[self.state]
        out["fault_reason"] = TRIP_REASON_NAMES[self.trip_reason]
        out["fault_time_s"] = None if math.isnan(self.t_trip) else self.t_trip
        out["e2e_status"] = self.e2e_status()
        return out

    def e2e_status(self) -> dict[str, int]:
        """EncoderAngle receive statuses so far (E2E Profile 1 check results and refused frames), by name."""
        return dict(zip(RX_STATUS_NAMES, self._rx.counts))

    def _run(self) -> float:
        phi, x = self.phi_meas, self.x_meas
        w = self._phi_obs.update(phi, self.u_cmd)  # u_cmd: the force held over the period just ended
        v = self._x_obs.update(x)
        u = self._law(x, v, phi, w)
        if not (-1e300 < u < 1e300):  # false for NaN and +-inf
            self.nonfinite_faults += 1
            self._phi_obs.reset(phi)
            self._x_obs.reset(x)
            w = v = u = 0.0
        elif u > self.u_max:
            u = self.u_max
        elif u < -self.u_max:
            u = -self.u_max
        self.phi_dot_hat, self.x_dot_hat, self.u_cmd = w, v, u
        return u
