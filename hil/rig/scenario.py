"""Scenarios: a TOML file of sections and keys, every key with a default, validated before anything runs.

A scenario is resolved from three layers, later ones winning: the defaults below, an optional TOML file, and
``--set section.key=value`` overrides. Unknown keys, wrong types and out-of-range values are refused with one
line naming the key and the value. The resolved scenario is written with every run (``scenario.toml``).
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import can
import tomli_w

from bus.canbus import MULTICAST_SCOPES
from bus.errors import ConfigError as BusConfigError
from bus.restbus import shipped_dbc_dir
from bus.secoc import load_key
from controller.design import load_gains
from controller.errors import ConfigError as GainsError
from controller.errors import shown
from hil.errors import ConfigError
from hil.outputs import files

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PI = math.pi


@dataclass(frozen=True)
class Key:
    """A scenario key: default, type, check (a function of the value) and the rule it states, help, unit."""

    default: Any
    kind: type
    check: Callable[[Any], bool] | None = None
    rule: str = ""  # empty: the check's own rule (a _Range states its bounds)
    help: str = ""
    unit: str = ""

    def __post_init__(self) -> None:
        if not self.rule and self.check is not None:
            object.__setattr__(self, "rule", getattr(self.check, "rule", ""))


def _can_interfaces() -> set[str]:
    return set(can.interfaces.VALID_INTERFACES)


def _num(v: float) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


class _Range:
    """lo <= v <= hi (lo < v with ``open_low``, v < hi with ``open_high``; 0 also allowed with ``or_zero``)."""

    def __init__(self, lo: float, hi: float, *, open_low: bool = False, open_high: bool = False,
                 or_zero: bool = False, text: str = "") -> None:
        self.lo, self.hi, self.open_low, self.open_high, self.or_zero = lo, hi, open_low, open_high, or_zero
        interval = f"{'(' if open_low else '['}{_num(lo)}, {_num(hi)}{')' if open_high else ']'}"
        self.rule = text or ("0 or in " if or_zero else "in ") + interval

    def __call__(self, v: float) -> bool:
        if self.or_zero and v == 0:
            return True
        above = v > self.lo if self.open_low else v >= self.lo
        below = v < self.hi if self.open_high else v <= self.hi
        return above and below


def _in(lo: float, hi: float, **kw: Any) -> _Range:
    return _Range(lo, hi, **kw)


def _unit(v: float) -> bool:
    return 0.0 <= v <= 1.0


_unit.rule = "in [0, 1]"  # type: ignore[attr-defined]


def _bound(hi: float) -> Callable[[Any], bool]:
    """An expectation's bound: in [0, hi], or -1 for none (a larger bound could never fail: not one)."""
    def check(v: float) -> bool:
        return 0 <= v <= hi or v == -1

    check.rule = f"in [0, {_num(hi)}], or -1 for no bound"  # type: ignore[attr-defined]
    return check


def _one_of(*names: str) -> Callable[[Any], bool]:
    def check(v: Any) -> bool:
        return v in names

    check.rule = (", ".join(names[:-1]) + " or " + names[-1]) if len(names) > 1 else names[0]  # type: ignore
    return check


def _gains_file(v: str) -> bool:
    try:
        return v == "" or Path(v).is_file()
    except (OSError, ValueError):  # a name too long for the file system, a NUL
        return False


_gains_file.rule = "an existing gains.json file (or empty)"  # type: ignore[attr-defined]

def _dbc_ref(v: str) -> bool:
    """A restbus DBC: empty, a file, or the name of a shipped one (bus/vehicle/NAME.dbc)."""
    try:
        return v == "" or Path(v).is_file() or (shipped_dbc_dir() / f"{v}.dbc").is_file()
    except (OSError, ValueError):
        return False


_dbc_ref.rule = "a DBC file, the name of a shipped one (ford_lincoln_base_pt), or empty"  # type: ignore[attr-defined]


def _names(v: list) -> bool:
    return all(isinstance(x, str) and x for x in v)


_names.rule = "a list of node names"  # type: ignore[attr-defined]


def _names_or_ids(v: list) -> bool:
    return all((isinstance(x, str) and x) or (isinstance(x, int) and not isinstance(x, bool) and
                                              0 <= x <= 0x1FFFFFFF) for x in v)


