"""A simulated SunSpec site: a meter and a battery inverter serving real SunSpec register spaces.

The register spaces are built from the official model definitions (the same JSON files the
gateway's client reads, :mod:`ems_gateway.sunspec`): "SunS" at the base (40000 by default), model
1 (identity), the models, the 0xFFFF end marker. The values come from ``sim_device``'s
:class:`SiteSimulator` physics on accelerated wall-clock time:

* the meter (``--meter-unit``): a meter model 201-204 (``--meter-model``, default 203) at the grid
  connection and a 701 for the PV inverter;
* the battery (``--battery-unit``): 124 (basic storage controls), 802 (battery), 713 (storage
  capacity), 701 (the battery inverter's measurements and counters) and 704 (DER AC controls).

Writes to 124 (StorCtl_Mod, InWRte/OutWRte in % of WChaMax) and 704 (WSet, WSetEna) set the
battery's power; their revert timers (124 InOutWRte_RvrtTms, 704 WSetRvrtTms) act: when one runs
out without a new write, 124 returns to local mode (StorCtl_Mod 0) and 704 to WSetEnaRvrt/WSetRvrt,
and the battery goes idle (the simulator's local mode is standby). Modbus TCP by default;
``--serial DEVICE`` serves Modbus RTU on a serial line instead (``--baudrate``).

Every other point gets a deterministic filler value (every 4th optional one "not implemented"),
so a reference client can compare every point of every model. Faults to inject: ``--unknown``
models in the chain, ``--truncate`` (no end marker, the register space just ends),
``--illegal MODEL`` (a model that answers "illegal address" though the chain lists it),
``--sf MODEL.POINT=N`` (scale factors), ``--no-sunspec`` (no marker: not a SunSpec device), and at
run time through a control unit (``--control-unit``, holding registers 0..2): register 0 shifts
every physics scale factor by a signed amount, register 1 names a model answering "illegal
address", register 2 set to 1 refuses writes (a Modbus exception), set to 2 acknowledges and
ignores them (the readback shows the device did not take the setpoint). Any other unit id gets
no answer (the client times out), as on a real line.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import pathlib
import signal
import sys
import threading
import time

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import SimData, SimDevice
from pymodbus.simulator.simutils import DataType

from .sim_device import SiteSimulator, add_building_arguments, simulator
from .sunspec import END_ID, MARKER, SIGNED, ModelDef, decode, encode, model_def

# the scale factors the simulator starts with; every other sunssf point is 0
DEFAULT_SF = {
    "SoC_SF": -1,
    "SoH_SF": -1,
    "DoD_SF": -1,
    "Pct_SF": -1,
    "InOutWRte_SF": -2,
    "V_SF": -1,
    "A_SF": -2,
    "Hz_SF": -2,
    "PF_SF": -2,
    "CellV_SF": -3,
}
UNKNOWN_LENGTH = 12
REPEATS = 2  # instances of a model's repeating group (e.g. 160's modules)


def filler(mid: int, name: str, p) -> object:
    """A deterministic in-range value for a point no physics drives."""
    seed = (sum(map(ord, name)) * 31 + mid * 7 + p.offset) % 997 + 1
    t = p.type
    if t == "string":
        return f"{name[: 2 * p.size - 4]}-{mid}"[: 2 * p.size]
    if t in ("enum16", "enum32"):
        return p.symbols[seed % len(p.symbols)][1] if p.symbols else seed
    if t in ("bitfield16", "bitfield32"):
        return seed & 0x7FFF
    if t in ("float32", "float64"):
        return seed / 8.0
    if t in ("int16", "int32", "int64"):
        return seed - 500
    return seed


class DeviceImage:
    """One device's SunSpec register space, ``words[i]`` at address ``base + i``."""

    def __init__(
        self,
        models: list,
        identity: dict,
        base: int = 40000,
        end: bool = True,
        marker: bool = True,
        sf: dict | None = None,
    ):
        self.base = base
        self.words = [MARKER[0], MARKER[1]] if marker else [0x0000, 0x0001]
        self.at: dict[int, tuple[int, ModelDef | None, int]] = {}  # id -> (address, def, L)
        self.order: list[int] = []
        self.repeats: dict[int, int] = {}  # id -> instances of its repeating group
        for m in [1, *models]:
            if isinstance(m, tuple) and m[0] == "unknown":  # a model without a definition
                mid, d, length = m[1], None, UNKNOWN_LENGTH
            else:
                mid, n = (m[1], m[2]) if isinstance(m, tuple) else (m, REPEATS)
                d = model_def(mid)
                length = d.length
                if d.repeating is not None:
                    self.repeats[mid] = n
                    length += n * d.repeating.length
            address = base + len(self.words)
            self.at[mid] = (address, d, length)
            self.order.append(mid)
            self.words += [mid, length] + [0] * length
            if d is None:
                self.words[-length:] = [(mid + i) & 0xFFFF for i in range(length)]
        if end:
            self.words += [END_ID, 0]
        for mid in self.order:
            _, d, _ = self.at[mid]
            if d is None:
                continue
            names = list(d.points)
            for i in range(self.repeats.get(mid, 0)):
                names += [f"{d.repeating.name}[{i}].{n}" for n in d.repeating.points]
            for name in names:
                p, _ = self.point(mid, name)
                if name in ("ID", "L"):
                    continue
                if p.type == "count":
                    self.set_raw(mid, name, self.repeats.get(mid, 0))
                elif p.type == "sunssf":
                    self.set_raw(
                        mid, name, (sf or {}).get(f"{mid}.{name}", DEFAULT_SF.get(name, 0))
                    )
                elif p.type == "pad" or (not p.mandatory and p.offset % 4 == 3):
                    self.set_raw(mid, name, None)
                else:
                    self.set_raw(mid, name, filler(mid, name, p))
        for k, v in identity.items():
            self.set_raw(1, k, v)

    def span(self, mid: int) -> tuple[int, int]:
        """(first, end) addresses of model ``mid``'s body (after ID and L)."""
        address, _, length = self.at[mid]
        return address + 2, address + 2 + length

    def point(self, mid: int, name: str):
        """The point definition and its absolute address (``Group[i].Point``: instance i of the
        repeating group).
        """
        address, d, _ = self.at[mid]
        if "[" in name:
            i, pname = name.split("[", 1)[1].split("].", 1)
            g = d.repeating
            p = g.points[pname]
            return p, address + 2 + d.length + int(i) * g.length + p.offset
        p = d.point(name)
        return p, address + p.offset

    def set_raw(self, mid: int, name: str, raw) -> None:
        """Store unscaled ``raw`` in point ``name`` of model ``mid`` (None: not implemented)."""
        p, address = self.point(mid, name)
        i = address - self.base
        self.words[i : i + p.size] = encode(p, raw)

    def raw(self, mid: int, name: str):
        """The raw value of a point, decoded."""
        p, address = self.point(mid, name)
        i = address - self.base
        return decode(p, self.words[i : i + p.size])

    def sf(self, mid: int, name: str) -> int:
        """The scale factor point ``name`` is scaled by (0 without one)."""
        p, _ = self.point(mid, name)
        if p.sf is None:
            return 0
        if isinstance(p.sf, int):
            return p.sf
        return self.raw(mid, p.sf)

    def set(self, mid: int, name: str, value: float | None) -> None:
        """Store engineering ``value`` in a point, scaled by its current scale factor; clamped
        to the type's range (an overflowing simulated value saturates as a real device's does).
        """
        if value is None or (isinstance(value, float) and not math.isfinite(value)):
            self.set_raw(mid, name, None)
            return
        p, _ = self.point(mid, name)
        raw = int(round(value / 10.0 ** (self.sf(mid, name) or 0)))
        bits = 16 * p.size
        if p.type in SIGNED:
            raw = max(-(1 << (bits - 1)) + 1, min((1 << (bits - 1)) - 1, raw))
        else:
            raw = max(0, min((1 << bits) - 2, raw))
        self.set_raw(mid, name, raw)  # an accumulator at 0 reads "not implemented" (standard)

    def get(self, mid: int, name: str) -> float | None:
        """The engineering value of a point (None if not implemented)."""
        raw = self.raw(mid, name)
        sf = self.sf(mid, name)
        if raw is None or sf is None:
            return None
        return raw * 10.0**sf if sf else raw

    def has(self, mid: int) -> bool:
        """Whether the chain holds model ``mid``."""
        return mid in self.at


