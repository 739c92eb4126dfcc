"""CAN logs the tools of the field read (Vector BLF and ASC, ASAM MDF 4), written through python-can's writers.

Direction convention: the log is the view of one node, ``node`` (default ``"controller"``), as if taken at its
CAN adapter. With :class:`bus.channel.Channel` feeding it, that node's own frames (ForceCommand,
ControllerStatus) are Tx, stamped at their end of frame on the wire; frames it receives (EncoderAngle) are Rx,
stamped at their delivery time; frames the channel lost on the way to it do not appear; wire bit errors appear
as error frames.

Times: the log starts at ``origin``, fixed before the first frame (python-can's writers would otherwise start
it at the first frame: ASC makes times relative to it, BLF rounds it down to the millisecond and cannot store
a pre-1990 start at all). Lockstep runs pass ``origin=0.0``: both formats then read back (python-can's
readers, default options) as simulation time. Real-time runs pass the run's start as a Unix time: ASC stores
times relative to it to the microsecond (its ``Begin Triggerblock`` date holds the origin to the millisecond),
BLF stores absolute times to the nanosecond from a header start time held to the millisecond (the origin
rounded down; a start before 1990 is stored as 0, which is exact for origin 0.0). Frames before the origin
are refused.

Error frames: :class:`bus.channel.ErrorFrame` messages (python-can error frames that also carry the error code,
the bit position, the sender and the failed attempt's length) are written to BLF as CAN_ERROR_EXT objects with
those fields filled in (python-can's own writer leaves them 0): the CAN-Core error code (bit, form, stuff, ...)
and direction (TX for the logging node's own frame, RX for a frame it received, TX NAK for an ACK error) in
``ecc`` and ``flagsExt``, the bit position counted from SOF in ``position``, the attempt's time from SOF to the
end of the error frame in ``frameLengthInNs``, and the ID, DLC and data of the frame in error (of a CAN FD
frame its DLC code and first 8 bytes: CAN_ERROR_EXT holds no more). ASC has no such fields: an error frame is
the plain ``ErrorFrame`` line.

CAN FD frames (``is_fd``) are written as python-can writes them: BLF CAN_FD_MESSAGE objects, ASC ``CANFD``
lines (bit rate switch, ESI, DLC code and length), MF4 data frames with EDL, BRS and ESI set.

MF4 (ASAM MDF 4.10, python-can's MF4Writer over asammdf): frames in the standard bus-logging groups
(CAN_DataFrame, CAN_ErrorFrame, CAN_RemoteFrame), times in seconds from the header's start time, which is the
origin (python-can's writer would subtract its own wall-clock start instead: simulation times would come out
about -1.7e9 s). The header holds the start to the nanosecond and the frames' float64 offsets from it are
exact for origin 0.0, so python-can's MF4Reader and asammdf read simulation time back unchanged.
"""
from __future__ import annotations

import datetime
import math
import struct
from pathlib import Path

import can
import numpy as np
from can.io import blf as _blf
from can.io import mf4 as _mf4

from bus import pycan
from bus.channel import STATE_NAMES, BusStateChange
from bus.errors import BusError
from bus.timing import fd_dlc

SUFFIXES = (".blf", ".asc", ".mf4")


