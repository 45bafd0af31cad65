"""The end of a run (bench/devices.py: Devices.close(wait=False), Devices.reap): the clients at once, the links side
by side on a thread of their own, the devices' process told to stop only after them, and every error raised where
the caller waits."""

import threading

import pytest

from bench.devices import Devices


class Part:
    """A client, a link or a device process that notes, in order, what was done to it."""

    def __init__(self, name, log, on_close=None):
        self.name, self.log, self.on_close = name, log, on_close

    def close(self):
        if self.on_close is not None:
            self.on_close()
        self.log.append(f"{self.name} closed")

    def stop(self):
        self.log.append(f"{self.name} stopped")


def devices(log, *links, process=True):
    return Devices(Part("ema", log), Part("load", log), {link.name: link for link in links},
                   process=Part("process", log) if process else None)


def test_close_without_waiting_leaves_the_links_to_a_thread_and_reap_finishes_in_order():
    log, release = [], threading.Event()
    d = devices(log, Part("link", log, on_close=lambda: release.wait(10)))
    d.close(wait=False)
    assert log == ["ema closed", "load closed"]  # the link's reader still being waited for, on the other thread
    release.set()
    d.reap()
    assert log == ["ema closed", "load closed", "link closed", "process stopped", "process closed"]
    d.reap()  # twice is harmless
    assert log.count("process closed") == 2  # DeviceProcess.close itself is idempotent


def test_the_links_close_side_by_side():
    both = threading.Barrier(2, timeout=10)  # broken (and raised by reap) if one link waited for the other
    log = []
    d = devices(log, Part("ema link", log, on_close=both.wait), Part("load link", log, on_close=both.wait))
    d.close()
    assert {"ema link closed", "load link closed"} <= set(log) and log[-2:] == ["process stopped", "process closed"]


def test_a_link_that_fails_to_close_is_raised_by_reap_and_the_process_is_still_reaped():
    def fail():
        raise OSError("the port would not close")

    log = []
    d = devices(log, Part("link", log, on_close=fail))
    d.close(wait=False)
    with pytest.raises(OSError, match="would not close"):
        d.reap()
    assert log[-2:] == ["process stopped", "process closed"]  # the rest was closed all the same
