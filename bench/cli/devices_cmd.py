"""``bench devices``: the CAN interfaces and serial ports on this machine, and a ping of the configured devices."""

from __future__ import annotations

import click

from .run import config_options, resolve_config


@click.command("devices")
@config_options
@click.option("--no-ping", is_flag=True, help="Only list interfaces and ports.")
def devices(config_path, backend, ema_transport, load_transport, no_ping: bool) -> None:
    """List CAN interfaces (python-can) and serial ports (pyserial); ping the configured EMA and load simulator."""
    import logging

    import can
    from serial.tools import list_ports

    click.echo("CAN interfaces (python-can detect_available_configs):")
    # udp_multicast is never probed: its traffic leaves the machine. Backends that are not installed
    # log a warning each; that is noise here, not news.
    interfaces = sorted(i for i in can.interfaces.VALID_INTERFACES if i != "udp_multicast")
    logging.getLogger("can").setLevel(logging.CRITICAL)
    try:
        configs = can.detect_available_configs(interfaces=interfaces)
    except Exception as err:  # a broken optional backend must not hide the others
        configs = []
        click.echo(f"  detection failed: {err}")
    for c in configs:
        click.echo(f"  {c.get('interface')}: {c.get('channel')}")
    if not configs:
        click.echo("  none found")
    click.echo("serial ports (pyserial list_ports):")
    ports = list(list_ports.comports())
    for p in ports:
        click.echo(f"  {p.device}: {p.description}")
    if not ports:
        click.echo("  none found")
    if no_ping:
        return
    from ..devices import open_devices

    cfg = resolve_config(config_path, backend, ema_transport, load_transport)
    click.echo(f"configured devices ({cfg.backend} backend):")
    devs = open_devices(cfg, timeout_s=0.5)
    failed = False
    try:
        for label, client, key in (("EMA", devs.ema, "ema"), ("load simulator", devs.load, "load_sim")):
            where = cfg.transport(key).describe()
            try:
                ident = client.connect()
                click.echo(f"  {label} on {where}: {ident.device_type.name.lower()} serial 0x{ident.serial_number:08X},"
                           f" firmware {client.status.firmware_version}, protocol {ident.protocol[0]}.{ident.protocol[1]},"
                           f" state {client.status.state.name.lower()}")
            except Exception as err:
                failed = True
                click.echo(f"  {label} on {where}: no answer ({err})")
    finally:
        devs.close()
    if failed:
        raise SystemExit(1)
