"""The plant node and the controller node, each alone in real time on a python-can bus.

Either side can be a real device on a real adapter: `cartpole-hil plant` is a HIL simulator for a controller
board, `cartpole-hil controller` drives a real cart. On one machine the two run as two processes over
python-can's ``udp_multicast`` (no root) or SocketCAN ``vcan0``; the tests also run them in one process over
the ``virtual`` interface (two threads).

The plant holds its initial state with zero force, sending EncoderAngle frames, until the first valid
ForceCommand arrives (``plant.start = "on_command"``), so the start order does not matter; the controller's
run starts with the first valid EncoderAngle frame. Each side gives up after ``run.wait_s`` without the other.
Frames act when they arrive: each node blocks in the driver until its next tick or the next frame, and a
ForceCommand takes effect on the plant at its reception timestamp (zero-order hold from there on). Each node
writes a run folder (trace.csv, recording.rrd, CAN log, metrics.json, scenario.toml, cartpole.dbc); columns a
side cannot see are NaN in its trace (the controller does not know the true state, the plant not the
estimates).
"""
from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import can
import numpy as np

from bus.canbus import (NO_BITRATE_INTERFACES, default_channel, open_bus, recv_until, rx_time,
                        set_acceptance_filters)
from bus.channel import data_frame
from bus.codec import EncoderRx, ForceRx, FrameLayout, StatusRx, usable
from bus.restbus import RestbusSender, plan_metrics
from bus.secoc import FreshnessStore
from controller.firmware import STATE_RUN
from controller.metrics import STABLE_WINDOW_S
from hil.errors import ConfigError, HilError
from hil.outputs import rundir as outputs
from hil.outputs.recorder import RunBuffers
from hil.realtime import health, rt
from hil.realtime.writer import LogWriterProcess
from hil.rig import pil, signals
from hil.rig.disturbance import HeldSignal, white_noise_samples
from hil.rig.scenario import Scenario
from hil.rig.wiring import (channel_config, codec_config, make_firmware, make_ioboard, plant_params_and_start,
                            restbus_plan, rig_acceptance_filters)
from plant_fmu.build import build_fmu
from plant_fmu.wrapper import FmuPlant

NAN = math.nan


@dataclass
class NodeResult:
    """What a node run leaves: metrics (metrics.json), its columns (``recorder.ROW_COLUMNS``, NaN where the
    side cannot see), the applied-force changes (plant: ``t``, ``u``), the output folder."""

    side: str
    metrics: dict[str, Any]
    columns: dict[str, np.ndarray]
    inputs: dict[str, np.ndarray] = field(default_factory=dict)
    out_dir: Path | None = None
    files: list[Path] = field(default_factory=list)
    interrupted: bool = False


def bus_args(sc: Scenario) -> tuple[str, str, int | None, dict[str, Any]]:
    """(interface, channel, bitrate, options) of the scenario's python-can bus."""
    interface = sc["bus.interface"]
    bitrate = None if interface in NO_BITRATE_INTERFACES else sc["bus.bitrate"]
    options: dict[str, Any] = {"port": sc["bus.port"], "multicast_scope": sc["bus.multicast_scope"]} \
        if interface == "udp_multicast" else {}
    if sc["bus.fd"]:  # an FD bus (udp_multicast and socketcan: fd=True); the data phase where there is a bit rate
        options["fd"] = True
        if bitrate is not None:
            options["data_bitrate"] = sc["bus.data_bitrate"]
    return interface, sc["bus.channel"] or default_channel(interface), bitrate, options


def open_scenario_bus(sc: Scenario) -> can.BusABC:
    interface, channel, bitrate, options = bus_args(sc)
    return open_bus(interface, channel, bitrate, **options)


def refuse_in_process_bus(sc: Scenario) -> None:
    """The nodes as separate processes: python-can's ``virtual`` bus would connect each only to itself."""
    if sc["bus.interface"] == "virtual":
        raise ConfigError("scenario key 'bus.interface' ('virtual') is an in-process bus: a plant and a controller "
                          "node in two processes would never hear each other; use bus.interface=udp_multicast "
                          "(no root; bus.channel a multicast group, default 239.74.163.2), socketcan with vcan0 "
                          "or can0, or a real adapter (pcan, kvaser, slcan, vector, ...)")


