"""Commissioning a SunSpec device on site: scan it, read what the gateway would use, test a write.

``scan HOST[:PORT] --unit N [--json]`` prints the device identity (model 1) and the model chain
(ID, start address, length); ``read HOST[:PORT] --unit N [--json]`` prints the meter and battery
values the gateway would read (scale factors applied, units named, the point each comes from);
``test-write HOST[:PORT] --unit N --setpoint-kw X --for-s T`` writes a setpoint bounded by the
device's own power ratings through the battery's control model (704 if the device has it, else
124; ``--control`` to choose), with the device-side revert timer set to end shortly after T
(so the battery returns to idle by itself should this tool die), reads it back, samples the
battery for T seconds and writes idle again. Errors are one line and exit code 2: a wrong port
(connection refused), a wrong unit id (no answer), a device without SunSpec.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time

from .devices import DeviceError, Endpoint, Fault, ModbusDevice
from .sunspec import (
    BATTERY_MODELS,
    METERS,
    Reader,
    SerialEndpoint,
    SunSpecDevice,
    SunSpecError,
    battery_roles,
    discover,
    meter_roles,
    read_model,
)

DEFAULT_PORT = 502
UNITS = {"soc": "%", "state_of_health": "%", "capacity": "kWh", "setpoint": "kW"}
MAX_FOR_S = 3600.0


class CommissionError(RuntimeError):
    """A commissioning step that cannot be done; the message is the one line shown."""


def parse_target(text: str) -> tuple[str, int]:
    """``HOST[:PORT]`` to (host, port); the port defaults to 502. A serial device (a path,
    ``/dev/ttyUSB0``) is returned as (path, 0): Modbus RTU.
    """
    if text.startswith("/"):
        return text, 0
    host, sep, port = text.rpartition(":")
    if not sep:
        return text, DEFAULT_PORT
    if not port.isdigit() or not 0 < int(port) <= 65535 or not host:
        raise CommissionError(f"{text!r}: expected HOST[:PORT] with a port 1..65535")
    return host, int(port)


def _units(role: str) -> str:
    if role in UNITS:
        return UNITS[role]
    return "kWh" if role.endswith("energy") else "kW"


def _explain(exc: Exception, host: str, port: int, unit: int, timeout_s: float) -> str:
    where = f"{host}:{port}" if port else host
    if isinstance(exc, SunSpecError):
        why = str(exc).split(": ", 1)[-1]
        return f"{where} unit {unit} answers, but is not a SunSpec device: {why}"
    if isinstance(exc, DeviceError):
        if exc.kind is Fault.OFFLINE:
            if not port:
                return f"cannot open serial device {host}"
            return f"cannot connect to {where} (connection refused, or host down)"
        if exc.kind is Fault.TIMEOUT:
            return f"{where}: no answer from unit {unit} within {timeout_s:g} s (wrong unit id?)"
        return str(exc)
    return str(exc)


def _endpoint(host: str, port: int, unit: int, baudrate: int):
    if port == 0:
        return SerialEndpoint(host, unit, baudrate)
    return Endpoint(host, port, unit)


def _device(host: str, port: int, unit: int, timeout_s: float, baudrate: int) -> ModbusDevice:
    name = f"{host}{f':{port}' if port else ''} unit {unit}"
    return SunSpecDevice(name, _endpoint(host, port, unit, baudrate), "meter", timeout_s=timeout_s)


def _guarded(host, port, unit, timeout_s, work, baudrate=19200):
    dev = _device(host, port, unit, timeout_s, baudrate)
    try:
        return work(dev)
    except (DeviceError, SunSpecError) as exc:
        raise CommissionError(_explain(exc, host, port, unit, timeout_s)) from exc
    finally:
        dev.close()


def scan(host: str, port: int, unit: int, timeout_s: float = 1.0, baudrate: int = 19200) -> dict:
    """The device's identity and model chain: ``{base, identity, models, notes}``; ``port`` 0:
    ``host`` is a serial device (Modbus RTU at ``baudrate``).
    """
    work = lambda dev: discover(Reader(dev)).as_dict()  # noqa: E731
    return _guarded(host, port, unit, timeout_s, work, baudrate)


def read_values(
    host: str, port: int, unit: int, timeout_s: float = 1.0, baudrate: int = 19200
) -> dict:
    """What the gateway would read: ``{scan..., "meter": {role: {value, units, source}} | None,
    "battery": ... | None, "points": {model id: {point: value}}}``.
    """

    def work(dev):
        reader = Reader(dev)
        found = discover(reader)
        models, notes = {}, list(found.notes)
        for m in found.models:
            if m.definition is None or m.id == 1:
                continue
            try:
                models[m.id] = read_model(reader, m)
            except DeviceError as exc:
                if exc.kind is not Fault.EXCEPTION:
                    raise
                notes.append(f"model {m.id} at {m.address}: unreadable ({exc})")
        out = found.as_dict()
        out["notes"] = notes
        ids = set(models)

        def described(to_roles):
            sources: dict[str, str] = {}
            roles = to_roles(models, sources)
            return {
                r: {"value": v, "units": _units(r), "source": sources.get(r, "")}
                for r, v in roles.items()
            }

        out["meter"] = described(meter_roles) if ids & set(METERS) else None
        out["battery"] = described(battery_roles) if ids & set(BATTERY_MODELS) else None
        out["points"] = {str(k): v for k, v in models.items()}
        return out

    return _guarded(host, port, unit, timeout_s, work, baudrate)


def test_write(
    host: str,
    port: int,
    unit: int,
    setpoint_kw: float,
    for_s: float,
    control: str | None = None,
    timeout_s: float = 1.0,
    sample_s: float = 1.0,
    baudrate: int = 19200,
) -> dict:
    """Write ``setpoint_kw`` (+ charge) for ``for_s`` seconds, read back, restore idle.

    The safety envelope: the setpoint must lie within the device's own ratings (802 WChaRteMax /
    WDisChaRteMax, or 124 WChaMax), ``for_s`` within 0..3600 s, and the device-side revert timer
    is set to ``for_s`` + 5 s, so the battery goes idle by itself if the tool is killed.
    """
    if not math.isfinite(setpoint_kw):
        raise CommissionError(f"--setpoint-kw: expected a number, got {setpoint_kw}")
    if not 0 <= for_s <= MAX_FOR_S:
        raise CommissionError(f"--for-s: expected 0..{MAX_FOR_S:g} s, got {for_s:g}")
    info = scan(host, port, unit, timeout_s, baudrate)
    ids = {m["id"] for m in info["models"]}
    if control is None:
        control = "704" if 704 in ids else "124" if 124 in ids else None
    if control is None or int(control) not in ids:
        raise CommissionError(
            f"{host}:{port} unit {unit}: no control model "
            f"{control or '124 or 704'} (models {', '.join(map(str, sorted(ids)))})"
        )
    revert_s = int(math.ceil(for_s)) + 5
    dev = SunSpecDevice(
        f"{host}{f':{port}' if port else ''} unit {unit}",
        _endpoint(host, port, unit, baudrate),
        "battery",
        control,
        revert_s,
        timeout_s,
    )
    try:
        before = dev.read()
        limit = before["max_charge_power"] if setpoint_kw > 0 else before["max_discharge_power"]
        if abs(setpoint_kw) > limit + 1e-9:
            raise CommissionError(
                f"setpoint {setpoint_kw:g} kW outside the device's rating "
                f"({'charge' if setpoint_kw > 0 else 'discharge'} max {limit:g} kW): not written"
            )
        samples = []
        restored = None
        try:
            dev.write_role("setpoint", setpoint_kw)
            readback = dev.read().get("setpoint")
            end = time.monotonic() + for_s
            while True:
                now = time.monotonic()
                r = dev.read()
                samples.append(
                    {
                        "t_s": round(for_s - (end - now), 3),
                        "power_kw": r.get("power"),
                        "soc": r["soc"],
                    }
                )
                if now >= end:
                    break
                time.sleep(min(sample_s, max(0.0, end - now)))
        finally:
            dev.write_role("setpoint", 0.0)
            restored = dev.read().get("setpoint")
        return {
            "control": control,
            "revert_s": revert_s,
            "setpoint_kw": setpoint_kw,
            "readback_kw": readback,
            "samples": samples,
            "restored_kw": restored,
            "before": before,
        }
    except (DeviceError, SunSpecError) as exc:
        raise CommissionError(_explain(exc, host, port, unit, timeout_s)) from exc
    finally:
        dev.close()


# -- the command line -----------------------------------------------------------------------------
def _print_scan(info: dict) -> None:
    ident = info["identity"] or {}
    print(
        f"SunSpec device at base {info['base']}: {ident.get('manufacturer')} "
        f"{ident.get('model')}, serial {ident.get('serial')}, version {ident.get('version')}"
    )
    print(f"{'model':>6}  {'name':<22} {'address':>7} {'length':>6}")
    for m in info["models"]:
        print(f"{m['id']:>6}  {m['name']:<22} {m['address']:>7} {m['length']:>6}")
    for note in info["notes"]:
        print(f"note: {note}")


def _print_read(info: dict) -> None:
    _print_scan(info)
    for kind in ("meter", "battery"):
        roles = info.get(kind)
        if roles is None:
            continue
        print(f"{kind}:")
        for role, v in roles.items():
            value = "not implemented" if v["value"] is None else f"{v['value']:.6g} {v['units']}"
            print(f"  {role:<20} {value:<22} {v['source']}")


def parser() -> argparse.ArgumentParser:
    """The commissioning command line (``ems gateway ...``)."""
    p = argparse.ArgumentParser(prog="ems gateway", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    for name, text in (
        ("scan", "identity and model chain"),
        ("read", "the values the gateway would use"),
        ("test-write", "a bounded setpoint, read back, idle restored"),
    ):
        s = sub.add_parser(name, help=text)
        s.add_argument("target", metavar="HOST[:PORT]", help="or a serial device: Modbus RTU")
        s.add_argument("--baudrate", type=int, default=19200, help="Modbus RTU only")
        s.add_argument("--unit", type=int, required=True, help="Modbus unit id")
        s.add_argument("--timeout", type=float, default=1.0, help="per request [s]")
        s.add_argument("--json", action="store_true", help="print JSON")
        if name == "test-write":
            s.add_argument("--setpoint-kw", type=float, required=True, help="+ charge [kW]")
            s.add_argument("--for-s", type=float, required=True, help="how long [s]")
            s.add_argument("--control", choices=("124", "704"), default=None)
    return p


def main(argv=None) -> int:
    """Command line entry point; returns the exit code (2 on a commissioning error)."""
    args = parser().parse_args(argv if argv is not None else sys.argv[1:])
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # our one line says it all
    try:
        host, port = parse_target(args.target)
        if not 0 <= args.unit <= 255:
            raise CommissionError(f"--unit: expected 0..255, got {args.unit}")
        if args.command == "scan":
            info = scan(host, port, args.unit, args.timeout, args.baudrate)
            show = _print_scan
        elif args.command == "read":
            info = read_values(host, port, args.unit, args.timeout, args.baudrate)
            show = _print_read
        else:
            info = test_write(
                host,
                port,
                args.unit,
                args.setpoint_kw,
                args.for_s,
                args.control,
                args.timeout,
                baudrate=args.baudrate,
            )

            def show(i):
                print(
                    f"wrote {i['setpoint_kw']:g} kW through model {i['control']} "
                    f"(revert timer {i['revert_s']} s), read back {i['readback_kw']:g} kW; "
                    f"idle restored, read back {i['restored_kw']:g} kW"
                )
                for s in i["samples"]:
                    print(
                        f"  t={s['t_s']:6.1f} s  power {s['power_kw']:+.3f} kW  "
                        f"SoC {s['soc']:.1f} %"
                    )

    except CommissionError as exc:
        print(f"ems gateway {args.command}: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(info, indent=2, default=str))
    else:
        show(info)
    return 0


if __name__ == "__main__":
    sys.exit(main())
