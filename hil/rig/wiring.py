"""From a scenario to the pieces' own configuration objects (plant parameters, gains)."""
from __future__ import annotations

import inspect
import math
from typing import Any, Callable

from bus.channel import ChannelConfig
from bus.codec import CodecConfig, FrameLayout, secoc_data_ids
from bus.analysis import AnalysedMessage, fd_frame_bit_times, response_times
from bus.restbus import arbitration_key, check_collisions, load_plan, resolve_dbc
from bus.secoc import SecOCConfig, load_key, secured_length
from bus.timing import fd_offered_load, offered_load, worst_case_bits
from controller.cfirmware import CFirmware
from controller.design import DesignConfig, cached_design, load_gains
from controller.errors import DesignError
from controller.firmware import Firmware
from hil.errors import ConfigError
from hil.rig.ioboard import IoBoard
from hil.rig.scenario import SCHEMA, Scenario
from plant_fmu.reference import PlantParams

PIL_FIRMWARES = {"qemu-m4": "double", "qemu-m4-float": "float"}  # controller.pil.link.FIRMWARES
PLANT_PARAMETERS = ("m_p", "m_c", "l", "g", "b_cart", "b_pivot", "track_limit")
PLANT_START = ("x0", "x_dot0", "phi0", "phi_dot0")


def plant_params_and_start(sc: Scenario) -> tuple[dict[str, float], dict[str, float]]:
    plant = sc.section("plant")
    return ({k: float(plant[k]) for k in PLANT_PARAMETERS}, {k: float(plant[k]) for k in PLANT_START})


DESIGN_KEYS = ("m_p", "m_c", "l", "g", "b_cart", "b_pivot")  # the [plant] keys the gains are designed from


def reference_params(sc: Scenario) -> Any:
    """The scenario's plant as the Python reference model's parameters (what the controller is designed for)."""
    p = sc.section("plant")
    return PlantParams(**{k: p[k] for k in DESIGN_KEYS})


def gains_for(sc: Scenario) -> dict[str, Any]:
    """The gains document of a scenario: its gains.json, or the cached design for its plant.

    Raises
    ------
    ConfigError
        No design for the scenario's plant: the message names the scenario keys that made it so (those of
        :data:`DESIGN_KEYS` away from their defaults, for which the design exists) and the design's own error.
    """
    path = sc["controller.gains"]
    if path:
        return load_gains(path)
    try:
        return cached_design(DesignConfig(params=reference_params(sc)))
    except DesignError as exc:
        keys = [f"plant.{k}" for k in DESIGN_KEYS if sc[f"plant.{k}"] != SCHEMA["plant"][k].default] or \
            [f"plant.{k}" for k in DESIGN_KEYS]
        raise ConfigError(f"scenario key{'s' if len(keys) > 1 else ''} "
                          f"{', '.join(f'{k} = {sc[k]!r}' for k in keys)} (the plant the gains are designed for): "
                          f"{exc}; other values, or controller.gains (a gains file for this plant), can run") from None


MIN_CART_RANGE_M = 1.5  # the paper's runs reach about 0.95 m


def codec_config(sc: Scenario) -> Any:
    """Frame scaling of a scenario (both nodes must agree on it, as on a real bus).

    The DBC fixes each signal's width, so a finer resolution shrinks its range: a scaling whose range does not
    cover what the run needs is refused here, before anything runs, rather than saturating silently.
    """
    cfg = CodecConfig(encoder_cpr=sc["sensor.encoder_cpr"], cart_lsb_m=sc["sensor.cart_lsb_m"],
                      force_lsb_n=sc["actuator.force_lsb_n"], max_counter_delta=sc["bus.max_counter_delta"],
                      fd=sc["bus.fd"], secoc=sc["bus.secoc"])
    layout = FrameLayout.load(cfg)
    trip_phi, trip_x = sc["controller.trip_phi_rad"], sc["controller.trip_x_m"]
    needs = (
        ("sensor.encoder_cpr", layout.encoder.signals["PhiAngle"], max(math.pi / 2, trip_phi), "rad",
         "+-pi/2 (a fallen pendulum)" if trip_phi <= math.pi / 2 else "controller.trip_phi_rad"),
        ("sensor.cart_lsb_m", layout.encoder.signals["CartPosition"],
         max(MIN_CART_RANGE_M, sc["plant.track_limit"], trip_x), "m",
         "controller.trip_x_m" if trip_x > max(MIN_CART_RANGE_M, sc["plant.track_limit"]) else "the cart's travel"),
        ("actuator.force_lsb_n", layout.force.signals["Force"], sc["actuator.u_max"], "N", "actuator.u_max"),
    )
    for key, signal, need, unit, what in needs:
        reach = min(signal.maximum, -signal.minimum)
        if reach < need:
            raise ConfigError(f"scenario key '{key}' ({sc[key]!r}) leaves the {signal.bits}-bit {signal.name} signal "
                              f"a range of +-{reach:.4g} {unit}, less than {what} ({need:.4g} {unit})")
    return cfg


