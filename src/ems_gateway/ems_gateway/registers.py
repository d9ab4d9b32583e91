"""Register maps in YAML, in SunSpec style, and their decoding. Pure core (no ROS, no I/O).

A map names each register with its address (holding registers, 0-based as on the wire), its type
(``int16``, ``uint16``, ``int32``, ``uint32``, ``acc32`` — an energy counter — and ``sunssf``, a
signed power-of-ten scale factor register), the scale-factor register it uses, its units, an
optional valid range in those units, an optional ``sign`` (-1 when the device counts discharge as
positive) and the ``role`` the gateway reads it as. Values are returned in the gateway's units:
kW, kWh and %.

Garbage is rejected, never passed on: SunSpec "not implemented" values (0x8000, 0xFFFF,
0x80000000, 0xFFFFFFFF), scale factors outside -10..10, and values outside the declared range.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import yaml

TYPES = {"int16": 1, "uint16": 1, "int32": 2, "uint32": 2, "acc32": 2, "sunssf": 1}
NOT_IMPLEMENTED = {
    "int16": 0x8000,
    "sunssf": 0x8000,
    "uint16": 0xFFFF,
    "int32": 0x80000000,
    "uint32": 0xFFFFFFFF,
    "acc32": 0xFFFFFFFF,
}
# units -> (dimension, factor to the gateway's unit of that dimension)
UNITS = {
    "W": ("power", 1e-3),
    "kW": ("power", 1.0),
    "Wh": ("energy", 1e-3),
    "kWh": ("energy", 1.0),
    "%": ("percent", 1.0),
}
ROLES = {  # model -> role -> (dimension, required)
    "battery": {
        "soc": ("percent", True),
        "capacity": ("energy", True),
        "state_of_health": ("percent", False),
        "max_charge_power": ("power", True),
        "max_discharge_power": ("power", True),
        "charge_energy": ("energy", True),
        "discharge_energy": ("energy", True),
        "power": ("power", False),
        "setpoint": ("power", True),
    },
    "meter": {
        "import_energy": ("energy", True),
        "export_energy": ("energy", True),
        "pv_energy": ("energy", True),
        "power": ("power", False),
        "pv_power": ("power", False),
    },
}
MAX_BLOCK = 125  # registers per Modbus read request


class RegisterMapError(ValueError):
    """A register map that cannot be used; the message names the file and field."""


class RegisterValueError(ValueError):
    """A register value rejected as garbage; the message names the register and the reason."""


@dataclasses.dataclass(frozen=True)
class Register:
    """One register of a map: where it is, how to decode it and what it is read as."""

    name: str
    address: int
    type: str
    scale: str | None = None  # name of its sunssf register
    units: str | None = None
    role: str | None = None
    minimum: float | None = None
    maximum: float | None = None
    sign: int = 1
    writable: bool = False

    @property
    def size(self) -> int:
        """Registers (16-bit words) the value takes."""
        return TYPES[self.type]

    @property
    def signed(self) -> bool:
        """Whether the raw value is two's complement."""
        return self.type in ("int16", "int32", "sunssf")


