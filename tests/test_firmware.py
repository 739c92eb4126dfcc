"""Firmware fed frames by the test: law reproduction within quantisation, SAFE state, fault handling."""
import copy
import math

import pytest

import controller.firmware as firmware_module

from bus.codec import MODE_RUN, MODE_SAFE, CodecConfig, EncoderTx, ForceRx, FrameLayout, StatusRx, usable
from controller.design import cached_design
from controller.firmware import STATE_INIT, STATE_RUN, STATE_SAFE, Firmware
from controller.laws import LAWS, OBSERVERS, make_law
from controller.observers import Hoicd
from controller.errors import ConfigError

DT = 1e-3


@pytest.fixture(scope="module")
def gains():
    return cached_design()  # the rig's default design, from the build cache (solved once)


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def trajectory(t, w=3.0):
    """phi, phi_dot, x, x_dot of a smooth test motion at angular frequency w."""
    return 0.2 * math.sin(w * t), 0.2 * w * math.cos(w * t), 0.1 * math.sin(w * t / 2), 0.05 * w * math.cos(w * t / 2)


def run(fw, codec, clock, n, start=0, send=True, w=3.0):
    layout = FrameLayout.load(codec)
    tx = getattr(fw, "_test_tx", None) or EncoderTx(layout)
    fw._test_tx = tx
    rx = ForceRx(layout)
    out = []
    for k in range(start, start + n):
        clock.t = k * DT
        phi, _, x, _ = trajectory(clock.t, w)
        if send:
            fw.receive(layout.encoder_id, tx.pack(phi, x))
        frames = fw.tick()
        force = [d for i, d in frames if i == layout.force_id]
        assert len(force) == 1
        rx.unpack(force[0])
        out.append((clock.t, rx.force, rx.mode))
    return out


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("observer", OBSERVERS)
def test_tick_reproduces_law_of_its_estimates(gains, law, observer):
    codec = CodecConfig()
    clock = Clock()
    fw = Firmware(gains, law=law, observer=observer, clock=clock, u_max=300.0)
    ref = make_law(law, gains)
    layout = FrameLayout.load(codec)
    tx, rx = EncoderTx(layout), ForceRx(layout)
    lsb_phi = 2 * math.pi / codec.encoder_cpr
    for k in range(300):
        clock.t = k * DT
        phi, _, x, _ = trajectory(clock.t)
        fw.receive(layout.encoder_id, tx.pack(phi, x))
        rx.unpack(fw.tick()[0][1])
        assert fw.state == STATE_RUN and rx.mode == MODE_RUN
        assert abs(fw.phi_meas - phi) <= lsb_phi / 2 + 1e-12 and abs(fw.x_meas - x) <= 0.5e-4 + 1e-12
        u = ref(fw.x_meas, fw.x_dot_hat, fw.phi_meas, fw.phi_dot_hat)
        assert fw.u_cmd == u and rx.force == pytest.approx(u, abs=codec.force_lsb_n / 2 + 1e-9)


@pytest.mark.parametrize("law", LAWS)
@pytest.mark.parametrize("observer", ["hoicd", "eso"])
def test_tick_follows_law_of_true_state_with_fine_encoder(gains, law, observer):
    # with a 2^18-count encoder the errors left are the 0.01 N force LSB and the observers' lag: at 0.5 rad/s
    # the differentiator lags 3 * 0.5 / 100 rad, i.e. 1.5e-3 rad/s on phi_dot, about 0.04 N through the gains
    codec = CodecConfig(encoder_cpr=2 ** 18, cart_lsb_m=1e-6)
    clock = Clock()
    fw = Firmware(gains, law=law, observer=observer, codec=codec, clock=clock, observer_init="measured")
    ref = make_law(law, gains)
    out = run(fw, codec, clock, 1500, w=0.5)
    for t, force, _ in out[300:]:
        phi, phi_dot, x, x_dot = trajectory(t, 0.5)
        # the ESO must also track f = phi_ddot - b u, which here contains the commanded force (measured 0.08 N)
        assert force == pytest.approx(ref(x, x_dot, phi, phi_dot), abs=0.05 if observer == "hoicd" else 0.1)


def test_safe_on_timeout_and_rearm_after_good_run(gains):
    codec, clock = CodecConfig(), Clock()
    fw = Firmware(gains, clock=clock, timeout_s=0.02, rearm_frames=5)
    assert fw.state == STATE_INIT
    fw.tick(0.0)
    assert fw.state == STATE_INIT and fw.u_cmd == 0.0
    out = run(fw, codec, clock, 50)
    assert fw.state == STATE_RUN and out[-1][2] == MODE_RUN and out[-1][1] != 0.0
    last_frame_t = out[-1][0]
    out = run(fw, codec, clock, 30, start=50, send=False)
    for t, force, mode in out:
        if t - last_frame_t <= 0.02 + 1e-9:
            assert mode == MODE_RUN
        else:
            assert mode == MODE_SAFE and force == 0.0
    assert fw.state == STATE_SAFE and fw.timeouts == 1 and fw.u_cmd == 0.0
    out = run(fw, codec, clock, 5, start=80)
    assert [m for _, _, m in out] == [MODE_SAFE] * 4 + [MODE_RUN]
    assert fw.state == STATE_RUN and fw.timeouts == 1