def status_period_s() -> float:
    """The ControllerStatus heartbeat's period (the rig keeps the firmware's default)."""
    return inspect.signature(Firmware).parameters["status_period_s"].default


def rig_messages(sc: Scenario) -> list[tuple[str, int, int, float]]:
    """The rig's periodic frames as ``(name, frame ID, DLC, period s)``: EncoderAngle every sensor period,
    ForceCommand every controller period, the ControllerStatus heartbeat (with SecOC, the secured PDU's FD
    length)."""
    layout = FrameLayout.load(codec_config(sc))
    size = secured_length if sc["bus.secoc"] else int
    return [("EncoderAngle", layout.encoder_id, size(layout.encoder_dlc), sc["sensor.period_s"]),
            ("ForceCommand", layout.force_id, size(layout.force_dlc), sc["controller.period_s"]),
            ("ControllerStatus", layout.status_id, size(layout.status_dlc), status_period_s())]


def _acceptance_filter(can_id: int, extended: bool) -> dict[str, Any]:
    """A python-can filter that passes exactly the frames of ``can_id``."""
    return {"can_id": can_id, "can_mask": 0x1FFFFFFF if extended else 0x7FF, "extended": extended}


def rig_acceptance_filters(sc: Scenario) -> list[dict[str, Any]]:
    """python-can filters that pass the rig's frames only (as a node's CAN controller filters): on a bus with a
    restbus, the vehicle's traffic then does not wake the loop."""
    return [_acceptance_filter(can_id, False) for _, can_id, _, _ in rig_messages(sc)]


def restbus_acceptance_filters(plan: Any) -> list[dict[str, Any]]:
    """python-can filters that pass the restbus's frames only (what the real-time writer logs of it)."""
    return [_acceptance_filter(m.frame_id, m.extended) for m in plan.messages]


def restbus_plan(sc: Scenario) -> Any:
    """The restbus of a scenario (bus.restbus), or None without ``restbus.dbc``: its DBC read, its messages
    chosen and checked against the rig's (an ID of the rig's own is refused unless excluded)."""
    if not sc["restbus.dbc"]:
        return None
    plan = load_plan(resolve_dbc(sc["restbus.dbc"]), nodes=sc["restbus.nodes"], exclude=sc["restbus.exclude"],
                     payload=sc["restbus.payload"], phase=sc["restbus.phase"], seed=sc["run.seed"],
                     fd_as_classic=sc["restbus.fd_as_classic"], fd_bus=sc["bus.fd"])
    check_collisions(plan, {name: can_id for name, can_id, _, _ in rig_messages(sc)})
    return plan


def bus_analysis(sc: Scenario, plan: Any = None) -> dict[str, Any]:
    """Worst-case response time (bus.analysis, Davis et al. 2007) of each of the rig's messages on the
    scenario's bus, beside the restbus ``plan``'s messages (default: the scenario's), every frame at its
    worst-case stuffing: ``{name: ResponseTime}`` in the rig's order."""
    plan = restbus_plan(sc) if plan is None else plan
    rate, data_rate = sc["bus.bitrate"], sc["bus.data_bitrate"]
    rig_bits = (lambda dlc: fd_frame_bit_times(dlc, rate, data_rate)) if sc["bus.fd"] else worst_case_bits
    msgs = [AnalysedMessage(name, arbitration_key(can_id, False), period, rig_bits(dlc))
            for name, can_id, dlc, period in rig_messages(sc)]
    if plan is not None:
        msgs += [AnalysedMessage(m.name, arbitration_key(m.frame_id, m.extended), m.period_s,
                                 fd_frame_bit_times(m.dlc, rate, data_rate) if m.fd else m.worst_case_bits)
                 for m in plan.messages]
    rig = [name for name, *_ in rig_messages(sc)]
    result = response_times(msgs, sc["bus.bitrate"], names=rig)
    return {name: result[name] for name in rig}