@dataclasses.dataclass(frozen=True)
class RegisterMap:
    """A device's register map: its model, its registers by name and a description."""

    model: str
    registers: dict[str, Register]
    description: str = ""

    def by_role(self, role: str) -> Register:
        """The register read as ``role``; KeyError if there is none."""
        for reg in self.registers.values():
            if reg.role == role:
                return reg
        raise KeyError(role)

    def blocks(self) -> list[tuple[int, int]]:
        """(start, count) read requests covering every register, split at gaps and at MAX_BLOCK."""
        spans = sorted((r.address, r.address + r.size) for r in self.registers.values())
        blocks: list[list[int]] = []
        for start, end in spans:
            if blocks and start <= blocks[-1][1] and end - blocks[-1][0] <= MAX_BLOCK:
                blocks[-1][1] = max(blocks[-1][1], end)
            else:
                blocks.append([start, end])
        return [(s, e - s) for s, e in blocks]

    def raw(self, registers: dict[int, int], reg: Register) -> int:
        """The register's unsigned raw value from ``{address: 16-bit word}`` (high word first)."""
        words = [registers[reg.address + i] for i in range(reg.size)]
        value = 0
        for w in words:
            value = (value << 16) | (w & 0xFFFF)
        return value

    def decode(self, registers: dict[int, int]) -> dict[str, float]:
        """Every role's value in gateway units; raises RegisterValueError naming the first bad
        register.
        """
        out = {}
        for reg in self.registers.values():
            if reg.role is None:
                continue
            out[reg.role] = self.value(registers, reg)
        return out

    def scale_factor(self, registers: dict[int, int], reg: Register) -> int:
        """The power of ten ``reg`` is scaled by, from its sunssf register (0 if it has none)."""
        if reg.scale is None:
            return 0
        sf_reg = self.registers[reg.scale]
        raw = self.raw(registers, sf_reg)
        if raw == NOT_IMPLEMENTED["sunssf"]:
            raise RegisterValueError(
                f"{sf_reg.name} (scale factor of {reg.name}): not implemented (0x8000)"
            )
        sf = _signed(raw, 16)
        if not -10 <= sf <= 10:
            raise RegisterValueError(
                f"{sf_reg.name} (scale factor of {reg.name}): {sf} outside -10..10"
            )
        return sf

    def value(self, registers: dict[int, int], reg: Register) -> float:
        """The value of ``reg`` in gateway units; RegisterValueError if it is garbage."""
        raw = self.raw(registers, reg)
        if raw == NOT_IMPLEMENTED[reg.type]:
            raise RegisterValueError(f"{reg.name}: not implemented value 0x{raw:X}")
        number = _signed(raw, 16 * reg.size) if reg.signed else raw
        scaled = number * 10.0 ** self.scale_factor(registers, reg)
        if not _in_range(reg, scaled):
            raise RegisterValueError(
                f"{reg.name}: {scaled:g} {reg.units or ''} outside [{reg.minimum}, {reg.maximum}]"
            )
        return reg.sign * scaled * UNITS[reg.units][1] if reg.units else scaled

    def encode(self, reg: Register, value: float, sf: int) -> list[int]:
        """Words for ``value`` (gateway units) in ``reg`` with scale factor ``sf``; ValueError if
        it does not fit.
        """
        if not math.isfinite(value):
            raise ValueError(f"{reg.name}: cannot encode {value}")
        in_units = reg.sign * value / (UNITS[reg.units][1] if reg.units else 1.0)
        if not _in_range(reg, in_units):
            raise ValueError(
                f"{reg.name}: {in_units:g} {reg.units} outside [{reg.minimum}, {reg.maximum}]"
            )
        number = int(round(in_units / 10.0**sf))
        bits = 16 * reg.size
        lo, hi = (
            (-(1 << (bits - 1)) + 1, (1 << (bits - 1)) - 1) if reg.signed else (0, (1 << bits) - 2)
        )
        if not lo <= number <= hi:
            raise ValueError(
                f"{reg.name}: {in_units:g} {reg.units} does not fit {reg.type} "
                f"with scale factor {sf}"
            )
        number &= (1 << bits) - 1
        return [(number >> (16 * (reg.size - 1 - i))) & 0xFFFF for i in range(reg.size)]


def _in_range(reg: Register, value: float) -> bool:
    return not (
        reg.minimum is not None
        and value < reg.minimum
        or reg.maximum is not None
        and value > reg.maximum
    )


def _signed(raw: int, bits: int) -> int:
    return raw - (1 << bits) if raw & (1 << (bits - 1)) else raw


def load_register_map(path: str | pathlib.Path) -> RegisterMap:
    """Read and check a register map file; RegisterMapError names the file and field."""
    path = pathlib.Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise RegisterMapError(f"{path}: cannot read register map: {exc}") from exc
    return parse_register_map(doc, str(path))


