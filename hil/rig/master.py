"""The co-simulation master: a discrete-event schedule in simulated time, in lockstep or paced to the wall clock.

Events are sensor ticks (the I/O board samples the FMU and sends EncoderAngle), frame deliveries (the channel
model says when a frame arrives), controller ticks (the firmware reads what arrived and sends ForceCommand),
the motor driver's watchdog and disturbance samples. The FMU is stepped with fmi2DoStep from one event time
to the next (FMI 2.0 allows variable communication steps), so delays are exact and a run is deterministic
for a given scenario and seed. Ties are handled in a fixed order: deliveries, watchdog, disturbance, sensor,
controller.
"""
from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from bus.channel import LOG_BATCH, REALTIME_LOG_BATCH
from hil.outputs.recorder import RunBuffers
from hil.outputs.recording_process import RecordingProcess
from hil.realtime import health, rt
from hil.rig import signals
from hil.rig.scenario import Scenario

INF = math.inf
LATE_MISS_S = 0.5e-3  # a real-time tick later than this is a deadline miss


@dataclass
class RunResult:
    """What a run leaves: metrics (metrics.json keys), the trace columns and the output folder."""

    metrics: dict[str, Any]
    trace: dict[str, Any]
    out_dir: Path | None
    inputs: dict[str, Any] = field(default_factory=dict)  # t, u, d: every change of the FMU inputs
    interrupted: bool = False
    files: list[Path] = field(default_factory=list)


class Rig:
    """Plant FMU, I/O board, CAN link and firmware of one scenario, wired together."""

    def __init__(self, scenario: Scenario, *, fmu_path: Path | None = None, plant: Any = None) -> None:
        from bus.channel import LockstepLink
        from hil.outputs.provenance import provenance
        from bus.restbus import RestbusChannel
        from hil.rig.wiring import (channel_config, gains_for, make_firmware, make_ioboard, plant_params_and_start,
                                    restbus_plan)
        from plant_fmu.build import build_fmu
        from plant_fmu.wrapper import FmuPlant

        self.scenario = sc = scenario
        params, start = plant_params_and_start(sc)
        self._own_plant = plant is None  # a plant lent by the caller (a sweep worker's) is reset, not closed
        if plant is None:
            self.fmu_path = Path(fmu_path or build_fmu())
            self.plant = FmuPlant(self.fmu_path, params=params, start=start)
        else:
            self.fmu_path = plant.fmu_path
            plant.reset(params, start)
            self.plant = plant
        try:
            self.io = make_ioboard(sc)
            self.now = 0.0
            self.gains = gains_for(sc)
            self.provenance = provenance(self.fmu_path, self.gains)
            self.firmware = make_firmware(sc, self._clock, gains=self.gains)
            self.restbus = restbus_plan(sc)  # None without restbus.dbc
            channel = channel_config(sc, self.restbus)  # refuses an overloaded bus
            self.restbus_sender = None
            if _on_real_bus(sc):
                self.link = _realtime_link(sc)
                if self.restbus is not None:
                    self.restbus_sender = _restbus_sender(sc, self.restbus, self.link)
            else:
                self.link = LockstepLink(channel, channel=None if self.restbus is None else
                                         RestbusChannel(channel, self.restbus))
        except BaseException:
            _close_firmware(getattr(self, "firmware", None))
            if self._own_plant:
                self.plant.close()
            raise

    def _clock(self) -> float:
        return self.now

    def restbus_metrics(self) -> dict[str, Any]:
        """metrics.json ``restbus`` and ``latency_by_message`` of a restbus run on the channel model (each rig
        message's measured latency beside its bound, ``bound_s``: bus.analysis's worst-case response time as
        the channel delivers), nothing otherwise."""
        from bus.analysis import delivery_bound_s
        from hil.rig.wiring import bus_analysis, rig_messages

        ch = self.link.channel
        if self.restbus_sender is not None:  # a real bus: what the restbus process sent, and how late at worst
            from bus.restbus import plan_metrics

            return {"restbus": {**plan_metrics(self.restbus, self.restbus_sender.restbus_sent),
                                "late_max_s": self.restbus_sender.late_max_s}}
        if self.restbus is None or not hasattr(ch, "metrics"):
            return {}
        sc = self.scenario
        out = ch.metrics({can_id: name for name, can_id, _, _ in rig_messages(sc)})
        for name, r in bus_analysis(sc, self.restbus).items():
            out["latency_by_message"][name]["bound_s"] = delivery_bound_s(r, sc["bus.bitrate"], sc["bus.latency_s"],
                                                                          sc["bus.jitter_s"])
        return out

    def start_restbus(self) -> None:
        """On a real bus: start the restbus process (its own clock; the vehicle's ECUs are not in step with the
        rig either)."""
        if self.restbus_sender is not None:
            self.restbus_sender.start(time.time())

    def close(self) -> None:
        try:
            if self.restbus_sender is not None:
                self.restbus_sender.stop()
        finally:
            try:
                self.link.shutdown()
            finally:
                _close_firmware(self.firmware)
                if self._own_plant:
                    self.plant.close()


