"""An attacker on the rig's CAN bus, for the attack tests: forged ForceCommand payloads of each kind, and a
third node on the channel model (lockstep) that sends them. The attacker knows everything the DBC says (IDs,
layout, E2E data IDs, SecOC data IDs) and sees every frame on the bus; it does not know the SecOC key."""
from __future__ import annotations

import os
import random
from typing import Callable

from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_protect

from bus.channel import Channel, LockstepLink, data_frame
from bus.codec import FrameLayout
from bus.secoc import SecOCKey, SecOCTx

LAYOUT = FrameLayout.load()
FORCE_ID = LAYOUT.force_id
FORCE_DATA_ID = LAYOUT.force.data_id
ATTACK_FORCE_N = 100.0


def forged_force(genuine: bytes, force: float = ATTACK_FORCE_N) -> bytes:
    """ForceCommand with the counter after the genuine frame's, Mode RUN, ``force`` N and a valid E2E Profile 1
    CRC (autosar-e2e, the data ID from the DBC): what E2E alone accepts as the next frame."""
    raw = round(force / LAYOUT.force.signals["Force"].scale) & 0xFFFF
    pdu = bytearray([0, 0, raw & 0xFF, raw >> 8])
    pdu[1] = (genuine[1] + 1) % 15  # alive counter in the low nibble, Mode RUN (0) in the high one
    e2e_p01_protect(pdu, FORCE_DATA_ID, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
    return bytes(pdu)


Forge = Callable[[float, bytes], list]  # (t, the genuine ForceCommand frame as sent) -> payloads to send


def plain_forgery(genuine: bytes) -> bytes:
    """The issue's attack: a classical-length forged ForceCommand."""
    return forged_force(genuine)


def random_mac_forgery(rng: random.Random) -> Callable[[bytes], bytes]:
    """An FD frame of the secured length: the forged PDU, the genuine FV_trunc + 1, a random MAC."""
    def forge(genuine: bytes) -> bytes:
        return forged_force(genuine) + bytes([(genuine[4] + 1) & 0xFF]) + rng.randbytes(3) + bytes(len(genuine) - 8)
    return forge


def other_key_forgery(start_fv: int = 0) -> Callable[[bytes], bytes]:
    """A correctly formed secured PDU with the next FV, MACed under a key of the attacker's own."""
    tx = SecOCTx(SecOCKey(os.urandom(16)), 0x5102, 4)

    def forge(genuine: bytes) -> bytes:
        tx.fv = genuine[4]  # FV_trunc of the genuine frame: the next FV's low byte follows it
        return tx.protect(forged_force(genuine))
    return forge


def bit_flip_forgery(rng: random.Random) -> Callable[[bytes], bytes]:
    """The genuine frame sent again with one bit flipped."""
    def forge(genuine: bytes) -> bytes:
        bad = bytearray(genuine)
        bit = rng.randrange(8 * len(bad))
        bad[bit // 8] ^= 1 << (bit % 8)
        return bytes(bad)
    return forge


def replay(frames: list[bytes]) -> Callable[[bytes], bytes]:
    """An earlier run's ForceCommand frames, one per genuine frame, from its CAN log."""
    it = iter(frames)

    def forge(genuine: bytes) -> bytes:
        return next(it, frames[-1])
    return forge


class AttackChannel(Channel):
    """The channel model with a third node, ``attacker``: at each genuine ForceCommand inside the attack window
    it sends its payload right after it (same instant: the same ID, so the genuine one wins arbitration and the
    forged one follows on the wire). ``copies`` forged frames per genuine one; ``jam``: the genuine frames are
    destroyed on the wire as well (they reach no receiver), so the plant hears the attacker only."""

    def __init__(self, config, forge: Callable[[bytes], bytes], t_from: float, t_to: float, *, copies: int = 1,
                 jam: bool = False, **kw) -> None:
        super().__init__(config, nodes=("plant", "controller", "attacker"), **kw)
        self.forge, self.t_from, self.t_to, self.copies, self.jam = forge, t_from, t_to, copies, jam
        self.forged = 0

    def submit(self, t: float, msg, sender: str) -> None:
        genuine = bytes(msg.data)
        super().submit(t, msg, sender)
        if sender == "controller" and msg.arbitration_id == FORCE_ID and self.t_from <= t < self.t_to:
            if self.jam:
                for _, f in self._node["controller"].heap:
                    if f.msg is msg:
                        f.dropped = True
            for _ in range(self.copies):
                super().submit(t, data_frame(FORCE_ID, self.forge(genuine), t), "attacker")
                self.forged += 1


def attack_link(forge: Callable[[bytes], bytes], t_from: float, t_to: float, **options) -> type:
    """A LockstepLink class whose channel has the attacker on it (for monkeypatching the master's link)."""

    class AttackLink(LockstepLink):
        last: "AttackLink | None" = None

        def __init__(self, config=None, **kw) -> None:
            super().__init__(config, **kw)
            self.channel = AttackChannel(config, forge, t_from, t_to, log=self.channel.log, **options)
            AttackLink.last = self

        def advance(self, t: float):
            """The rig's frames hop over its two python-can buses as in LockstepLink; the attacker has no bus
            there (a third virtual bus would hand every frame to both others): its frames arrive as the channel
            delivers them, and what it hears is not the rig's."""
            out = []
            for d in self.channel.pop_due(t):
                if d.receiver == "attacker":
                    continue
                if d.sender != "attacker":
                    self._buses[d.sender].send(d.msg)
                    d.msg = self._buses[d.receiver].recv(0)
                out.append(d)
            return out

    return AttackLink


def udp_attack(port: int, kind: str, t_from: float, t_to: float, *, group: str, replay_log: str = "",
               wait_s: float = 60.0) -> int:
    """The attacker as a process of its own on the rig's udp_multicast group: it waits for the controller's
    first ForceCommand (time 0 of the attack), then answers every genuine ForceCommand between ``t_from`` and
    ``t_to`` with its own; returns how many it sent."""
    import time

    import can

    rng = random.Random(kind)
    frames = []
    if kind == "replay":
        with can.BLFReader(replay_log) as reader:
            frames = [bytes(f.data) for f in reader if f.arbitration_id == FORCE_ID and not f.is_rx]
    forge = {"forged": plain_forgery, "random_mac": random_mac_forgery(rng), "other_key": other_key_forgery(),
             "bit_flip": bit_flip_forgery(rng), "replay": replay(frames[3000:] or [b""])}[kind]
    sent = 0
    with can.Bus(interface="udp_multicast", channel=group, port=port, fd=True) as bus:
        t0 = None
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            msg = bus.recv(0.1)
            if msg is None or msg.arbitration_id != FORCE_ID:
                continue
            now = time.monotonic()
            if t0 is None:
                t0, deadline = now, now + t_to + 0.5
            if t_from <= now - t0 < t_to:
                data = forge(bytes(msg.data))
                bus.send(can.Message(arbitration_id=FORCE_ID, data=data, is_extended_id=False,
                                     is_fd=len(data) > 8 or msg.is_fd, bitrate_switch=msg.is_fd))
                sent += 1
    return sent


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description="an attacker on the rig's udp_multicast bus (tests only)")
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--group", default="239.74.163.2")
    parser.add_argument("--kind", default="forged")
    parser.add_argument("--from", dest="t_from", type=float, default=3.0)
    parser.add_argument("--to", dest="t_to", type=float, default=7.0)
    parser.add_argument("--replay-log", default="")
    args = parser.parse_args()
    print(udp_attack(args.port, args.kind, args.t_from, args.t_to, group=args.group, replay_log=args.replay_log))
