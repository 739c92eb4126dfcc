"""The plant-side I/O board: encoder sampling, force DAC with zero-order hold, motor driver watchdog.

It is the plant's half of the CAN link: it turns FMU outputs into EncoderAngle frames (quantised to encoder
counts by the codec, which takes the scaling from the DBC) and ForceCommand frames into the FMU input ``u``.
"""
from __future__ import annotations

import math

from bus.codec import MODE_RUN, RX_STATUS_NAMES, CodecConfig, EncoderTx, ForceRx, FrameLayout, usable


class IoBoard:
    """Encoder interface and motor driver of the rig.

    Parameters
    ----------
    codec : frame scaling (encoder counts per revolution, cart encoder and force resolution).
    u_max : the motor driver's force limit (N); the applied force saturates there.
    dac_lsb_n : the DAC's resolution (N); the applied force is rounded to it (0 = no extra rounding).
    watchdog_s : with no valid ForceCommand for this long the driver applies zero force.
    """

    def __init__(self, codec: CodecConfig, *, u_max: float, dac_lsb_n: float, watchdog_s: float) -> None:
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

    def sample(self, x: float, phi: float, end_stop: bool = False) -> bytes:
        """Sample the encoders and return an EncoderAngle payload.

        The sensor period is also the cycle of the driver's E2E check: a sample with no ForceCommand checked
        since the previous one counts NONEWDATA (Profile 1's tolerance to lost frames grows with it)."""
        self._rx.end_cycle()
        return self._tx.pack(phi, x, end_stop)

    def e2e_status(self) -> dict[str, int]:
        """ForceCommand receive statuses so far (E2E Profile 1 check results and refused frames), by name."""
        return dict(zip(RX_STATUS_NAMES, self._rx.counts))

    @property
    def encoder_saturations(self) -> int:
        return self._tx.saturations

    def on_force_frame(self, data: bytes, t: float) -> int:
        """Handle a received ForceCommand payload at time t; returns the codec's receive status."""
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