class CanLogWriter(can.Listener):
    """Write CAN traffic to ``path``; the format follows the suffix (``.blf``, ``.asc`` or ``.mf4``).

    Parameters
    ----------
    path
        Output file, ``*.blf``, ``*.asc`` or ``*.mf4``.
    node
        Node whose view the log is (see the module docstring).
    channel
        CAN channel number written for messages that carry none.
    origin
        Start of the log, s: 0.0 for simulation time, the run's start (Unix time) in real time.

    Raises
    ------
    BusError
        Unsupported suffix or a file that cannot be created.
    """

    def __init__(self, path: str | Path, *, node: str = "controller", channel: int = 1,
                 origin: float = 0.0) -> None:
        self.path = Path(path)
        self.node = node
        _check_origin(origin)
        suffix = self.path.suffix.lower()
        if suffix not in SUFFIXES:
            raise BusError(f"CAN log '{self.path}' must end in .blf, .asc or .mf4, got '{suffix or '(none)'}'")
        # BLF at zlib level 1: a fifth less writer time than the default level, files about 40% larger
        options = {"compression_level": 1} if suffix == ".blf" else {}
        writer_type = _BlfWriter if suffix == ".blf" else can.ASCWriter
        if suffix == ".mf4":
            pycan.enable_mf4()  # asammdf, only for an MF4 log (bus.pycan: python-can may be imported without it)
        try:
            self._writer = (_Mf4Writer if suffix == ".mf4" else writer_type)(self.path, channel=channel, **options)
        except OSError as exc:
            raise BusError(f"cannot create CAN log '{self.path}': {exc.strerror or exc}") from exc
        self._blf = suffix == ".blf"
        self.frames = 0
        self.state_changes = 0  # fault-confinement state changes written (not frames)
        self._closed = False
        self.origin = float(origin)
        self._started = False

    def set_origin(self, origin: float) -> None:
        """Set the log's start time (s), e.g. the epoch once a real-time run starts; before the first frame only.

        Raises
        ------
        BusError
            ``origin`` is not a finite time >= 0, or frames have been written already.
        """
        _check_origin(origin)
        if self._started:
            raise BusError(f"CAN log '{self.path}': origin set after the first frame was written")
        self.origin = float(origin)

    def _start(self) -> None:
        self._started = True
        if self._blf:
            _start_blf(self._writer, self.origin)
        elif isinstance(self._writer, _Mf4Writer):
            self._writer.set_start(self.origin)
        else:
            _start_asc(self._writer, self.origin)

    def write(self, msg: can.Message) -> None:
        """Append one message (its ``timestamp``, ``is_rx`` and ``channel`` are written as they are)."""
        CanLogWriter.write_many(self, [msg])  # this class's, not a subclass's (which may wrap write itself)

    def write_many(self, msgs: list[can.Message]) -> None:
        """Append messages in order (what :meth:`write` does for one), with the checks and the BLF writer's
        dispatch in one loop (the channel model hands its log a batch at a time)."""
        if self._closed:
            raise BusError(f"CAN log '{self.path}' is already closed")
        if not self._started:
            self._start()
        origin, writer, blf = self.origin, self._writer, self._blf
        frames: list[can.Message] = []  # BLF data frames in a row, packed together (_BlfWriter.add_can_messages)
        try:
            for msg in msgs:
                if msg.timestamp < origin:
                    raise BusError(f"CAN log '{self.path}': frame at t={msg.timestamp!r} s is before the log's "
                                   f"origin {origin!r} s")
                channel = msg.channel
                if channel is not None and not isinstance(channel, int):
                    # a bus's channel name ("vcan0", a virtual channel): the log numbers its one channel
                    # itself, and python-can's writers would parse the name for every frame
                    msg.channel = None
                if blf and not msg.is_error_frame and not isinstance(msg, BusStateChange):
                    frames.append(msg)
                    continue
                if frames:
                    writer.add_can_messages(frames)
                    self.frames += len(frames)
                    frames = []
                if isinstance(msg, BusStateChange):
                    self._state_change(msg)
                    continue
                writer.on_message_received(msg)
                self.frames += 1
        finally:  # the frames before a refused one are written, as write() would have
            if frames:
                writer.add_can_messages(frames)
                self.frames += len(frames)

    def _state_change(self, msg: BusStateChange) -> None:
        """A node's fault-confinement state in the log: BLF CAN_DRIVER_ERROR (TEC, REC and the state as the error
        code: 0 error active, 1 error passive, 2 bus-off), an ASC comment line; MF4 has no such record."""
        if self._blf:
            self._writer.add_driver_error(msg)
        elif isinstance(self._writer, can.ASCWriter):
            self._writer.log_event(f"CAN node {msg.node}: {msg.state} (TEC {msg.tec}, REC {msg.rec})", msg.timestamp)
        self.state_changes += 1

    def on_message_received(self, msg: can.Message) -> None:
        """python-can listener hook: same as :meth:`write`."""
        self.write(msg)

    def stop(self) -> None:
        """Flush and close the file; safe to call more than once (e.g. on Ctrl-C paths)."""
        if not self._closed:
            if not self._started:  # an empty log still gets its trigger block / start time
                self._start()
            self._closed = True
            self._writer.stop()

    close = stop

    def __enter__(self) -> "CanLogWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


