"""The effective DBC: the codec's configured scales written into a DBC that decodes a run's frames exactly."""
from __future__ import annotations

import math
import random
from pathlib import Path

import cantools
import pytest

from bus.codec import (
    CodecConfig,
    EncoderRx,
    EncoderTx,
    ForceRx,
    ForceTx,
    FrameLayout,
    StatusTx,
    effective_database,
    usable,
    write_effective_dbc,
)
from bus.dbc import default_dbc_path, load_database
from bus.errors import BusError

CFG = CodecConfig(encoder_cpr=1024, cart_lsb_m=1e-3, force_lsb_n=0.05)


def test_written_dbc_decodes_codec_frames_at_non_default_scales(tmp_path: Path) -> None:
    path = write_effective_dbc(CFG, tmp_path / "cartpole.dbc")
    db = load_database(path)  # still a complete rig DBC (messages, signals, E2E data IDs)
    shipped = load_database()
    layout = FrameLayout.load(CFG)
    etx, erx, ftx, frx = EncoderTx(layout), EncoderRx(layout), ForceTx(layout), ForceRx(layout)
    enc, force = db.get_message_by_name("EncoderAngle"), db.get_message_by_name("ForceCommand")
    phi_sig, x_sig = layout.encoder.signals["PhiAngle"], layout.encoder.signals["CartPosition"]
    f_sig = layout.force.signals["Force"]
    rng = random.Random(4)
    wrong = 0
    for k in range(400):
        # across the whole range and 10 % beyond it, so saturated frames are included
        phi = rng.uniform(1.1 * phi_sig.minimum, 1.1 * phi_sig.maximum)
        x = rng.uniform(1.1 * x_sig.minimum, 1.1 * x_sig.maximum)
        f = rng.uniform(1.1 * f_sig.minimum, 1.1 * f_sig.maximum)
        data = etx.pack(phi, x, k % 2 == 0)
        assert usable(erx.unpack(data))
        got = enc.decode(data)
        assert got["PhiAngle"] == pytest.approx(erx.phi, rel=1e-12, abs=1e-12)
        assert got["CartPosition"] == pytest.approx(erx.x, rel=1e-12, abs=1e-12)
        assert got["EndStop"] == erx.end_stop
        fdata = ftx.pack(f, 0)
        assert usable(frx.unpack(fdata))
        assert force.decode(fdata, decode_choices=False)["Force"] == pytest.approx(frx.force, rel=1e-12, abs=1e-12)
        wrong += shipped.get_message_by_name("EncoderAngle").decode(data)["PhiAngle"] != pytest.approx(erx.phi)
    assert wrong > 390  # the shipped DBC (4096 cpr) decodes these frames wrongly: the reason for this file
    assert etx.saturations > 0 and ftx.saturations > 0
    # the limits are the codec's: its raw-count range at its scale
    assert db.get_message_by_name("EncoderAngle").get_signal_by_name("PhiAngle").maximum == pytest.approx(
        phi_sig.maximum, rel=1e-12)
    assert phi_sig.scale == pytest.approx(2 * math.pi / 1024, rel=1e-15)


def test_effective_database_at_default_scales_is_the_shipped_dbc() -> None:
    eff, shipped = effective_database(CodecConfig()), load_database()
    for msg in shipped.messages:
        other = eff.get_message_by_name(msg.name)
        assert (other.frame_id, other.length) == (msg.frame_id, msg.length)
        for sig in msg.signals:
            o = other.get_signal_by_name(sig.name)
            assert (o.start, o.length, o.is_signed) == (sig.start, sig.length, sig.is_signed)
            assert o.scale == pytest.approx(sig.scale, rel=1e-12)
            assert o.maximum == pytest.approx(sig.maximum, rel=1e-9)
    data = StatusTx(FrameLayout.load()).pack(2, 3, 4, 5, 6)
    assert eff.decode_message(0x200, data, decode_choices=False) == shipped.decode_message(
        0x200, data, decode_choices=False)


def test_effective_database_is_a_fresh_copy() -> None:
    a = effective_database(CFG)
    a.get_message_by_name("ForceCommand").get_signal_by_name("Force").scale = 1.0
    b = effective_database(CFG)
    assert b.get_message_by_name("ForceCommand").get_signal_by_name("Force").scale == pytest.approx(0.05)
    assert isinstance(b, cantools.database.can.Database)


def test_written_dbc_is_byte_for_byte_what_cantools_dumps_and_follows_the_source_file(tmp_path: Path) -> None:
    """The text cache (keyed on the config and the source DBC's bytes) writes what cantools.database.dump_file
    writes for a fresh effective database, for random configs, repeated ones and an edited source DBC."""
    rng = random.Random(17)
    configs = [CodecConfig(encoder_cpr=rng.choice([256, 1024, 4096, 12345]), cart_lsb_m=rng.choice([1e-4, 1e-3, 3e-5]),
                           force_lsb_n=rng.choice([0.01, 0.05, 0.2])) for _ in range(6)]
    for k, cfg in enumerate(configs + configs):  # the second round comes from the cache
        fresh = tmp_path / f"fresh{k}.dbc"
        cantools.database.dump_file(effective_database(cfg), str(fresh), database_format="dbc")
        assert write_effective_dbc(cfg, tmp_path / f"cached{k}.dbc").read_bytes() == fresh.read_bytes()
    source = tmp_path / "source.dbc"
    shipped = default_dbc_path().read_text(encoding="cp1252")
    source.write_text(shipped, encoding="cp1252", newline="")
    cfg = CodecConfig(dbc_path=str(source))
    first = write_effective_dbc(cfg, tmp_path / "a.dbc").read_bytes()
    source.write_text(shipped.replace('"Pendulum', '"The pendulum'), encoding="cp1252", newline="")  # a comment
    second = write_effective_dbc(cfg, tmp_path / "b.dbc").read_bytes()
    cantools.database.dump_file(effective_database(cfg), str(tmp_path / "c.dbc"), database_format="dbc")
    assert second == (tmp_path / "c.dbc").read_bytes() and second != first
    with pytest.raises(BusError, match="DBC file not found"):
        write_effective_dbc(CodecConfig(dbc_path=str(tmp_path / "missing.dbc")), tmp_path / "d.dbc")
