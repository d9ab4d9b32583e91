"""A Modbus TCP server simulating one building's meter and battery inverter, for tests and demos.

The devices have their own physics, advancing on (accelerated) wall-clock time: one data step
(an hour for the CityLearn phases, the site's control step for ``--site``) lasts ``--period``
seconds from ``--epoch`` (the wall time at which step ``--epoch-step`` starts). Each step is
split into ``--substeps`` slices; in each, the battery (``ems_sim.battery.Battery``, CityLearn
1.8.0 physics at the slice's length) applies the setpoint last written, and the meter counts the
building's load and PV generation of that step plus the battery's energy as grid import/export.
Registers are laid out by the same YAML register maps the gateway reads; scale factors are fixed
by units (% -> -1, W/Wh -> 0, kW/kWh -> -3).

State (SOC, capacity, counters) is saved to ``--state-file`` after every step and write, so a
killed and restarted device keeps its counters, as a real one does; it restarts in standby. A
control unit (``--control-unit``, holding registers 0..1) injects faults: register 0 is a bitmask
of garbage values (1: battery SoC reads 250 %, 2: meter energy scale factor reads
"not implemented"), register 1 set to 1 makes the battery refuse setpoint writes with a Modbus
exception (device failure).
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import math
import os
import pathlib
import signal
import sys
import time

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import SimData, SimDevice
from pymodbus.simulator.simutils import DataType

from ems_sim.battery import Battery
from ems_site.source import community_data

from .registers import NOT_IMPLEMENTED, RegisterMap, load_register_map

SIM_SCALE = {"%": -1, "W": 0, "Wh": 0, "kW": -3, "kWh": -3}
GARBAGE_SOC, GARBAGE_METER_SF = 1, 2


@dataclasses.dataclass
class Counters:
    """The device's energy counters (kWh) since it was first started."""

    import_kwh: float = 0.0
    export_kwh: float = 0.0
    pv_kwh: float = 0.0
    charge_kwh: float = 0.0
    discharge_kwh: float = 0.0