class _Node:
    """What both nodes share: the bus, the node clock, the CAN log off the loop, the run folder."""

    def __init__(self, side: str, sc: Scenario, bus: can.BusABC, out_dir: Path | None,
                 stop: threading.Event | None, own_ids: set[int]) -> None:
        self.side, self.sc, self.bus, self.stop, self.own_ids = side, sc, bus, stop, own_ids
        self.fd = bool(sc["bus.fd"])
        self.out_dir = None if out_dir is None else Path(out_dir)
        self.log: LogWriterProcess | None = None  # the writer process: CAN log, trace.csv, recording.rrd
        self.can_log: LogWriterProcess | None = None  # the same, when it writes a CAN log
        self.buffers = RunBuffers()  # each tick's row (.rows) and the plant's input changes, streamed with a folder
        self._streams: dict[str, Any] = {}  # other series (:meth:`stream`), and after the run what they held
        self._spooled: dict[str, np.ndarray] = {}
        self.sent = self.received = 0
        self.pacer: health.Pacer | None = None  # the loop's, and the kernel's counters over it
        self.health_deltas: dict[str, Any] = {}
        self.epoch0 = self.perf0 = math.nan
        self.cpu = rt.pick_cpu(sc["run.cpu"], side)
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            sc.save(self.out_dir / "scenario.toml")
            # every file written by a process beside the loop's CPU, started before the real-time section, the
            # trace and the recording streamed to it as `run` streams them: nothing of the run kept in memory
            self.log = outputs.open_realtime_writer(sc, self.out_dir, record=True, cpus=rt.writer_cpus(self.cpu),
                                                    node=side)
            if self.log is not None:
                self.buffers.stream_to(self.log)
                self.can_log = self.log if self.log.path is not None else None
        self.lateness: Any = self.stream("lateness")  # each tick's lateness, s

    @property
    def rows(self) -> Any:
        """Each tick's row (recorder.ROW_COLUMNS): a list, or the writer's stream of them with a run folder."""
        return self.buffers.rows

    def stream(self, name: str) -> Any:
        """A series of the run (hil.realtime.writer's ``SERIES``): the writer's stream, or a list without a run
        folder; after :meth:`close_log`, :meth:`series` has its values."""
        self._streams[name] = stream = self.log.stream(name) if self.log is not None else []
        return stream

    def series(self, name: str) -> Any:
        return self._spooled.get(name, self._streams.get(name, []))

    def start_clock(self) -> None:
        """Start the node clock, in the real-time section (its set-up takes a while); frames queued before
        it were sent before the node listened, and are dropped."""
        self.epoch0 = time.time()
        while self.bus.recv(0) is not None:
            pass
        self.perf0 = time.perf_counter()
        if self.log is not None:
            self.log.start(self.epoch0, shift=False)  # before the first frame is queued

    def send(self, can_id: int, data: bytes) -> None:
        msg = data_frame(can_id, data, 0.0, fd=self.fd)
        self.bus.send(msg)
        self.sent += 1
        if self.can_log is not None:
            msg.timestamp, msg.is_rx = time.time(), False
            self.can_log.on_message_received(msg)

    def received_frame(self, msg: can.Message) -> bool:
        """Stamp a received frame with its reception time (Unix time) and log it; False for error frames and
        the echoes of this node's own frames (udp_multicast loops them back)."""
        if msg.is_error_frame or msg.arbitration_id in self.own_ids:
            return False
        msg.timestamp = rx_time(msg)
        if self.can_log is not None:
            self.can_log.on_message_received(msg)
        return True

    def stopped(self) -> bool:
        return self.stop is not None and self.stop.is_set()

    def give_up(self, what: str) -> None:
        interface, channel, _, options = bus_args(self.sc)
        where = f"bus.interface '{interface}' channel '{channel}'" + (
            f" port {options['port']}" if "port" in options else "")
        scope = (" and on this machine: bus.multicast_scope 'host'; a side on another machine needs 'network' on "
                 "both" if options.get("multicast_scope") == "host" else "")
        raise HilError(f"{self.side} node: no valid {what} within run.wait_s = {self.sc['run.wait_s']:g} s on "
                       f"{where} (is the other side running on the same bus{scope}?)")

    def close_log(self, secoc_bursts: list[tuple[float, int]] | None = None) -> int:
        """Stop the writer process (the recording finished with the SecOC bursts), then read its streams back;
        returns the frames the full pipe could not take."""
        self.buffers.secoc_bursts = list(secoc_bursts or [])
        if self.log is None:
            return 0
        try:
            try:
                self.log.finish(None, self.buffers.secoc_bursts)
            finally:
                self.log.stop()
            self.buffers.collect(self.log)
            self._spooled = {name: self.log.spooled(name) for name in self._streams}
            self.lateness = self._spooled["lateness"]
        finally:
            self.log.remove_spool()
        return self.log.overflows

    def arrays(self) -> dict[str, np.ndarray]:
        """The run's columns (after :meth:`close_log`)."""
        return self.buffers.arrays()

    def finish(self, metrics: dict[str, Any], arrays: dict[str, np.ndarray]) -> list[Path]:
        if self.out_dir is None:
            return []
        with signals.deferred():  # a signal now is only remembered (hil.cli.main maps it): the files are finished
            return outputs.write_run(self.out_dir, self.sc, arrays, self.buffers, metrics, record=True,
                                     streamed=self.log is not None)


