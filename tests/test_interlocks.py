"""Interlocks: latched trips on the measured |phi| and |x| (FAULT, zero force, never re-armed), arming only inside
the arm envelope; in the rig, bus faults that make the pendulum fall end with zero force within one watchdog
period of the trip."""
from __future__ import annotations

import math

import cantools
import numpy as np
import pytest

from bus.codec import MODE_FAULT, MODE_RUN, MODE_SAFE, CodecConfig, EncoderTx, ForceRx, FrameLayout
from bus.dbc import default_dbc_path
from controller.design import cached_design
from controller.errors import ConfigError
from controller.firmware import STATE_FAULT, STATE_INIT, STATE_RUN, STATE_SAFE, Firmware
from hil.errors import ConfigError as ScenarioError
from hil.rig.master import run_scenario
from hil.rig.scenario import load_scenario

DT = 1e-3
LAYOUT = FrameLayout.load(CodecConfig())
DB = cantools.database.load_file(str(default_dbc_path()))
STATUS = DB.get_message_by_name("ControllerStatus")


@pytest.fixture(scope="module")
def gains():
    return cached_design()  # the rig runs use the same cached design


class Bench:
    """The firmware fed EncoderAngle frames at 1 kHz; the commands and heartbeats decoded (cantools for the
    heartbeat, an independent decoder of the DBC)."""

    def __init__(self, fw: Firmware) -> None:
        self.fw, self.tx, self.rx = fw, EncoderTx(LAYOUT), ForceRx(LAYOUT)
        self.k = 0
        self.status: list[dict] = []

    def step(self, phi: float | None, x: float = 0.0) -> tuple[float, int]:
        """One period: a frame with (phi, x) unless phi is None, then a tick; returns (force, mode)."""
        t = self.k * DT
        if phi is not None:
            self.fw.receive(LAYOUT.encoder_id, self.tx.pack(phi, x), t)
        for can_id, data in self.fw.tick(t):
            if can_id == LAYOUT.force_id:
                self.rx.unpack(data)
            elif can_id == LAYOUT.status_id:
                self.status.append(STATUS.decode(data, decode_choices=False))
        self.k += 1
        return self.rx.force, self.rx.mode

    def run(self, n: int, phi: float | None, x: float = 0.0) -> list[tuple[float, int, int]]:
        return [(*self.step(phi, x), self.fw.state) for _ in range(n)]


def _firmware(gains, **kw) -> Firmware:
    return Firmware(gains, status_period_s=DT, u_max=100.0, **kw)


@pytest.mark.parametrize("phi, x, reason, bits", [(1.6, 0.0, "phi", 1), (-1.9, 0.0, "phi", 1),
                                                  (0.1, 20.2, "x", 2), (0.1, -20.01, "x", 2), (2.5, -30.0, "phi+x", 3)])
def test_a_trip_latches_fault_with_zero_force_for_good(gains, phi, x, reason, bits):
    bench = Bench(_firmware(gains))
    out = bench.run(200, 0.05, 0.1)
    assert out[-1][2] == STATE_RUN and out[-1][1] == MODE_RUN and out[-1][0] != 0.0
    force, mode, state = bench.run(1, phi, x)[0]  # the tick that sees the measurement beyond the envelope
    assert (state, mode, force) == (STATE_FAULT, MODE_FAULT, 0.0)
    fw = bench.fw
    assert fw.trips == 1 and fw.t_trip == pytest.approx(200 * DT) and fw.u_cmd == 0.0
    assert bench.status[-1]["State"] == 3 and bench.status[-1]["TripReason"] == bits
    n_status = len(bench.status)
    # frames back inside the arm envelope, a comms loss and its recovery: FAULT stays, never re-armed
    after = bench.run(300, 0.0, 0.0) + bench.run(50, None) + bench.run(300, 0.01, 0.0)
    assert {(f, m, s) for f, m, s in after} == {(0.0, MODE_FAULT, STATE_FAULT)}
    assert fw.trips == 1 and fw.arm_refusals == 0
    assert len(bench.status) - n_status > 300  # heartbeats went on
    assert {(s["State"], s["TripReason"]) for s in bench.status[n_status:]} == {(3, bits)}
    c = fw.counters()
    assert (c["state"], c["fault_reason"], c["trips"], c["fault_time_s"]) == ("fault", reason, 1, fw.t_trip)