# points the physics and control drive, with the scale factor each has by default
class SunSpecSite:
    """The Modbus side of a simulated SunSpec site: a meter and a battery on one SiteSimulator."""

    def __init__(
        self,
        sim: SiteSimulator,
        meter_model: int = 203,
        battery_models: tuple = (124, 802, 713, 701, 704),
        base: int = 40000,
        unknown: tuple = (),
        truncate: bool = False,
        illegal: int = 0,
        sunspec: bool = True,
        sf: dict | None = None,
        state_file: str = "",
        building: str = "Building",
        clock=time.time,
    ):
        self.sim, self.clock = sim, clock
        self.lock = threading.RLock()
        self.state_file = pathlib.Path(state_file) if state_file else None

        def chain(models):
            out = []
            for i, m in enumerate(models):
                out.append(m)
                if i < len(unknown):
                    out.append(("unknown", unknown[i]))
            return out

        def ident(kind, unit):
            return {
                "Mn": "EMS simulator",
                "Md": f"SunSpec {kind}",
                "SN": f"{building}-{kind}",
                "Vr": "1.0",
                "Opt": kind,
                "DA": unit,
            }

        self.meter = DeviceImage(
            chain([meter_model, 701]), ident("meter", 1), base, not truncate, sunspec, sf
        )
        self.battery = DeviceImage(
            chain(list(battery_models)), ident("battery", 2), base, not truncate, sunspec, sf
        )
        self.meter_model = meter_model
        self.illegal, self.refuse_writes, self.sf_shift = illegal, 0, 0
        self.deadline: dict[str, float] = {}  # control model -> when its revert timer runs out
        self.writes: list[tuple[int, int, list[int]]] = []  # (unit, address, words) accepted
        self._init_control()
        self.refresh()

    # -- control ----------------------------------------------------------------------------------
    def _init_control(self):
        b, nominal_w = self.battery, self.sim.spec.nominal_power_kw * 1e3
        if b.has(124):
            b.set(124, "WChaMax", nominal_w)
            for name, v in (
                ("StorCtl_Mod", 0),
                ("InWRte", 0),
                ("OutWRte", 0),
                ("InOutWRte_WinTms", 0),
                ("InOutWRte_RvrtTms", 0),
                ("InOutWRte_RmpTms", 0),
            ):
                b.set(124, name, v)
        if b.has(704):
            for name, v in (
                ("WSetEna", 0),
                ("WSetMod", 1),
                ("WSet", 0),
                ("WSetRvrt", 0),
                ("WSetEnaRvrt", 0),
                ("WSetRvrtTms", 0),
                ("WSetRvrtRem", 0),
            ):
                b.set(704, name, v)

    def _command_124(self) -> float:
        b = self.battery
        mode, wmax = b.raw(124, "StorCtl_Mod") or 0, b.get(124, "WChaMax") or 0.0
        inw, outw = b.get(124, "InWRte") or 0.0, b.get(124, "OutWRte") or 0.0
        if mode == 1:
            return max(0.0, min(inw, 100.0)) * wmax / 100.0 * 1e-3
        if mode == 2:
            return -max(0.0, min(outw, 100.0)) * wmax / 100.0 * 1e-3
        return 0.0

    def _command_704(self) -> float:
        b = self.battery
        if b.raw(704, "WSetEna") != 1:
            return 0.0
        if b.raw(704, "WSetMod") == 0:
            pct = b.get(704, "WSetPct") or 0.0
            return -pct / 100.0 * self.sim.spec.nominal_power_kw
        return -(b.get(704, "WSet") or 0.0) * 1e-3

    def _apply(self, model: str, now: float) -> None:
        """A write to control model ``model`` landed: set the power, (re)start its timer."""
        b = self.battery
        kw = self._command_124() if model == "124" else self._command_704()
        nominal = self.sim.spec.nominal_power_kw
        self.sim.setpoint_kw = max(-nominal, min(nominal, kw))
        timer = b.raw(124, "InOutWRte_RvrtTms") if model == "124" else b.raw(704, "WSetRvrtTms")
        self.deadline.pop("124" if model == "704" else "704", None)  # the last writer commands
        if timer:
            self.deadline[model] = now + timer
        else:
            self.deadline.pop(model, None)

    def _revert(self, model: str) -> None:
        b = self.battery
        if model == "124":
            b.set(124, "StorCtl_Mod", 0)
        else:
            b.set_raw(704, "WSetEna", b.raw(704, "WSetEnaRvrt") or 0)
            b.set_raw(704, "WSet", b.raw(704, "WSetRvrt") or 0)
            b.set(704, "WSetRvrtRem", 0)
        self.sim.setpoint_kw = self._command_704() if model == "704" else 0.0
        if model == "124":
            self.sim.setpoint_kw = 0.0

    # -- physics ----------------------------------------------------------------------------------
    def tick(self) -> None:
        """Catch the physics up to now, running out any revert timer on the way."""
        with self.lock:
            now = self.clock()
            for model, at in sorted(self.deadline.items(), key=lambda kv: kv[1]):
                if at <= now:
                    self.sim.advance(at)
                    del self.deadline[model]
                    self._revert(model)
            if self.sim.advance(now):
                self._save()

    def _save(self) -> None:
        if self.state_file:
            tmp = self.state_file.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.sim.state()))
            os.replace(tmp, self.state_file)

    def set_sf(self, image: DeviceImage, mid: int, name: str, sf: int) -> None:
        """Change a scale factor at run time (the physics values are re-encoded with it)."""
        with self.lock:
            image.set_raw(mid, name, sf)
            self.refresh()

    def _sf_shift(self, image: DeviceImage, shift: int) -> None:
        for mid in image.order:
            _, d, _ = image.at[mid]
            if d is None or mid == 1:
                continue
            for name, p in d.points.items():
                if p.type == "sunssf" and mid not in (124, 704):
                    base = DEFAULT_SF.get(name, 0)
                    image.set_raw(mid, name, base + shift)

    def refresh(self) -> None:
        """Write the physics' current values into both register spaces."""
        with self.lock:
            m, b, now = self.meter, self.battery, self.clock()
            mv, bv = self.sim.meter_values(), self.sim.battery_values()
            mm = self.meter_model
            phases = {201: 1, 202: 2, 203: 3, 204: 3}[mm]
            w = mv["power"] * 1e3
            m.set(mm, "W", w)
            for i, ph in enumerate("ABC"):
                m.set(mm, f"Wph{ph}", w / phases if i < phases else None)
            m.set(mm, "TotWhImp", mv["import_energy"] * 1e3)
            m.set(mm, "TotWhExp", mv["export_energy"] * 1e3)
            m.set(mm, "Hz", 50.0)
            m.set(701, "W", mv["pv_power"] * 1e3)
            m.set(701, "TotWhInj", mv["pv_energy"] * 1e3)
            m.set(701, "TotWhAbs", 0.0)
            nameplate = bv["capacity"] * 1e3
            soh = bv["state_of_health"]
            if b.has(802):
                b.set(802, "WHRtg", nameplate)
                b.set(802, "WChaRteMax", bv["max_charge_power"] * 1e3)
                b.set(802, "WDisChaRteMax", bv["max_discharge_power"] * 1e3)
                b.set(802, "SoC", bv["soc"] * soh / 100.0)  # % of the nameplate WHRtg
                b.set(802, "SoH", soh)
                b.set(802, "W", -bv["power"] * 1e3)
            if b.has(713):
                b.set(713, "WHRtg", nameplate)
                b.set(713, "WHAvail", nameplate * bv["soc"] / 100.0 * soh / 100.0)
                b.set(713, "SoC", bv["soc"])
                b.set(713, "SoH", soh)
            if b.has(124):
                b.set(124, "ChaState", bv["soc"])
            if b.has(701):
                b.set(701, "W", -bv["power"] * 1e3)
                b.set(701, "TotWhAbs", bv["charge_energy"] * 1e3)
                b.set(701, "TotWhInj", bv["discharge_energy"] * 1e3)
            if b.has(704):
                at = self.deadline.get("704")
                b.set(704, "WSetRvrtRem", max(0, math.ceil(at - now)) if at else 0)

    # -- Modbus -----------------------------------------------------------------------------------
    def _blocked(self, image: DeviceImage, address: int, count: int) -> bool:
        if not self.illegal or not image.has(self.illegal):
            return False
        first, end = image.span(self.illegal)
        return address < end and address + count > first

    def _action(self, image: DeviceImage, unit: int):
        async def action(fc, start, address, count, registers, values):
            with self.lock:
                self.tick()
                if self._blocked(image, address, count):
                    return ExcCodes.ILLEGAL_ADDRESS
                if values is not None:
                    result = self._write(image, unit, address, list(values))
                    if result is not None:
                        return result
                self.refresh()
                registers[:] = image.words
            return None

        return action

    def _write(self, image: DeviceImage, unit: int, address: int, values: list[int]):
        if image is self.meter or self.refuse_writes == 1:
            return ExcCodes.ILLEGAL_ADDRESS if image is self.meter else ExcCodes.DEVICE_FAILURE
        if self.refuse_writes == 2:  # acknowledge, but do not take it (a device in local mode)
            return None
        touched = None
        for mid in (124, 704):
            if image.has(mid):
                first, end = image.span(mid)
                if first <= address and address + len(values) <= end:
                    touched = mid
        if touched is None:
            return ExcCodes.ILLEGAL_ADDRESS
        _, d, _ = image.at[touched]
        span = range(address, address + len(values))
        for p in d.points.values():  # only writable points, whole
            a = image.at[touched][0] + p.offset
            overlap = set(range(a, a + p.size)) & set(span)
            if overlap and (not p.writable or len(overlap) != p.size):
                return ExcCodes.ILLEGAL_ADDRESS
        i = address - image.base
        image.words[i : i + len(values)] = values
        self.writes.append((unit, address, values))
        self._apply(str(touched), self.clock())
        self._save()
        return None

    async def _silent(self, fc, start, address, count, registers, values):
        """A unit id nobody has: never answers (the client times out), as on a real bus."""
        await asyncio.sleep(5.0)
        return ExcCodes.GATEWAY_NO_RESPONSE

    async def control_action(self, fc, start, address, count, registers, values):
        """The fault control unit: 0: scale factor shift, 1: illegal model, 2: refuse/ignore."""
        if values is not None:
            regs = list(registers[:3])
            regs[address - start : address - start + len(values)] = values
            with self.lock:
                shift = regs[0] - 0x10000 if regs[0] & 0x8000 else regs[0]
                self.sf_shift = shift
                self._sf_shift(self.meter, shift)
                self._sf_shift(self.battery, shift)
                self.illegal, self.refuse_writes = regs[1], regs[2]
                self.refresh()
        return None

    def devices(
        self, meter_unit: int, battery_unit: int, control_unit: int = 0, silent: bool = True
    ) -> list:
        """The simulated devices (meter, battery and, if ``control_unit``, fault control);
        ``silent``: other unit ids get no answer (on TCP; a serial server ignores them itself).
        """
        self.meter.set_raw(1, "DA", meter_unit)
        self.battery.set_raw(1, "DA", battery_unit)
        out = []
        for unit, image in ((meter_unit, self.meter), (battery_unit, self.battery)):
            block = SimData(
                image.base, count=len(image.words), values=0, datatype=DataType.REGISTERS
            )
            out.append(SimDevice(unit, simdata=[block], action=self._action(image, unit)))
        if silent:  # any other unit id: no answer (pymodbus' simulator routes it to device 0)
            out.append(SimDevice(0, simdata=[SimData(0, count=1)], action=self._silent))
        if control_unit:
            out.append(
                SimDevice(
                    control_unit,
                    simdata=[SimData(0, count=3, values=0, datatype=DataType.REGISTERS)],
                    action=self.control_action,
                )
            )
        return out