class SiteSimulator:
    """The physics: one building's load and PV (CityLearn data) and its battery. Pure core."""

    def __init__(
        self,
        load_kwh,
        solar_kwh,
        spec,
        epoch_s: float,
        epoch_step: int,
        period_s: float,
        substeps: int,
        soc0_kwh: float = 0.0,
        step_hours: float = 1.0,
        building_id: str = "",
    ):
        self.building_id = building_id
        self.load, self.solar = load_kwh, solar_kwh
        self.spec = spec
        self.epoch_s, self.epoch_step, self.period_s, self.substeps = (
            epoch_s,
            epoch_step,
            period_s,
            substeps,
        )
        self.fraction = 1.0 / substeps
        self.slice_hours = step_hours * self.fraction  # the data hours one slice lasts
        self.battery = Battery(
            spec.capacity_kwh,
            spec.nominal_power_kw,
            spec.efficiency,
            spec.capacity_loss_coefficient,
            spec.loss_coefficient,
            soc0_kwh,
            step_hours=self.slice_hours,
        )
        self.counters = Counters()
        self.setpoint_kw = 0.0
        self.power_kw = 0.0  # building side, the last step's mean
        self.grid_kw = 0.0  # + import
        self.pv_kw = 0.0
        self.done = 0  # substeps simulated since the epoch

    def advance(self, now_s: float) -> bool:
        """Simulate every whole substep up to ``now_s``; True if any ran."""
        target = math.floor((now_s - self.epoch_s) / (self.period_s * self.fraction))
        ran = False
        while self.done < target:
            step = (self.epoch_step + self.done // self.substeps) % len(self.load)
            applied = self.battery.charge(self.setpoint_kw * self.slice_hours)
            load, pv = self.load[step] * self.fraction, self.solar[step] * self.fraction
            net = load - pv + applied
            c = self.counters
            c.import_kwh += max(net, 0.0)
            c.export_kwh += max(-net, 0.0)
            c.pv_kwh += pv
            c.charge_kwh += max(applied, 0.0)
            c.discharge_kwh += max(-applied, 0.0)
            self.power_kw = applied / self.slice_hours
            self.grid_kw = net / self.slice_hours
            self.pv_kw = pv / self.slice_hours
            self.done += 1
            ran = True
        return ran

    def battery_values(self) -> dict[str, float]:
        """What the battery inverter's registers show, by role (gateway units)."""
        b = self.battery
        return {
            "capacity": self.spec.capacity_kwh,
            "max_charge_power": self.spec.nominal_power_kw,
            "max_discharge_power": self.spec.nominal_power_kw,
            "soc": 100.0 * b.soc_kwh / b.capacity_kwh,
            "state_of_health": 100.0 * b.capacity_kwh / self.spec.capacity_kwh,
            "power": self.power_kw,
            "charge_energy": self.counters.charge_kwh,
            "discharge_energy": self.counters.discharge_kwh,
            "setpoint": self.setpoint_kw,
        }

    def meter_values(self) -> dict[str, float]:
        """What the meter's registers show, by role (gateway units)."""
        c = self.counters
        return {
            "import_energy": c.import_kwh,
            "export_energy": c.export_kwh,
            "pv_energy": c.pv_kwh,
            "power": self.grid_kw,
            "pv_power": self.pv_kw,
        }

    def state(self) -> dict:
        """Everything :meth:`restore` needs to resume (saved after every step and write)."""
        b = self.battery
        return {
            "done": self.done,
            "setpoint_kw": self.setpoint_kw,
            "soc_kwh": b.soc_kwh,
            "capacity_kwh": b.capacity_kwh,
            "previous_capacity_kwh": b._previous_capacity_kwh,
            "counters": dataclasses.asdict(self.counters),
        }

    def restore(self, state: dict) -> None:
        """Resume from a saved state; the inverter restarts in standby (setpoint 0) and stays so
        while the downtime is caught up, the meter counting the building meanwhile.
        """
        self.done, self.setpoint_kw = state["done"], 0.0
        self.battery.soc_kwh, self.battery.capacity_kwh = state["soc_kwh"], state["capacity_kwh"]
        self.battery._previous_capacity_kwh = state["previous_capacity_kwh"]
        self.counters = Counters(**state["counters"])


class RegisterImage:
    """Lays a map's registers out in one block and writes role values into it."""

    def __init__(self, regmap: RegisterMap):
        self.map = regmap
        self.start = min(r.address for r in regmap.registers.values())
        end = max(r.address + r.size for r in regmap.registers.values())
        self.count = end - self.start
        self.sf = {}
        for reg in regmap.registers.values():
            if reg.scale is not None:
                self.sf[reg.scale] = SIM_SCALE[reg.units]

    def fill(
        self, registers: list[int], values: dict[str, float], garbage: set[str] = frozenset()
    ) -> None:
        """Write ``values`` (by role) into ``registers``; the ``garbage`` registers get garbage.

        A scale factor grows (never shrinks) until every value sharing it fits its register, as a
        device rated beyond 65 kW or kWh shows in 10 W / 10 Wh units.
        """
        for reg in self.map.registers.values():
            if reg.scale is not None and reg.role in values and reg.name not in garbage:
                while not _fits(self.map, reg, values[reg.role], self.sf[reg.scale]):
                    self.sf[reg.scale] += 1
        for reg in self.map.registers.values():
            i = reg.address - self.start
            if reg.type == "sunssf":
                words = [
                    NOT_IMPLEMENTED["sunssf"]
                    if reg.name in garbage
                    else self.sf[reg.name] & 0xFFFF
                ]
            elif reg.role in values:
                value = values[reg.role]
                if reg.name in garbage:
                    value = 2.5 * (reg.maximum or 100.0) * reg.sign
                words = self.map.encode(_unchecked(reg), value, self.sf.get(reg.scale, 0))
            else:
                continue
            registers[i : i + reg.size] = words

    def setpoint_from(self, address: int, words: list[int]) -> float | None:
        """The setpoint a write of ``words`` at ``address`` sets, or None if not the setpoint."""
        reg = self.map.by_role("setpoint")
        if address != reg.address or len(words) != reg.size:
            return None
        image = {reg.address + i: w for i, w in enumerate(words)}
        image.update({self.map.registers[reg.scale].address: self.sf[reg.scale] & 0xFFFF})
        return self.map.value(image, reg)


def _fits(regmap: RegisterMap, reg, value: float, sf: int) -> bool:
    try:
        regmap.encode(_unchecked(reg), value, sf)
    except ValueError:
        return sf >= 9  # nothing fits: let encode say so
    return True


def _unchecked(reg):
    return dataclasses.replace(reg, minimum=None, maximum=None)


class SimulatedSite:
    """The Modbus side: three device ids (meter, battery, fault control), one SiteSimulator."""

    def __init__(
        self, sim: SiteSimulator, meter_map: RegisterMap, battery_map: RegisterMap, state_file: str
    ):
        self.sim = sim
        self.meter = RegisterImage(meter_map)
        self.battery = RegisterImage(battery_map)
        self.state_file = pathlib.Path(state_file) if state_file else None
        self.garbage = 0
        self.refuse_writes = False

    def _tick(self) -> None:
        if self.sim.advance(time.time()):
            self._save()

    def _save(self) -> None:
        if self.state_file:
            tmp = self.state_file.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.sim.state()))
            os.replace(tmp, self.state_file)

    async def meter_action(self, fc, start, address, count, registers, values):
        """Modbus callback of the meter: catch up the physics and fill the registers; read-only."""
        self._tick()
        garbage = (
            {self.meter.map.by_role("import_energy").scale}
            if self.garbage & GARBAGE_METER_SF
            else set()
        )
        self.meter.fill(registers, self.sim.meter_values(), garbage)
        return ExcCodes.ILLEGAL_ADDRESS if values is not None else None  # a meter is read-only

    async def battery_action(self, fc, start, address, count, registers, values):
        """Modbus callback of the battery: take a setpoint write, then fill the registers."""
        self._tick()
        if values is not None:
            if self.refuse_writes:
                return ExcCodes.DEVICE_FAILURE
            setpoint = self.battery.setpoint_from(address, list(values))
            if setpoint is None:
                return ExcCodes.ILLEGAL_ADDRESS
            self.sim.setpoint_kw = setpoint
            self._save()
        garbage = {self.battery.map.by_role("soc").name} if self.garbage & GARBAGE_SOC else set()
        self.battery.fill(registers, self.sim.battery_values(), garbage)
        return None

    async def control_action(self, fc, start, address, count, registers, values):
        """Modbus callback of the fault control unit: a write sets the fault flags."""
        if values is not None:
            regs = list(registers[:2])
            regs[address - start : address - start + len(values)] = values
            self.garbage, self.refuse_writes = regs[0], bool(regs[1])
        return None

    def devices(self, meter_unit: int, battery_unit: int, control_unit: int) -> list[SimDevice]:
        """The three simulated devices (meter, battery, fault control) with these unit ids."""

        def block(image):
            return [SimData(image.start, count=image.count, values=0, datatype=DataType.REGISTERS)]

        return [
            SimDevice(meter_unit, simdata=block(self.meter), action=self.meter_action),
            SimDevice(battery_unit, simdata=block(self.battery), action=self.battery_action),
            SimDevice(
                control_unit,
                simdata=[SimData(0, count=2, values=0, datatype=DataType.REGISTERS)],
                action=self.control_action,
            ),
        ]