def run_plant_node(sc: Scenario, bus: can.BusABC, *, out_dir: Path | None = None,
                   stop: threading.Event | None = None, fmu_path: Path | None = None) -> NodeResult:
    """The plant side: FMU and I/O board on the wall clock, sampled every ``sensor.period_s``.

    Raises
    ------
    HilError
        No valid ForceCommand within ``run.wait_s`` (``plant.start = "on_command"``).
    """
    io = make_ioboard(sc)
    plan = _rig_ids_only(sc, bus)  # the restbus, refused by name before anything runs
    store = _resume_freshness(sc, "plant", io)
    params, start = plant_params_and_start(sc)
    with FmuPlant(fmu_path or build_fmu(), params=params, start=start) as plant:
        node = _Node("plant", sc, bus, out_dir, stop, {io.encoder_id})
        wall0 = time.perf_counter()
        started, report, loop, sender = -1.0, {}, None, None
        try:
            if plan is not None:  # the vehicle's other ECUs, from now (they do not wait for the controller)
                sender = restbus_sender(sc, plan, node.cpu, t_end=sc["run.wait_s"] + sc["run.duration_s"] + 1.0)
                sender.start(time.time())
            with rt.realtime_section(node.cpu, sc["run.rt_priority"], sc["run.idle_latency_us"]) as report:
                node.start_clock()
                started = _plant_hold(node, io, plant) if sc["plant.start"] == "on_command" else node.epoch0
                if started >= 0:
                    loop = _PlantLoop(node, io, plant, started)
                interrupted = loop is None or loop.run(report)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            if sender is not None:
                sender.stop()
            overflows = node.close_log(io.secoc_burst_list())
            _keep_freshness(store, "plant", io)
        wall = time.perf_counter() - wall0
    arrays = node.arrays()
    m = _response_metrics(arrays["t"], arrays["x"], arrays["phi"], interrupted)
    m.update({
        "side": "plant",
        "plant_start": sc["plant.start"],
        "wait_s": started - node.epoch0 if started >= 0 else None,
        "started_unix_s": started if started >= 0 else None,  # schedule time 0 (aligns the two nodes' logs)
        "frames_sent": node.sent,
        "frames_received": node.received,
        "frames_rejected": io.frames_rejected,
        "watchdog_trips": io.watchdog_trips,
        "encoder_saturations": io.encoder_saturations,
        "log_overflows": overflows,
        **rt.percentiles("actuation_delay", node.series("actuation")),
    })
    if io.secoc_status() is not None:
        m["secoc"] = {"plant": io.secoc_status()}
    if sender is not None:
        m["restbus"] = {**plan_metrics(plan, sender.restbus_sent), "late_max_s": sender.late_max_s}
    m.update(_timing(node, wall, report, arrays["t"].size))
    inputs = {"t": np.asarray(node.buffers.input_t if loop else []),
              "u": np.asarray(node.buffers.input_u if loop else [])}
    files = node.finish(m, arrays)
    return NodeResult("plant", m, arrays, inputs, node.out_dir, files, interrupted)


