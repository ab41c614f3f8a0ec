"""The [hardware] section: round trip, validation, the radio budget."""

from __future__ import annotations

import dataclasses

import pytest

from fcswarm.errors import ScenarioError
from fcswarm.hardware import budget_warnings, packet_rates, radio_of
from fcswarm.scenario import load, loads, to_toml


def test_experiment1_hardware_section_round_trips():
    s = load("experiment1")
    assert len(s.hardware.vehicles) == 6 and s.hardware.vehicle("F2").uri.endswith("E7E7E7E706")
    assert loads(to_toml(s)) == s


def test_the_radio_budget_warns_only_when_a_radio_is_oversubscribed():
    s = load("experiment1")
    leaders = {a.name for a in s.leaders}
    assert budget_warnings(s.hardware, leaders) == []  # 3 + 3 on radio://0 and radio://1
    one = tuple(
        dataclasses.replace(v, uri=f"radio://0/80/2M/E7E7E7E70{k + 1}")
        for k, v in enumerate(s.hardware.vehicles)
    )
    assert budget_warnings(dataclasses.replace(s.hardware, vehicles=one), leaders) == []  # 412 down: fits
    (line,) = budget_warnings(dataclasses.replace(s.hardware, vehicles=one, state_rate=100.0), leaders)
    assert line.startswith("radio://0: 6 Crazyflies need 712 packets/s, more than the 500")
    assert packet_rates(s.hardware, leader=True) == (60.0, 72.0)
    assert radio_of("radio://1/90/2M/E7E7E7E704") == "radio://1" and radio_of("udp://h:1") == "udp://h:1"


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("hardware.setpoint_rate=2", "hardware.setpoint_rate: 2.0 Hz is too slow"),
        ("hardware.agent_land_after=0.3", "hardware.agent_land_after: must exceed agent_timeout 0.5 s"),
        (
            "hardware.on_vehicle_lost='hover'",
            "hardware.on_vehicle_lost: expected one of 'continue', 'land-all'",
        ),
        ("hardware.vehicles=[{agent='X9', uri='usb://0'}]", "hardware.vehicles[0] (X9): no agent named 'X9'"),
        (
            "hardware.vehicles=[{agent='L1', uri='usb://0'}, {agent='L1', uri='usb://1'}]",
            "agent L1 has two Crazyflies (also vehicles[0])",
        ),
    ],
)
def test_bad_hardware_settings_name_their_entry(override, message):
    with pytest.raises(
        ScenarioError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")
    ):
        load("experiment1", [override])