_names_or_ids.rule = "a list of message names and frame IDs (0..0x1FFFFFFF)"  # type: ignore[attr-defined]

def _key_path(v: str) -> bool:
    return "\n" not in v  # the file itself is checked with the other keys (_check_secoc): by name, not content


_key_path.rule = "a file name"  # type: ignore[attr-defined]

SEED_MAX = 2 ** 64 - 1
MAX_STEPS = 1_000_000  # sensor samples, controller ticks or noise samples in one run: its buffers stay in memory
FORCE_STEPS_MIN = 10   # actuator.u_max must span at least this many force (and DAC) steps

# Every key with a physically meaningful range; docs/scenarios.md is generated from this table
# (python -m hil.rig.scenario --markdown) and tests/test_scenario.py checks that it is current.
SCHEMA: dict[str, dict[str, Key]] = {
    "run": {
        "duration_s": Key(10.0, float, _in(0.0, 3600.0, open_low=True), "", "simulated duration", "s"),
        "seed": Key(0, int, _in(0, SEED_MAX, text="in [0, 2^64 - 1]"), "", "seed of every random source of the run"),
        "mode": Key("lockstep", str, _one_of("lockstep", "realtime"), "",
                    "lockstep: as fast as possible in simulated time; realtime: paced to the wall clock"),
        "spin_s": Key(0.0, float, _in(0.0, 0.01), "",
                      "real time: sleep until this long before a deadline, then spin (0 = sleep to it; spinning "
                      "pays on a dedicated host with isolated CPUs)", "s"),
        "progress": Key(True, bool, None, "", "show a progress bar while the run goes (cartpole-hil run)"),
        "wait_s": Key(30.0, float, _in(0.1, 3600.0), "",
                      "plant/controller node: give up after this long without the other side", "s"),
        "cpu": Key(-1, int, _in(-1, 4095), "",
                   "real time: pin the loop to this CPU; -1 = the last one allowed (controller node: the one before)"),
        "rt_priority": Key(50, int, _in(0, 99), "",
                           "real time: SCHED_FIFO priority of the loop where permitted; 0 = normal scheduling"),
        "idle_latency_us": Key(0, int, _in(-1, 10_000_000), "",
                               "real time: CPU wake-up latency asked of the kernel while the loop runs (PM QoS, "
                               "/dev/cpu_dma_latency) where permitted; 0 = idle CPUs poll; -1 = not asked", "us"),
    },
    "plant": {
        "m_p": Key(0.2, float, _in(1e-3, 1e3), "", "pendulum mass", "kg"),
        "m_c": Key(1.0, float, _in(1e-3, 1e3), "", "cart mass", "kg"),
        "l": Key(1.0, float, _in(1e-3, 100.0), "", "pendulum length", "m"),
        "g": Key(9.81, float, _in(0.1, 100.0), "", "gravity; 9.81 reproduces the paper's K", "m/s^2"),
        "b_cart": Key(0.0, float, _in(0.0, 1e3), "", "viscous cart friction", "N s/m"),
        "b_pivot": Key(0.0, float, _in(0.0, 100.0), "", "pivot friction", "N m s/rad"),
        "track_limit": Key(0.0, float, _in(0.01, 1000.0, or_zero=True), "",
                           "half-length of the track with end stops; 0 = unlimited", "m"),
        "x0": Key(0.0, float, _in(-10.0, 10.0), "", "initial cart position (within plant.track_limit)", "m"),
        "x_dot0": Key(0.0, float, _in(-10.0, 10.0), "", "initial cart velocity", "m/s"),
        "phi0": Key(PI / 9, float, _in(-2 * PI, 2 * PI, text="in [-2 pi, 2 pi]"), "", "initial angle", "rad"),
        "phi_dot0": Key(0.0, float, _in(-50.0, 50.0), "", "initial angular velocity", "rad/s"),
        "start": Key("on_command", str, _one_of("on_command", "immediately"), "",
                     "plant node: hold the initial state with zero force until the first valid ForceCommand "
                     "(on_command), or start the physics at once (immediately)"),
    },
    "sensor": {
        "period_s": Key(0.001, float, _in(1e-5, 0.1), "",
                        "encoder sampling period (a whole multiple or fraction of controller.period_s)", "s"),
        "encoder_cpr": Key(4096, int, _in(4, 2 ** 24, text="in [4, 2^24]"), "", "pendulum encoder counts per rev",
                           "counts"),
        "cart_lsb_m": Key(1e-4, float, _in(1e-7, 0.1), "", "cart encoder resolution", "m"),
    },
    "actuator": {
        "u_max": Key(100.0, float, _in(0.01, 1e4), "",
                     "motor driver force limit (at least 10 steps of actuator.force_lsb_n and dac_lsb_n)", "N"),
        "force_lsb_n": Key(0.01, float, _in(1e-6, 10.0), "", "ForceCommand resolution", "N"),
        "dac_lsb_n": Key(0.01, float, _in(1e-6, 10.0, or_zero=True), "",
                         "DAC resolution of the applied force; 0 = none", "N"),
        "watchdog_s": Key(0.02, float, _in(1e-4, 1.0), "",
                          "zero force when no valid command for this long (longer than controller.period_s + "
                          "bus.jitter_s)", "s"),
    },
    "bus": {
        "interface": Key("virtual", str, lambda v: v in _can_interfaces(), "a python-can interface name",
                         "python-can interface of real-time runs and of the plant/controller nodes"),
        "channel": Key("", str, None, "", "python-can channel (vcan0, can0, PCAN_USBBUS1, ...); empty in a "
                       "run = the channel model on a private virtual bus"),
        "bitrate": Key(1_000_000, int, _in(10_000, 1_000_000_000, text="in [1e4, 1e9]"), "", "bus bit rate",
                       "bit/s"),
        "fd": Key(False, bool, None, "", "CAN FD frames, the data phase at bus.data_bitrate (bit rate switch on; "
                  "docs/bus.md)"),
        "data_bitrate": Key(4_000_000, int, _in(10_000, 1_000_000_000, text="in [1e4, 1e9]"), "",
                            "CAN FD data phase bit rate (bus.fd), at least bus.bitrate", "bit/s"),
        "secoc": Key(False, bool, None, "", "AUTOSAR SecOC on every rig frame: freshness value and truncated "
                     "AES-128-CMAC (needs bus.fd and bus.secoc_key_file; docs/security.md)"),
        "secoc_key_file": Key("", str, _key_path, "", "the SecOC key: a file holding 32 hex digits, readable by "
                              "its owner only (chmod 600); a relative path is taken from the scenario file's folder"),
        "secoc_window": Key(64, int, _in(1, 255), "", "SecOC freshness window: a frame's freshness value may lead "
                            "the last accepted one by at most this (more refused in a row: the receiver joins the "
                            "stream again by search)",
                            "frames"),
        "port": Key(43113, int, _in(1, 65535), "",
                    "udp_multicast: UDP port (two rigs on one machine need different ports)"),
        "multicast_scope": Key("host", str, _one_of(*MULTICAST_SCOPES), "",
                               "udp_multicast: host keeps the bus on this machine (the loopback interface); network "
                               "also sends it on the default route's interface, to nodes on other machines (each "
                               "frame a packet through the network device: on a VM the hypervisor's work, which "
                               "makes a real-time loop later, docs/realtime.md)"),
        "latency_s": Key(50e-6, float, _in(0.0, 1.0), "", "driver and processing delay", "s"),
        "jitter_s": Key(10e-6, float, _in(0.0, 1.0), "", "random extra delay (see bus.channel)", "s"),
        "drop_rate": Key(0.0, float, _unit, "", "independent frame loss probability"),
        "burst_drop_rate": Key(0.0, float, _unit, "", "probability that a loss burst starts"),
        "burst_length": Key(5, int, _in(1, 1000), "", "frames lost per burst", "frames"),
        "bit_error_rate": Key(0.0, float, _unit, "",
                              "probability that a bit on the wire is flipped (error frame, retransmission)"),
        "payload_fault_rate": Key(0.0, float, _unit, "", "frames delivered with a flipped payload bit"),
        "max_counter_delta": Key(1, int, _in(0, 14), "",
                                 "E2E Profile 1's MaxDeltaCounterInit: a receiver accepts a counter step of this "
                                 "+ 1 at the check after a valid frame, one more per check since (docs/safety.md)"),
        "log_format": Key("blf", str, _one_of("blf", "asc", "mf4", "none"), "", "CAN log format"),
        "allow_overload": Key(False, bool, None, "", "run a bus whose periodic frames need more than 100% of it "
                              "(worst-case stuffing); refused by default"),
    },
    "controller": {
        "law": Key("integrated", str, _one_of("lqr", "ts", "integrated", "ref11"), "", "control law"),
        "observer": Key("hoicd", str, _one_of("none", "hoicd", "eso"), "", "angular velocity observer"),
        "period_s": Key(0.001, float, _in(1e-5, 0.1), "", "firmware tick period", "s"),
        "phase": Key(0.5, float, _in(0.0, 1.0, open_high=True), "",
                     "controller tick offset after the sensor sample, as a fraction of the controller period"),
        "timeout_s": Key(0.02, float, _in(1e-4, 10.0), "",
                         "no valid encoder frame for this long: SAFE (longer than sensor.period_s + bus.jitter_s)",
                         "s"),
        "rearm_frames": Key(10, int, _in(1, 10_000), "", "good frames in a row to leave SAFE", "frames"),
        "cart_velocity": Key("auto", str, _one_of("auto", "hoicd", "difference"), "",
                             "x_dot from the cart encoder: auto = the differentiator with an observer, the "
                             "backward difference without; hoicd; difference"),
        "observer_init": Key("zero", str, _one_of("zero", "measured"), "",
                             "observer initial state: zero (as the paper) or the first measurement"),
        "trip_phi_rad": Key(PI / 2, float, _in(0.0, PI, open_low=True, text="in (0, pi]"), "",
                            "interlock: a measured |phi| beyond this latches FAULT (zero force for the run)", "rad"),
        "trip_x_m": Key(20.0, float, _in(0.0, 1000.0, open_low=True), "",
                        "interlock: a measured |x| beyond this latches FAULT (zero force for the run)", "m"),
        "arm_phi_rad": Key(0.4, float, _in(0.0, PI, open_low=True, text="in (0, pi]"), "",
                           "arm (first, or after SAFE) only while the measured |phi| is within this", "rad"),
        "arm_x_m": Key(1.5, float, _in(0.0, 1000.0, open_low=True), "",
                       "arm (first, or after SAFE) only while the measured |x| is within this", "m"),
        "gains": Key("", str, _gains_file, "",
                     "gains.json to use (cartpole-hil design --out), designed for this plant; a relative path is "
                     "taken from the scenario file's folder; empty = the cached default design"),
        "firmware": Key("python", str, _one_of("python", "c", "c-float", "qemu-m4", "qemu-m4-float"), "",
                        "firmware implementation: python (controller/firmware.py), c (controller/c/, the same "
                        "bits in double precision), c-float (the C firmware in single precision), qemu-m4 / "
                        "qemu-m4-float (the C firmware as Cortex-M4F machine code in QEMU's mps2-an386, over "
                        "SLCAN: processor-in-the-loop, in lockstep, or on its own SysTick with run.mode = realtime and in "
                        "the controller node; docs/pil.md)"),
        "sil_compare": Key(True, bool, None, "",
                           "qemu-m4 / qemu-m4-float only: also run the scenario on the host build of the same C "
                           "firmware (c / c-float) and write where the traces differ to metrics.json "
                           "sil_difference"),
    },
    "disturbance": {
        "kind": Key("none", str, _one_of("none", "white"), "", "disturbance force on the cart"),
        "power": Key(0.01, float, _in(0.0, 1e4), "", "noise power of the white noise", "N^2 s"),
        "sample_s": Key(0.01, float, _in(1e-5, 10.0), "", "noise sample (hold) time", "s"),
    },
    "restbus": {  # bus.restbus: the rest of a vehicle's traffic from its DBC (docs/restbus.md)
        "dbc": Key("", str, _dbc_ref, "",
                   "the vehicle DBC whose periodic messages (GenMsgCycleTime or CycleTime) are sent at their cycle "
                   "time beside the rig's; a relative path is taken from the scenario file's folder; empty = no "
                   "restbus"),
        "nodes": Key([], list, _names, "", "the DBC's sender nodes to simulate; empty = every sender"),
        "exclude": Key([], list, _names_or_ids, "", "messages left out, by name or frame ID"),
        "payload": Key("zero", str, _one_of("zero", "random", "initial"), "",
                       "payload: all zero, random bytes per frame (seeded by run.seed), or every signal at its "
                       "GenSigStartValue"),
        "phase": Key("random", str, _one_of("zero", "random"), "",
                     "first release: all at t = 0 (zero) or uniform within the period (random, seeded by run.seed)"),
        "fd_as_classic": Key(False, bool, None, "",
                             "send the DBC's CAN FD messages of at most 8 bytes as classical frames (otherwise: "
                             "FD frames on a CAN FD bus, refused on a classical one)"),
    },
    "record": {
        "rerun": Key(True, bool, None, "", "write recording.rrd"),
        "trace": Key(True, bool, None, "", "write trace.csv"),
    },
    "expect": {  # checked after every run and node: a failed expectation makes the exit code 1
        "stabilized": Key(False, bool, None, "", "true: the run must end stabilized (false: not checked)"),
        "settling_time_phi_max_s": Key(-1.0, float, _bound(3600.0), "", "phi must settle (2% band) within this time", "s"),
        "settling_time_x_max_s": Key(-1.0, float, _bound(3600.0), "", "x must settle (2% band) within this time", "s"),
        "abs_x_max_m": Key(-1.0, float, _bound(1000.0), "", "|x| must stay within this over the run", "m"),
        "frames_rejected_max": Key(-1, int, _bound(10 ** 9), "", "at most this many frames rejected (CRC, counter, length)",
                                   "frames"),
        "safe_entries_max": Key(-1, int, _bound(10 ** 9), "", "at most this many firmware entries into SAFE (timeouts)"),
    },
}