#: BLF object type CAN_ERROR_EXT and its body: channel, length, flags, ecc, position, dlc, reserved, frame length
#: in ns, id, extended flags, reserved, data (Vector's VBLCANErrorFrameExt).
BLF_CAN_ERROR_EXT = 73
#: BLF object type CAN_DRIVER_ERROR and its body: channel, TX error counter, RX error counter, error code.
BLF_CAN_DRIVER_ERROR = 31
_CAN_DRIVER_ERROR = struct.Struct("<HBBL")
_CAN_ERROR_EXT = struct.Struct("<HHLBBBxLLH2x8s")
_ERROR_EXT_VALID = 0x2 | 0x4 | 0x8  # CAN-Core error code, error position and frame length are valid
#: Error codes as the CAN-Core numbers them (bus.channel's codes; its ACK error is "other" with direction TX NAK).
_CORE_CODE = {0: 0, 1: 1, 2: 2, 3: 3, 4: 4, 5: 5, 7: 3}
_RX_NAK, _TX_NAK, _RX, _TX = range(4)


def error_ext_fields(msg: can.Message) -> tuple[int, int, int, int]:
    """``(ecc, position, frame length in ns, flagsExt)`` of a BLF CAN_ERROR_EXT for an error frame that carries
    ``error_code``, ``error_position``, ``attempt_bits`` and ``bitrate`` (a :class:`bus.channel.ErrorFrame`; a
    CAN FD one also carries its duration, ``attempt_s``)."""
    code = _CORE_CODE.get(msg.error_code, 3)
    direction = _RX if msg.is_rx else (_TX_NAK if msg.error_code == 7 else _TX)
    ecc = code | direction << 6
    ext = (0x20 if msg.is_rx else 0) | code << 6 | direction << 12
    attempt_s = getattr(msg, "attempt_s", None)
    length_ns = min(round(msg.attempt_bits * 1e9 / msg.bitrate if attempt_s is None else attempt_s * 1e9),
                    0xFFFFFFFF)
    return ecc, min(msg.error_position, 255), length_ns, ext


# python-can's BLF layout of a CAN_MESSAGE object (object header, V1 time header, frame), packed at once
_BLF_CAN_MESSAGE = struct.Struct("<" + "".join(s.format.lstrip("<") for s in (
    _blf.OBJ_HEADER_BASE_STRUCT, _blf.OBJ_HEADER_V1_STRUCT, _blf.CAN_MSG_STRUCT)))
_BLF_OBJ_HEADER_SIZE = _blf.OBJ_HEADER_BASE_STRUCT.size + _blf.OBJ_HEADER_V1_STRUCT.size
# ... and of a CAN_FD_MESSAGE object (84 bytes of frame: no padding)
_BLF_CAN_FD_MESSAGE = struct.Struct("<" + "".join(s.format.lstrip("<") for s in (
    _blf.OBJ_HEADER_BASE_STRUCT, _blf.OBJ_HEADER_V1_STRUCT, _blf.CAN_FD_MSG_STRUCT)))
assert _blf.CAN_FD_MSG_STRUCT.size % 4 == 0
_BLF_CAN_MESSAGE_TYPE, _BLF_TIME_ONE_NANS = _blf.CAN_MESSAGE, _blf.TIME_ONE_NANS
_BLF_CAN_FD_MESSAGE_TYPE, _BLF_EDL, _BLF_BRS, _BLF_ESI = _blf.CAN_FD_MESSAGE, _blf.EDL, _blf.BRS, _blf.ESI
_BLF_FD_DLC = tuple(can.util.len2dlc(n) for n in range(65))  # python-can's DLC code of each FD length
_BLF_CAN_MSG_EXT, _BLF_REMOTE_FLAG, _BLF_DIR = _blf.CAN_MSG_EXT, _blf.REMOTE_FLAG, _blf.DIR


