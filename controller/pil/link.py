"""The rig's side of processor-in-the-loop: ``QemuFirmware``, the controller firmware running on the target.

It has the interface of ``controller.firmware.Firmware`` (``receive``, ``tick``, the telemetry attributes,
``counters``), so the rig ticks it like the host firmwares. Every byte goes through python-can's own ``slcan``
interface, the driver of USB-CAN adapters, over the target's UART on ``bufsocket://127.0.0.1:PORT``.

Lockstep (docs/pil.md has the sequence): ``receive`` holds each frame with its arrival time; ``tick(t)`` sends
them, each after a PIL_ID_RXTIME frame with its time, then PIL_ID_TICK with t, and reads until PIL_ID_END: the
frames the firmware sends, its telemetry for the tick (the trace's phi_meas, phi_dot_hat, u_cmd, ...), and the
SysTick counts cfw_tick took. Nothing depends on the target's clock, so a run repeats exactly.
"""
from __future__ import annotations

import contextlib
import ctypes
import errno
import math
import struct
import time
from pathlib import Path
from typing import Any

import can
import serial

from bus.codec import RX_STATUS_NAMES, CodecConfig, FrameLayout
from controller import cfirmware
from controller.design import validate_gains
from controller.errors import BuildError, ControllerError, FirmwareError
from controller.firmware import (ARM_PHI_RAD, ARM_X_M, STATE_NAMES, TRIP_PHI_RAD, TRIP_X_M, TRIP_REASON_NAMES,
                                 check_options)
from controller.pil import image
from controller.pil.target import QemuTarget, missing_qemu

if "controller.pil" not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append("controller.pil")  # bufsocket://

# the reserved IDs of controller/c/bsp/pil.h
ID_PARAMS, ID_INFO, ID_INIT, ID_RXTIME, ID_TICK, ID_DUMP, ID_ECHO, ID_FAULT_TEST = (
    0x1FFF0000, 0x1FFFFF00, 0x1FFFFF01, 0x1FFFFF02, 0x1FFFFF03, 0x1FFFFF04, 0x1FFFFF05, 0x1FFFFF0F)
ID_MATH, ID_MATH_SIN, ID_MATH_COS = 0x1FFFFF06, 0x1FFFFF84, 0x1FFFFF85
ID_START, ID_STOP, ID_STOPPED = 0x1FFFFF07, 0x1FFFFF08, 0x1FFFFF86
TIMER_HZ = 25_000_000  # SysTick and timer 0 of mps2-an386
ID_INFO_REPLY, ID_INIT_REPLY, ID_END, ID_STACK, ID_ERROR = 0x1FFFFF80, 0x1FFFFF81, 0x1FFFFF82, 0x1FFFFF83, 0x1FFFFF8E
ID_TICK_TM, ID_DUMP_TM, ID_FAULT = 0x1FFFFF90, 0x1FFFFFA0, 0x1FFFFFF0
PIL_ERRORS = {1: "a tick before a successful init", 2: "a frame without its arrival time",
              3: "more frames in one tick than the firmware holds", 4: "a parameter chunk beyond the struct",
              5: "a reserved frame of the wrong length"}
FIRMWARES = {"qemu-m4": "double", "qemu-m4-float": "float"}
INSTRUCTIONS_PER_SYSTICK = 40  # -icount shift=0: 1 instruction per ns; SysTick at 25 MHz: 40 ns a count
BOOT_S = 10.0     # QEMU's start and the first answer of the target
ANSWER_S = 2.0    # a tick's answer; longer and the target has stopped answering
BITRATES = (10000, 20000, 50000, 100000, 125000, 250000, 500000, 750000, 1000000)


class TargetError(ControllerError):
    """The target refused something (its parameters, a protocol error) or does not match the host's mirror."""


class TargetLostError(ControllerError, ConnectionError):
    """The target stopped answering (or its link closed): an I/O error naming the port and the last tick."""

    def __init__(self, port: str, message: str) -> None:
        super().__init__(errno.ETIMEDOUT, message, port)
        self.port = port


def _rtype(precision: str) -> type:
    return ctypes.c_double if precision == "double" else ctypes.c_float