def test_bad_frames_counted_and_ignored(gains):
    codec, clock = CodecConfig(), Clock()
    layout = FrameLayout.load(codec)
    fw = Firmware(gains, clock=clock, rearm_frames=3)
    tx = EncoderTx(layout)
    good = tx.pack(0.1, 0.01)
    fw.receive(layout.encoder_id, good)  # INITIAL: taken
    phi0 = fw.phi_meas
    corrupt = bytes([good[0]]) + bytes([good[1]]) + bytes([good[2] ^ 0x10]) + good[3:]
    fw.receive(layout.encoder_id, tx.pack(0.3, 0.02)[:1] + corrupt[1:])
    assert fw.crc_errors == 1 and fw.phi_meas == phi0
    fw.receive(layout.encoder_id, good)  # repeated alive counter
    assert fw.counter_errors == 1
    for _ in range(3):
        tx.pack(0.2, 0.0)  # lost frames: the next counter is 5 steps on, past E2E Profile 1's tolerance of 4
    fw.receive(layout.encoder_id, tx.pack(0.25, 0.0))
    assert fw.counter_errors == 2 and fw.phi_meas == phi0
    assert fw.length_errors == 0
    fw.receive(layout.encoder_id, good[:5])  # wrong length
    assert fw.length_errors == 1 and fw.crc_errors == 1 and fw.counter_errors == 2
    fw.receive(0x7FF, good)  # someone else's frame: not ours, not counted
    assert fw.frames_ok == 1 and fw.frames_rejected == 4 and fw.length_errors == 1
    # Profile 1 with SyncCounterInit 0: the reference stays at counter 0 and the tolerance grows by one per check
    # as the counter does, so counters 6..14 stay WRONGSEQUENCE, 0 is REPEATED and 1 is OK again
    for n in range(1, 16):
        fw.receive(layout.encoder_id, tx.pack(0.05, 0.0))
        if fw.frames_ok == 2:
            break
    assert n == 11 and fw.counter_errors == 2 + 10 and abs(fw.phi_meas - 0.05) < 1e-3
    status = fw.e2e_status()
    assert (status["initial"], status["wrongcrc"], status["bad_length"], status["ok"]) == (1, 1, 1, 1)
    assert (status["repeated"], status["wrongsequence"], status["oksomelost"]) == (2, 10, 0)


def test_non_finite_never_reaches_the_output(gains, monkeypatch):
    # Gains that no document check saw (load_gains refuses |value| > 1e9; a board may take its parameters from
    # flash): the firmware's own guard is the last line.
    monkeypatch.setattr(firmware_module, "validate_gains", lambda doc, *a, **k: doc)
    huge = copy.deepcopy(gains)
    huge["lqr"]["K"] = [1e308, 1e308, 1e308, 1e308]  # finite gains whose products overflow to inf
    codec, clock = CodecConfig(), Clock()
    fw = Firmware(huge, law="lqr", clock=clock)
    out = run(fw, codec, clock, 20)
    assert all(force == 0.0 and math.isfinite(force) for _, force, _ in out[1:])
    assert fw.nonfinite_faults >= 19 and fw.u_cmd == 0.0 and fw.state == STATE_RUN


def test_output_saturates(gains):
    codec, clock = CodecConfig(), Clock()
    fw = Firmware(gains, law="lqr", observer="none", clock=clock, u_max=5.0)
    out = run(fw, codec, clock, 100)
    assert max(abs(f) for _, f, _ in out) == pytest.approx(5.0)


def test_status_heartbeat(gains):
    codec, clock = CodecConfig(), Clock()
    layout = FrameLayout.load(codec)
    fw = Firmware(gains, clock=clock, status_period_s=0.1)
    srx = StatusRx(layout)
    tx = EncoderTx(layout)
    n_status = 0
    for k in range(1000):
        clock.t = k * DT
        frame = tx.pack(0.01, 0.0)
        if k == 500:
            frame = bytes([frame[0] ^ 1]) + frame[1:]
        fw.receive(layout.encoder_id, frame)
        for can_id, data in fw.tick():
            if can_id == layout.status_id:
                n_status += 1
                assert usable(srx.unpack(data))
    assert n_status == 10 and srx.state == STATE_RUN and srx.crc_errors == 1