class Scenario:
    """A resolved, validated scenario: ``scenario["bus.latency_s"]`` or ``scenario.section("bus")``."""

    def __init__(self, values: Mapping[str, Mapping[str, Any]], source: str = "defaults") -> None:
        self._values = {s: dict(v) for s, v in values.items()}
        self.source = source

    def __getitem__(self, dotted: str) -> Any:
        section, key = _split(dotted)
        return self._values[section][key]

    def section(self, name: str) -> dict[str, Any]:
        return dict(self._values[name])

    def as_dict(self) -> dict[str, dict[str, Any]]:
        return {s: dict(v) for s, v in self._values.items()}

    def with_overrides(self, overrides: Mapping[str, Any] | Sequence[str]) -> "Scenario":
        values = self.as_dict()
        _apply(values, _parse_overrides(overrides), Path.cwd())
        _check_consistency(values)
        return Scenario(values, self.source)

    def to_toml(self, header: str = "") -> str:
        return f"# resolved scenario (source: {self.source})\n{header}" + tomli_w.dumps(self._values)

    def save(self, path: Path, header: str = "") -> None:
        """Write the resolved scenario (atomically, never through a link; OutputError naming the file);
        ``header`` is comment lines (the run's provenance) after the first."""
        files.write_text_atomic(Path(path), self.to_toml(header))