def channel_config(sc: Scenario, plan: Any = None) -> Any:
    """The channel model of a scenario; an overloaded bus is refused here, before anything runs.

    The load counts the rig's periodic frames (EncoderAngle every sensor period, ForceCommand every controller
    period, the ControllerStatus heartbeat) and the restbus ``plan``'s at their worst-case length (CAN FD frames
    at their two bit rates): above 100% the transmit queues grow without bound. ``bus.allow_overload = true``
    runs such a bus anyway.
    """
    status_s = status_period_s()
    frames = [(dlc, 1.0 / period) for _, _, dlc, period in rig_messages(sc)]
    fd = sc["bus.fd"]
    if fd:
        worst, least = fd_offered_load(frames, sc["bus.bitrate"], sc["bus.data_bitrate"])
    else:
        worst, least = offered_load(frames, sc["bus.bitrate"])
    if plan is not None and plan.messages:
        rest = plan.offered_load(sc["bus.bitrate"], sc["bus.data_bitrate"] if fd else None)
        if worst + rest > 1.0 and not sc["bus.allow_overload"]:
            raise ConfigError(
                f"restbus DBC '{plan.dbc}': its {len(plan.messages)} periodic messages need {rest:.1%} of the "
                f"{sc['bus.bitrate']} bit/s bus (bus.bitrate) at worst-case stuffing, with the rig's frames "
                f"({worst:.1%}) {worst + rest:.1%}; leave senders out (restbus.nodes, restbus.exclude), raise "
                f"bus.bitrate, or set bus.allow_overload = true to run it anyway")
    if worst > 1.0 and not sc["bus.allow_overload"]:
        rates = f" (data phase {sc['bus.data_bitrate']!r} bit/s)" if fd else ""
        raise ConfigError(
            f"scenario key 'bus.bitrate' ({sc['bus.bitrate']!r}){rates} overloads the bus: EncoderAngle every "
            f"{sc['sensor.period_s'] * 1e3:g} ms, ForceCommand every {sc['controller.period_s'] * 1e3:g} ms and "
            f"ControllerStatus every {status_s * 1e3:g} ms need {worst:.1%} of it with worst-case stuffing "
            f"({least:.1%} without stuff bits); set bus.allow_overload = true to run it anyway")
    return ChannelConfig(bitrate=sc["bus.bitrate"], latency_s=sc["bus.latency_s"], jitter_s=sc["bus.jitter_s"],
                         drop_rate=sc["bus.drop_rate"], burst_drop_rate=sc["bus.burst_drop_rate"],
                         burst_length=sc["bus.burst_length"], bit_error_rate=sc["bus.bit_error_rate"],
                         payload_fault_rate=sc["bus.payload_fault_rate"], seed=sc["run.seed"],
                         **({"fd": True, "data_bitrate": sc["bus.data_bitrate"]} if fd else {}))


def secoc_config(sc: Scenario) -> SecOCConfig | None:
    """The scenario's SecOC (key, freshness window, data IDs from the DBC), or None when bus.secoc is off."""
    if not sc["bus.secoc"]:
        return None
    return SecOCConfig(key=load_key(sc["bus.secoc_key_file"]), window=sc["bus.secoc_window"],
                       data_ids=tuple(secoc_data_ids(codec_config(sc)).items()))


def make_ioboard(sc: Scenario) -> Any:
    return IoBoard(codec_config(sc), u_max=sc["actuator.u_max"], dac_lsb_n=sc["actuator.dac_lsb_n"],
                   watchdog_s=sc["actuator.watchdog_s"], secoc=secoc_config(sc))


def make_firmware(sc: Scenario, clock: Callable[[], float], gains: dict[str, Any] | None = None) -> Any:
    """The controller firmware of a scenario, with its gains loaded once (or the ``gains`` given)."""
    kwargs = dict(law=sc["controller.law"], observer=sc["controller.observer"],
                  period_s=sc["controller.period_s"], codec=codec_config(sc), u_max=sc["actuator.u_max"],
                  timeout_s=sc["controller.timeout_s"], rearm_frames=sc["controller.rearm_frames"],
                  observer_init=sc["controller.observer_init"], cart_velocity=sc["controller.cart_velocity"],
                  trip_phi_rad=sc["controller.trip_phi_rad"], trip_x_m=sc["controller.trip_x_m"],
                  arm_phi_rad=sc["controller.arm_phi_rad"], arm_x_m=sc["controller.arm_x_m"], clock=clock)
    gains = gains if gains is not None else gains_for(sc)
    firmware = sc["controller.firmware"]
    if firmware in PIL_FIRMWARES:  # processor-in-the-loop: the C firmware on an emulated Cortex-M4F (docs/pil.md)
        from controller.pil.link import QemuFirmware

        return QemuFirmware(gains, precision=PIL_FIRMWARES[firmware], realtime=sc["run.mode"] == "realtime",
                            **kwargs)
    kwargs["secoc"] = secoc_config(sc)
    if firmware == "python":
        return Firmware(gains, **kwargs)
    return CFirmware(gains, precision="float" if firmware == "c-float" else "double", **kwargs)