def _close_firmware(fw: Any) -> None:
    """A firmware on a target (processor-in-the-loop) ends its emulator; the host firmwares have nothing to end."""
    close = getattr(fw, "close", None)
    if close is not None:
        close()


def run_scenario(scenario: Scenario, out_dir: Path | None = None, *, record: bool = True,
                 progress: bool = False, fmu_path: Path | None = None, plant: Any = None,
                 recording_process: RecordingProcess | None = None) -> RunResult:
    """Run a scenario and, with ``out_dir``, write its recording, CAN log, trace, metrics and scenario.

    ``plant``: an open ``FmuPlant`` to reuse (reset to the scenario's parameters and start, left open), as a
    sweep worker does; by default the run loads its own from ``fmu_path``. ``recording_process``: started
    earlier (``cartpole-hil run`` starts it before it imports the rig, hil.outputs.recording_process), it writes
    a lockstep run's recording beside it; ended when the run returns. Without one the run writes the recording
    itself, as a sweep worker and a program that calls this do (a second interpreter pays only where start-up
    is what a user waits for).

    Returns when the run completes or is interrupted (Ctrl-C): in both cases the files are complete and
    readable, and ``RunResult.interrupted`` says which.
    """
    wanted = out_dir is not None and record and scenario["record.rerun"] and scenario["run.mode"] != "realtime"
    if not wanted and recording_process is not None:
        recording_process.cancel()
        recording_process = None
    try:
        return _run_scenario(scenario, out_dir, record=record, progress=progress, fmu_path=fmu_path, plant=plant,
                             recording_process=recording_process)
    finally:
        if recording_process is not None:
            recording_process.cancel()  # nothing left to end after its recording was written


