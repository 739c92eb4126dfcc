"""The C firmware (controller/c/) loaded with ctypes, behind the interface of controller.firmware.Firmware.

``CFirmware(gains, law=..., ...)`` takes the same arguments as ``Firmware`` (and checks them the same way),
fills the C parameter struct once (gains, the observers' discrete matrices computed by controller.observers,
the frame layout from the DBC) and then only moves frames: ``receive`` is the C RX path for one frame,
``tick`` the C periodic task, writing into preallocated ctypes buffers. The telemetry (``state``, ``u_cmd``,
the counters, ...) is read from the C firmware's own telemetry block.

The C image has one static state struct, so one library holds one firmware: a new ``CFirmware`` on the same
library takes it over, and the older one refuses further calls (FirmwareError) instead of sharing state.
"""
from __future__ import annotations

import ctypes
import time
from pathlib import Path
from typing import Any, Callable

from bus.codec import RX_STATUS_NAMES, CodecConfig, FrameLayout, MessageLayout, SignalLayout
from bus.secoc import STATUS_NAMES as SECOC_STATUS_NAMES
from controller import cbuild
from controller.design import validate_gains
from controller.errors import BuildError, FirmwareError
from controller.firmware import (ARM_PHI_RAD, ARM_X_M, FRESHNESS_NAMES, TRIP_PHI_RAD, TRIP_X_M, Firmware,
                                 check_options)
from controller.laws import LAWS, OBSERVER_INITS, OBSERVERS, check_choice
from controller.observers import Eso, Hoicd

ABI_VERSION = 4
FIRMWARES = ("python", "c")
MAX_DLC = 64  # cfw.h CFW_MAX_DLC: a CAN FD frame's data


_INIT_ERRORS = {-1: "no parameters", -2: "a law, observer or option out of range", -3: "a non-positive period",
                -4: "a frame layout that does not fit its frame", -5: "a T-S bound with min >= max", -6: "an arm envelope not inside the trip envelope",
                -7: "a SecOC freshness window outside 1..255"}


def _structs(real: type) -> dict[str, type]:
    """ctypes mirrors of cfw.h's structs for one fw_real type (field order as in the header)."""

    class Signal(ctypes.Structure):
        _fields_ = [("scale", real), ("offset", real), ("raw_min", ctypes.c_int32), ("raw_max", ctypes.c_int32),
                    ("shift", ctypes.c_uint8), ("bits", ctypes.c_uint8), ("is_signed", ctypes.c_uint8),
                    ("pad_", ctypes.c_uint8)]

    class Message(ctypes.Structure):
        _fields_ = [("can_id", ctypes.c_uint32), ("data_id", ctypes.c_uint16), ("dlc", ctypes.c_uint8),
                    ("data_id_mode", ctypes.c_uint8)]

    u32 = ctypes.c_uint32

    class Params(ctypes.Structure):
        _fields_ = [("abi_version", u32), ("law", u32), ("observer", u32), ("x_hoicd", u32),
                    ("observer_init", u32), ("rearm_frames", u32), ("max_delta_counter_init", u32),
                    ("max_no_new_or_repeated_data", u32), ("sync_counter_init", u32), ("pad_", u32),
                    ("period_s", ctypes.c_double), ("timeout_s", ctypes.c_double),
                    ("status_period_s", ctypes.c_double),
                    ("u_max", real), ("trip_phi", real), ("trip_x", real), ("arm_phi", real), ("arm_x", real),
                    ("m_p", real), ("m_c", real), ("l", real), ("lqr_k", real * 4),
                    ("ts_f", (real * 16) * 2), ("ts_lo", real * 4), ("ts_hi", real * 4),
                    ("ref11_f", (real * 16) * 4), ("ref11_lo", real * 4), ("ref11_hi", real * 4),
                    ("phi_obs", real * 21), ("x_obs", real * 15),
                    ("encoder", Message), ("force", Message), ("status", Message),
                    *((name, Signal) for name in ("phi", "x", "end_stop", "force_n", "mode", "st_state", "st_crc",
                                                  "st_counter", "st_timeouts", "st_overruns", "st_trip")),
                    ("secoc", u32), ("secoc_window", u32), ("secoc_data_id", ctypes.c_uint16 * 3),
                    ("pad2_", ctypes.c_uint16), ("secoc_key", ctypes.c_uint8 * 16)]

    class Frame(ctypes.Structure):
        _fields_ = [("t", ctypes.c_double), ("can_id", u32), ("len", ctypes.c_uint8),
                    ("data", ctypes.c_uint8 * MAX_DLC), ("pad_", ctypes.c_uint8 * 3)]

    class Telemetry(ctypes.Structure):
        _fields_ = [("phi_meas", real), ("x_meas", real), ("phi_dot_hat", real), ("x_dot_hat", real),
                    ("u_cmd", real), ("state", u32), ("crc_errors", u32), ("counter_errors", u32),
                    ("length_errors", u32), ("timeouts", u32), ("tick_overruns", u32), ("frames_ok", u32),
                    ("frames_rejected", u32), ("nonfinite_faults", u32), ("last_rx_status", u32),
                    ("tx_saturations", u32), ("e2e_counts", u32 * len(RX_STATUS_NAMES)), ("trips", u32),
                    ("trip_reason", u32), ("arm_refusals", u32), ("pad_", u32), ("t_trip", ctypes.c_double),
                    ("secoc_counts", u32 * 3), ("pad2_", u32)]

    return {"Signal": Signal, "Message": Message, "Params": Params, "Frame": Frame, "Telemetry": Telemetry}