class _BlfWriter(can.BLFWriter):
    """python-can's BLF writer, with the error detail of :class:`bus.channel.ErrorFrame` in CAN_ERROR_EXT.

    Uses private members of python-can's writer (python-can 4.6): ``_add_object`` to append an error object, and
    ``_buffer``, ``_buffer_size``, ``_flush`` to append a data frame in one pack.
    """

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            if getattr(msg, "error_code", None) is None:
                super().on_message_received(msg)
                return
        elif (msg.channel is None or type(msg.channel) is int) and msg.timestamp is not None:
            self._add_can_message(msg)
            return
        else:
            super().on_message_received(msg)
            return
        ecc, position, length_ns, ext = error_ext_fields(msg)
        channel = self.channel if msg.channel is None else msg.channel + 1
        arb_id = msg.arbitration_id | (0x80000000 if msg.is_extended_id else 0)
        dlc = fd_dlc(msg.dlc) if msg.is_fd else msg.dlc & 0xF  # an FD frame's DLC code; its first 8 bytes
        body = _CAN_ERROR_EXT.pack(channel, 0, _ERROR_EXT_VALID, ecc, position, dlc, length_ns, arb_id,
                                   ext, bytes(msg.data[:8]))
        self._add_object(BLF_CAN_ERROR_EXT, body, msg.timestamp)

    def add_driver_error(self, msg: BusStateChange) -> None:
        """A fault-confinement state change as a CAN_DRIVER_ERROR object (channel, TX errors, RX errors, error
        code; counters above 255 at bus-off are written as 255)."""
        code = STATE_NAMES.index(msg.state)
        body = _CAN_DRIVER_ERROR.pack(self.channel, min(msg.tec, 255), min(msg.rec, 255), code)
        self._add_object(BLF_CAN_DRIVER_ERROR, body, msg.timestamp)

    def add_can_messages(self, msgs: list[can.Message]) -> None:
        """:meth:`_add_can_message` for each of ``msgs`` (classical or FD data frames, classical remote frames,
        channel ``None`` or an int), in order, with the writer's members read once: the same objects, containers
        and header."""
        start = self.start_timestamp
        if start is None:
            start = self.start_timestamp = int(msgs[0].timestamp * 1000) / 1000
        pack, size, limit, own = _BLF_CAN_MESSAGE.pack, _BLF_CAN_MESSAGE.size, self.max_container_size, self.channel
        pack_fd, size_fd = _BLF_CAN_FD_MESSAGE.pack, _BLF_CAN_FD_MESSAGE.size
        for msg in msgs:
            ns = int((msg.timestamp - start) * 1e9)
            flags = _BLF_REMOTE_FLAG if msg.is_remote_frame else 0
            if not msg.is_rx:
                flags |= _BLF_DIR
            channel = own if msg.channel is None else msg.channel + 1
            arb_id = msg.arbitration_id | (_BLF_CAN_MSG_EXT if msg.is_extended_id else 0)
            data = bytes(msg.data)
            if msg.is_fd:
                fd_flags = _BLF_EDL | (_BLF_BRS if msg.bitrate_switch else 0) | (
                    _BLF_ESI if msg.error_state_indicator else 0)
                self._buffer.append(pack_fd(  # _flush() replaces the buffer list: looked up each time
                    b"LOBJ", _BLF_OBJ_HEADER_SIZE, 1, size_fd, _BLF_CAN_FD_MESSAGE_TYPE, _BLF_TIME_ONE_NANS, 0, 0,
                    ns if ns > 0 else 0, channel, flags, _BLF_FD_DLC[msg.dlc], arb_id, 0, 0, fd_flags, len(data), data))
                self._buffer_size += size_fd
            else:
                self._buffer.append(pack(
                    b"LOBJ", _BLF_OBJ_HEADER_SIZE, 1, size, _BLF_CAN_MESSAGE_TYPE, _BLF_TIME_ONE_NANS, 0, 0,
                    ns if ns > 0 else 0, channel, flags, msg.dlc, arb_id, data))
                self._buffer_size += size
            if self._buffer_size >= limit:
                self._flush()
        self.stop_timestamp = msgs[-1].timestamp
        self.object_count += len(msgs)

    def _add_can_message(self, msg: can.Message) -> None:
        """A data or remote frame as python-can's ``on_message_received`` and ``_add_object`` write it (object
        header, its V1 time header and the frame: CAN_MESSAGE, 48 bytes, or CAN_FD_MESSAGE, 116 bytes; no
        padding): the batch of one of :meth:`add_can_messages`."""
        self.add_can_messages([msg])


def _check_origin(origin: object) -> None:
    if isinstance(origin, bool) or not isinstance(origin, (int, float)) or not (
            math.isfinite(origin) and origin >= 0):
        raise BusError(f"CAN log origin must be a finite time >= 0 s, got {origin!r}")


#: BLF headers hold a SYSTEMTIME; python-can stores earlier start times as all zeros (read back as 0).
_BLF_FIRST_START = 631152000.0  # 1990-01-01 UTC