def _run_scenario(scenario: Scenario, out_dir: Path | None, *, record: bool, progress: bool,
                  fmu_path: Path | None, plant: Any, recording_process: RecordingProcess | None) -> RunResult:
    from hil.outputs import rundir as outputs
    from hil.outputs.provenance import toml_header

    setup0 = time.perf_counter()
    rig = Rig(scenario, fmu_path=fmu_path, plant=plant)  # all that can refuse the scenario, before any file exists
    log = None
    realtime = scenario["run.mode"] == "realtime"
    try:
        # a signal while the files are opened (the real-time CAN log's writer process takes a second to start)
        # is held: the run then ends before its loop, with every file written
        with signals.deferred() as early:
            if out_dir is not None:
                out_dir = Path(out_dir)
                out_dir.mkdir(parents=True, exist_ok=True)
                scenario.save(out_dir / "scenario.toml", header=toml_header(rig.provenance))
                if realtime:  # every file written by a writer process, streamed off the loop (hil.realtime.writer)
                    listen = _restbus_listen(scenario, rig.restbus) if rig.restbus_sender is not None else None
                    log = outputs.open_realtime_writer(scenario, out_dir, record=record, listen=listen,
                                                       cpus=rt.writer_cpus(rt.pick_cpu(scenario["run.cpu"])))
                    if log is not None and log.path is not None:
                        rig.link.attach_log(log, batch=REALTIME_LOG_BATCH)
                        if rig.restbus_sender is not None:
                            _log_restbus(scenario, rig.restbus, rig.link, listen)
                elif record:
                    log = outputs.open_can_log(scenario, out_dir)
                    if log is not None:
                        rig.link.attach_log(log, batch=LOG_BATCH)
    except BaseException:
        with signals.deferred():
            _close(rig, log)
        raise
    buffers = RunBuffers()
    streamed = realtime and log is not None  # nothing of the run held in memory: a killed run leaves its files
    if streamed:
        buffers.stream_to(log)
    loop = _Loop(rig, buffers, log, progress=progress, streamed=streamed)
    try:
        if recording_process is not None and out_dir is not None:  # it writes its files while the loop goes
            recording_process.stream(out_dir / "recording.rrd", buffers, pole_length=scenario["plant.l"],
                                     recording_name=out_dir.name, period_s=scenario["controller.period_s"],
                                     trace=out_dir / "trace.csv" if scenario["record.trace"] else None)
        rig.start_restbus()
    except BaseException:
        with signals.deferred():
            _close(rig, log)
        raise
    interrupted = bool(early)
    lost: ConnectionError | None = None
    rt_report: dict[str, Any] = {}
    wall0 = time.perf_counter()
    try:
        if not interrupted:
            with _loop_section(scenario) as rt_report:
                loop.run(rt_report)
    except KeyboardInterrupt:  # SIGINT, SIGTERM or SIGHUP (hil.rig.signals): finish the files
        interrupted = True
    except ConnectionError as exc:  # a target that stopped answering (PIL): the files, then its error line
        interrupted, lost = True, exc
    except BaseException:
        with signals.deferred():
            _close(rig, log)
        raise
    with signals.deferred() as late:  # further signals while the files are finished are only remembered
        wall = time.perf_counter() - wall0
        rig_stats = _close(rig, log, loop)
        buffers.can_error_history = rig_stats.get("can_error_history")
        buffers.secoc_bursts = rig.io.secoc_burst_list()
        arrays = buffers.arrays()
        metrics = outputs.compute_metrics(scenario, arrays, rig_stats, wall_time_s=wall, interrupted=interrupted)
        metrics["setup_time_s"] = wall0 - setup0
        metrics["provenance"] = rig.provenance
        if realtime:
            metrics.update(_realtime_metrics(loop.actuation, rt_report, log))
            metrics["realtime_health"] = health.health_metrics(loop.lateness, loop.health_deltas, loop.pacer)
        if hasattr(rig.firmware, "target_metrics"):  # processor-in-the-loop: the target's sizes and costs
            metrics["target"] = rig.firmware.target_metrics()
            if scenario["controller.sil_compare"] and not interrupted:  # and its SIL twin (hil.rig.pil)
                from hil.rig.pil import sil_difference

                metrics["sil_difference"] = sil_difference(scenario, arrays, fmu_path=rig.fmu_path)
        files = outputs.write_run(out_dir, scenario, arrays, buffers, metrics, record=record, streamed=streamed,
                                  recording_process=recording_process) if out_dir is not None else []
    interrupted = interrupted or bool(late)
    if lost is not None:
        raise lost
    inputs = {"t": np.asarray(buffers.input_t), "u": np.asarray(buffers.input_u),
              "d": np.asarray(buffers.input_d)}
    return RunResult(metrics=metrics, trace=arrays, out_dir=out_dir, interrupted=interrupted, files=files,
                     inputs=inputs)


