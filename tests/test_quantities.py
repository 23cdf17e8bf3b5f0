"""The quantity registry (``common.quantities``): SI on the wire, people's units at the edges."""

from __future__ import annotations

import pytest

from common.bus import LocalNetwork
from common.link_faults import answer_link_injection
from common.messages import Header, Injection
from common.quantities import BY_ALIAS, BY_FILE_KEY, QUANTITIES
from common.scenario import parse_scenario
from services.plant_bench.configure import plant_from_scenario
from services.plant_bench.core import PlantConfig, PlantCore
from valvebench.operator import answering_service, resolve_request


@pytest.mark.parametrize(("name", "value", "topic", "wire"), [
    ("oil-temp", 90.0, None, ("oil_temp_c", 90.0)),
    ("supply-pressure", 450.0, None, ("supply_pressure_pa", 450e3)),
    ("supply_pressure_kpa", 450.0, None, ("supply_pressure_pa", 450e3)),
    ("delay1", -0.5, None, ("delay1_offset_s", -0.5e-3)),
    ("lift-sensor-offset", 1.0, None, ("lift_sensor_offset_m", 1e-3)),
    ("lift", 7.0, None, ("lift_m", 7e-3)),
    ("open", 40.0, None, ("open_deg", 40.0)),
    ("link-delay", 20.0, "estimates", ("link_delay_s:estimates", 20e-3)),
    ("link-jitter:frame", 1.0, None, ("link_jitter_s:frame", 1e-3)),
    ("link-drop", 0.2, "command", ("link_drop:command", 0.2)),
])
def test_a_request_goes_on_the_wire_by_its_si_name_in_si(name, value, topic, wire) -> None:
    got_name, got_value = resolve_request(name, value, False, topic)
    assert got_name == wire[0] and got_value == pytest.approx(wire[1], rel=1e-12, abs=0.0)


@pytest.mark.parametrize(("wire", "service"), [("oil_temp_c", "plant"), ("supply_pressure_pa", "plant"),
                                               ("lift_m", "cpu1"), ("close_deg", "cpu1"),
                                               ("link_delay_s:estimates", "cpu2"), ("link_drop:command", "cpu1"),
                                               ("link_jitter_s:frame", "plant")])
def test_the_service_that_answers_a_request_is_its_quantitys_owner(wire, service) -> None:
    assert answering_service(wire) == service


@pytest.mark.parametrize(("name", "value", "topic", "message"), [
    ("supply-pressure", 950.0, None, "supply-pressure = 950 is outside [100, 900] kPa"),
    ("lift", 0.007, None, "lift = 0.007 is outside [0.5, 11.5] mm"),
    ("oil-temp", 90.0, "frame", "--topic is for link faults only"),
    ("link-delay", 5.0, None, "needs a topic"),
    ("lift_sensor_offset_m", None, None, "needs a value in [-2, 2] mm"),
    ("link-delay:frame", 5.0, "estimates", "unknown quantity 'link-delay:frame'"),  # a topic twice
    ("warp-drive", 1.0, None, "unknown quantity 'warp-drive'; known: .*engine-speed.*oil-temp.*supply-pressure"),
])
def test_a_bad_request_says_why_in_the_users_units(name, value, topic, message) -> None:
    pattern = message if ".*" in message else message.replace("[", r"\[").replace("]", r"\]")
    with pytest.raises(ValueError, match=pattern):
        resolve_request(name, value, False, topic)


def test_a_clear_needs_no_value_and_sends_none() -> None:
    assert resolve_request("oil-temp", None, True) == ("oil_temp_c", 0.0)
    assert resolve_request("link-drop", None, True, "frame") == ("link_drop:frame", 0.0)


def test_the_plant_refuses_a_value_in_the_files_unit_and_says_so_in_it() -> None:
    """480 sent as if it were kPa is 480 Pa on the wire: out of bounds, and the refusal reads in kPa."""
    plant = PlantCore(PlantConfig())
    with pytest.raises(ValueError, match=r"supply_pressure_pa = 0\.48 kPa is outside \[100, 900\] kPa"):
        plant.apply_injection(Injection(header=Header(sender="t"), quantity="supply_pressure_pa", value=480.0))
    with pytest.raises(ValueError, match="unknown quantity 'supply_pressure_kpa'"):
        plant.apply_injection(Injection(header=Header(sender="t"), quantity="supply_pressure_kpa", value=480.0))
    ack = plant.apply_injection(Injection(header=Header(sender="t"), quantity="supply_pressure_pa", value=480e3))
    assert "480 kPa" in ack


def test_a_link_fault_travels_in_seconds_and_is_reported_in_ms() -> None:
    cpu2 = LocalNetwork().bus("t", "cpu2")
    ack = answer_link_injection(cpu2, Injection(header=Header(seq=1, sender="operator"),
                                                quantity="link_delay_s:estimates", value=0.02))
    assert ack.accepted and ack.detail == "link_delay_s = 20 ms on estimates"
    assert cpu2.faults.active() == {"estimates": {"link_delay_s": 0.02}}
    assert cpu2.faults.plan("estimates") == (False, 0.02)


def test_a_lockstep_service_refuses_to_drop_messages_and_takes_delays() -> None:
    """Each lockstep service waits for the message before it: one dropped estimate stopped a lockstep bench
    for good (the plant waited at its horizon for a schedule that never came)."""
    def ask(bus, quantity: str, value: float, clear: bool = False):
        return answer_link_injection(bus, Injection(header=Header(seq=1, sender="operator"), quantity=quantity,
                                                    value=value, clear=clear))

    lockstep, realtime = LocalNetwork().bus("t", "cpu2"), LocalNetwork().bus("t", "cpu2")
    lockstep.faults.lockstep = True
    refused = ask(lockstep, "link_drop:estimates", 0.2)
    assert not refused.accepted and "lockstep" in refused.detail and lockstep.faults.active() == {}
    assert ask(lockstep, "link_drop:estimates", 0.0).accepted  # no drop at all is no risk
    assert ask(lockstep, "link_drop:estimates", 0.0, clear=True).accepted
    assert ask(lockstep, "link_delay_s:estimates", 0.002).accepted
    assert lockstep.faults.active() == {"estimates": {"link_delay_s": 0.002}}
    assert ask(realtime, "link_drop:estimates", 0.2).accepted


def test_a_scenarios_disturbance_reaches_the_plant_in_si() -> None:
    """The file says kPa and mm; the plant holds Pa and m, the same numbers the file's unit times its scale."""
    scenario = parse_scenario("""
name = "si"
rpm = 1200
cycles = 10
[[disturbance]]
quantity = "supply_pressure_kpa"
value = 450
at_cycle = 0
[[disturbance]]
quantity = "lift_sensor_offset_mm"
value = 0.3
at_cycle = 0
""", "<test>")
    plant = plant_from_scenario(scenario, 1)
    plant.step(3000)  # past cycle 0's start, where the disturbances apply
    assert plant.values["supply_pressure_pa"] == 450 * 1e3
    assert plant.values["lift_sensor_offset_m"] == 0.3 * 1e-3


def test_every_name_the_cli_takes_is_one_quantity() -> None:
    for q in QUANTITIES.values():
        assert BY_ALIAS[q.name] is q
        for alias in q.aliases:
            assert BY_ALIAS[alias] is q
        if q.file_key is not None:
            assert BY_FILE_KEY[q.file_key] is q and BY_ALIAS[q.file_key] is q
