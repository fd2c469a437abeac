"""Fixtures of the mock-firmware tests: the Grbl simulator and a raw terminal on its pty."""

from __future__ import annotations

import pytest
from grbl_terminal import Terminal

from firmware_bridge.mock import GrblSimulator


@pytest.fixture
def sim():
    with GrblSimulator(fast=True) as s:
        yield s


@pytest.fixture
def term(sim):
    t = Terminal(sim.path)
    yield t
    t.port.close()