ctypes_mirrors = _structs  # for another image of the same core (controller.pil: the target's)
INIT_ERRORS = {**_INIT_ERRORS, -100: "a parameter image of the wrong size"}


u32_3 = ctypes.c_uint32 * 3


class Library:
    """A loaded C firmware image: its functions with their signatures, and the ctypes mirrors of its structs."""

    def __init__(self, path: Path, precision: str) -> None:
        self.path, self.precision = Path(path), precision
        try:
            dll = ctypes.CDLL(str(path))
        except OSError as exc:
            raise BuildError(f"cannot load the C firmware {str(path)!r}: {exc}") from exc
        self.dll = dll
        self.types = t = _structs(ctypes.c_double if precision == "double" else ctypes.c_float)
        dll.cfw_abi_size.argtypes, dll.cfw_abi_size.restype = [ctypes.c_uint32], ctypes.c_uint32
        for which, struct in enumerate((t["Params"], t["Frame"], t["Telemetry"],
                                        ctypes.c_double if precision == "double" else ctypes.c_float)):
            if dll.cfw_abi_size(which) != ctypes.sizeof(struct):
                raise BuildError(f"the C firmware {str(path)!r} does not match its Python mirror "
                                 f"(struct {which}: {dll.cfw_abi_size(which)} bytes, mirror {ctypes.sizeof(struct)})")
        dll.cfw_init.argtypes, dll.cfw_init.restype = [ctypes.POINTER(t["Params"])], ctypes.c_int
        dll.cfw_receive.argtypes = [ctypes.c_uint32, ctypes.c_char_p, ctypes.c_uint32, ctypes.c_double]
        dll.cfw_receive.restype = ctypes.c_uint32
        # frame arrays by address (c_void_p): a third cheaper per call than POINTER(Frame) arguments
        dll.cfw_tick.argtypes = [ctypes.c_double, ctypes.c_void_p, ctypes.c_uint32, ctypes.c_void_p,
                                 ctypes.c_uint32]
        dll.cfw_tick.restype = ctypes.c_uint32
        real = ctypes.c_double if precision == "double" else ctypes.c_float
        dll.cfw_law.argtypes, dll.cfw_law.restype = [real] * 4, real
        dll.cfw_aes128_encrypt.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_char_p]
        dll.cfw_aes128_encrypt.restype = None
        dll.cfw_aes_cmac.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32, ctypes.c_char_p]
        dll.cfw_aes_cmac.restype = None
        dll.cfw_telemetry.argtypes, dll.cfw_telemetry.restype = [], ctypes.c_void_p
        for name in ("cfw_secoc_freshness", "cfw_secoc_set_freshness"):
            getattr(dll, name).argtypes, getattr(dll, name).restype = [ctypes.POINTER(u32_3)], None
        self.telemetry = t["Telemetry"].from_address(dll.cfw_telemetry())
        self.owner: list[Any] = [None]  # the CFirmware that initialised the image last


_LIBRARIES: dict[tuple[str, str], Library] = {}