def _rig_ids_only(sc: Scenario, bus: can.BusABC) -> Any:
    """With a restbus (restbus.dbc) the node's bus passes the rig's frames only (an acceptance filter, as a
    node's CAN controller has): the vehicle's traffic does not wake the loop. Returns the restbus plan (None
    without), checked as ``run`` checks it (IDs, load) before anything runs."""
    plan = restbus_plan(sc)
    if plan is None:
        return None
    channel_config(sc, plan)  # an overloaded bus is refused here
    set_acceptance_filters(bus, rig_acceptance_filters(sc))  # on udp_multicast in the kernel as well
    return plan


def restbus_sender(sc: Scenario, plan: Any, loop_cpu: int | None, *, t_end: float) -> RestbusSender:
    """The restbus on the scenario's python-can bus: a process of its own, off the loop's CPU ``loop_cpu``,
    sending until schedule time ``t_end``."""
    return RestbusSender(plan, bus_args(sc), t_end=t_end, spin_s=sc["run.spin_s"],
                         cpus=rt.writer_cpus(loop_cpu) or ())


def _resume_freshness(sc: Scenario, side: str, end: Any) -> FreshnessStore | None:
    """With SecOC, a node resumes its freshness values from the store beside the key file, so that no FV of an
    earlier run is fresh again (docs/security.md); refused by name before the run when it cannot be kept."""
    if not sc["bus.secoc"]:
        return None
    store = FreshnessStore.beside(sc["bus.secoc_key_file"])
    store.check_writable()
    end.restore_secoc_freshness(store.load(side))
    return store


def _keep_freshness(store: FreshnessStore | None, side: str, end: Any) -> None:
    """Save the node's freshness values for its next run (also after Ctrl-C; a save that fails is reported: the
    next run would take this run's frames for fresh)."""
    if store is None:
        return
    try:
        store.save(side, end.secoc_freshness())
    except OSError as exc:
        print(f"warning: SecOC freshness file {str(store.path)!r} not saved: {exc.strerror}; until it is, frames "
              f"of this run replayed to the next are fresh (use a new key)", file=sys.stderr)


def _plant_hold(node: _Node, io: Any, plant: Any) -> float:
    """Hold the initial state with zero force, sending EncoderAngle frames, until a valid ForceCommand:
    returns its reception time (Unix time), or -1.0 when stopped."""
    period, spin, wait_s = node.sc["sensor.period_s"], node.sc["run.spin_s"], node.sc["run.wait_s"]
    has_stop = node.sc["plant.track_limit"] > 0.0
    x, _, phi, _ = plant.read()
    enc_id, force_id = io.encoder_id, io.force_id
    k = 0
    while True:
        deadline = node.perf0 + k * period
        msg = recv_until(node.bus, deadline, spin)
        if msg is not None:
            if node.received_frame(msg) and msg.arbitration_id == force_id:
                node.received += 1
                if usable(io.on_force_frame(bytes(msg.data), 0.0)):
                    return msg.timestamp
            continue
        if node.stopped():
            return -1.0
        if k * period > wait_s:
            node.give_up("ForceCommand")
        node.send(enc_id, io.sample(x, phi, plant.at_stop if has_stop else False))
        k += 1