def _close(rig: Rig, log: Any, loop: "_Loop | None" = None) -> dict[str, Any]:
    """Close the CAN log (its last frames flushed; in real time, the writer process finishing every file, its
    streams then read back) and the rig; the loop's counters, taken before closing."""
    try:
        if log is not None:
            try:
                rig.link.flush_log()
                if loop is not None and loop.streamed:
                    ch = rig.link.channel
                    log.finish(ch.error_counter_history() if hasattr(ch, "error_counter_history") else None,
                               rig.io.secoc_burst_list())
            finally:
                # the link lets go of it first: rig.close below shuts the link down, which writes whatever its log
                # still holds (events a failed flush above left), and would report a closed log for the error
                rig.link.attach_log(None)
                log.stop()
            if loop is not None and loop.streamed:
                loop.collect(log)
    finally:
        if getattr(log, "spool", None):
            log.remove_spool()
        stats = loop.stats() if loop is not None else {}
        rig.close()
    return stats


class _Loop:
    """The event loop itself, kept in one method with local variables for speed."""

    def __init__(self, rig: Rig, buffers: RunBuffers, log: Any, *, progress: bool, streamed: bool = False) -> None:
        self.rig = rig
        self.buffers = buffers
        self.log = log
        self.progress = progress
        self.streamed = streamed  # real time: the series go to the writer process (log), not to memory
        self.lateness: Any = log.stream("lateness") if streamed else []
        self.actuation: Any = log.stream("actuation") if streamed else []  # reception to application, s
        self.pacer: health.Pacer | None = None  # real time: the waits, the busy fraction, the spin's back-off
        self.health_deltas: dict[str, Any] = {}  # real time: the kernel's counters over the loop
        self.sent = 0
        self.delivered = 0
        self.rejected_plant = 0
        self.sim_time = 0.0

    def collect(self, log: Any) -> None:
        """The streamed series read back from the stopped writer process (buffers, lateness, actuation)."""
        self.buffers.collect(log)
        self.lateness, self.actuation = log.spooled("lateness"), log.spooled("actuation")

    def stats(self) -> dict[str, Any]:
        ch = self.rig.link.channel
        return {
            "frames_sent": self.sent,
            "frames_delivered": self.delivered,
            "frames_dropped": ch.frames_dropped,
            "frames_rejected": self.rig.firmware.frames_rejected + self.rig.io.frames_rejected,
            "frames_corrupted": ch.frames_corrupted,
            "retransmissions": ch.retransmissions,
            "busy_time_s": ch.busy_time_s,
            "latencies": self.buffers.frame_latency,
            "lateness": self.lateness,
            "sim_time_s": self.sim_time,
            "watchdog_trips": self.rig.io.watchdog_trips,
            "encoder_saturations": self.rig.io.encoder_saturations,
            # fault confinement per CAN node (the channel model only: a real bus keeps its counters to itself)
            "can_nodes": ch.node_states(self.sim_time) if hasattr(ch, "node_states") else None,
            "can_error_history": ch.error_counter_history() if hasattr(ch, "error_counter_history") else None,
            "firmware": self.rig.firmware.counters(),
            "ioboard": {"frames_accepted": self.rig.io.frames_accepted, "frames_rejected": self.rig.io.frames_rejected,
                        "e2e_status": self.rig.io.e2e_status()},
            **self.rig.restbus_metrics(),
            "secoc": _secoc_status(self.rig.firmware, self.rig.io),
        }

    def run(self, report: dict[str, Any] | None = None) -> None:
        """The loop; in real time, paced by a :class:`hil.realtime.health.Pacer` for the scheduling ``report``
        granted (hil.realtime.rt), the kernel's counters read around it."""
        if self.rig.scenario["run.mode"] != "realtime":
            self._run()
            return
        self.pacer = health.pacer_for(self.rig.scenario["run.spin_s"], report or {})
        cpu = (report or {}).get("cpu")
        before = health.Counters.read(cpu)
        try:
            self._run()
        finally:
            self.pacer.finish()
            self.health_deltas = health.counter_deltas(before, health.Counters.read(cpu))

    def _run(self) -> None:
        """Run the schedule to ``run.duration_s``.

        The next delivery time is asked of the channel only after a send or a delivery (nothing else changes
        it), telling it when the next frame will be sent (the channel then plans each bus attempt once). On a
        real bus (``link.polls``) deliveries are not known in advance: the link is polled at every event, and a
        frame received while the loop waits for its next event becomes the next event, at its reception time.
        """
        from bus.channel import data_frame
        from hil.rig.disturbance import white_noise_samples

        rig, sc, buf = self.rig, self.rig.scenario, self.buffers
        plant, io, fw, link = rig.plant, rig.io, rig.firmware, rig.link
        paced = sc["run.mode"] == "realtime"
        polls = link.polls
        t_stop = sc["run.duration_s"]  # frames are sent at sensor and controller ticks only, none after this
        t_end = t_stop + 1e-12
        ts, tc = sc["sensor.period_s"], sc["controller.period_s"]
        phase = sc["controller.phase"] * tc
        spin_s = sc["run.spin_s"]
        if sc["disturbance.kind"] == "white":
            d_step = sc["disturbance.sample_s"]
            d_samples = white_noise_samples(sc["disturbance.power"], d_step, t_stop, sc["run.seed"]).tolist()
        else:
            d_step, d_samples = INF, [0.0]
        n_d = len(d_samples)
        enc_id, force_id = io.encoder_id, io.force_id
        # one tuple per tick in recorder.ROW_COLUMNS order: in lockstep stored as doubles, in real time to the
        # buffers (streamed to the writer process when the run streams)
        row = buf.rows.append if paced else buf.flat.extend
        f_t, f_lat = buf.frame_t, buf.frame_latency
        in_t, in_u, in_d = buf.input_t, buf.input_u, buf.input_d
        channel = link.channel
        advance = link.advance
        pacer = self.pacer
        if polls:
            next_delivery = link.next_event_time
            recv_until = pacer.recv_until if pacer is not None else None

            def wait(deadline: float, spin_s: float) -> bool:  # True when a frame came first
                return link.wait_until(deadline, spin_s, recv=recv_until)

            def submit(t: float, msg: Any, node: str) -> None:
                link.send(node, t, msg)
        else:  # the channel model (LockstepLink): its channel called without the link's hop
            next_delivery, submit = channel.next_event_time, channel.submit
            wait = pacer.wait_until if pacer is not None else rt.wait_until
        do_step, read, set_inputs = plant.do_step, plant.read, plant.set_inputs
        sample, on_force, fw_receive, fw_tick = io.sample, io.on_force_frame, fw.receive, fw.tick
        perf, unix = time.perf_counter, time.time
        lateness, actuation = self.lateness, self.actuation
        has_stop = sc["plant.track_limit"] > 0.0
        bar = _progress_bar(t_stop) if self.progress else None
        bar_step = 0.01 * t_stop

        k_s = k_c = k_d = 0
        sent = delivered = 0
        t_sensor, t_ctrl = 0.0, phase
        t_dist = 0.0 if d_samples else INF
        d = d_set = u = 0.0
        set_inputs(0.0, 0.0)
        in_t.append(0.0); in_u.append(0.0); in_d.append(0.0)
        next_bar = 0.0
        wall0 = 0.0
        if paced:
            wall0 = perf()
            origin = unix()  # real-time logs carry wall-clock timestamps, the run starting at the origin
            if polls:
                link.set_origin(origin)  # frames received on a real bus become events at their own timestamps
            if self.log is not None:  # the channel model stamps simulation time, shifted to the origin; a real bus
                self.log.start(origin, shift=not polls)  # stamps its own Unix times
        t_deliver = next_delivery(0.0)
        t_quiet = t_sensor if t_sensor < t_ctrl else t_ctrl
        promise = t_quiet if t_quiet < t_stop else t_stop  # no frame is sent before this (the next tick, or none)
        try:
            while True:
                t_watch = io.trip_at
                t = t_sensor if t_sensor < t_ctrl else t_ctrl
                if t_deliver < t:
                    t = t_deliver
                if t_watch < t:
                    t = t_watch
                if t_dist < t:
                    t = t_dist
                if t > t_end:
                    break
                if paced and wait(wall0 + t, spin_s):
                    t_deliver = next_delivery(promise)  # a frame came first: it is the next event
                    continue
                rig.now = t
                if t_deliver <= t or polls:
                    for dl in advance(t):
                        delivered += 1
                        f_t.append(t)
                        f_lat.append(dl.latency)
                        msg = dl.msg  # as the receiving node's python-can bus handed it over
                        if dl.receiver == "plant":
                            if msg.arbitration_id == force_id:
                                if t > plant.time:
                                    do_step(t - plant.time)
                                on_force(msg.data, t)
                                if paced:
                                    actuation.append(unix() - msg.timestamp if polls else perf() - (wall0 + t))
                        else:
                            fw_receive(msg.arbitration_id, msg.data, t)
                    t_deliver = next_delivery(promise)
                if t_watch <= t:
                    io.check_watchdog(t)
                if t_dist <= t:
                    d = d_samples[k_d] if k_d < n_d else 0.0
                    k_d += 1
                    t_dist = k_d * d_step if k_d < n_d else INF
                if io.u_applied != u or d != d_set:
                    if t > plant.time:
                        do_step(t - plant.time)
                    u, d_set = io.u_applied, d
                    set_inputs(u, d)
                    in_t.append(t); in_u.append(u); in_d.append(d)
                if t_sensor <= t or t_ctrl <= t:
                    if t > plant.time:
                        do_step(t - plant.time)
                if t_sensor <= t:
                    x, _, phi, _ = read()
                    submit(t, data_frame(enc_id, sample(x, phi, plant.at_stop if has_stop else False), t), "plant")
                    sent += 1
                    k_s += 1
                    t_sensor = k_s * ts
                    t_quiet = t_sensor if t_sensor < t_ctrl else t_ctrl
                    promise = t_quiet if t_quiet < t_stop else t_stop
                    t_deliver = next_delivery(promise)
                if t_ctrl <= t:
                    if paced:
                        lateness.append(perf() - (wall0 + t))
                    for can_id, data in fw_tick(t):
                        submit(t, data_frame(can_id, data, t), "controller")
                        sent += 1
                    x, x_dot, phi, phi_dot = read()
                    row((t, x, x_dot, phi, phi_dot, fw.phi_meas, fw.phi_dot_hat, fw.u_cmd, io.u_applied,
                         fw.x_meas, fw.x_dot_hat, d, fw.state, sent, delivered, channel.frames_dropped,
                         fw.frames_rejected + io.frames_rejected))
                    k_c += 1
                    t_ctrl = phase + k_c * tc
                    t_quiet = t_sensor if t_sensor < t_ctrl else t_ctrl
                    promise = t_quiet if t_quiet < t_stop else t_stop
                    t_deliver = next_delivery(promise)
                    if bar is not None and t >= next_bar:
                        bar.update(t - bar.n)
                        next_bar = t + bar_step
        finally:
            self.sent, self.delivered = sent, delivered
            self.sim_time = rig.now
        if bar is not None:
            bar.update(max(0.0, t_stop - bar.n))
            bar.close()


