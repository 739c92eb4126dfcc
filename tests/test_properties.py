"""Property-based checks (hypothesis): no input makes the rig fail with anything but its own error.

- any TOML document, any bytes as a scenario file and any ``--set`` string give a valid scenario or a
  ConfigError, never another exception;
- any 0..8-byte payload with any CAN ID through the receive side (the codec's checks, the firmware's and the
  I/O board's handling) is either decoded into finite values or counted and rejected, never an exception.
"""
from __future__ import annotations

import datetime
import math

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus.codec import MODE_RUN, EncoderTx, ForceTx, FrameLayout
from hil.errors import ConfigError
from hil.rig.scenario import SCHEMA, Scenario, load_scenario
from hil.rig.wiring import codec_config, make_firmware, make_ioboard

SECTIONS = list(SCHEMA)
DOTTED = [f"{s}.{k}" for s, keys in SCHEMA.items() for k in keys]

scalars = st.one_of(
    st.booleans(),
    st.integers(),
    st.integers(min_value=-(2 ** 70), max_value=2 ** 70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-1e4, max_value=1e4),
    st.text(max_size=30),
    st.sampled_from(["lqr", "ts", "eso", "white", "realtime", "blf", "none", "virtual", "", "x" * 300]),
    st.dates(), st.datetimes(), st.times(),
)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                      st.dictionaries(st.text(max_size=8), inner, max_size=3)),
                      max_leaves=8)
section_names = st.one_of(st.sampled_from(SECTIONS), st.text(min_size=1, max_size=10))


@st.composite
def documents(draw):
    doc = {}
    for section in draw(st.lists(section_names, max_size=5, unique=True)):
        keys = list(SCHEMA.get(section, {})) or ["x"]
        table = draw(st.dictionaries(st.one_of(st.sampled_from(keys), st.text(min_size=1, max_size=8)), values,
                                     max_size=6))
        doc[section] = table if draw(st.integers(0, 9)) else draw(values)  # now and then not a table at all
    return doc


def _valid_or_config_error(load) -> None:
    try:
        sc = load()
    except ConfigError as exc:
        text = str(exc)
        assert text and "\n" not in text.strip() or "invalid TOML" in text
        assert len(text) < 2000
        return
    assert isinstance(sc, Scenario)
    for dotted in DOTTED:
        v = sc[dotted]
        assert isinstance(v, SCHEMA[dotted.split(".")[0]][dotted.split(".")[1]].kind)
        if isinstance(v, float):
            assert math.isfinite(v)


PROPERTY = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                            HealthCheck.function_scoped_fixture])


@PROPERTY
@given(doc=documents())
def test_any_toml_document_is_a_scenario_or_a_config_error(tmp_path, doc):
    try:
        text = tomli_w.dumps(doc)
    except (TypeError, ValueError):  # not every mapping is a TOML document (e.g. a non-table at the top)
        return
    f = tmp_path / "s.toml"
    f.write_text(text, encoding="utf-8")
    _valid_or_config_error(lambda: load_scenario(f))


@PROPERTY
@given(content=st.one_of(st.binary(max_size=200),
                         st.text(alphabet=st.sampled_from("[]{}=.,\"'\n #abcrunplat_s0123456789e+-"), max_size=200)))
def test_any_bytes_as_a_scenario_file_are_a_scenario_or_a_config_error(tmp_path, content):
    f = tmp_path / "s.toml"
    f.write_bytes(content if isinstance(content, bytes) else content.encode())
    _valid_or_config_error(lambda: load_scenario(f))


@PROPERTY
@given(items=st.lists(st.one_of(
    st.builds(lambda k, v: f"{k}={v}", st.sampled_from(DOTTED), st.one_of(
        st.text(max_size=40), st.floats().map(repr), st.integers().map(str),
        st.sampled_from(["1e308", "-1e308", "nan", "inf", "[[[[", "{a=1}", "1979-05-27", "true", "0x10", "1_000",
                         "1\nrun.seed=2", "'\\u0000'", "\"a\\u0000b\""]))),
    st.text(max_size=40)), max_size=5))
def test_any_set_strings_are_a_scenario_or_a_config_error(items):
    _valid_or_config_error(lambda: load_scenario(None, items))


@pytest.fixture(scope="module")
def receive_side():
    sc = load_scenario()
    layout = FrameLayout.load(codec_config(sc))
    return sc, layout, make_firmware(sc, lambda: 0.0), make_ioboard(sc), EncoderTx(layout), ForceTx(layout)


@st.composite
def frames(draw, layout, enc_tx, force_tx):
    """A random payload, or a valid frame with a few bits flipped, or a valid frame; with any or a known ID."""
    ids = st.one_of(st.integers(0, 0x7FF), st.integers(0, 0x1FFFFFFF),
                    st.sampled_from([layout.encoder_id, layout.force_id]))
    can_id = draw(ids)
    kind = draw(st.integers(0, 2))
    if kind == 0:
        return can_id, draw(st.binary(min_size=0, max_size=8))
    value = st.floats(allow_nan=True, allow_infinity=True)
    if can_id == layout.encoder_id or draw(st.booleans()):
        data = bytearray(enc_tx.pack(draw(value), draw(value), draw(st.booleans())))
    else:
        data = bytearray(force_tx.pack(draw(value), MODE_RUN))
    if kind == 1:
        for bit in draw(st.lists(st.integers(0, 8 * len(data) - 1), min_size=1, max_size=3)):
            data[bit // 8] ^= 1 << (bit % 8)
    return can_id, bytes(data)


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_any_payload_with_any_id_is_decoded_or_counted_and_rejected(receive_side, data):
    sc, layout, fw, io, enc_tx, force_tx = receive_side
    can_id, payload = data.draw(frames(layout, enc_tx, force_tx))
    # the encoder side: the firmware's receive interrupt (other IDs ignored, as the rig delivers every frame)
    ok, rejected = fw.frames_ok, fw.frames_rejected
    fw.receive(can_id, payload, 0.0)
    if can_id == layout.encoder_id:
        assert (fw.frames_ok - ok) + (fw.frames_rejected - rejected) == 1
        if fw.frames_ok > ok:
            assert math.isfinite(fw.phi_meas) and math.isfinite(fw.x_meas)
    else:
        assert (fw.frames_ok, fw.frames_rejected) == (ok, rejected)
    # the plant side: the I/O board takes the ForceCommand ID
    if can_id == layout.force_id:
        acc, rej = io.frames_accepted, io.frames_rejected
        io.on_force_frame(payload, 0.0)
        assert (io.frames_accepted - acc) + (io.frames_rejected - rej) == 1
        assert math.isfinite(io.u_applied) and abs(io.u_applied) <= sc["actuator.u_max"]


def test_the_properties_reach_both_outcomes(tmp_path):
    """The strategies above produce accepted inputs too, not only refusals (else the properties say little)."""
    f = tmp_path / "s.toml"
    f.write_text(tomli_w.dumps({"run": {"duration_s": 1.5, "seed": 2 ** 63}, "plant": {"x0": 0.1},
                                "controller": {"law": "lqr"}}))
    assert load_scenario(f)["run.seed"] == 2 ** 63
    assert load_scenario(None, ["plant.m_p=0.3", "run.mode=realtime"])["plant.m_p"] == 0.3
    assert datetime  # dates and times are in the value strategy: TOML has them, no key takes them
