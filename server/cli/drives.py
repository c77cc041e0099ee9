"""``rads drives``: talk to the Elmo drives from the command line (lab bring-up).

``rads drives status [--config FILE] [--ports A B C]``
    Open the three configured ports (``[hardware] port_pulley_x``, ``port_pulley_y``,
    ``port_stage``), read ``MO``, ``UM``, ``PX``, ``VX``, ``SR``, ``MF`` of each drive and
    print them in counts and SI units (rad or mm) with the decoded fault bits. Only
    idempotent reads are sent: the motors are not switched on or off.
``rads drives fake [--config FILE] [--seconds S]``
    Start three fake drives on pseudo-terminals and print their device paths and a
    ``[hardware]`` TOML snippet, so ``rads serve --backend serial`` (or ``rads drives
    status``) can be pointed at them without hardware. Runs until Ctrl-C (or ``--seconds``).
"""

from __future__ import annotations

import argparse
import time

from server.cli._common import CliError, add_config_argument, guarded, load_config


@guarded
def _status(args: argparse.Namespace) -> int:
    from rads_core.hardware import DriveFault
    from server.hardware.backend import AXIS_NAMES, axis_specs
    from server.hardware.elmo import DriveStatus, ElmoDrive

    cfg = load_config(args.config)
    hw = cfg.hardware
    ports = args.ports or [hw.port_pulley_x, hw.port_pulley_y, hw.port_stage]
    if len(ports) != 3:
        raise CliError(f"--ports: expected 3 ports (pulley_x pulley_y stage), got {len(ports)}")
    failed = 0
    for name, port, spec in zip(AXIS_NAMES, ports, axis_specs(cfg), strict=True):
        try:
            drive = ElmoDrive.open(port, name=name, baud=hw.baud, timeout=hw.timeout, echo=hw.echo,
                                   retries=hw.retries)
        except DriveFault as exc:
            print(f"{name:9s} {port}: {exc}")
            failed += 1
            continue
        try:
            mo, um = drive.query_int("MO"), drive.query_int("UM")
            px, vx = drive.position(), drive.velocity()
            sr, mf = drive.status_register(), drive.fault_register()
        except DriveFault as exc:
            print(f"{name:9s} {port}: {exc}")
            failed += 1
            continue
        finally:
            drive.close()
        scale = 1e3 if spec.scale.unit == "m" else 1.0
        unit = "mm" if spec.scale.unit == "m" else "rad"
        faults = ", ".join(DriveStatus.decode_mf(mf)) or "none"
        print(f"{name:9s} {port}: MO={mo} UM={um} PX={px} ({spec.scale.from_counts(px) * scale:+.4f} {unit}) "
              f"VX={vx} ({spec.scale.from_counts(vx) * scale:+.4f} {unit}/s) SR=0x{sr:08x} MF=0x{mf:08x} ({faults})")
    return 1 if failed else 0


@guarded
def _fake(args: argparse.Namespace) -> int:
    from server.hardware.backend import AXIS_NAMES, axis_specs
    from server.hardware.fake_elmo import FakeElmoDrive

    cfg = load_config(args.config)
    fakes = []
    for spec in axis_specs(cfg):
        lo, hi = spec.scale.to_counts(spec.lower), spec.scale.to_counts(spec.upper)
        fakes.append(FakeElmoDrive(software_limits=(lo, hi), echo=cfg.hardware.echo, name=f"fake-{spec.name}"))
    try:
        print("fake Elmo drives running (Ctrl-C to stop); add to your config:")
        print("[hardware]")
        for name, f in zip(AXIS_NAMES, fakes, strict=True):
            key = "port_stage" if name == "stage" else f"port_{name}"
            print(f'{key} = "{f.port}"', flush=True)
        end = None if args.seconds is None else time.monotonic() + args.seconds
        while end is None or time.monotonic() < end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        for f in fakes:
            f.close()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``rads drives``."""
    p = sub.add_parser("drives", help="Elmo drive status / fake drives on ptys",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    dsub = p.add_subparsers(dest="drives_command", metavar="ACTION")
    st = dsub.add_parser("status", help="read MO, UM, PX, VX, SR, MF of the three drives")
    add_config_argument(st)
    st.add_argument("--ports", nargs=3, metavar=("X", "Y", "STAGE"), default=None,
                    help="serial ports instead of [hardware] port_*")
    st.set_defaults(func=_status)
    fk = dsub.add_parser("fake", help="run three fake drives on ptys and print their ports")
    add_config_argument(fk)
    fk.add_argument("--seconds", type=float, default=None, help="stop after this long (default: Ctrl-C)")
    fk.set_defaults(func=_fake)
    p.set_defaults(func=lambda a: (p.print_help(), 0)[1])
