"""The reopen schedule the serial and can drivers share (drivers.reconnect)."""

import time

import pytest

from drivers.base import DriverConfigError, DriverIOError
from drivers.reconnect import Backoff, check_rate_and_backoff


def _refuse() -> None:
    raise DriverIOError("cannot open /dev/gone: no such file")


def test_failures_double_the_wait_up_to_the_maximum_and_a_loss_restarts_it():
    b = Backoff(0.1, 0.5)
    before = time.monotonic()
    b.lost()
    assert b.lost_at >= before and b.next_attempt == pytest.approx(b.lost_at + 0.1)
    waits = []
    for k in range(4):
        b.failed(100.0 + k)
        waits.append(b.next_attempt - (100.0 + k))
    assert waits == pytest.approx([0.2, 0.4, 0.5, 0.5])
    b.lost()
    assert b.next_attempt - b.lost_at == pytest.approx(0.1)
    lost_at = b.lost_at
    assert b.reopened(lost_at + 3.0) == pytest.approx(3.0)
    assert b.lost_at is None


def test_a_device_missing_at_start_is_an_error_unless_waiting_and_then_retried_at_once():
    with pytest.raises(DriverIOError, match="/dev/gone"):
        Backoff(0.1, 2.0).open_or_wait(_refuse, wait=False)
    b = Backoff(0.1, 2.0)
    device, why = b.open_or_wait(_refuse, wait=True)
    assert device is None and why == "cannot open /dev/gone: no such file"
    assert b.lost_at is not None and b.next_attempt <= b.lost_at
    assert b.open_or_wait(lambda: "port", wait=True) == ("port", "")


@pytest.mark.parametrize("config, message", [
    ({"rate_hz": 0}, r"^driver\.rate_hz: 0 must be a positive number$"),
    ({"reconnect_max_s": float("inf")}, r"^driver\.reconnect_max_s: inf must be a positive"),
    ({"reconnect_min_s": -1.0}, r"^driver\.reconnect_min_s: -1\.0 must be a positive"),
    ({"reconnect_min_s": 1, "reconnect_max_s": 0.5},
     r"^driver\.reconnect_min_s: 1 exceeds driver\.reconnect_max_s = 0\.5$"),
])
def test_bad_rate_or_backoff_names_the_key(config, message):
    with pytest.raises(DriverConfigError, match=message):
        check_rate_and_backoff(config)


def test_good_rate_and_backoff_pass():
    check_rate_and_backoff({})
    check_rate_and_backoff({"rate_hz": 20, "reconnect_min_s": 2.0, "reconnect_max_s": 2})