class _NodeLoop:
    """A node's real-time loop: it blocks in the driver until its next tick or the next frame
    (bus.canbus.recv_until, as `run` does on a real bus), hands each frame to :meth:`frame` when it arrives
    and, at each tick, counts the tick's lateness (wall clock minus schedule time; hil.realtime.rt turns it
    into metrics) and calls :meth:`tick`.

    Ticks are at ``t0 + k * period`` in node time, node time ``t`` falling at ``perf_counter() == p_start + t``.
    """

    def __init__(self, node: _Node, period: float, t0: float, p_start: float) -> None:
        self.node, self.period, self.t0, self.p_start = node, period, t0, p_start

    def frame(self, msg: can.Message) -> None:
        """A valid frame from the other side (stamped with its reception time, logged)."""
        raise NotImplementedError

    def done(self, t: float) -> bool:
        """True when the run is over at the tick due at ``t`` (that tick is not run)."""
        raise NotImplementedError

    def tick(self, t: float) -> bool:
        """The tick due at ``t``; True when its lateness counts (a tick of the run)."""
        raise NotImplementedError

    def run(self, report: dict[str, Any]) -> bool:
        """The loop, paced by a :class:`hil.realtime.health.Pacer` for the scheduling ``report`` granted (as
        `run`'s, ``node.pacer``), the kernel's counters read around it (``node.health_deltas``); True when
        stopped before the end."""
        node = self.node
        node.pacer = pacer = health.pacer_for(node.sc["run.spin_s"], report)
        before = health.Counters.read(report.get("cpu"))
        try:
            return self._run(pacer.recv_until)
        finally:
            pacer.finish()
            node.health_deltas = health.counter_deltas(before, health.Counters.read(report.get("cpu")))

    def _run(self, recv_until: Callable[[can.BusABC, float], can.Message | None]) -> bool:
        node = self.node
        bus, lateness = node.bus, node.lateness
        period, t0, p_start = self.period, self.t0, self.p_start
        received, frame, done, tick, stopped = node.received_frame, self.frame, self.done, self.tick, node.stopped
        perf = time.perf_counter
        k = 0
        while True:
            t = t0 + k * period
            msg = recv_until(bus, p_start + t)
            if msg is not None:  # a frame before the tick: it acts now, at its reception time
                if received(msg):
                    frame(msg)
                continue
            if done(t):
                return False
            if stopped():
                return True
            late = perf() - (p_start + t)
            if tick(t):
                lateness.append(late)
            k += 1


class _PlantLoop(_NodeLoop):
    """The plant's real-time loop from the start (schedule time 0 = ``started``, a Unix time): a ForceCommand
    acts at its reception time; each sensor tick steps the FMU, applies the watchdog and the disturbance and
    sends EncoderAngle."""

    def __init__(self, node: _Node, io: Any, plant: Any, started: float) -> None:
        sc = node.sc
        super().__init__(node, sc["sensor.period_s"], 0.0, node.perf0 + (started - node.epoch0))
        self.io, self.plant, self.started = io, plant, started
        self.actuation = node.stream("actuation")  # each command's reception to its application, s
        self.in_t, self.in_u = node.buffers.input_t, node.buffers.input_u  # the FMU input's changes
        self.in_t.append(0.0)
        self.in_u.append(io.u_applied)
        self.end = sc["run.duration_s"] + 1e-12
        self.has_stop = sc["plant.track_limit"] > 0.0
        self.disturbance = _disturbance(sc, sc["run.duration_s"])
        self.u, self.d = io.u_applied, 0.0
        plant.set_inputs(self.u, self.d)

    def frame(self, msg: can.Message) -> None:
        io, plant = self.io, self.plant
        if msg.arbitration_id != io.force_id:
            return
        self.node.received += 1
        t_rx = msg.timestamp - self.started
        if t_rx > plant.time:
            plant.do_step(t_rx - plant.time)
        io.on_force_frame(bytes(msg.data), plant.time)
        if io.u_applied != self.u:
            self.u = io.u_applied
            plant.set_inputs(self.u, self.d)
            self.in_t.append(plant.time)
            self.in_u.append(self.u)
        self.actuation.append(time.time() - msg.timestamp)

    def done(self, t: float) -> bool:
        return t > self.end

    def tick(self, t: float) -> bool:
        node, io, plant = self.node, self.io, self.plant
        if io.trip_at <= t:  # the motor driver's watchdog, at its own time
            if io.trip_at > plant.time:
                plant.do_step(io.trip_at - plant.time)
            io.check_watchdog(io.trip_at)
        d_new = self.disturbance(t)
        if t > plant.time:
            plant.do_step(t - plant.time)
        if io.u_applied != self.u or d_new != self.d:
            self.u, self.d = io.u_applied, d_new
            plant.set_inputs(self.u, self.d)
            self.in_t.append(t)
            self.in_u.append(self.u)
        x, x_dot, phi, phi_dot = plant.read()
        node.send(io.encoder_id, io.sample(x, phi, plant.at_stop if self.has_stop else False))
        node.rows.append((t, x, x_dot, phi, phi_dot, NAN, NAN, io.u_cmd, self.u, NAN, NAN, self.d, NAN,
                          node.sent, node.received, 0, io.frames_rejected))
        return True


