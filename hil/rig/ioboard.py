"""The plant-side I/O board: encoder sampling, force DAC with zero-order hold, motor driver watchdog.

It is the plant's half of the CAN link: it turns FMU outputs into EncoderAngle frames (quantised to encoder
counts by the codec, which takes the scaling from the DBC) and ForceCommand frames into the FMU input ``u``.
"""
from __future__ import annotations

import math
from typing import Any

from bus.codec import MODE_RUN, RX_STATUS_NAMES, CodecConfig, EncoderTx, ForceRx, FrameLayout, usable
from bus.secoc import RX_AUTH_FAILED

#: Consecutive ForceCommand frames failing authentication that make a burst (reported in metrics.json).
SECOC_BURST_FRAMES = 3


class IoBoard:
    """Encoder interface and motor driver of the rig.

    Parameters
    ----------
    codec : frame scaling (encoder counts per revolution, cart encoder and force resolution).
    u_max : the motor driver's force limit (N); the applied force saturates there.
    dac_lsb_n : the DAC's resolution (N); the applied force is rounded to it (0 = no extra rounding).
    watchdog_s : with no valid ForceCommand for this long the driver applies zero force.
    secoc : a :class:`bus.secoc.SecOCConfig`: EncoderAngle frames are secured, and a ForceCommand frame that
        fails authentication is no command at all (never applied; the watchdog zeroes the force when the valid
        ones stop). Runs of at least :data:`SECOC_BURST_FRAMES` such frames are counted as bursts.
    """

    def __init__(self, codec: CodecConfig, *, u_max: float, dac_lsb_n: float, watchdog_s: float,
                 secoc: Any = None) -> None:
        layout = FrameLayout.load(codec)
        self.encoder_id = layout.encoder_id
        self.force_id = layout.force_id
        self._tx = EncoderTx(layout)
        self._rx = ForceRx(layout)
        self.u_max = float(u_max)
        self.dac_lsb_n = float(dac_lsb_n)
        self.watchdog_s = float(watchdog_s)
        self.u_cmd = 0.0          # last valid command as received
        self.u_applied = 0.0      # what the driver puts on the FMU input u
        self.trip_at = math.inf   # when the watchdog zeroes the force unless a valid command comes first
        self.watchdog_trips = 0
        self.frames_rejected = 0
        self.frames_accepted = 0
        self._secure_tx = secoc.tx("EncoderAngle", layout.encoder_dlc) if secoc is not None else None
        self._secure_rx = secoc.rx("ForceCommand", layout.force_dlc) if secoc is not None else None
        self.secoc_failed_run = 0   # ForceCommand frames failing authentication in a row, now
        self.secoc_bursts: list[tuple[float, int]] = []  # (start time, frames) of each run of failures
        self._t_fail = math.nan

    def sample(self, x: float, phi: float, end_stop: bool = False) -> bytes:
        """Sample the encoders and return an EncoderAngle payload.

        The sensor period is also the cycle of the driver's E2E check: a sample with no ForceCommand checked
        since the previous one counts NONEWDATA (Profile 1's tolerance to lost frames grows with it)."""
        self._rx.end_cycle()
        if self._secure_tx is not None:
            return self._secure_tx.protect(self._tx.pack(phi, x, end_stop))
        return self._tx.pack(phi, x, end_stop)

    def secoc_freshness(self) -> dict[str, int]:
        """The SecOC freshness values to keep between runs (:class:`bus.secoc.FreshnessStore`)."""
        return {"tx:EncoderAngle": self._secure_tx.fv, "rx:ForceCommand": self._secure_rx.fv}

    def restore_secoc_freshness(self, values: dict[str, int]) -> None:
        """Resume the freshness values of an earlier run (names as :meth:`secoc_freshness` gives them)."""
        self._secure_tx.fv = values.get("tx:EncoderAngle", 0)
        self._secure_rx.fv = values.get("rx:ForceCommand", 0)

    def secoc_status(self) -> dict[str, Any] | None:
        """ForceCommand authentication: ok, mac_failed, freshness_failed, and the bursts of failures (None
        without SecOC)."""
        if self._secure_rx is None:
            return None
        bursts = self.secoc_burst_list()
        return {**self._secure_rx.status(), "bursts": len(bursts),
                "longest_burst_frames": max((b[1] for b in self.secoc_bursts), default=0),
                "first_burst_s": bursts[0][0] if bursts else None}

    def secoc_burst_list(self) -> list[tuple[float, int]]:
        """The bursts so far (start time, frames refused in a row), runs of at least :data:`SECOC_BURST_FRAMES`."""
        if self._secure_rx is None:
            return []
        self._end_burst()
        return [b for b in self.secoc_bursts if b[1] >= SECOC_BURST_FRAMES]

    def _end_burst(self) -> None:
        if self.secoc_failed_run:
            self.secoc_bursts.append((self._t_fail, self.secoc_failed_run))
            self.secoc_failed_run = 0

    def e2e_status(self) -> dict[str, int]:
        """ForceCommand receive statuses so far (E2E Profile 1 check results and refused frames), by name."""
        return dict(zip(RX_STATUS_NAMES, self._rx.counts))

    @property
    def encoder_saturations(self) -> int:
        return self._tx.saturations

    def on_force_frame(self, data: bytes, t: float) -> int:
        """Handle a received ForceCommand payload at time t; returns the codec's receive status (a frame that
        fails SecOC's check: RX_AUTH_FAILED, not handed to the E2E check)."""
        if self._secure_rx is not None:
            authentic = self._secure_rx.verify(data)
            if authentic is None:
                if not self.secoc_failed_run:
                    self._t_fail = t
                self.secoc_failed_run += 1
                self.frames_rejected += 1
                return RX_AUTH_FAILED
            if self.secoc_failed_run:
                self._end_burst()
            data = authentic
        status = self._rx.unpack(data)
        if not usable(status):
            self.frames_rejected += 1
            return status
        self.frames_accepted += 1
        self.u_cmd = self._rx.force if self._rx.mode == MODE_RUN else 0.0
        self.u_applied = self._dac(self.u_cmd)
        self.trip_at = t + self.watchdog_s if self.u_applied != 0.0 else math.inf
        return status

    def check_watchdog(self, t: float) -> float:
        """The driver's watchdog at time t; returns the force to apply from t on."""
        if t >= self.trip_at:
            self.u_applied = 0.0
            self.trip_at = math.inf
            self.watchdog_trips += 1
        return self.u_applied

    def _dac(self, u: float) -> float:
        if not math.isfinite(u):
            return 0.0
        if u > self.u_max:
            u = self.u_max
        elif u < -self.u_max:
            u = -self.u_max
        if self.dac_lsb_n > 0.0:
            u = round(u / self.dac_lsb_n) * self.dac_lsb_n
        return u
