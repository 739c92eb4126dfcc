"""The plant-side I/O board: encoder frames, force DAC, motor driver watchdog; and the watchdog in a run."""
import math

import pytest

from bus.codec import MODE_RUN, MODE_SAFE, RX_BAD_CRC, CodecConfig, EncoderRx, ForceTx, FrameLayout, usable
from hil.rig.ioboard import IoBoard
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario


def _board(**kw):
    args = dict(u_max=50.0, dac_lsb_n=0.05, watchdog_s=0.02)
    args.update(kw)
    return IoBoard(CodecConfig(), **args)


def test_encoder_frame_carries_quantised_angle_and_position():
    io = _board()
    rx = EncoderRx(FrameLayout.load(CodecConfig()))
    assert usable(rx.unpack(io.sample(0.12345, 0.3)))
    lsb = 2 * math.pi / 4096
    assert abs(rx.phi - 0.3) <= lsb / 2 and rx.phi == pytest.approx(round(0.3 / lsb) * lsb)
    assert abs(rx.x - 0.12345) <= 0.5e-4


def test_force_is_saturated_rounded_to_the_dac_and_zero_in_safe_mode():
    io, tx = _board(), ForceTx(FrameLayout.load(CodecConfig()))
    assert usable(io.on_force_frame(tx.pack(12.34, MODE_RUN), 0.0))
    assert io.u_applied == pytest.approx(12.35)  # 0.05 N DAC steps
    io.on_force_frame(tx.pack(80.0, MODE_RUN), 0.001)
    assert io.u_applied == 50.0
    io.on_force_frame(tx.pack(-80.0, MODE_RUN), 0.002)
    assert io.u_applied == -50.0
    io.on_force_frame(tx.pack(20.0, MODE_SAFE), 0.003)
    assert io.u_applied == 0.0


def test_bad_frames_are_rejected_and_leave_the_force_alone():
    io, tx = _board(), ForceTx(FrameLayout.load(CodecConfig()))
    io.on_force_frame(tx.pack(5.0), 0.0)
    bad = bytearray(tx.pack(9.0))
    bad[2] ^= 0x10
    assert io.on_force_frame(bytes(bad), 0.001) == RX_BAD_CRC
    assert io.u_applied == pytest.approx(5.0) and io.frames_rejected == 1


def test_watchdog_zeroes_the_force_after_its_timeout():
    io, tx = _board(), ForceTx(FrameLayout.load(CodecConfig()))
    io.on_force_frame(tx.pack(5.0), 1.0)
    assert io.trip_at == pytest.approx(1.02)
    assert io.check_watchdog(1.019) == pytest.approx(5.0)
    assert io.check_watchdog(1.02) == 0.0 and io.watchdog_trips == 1
    assert io.trip_at == math.inf
    io.on_force_frame(tx.pack(3.0), 1.05)  # a valid command re-arms the driver
    assert io.u_applied == pytest.approx(3.0)


def test_long_loss_bursts_trip_the_watchdog_and_the_firmware_safe_state(fmu_path):
    sc = load_scenario(None, ["run.progress=false", "run.duration_s=3", "bus.burst_drop_rate=0.01",
                              "bus.burst_length=60", "run.seed=3"])
    r = run_scenario(sc, None, record=False, fmu_path=fmu_path)
    m = r.metrics
    assert m["frames_dropped"] >= 60
    assert m["watchdog_trips"] >= 1 and m["firmware"]["timeouts"] >= 1
    assert 2.0 in set(r.trace["state"].tolist())  # the firmware said SAFE


@pytest.mark.parametrize("override, pattern", [
    ("sensor.cart_lsb_m=1e-6", r"'sensor.cart_lsb_m' \(1e-06\) leaves the 20-bit CartPosition signal a range of "
                               r"\+-0.5243 m, less than controller.trip_x_m \(20 m\)"),
    ("sensor.encoder_cpr=4194304", r"'sensor.encoder_cpr' \(4194304\) leaves the 20-bit PhiAngle signal"),
    ("actuator.force_lsb_n=0.001", r"'actuator.force_lsb_n' \(0.001\) leaves the 16-bit Force signal a range of "
                                   r"\+-32.77 N, less than actuator.u_max"),
])
def test_a_scaling_the_frames_cannot_carry_is_refused(override, pattern):
    from hil.errors import ConfigError
    from hil.rig.wiring import codec_config

    with pytest.raises(ConfigError, match=pattern):
        codec_config(load_scenario(None, [override]))
    codec_config(load_scenario("ideal"))  # the ideal rig's fine scaling still fits


@pytest.mark.parametrize("delta", [0, 1])
def test_loss_alone_never_costs_a_delivered_frame(fmu_path, delta):
    """E2E Profile 1 steps its counter tolerance at every check, NONEWDATA included: a lost frame costs only
    itself, even with MaxDeltaCounterInit = 0 (before Profile 1, a loss also cost the next frame)."""
    sc = load_scenario(None, ["run.progress=false", "run.duration_s=2", "bus.drop_rate=0.02", "run.seed=5",
                              f"bus.max_counter_delta={delta}"])
    m = run_scenario(sc, None, record=False, fmu_path=fmu_path).metrics
    assert m["frames_dropped"] > 40  # 2% of about 4000 frames
    assert m["frames_rejected"] == 0 and m["firmware"]["counter_errors"] == 0
    fw, io = m["firmware"]["e2e_status"], m["ioboard"]["e2e_status"]
    assert fw["oksomelost"] > 0 and io["oksomelost"] > 0 and fw["wrongsequence"] == io["wrongsequence"] == 0
    assert fw["nonewdata"] + io["nonewdata"] - 1 <= m["frames_dropped"]  # io: the first sample precedes any command