def load_library(precision: str = "double", path: Path | None = None) -> Library:
    """The C firmware library of a precision (built or taken from the cache once per process)."""
    key = (precision, str(path) if path else "")
    lib = _LIBRARIES.get(key)
    if lib is None:
        lib = Library(path or cbuild.build_library(precision), precision)
        _LIBRARIES[key] = lib
    return lib


def _signal(struct: type, s: SignalLayout) -> Any:
    return struct(scale=s.scale, offset=s.offset, raw_min=s.raw_min, raw_max=s.raw_max, shift=s.shift,
                  bits=s.bits, is_signed=int(s.signed))


def _message(struct: type, m: MessageLayout) -> Any:
    return struct(can_id=m.frame_id, data_id=m.data_id, dlc=m.dlc, data_id_mode=m.data_id_mode)


def make_params(lib: Library, gains: dict[str, Any], *, law: str, observer: str, period_s: float,
                layout: FrameLayout, u_max: float, timeout_s: float, rearm_frames: int, status_period_s: float,
                observer_init: str, x_hoicd: bool, trip_phi_rad: float = TRIP_PHI_RAD, trip_x_m: float = TRIP_X_M,
                arm_phi_rad: float = ARM_PHI_RAD, arm_x_m: float = ARM_X_M, secoc: Any = None) -> Any:
    """The C parameter struct from a (validated) gains document, the options, the frame layout and the SecOC
    configuration (a :class:`bus.secoc.SecOCConfig` or None).

    The observers' discrete matrices are those controller.observers computes for the Python firmware.
    """
    t = lib.types
    p = t["Params"]()
    p.abi_version = ABI_VERSION
    p.law, p.observer = LAWS.index(law), OBSERVERS.index(observer)
    p.x_hoicd, p.observer_init = int(x_hoicd), OBSERVER_INITS.index(observer_init)
    cfg = layout.config
    p.rearm_frames, p.max_delta_counter_init = rearm_frames, cfg.max_counter_delta
    p.max_no_new_or_repeated_data, p.sync_counter_init = cfg.max_no_new_or_repeated_data, cfg.sync_counter_init
    p.period_s, p.timeout_s, p.status_period_s = period_s, timeout_s, status_period_s
    plant = gains["plant"]
    p.trip_phi, p.trip_x, p.arm_phi, p.arm_x = trip_phi_rad, trip_x_m, arm_phi_rad, arm_x_m
    p.u_max, p.m_p, p.m_c, p.l = u_max, float(plant["m_p"]), float(plant["m_c"]), float(plant["l"])
    p.lqr_k[:] = [float(v) for v in gains["lqr"]["K"]]
    for section, f_name, lo_name, hi_name, n in (("ts", "ts_f", "ts_lo", "ts_hi", 2),
                                                 ("ref11", "ref11_f", "ref11_lo", "ref11_hi", 4)):
        rows = gains[section]["F"]
        cols = getattr(p, f_name)
        for j in range(n):
            cols[j][:] = [float(r[j]) for r in rows]
        bounds = gains[section]["bounds"]
        getattr(p, lo_name)[:] = [float(bounds[f"z{i}"][0]) for i in range(1, 5)]
        getattr(p, hi_name)[:] = [float(bounds[f"z{i}"][1]) for i in range(1, 5)]
    if observer == "hoicd":
        phi_m = Hoicd(period_s).coefficients
    elif observer == "eso":
        phi_m = Eso(period_s, m_p=plant["m_p"], m_c=plant["m_c"], l=plant["l"]).coefficients
    else:
        phi_m = ()
    p.phi_obs[:] = [*phi_m, *([0.0] * (21 - len(phi_m)))]
    p.x_obs[:] = list(Hoicd(period_s).coefficients) if x_hoicd else [0.0] * 15
    p.encoder, p.force, p.status = (_message(t["Message"], m) for m in (layout.encoder, layout.force, layout.status))
    sig = t["Signal"]
    enc, force, st = layout.encoder.signals, layout.force.signals, layout.status.signals
    p.phi, p.x, p.end_stop = _signal(sig, enc["PhiAngle"]), _signal(sig, enc["CartPosition"]), _signal(sig, enc["EndStop"])
    p.force_n, p.mode = _signal(sig, force["Force"]), _signal(sig, force["Mode"])
    p.st_state, p.st_crc, p.st_counter = (_signal(sig, st[n]) for n in ("State", "CrcErrors", "CounterErrors"))
    p.st_timeouts, p.st_overruns = _signal(sig, st["Timeouts"]), _signal(sig, st["TickOverruns"])
    p.st_trip = _signal(sig, st["TripReason"])
    if secoc is not None:
        p.secoc, p.secoc_window = 1, secoc.window
        p.secoc_data_id[:] = [secoc.data_id(n) for n in ("EncoderAngle", "ForceCommand", "ControllerStatus")]
        p.secoc_key[:] = list(secoc.key.secret())
    return p


