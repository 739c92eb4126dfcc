"""Scenario resolution and validation: defaults, files, overrides, one-line errors naming key and value."""
import json
import math
from pathlib import Path

import pytest

from controller import design
from hil.errors import ConfigError
from hil.rig import scenario
from hil.rig.scenario import SCHEMA, example_names, load_scenario


def test_defaults_are_the_papers_case():
    sc = load_scenario()
    assert sc["plant.phi0"] == pytest.approx(math.pi / 9)
    assert (sc["plant.m_p"], sc["plant.m_c"], sc["plant.l"], sc["plant.g"]) == (0.2, 1.0, 1.0, 9.81)
    assert sc["controller.law"] == "integrated" and sc["controller.observer"] == "hoicd"
    assert sc["controller.period_s"] == 1e-3 and sc["sensor.encoder_cpr"] == 4096
    assert sc["bus.bitrate"] == 1_000_000 and 0 < sc["bus.latency_s"] < 1e-3
    assert sc["run.duration_s"] == 10.0


def test_every_shipped_example_resolves():
    names = example_names()
    assert {"hard", "ideal", "paper_lqr", "paper_ref11", "paper_integrated", "paper_eso"} <= set(names)
    hard = load_scenario("hard")
    assert hard["bus.bitrate"] == 500_000 and hard["bus.latency_s"] == 0.002 and hard["bus.drop_rate"] == 0.01
    for name in names:
        load_scenario(name)


def test_overrides_parse_values_and_bare_words():
    sc = load_scenario(None, ["bus.latency_s=0.002", "controller.law=lqr", "sensor.encoder_cpr=1024",
                              "run.seed=7", "record.rerun=false"])
    assert sc["bus.latency_s"] == 0.002 and sc["controller.law"] == "lqr"
    assert sc["sensor.encoder_cpr"] == 1024 and sc["run.seed"] == 7 and sc["record.rerun"] is False
    assert load_scenario(None, {"plant.phi0": 0}).__getitem__("plant.phi0") == 0.0  # int -> float


@pytest.mark.parametrize("item, pattern", [
    ("bus.latency=0.1", r"unknown scenario key 'bus.latency'"),
    ("buss.latency_s=0.1", r"unknown scenario section 'buss'"),
    ("bus.latency_s=-0.001", r"'bus.latency_s' must be in \[0, 1\], got -0.001"),
    ("bus.drop_rate=1.5", r"'bus.drop_rate' must be in \[0, 1\], got 1.5"),
    ("controller.law=pid", r"'controller.law' must be lqr, ts, integrated or ref11, got 'pid'"),
    ("sensor.encoder_cpr=1.5", r"'sensor.encoder_cpr' must be int, got 1.5"),
    ("run.duration_s=fast", r"'run.duration_s' must be float, got 'fast'"),
    ("plant.m_p=0", r"'plant.m_p' must be in \[0.001, 1000\], got 0"),
    ("bus.latency_s", r"--set expects section.key=value"),
    ("bus.interface=usb2can9", r"'bus.interface' must be a python-can interface name, got 'usb2can9'"),
])
def test_bad_input_is_refused_naming_key_and_value(item, pattern):
    with pytest.raises(ConfigError, match=pattern) as info:
        load_scenario(None, [item])
    assert "\n" not in str(info.value)


