"""Reusable CLI options: a device's transport as ``--PREFIX-interface/-channel/-bitrate/-fd/-serial/-baud``.

After python-can's ``cli.add_bus_arguments(prefix=...)``: one decorator, used for each device.
"""

from __future__ import annotations

import functools

import click

from drivers.resources import TransportSpec


def transport_options(prefix: str, what: str):
    """Adds the options; the command receives ``{prefix}_transport`` as a TransportSpec or None (not given)."""

    def decorator(func):
        options = [
            click.option(f"--{prefix}-interface", default=None, metavar="NAME",
                         help=f"{what}: python-can interface (virtual, slcan, socketcan, pcan, ...)."),
            click.option(f"--{prefix}-channel", default=None, metavar="CH", help=f"{what}: python-can channel."),
            click.option(f"--{prefix}-bitrate", default=None, type=int, metavar="BIT/S",
                         help=f"{what}: CAN bitrate [1000000]."),
            click.option(f"--{prefix}-fd/--{prefix}-no-fd", default=False, help=f"{what}: CAN FD frames."),
            click.option(f"--{prefix}-serial", default=None, metavar="PORT",
                         help=f"{what}: serial port instead of CAN (path or pyserial URL)."),
            click.option(f"--{prefix}-baud", default=None, type=int, metavar="BD", help=f"{what}: serial baud rate [921600]."),
        ]
        names = [f"{prefix}_{s}" for s in ("interface", "channel", "bitrate", "fd", "serial", "baud")]

        @functools.wraps(func)  # click's documented way to wrap a command's function: its options come along
        def wrapper(*args, **kwargs):
            interface, channel, bitrate, fd, serial, baud = (kwargs.pop(n) for n in names)
            spec = None
            if serial:
                spec = TransportSpec(kind="serial", port=serial, baudrate=baud or 921_600)
            elif interface or channel:
                spec = TransportSpec(kind="can", interface=interface or "virtual", channel=channel or "ema-bench",
                                     bitrate=bitrate or 1_000_000, fd=fd)
            kwargs[f"{prefix}_transport"] = spec
            return func(*args, **kwargs)

        for option in reversed(options):
            wrapper = option(wrapper)
        return wrapper

    return decorator