def _on_real_bus(sc: Scenario) -> bool:
    """A real-time run with a configured interface or channel puts both nodes on that python-can bus."""
    return sc["run.mode"] == "realtime" and (sc["bus.interface"] != "virtual" or sc["bus.channel"] != "")


def _secoc_status(firmware: Any, io: Any) -> dict[str, Any] | None:
    """SecOC's results per receiver (the controller's EncoderAngle, the plant's ForceCommand), None without."""
    plant = io.secoc_status()
    return None if plant is None else {"controller": firmware.secoc_status(), "plant": plant}


def _realtime_link(sc: Scenario) -> Any:
    from bus.canbus import RealtimeLink
    from hil.errors import ConfigError
    from hil.realtime.nodes import bus_args

    for key in ("bus.drop_rate", "bus.burst_drop_rate", "bus.bit_error_rate", "bus.payload_fault_rate"):
        if sc[key] != 0.0:
            raise ConfigError(f"scenario key '{key}' ({sc[key]!r}) needs the channel model: on a real bus "
                              f"(bus.interface '{sc['bus.interface']}', channel '{sc['bus.channel']}') the bus "
                              f"does its own timing and faults; leave bus.channel empty to inject them")
    interface, channel, bitrate, options = bus_args(sc)
    if sc["bus.fd"]:  # the bus load's data phase, also where the interface has no bit rate of its own
        options.setdefault("data_bitrate", sc["bus.data_bitrate"])
    return RealtimeLink(interface, channel, bitrate, **options)


