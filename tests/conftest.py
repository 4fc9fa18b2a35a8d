"""Fixtures shared by the simulator tests."""

import pytest

from sim_helpers import Stepped


@pytest.fixture
def stepped():
    """``stepped(**kw)`` makes a :class:`sim_helpers.Stepped` simulator and client; all are closed
    after the test."""
    made = []

    def make(**kw):
        s = Stepped(**kw)
        made.append(s)
        return s

    yield make
    for s in made:
        s.close()