def defaults() -> dict[str, dict[str, Any]]:
    return {s: {k: spec.default for k, spec in keys.items()} for s, keys in SCHEMA.items()}


def load_scenario(path: str | Path | None = None,
                  overrides: Mapping[str, Any] | Sequence[str] = ()) -> Scenario:
    """Resolve a scenario from the defaults, an optional TOML file and overrides.

    Parameters
    ----------
    path : a TOML file, or the name of a shipped example (``hard``, ``paper_lqr``, ...), or None.
    overrides : ``{"bus.latency_s": 0.002}`` or ``["bus.latency_s=0.002"]`` (values parsed as TOML, bare
        words as strings).

    Raises
    ------
    ConfigError naming the key and the value.
    """
    values = defaults()
    source = "defaults"
    if path is not None:
        file = _find(path)
        _apply(values, _read_file(file), file.parent)
        source = str(file)
    _apply(values, _parse_overrides(overrides), Path.cwd())
    _check_consistency(values)
    return Scenario(values, source)


MAX_FILE_BYTES = 1 << 20  # a scenario is a few hundred bytes


def _read_file(file: Path) -> dict[str, Any]:
    """The keys of a scenario file as ``{"section.key": value}``; ConfigError naming the file otherwise."""
    try:
        if file.stat().st_size > MAX_FILE_BYTES:
            raise ConfigError(f"scenario {file}: larger than {MAX_FILE_BYTES} bytes, not a scenario")
        data = tomllib.loads(file.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"scenario {file}: not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"scenario {file}: invalid TOML: {exc}") from None
    except RecursionError:
        raise ConfigError(f"scenario {file}: invalid TOML: nested too deeply") from None
    except OSError as exc:
        raise ConfigError(f"scenario {file}: cannot read: {exc.strerror or exc}") from None
    flat = {}
    for section, table in data.items():
        if not isinstance(table, dict):
            raise ConfigError(f"scenario {file}: {_show(section)} must be a [section] table, got {_show(table)}")
        for key, value in table.items():
            flat[f"{section}.{key}"] = value
    return flat


# The shipped scenarios (`cartpole-hil run NAME`) are data of the hil package, beside its sub-packages.
SHIPPED_DIR = Path(__file__).resolve().parent.parent / "scenarios"


def example_names() -> list[str]:
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.toml"))


def _find(path: str | Path) -> Path:
    file = Path(path)
    if str(path).strip() and file.is_file():
        return file
    shipped = SHIPPED_DIR / f"{path}.toml"
    if shipped.is_file():
        return shipped
    raise ConfigError(f"scenario file {_show(str(path))} not found (shipped examples: {', '.join(example_names())})")


def _split(dotted: str) -> tuple[str, str]:
    section, _, key = dotted.partition(".")
    if section not in SCHEMA:
        raise ConfigError(f"unknown scenario section {_show(section)} in {_show(dotted)} "
                          f"(sections: {', '.join(SCHEMA)})")
    if key not in SCHEMA[section]:
        raise ConfigError(f"unknown scenario key {_show(dotted)} (keys of [{section}]: {', '.join(SCHEMA[section])})")
    return section, key


def _parse_overrides(overrides: Mapping[str, Any] | Sequence[str]) -> dict[str, Any]:
    if isinstance(overrides, Mapping):
        return dict(overrides)
    parsed: dict[str, Any] = {}
    for item in overrides:
        key, eq, text = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"--set expects section.key=value, got {_show(item)}")
        parsed[key.strip()] = _parse_value(text.strip())
    return parsed