class CFirmware:
    """The controller node's firmware in C, with the interface of controller.firmware.Firmware.

    Parameters are those of ``Firmware``, plus ``precision`` ("double": bit-identical to the Python firmware;
    "float": the single-precision build) and ``library`` (a prebuilt library path, default the cached build).
    """

    def __init__(self, gains: dict[str, Any], *, law: str = "integrated", observer: str = "hoicd",
                 period_s: float = 1e-3, codec: CodecConfig | None = None, u_max: float = 100.0,
                 timeout_s: float = 0.02, rearm_frames: int = 10, clock: Callable[[], float] | None = None,
                 status_period_s: float = 0.1, observer_init: str = "zero", cart_velocity: str = "auto",
                 trip_phi_rad: float = TRIP_PHI_RAD, trip_x_m: float = TRIP_X_M, arm_phi_rad: float = ARM_PHI_RAD,
                 arm_x_m: float = ARM_X_M, precision: str = "double", library: Path | None = None,
                 secoc: Any = None) -> None:
        check_options(law=law, observer=observer, observer_init=observer_init, cart_velocity=cart_velocity,
                      period_s=period_s, u_max=u_max, timeout_s=timeout_s, status_period_s=status_period_s,
                      trip_phi_rad=trip_phi_rad, trip_x_m=trip_x_m, arm_phi_rad=arm_phi_rad, arm_x_m=arm_x_m,
                      rearm_frames=rearm_frames)
        check_choice("controller.precision", precision, cbuild.PRECISIONS)
        gains = validate_gains(gains)
        if cart_velocity == "auto":
            cart_velocity = "hoicd" if observer != "none" else "difference"
        self.law, self.observer, self.period_s = law, observer, float(period_s)
        self.u_max, self.timeout_s, self.rearm_frames = float(u_max), float(timeout_s), rearm_frames
        self.status_period_s, self.observer_init, self.cart_velocity = float(status_period_s), observer_init, cart_velocity
        self.precision = precision
        self._clock = clock or time.monotonic
        layout = FrameLayout.load(codec)
        self._lib = lib = load_library(precision, library)
        self._params = make_params(lib, gains, law=law, observer=observer, period_s=float(period_s), layout=layout,
                                   u_max=float(u_max), timeout_s=float(timeout_s), rearm_frames=rearm_frames,
                                   status_period_s=float(status_period_s), observer_init=observer_init,
                                   x_hoicd=cart_velocity == "hoicd", trip_phi_rad=float(trip_phi_rad),
                                   trip_x_m=float(trip_x_m), arm_phi_rad=float(arm_phi_rad), arm_x_m=float(arm_x_m),
                                   secoc=secoc)
        self.trip_phi_rad, self.trip_x_m = float(trip_phi_rad), float(trip_x_m)
        self.arm_phi_rad, self.arm_x_m = float(arm_phi_rad), float(arm_x_m)
        Frame = lib.types["Frame"]
        self._tx = (Frame * 2)()
        self._tx_addr = ctypes.addressof(self._tx)
        self._tx_data = (ctypes.addressof(self._tx[0].data), ctypes.addressof(self._tx[1].data))
        self._c_receive, self._c_tick = lib.dll.cfw_receive, lib.dll.cfw_tick
        self._tm = lib.telemetry
        self._owner = lib.owner
        self._force_id, self._status_id = layout.force_id, layout.status_id
        self._force_dlc, self._status_dlc = layout.force_dlc, layout.status_dlc
        rc = lib.dll.cfw_init(ctypes.byref(self._params))
        ctypes.memset(ctypes.addressof(self._params.secoc_key), 0, 16)  # the firmware keeps its expanded key only
        self._secoc = secoc is not None
        if rc != 0:
            raise FirmwareError(f"the C firmware refused its parameters: {_INIT_ERRORS.get(rc, rc)}")
        self._owner[0] = self

    def _taken_over(self) -> FirmwareError:
        return FirmwareError(f"this C firmware's library {str(self._lib.path)!r} was initialised by another "
                             f"CFirmware since (one static state per image)")

    def receive(self, can_id: int, data: bytes, t: float | None = None) -> None:
        """RX interrupt: check an incoming frame (other IDs are ignored); `t` defaults to the clock."""
        if self._owner[0] is not self:
            raise self._taken_over()
        if t is None:
            t = self._clock()
        self._c_receive(can_id, data if type(data) is bytes else bytes(data), len(data), t)

    def tick(self, t: float | None = None) -> list[tuple[int, bytes]]:
        """One control period at time t (default the clock); returns the frames to send."""
        if self._owner[0] is not self:
            raise self._taken_over()
        if t is None:
            t = self._clock()
        n = self._c_tick(t, None, 0, self._tx_addr, 2)
        if self._secoc:  # secured PDUs: the length the firmware wrote
            out = [(self._force_id, ctypes.string_at(self._tx_data[0], self._tx[0].len))]
            if n == 2:
                out.append((self._status_id, ctypes.string_at(self._tx_data[1], self._tx[1].len)))
            return out
        out = [(self._force_id, ctypes.string_at(self._tx_data[0], self._force_dlc))]
        if n == 2:
            out.append((self._status_id, ctypes.string_at(self._tx_data[1], self._status_dlc)))
        return out

    # the same counters, interlock state and E2E statuses as the Python firmware, from the same attributes
    counters = Firmware.counters

    def e2e_status(self) -> dict[str, int]:
        """EncoderAngle receive statuses so far (E2E Profile 1 check results and refused frames), by name."""
        return dict(zip(RX_STATUS_NAMES, self._tm.e2e_counts))

    def secoc_status(self) -> dict[str, int] | None:
        """EncoderAngle authentication results (ok, mac_failed, freshness_failed); None without SecOC."""
        return dict(zip(SECOC_STATUS_NAMES, self._tm.secoc_counts)) if self._secoc else None

    def secoc_freshness(self) -> dict[str, int]:
        """The SecOC freshness values to keep between runs (:class:`bus.secoc.FreshnessStore`)."""
        fv = u32_3()
        self._lib.dll.cfw_secoc_freshness(fv)
        return dict(zip(FRESHNESS_NAMES, fv))

    def restore_secoc_freshness(self, values: dict[str, int]) -> None:
        """Resume the freshness values of an earlier run (names as :meth:`secoc_freshness` gives them)."""
        if self._owner[0] is not self:
            raise self._taken_over()
        self._lib.dll.cfw_secoc_set_freshness(u32_3(*(values.get(n, 0) for n in FRESHNESS_NAMES)))

    def law_value(self, x: float, x_dot: float, phi: float, phi_dot: float) -> float:
        """The configured law at a state, evaluated by the C firmware (unsaturated)."""
        if self._owner[0] is not self:
            raise self._taken_over()
        return self._lib.dll.cfw_law(x, x_dot, phi, phi_dot)

    # telemetry, read from the C firmware (the names of Firmware's attributes)
    state = property(lambda self: self._tm.state)
    phi_meas = property(lambda self: self._tm.phi_meas)
    x_meas = property(lambda self: self._tm.x_meas)
    phi_dot_hat = property(lambda self: self._tm.phi_dot_hat)
    x_dot_hat = property(lambda self: self._tm.x_dot_hat)
    u_cmd = property(lambda self: self._tm.u_cmd)
    crc_errors = property(lambda self: self._tm.crc_errors)
    counter_errors = property(lambda self: self._tm.counter_errors)
    length_errors = property(lambda self: self._tm.length_errors)
    timeouts = property(lambda self: self._tm.timeouts)
    tick_overruns = property(lambda self: self._tm.tick_overruns)
    frames_ok = property(lambda self: self._tm.frames_ok)
    frames_rejected = property(lambda self: self._tm.frames_rejected)
    nonfinite_faults = property(lambda self: self._tm.nonfinite_faults)
    trips = property(lambda self: self._tm.trips)
    trip_reason = property(lambda self: self._tm.trip_reason)
    t_trip = property(lambda self: self._tm.t_trip)
    arm_refusals = property(lambda self: self._tm.arm_refusals)