class _ControllerLoop(_NodeLoop):
    """The controller's real-time loop: the firmware takes each EncoderAngle frame at its reception time (its
    RX interrupt) and ticks at ``controller.phase + k`` periods of node time (0 = the node's clock start); the
    run (``run.duration_s``, ``started`` its node time) starts with the first valid frame."""

    def __init__(self, node: _Node, fw: Any, enc_id: int) -> None:
        sc = node.sc
        period = sc["controller.period_s"]
        super().__init__(node, period, sc["controller.phase"] * period, node.perf0)
        self.fw, self.enc_id = fw, enc_id
        self.end, self.wait_s = sc["run.duration_s"] + 1e-12, sc["run.wait_s"]
        self.started: float | None = None

    def frame(self, msg: can.Message) -> None:
        if msg.arbitration_id != self.enc_id:
            return
        node, fw = self.node, self.fw
        node.received += 1
        fw.receive(self.enc_id, bytes(msg.data), msg.timestamp - node.epoch0)
        if self.started is None and fw.frames_ok:
            self.started = msg.timestamp - node.epoch0

    def done(self, t: float) -> bool:
        return self.started is not None and t - self.started > self.end

    def tick(self, t: float) -> bool:
        node, fw, started = self.node, self.fw, self.started
        if started is None and t > self.wait_s:
            node.give_up("EncoderAngle frame")
        for can_id, data in fw.tick(t):
            node.send(can_id, data)
        if started is None:
            return False
        node.rows.append((t - started, NAN, NAN, NAN, NAN, fw.phi_meas, fw.phi_dot_hat, fw.u_cmd, NAN, fw.x_meas,
                          fw.x_dot_hat, NAN, fw.state, node.sent, node.received, 0, fw.frames_rejected))
        return True


def _disturbance(sc: Scenario, duration_s: float) -> Callable[[float], float]:
    """The scenario's disturbance force as a function of time (changes are applied at sensor ticks)."""
    if sc["disturbance.kind"] != "white":
        return lambda t: 0.0
    step = sc["disturbance.sample_s"]
    return HeldSignal(white_noise_samples(sc["disturbance.power"], step, duration_s, sc["run.seed"]), step)


def run_controller_node(sc: Scenario, bus: can.BusABC, *, out_dir: Path | None = None,
                        stop: threading.Event | None = None) -> NodeResult:
    """The controller side: the firmware ticked at its period on the wall clock; its run (``run.duration_s``)
    starts with the first valid EncoderAngle frame.

    Raises
    ------
    HilError
        No valid EncoderAngle frame within ``run.wait_s``.
    """
    if sc["controller.firmware"].startswith("qemu-"):  # the target ticks on its own SysTick: a bridge to it
        return _run_pil_controller_node(sc, bus, out_dir=out_dir, stop=stop)
    layout = FrameLayout.load(codec_config(sc))
    enc_id = layout.encoder_id
    _rig_ids_only(sc, bus)  # the plant node sends the restbus; here only its check and the filter
    node = _Node("controller", sc, bus, out_dir, stop, {layout.force_id, layout.status_id})
    fw = make_firmware(sc, lambda: time.perf_counter() - node.perf0)
    store = _resume_freshness(sc, "controller", fw)
    wall0 = time.perf_counter()
    loop: _ControllerLoop | None = None
    report: dict[str, Any] = {}
    try:
        with rt.realtime_section(node.cpu, sc["run.rt_priority"], sc["run.idle_latency_us"]) as report:
            node.start_clock()
            loop = _ControllerLoop(node, fw, enc_id)
            interrupted = loop.run(report)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        overflows = node.close_log()
        _keep_freshness(store, "controller", fw)
    started = loop.started if loop is not None else None
    wall = time.perf_counter() - wall0
    m, arrays = _controller_metrics(node, interrupted, started, overflows, fw.counters(),
                                    rejected=fw.frames_rejected, safe_entries=fw.timeouts)
    if fw.secoc_status() is not None:
        m["secoc"] = {"controller": fw.secoc_status()}
    return _controller_result(node, m, arrays, wall, report, interrupted)