def _restbus_sender(sc: Scenario, plan: Any, link: Any) -> Any:
    """The restbus of a run on a real bus: a process of its own off the loop's CPU; the plant's bus, whose
    frames wake the loop, then takes the rig's IDs only (an acceptance filter, as a plant's controller has)."""
    from bus.canbus import set_acceptance_filters
    from hil.realtime.nodes import restbus_sender
    from hil.rig.wiring import rig_acceptance_filters

    set_acceptance_filters(link.bus("plant"), rig_acceptance_filters(sc))  # on udp_multicast in the kernel too
    return restbus_sender(sc, plan, rt.pick_cpu(sc["run.cpu"]), t_end=sc["run.duration_s"])


#: Interfaces where the writer process can open the bus beside the loop's own sockets (python-can's drivers of
#: most adapters open a channel once per process or machine).
_LISTEN_INTERFACES = frozenset({"udp_multicast", "socketcan"})


def _restbus_listen(sc: Scenario, plan: Any) -> dict[str, Any] | None:
    """The bus the writer process opens to log the restbus's frames itself (the restbus IDs only), where the
    interface allows a second socket; None elsewhere, where the controller's bus receives them for the log."""
    if sc["bus.interface"] not in _LISTEN_INTERFACES:
        return None
    from hil.realtime.nodes import bus_args
    from hil.rig.wiring import restbus_acceptance_filters

    interface, channel, bitrate, options = bus_args(sc)
    return {"interface": interface, "channel": channel, "bitrate": bitrate, "options": options,
            "filters": restbus_acceptance_filters(plan)}