@pytest.mark.parametrize("kwargs, field", [({"law": "pid"}, "law"), ({"observer": "kalman"}, "observer"),
                                           ({"u_max": 0.0}, "u_max"), ({"rearm_frames": 0}, "rearm_frames"),
                                           ({"timeout_s": math.nan}, "timeout_s")])
def test_firmware_config_is_validated(gains, kwargs, field):
    with pytest.raises(ConfigError, match=field):
        Firmware(gains, **kwargs)


@pytest.mark.parametrize("observer", OBSERVERS)
@pytest.mark.parametrize("cart_velocity", ["auto", "hoicd", "difference"])
def test_cart_velocity_option_selects_the_x_dot_estimator(gains, observer, cart_velocity):
    codec, clock = CodecConfig(), Clock()
    layout = FrameLayout.load(codec)
    fw = Firmware(gains, observer=observer, clock=clock, cart_velocity=cart_velocity, u_max=300.0)
    use_hoicd = cart_velocity == "hoicd" or (cart_velocity == "auto" and observer != "none")
    assert fw.cart_velocity == ("hoicd" if use_hoicd else "difference")
    ref = Hoicd(DT)
    tx = EncoderTx(layout)
    x_prev = None
    for k in range(200):
        clock.t = k * DT
        phi, _, x, _ = trajectory(clock.t)
        fw.receive(layout.encoder_id, tx.pack(phi, x))
        fw.tick()
        if use_hoicd:  # the same differentiator started at zero, fed the same quantised samples
            assert fw.x_dot_hat == ref.update(fw.x_meas)
        else:  # closed form of the backward difference
            expected = 0.0 if x_prev is None else (fw.x_meas - x_prev) / DT
            assert fw.x_dot_hat == pytest.approx(expected, rel=1e-12, abs=1e-12)
        x_prev = fw.x_meas


def test_cart_velocity_is_validated(gains):
    with pytest.raises(ConfigError, match="cart_velocity.*'kalman'"):
        Firmware(gains, cart_velocity="kalman")


@pytest.mark.parametrize("observer", OBSERVERS)
def test_rearm_after_safe_resumes_at_the_laws_value(gains, observer):
    # the paper's start-up (observers at zero) applies to the first arm only; after SAFE the observers restart
    # at the held measurement, so the command resumes at law(x, 0, phi, 0) instead of slamming to +-u_max
    codec = CodecConfig()
    layout = FrameLayout.load(codec)
    tx = EncoderTx(layout)
    fw = Firmware(gains, observer=observer, rearm_frames=5, timeout_s=0.02, observer_init="zero")
    law = make_law("integrated", gains)
    after = []
    for k in range(1100):
        t = k * DT
        if not 800 <= k < 850:  # 50 ms without frames: SAFE
            fw.receive(layout.encoder_id, tx.pack(0.05, 0.3), t)
        was_safe = fw.state == STATE_SAFE
        fw.tick(t)
        if k >= 850:
            after.append((fw.state, fw.u_cmd))
        if k == 849:
            assert was_safe and fw.timeouts == 1
    assert fw.state == STATE_RUN and sum(s == STATE_RUN for s, _ in after) >= 240
    ref = law(fw.x_meas, 0.0, fw.phi_meas, 0.0)  # about 6.8 N
    # the ESO starts with f_hat = 0 while f = -b u, which moves phi_dot_hat for ~3 eps (measured 0.67 N peak)
    tol = 1e-6 if observer != "eso" else 1.0
    assert max(abs(u - ref) for s, u in after if s == STATE_RUN) <= tol


def _enter_safe(fw, layout, tx):
    for k in range(50):
        fw.receive(layout.encoder_id, tx.pack(0.01, 0.0), k * DT)
        fw.tick(k * DT)
    for k in range(50, 80):
        fw.tick(k * DT)
    assert fw.state == STATE_SAFE
    return 80


@pytest.mark.parametrize("ticking", [True, False], ids=["ticks-in-gap", "no-ticks-in-gap"])
def test_rearm_needs_a_run_without_gaps(gains, ticking):
    # 3 good frames, 267 ms of silence, 7 good frames is not a run of 10; 3 more frames complete one
    layout = FrameLayout.load(CodecConfig())
    tx = EncoderTx(layout)
    fw = Firmware(gains, rearm_frames=10, timeout_s=0.02)
    k = _enter_safe(fw, layout, tx)

    def frames(n):
        nonlocal k
        states = []
        for _ in range(n):
            fw.receive(layout.encoder_id, tx.pack(0.01, 0.0), k * DT)
            fw.tick(k * DT)
            states.append(fw.state)
            k += 1
        return states

    assert frames(3) == [STATE_SAFE] * 3
    for _ in range(267):
        if ticking:
            fw.tick(k * DT)
        k += 1
    assert frames(7) == [STATE_SAFE] * 7
    assert frames(3) == [STATE_SAFE] * 2 + [STATE_RUN]