def add_building_arguments(p: argparse.ArgumentParser) -> None:
    """The options every simulated building takes (this simulator's and sunspec_sim's): where
    it listens, whose data, its clock and its state.
    """
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=0, help="0: any free port (see --port-file)")
    p.add_argument("--port-file", default="", help="write the bound port here once listening")
    p.add_argument("--phase", default="3")
    p.add_argument("--site", default="", help="a site folder (site.yaml); instead of --phase")
    p.add_argument("--building", default="11")
    p.add_argument(
        "--period", type=float, default=0.0, help="wall seconds per data step; 0: real time"
    )
    p.add_argument(
        "--epoch",
        type=float,
        default=0.0,
        help="wall time (unix s) at which --epoch-step starts; 0: now",
    )
    p.add_argument("--epoch-step", type=int, default=0)
    p.add_argument("--substeps", type=int, default=60)
    p.add_argument("--soc0", type=float, default=0.0, help="initial SOC [kWh]")
    p.add_argument(
        "--state-file", default="", help="persist the device state here (kept across restarts)"
    )


def simulator(args, clock=time.time) -> SiteSimulator:
    """The physics of the building ``args`` name, resumed from its state file if there is one."""
    data = community_data(args.site, args.phase, [args.building])
    sim = SiteSimulator(
        data.non_shiftable_load_kwh[:, 0],
        data.solar_generation_kwh[:, 0],
        data.batteries[0],
        args.epoch or clock(),
        args.epoch_step,
        args.period or data.step_hours * 3600.0,
        args.substeps,
        args.soc0,
        data.step_hours,
        data.building_ids[0],
    )
    if args.state_file and os.path.exists(args.state_file):
        sim.restore(json.loads(pathlib.Path(args.state_file).read_text()))
    return sim


def parse_args(argv=None):
    """The command line options."""
    from ament_index_python.packages import get_package_share_directory

    share = pathlib.Path(get_package_share_directory("ems_gateway")) / "config"
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_building_arguments(p)
    p.add_argument("--meter-map", default=str(share / "vendor_meter.yaml"))
    p.add_argument("--battery-map", default=str(share / "vendor_battery.yaml"))
    p.add_argument("--meter-unit", type=int, default=1)
    p.add_argument("--battery-unit", type=int, default=2)
    p.add_argument("--control-unit", type=int, default=250)
    return p.parse_args(argv)


async def serve(args) -> None:
    """Serve the simulated devices over Modbus TCP until SIGTERM or SIGINT."""
    sim = simulator(args)
    site = SimulatedSite(
        sim,
        load_register_map(args.meter_map),
        load_register_map(args.battery_map),
        args.state_file,
    )
    server = ModbusTcpServer(
        site.devices(args.meter_unit, args.battery_unit, args.control_unit),
        address=(args.host, args.port),
    )
    await server.serve_forever(background=True)
    port = server.transport.sockets[0].getsockname()[1]
    if args.port_file:
        tmp = pathlib.Path(args.port_file + ".tmp")
        tmp.write_text(str(port))
        os.replace(tmp, args.port_file)
    print(f"sim_device: {sim.building_id} on {args.host}:{port}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    await server.shutdown()


def main(argv=None):
    """Command line entry point."""
    asyncio.run(serve(parse_args(argv if argv is not None else sys.argv[1:])))


if __name__ == "__main__":
    main()