def parse_register_map(doc, where: str = "register map") -> RegisterMap:
    """Check a parsed register map document; RegisterMapError names ``where`` and field."""

    def fail(field: str, why: str):
        raise RegisterMapError(f"{where}: {field}: {why}")

    if not isinstance(doc, dict):
        fail("(top level)", "expected a mapping with model and registers")
    model = doc.get("model")
    if model not in ROLES:
        fail("model", f"expected one of {', '.join(ROLES)}, got {model!r}")
    entries = doc.get("registers")
    if not isinstance(entries, dict) or not entries:
        fail("registers", "expected a non-empty mapping of register name -> fields")
    known = {
        "address",
        "type",
        "scale",
        "units",
        "role",
        "min",
        "max",
        "sign",
        "access",
        "description",
    }
    registers = {}
    for name, e in entries.items():
        field = f"registers.{name}"
        if not isinstance(e, dict):
            fail(field, "expected a mapping")
        extra = set(e) - known
        if extra:
            fail(
                f"{field}.{sorted(extra)[0]}", f"unknown field (known: {', '.join(sorted(known))})"
            )
        if not isinstance(e.get("address"), int) or not 0 <= e["address"] <= 0xFFFF:
            fail(f"{field}.address", f"expected an integer 0..65535, got {e.get('address')!r}")
        if e.get("type") not in TYPES:
            fail(f"{field}.type", f"expected one of {', '.join(TYPES)}, got {e.get('type')!r}")
        units = e.get("units")
        if units is not None and units not in UNITS:
            fail(f"{field}.units", f"expected one of {', '.join(UNITS)}, got {units!r}")
        if e.get("sign", 1) not in (1, -1):
            fail(f"{field}.sign", f"expected 1 or -1, got {e.get('sign')!r}")
        if e.get("access", "r") not in ("r", "rw"):
            fail(f"{field}.access", f"expected r or rw, got {e.get('access')!r}")
        for bound in ("min", "max"):
            if bound in e and not isinstance(e[bound], (int, float)):
                fail(f"{field}.{bound}", f"expected a number, got {e[bound]!r}")
        registers[name] = Register(
            name,
            e["address"],
            e["type"],
            e.get("scale"),
            units,
            e.get("role"),
            e.get("min"),
            e.get("max"),
            e.get("sign", 1),
            e.get("access", "r") == "rw",
        )
    roles = ROLES[model]
    seen = {}
    for reg in registers.values():
        field = f"registers.{reg.name}"
        if reg.scale is not None and (
            reg.scale not in registers or registers[reg.scale].type != "sunssf"
        ):
            fail(f"{field}.scale", f"{reg.scale!r} is not a sunssf register of this map")
        if reg.role is None:
            continue
        if reg.role not in roles:
            fail(
                f"{field}.role",
                f"unknown role {reg.role!r} for a {model} (known: {', '.join(roles)})",
            )
        if reg.role in seen:
            fail(f"{field}.role", f"{reg.role!r} already given to {seen[reg.role]}")
        seen[reg.role] = reg.name
        dimension = roles[reg.role][0]
        if reg.units is None or UNITS[reg.units][0] != dimension:
            fail(f"{field}.units", f"role {reg.role} needs {dimension} units, got {reg.units!r}")
        if reg.type == "sunssf":
            fail(f"{field}.type", "a scale factor register cannot carry a role")
    missing = [r for r, (_, required) in roles.items() if required and r not in seen]
    if missing:
        fail("registers", f"no register with role {', '.join(missing)} (required for a {model})")
    if model == "battery" and not registers[seen["setpoint"]].writable:
        fail(f"registers.{seen['setpoint']}.access", "the setpoint register must be rw")
    spans = sorted((r.address, r.address + r.size, r.name) for r in registers.values())
    for (s0, e0, n0), (s1, _, n1) in zip(spans, spans[1:]):
        if s1 < e0:
            fail(f"registers.{n1}.address", f"{s1} overlaps {n0} ({s0}..{e0 - 1})")
    return RegisterMap(model, registers, str(doc.get("description", "")))