def _parse_value(text: str) -> Any:
    try:
        doc = tomllib.loads(f"v = {text}")
    except (tomllib.TOMLDecodeError, RecursionError):
        return text  # a bare word such as lqr or eso
    if set(doc) != {"v"}:  # text such as "1\nw = 2" sets another key too
        raise ConfigError(f"--set value must be one TOML value, got {_show(text)}")
    return doc["v"]


def _show(value: Any, limit: int = 60) -> str:
    """repr of a value for a message, cut short between two items (a value may be a huge number or list)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10 ** 30:
        return f"{'-' if value < 0 else ''}an integer of {len(str(abs(value)))} digits"
    return shown(repr(value), limit)


def _coerce(dotted: str, spec: Key, value: Any, base: Path | None = None) -> Any:
    kind = spec.kind
    shown = _show(value)  # as given (1e+308 for an int key, not the 309 digits of its integer)
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        try:
            value = float(value)
        except OverflowError:
            raise ConfigError(f"scenario key '{dotted}' must be {spec.rule}, got {shown}") from None
    if kind is int and isinstance(value, float) and value.is_integer():
        value = int(value)
    if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
        raise ConfigError(f"scenario key '{dotted}' must be {kind.__name__}, got {shown}")
    if kind is float and not math.isfinite(value):
        raise ConfigError(f"scenario key '{dotted}' must be finite, got {shown}")
    if kind is str and "\x00" in value:
        raise ConfigError(f"scenario key '{dotted}' must not hold a NUL character, got {shown}")
    if spec.check in (_gains_file, _key_path) and value and base is not None:
        value = str((base / value).absolute())  # a relative path is taken from the scenario file's folder
    if spec.check is _dbc_ref and value and base is not None and (base / value).is_file():
        value = str((base / value).absolute())
    if spec.check is not None and not spec.check(value):
        raise ConfigError(f"scenario key '{dotted}' must be {spec.rule}, got {shown}")
    return value


def _apply(values: dict[str, dict[str, Any]], flat: Mapping[str, Any], base: Path | None = None) -> None:
    for dotted, value in flat.items():
        if not isinstance(dotted, str):
            raise ConfigError(f"scenario keys are 'section.key' strings, got {_show(dotted)}")
        section, key = _split(dotted)
        values[section][key] = _coerce(dotted, SCHEMA[section][key], value, base)


PIL_REALTIME_MIN_PERIOD_S = 0.002  # the fastest sensor and controller period real-time PIL held (docs/pil.md)


def _check_consistency(v: dict[str, dict[str, Any]]) -> None:
    """Combinations of keys that cannot work, refused naming both keys and their values."""
    run, plant, sensor, act, bus, ctl = (v[s] for s in ("run", "plant", "sensor", "actuator", "bus", "controller"))
    ts, tc, jitter = sensor["period_s"], ctl["period_s"], bus["jitter_s"]
    if ctl["timeout_s"] <= ts + jitter:
        raise ConfigError(
            f"scenario key 'controller.timeout_s' ({ctl['timeout_s']!r}) must exceed "
            f"sensor.period_s ({ts!r}) + bus.jitter_s ({jitter!r}): the firmware would time out between samples")
    if act["watchdog_s"] <= tc + jitter:
        raise ConfigError(
            f"scenario key 'actuator.watchdog_s' ({act['watchdog_s']!r}) must exceed controller.period_s "
            f"({tc!r}) + bus.jitter_s ({jitter!r}): the driver would zero the force between commands")
    if bus["fd"] and bus["data_bitrate"] < bus["bitrate"]:
        raise ConfigError(
            f"scenario key 'bus.data_bitrate' ({bus['data_bitrate']!r}) must be at least bus.bitrate "
            f"({bus['bitrate']!r}): the data phase of a CAN FD frame is never slower than its arbitration")
    _check_secoc(bus, ctl)
    ratio = max(ts, tc) / min(ts, tc)
    if abs(ratio - round(ratio)) > 1e-6 * ratio:
        raise ConfigError(
            f"scenario key 'sensor.period_s' ({ts!r}) must be a whole multiple or fraction of "
            f"controller.period_s ({tc!r}), got a ratio of {ratio:.6g}")
    steps = run["duration_s"] / min(ts, tc)
    if steps > MAX_STEPS:
        raise ConfigError(
            f"scenario key 'run.duration_s' ({run['duration_s']!r}) makes {steps:.3g} steps of "
            f"{min(ts, tc)!r} s, more than {MAX_STEPS} (a run's buffers are held in memory)")
    if v["disturbance"]["kind"] != "none":
        n = run["duration_s"] / v["disturbance"]["sample_s"]
        if n > MAX_STEPS:
            raise ConfigError(
                f"scenario key 'disturbance.sample_s' ({v['disturbance']['sample_s']!r}) makes {n:.3g} noise "
                f"samples over run.duration_s ({run['duration_s']!r}), more than {MAX_STEPS}")
    for lsb in ("force_lsb_n", "dac_lsb_n"):
        if act["u_max"] < FORCE_STEPS_MIN * act[lsb]:
            raise ConfigError(
                f"scenario key 'actuator.u_max' ({act['u_max']!r}) must be at least {FORCE_STEPS_MIN} x "
                f"actuator.{lsb} ({act[lsb]!r}): the force would be rounded to a few steps, or to 0")
    if plant["track_limit"] > 0 and abs(plant["x0"]) > plant["track_limit"]:
        raise ConfigError(
            f"scenario key 'plant.x0' ({plant['x0']!r}) must lie within plant.track_limit "
            f"({plant['track_limit']!r})")
    if ctl["firmware"].startswith("qemu-") and run["mode"] == "realtime" and min(ts, tc) < PIL_REALTIME_MIN_PERIOD_S:
        which = "sensor.period_s" if ts <= tc else "controller.period_s"
        raise ConfigError(
            f"scenario key '{which}' ({min(ts, tc)!r}) is too fast for real-time processor-in-the-loop: QEMU's UART "
            f"takes one byte per pass of its main loop (about 45 us), so the SLCAN link carries an EncoderAngle "
            f"line (20 bytes) in about 1 ms; periods under {PIL_REALTIME_MIN_PERIOD_S * 1e3:g} ms built a backlog "
            f"of late frames (docs/pil.md)")
    _check_envelopes(v)
    if ctl["gains"]:
        _check_gains_plant(ctl["gains"], plant)


def _check_secoc(bus: Mapping[str, Any], ctl: Mapping[str, Any]) -> None:
    """SecOC needs CAN FD (its 4 bytes do not fit in EncoderAngle's 8) and a good key file (checked by name)."""
    if not bus["secoc"]:
        return
    if not bus["fd"]:
        raise ConfigError("scenario key 'bus.secoc' (true) needs bus.fd = true: EncoderAngle's 7 bytes and "
                          "SecOC's 4 do not fit in a classical 8-byte frame")
    if not bus["secoc_key_file"]:
        raise ConfigError("scenario key 'bus.secoc_key_file' ('') must name the key file when bus.secoc = true")
    if ctl["firmware"].startswith("qemu"):
        raise ConfigError(f"scenario key 'controller.firmware' ({ctl['firmware']!r}) with bus.secoc = true: the "
                          f"target's SLCAN link carries classical 8-byte frames, not SecOC's secured FD frames")
    try:
        load_key(bus["secoc_key_file"])
    except BusConfigError as exc:
        raise ConfigError(str(exc)) from None


def _check_envelopes(v: dict[str, dict[str, Any]]) -> None:
    """The firmware's arm envelope inside its trip envelope, and a start the firmware will arm at."""
    c, p = v["controller"], v["plant"]
    for arm, trip in (("arm_phi_rad", "trip_phi_rad"), ("arm_x_m", "trip_x_m")):
        if not c[arm] < c[trip]:
            raise ConfigError(f"scenario key 'controller.{arm}' ({c[arm]!r}) must be less than "
                              f"controller.{trip} ({c[trip]!r}): the arm envelope lies inside the trip envelope")
    for start, arm in (("phi0", "arm_phi_rad"), ("x0", "arm_x_m")):
        if abs(p[start]) > c[arm]:
            raise ConfigError(f"scenario key 'plant.{start}' ({p[start]!r}) is outside the firmware's arm envelope "
                              f"controller.{arm} ({c[arm]!r}): the firmware would never arm")


def _check_gains_plant(path: str, plant: Mapping[str, Any]) -> None:
    """The gains file must be valid and designed for the scenario's plant."""
    try:
        doc = load_gains(path)
    except GainsError as exc:
        raise ConfigError(f"scenario key 'controller.gains': {exc}") from None  # exc names the file and field
    designed = doc["plant"]
    for name in ("m_p", "m_c", "l", "g", "b_cart", "b_pivot"):
        if name in designed and not math.isclose(designed[name], plant[name], rel_tol=1e-9, abs_tol=1e-12):
            raise ConfigError(
                f"scenario key 'controller.gains' ({path}) was designed for plant.{name} = {designed[name]!r}, "
                f"the scenario has plant.{name} = {plant[name]!r} (design gains for this plant: "
                f"cartpole-hil design --out FILE)")


def markdown() -> str:
    """docs/scenarios.md's table of keys: every key with its unit, range and default (from SCHEMA)."""
    lines = ["| key | unit | range | default | meaning |", "|---|---|---|---|---|"]
    for section, keys in SCHEMA.items():
        for key, spec in keys.items():
            rule = spec.rule or ("true or false" if spec.kind is bool else "any text")
            default = "(empty)" if spec.default == "" else _num(spec.default) if spec.kind is float else \
                str(spec.default).lower() if spec.kind is bool else str(spec.default)
            cells = (f"`{section}.{key}`", spec.unit, rule, f"`{default}`", spec.help)
            lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # python -m hil.rig.scenario --markdown: the key table of docs/scenarios.md
    print(markdown(), end="")