class QemuFirmware:
    """The C firmware on the emulated Cortex-M4F, with the interface of controller.firmware.Firmware.

    Parameters are those of ``CFirmware`` (``precision``: "double" or "float"), plus ``elf`` (a prebuilt image,
    default the cached build) and ``realtime`` (QEMU without -icount, for ``start_realtime``: the firmware then
    ticks on its own SysTick). The target starts in the constructor and ends in ``close``.
    """

    def __init__(self, gains: dict[str, Any], *, law: str = "integrated", observer: str = "hoicd",
                 period_s: float = 1e-3, codec: CodecConfig | None = None, u_max: float = 100.0,
                 timeout_s: float = 0.02, rearm_frames: int = 10, clock: Any = None,
                 status_period_s: float = 0.1, observer_init: str = "zero", cart_velocity: str = "auto",
                 trip_phi_rad: float = TRIP_PHI_RAD, trip_x_m: float = TRIP_X_M, arm_phi_rad: float = ARM_PHI_RAD,
                 arm_x_m: float = ARM_X_M, precision: str = "double", elf: Path | None = None,
                 realtime: bool = False) -> None:
        why = missing_qemu()  # before any build: the cheapest refusal first
        if why is not None:
            raise BuildError(f"controller.firmware qemu-m4 needs QEMU: {why}")
        check_options(law=law, observer=observer, observer_init=observer_init, cart_velocity=cart_velocity,
                      period_s=period_s, u_max=u_max, timeout_s=timeout_s, status_period_s=status_period_s,
                      trip_phi_rad=trip_phi_rad, trip_x_m=trip_x_m, arm_phi_rad=arm_phi_rad, arm_x_m=arm_x_m,
                      rearm_frames=rearm_frames)
        gains = validate_gains(gains)
        if cart_velocity == "auto":
            cart_velocity = "hoicd" if observer != "none" else "difference"
        self.precision = precision
        self.trip_phi_rad, self.trip_x_m, self.arm_phi_rad, self.arm_x_m = (
            float(trip_phi_rad), float(trip_x_m), float(arm_phi_rad), float(arm_x_m))
        self._types = types = cfirmware.ctypes_mirrors(_rtype(precision))
        self._params = cfirmware.make_params(
            _Mirror(types), gains, law=law, observer=observer, period_s=float(period_s),
            layout=FrameLayout.load(codec), u_max=float(u_max), timeout_s=float(timeout_s), rearm_frames=rearm_frames,
            status_period_s=float(status_period_s), observer_init=observer_init, x_hoicd=cart_velocity == "hoicd",
            trip_phi_rad=float(trip_phi_rad), trip_x_m=float(trip_x_m), arm_phi_rad=float(arm_phi_rad),
            arm_x_m=float(arm_x_m))
        self.elf = Path(elf) if elf is not None else image.build_image(precision)
        self.sizes = image.image_sizes(self.elf)
        self._tm = types["Telemetry"]()  # the last full telemetry (a dump), fields by name
        self._tick_fmt = struct.Struct("<5dII" if precision == "double" else "<5fII")
        self._tick_frames = -(-self._tick_fmt.size // 8)
        self.phi_meas = self.x_meas = self.phi_dot_hat = self.x_dot_hat = self.u_cmd = 0.0
        self.state, self.frames_rejected = 0, 0
        self._pending: list[tuple[int, bytes, float]] = []
        self.ticks = 0
        self.last_t = math.nan
        self.systick_counts: list[int] = []
        self.round_trip_s: list[float] = []  # wall time of each tick's exchange
        self.stack_used: int | None = None
        self.rx_overruns: int | None = None
        self.hardfault: dict[str, int] | None = None
        self.lost: str | None = None
        self._dumped = False
        self.bus: Any = None
        self.realtime = realtime
        self.rt_ticks: int | None = None
        self.rt_lost: int | None = None
        self.rt_drain_s: float | None = None
        for attempt in range(3):  # another process may take the free port before QEMU binds it: another port
            self.target = QemuTarget(self.elf, icount=not realtime)
            self.url = f"bufsocket://127.0.0.1:{self.target.port}"
            try:
                self._connect(BOOT_S)
                self._initialise()
                break
            except TargetLostError:
                exited = not self.target.alive()  # QEMU could not bind its port (or failed otherwise)
                self.close()
                if not exited or attempt == 2:
                    raise
            except BaseException:
                self.close()
                raise

    # --- the link -------------------------------------------------------------------------------------------
    def _connect(self, boot_s: float) -> None:
        try:
            self.bus = open_slcan(self.target, boot_s)
        except TargetLostError as exc:
            raise self._lost_at_start(exc.strerror) from None

    def _lost_at_start(self, what: str) -> TargetLostError:
        out = [ln for ln in self.target.output().splitlines() if "warning:" not in ln]
        return TargetLostError(self.url, f"the target ({image.BOARD} in QEMU, pid {self.target.pid}) did not "
                                         f"start: {what}" + (f"; QEMU said: {out[-1]}" if out else ""))

    def _send(self, can_id: int, data: bytes = b"", extended: bool = True) -> None:
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=extended))

    def _expect(self, can_id: int, what: str, *, while_busy: bool = False) -> can.Message:
        """The next frame of ``can_id``; lost after ANSWER_S without it (``while_busy``: without any frame, as when
        a backlog of the firmware's own frames drains first)."""
        deadline = time.monotonic() + ANSWER_S
        while True:
            msg = self.bus.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                raise self._lost(what)
            if msg.is_extended_id and msg.arbitration_id == can_id:
                return msg
            if while_busy:
                deadline = time.monotonic() + ANSWER_S
            self._special(msg)

    def _special(self, msg: can.Message) -> None:
        """A reserved frame out of turn: a protocol error or a HardFault report."""
        if not msg.is_extended_id:
            return
        if msg.arbitration_id == ID_ERROR:
            code, detail = struct.unpack("<II", msg.data)
            raise TargetError(f"the target on {self.url} reported a protocol error: "
                              f"{PIL_ERRORS.get(code, code)} (detail 0x{detail:X})")
        if ID_FAULT <= msg.arbitration_id < ID_FAULT + 3:
            self._hardfault(msg)

    def _hardfault(self, first: can.Message) -> None:
        words = {first.arbitration_id - ID_FAULT: first.data}
        deadline = time.monotonic() + 0.5
        while len(words) < 3 and time.monotonic() < deadline:
            msg = self.bus.recv(0.1)
            if msg is not None and msg.is_extended_id and ID_FAULT <= msg.arbitration_id < ID_FAULT + 3:
                words[msg.arbitration_id - ID_FAULT] = msg.data
        raw = b"".join(bytes(words.get(i, b"\0" * 8)) for i in range(3))
        pc, lr, xpsr, cfsr, hfsr, addr = struct.unpack("<6I", raw)
        self.hardfault = {"pc": pc, "lr": lr, "xpsr": xpsr, "cfsr": cfsr, "hfsr": hfsr, "fault_address": addr,
                          "tick": self.ticks + 1, "t_s": self.last_t}
        raise _HardFault()

    def _lost(self, what: str) -> TargetLostError:
        state = "exited" if not self.target.alive() else "running"
        self.lost = (f"the target stopped answering: no {what} within {ANSWER_S:g} s after tick {self.ticks} "
                     f"(t = {self.last_t:.6g} s; QEMU pid {self.target.pid} {state})")
        return TargetLostError(self.url, self.lost)

    def _initialise(self) -> None:
        self._send(ID_INFO)
        info = self._expect(ID_INFO_REPLY, "answer to INFO").data
        abi, real, n_params, n_tm, stack = struct.unpack("<BBHHH", info)
        mirror = (cfirmware.ABI_VERSION, ctypes.sizeof(_rtype(self.precision)), ctypes.sizeof(self._params),
                  ctypes.sizeof(self._tm))
        if (abi, real, n_params, n_tm) != mirror:
            raise TargetError(f"the target's image {str(self.elf)!r} does not match the host's mirror: ABI "
                              f"{abi}, fw_real {real} B, params {n_params} B, telemetry {n_tm} B, expected "
                              f"{mirror[0]}, {mirror[1]} B, {mirror[2]} B, {mirror[3]} B")
        raw = bytes(self._params)
        for k in range(0, len(raw), 8):
            self._send(ID_PARAMS + k // 8, raw[k:k + 8])
        self._send(ID_INIT, struct.pack("<I", len(raw)))
        rc, _ = struct.unpack("<iI", self._expect(ID_INIT_REPLY, "answer to INIT").data)
        if rc != 0:
            raise FirmwareError(f"the C firmware on the target refused its parameters: "
                                f"{cfirmware.INIT_ERRORS.get(rc, rc)}")

    # --- Firmware's interface -------------------------------------------------------------------------------
    def receive(self, can_id: int, data: bytes, t: float | None = None) -> None:
        """A frame the controller received at time t: held, and sent to the target before the next tick."""
        self._pending.append((can_id, bytes(data), float(t if t is not None else self.last_t)))

    def tick(self, t: float) -> list[tuple[int, bytes]]:
        """One control period on the target at time t; returns the frames it sends (none once it faulted)."""
        if self.hardfault is not None:
            self._pending.clear()
            return []
        self._dumped = False
        self.last_t = t
        t0 = time.perf_counter()
        try:
            return self._tick(t)
        except _HardFault:
            return []
        finally:
            self.round_trip_s.append(time.perf_counter() - t0)

    def _tick(self, t: float) -> list[tuple[int, bytes]]:
        for can_id, data, t_rx in self._pending:
            self._send(ID_RXTIME, struct.pack("<d", t_rx))
            self._send(can_id, data, can_id > 0x7FF)
        self._pending.clear()
        self._send(ID_TICK, struct.pack("<d", t))
        out: list[tuple[int, bytes]] = []
        block = bytearray(8 * self._tick_frames)
        deadline = time.monotonic() + ANSWER_S
        recv = self.bus.recv
        while True:
            msg = recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                raise self._lost(f"end of tick {self.ticks + 1}")
            can_id = msg.arbitration_id
            if not msg.is_extended_id or can_id < ID_PARAMS:
                out.append((can_id, bytes(msg.data)))
            elif can_id == ID_END:
                counts, n = struct.unpack("<II", msg.data)
                break
            elif ID_TICK_TM <= can_id < ID_TICK_TM + self._tick_frames:
                k = 8 * (can_id - ID_TICK_TM)
                block[k:k + len(msg.data)] = msg.data
            else:
                self._special(msg)
        (self.phi_meas, self.phi_dot_hat, self.u_cmd, self.x_meas, self.x_dot_hat, self.state,
         self.frames_rejected) = self._tick_fmt.unpack_from(block)
        self.ticks += 1
        if n != self.ticks:
            raise TargetError(f"the target on {self.url} answered tick {n} for tick {self.ticks}")
        self.systick_counts.append(counts)
        return out

    def dump(self) -> None:
        """The frames still held go through cfw_receive on the target; then its whole telemetry and stack."""
        if self._dumped or self.hardfault is not None or self.lost is not None:
            return
        try:
            for can_id, data, t_rx in self._pending:
                self._send(ID_RXTIME, struct.pack("<d", t_rx))
                self._send(can_id, data, can_id > 0x7FF)
            self._pending.clear()
            self._send(ID_DUMP)
            n = ctypes.sizeof(self._tm)
            raw = bytearray(-(-n // 8) * 8)
            deadline = time.monotonic() + ANSWER_S
            while True:
                msg = self.bus.recv(max(0.0, deadline - time.monotonic()))
                if msg is None:
                    raise self._lost("telemetry dump")
                if msg.is_extended_id and ID_DUMP_TM <= msg.arbitration_id < ID_DUMP_TM + 32:
                    k = 8 * (msg.arbitration_id - ID_DUMP_TM)
                    raw[k:k + len(msg.data)] = msg.data
                elif msg.is_extended_id and msg.arbitration_id == ID_STACK:
                    self.stack_used, self.rx_overruns = struct.unpack("<II", msg.data)
                    break
                else:
                    self._special(msg)
        except _HardFault:
            return
        self._tm = type(self._tm).from_buffer_copy(bytes(raw[:n]))
        self._dumped = True

    def counters(self) -> dict[str, Any]:
        """The firmware's counters and interlock state (metrics.json ``firmware``), from the target's telemetry;
        after a HardFault or a lost target, only what the last tick reported (the others None)."""
        self.dump()
        tm = self._tm if self._dumped else None
        names = ("crc_errors", "counter_errors", "length_errors", "timeouts", "frames_ok", "frames_rejected",
                 "nonfinite_faults", "tick_overruns", "trips", "arm_refusals")
        out: dict[str, Any] = {k: (getattr(tm, k) if tm is not None else None) for k in names}
        out["frames_rejected"] = self.frames_rejected
        out["state"] = STATE_NAMES[self.state]
        out["fault_reason"] = TRIP_REASON_NAMES[tm.trip_reason] if tm is not None else None
        out["fault_time_s"] = None if tm is None or math.isnan(tm.t_trip) else tm.t_trip
        out["e2e_status"] = dict(zip(RX_STATUS_NAMES, tm.e2e_counts)) if tm is not None else None
        return out

    def e2e_status(self) -> dict[str, int]:
        self.dump()
        return dict(zip(RX_STATUS_NAMES, self._tm.e2e_counts))

    def __getattr__(self, name: str) -> Any:  # the other telemetry fields (timeouts, trips, ...), from a dump
        if name in {f for f, _ in cfirmware.ctypes_mirrors(ctypes.c_double)["Telemetry"]._fields_}:
            self.dump()
            return getattr(self._tm, name)
        raise AttributeError(name)

    def target_metrics(self) -> dict[str, Any]:
        """metrics.json ``target``: the board, the image's sizes, the stack's high-water mark, instructions."""
        counts = self.systick_counts
        ipt = [c * INSTRUCTIONS_PER_SYSTICK for c in counts]
        rt = sorted(self.round_trip_s)

        def pct(q: float) -> float | None:
            return rt[min(len(rt) - 1, int(q * len(rt)))] if rt else None

        return {"board": image.BOARD, "cpu": image.CPU, "precision": self.precision,
                "text_bytes": self.sizes.text_bytes, "data_bytes": self.sizes.data_bytes,
                "bss_bytes": self.sizes.bss_bytes, "stack_bytes": self.sizes.stack_bytes,
                "stack_bytes_max": self.stack_used,
                "instructions_per_tick_max": max(ipt) if ipt else None,
                "instructions_per_tick_mean": sum(ipt) / len(ipt) if ipt else None,
                "instructions_resolution": INSTRUCTIONS_PER_SYSTICK,
                "ticks": self.ticks, "rx_overruns": self.rx_overruns, "hardfault": self.hardfault,
                "lost": self.lost, "port": self.url,
                # wall clock: the link's speed, not the firmware's (they vary from run to run)
                "round_trip_p50_s": pct(0.5), "round_trip_p99_s": pct(0.99), "round_trip_max_s": rt[-1] if rt else None}

    def start_realtime(self, period_s: float, phase: float) -> None:
        """From the next frame of the rig's on, the firmware ticks on its SysTick every ``period_s``, the first
        tick ``phase`` periods after that frame's arrival; frames take their arrival time on its timer 0."""
        period = round(period_s * TIMER_HZ)
        self._send(ID_START, struct.pack("<II", period, max(1, min(period, round(phase * period)))))
        self.period_s = period_s

    def stop_realtime(self) -> tuple[int, int]:
        """Stop ticking: (ticks run, ticks lost: SysTick interrupts that merged while QEMU was descheduled)."""
        t0 = time.perf_counter()
        self._send(ID_STOP)
        self.rt_ticks, self.rt_lost = struct.unpack(  # behind the frames still queued in the UART
            "<II", self._expect(ID_STOPPED, "answer to STOP", while_busy=True).data)
        self.rt_drain_s = time.perf_counter() - t0  # a backlog of frames on the link delays the answer
        self.ticks = self.rt_ticks
        return self.rt_ticks, self.rt_lost

    def libm(self, x: float) -> tuple[float, float]:
        """The target C library's sin and cos of x as the core calls them (sinf / cosf of float(x) in single
        precision): where a PIL trace departs from its SIL twin, these tell whether newlib and glibc differ."""
        self._send(ID_MATH, struct.pack("<d", x))
        fmt = "<d" if self.precision == "double" else "<f"
        s, = struct.unpack(fmt, self._expect(ID_MATH_SIN, "sin").data)
        c, = struct.unpack(fmt, self._expect(ID_MATH_COS, "cos").data)
        return s, c

    def fault_test(self) -> None:
        """Make the target read unmapped memory (its HardFault report then ends the firmware's ticks)."""
        self._send(ID_FAULT_TEST, b"FAULT!")

    def close(self) -> None:
        """Close the link (python-can sends C) and end QEMU; safe to call twice."""
        bus, self.bus = self.bus, None
        try:
            if bus is not None:
                try:
                    bus.shutdown()
                except (can.CanError, serial.SerialException, OSError):
                    pass  # a dead link: the process is ended below either way
        finally:
            self.target.close()


def open_slcan(target: QemuTarget, boot_s: float = BOOT_S) -> Any:
    """python-can's slcan driver on a target's UART, once the target answers.

    The driver's 2 s sleep after opening (for adapters that reset when the port opens) is skipped: the URL
    handler retries the connection while QEMU starts, then SLCAN V is asked until the firmware answers, and O is
    sent again (one sent before the firmware enabled its UART was lost).
    """
    url = f"bufsocket://127.0.0.1:{target.port}"
    deadline = time.monotonic() + boot_s
    try:
        bus = can.Bus(interface="slcan", channel=f"{url}?connect_s={boot_s:g}", sleep_after_open=0, bitrate=1000000)
    except (can.CanError, ValueError) as exc:
        raise TargetLostError(url, f"cannot open the link: {exc}") from exc
    try:
        while bus.get_version(0.05) == (None, None):
            if not target.alive():
                raise TargetLostError(url, f"QEMU exited with code {target.proc.returncode}")
            if time.monotonic() > deadline:
                raise TargetLostError(url, f"no answer to SLCAN V within {boot_s:g} s")
        bus.open()
    except BaseException:
        with contextlib.suppress(can.CanError, serial.SerialException, OSError):
            bus.shutdown()
        raise
    return bus


class _Mirror:
    """What cfirmware.make_params needs of a library: its ctypes mirrors."""

    def __init__(self, types: dict[str, type]) -> None:
        self.types = types


class _HardFault(Exception):
    """Internal: the target reported a HardFault (QemuFirmware.hardfault holds it)."""