def parse_sf(items) -> dict:
    """``MODEL.POINT=N`` options to ``{"MODEL.POINT": N}``."""
    out = {}
    for item in items or []:
        key, _, value = item.partition("=")
        if "." not in key or not value.lstrip("-").isdigit():
            raise argparse.ArgumentTypeError(f"--sf {item!r}: expected MODEL.POINT=N")
        out[key] = int(value)
    return out


def parse_args(argv=None):
    """The command line options."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_building_arguments(p)
    p.add_argument("--unit", type=int, default=1, help="meter unit id; the battery is unit+1")
    p.add_argument("--meter-unit", type=int, default=0, help="default: --unit")
    p.add_argument("--battery-unit", type=int, default=0, help="default: --unit + 1")
    p.add_argument("--control-unit", type=int, default=250, help="fault control; 0: none")
    p.add_argument("--base", type=int, default=40000, choices=(40000, 0, 50000))
    p.add_argument("--meter-model", type=int, default=203, choices=(201, 202, 203, 204))
    p.add_argument(
        "--battery-models", default="124,802,713,701,704", help="comma-separated model ids"
    )
    p.add_argument("--unknown", default="", help="comma-separated unknown model ids to insert")
    p.add_argument("--truncate", action="store_true", help="no end marker")
    p.add_argument("--illegal", type=int, default=0, help="a model answering illegal address")
    p.add_argument("--no-sunspec", action="store_true", help="no 'SunS' marker")
    p.add_argument("--sf", action="append", help="MODEL.POINT=N scale factor (repeatable)")
    p.add_argument("--serial", default="", help="serve Modbus RTU on this serial device instead")
    p.add_argument("--baudrate", type=int, default=19200, help="with --serial (<= 38400)")
    return p.parse_args(argv)


def _ids(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.split(",") if x.strip())


def build(args, clock=time.time) -> SunSpecSite:
    """The simulated site of the command line ``args``."""
    sim = simulator(args, clock)
    return SunSpecSite(
        sim,
        args.meter_model,
        _ids(args.battery_models),
        args.base,
        _ids(args.unknown),
        args.truncate,
        args.illegal,
        not args.no_sunspec,
        parse_sf(args.sf),
        args.state_file,
        sim.building_id,
        clock,
    )


async def serve(args, site: SunSpecSite | None = None, ready=None, stop=None) -> None:
    """Serve the simulated devices over Modbus TCP until SIGTERM/SIGINT (or ``stop`` is set)."""
    site = site or build(args)
    meter_unit = args.meter_unit or args.unit
    battery_unit = args.battery_unit or args.unit + 1
    if args.serial:
        server = ModbusSerialServer(
            site.devices(meter_unit, battery_unit, args.control_unit, silent=False),
            port=args.serial,
            baudrate=args.baudrate,
            allow_multiple_devices=True,
        )
    else:
        server = ModbusTcpServer(
            site.devices(meter_unit, battery_unit, args.control_unit),
            address=(args.host, args.port),
        )
    await server.serve_forever(background=True)
    port = args.serial or server.transport.sockets[0].getsockname()[1]
    if args.port_file:
        tmp = pathlib.Path(args.port_file + ".tmp")
        tmp.write_text(str(port))
        os.replace(tmp, args.port_file)
    if ready is not None:
        ready(port)
    else:
        print(
            f"sunspec_sim: meter {meter_unit}, battery {battery_unit} on "
            f"{args.serial or f'{args.host}:{port}'}",
            flush=True,
        )
    stop = stop or asyncio.Event()
    if threading.current_thread() is threading.main_thread():
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)

    async def ticker():  # revert timers act and state is saved even with nobody polling
        while True:
            site.tick()
            await asyncio.sleep(0.1)

    task = asyncio.create_task(ticker())
    await stop.wait()
    task.cancel()
    await server.shutdown()


def main(argv=None):
    """Command line entry point."""
    asyncio.run(serve(parse_args(argv if argv is not None else sys.argv[1:])))


if __name__ == "__main__":
    main()
