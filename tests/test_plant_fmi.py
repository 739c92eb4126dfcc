"""FMI 2.0 conformance of the FMU's C functions, through the raw harness of conftest.py."""
from __future__ import annotations

import ctypes

from conftest import CS, ME, RawFmu


def test_set_fmu_state_refuses_a_state_of_the_other_interface(raw_fmu: RawFmu) -> None:
    dll = raw_fmu.dll
    cs, me = raw_fmu.instantiate(CS, b"cs"), raw_fmu.instantiate(ME, b"me")
    raw_fmu.initialize(cs, phi0=0.3)
    raw_fmu.initialize(me, phi0=0.1)
    assert dll.fmi2DoStep(cs, 0.0, 1e-2, 0) == 0
    cs_state, me_state = ctypes.c_void_p(), ctypes.c_void_p()
    assert dll.fmi2GetFMUstate(cs, ctypes.byref(cs_state)) == 0
    assert dll.fmi2GetFMUstate(me, ctypes.byref(me_state)) == 0
    y = raw_fmu.get_real(cs, ["x", "x_dot", "phi", "phi_dot"])

    assert dll.fmi2SetFMUstate(cs, me_state) == 3
    assert "fmi2SetFMUstate: a Model Exchange state cannot be set on a Co-Simulation instance" in raw_fmu.messages[-1]
    assert dll.fmi2SetFMUstate(me, cs_state) == 3
    assert "a Co-Simulation state cannot be set on a Model Exchange instance" in raw_fmu.messages[-1]
    # a refused state changes nothing: both instances go on where they were
    assert raw_fmu.get_real(cs, ["x", "x_dot", "phi", "phi_dot"]) == y
    assert dll.fmi2DoStep(cs, 1e-2, 1e-2, 0) == 0
    assert dll.fmi2EnterContinuousTimeMode(me) == 0

    # the same through serialization: the type travels with the bytes
    size = ctypes.c_size_t()
    assert dll.fmi2SerializedFMUstateSize(me, me_state, ctypes.byref(size)) == 0
    blob = (ctypes.c_char * size.value)()
    assert dll.fmi2SerializeFMUstate(me, me_state, blob, size) == 0
    copy = ctypes.c_void_p()
    assert dll.fmi2DeSerializeFMUstate(cs, blob, size, ctypes.byref(copy)) == 0
    assert dll.fmi2SetFMUstate(cs, copy) == 3 and dll.fmi2DoStep(cs, 2e-2, 1e-2, 0) == 0
    # a state of the same interface is still accepted
    assert dll.fmi2SetFMUstate(cs, cs_state) == 0 and raw_fmu.get_real(cs, ["x", "x_dot", "phi", "phi_dot"]) == y
    for c, s in ((cs, cs_state), (me, me_state), (cs, copy)):
        assert dll.fmi2FreeFMUstate(c, ctypes.byref(s)) == 0
    dll.fmi2FreeInstance(cs)
    dll.fmi2FreeInstance(me)


def test_a_refused_set_real_changes_nothing(raw_fmu: RawFmu) -> None:
    vr = raw_fmu.vr
    c = raw_fmu.instantiate(CS)
    assert raw_fmu.dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) == 0
    assert raw_fmu.dll.fmi2EnterInitializationMode(c) == 0
    # initialisation mode: a good parameter followed by an unknown value reference
    assert raw_fmu.set_real(c, [(vr["m_p"], 0.5), (99, 1.0)]) == 3
    assert "unknown value reference 99" in raw_fmu.messages[-1]
    assert raw_fmu.get_real(c, ["m_p"]) == [0.2]
    assert raw_fmu.dll.fmi2ExitInitializationMode(c) == 0
    # stepping: a good input followed by a bad value reference, a fixed parameter, a non-finite input
    for bad in [(99, 1.0), (vr["m_p"], 0.5), (vr["x"], 1.0)]:
        assert raw_fmu.set_real(c, [(vr["u"], 3.0), bad]) == 3
        assert raw_fmu.get_real(c, ["u", "m_p", "x"]) == [0.0, 0.2, 0.0]
    assert raw_fmu.dll.fmi2DoStep(c, 0.0, 0.1, 0) == 0
    assert raw_fmu.get_real(c, ["x", "x_dot"]) == [0.0, 0.0]  # no force got through
    assert raw_fmu.set_real(c, [(vr["u"], 3.0), (vr["d"], float("inf"))]) == 3
    assert "input d = inf is not finite" in raw_fmu.messages[-1] and raw_fmu.get_real(c, ["u", "d"]) == [0.0, 0.0]
    raw_fmu.dll.fmi2FreeInstance(c)


def _categories(*names: str) -> ctypes.Array:
    return (ctypes.c_char_p * max(1, len(names)))(*(n.encode() for n in names))


def test_set_debug_logging_validates_first_and_tracks_categories(raw_fmu: RawFmu) -> None:
    """The observable logEvents message: the end stop changing in fmi2NewDiscreteStates (ME)."""
    dll = raw_fmu.dll
    c = raw_fmu.instantiate(ME, logging_on=False)
    # resting against the +L stop, pushed into it; event mode after initialisation
    raw_fmu.initialize(c, track_limit=0.3, x0=0.3, phi0=3.141592653589793, u=1.0)
    info = ctypes.create_string_buffer(64)  # an fmi2EventInfo (5 ints and a double) with room to spare

    def toggle(u: float) -> bool:
        """Flip the stop (release or impact) with a new u; True if that was logged."""
        n = len(raw_fmu.messages)
        assert raw_fmu.set_real(c, {"u": u}) == 0 and dll.fmi2NewDiscreteStates(c, info) == 0
        assert raw_fmu.get_real(c, ["at_stop"]) == [0.0 if u < 0 else 1.0]
        return any("end stop" in m for m in raw_fmu.messages[n:])

    assert dll.fmi2SetDebugLogging(c, 1, 1, _categories("noSuchCategory")) == 3
    assert "unknown category noSuchCategory" in raw_fmu.messages[-1]
    assert not toggle(-5.0)  # the refused call did not switch logging on
    assert dll.fmi2SetDebugLogging(c, 1, 2, _categories("logEvents", "bogus")) == 3
    assert not toggle(5.0)
    assert dll.fmi2SetDebugLogging(c, 1, 1, _categories("logEvents")) == 0
    assert toggle(-5.0)
    assert dll.fmi2SetDebugLogging(c, 0, 0, None) == 0  # all off
    assert not toggle(5.0)
    assert dll.fmi2SetDebugLogging(c, 1, 1, _categories("logStatusError")) == 0  # errors only
    assert not toggle(-5.0)
    assert dll.fmi2SetDebugLogging(c, 1, 0, None) == 0  # all on
    assert toggle(5.0)
    assert dll.fmi2SetDebugLogging(c, 0, 1, _categories("logEvents")) == 0  # loggingOn = false: off
    assert not toggle(-5.0)
    assert dll.fmi2SetDebugLogging(c, 0, 1, _categories("nope")) == 3  # categories are checked when off too
    raw_fmu.dll.fmi2FreeInstance(c)