def _start_blf(writer: can.BLFWriter, origin: float) -> None:
    """Fix the BLF start time (python-can 4.6 takes it from the first object when it is still ``None``)."""
    # The header keeps milliseconds: start on the origin's millisecond so that start + offset is exact.
    writer.start_timestamp = int(origin * 1000) / 1000 if origin >= _BLF_FIRST_START else 0.0


def _start_asc(writer: can.ASCWriter, origin: float) -> None:
    """Write the ASC trigger block header at ``origin`` (python-can 4.6 writes it at the first event)."""
    writer.started = writer.last_timestamp = origin
    date = writer._format_header_datetime(datetime.datetime.fromtimestamp(origin))
    writer.file.write(f"Begin Triggerblock {date}\n")
    writer.header_written = True
    writer.log_event("Start of measurement", origin)


class _Mf4Writer(can.MF4Writer):
    """python-can's MF4 writer, with times from the log's origin and the frames appended in one block per group.

    asammdf appends a record in about 75 us, four times the rig's whole cost per frame: the frames wait in a list
    and are appended as three arrays (data, error and remote frames) when the log is closed. Uses two private
    members of python-can's writer (python-can 4.6): ``_mdf`` (the asammdf MDF4 object) and ``_start_time``.
    """

    def __init__(self, file: str | Path, *, channel: int = 1, **options: object) -> None:
        super().__init__(file, **options)
        self.channel = channel
        self._pending: list[can.Message] = []

    def set_start(self, origin: float) -> None:
        """Make ``origin`` (s, Unix time) the header's start time and the zero of the frames' times."""
        self._start_time = self.last_timestamp = origin
        seconds = math.floor(origin)
        start = datetime.datetime.fromtimestamp(seconds, datetime.timezone.utc)
        self._mdf.header.start_time = start + datetime.timedelta(microseconds=round((origin - seconds) * 1e6))

    def on_message_received(self, msg: can.Message) -> None:
        self._pending.append(msg)

    def stop(self) -> None:
        pending, self._pending = self._pending, []
        groups: tuple[list[can.Message], ...] = ([], [], [])  # data, error, remote: the writer's group order
        for msg in pending:
            groups[2 if msg.is_remote_frame else 1 if msg.is_error_frame else 0].append(msg)
        for index, (msgs, dtype, name) in enumerate(zip(groups, (_mf4.STD_DTYPE, _mf4.ERR_DTYPE, _mf4.RTR_DTYPE),
                                                        ("CAN_DataFrame", "CAN_ErrorFrame", "CAN_RemoteFrame"))):
            if msgs:
                self._mdf.extend(index, [(self._times(msgs), None), (self._records(msgs, dtype, name), None)])
        super().stop()

    def _times(self, msgs: list[can.Message]) -> np.ndarray:
        return np.array([m.timestamp for m in msgs], dtype="<f8") - self._start_time

    def _records(self, msgs: list[can.Message], dtype: np.dtype, name: str) -> np.ndarray:
        """The group's records, field for field as python-can's writer fills them for one frame."""
        rec = np.zeros(len(msgs), dtype=dtype)
        f = name + "."
        rec[f + "BusChannel"] = [self.channel if m.channel is None else can.util.channel2int(m.channel)
                                 for m in msgs]
        rec[f + "ID"] = [m.arbitration_id for m in msgs]
        rec[f + "IDE"] = [int(m.is_extended_id) for m in msgs]
        rec[f + "Dir"] = [0 if m.is_rx else 1 for m in msgs]
        rec[f + "DLC"] = [can.util.len2dlc(m.dlc) if m.is_fd else m.dlc for m in msgs]
        if name == "CAN_RemoteFrame":
            return rec
        rec[f + "DataLength"] = [len(m.data) for m in msgs]
        data = rec[f + "DataBytes"]
        for i, m in enumerate(msgs):
            data[i, :len(m.data)] = np.frombuffer(bytes(m.data), dtype=np.uint8)
        rec[f + "EDL"] = [int(m.is_fd) for m in msgs]
        rec[f + "BRS"] = [int(m.is_fd and m.bitrate_switch) for m in msgs]
        rec[f + "ESI"] = [int(m.is_fd and m.error_state_indicator) for m in msgs]
        return rec