def test_the_envelope_itself_does_not_trip(gains):
    bench = Bench(_firmware(gains, trip_phi_rad=0.8, trip_x_m=2.0, arm_phi_rad=0.3, arm_x_m=1.0))
    bench.run(10, 0.0)
    lsb = 2 * math.pi / 4096
    edge = math.floor(0.8 / lsb) * lsb  # the largest encoder angle within 0.8 rad
    out = bench.run(50, edge, -2.0) + bench.run(50, -edge, 2.0)
    assert {s for _, _, s in out} == {STATE_RUN} and bench.fw.trips == 0
    assert bench.run(1, edge + lsb, 0.0)[0][2] == STATE_FAULT


def test_a_measurement_beyond_the_trip_envelope_before_the_first_arm_is_a_fault(gains):
    bench = Bench(_firmware(gains))
    assert bench.run(5, None) == [(0.0, MODE_SAFE, STATE_INIT)] * 5
    assert bench.run(1, 2.0)[0] == (0.0, MODE_FAULT, STATE_FAULT)
    assert bench.run(100, 0.0) == [(0.0, MODE_FAULT, STATE_FAULT)] * 100


def test_a_trip_in_safe_is_latched_too(gains):
    bench = Bench(_firmware(gains, rearm_frames=10))
    bench.run(100, 0.05)
    assert bench.run(30, None)[-1][2] == STATE_SAFE
    out = bench.run(5, 1.3) + bench.run(1, 1.7) + bench.run(100, 0.0)  # the pendulum fell while SAFE
    assert [s for _, _, s in out[:5]] == [STATE_SAFE] * 5
    assert {s for _, _, s in out[5:]} == {STATE_FAULT} and {f for f, _, _ in out} == {0.0}


@pytest.mark.parametrize("phi, x", [(0.6, 0.0), (-1.2, 0.0), (0.0, 2.0), (0.0, -15.0)])
def test_rearm_after_safe_is_refused_outside_the_arm_envelope(gains, phi, x):
    # the case of the report: after SAFE a spinning or displaced pendulum must not get the law's force
    bench = Bench(_firmware(gains, rearm_frames=10))
    bench.run(100, 0.05)
    assert bench.run(30, None)[-1][2] == STATE_SAFE
    out = bench.run(200, phi, x)  # good frames in a row, inside the trip envelope, outside the arm envelope
    assert set(out) == {(0.0, MODE_SAFE, STATE_SAFE)}
    assert bench.fw.arm_refusals == 200 - 9  # from the 10th good frame on, every tick would have re-armed
    assert bench.fw.trips == 0
    back = bench.run(1, 0.2, 0.5)[0]  # inside: the run of good frames is still unbroken, so it re-arms at once
    assert back[2] == STATE_RUN and back[1] == MODE_RUN


def test_the_first_arm_waits_for_the_arm_envelope(gains):
    bench = Bench(_firmware(gains, observer_init="measured"))
    out = bench.run(50, 0.5)
    assert set(out) == {(0.0, MODE_SAFE, STATE_INIT)} and bench.fw.arm_refusals == 50
    assert bench.run(1, 0.39)[0][2] == STATE_RUN


@pytest.mark.parametrize("kwargs, pattern", [
    ({"arm_phi_rad": 1.0, "trip_phi_rad": 1.0},
     r"arm_phi_rad \(1.0\) must be less than controller.trip_phi_rad \(1.0\)"),
    ({"arm_x_m": 20.0}, r"arm_x_m \(20.0\) must be less than controller.trip_x_m \(20.0\)"),
    ({"trip_phi_rad": -1.0}, r"trip_phi_rad must be a positive number, got -1.0"),
    ({"trip_x_m": math.nan}, r"trip_x_m must be a positive number, got nan"),
    ({"arm_x_m": True}, r"arm_x_m must be a positive number, got True"),
])
def test_firmware_envelopes_are_validated(gains, kwargs, pattern):
    with pytest.raises(ConfigError, match=pattern):
        Firmware(gains, **kwargs)


@pytest.mark.parametrize("overrides, pattern", [
    (["controller.arm_phi_rad=0.9", "controller.trip_phi_rad=0.5"],
     r"'controller.arm_phi_rad' \(0.9\) must be less than controller.trip_phi_rad \(0.5\)"),
    (["controller.arm_x_m=3.0", "controller.trip_x_m=2.5"],
     r"'controller.arm_x_m' \(3.0\) must be less than controller.trip_x_m \(2.5\)"),
    (["controller.trip_phi_rad=4"], r"'controller.trip_phi_rad' must be in \(0, pi\], got 4$"),
    (["controller.trip_x_m=0"], r"'controller.trip_x_m' must be in \(0, 1000\], got 0$"),
    (["plant.phi0=0.5"], r"'plant.phi0' \(0.5\) is outside the firmware's arm envelope controller.arm_phi_rad"),
    (["plant.x0=-2"], r"'plant.x0' \(-2.0\) is outside the firmware's arm envelope controller.arm_x_m"),
])
def test_scenario_envelopes_are_validated(overrides, pattern):
    with pytest.raises(ScenarioError, match=pattern):
        load_scenario(None, overrides)