def _controller_metrics(node: _Node, interrupted: bool, started: float | None, overflows: int,
                        counters: dict[str, Any], *, rejected: int, safe_entries: int | None,
                        ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The controller node's metrics.json from what the firmware saw (the measured angle and cart position),
    and its columns."""
    arrays = node.arrays()
    m = _response_metrics(arrays["t"], arrays["x_meas"], arrays["phi_meas"], interrupted)
    m["stabilized"] = m["stabilized"] and measured_throughout(arrays["t"], arrays["state"])
    m.update({
        "side": "controller",
        "wait_s": started,
        "started_unix_s": None if started is None else node.epoch0 + started,
        "frames_sent": node.sent,
        "frames_received": node.received,
        "frames_rejected": rejected,
        "safe_entries": safe_entries,
        "log_overflows": overflows,
        "firmware": counters,
    })
    return m, arrays


def _controller_result(node: _Node, m: dict[str, Any], arrays: dict[str, np.ndarray], wall: float,
                       report: dict[str, Any], interrupted: bool) -> NodeResult:
    m.update(_timing(node, wall, report, arrays["t"].size))
    files = node.finish(m, arrays)
    return NodeResult("controller", m, arrays, {}, node.out_dir, files, interrupted)


class _PilBridge:
    """The controller node with a processor-in-the-loop target (docs/pil.md, "Real time"): the firmware ticks on
    the target's SysTick at ``controller.period_s`` and the node is its CAN transceiver, forwarding each
    EncoderAngle frame from the bus to the target's slcan link as it arrives (this thread) and each frame the
    target sends to the bus (a thread of its own, blocked in the link's driver). The trace is what the bus
    shows of the controller: a row per ForceCommand, with the measured angle and cart position of the last
    EncoderAngle forwarded, the commanded force and the state of the last ControllerStatus; the target's
    estimates do not leave it (NaN)."""

    def __init__(self, node: _Node, fw: Any, layout: FrameLayout) -> None:
        sc = node.sc
        self.node, self.fw, self.link = node, fw, fw.bus
        self.enc_id, self.force_id, self.status_id = layout.encoder_id, layout.force_id, layout.status_id
        self.enc, self.force, self.status = EncoderRx(layout), ForceRx(layout), StatusRx(layout)
        self.end, self.wait_s = sc["run.duration_s"] + 1e-12, sc["run.wait_s"]
        self.started: float | None = None  # node time of the first valid EncoderAngle frame
        self.to_target = self.from_target = 0
        self.lock = threading.Lock()  # the node's bus, its log and the rows are shared by the two threads
        self.failure: BaseException | None = None
        self.quit = threading.Event()

    def run(self) -> bool:
        """Forward until ``run.duration_s`` after the first valid EncoderAngle (or a stop, or Ctrl-C: True)."""
        node = self.node
        back = threading.Thread(target=self._from_target, name="pil-bridge-from-target", daemon=True)
        back.start()
        try:
            while not self.quit.is_set():
                if node.stopped():
                    return True
                t = time.perf_counter() - node.perf0
                if self.started is None and t > self.wait_s:
                    node.give_up("EncoderAngle frame")
                if self.started is not None and t - self.started > self.end:
                    return False
                msg = node.bus.recv(0.05)
                if msg is None or msg.arbitration_id != self.enc_id:
                    continue
                with self.lock:
                    if not node.received_frame(msg):
                        continue
                    node.received += 1
                    data = bytes(msg.data)
                    self.link.send(can.Message(arbitration_id=self.enc_id, data=data, is_extended_id=False))
                    self.to_target += 1
                    node.lateness.append(time.time() - msg.timestamp)  # the frame's time on this node, to the link
                    if usable(self.enc.unpack(data)) and self.started is None:
                        self.started = msg.timestamp - node.epoch0
            raise self.failure if self.failure is not None else HilError("PIL bridge stopped")
        finally:
            self.quit.set()
            back.join(timeout=2.0)

    def _from_target(self) -> None:
        node = self.node
        try:
            while not self.quit.is_set():
                msg = self.link.recv(0.05)
                if msg is None or msg.arbitration_id not in (self.force_id, self.status_id):
                    continue  # the lockstep protocol's frames do not reach the bus
                data = bytes(msg.data)
                with self.lock:
                    node.send(msg.arbitration_id, data)
                    self.from_target += 1
                    if msg.arbitration_id == self.status_id:
                        self.status.unpack(data)
                        continue
                    if self.started is None or not usable(self.force.unpack(data)):
                        continue
                    t = time.time() - node.epoch0 - self.started
                    node.rows.append((t, NAN, NAN, NAN, NAN, self.enc.phi, NAN, self.force.force, NAN, self.enc.x,
                                      NAN, NAN, self.status.state, node.sent, node.received, 0, 0))
        except BaseException as exc:  # noqa: BLE001 - a dead link ends the run in the main thread, named there
            self.failure = exc
            self.quit.set()


def _run_pil_controller_node(sc: Scenario, bus: can.BusABC, *, out_dir: Path | None,
                             stop: threading.Event | None) -> NodeResult:
    """:func:`run_controller_node` with a ``qemu-*`` firmware: the target on its own SysTick (QEMU without
    -icount), bridged to the bus by :class:`_PilBridge`; metrics.json has ``target`` and ``pil_realtime`` as a
    real-time PIL `run` has."""
    sc = sc.with_overrides({"run.mode": "realtime"})  # refuses the periods the link cannot carry, by name
    layout = FrameLayout.load(codec_config(sc))
    _rig_ids_only(sc, bus)
    node = _Node("controller", sc, bus, out_dir, stop, {layout.force_id, layout.status_id})
    fw = make_firmware(sc, lambda: 0.0)
    wall0 = time.perf_counter()
    bridge: _PilBridge | None = None
    report: dict[str, Any] = {}
    try:
        fw.start_realtime(sc["controller.period_s"], sc["controller.phase"])
        try:
            with rt.realtime_section(node.cpu, sc["run.rt_priority"], sc["run.idle_latency_us"]) as report:
                node.start_clock()
                bridge = _PilBridge(node, fw, layout)
                interrupted = bridge.run()
        except KeyboardInterrupt:
            interrupted = True
        finally:
            overflows = node.close_log()
        ticks, lost = fw.stop_realtime()
        counters = fw.counters()
        target = fw.target_metrics()
        drain = fw.rt_drain_s
    finally:
        fw.close()
    started = bridge.started if bridge is not None else None
    wall = time.perf_counter() - wall0
    m, arrays = _controller_metrics(node, interrupted, started, overflows, counters,
                                    rejected=counters["frames_rejected"], safe_entries=counters["timeouts"])
    m.update({
        "target": target,
        "pil_realtime": pil.realtime_metrics(sc["controller.period_s"], ticks, lost, counters, drain,
                                             frames_to_target=bridge.to_target if bridge else 0,
                                             frames_from_target=bridge.from_target if bridge else 0),
    })
    return _controller_result(node, m, arrays, wall, report, interrupted)


def measured_throughout(t: np.ndarray, state: np.ndarray) -> bool:
    """The controller side's verdict rests on the measured angle, which the firmware holds at its last value when
    the frames stop: it says stabilized only if the firmware was in RUN (fresh frames, driving the plant) at every
    tick of the window `stabilized` is judged over (the last 2 x STABLE_WINDOW_S)."""
    if t.size == 0:
        return False
    judged = t > t[-1] - 2 * STABLE_WINDOW_S
    return bool(np.all(state[judged] == STATE_RUN))


def _response_metrics(t: np.ndarray, x: np.ndarray, phi: np.ndarray, interrupted: bool) -> dict[str, Any]:
    """The response keys of metrics.json (as `run` computes them) for the signals this side has."""
    return {**outputs.response_metrics(t, x, phi, interrupted), "ticks": int(t.size)}


def _timing(node: _Node, wall: float, report: dict[str, Any], ticks: int) -> dict[str, Any]:
    """The timing keys of a node's metrics.json (after :meth:`_Node.close_log`)."""
    sim = float(ticks) * (node.sc["sensor.period_s"] if node.side == "plant" else node.sc["controller.period_s"])
    return {
        "sim_time_s": sim,
        "wall_time_s": wall,
        "real_time_factor": sim / wall if wall > 0 else None,
        **rt.lateness_metrics(node.lateness),
        "realtime_setup": {**report, "writer": node.log.setup} if node.log is not None else report,
        **({"realtime_health": health.health_metrics(node.lateness, node.health_deltas, node.pacer)}
           if node.pacer is not None else {}),
    }