def test_file_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[bus]\nlatency_s = 'x'\n")
    with pytest.raises(ConfigError, match="'bus.latency_s' must be float, got 'x'"):
        load_scenario(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_scenario(tmp_path / "missing.toml")


def test_resolved_scenario_round_trips(tmp_path):
    sc = load_scenario("hard", ["run.seed=3"])
    path = tmp_path / "scenario.toml"
    sc.save(path)
    again = load_scenario(path)
    assert again.as_dict() == sc.as_dict()
    assert set(again.as_dict()) == set(SCHEMA)


@pytest.mark.parametrize("item, pattern", [
    ("run.duration_s=1e308", r"'run.duration_s' must be in \(0, 3600\], got 1e\+308"),
    ("plant.x0=1e308", r"'plant.x0' must be in \[-10, 10\], got 1e\+308"),
    ("actuator.dac_lsb_n=200", r"'actuator.dac_lsb_n' must be 0 or in \[1e-06, 10\], got 200"),
    ("actuator.u_max=0.001", r"'actuator.u_max' must be in \[0.01, 10000\], got 0.001"),
    ("actuator.u_max=0.05", r"'actuator.u_max' \(0.05\) must be at least 10 x actuator.force_lsb_n \(0.01\)"),
    ("controller.timeout_s=1e308", r"'controller.timeout_s' must be in \[0.0001, 10\], got 1e\+308"),
    ("actuator.watchdog_s=1e308", r"'actuator.watchdog_s' must be in \[0.0001, 1\], got 1e\+308"),
    ("controller.rearm_frames=1e308", r"'controller.rearm_frames' must be in \[1, 10000\], got 1e\+308"),
    ("bus.burst_length=1e308", r"'bus.burst_length' must be in \[1, 1000\], got 1e\+308"),
    ("run.seed=18446744073709551616", r"'run.seed' must be in \[0, 2\^64 - 1\], got 18446744073709551616"),
    ("run.seed=1" + "0" * 400, r"'run.seed' must be in \[0, 2\^64 - 1\], got an integer of 401 digits"),
    ("plant.b_pivot=1e6", r"'plant.b_pivot' must be in \[0, 100\], got 1000000"),
    ("plant.m_p=1e308", r"'plant.m_p' must be in \[0.001, 1000\], got 1e\+308"),
    ("run.duration_s=nan", r"'run.duration_s' must be finite, got nan"),
    ("bus.latency_s=1\nrun.seed = 2", r"--set value must be one TOML value"),
])
def test_absurd_values_are_refused_by_name(item, pattern):
    with pytest.raises(ConfigError, match=pattern):
        load_scenario(None, [item])


@pytest.mark.parametrize("items, pattern", [
    (["controller.period_s=0.05"], r"'actuator.watchdog_s' \(0.02\) must exceed controller.period_s \(0.05\)"),
    (["sensor.period_s=0.03"], r"'controller.timeout_s' \(0.02\) must exceed sensor.period_s \(0.03\)"),
    (["bus.jitter_s=0.02"], r"'controller.timeout_s' \(0.02\) must exceed sensor.period_s \(0.001\) \+ bus.jitter_s"),
    (["sensor.period_s=0.0015"], r"'sensor.period_s' \(0.0015\) must be a whole multiple or fraction of "
                                 r"controller.period_s \(0.001\), got a ratio of 1.5"),
    (["run.duration_s=3600"], r"'run.duration_s' \(3600.0\) makes 3.6e\+06 steps"),
    (["disturbance.kind=white", "disturbance.sample_s=1e-5", "run.duration_s=20"],
     r"'disturbance.sample_s' \(1e-05\) makes 2e\+06 noise samples over run.duration_s \(20.0\)"),
    (["plant.track_limit=0.5", "plant.x0=0.6"], r"'plant.x0' \(0.6\) must lie within plant.track_limit \(0.5\)"),
])
def test_impossible_combinations_are_refused_naming_both_keys(items, pattern):
    with pytest.raises(ConfigError, match=pattern):
        load_scenario(None, items)


def test_combinations_are_checked_on_the_final_values(tmp_path):
    """A file and an override that only work together are accepted (no check between the layers)."""
    f = tmp_path / "slow.toml"
    f.write_text("[controller]\nperiod_s = 0.002\n")
    sc = load_scenario(f, ["sensor.period_s=0.002"])
    assert sc["controller.period_s"] == sc["sensor.period_s"] == 0.002
    assert load_scenario(None, ["sensor.period_s=0.0005"])["sensor.period_s"] == 0.0005  # 2 samples a tick


def _gains_doc(**plant):
    """A gains document of the right shape (the values need not stabilise anything to be checked)."""
    bounds = {f"z{i}": [-1.0, 1.0] for i in range(1, 5)}
    return {"plant": {"m_p": 0.2, "m_c": 1.0, "l": 1.0, "g": 9.81, "b_cart": 0.0, "b_pivot": 0.0, **plant},
            "lqr": {"K": [1.0, 2.0, 3.0, 4.0]}, "ts": {"F": [[1.0, 2.0]] * 16, "S": [[1.0, 0.0], [0.0, 1.0]],
                                                        "bounds": bounds},
            "ref11": {"F": [[1.0, 2.0, 3.0, 4.0]] * 16, "bounds": bounds}}


def test_relative_gains_path_is_taken_from_the_scenario_files_folder(tmp_path, monkeypatch):
    folder = tmp_path / "bench"
    folder.mkdir()
    (folder / "g.json").write_text(json.dumps(_gains_doc()))
    (folder / "s.toml").write_text('[controller]\ngains = "g.json"\n')
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    sc = load_scenario(folder / "s.toml")
    assert sc["controller.gains"] == str(folder / "g.json")
    saved = tmp_path / "scenario.toml"
    sc.save(saved)
    assert load_scenario(saved)["controller.gains"] == str(folder / "g.json")  # a resolved scenario reruns
    with pytest.raises(ConfigError, match="'controller.gains' must be an existing gains.json"):
        load_scenario(None, ["controller.gains=g.json"])  # on the command line: from the working folder


def test_gains_for_another_plant_are_refused(tmp_path):
    g = tmp_path / "g.json"
    g.write_text(json.dumps(_gains_doc(m_p=0.3)))
    with pytest.raises(ConfigError, match=r"'controller.gains' \(.*g.json\) was designed for plant.m_p = 0.3, "
                                          r"the scenario has plant.m_p = 0.2"):
        load_scenario(None, [f"controller.gains={g}"])
    assert load_scenario(None, [f"controller.gains={g}", "plant.m_p=0.3"])["plant.m_p"] == 0.3


@pytest.mark.parametrize("text, pattern", [
    (json.dumps(_gains_doc(m_p=1e308)), r"key 'plant.m_p' must be a number in \[0.001, 1000\]"),
    (json.dumps(_gains_doc(l=float("inf"))), r"key 'plant.l' must be a number"),
    (json.dumps(_gains_doc()).replace('"K": [1.0', '"K": [1e300'), r"key 'lqr.K' must be 4 finite numbers with \|value\| <= 1e\+09, got \[1e\+300"),
    (json.dumps(_gains_doc()).replace('"K": [1.0', '"K": [Infinity'), r"key 'lqr.K'"),
    ("[" * 100000 + "]" * 100000, r"JSON nested too deeply|top level must be an object"),
    ('{"lqr": 1}', r"missing key 'lqr.K'"),
])
def test_bad_gains_files_are_refused_naming_the_file_and_the_field(tmp_path, text, pattern):
    g = tmp_path / "bad-gains.json"
    g.write_text(text)
    with pytest.raises(ConfigError, match=pattern) as info:
        load_scenario(None, [f"controller.gains={g}"])
    assert "bad-gains.json" in str(info.value)
    g.write_bytes(b'{"plant": "\xff\xfe"}')
    with pytest.raises(ConfigError, match=r"bad-gains.json.*not UTF-8"):
        load_scenario(None, [f"controller.gains={g}"])


def test_a_long_value_in_a_gains_error_is_elided_between_whole_numbers(tmp_path):
    doc = _gains_doc()
    doc["lqr"]["K"] = [1.0 / 7.0 * (i + 1) for i in range(40)]  # 40 values of 17 digits: 4 expected
    g = tmp_path / "bad-gains.json"
    g.write_text(json.dumps(doc))
    with pytest.raises(ConfigError) as info:
        load_scenario(None, [f"controller.gains={g}"])
    shown = str(info.value).split(", got ", 1)[1]
    assert shown.endswith(", ... (40 items)]") and len(shown) <= 80
    items = shown[1:].split(", ")[:-1]
    assert items and [float(v) for v in items] == doc["lqr"]["K"][:len(items)]  # each one whole


@pytest.mark.parametrize("content, pattern", [
    (b"[run]\nduration_s = 1.0 # \xe9t\xe9\n", r"not UTF-8 text"),
    (b"v = " + b"[" * 5000 + b"]" * 5000, r"invalid TOML|must be a \[section\] table"),
    (b"[run]\nduration_s = [" + b"1.0, " * 100 + b"]\n", r"'run.duration_s' must be float, got \[1\.0, 1\.0,"),
])
def test_bad_scenario_files_are_refused(tmp_path, content, pattern):
    f = tmp_path / "s.toml"
    f.write_bytes(content)
    with pytest.raises(ConfigError, match=pattern) as info:
        load_scenario(f)
    assert len(str(info.value)) < 300


def test_every_range_rule_states_its_check():
    """The documented rule is the check: its bounds are accepted, just outside them refused."""
    checked = 0
    for section, keys in SCHEMA.items():
        for key, spec in keys.items():
            assert spec.rule or spec.kind is bool or key == "channel", f"{section}.{key} has no rule"
            check = spec.check
            if not isinstance(check, scenario._Range):
                continue
            checked += 1
            span = check.hi - check.lo
            assert check(check.lo) is not check.open_low and check(check.hi) is not check.open_high
            assert not check(check.lo - 1e-9 * span - (1 if spec.kind is int else 0)) or check.or_zero
            assert not check(check.hi + 1e-9 * span + (1 if spec.kind is int else 0))
            assert spec.check(spec.default), f"{section}.{key} default outside its range"
    assert checked >= 30


def test_gains_files_plant_ranges_are_the_scenarios():
    for name, (lo, hi) in design.PLANT_RANGES.items():
        check = SCHEMA["plant"][name].check
        assert (check.lo, check.hi) == (lo, hi), name


def test_docs_list_every_key_as_the_table_says():
    """docs/scenarios.md holds the table generated from SCHEMA (python -m hil.rig.scenario): it is current."""
    doc = (Path(__file__).parent.parent / "docs" / "scenarios.md").read_text()
    assert scenario.markdown() in doc, "docs/scenarios.md is out of date: regenerate its table with " \
                                       "`python -m hil.rig.scenario`"


def test_a_plant_without_an_lqr_solution_is_a_design_error_not_a_crash():
    """b_pivot = 1e6 made scipy's Riccati solver raise (LinAlgError/ValueError); the scenario now refuses it by
    range, and the design itself names the failure as a DesignError."""
    from controller.errors import DesignError
    from plant_fmu.reference import PlantParams

    with pytest.raises(DesignError, match="LQR design failed"):
        design.design(design.DesignConfig(params=PlantParams(b_pivot=1e6)))
    with pytest.raises(ConfigError, match=r"'plant.b_pivot' must be in \[0, 100\]"):
        load_scenario(None, ["plant.b_pivot=1e6"])


def _listed_numbers(message: str, values: list[float]) -> None:
    """The value list after 'got ' in ``message`` holds whole numbers only: the first values of ``values`` in
    order, each as its full repr, then ', ...' where the list is cut."""
    shown = message.split("got ", 1)[1]
    assert shown.endswith(", ...") and len(shown) <= 60
    items = shown[:-len(", ...")].lstrip("[").split(", ")
    assert items and [float(v) for v in items] == values[:len(items)]
    assert all(item == repr(v) for item, v in zip(items, values))


def test_a_long_value_list_in_a_scenario_error_is_cut_between_numbers():
    values = [1.2345678901234567 + i / 7 for i in range(30)]
    with pytest.raises(ConfigError, match=r"'plant.m_p' must be float, got \[") as err:
        load_scenario(None, ["plant.m_p=[" + ", ".join(repr(v) for v in values) + "]"])
    _listed_numbers(str(err.value), values)



def test_shown_values_are_cut_between_items_and_huge_integers_told_by_length():
    from controller.errors import shown

    assert shown("[1.5, 2.5]") == "[1.5, 2.5]"
    assert shown(str([10 ** 400, 7])) == "[<401 digits>, 7]"
    cut = shown(str(list(range(1000, 1100))), 40)
    assert len(cut) <= 40 and cut.endswith(", ...")
    assert [int(v) for v in cut[1:-5].split(", ")] == list(range(1000, 1000 + cut.count(",")))
