"""Session fixtures for layout tests: hands and shipped layouts are loaded once."""

import pytest

from fbi_data.hands import get_hand
from fbi_data.layouts.format import load_layout


@pytest.fixture(scope="session")
def shadow():
    hand = get_hand("shadow")
    assert hand.links  # mesh the links once per session
    return hand


@pytest.fixture(scope="session")
def shadow_456():
    return load_layout("shadow_456")


@pytest.fixture(scope="session")
def sensor_148():
    return load_layout("shadow_sensor_148")