def _log_restbus(sc: Scenario, plan: Any, link: Any, listen: dict[str, Any] | None) -> None:
    """The restbus in the run's CAN log: the writer process logs it from its own socket (``listen``), and then
    both of the loop's buses take the rig's frames only; else the controller's bus receives it for the log."""
    from bus.canbus import set_acceptance_filters
    from hil.rig.wiring import rig_acceptance_filters

    if listen is None:
        link.log_foreign = frozenset(m.frame_id for m in plan.messages)  # as the controller receives them
    else:
        set_acceptance_filters(link.bus("controller"), rig_acceptance_filters(sc))


@contextlib.contextmanager
def _loop_section(sc: Scenario) -> Iterator[dict[str, Any]]:
    """Around the loop: in real time the real-time section (CPU affinity, SCHED_FIFO, a short switch interval,
    no garbage collector: hil.realtime.rt), yielding its report; in lockstep only the garbage collector paused."""
    if sc["run.mode"] == "realtime":
        with rt.realtime_section(rt.pick_cpu(sc["run.cpu"]), sc["run.rt_priority"],
                                 sc["run.idle_latency_us"]) as report:
            yield report
    else:
        with rt.collector_paused():
            yield {}


def _realtime_metrics(actuation: list[float], report: dict[str, Any], log: Any) -> dict[str, Any]:
    """metrics.json keys of a real-time run: actuation delay, the scheduling used, CAN log frames lost."""
    pct = rt.percentiles("actuation_delay", actuation)
    if log is not None:
        report = {**report, "writer": log.setup}
    return {**pct, "realtime_setup": report, "log_overflows": log.overflows if log is not None else 0}


def _progress_bar(total: float) -> Any:
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        return None
    return tqdm(total=total, unit="sim s", bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} s [{elapsed}<{remaining}]",
                leave=True)