def test_a_trip_the_encoder_cannot_reach_is_refused():
    from hil.rig.wiring import codec_config

    with pytest.raises(ScenarioError, match=r"'sensor.cart_lsb_m' \(5e-06\) leaves the 20-bit CartPosition signal "
                                            r"a range of \+-2.621 m, less than controller.trip_x_m \(20 m\)"):
        codec_config(load_scenario(None, ["sensor.cart_lsb_m=5e-6"]))
    codec_config(load_scenario(None, ["sensor.cart_lsb_m=5e-6", "controller.trip_x_m=2.5"]))
    with pytest.raises(ScenarioError, match=r"'sensor.encoder_cpr' \(2097152\) leaves the 20-bit PhiAngle signal a "
                                            r"range of \+-1.571 rad, less than controller.trip_phi_rad \(2 rad\)"):
        codec_config(load_scenario(None, ["sensor.encoder_cpr=2097152", "controller.trip_phi_rad=2"]))


# -- in the rig ------------------------------------------------------------------------------------------------

FALLING = {  # bus faults that make the pendulum fall with the default controller: (overrides, trip in RUN)
    # loss and payload faults: the firmware times out into SAFE, the pendulum falls unpowered, re-arming is
    # refused outside the arm envelope, and the first frames that get through trip the interlock
    "loss": (["bus.drop_rate=0.9"], False),
    "payload": (["bus.payload_fault_rate=0.9"], False),
    # 50 ms each way: the loop is unstable and trips in RUN at full force; the watchdog must outlast the latency
    "latency": (["bus.latency_s=0.05", "actuator.watchdog_s=0.1"], True),
    "latency+loss": (["bus.latency_s=0.05", "actuator.watchdog_s=0.1", "bus.drop_rate=0.5"], True),
}


def _check_fall_ends_with_zero_force(fmu_path, fault: str, seed: int, duration_s: float) -> None:
    overrides, in_run = FALLING[fault]
    sc = load_scenario(None, ["run.progress=false", f"run.duration_s={duration_s}", f"run.seed={seed}", *overrides])
    r = run_scenario(sc, None, record=False, fmu_path=fmu_path)
    fw, a = r.metrics["firmware"], r.trace
    assert fw["trips"] == 1 and fw["state"] == "fault", f"{fault} seed {seed}: no trip"
    t_trip, watchdog = fw["fault_time_s"], sc["actuator.watchdog_s"]
    at, after = a["t"] == t_trip, a["t"] >= t_trip
    # the trip came at the first tick whose measurement left the envelope
    beyond = (np.abs(a["phi_meas"]) > math.pi / 2) | (np.abs(a["x_meas"]) > 20.0)
    assert beyond[at].all() and not beyond[a["t"] < t_trip].any()
    assert np.all(a["state"][after] == STATE_FAULT) and np.all(a["u_cmd"][after] == 0.0)
    # the FMU's force input (every change of it): zero from one watchdog period after the trip to the end
    t_in, u_in = r.inputs["t"], r.inputs["u"]
    if in_run:  # the case under test: full force at the trip
        assert a["state"][a["t"] < t_trip][-1] == STATE_RUN
        assert u_in[np.searchsorted(t_in, t_trip, side="right") - 1] != 0.0
    first = np.searchsorted(t_in, t_trip + watchdog, side="right") - 1  # the value in force then, and later ones
    assert np.all(u_in[first:] == 0.0), f"{fault} seed {seed}: force {u_in[first:]} after the trip"
    assert np.all(a["u_applied"][a["t"] >= t_trip + watchdog] == 0.0)


@pytest.mark.parametrize("fault", sorted(FALLING))
def test_a_fall_ends_with_zero_force_within_one_watchdog_period(fmu_path, fault):
    _check_fall_ends_with_zero_force(fmu_path, fault, seed=1, duration_s=2.0)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 2, 3, 4, 5])
@pytest.mark.parametrize("fault", sorted(FALLING))
def test_a_fall_ends_with_zero_force_every_time(fmu_path, fault, seed):
    _check_fall_ends_with_zero_force(fmu_path, fault, seed=seed, duration_s=6.0)
