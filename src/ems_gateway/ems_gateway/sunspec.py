"""SunSpec devices as the standard defines them: discovery, the official models, roles, control.

The model definitions are the SunSpec Alliance's own JSON files, shipped by pysunspec2 and loaded
at run time (:func:`model_def`): every point's offset, type, size, scale-factor point, units,
access and symbols come from there, none is typed in here. Non-repeating groups are flattened
into the model's points (``PFWInj.PF``); a repeating group is kept as a :class:`GroupDef` whose
instances follow the fixed block (their number comes from the model length ``L``).

Discovery (:func:`discover`): the "SunS" marker is looked for at 40000, then 0, then 50000; the
model chain (ID, L) is walked to the 0xFFFF end marker. A chain that stops early (an illegal
address or a read failure where the next header should be) is kept as far as it went, with a
note; models without a definition are listed as unknown and skipped. Model 1 gives the identity.

Decoding (:func:`decode`): every SunSpec type, its "not implemented" value read as None. Scale
factors are read from the device with every reading, never cached (a device may change them).

:class:`SunSpecDevice` has the interface of ``devices.ModbusDevice`` (it is one: the reconnect
backoff and fault kinds are inherited) and maps discovered models to the gateway's roles:

* meter: ``import_energy``/``export_energy``/``power`` from a meter model 201-204 (TotWhImp,
  TotWhExp, W; + import), ``pv_energy``/``pv_power`` from a 701 on the same unit (TotWhInj, W).
* battery: ``soc``/``state_of_health``/``capacity``/``max_*_power`` from 802 (preferred) or 713
  (and 124's WChaMax for the power ratings when neither gives them), ``charge_energy``/
  ``discharge_energy``/``power`` from the battery inverter's 701 (TotWhAbs, TotWhInj, -W), and
  the ``setpoint`` (+ charge, kW) written through model 124 or 704 (``control``), with the
  device-side revert timer set on every write and every write read back.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import pathlib
import struct
import time

import sunspec2

from .devices import DeviceError, Endpoint, Fault, ModbusDevice, SerialEndpoint, parse_endpoint

MODEL_DIR = pathlib.Path(sunspec2.__file__).parent / "models" / "json"
BASES = (40000, 0, 50000)
MARKER = (0x5375, 0x6E53)  # "SunS"
END_ID = 0xFFFF
MAX_READ = 125  # registers per read request

SIZES = {
    "int16": 1,
    "uint16": 1,
    "count": 1,
    "acc16": 1,
    "enum16": 1,
    "bitfield16": 1,
    "sunssf": 1,
    "pad": 1,
    "int32": 2,
    "uint32": 2,
    "acc32": 2,
    "enum32": 2,
    "bitfield32": 2,
    "ipaddr": 2,
    "float32": 2,
    "int64": 4,
    "uint64": 4,
    "acc64": 4,
    "float64": 4,
    "eui48": 4,
    "ipv6addr": 8,
}
SIGNED = {"int16", "int32", "int64", "sunssf"}
# the raw (unsigned) "not implemented" value of each integer type; accumulators are 0
UNIMPLEMENTED = {
    "int16": 0x8000,
    "sunssf": 0x8000,
    "uint16": 0xFFFF,
    "count": 0xFFFF,
    "enum16": 0xFFFF,
    "bitfield16": 0xFFFF,
    "acc16": 0,
    "int32": 0x80000000,
    "uint32": 0xFFFFFFFF,
    "enum32": 0xFFFFFFFF,
    "bitfield32": 0xFFFFFFFF,
    "acc32": 0,
    "ipaddr": 0,
    "int64": 0x8000000000000000,
    "uint64": 0xFFFFFFFFFFFFFFFF,
    "acc64": 0,
    "float32": 0x7FC00000,
    "float64": 0x7FF8000000000000,
    "ipv6addr": 0,
    "eui48": 0xFFFFFFFFFFFFFFFF,
}
# units strings of the definitions (they are not uniform: "Wh", "WH", "%", "Pct") -> gateway
UNITS = {"W": 1e-3, "Wh": 1e-3, "WH": 1e-3, "%": 1.0, "Pct": 1.0}
METERS = (201, 202, 203, 204)  # single phase, split phase, wye, delta
BATTERY_MODELS = (802, 713)  # in order of preference
CONTROLS = ("124", "704")


class SunSpecError(RuntimeError):
    """A device that is not (or not usably) SunSpec; the message says what was found."""


# -- the definitions ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class PointDef:
    """One point: offset from the model's ID register, type, size and how to read it."""

    name: str
    offset: int
    type: str
    size: int
    sf: str | int | None = None  # a sunssf point's name, or a fixed power of ten
    units: str | None = None
    access: str = "R"
    mandatory: bool = False
    static: bool = False
    symbols: tuple[tuple[str, int], ...] = ()

    @property
    def writable(self) -> bool:
        """Whether the standard lets a client write it."""
        return self.access == "RW"


@dataclasses.dataclass(frozen=True)
class GroupDef:
    """A repeating group: its points' offsets are relative to the start of one instance."""

    name: str
    length: int
    count: int | str  # a number, a point naming the number, or 0: as many as the length holds
    points: dict[str, PointDef]


@dataclasses.dataclass(frozen=True)
class ModelDef:
    """A model: its fixed block's points (ID and L included) and an optional repeating group."""

    id: int
    name: str
    label: str
    length: int  # registers of the fixed block after ID and L: the L of a model without repeats
    points: dict[str, PointDef]
    repeating: GroupDef | None = None

    def point(self, name: str) -> PointDef:
        """The fixed block's point ``name``; KeyError names the model."""
        try:
            return self.points[name]
        except KeyError:
            raise KeyError(f"model {self.id} has no point {name}") from None


def _points(group: dict, offset: int, prefix: str, out: dict) -> tuple[int, list]:
    """Flatten ``group``'s points and its non-repeating groups from ``offset``; returns the end
    offset and the repeating groups found (name prefix, definition).
    """
    repeating = []
    for p in group.get("points", []):
        size = int(p.get("size", SIZES.get(p["type"], 1)))
        sf = p.get("sf")
        if isinstance(sf, str):
            try:
                sf = int(sf)
            except ValueError:
                pass
        out[prefix + p["name"]] = PointDef(
            prefix + p["name"],
            offset,
            p["type"],
            size,
            sf,
            (p.get("units") or "").strip() or None,
            p.get("access", "R"),
            p.get("mandatory") == "M",
            p.get("static") == "S",
            tuple((s["name"], int(s["value"])) for s in p.get("symbols", [])),
        )
        offset += size
    for g in group.get("groups", []):
        count = g.get("count", 1)
        if count == 1:
            offset, more = _points(g, offset, f"{prefix}{g['name']}.", out)
            repeating += more
        else:
            repeating.append((prefix, g))
    return offset, repeating


@functools.lru_cache(maxsize=None)
def model_def(model_id: int) -> ModelDef | None:
    """The official definition of model ``model_id``, or None if the standard has none."""
    path = MODEL_DIR / f"model_{model_id}.json"
    if not path.exists():
        return None
    doc = json.loads(path.read_text())
    top = doc["group"]
    points: dict[str, PointDef] = {}
    end, repeating = _points(top, 0, "", points)
    group = None
    if repeating:
        prefix, g = repeating[0]  # the supported models have at most one
        gpoints: dict[str, PointDef] = {}
        glen, _ = _points(g, 0, "", gpoints)
        count = g.get("count", 0)
        group = GroupDef(prefix + g["name"], glen, count, gpoints)
    return ModelDef(int(doc["id"]), top["name"], top.get("label", ""), end - 2, points, group)


# -- the types ------------------------------------------------------------------------------------
def _unsigned(words) -> int:
    value = 0
    for w in words:
        value = (value << 16) | (int(w) & 0xFFFF)
    return value


def decode(point: PointDef, words) -> int | float | str | None:
    """The raw value of ``point`` (before scaling) from its words; None if not implemented."""
    t = point.type
    words = list(words)
    if len(words) != point.size:
        raise ValueError(f"{point.name}: {len(words)} words for a {point.size}-word {t}")
    if t == "string":
        raw = b"".join(struct.pack(">H", w & 0xFFFF) for w in words)
        text = raw.split(b"\0", 1)[0].decode("utf-8", "replace").rstrip()
        return text or None
    if t == "pad":
        return None
    raw = _unsigned(words)
    if t in ("float32", "float64"):
        fmt = (">I", ">f") if t == "float32" else (">Q", ">d")
        value = struct.unpack(fmt[1], struct.pack(fmt[0], raw))[0]
        return None if math.isnan(value) else value
    if t == "ipv6addr":
        return None if raw == 0 else raw.to_bytes(16, "big").hex(":", 2)
    if t == "eui48":
        return None if raw == UNIMPLEMENTED[t] else (raw & 0xFFFFFFFFFFFF).to_bytes(6).hex(":")
    if raw == UNIMPLEMENTED[t]:
        return None
    if t in SIGNED:
        bits = 16 * point.size
        return raw - (1 << bits) if raw >> (bits - 1) else raw
    return raw


def encode(point: PointDef, value) -> list[int]:
    """The words of ``point`` holding raw ``value`` (None: the "not implemented" value)."""
    t, n = point.type, point.size
    if t == "string":
        data = (value or "").encode("utf-8")
        if len(data) > 2 * n:
            raise ValueError(f"{point.name}: {value!r} longer than {2 * n} bytes")
        data = data.ljust(2 * n, b"\0")
        return [int.from_bytes(data[i : i + 2], "big") for i in range(0, 2 * n, 2)]
    if t == "pad":
        return [0x8000] * n
    if value is None:
        raw = UNIMPLEMENTED.get(t, 0)
    elif t in ("float32", "float64"):
        fmt = (">f", ">I") if t == "float32" else (">d", ">Q")
        raw = struct.unpack(fmt[1], struct.pack(fmt[0], float(value)))[0]
    elif t == "ipv6addr":
        raw = int(str(value).replace(":", ""), 16)
    elif t == "eui48":
        raw = int(str(value).replace(":", ""), 16)
    else:
        raw = int(value)
        bits = 16 * n
        lo, hi = (
            (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if t in SIGNED else (0, (1 << bits) - 1)
        )
        if not lo <= raw <= hi:
            raise ValueError(f"{point.name}: {raw} does not fit {t}")
        raw &= (1 << bits) - 1
    return [(raw >> (16 * (n - 1 - i))) & 0xFFFF for i in range(n)]


# -- discovery ------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ModelInstance:
    """A model found in a device's chain: its ID, where its ID register is, and its length L."""

    id: int
    address: int
    length: int

    @property
    def definition(self) -> ModelDef | None:
        """The standard's definition, or None for a model the standard does not define."""
        return model_def(self.id)

    @property
    def name(self) -> str:
        """The model's name in the definitions (``unknown`` without one)."""
        d = self.definition
        return d.name if d else "unknown"


@dataclasses.dataclass(frozen=True)
class Identity:
    """Model 1 (common): manufacturer, model, serial number, version, options."""

    manufacturer: str | None
    model: str | None
    serial: str | None
    version: str | None
    options: str | None = None
    device_address: int | None = None


@dataclasses.dataclass(frozen=True)
class Discovery:
    """What discovery found: the base address, the model chain, the identity, notes."""

    base: int
    models: tuple[ModelInstance, ...]
    identity: Identity | None
    notes: tuple[str, ...] = ()

    def find(self, model_id: int) -> ModelInstance | None:
        """The first instance of model ``model_id``, or None."""
        return next((m for m in self.models if m.id == model_id), None)

    def as_dict(self) -> dict:
        """Plain data (for JSON and logs)."""
        return {
            "base": self.base,
            "identity": dataclasses.asdict(self.identity) if self.identity else None,
            "models": [
                {"id": m.id, "name": m.name, "address": m.address, "length": m.length}
                for m in self.models
            ],
            "notes": list(self.notes),
        }


class Reader:
    """Register reads through a ``devices.ModbusDevice``'s request path (faults, backoff)."""

    def __init__(self, device: ModbusDevice):
        self.device = device

    def read(self, address: int, count: int) -> list[int]:
        """``count`` holding registers from ``address``, in requests of at most MAX_READ."""
        out: list[int] = []
        unit = self.device.endpoint.unit_id
        while len(out) < count:
            start, n = address + len(out), min(MAX_READ, count - len(out))
            response = self.device._request(
                f"read {start}+{n}",
                lambda c, s=start, k=n: c.read_holding_registers(s, count=k, device_id=unit),
            )
            if len(response.registers) != n:
                raise DeviceError(
                    Fault.GARBAGE,
                    f"{self.device.name}: read {start}+{n}: "
                    f"got {len(response.registers)} registers",
                )
            out += response.registers
        return out

    def write(self, address: int, words: list[int]) -> None:
        """Write ``words`` from ``address`` (one request)."""
        unit = self.device.endpoint.unit_id
        self.device._request(
            f"write {address}+{len(words)}",
            lambda c: c.write_registers(address, words, device_id=unit),
        )


def discover(reader: Reader) -> Discovery:
    """Find the SunSpec base, walk the model chain and read model 1.

    Raises SunSpecError when no base holds "SunS" (the device answers, but is not SunSpec) and
    DeviceError when the device does not answer at all.
    """
    name = reader.device.name
    base, tried = None, []
    for candidate in BASES:
        try:
            words = reader.read(candidate, 2)
        except DeviceError as exc:
            if exc.kind is not Fault.EXCEPTION:
                raise
            code = str(exc).rsplit(" ", 1)[-1]
            tried.append(f"{candidate}: exception {code}")
            continue
        if tuple(words) == MARKER:
            base = candidate
            break
        tried.append(f"{candidate}: {words[0]:04X} {words[1]:04X}")
    if base is None:
        raise SunSpecError(
            f"{name}: no SunSpec marker ('SunS') at 40000, 0 or 50000 ({', '.join(tried)})"
        )
    models, notes = [], []
    address = base + 2
    while True:
        if address + 1 > 0xFFFF:
            notes.append(f"chain runs past the register space at {address}")
            break
        try:
            mid, length = reader.read(address, 2)
        except DeviceError as exc:
            if exc.kind is not Fault.EXCEPTION:
                raise
            notes.append(f"truncated chain: no model header at {address} ({exc}); kept the rest")
            break
        if mid == END_ID:
            break
        if mid == 0:
            notes.append(f"truncated chain: model id 0 at {address}; kept the rest")
            break
        models.append(ModelInstance(mid, address, length))
        d = model_def(mid)
        if d is None:
            notes.append(f"unknown model {mid} at {address} (length {length}): skipped")
        elif length < d.length:
            notes.append(f"model {mid} at {address}: length {length} < the standard's {d.length}")
        address += 2 + length
    identity = None
    common = next((m for m in models if m.id == 1), None)
    if common is not None:
        try:
            v = read_model(reader, common)
            identity = Identity(
                v.get("Mn"), v.get("Md"), v.get("SN"), v.get("Vr"), v.get("Opt"), v.get("DA")
            )
        except DeviceError as exc:
            if exc.kind is not Fault.EXCEPTION:
                raise
            notes.append(f"model 1 unreadable: {exc}")
    return Discovery(base, tuple(models), identity, tuple(notes))


def scale(value, sf: int | None):
    """``value * 10**sf``, rounded to the scale factor's digits (None if either is missing)."""
    if value is None or sf is None:
        return None
    return round(value * 10.0**sf, max(0, -sf)) if sf else value


def values(definition: ModelDef, words: list[int], length: int | None = None) -> dict:
    """Every point's value (scale factors applied) from a model's words, ID register first.

    A point whose scale factor is not implemented (or outside -10..10) reads as None. Repeating
    group instances are named ``Group[i].Point``.
    """
    raws: dict[str, object] = {}

    def take(points: dict[str, PointDef], start: int, prefix: str):
        for p in points.values():
            chunk = words[start + p.offset : start + p.offset + p.size]
            if len(chunk) == p.size:
                raws[prefix + p.name] = decode(p, chunk)

    take(definition.points, 0, "")
    g = definition.repeating
    instances = []
    if g is not None and g.length:
        available = ((length if length is not None else len(words) - 2) - definition.length) // (
            g.length
        )
        instances = range(max(0, available))
        for i in instances:
            take(g.points, 2 + definition.length + i * g.length, f"{g.name}[{i}].")

    def sf_of(p: PointDef, prefix: str):
        if p.sf is None:
            return 0
        if isinstance(p.sf, int):
            return p.sf
        sf = raws.get(prefix + p.sf, raws.get(p.sf))
        return sf if isinstance(sf, int) and -10 <= sf <= 10 else None

    out = {}
    for name, p in definition.points.items():
        if name in raws:
            out[name] = scale(raws[name], sf_of(p, "")) if p.sf is not None else raws[name]
    if g is not None:
        for i in instances:
            prefix = f"{g.name}[{i}]."
            for p in g.points.values():
                if prefix + p.name in raws:
                    v = raws[prefix + p.name]
                    out[prefix + p.name] = scale(v, sf_of(p, prefix)) if p.sf is not None else v
    return out


def read_model(reader: Reader, model: ModelInstance) -> dict:
    """Read a discovered model (ID, L and ``length`` registers) and decode every point."""
    definition = model.definition
    if definition is None:
        raise SunSpecError(f"model {model.id} has no definition")
    words = reader.read(model.address, model.length + 2)
    return values(definition, words, model.length)


# -- the gateway's view ---------------------------------------------------------------------------
def _kw(value):
    return None if value is None else value * 1e-3


def _pick(out: dict, sources: dict, role: str, candidates) -> None:
    """Set ``role`` to the first of ``(source, value)`` that is implemented."""
    for source, value in candidates:
        if value is not None:
            out[role], sources[role] = value, source
            return
    out[role] = None
    sources[role] = " / ".join(source for source, _ in candidates)


def meter_roles(models: dict[int, dict], sources: dict | None = None) -> dict[str, float | None]:
    """A meter device's roles (kWh, kW) from its decoded models ``{model id: values}``;
    ``sources`` (if given) gets the point each role came from.
    """
    sources = {} if sources is None else sources
    out: dict[str, float | None] = {}
    mid = next((m for m in METERS if m in models), None)
    if mid is not None:
        meter = models[mid]
        # a fresh accumulator reads 0, the standard's "not implemented" for acc: taken as 0 kWh,
        # but only with a usable scale factor (else the value cannot be read at all)
        usable = meter.get("TotWh_SF") is not None
        for role, point in (("import_energy", "TotWhImp"), ("export_energy", "TotWhExp")):
            value = (_kw(meter.get(point)) or 0.0) if usable else None
            _pick(out, sources, role, [(f"{mid} {point}", value)])
        _pick(out, sources, "power", [(f"{mid} W", _kw(meter.get("W")))])
    if 701 in models:
        pv = models[701]
        _pick(out, sources, "pv_energy", [("701 TotWhInj (PV)", _kw(pv.get("TotWhInj")))])
        _pick(out, sources, "pv_power", [("701 W (PV)", _kw(pv.get("W")))])
    return out


def battery_roles(models: dict[int, dict], sources: dict | None = None) -> dict[str, float | None]:
    """A battery device's roles (%, kWh, kW, + charge) from its decoded models, each from the
    first model that implements it (802, then 713, then 124); ``sources`` as meter_roles'.
    """
    sources = {} if sources is None else sources
    out: dict[str, float | None] = {}

    def get(mid, point):
        return (models.get(mid) or {}).get(point)

    if not ({802, 713, 124, 701} & set(models)):
        return out
    soh = get(802, "SoH") if get(802, "SoH") is not None else get(713, "SoH")
    soc802 = get(802, "SoC")  # in % of the nameplate WHRtg: to % of the capacity left
    if soc802 is not None and soh:
        soc802 = soc802 * 100.0 / soh
    # 713: WHAvail = WHRtg * SoC * SoH, its SoC is of the capacity left already
    _pick(out, sources, "soc", [("802 SoC / SoH", soc802), ("713 SoC", get(713, "SoC"))])
    _pick(
        out,
        sources,
        "capacity",
        [("802 WHRtg", _kw(get(802, "WHRtg"))), ("713 WHRtg", _kw(get(713, "WHRtg")))],
    )
    _pick(out, sources, "state_of_health", [("802 SoH", get(802, "SoH")), ("713 SoH", soh)])
    wmax = _kw(get(124, "WChaMax"))
    _pick(
        out,
        sources,
        "max_charge_power",
        [("802 WChaRteMax", _kw(get(802, "WChaRteMax"))), ("124 WChaMax", wmax)],
    )
    _pick(
        out,
        sources,
        "max_discharge_power",
        [("802 WDisChaRteMax", _kw(get(802, "WDisChaRteMax"))), ("124 WChaMax", wmax)],
    )
    _pick(out, sources, "charge_energy", [("701 TotWhAbs", _kw(get(701, "TotWhAbs")))])
    _pick(out, sources, "discharge_energy", [("701 TotWhInj", _kw(get(701, "TotWhInj")))])
    w = get(701, "W")  # + injection (discharge) in 701
    _pick(out, sources, "power", [("-701 W", None if w is None else -w * 1e-3)])
    if out.get("state_of_health") is None:
        out.pop("state_of_health", None)
        sources.pop("state_of_health", None)
    return out


ROLE_SOURCES = {
    "import_energy": "20x TotWhImp",
    "export_energy": "20x TotWhExp",
    "pv_energy": "701 TotWhInj (PV inverter)",
    "soc": "802 SoC / 713 SoC",
    "capacity": "802 WHRtg / 713 WHRtg",
    "max_charge_power": "802 WChaRteMax / 124 WChaMax",
    "max_discharge_power": "802 WDisChaRteMax / 124 WChaMax",
    "charge_energy": "701 TotWhAbs (battery inverter)",
    "discharge_energy": "701 TotWhInj (battery inverter)",
}
REQUIRED = {
    "meter": ("import_energy", "export_energy", "pv_energy"),
    "battery": (
        "soc",
        "capacity",
        "max_charge_power",
        "max_discharge_power",
        "charge_energy",
        "discharge_energy",
    ),
}
NEEDED_MODELS = {"meter": (*METERS, 701), "battery": (802, 713, 124, 701, 704)}


def _merge(writes: list[tuple[int, list[int]]]) -> list[tuple[int, list[int]]]:
    """Join consecutive writes of adjacent registers into one request, keeping their order."""
    out: list[tuple[int, list[int]]] = []
    for address, words in writes:
        if out and out[-1][0] + len(out[-1][1]) == address:
            out[-1] = (out[-1][0], out[-1][1] + words)
        else:
            out.append((address, list(words)))
    return out


@dataclasses.dataclass(frozen=True)
class SunSpecConfig:
    """A SunSpec device of the site file: where it answers, and (a battery) how to control it."""

    endpoint: Endpoint | SerialEndpoint
    control: str = "124"
    revert_s: int = 60


def parse_device_config(d: dict, kind: str, where: str = "device") -> SunSpecConfig:
    """Check a site file's SunSpec device mapping: ``{host, port, unit_id}`` (Modbus TCP) or
    ``{serial, baudrate, unit_id}`` (Modbus RTU), a battery's optional ``control`` ("124" or
    "704") and ``revert_s`` (0..65535 s); ValueError names ``where`` and the field.
    """

    def fail(key, why):
        raise ValueError(f"{where}.{key}: {why}")

    def integer(key, lo, hi, default=None):
        v = d.get(key, default)
        if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
            fail(key, f"expected an integer {lo}..{hi}, got {v!r}")
        return v

    endpoint = parse_endpoint(d, where)
    control = str(d.get("control", "124"))
    if kind == "battery" and control not in CONTROLS:
        fail("control", f'expected "124" or "704", got {d.get("control")!r}')
    return SunSpecConfig(endpoint, control, integer("revert_s", 0, 0xFFFF, 60))


def setpoint_124(v: dict) -> float | None:
    """The setpoint (kW, + charge) model 124's readback commands (None: cannot tell)."""
    mode, wmax = v.get("StorCtl_Mod"), v.get("WChaMax")
    if mode is None or wmax is None:
        return None
    inw, outw = v.get("InWRte") or 0.0, v.get("OutWRte") or 0.0
    if mode == 1:
        return inw * wmax / 100.0 * 1e-3
    if mode == 2:
        return -outw * wmax / 100.0 * 1e-3
    return 0.0  # 3: both limits (at 0: hold); 0: the device's local mode


def setpoint_704(v: dict) -> float | None:
    """The setpoint (kW, + charge) model 704's readback commands (None: cannot tell)."""
    if v.get("WSetEna") != 1:
        return 0.0
    w = v.get("WSet")
    return None if w is None else -w * 1e-3


class SunSpecDevice(ModbusDevice):
    """A SunSpec meter or battery inverter, discovered, read and written like a ModbusDevice.

    ``endpoint``: an ``Endpoint`` (Modbus TCP) or a :class:`SerialEndpoint` (Modbus RTU).
    ``kind``: ``meter`` or ``battery``; ``control``: ``"124"`` or ``"704"`` (batteries), the
    model the setpoint goes through; ``revert_s``: the device-side revert timer set with every
    write (0: not set). Each write is read back; a device that did not take it raises a
    DeviceError of kind ``exception`` (a refused write).
    """

    def __init__(
        self,
        name: str,
        endpoint: Endpoint | SerialEndpoint,
        kind: str,
        control: str = "124",
        revert_s: int = 60,
        timeout_s: float = 0.5,
        backoff_min_s: float = 0.5,
        backoff_max_s: float = 30.0,
        clock=time.monotonic,
        log=None,
    ):
        if kind not in REQUIRED:
            raise ValueError(f"{name}: kind must be meter or battery, got {kind!r}")
        if kind == "battery" and str(control) not in CONTROLS:
            raise ValueError(
                f"{name}: control must be one of {', '.join(CONTROLS)}, got {control!r}"
            )
        if not 0 <= int(revert_s) <= 0xFFFF:
            raise ValueError(f"{name}: revert_s must be 0..65535, got {revert_s!r}")
        super().__init__(name, endpoint, None, timeout_s, backoff_min_s, backoff_max_s, clock)
        self.kind, self.control, self.revert_s = kind, str(control), int(revert_s)
        self.reader = Reader(self)
        self.discovery: Discovery | None = None
        self.log = log or (lambda text: None)
        self.last_models: dict[int, dict] = {}
        self.unreadable: dict[int, str] = {}  # model id -> the exception it answered with

    # -- discovery --------------------------------------------------------------------------------
    def discover(self) -> Discovery:
        """The device's models (discovered once per connection); logs identity and models."""
        if self.discovery is None:
            try:
                found = discover(self.reader)
            except SunSpecError as exc:
                raise DeviceError(Fault.GARBAGE, str(exc)) from exc
            self._check(found)
            self.discovery = found
            ident = found.identity
            who = (
                f"{ident.manufacturer} {ident.model} SN {ident.serial} version {ident.version}"
                if ident
                else "no model 1"
            )
            chain = ", ".join(f"{m.id}@{m.address}+{m.length}" for m in found.models)
            self.log(f"{self.name}: SunSpec {who} at base {found.base}: models {chain}")
            for note in found.notes:
                self.log(f"{self.name}: {note}")
        return self.discovery

    def _check(self, found: Discovery) -> None:
        ids = {m.id for m in found.models}

        def need(cond, what):
            if not cond:
                raise DeviceError(
                    Fault.GARBAGE,
                    f"{self.name}: SunSpec device without {what} "
                    f"(found {', '.join(map(str, sorted(ids))) or 'no models'})",
                )

        if self.kind == "meter":
            need(ids & set(METERS), "a meter model 201-204")
            need(701 in ids, "a 701 (PV inverter) for pv_energy")
        else:
            need(ids & {802, 713}, "a storage model 802 or 713")
            need(701 in ids, "a 701 (battery inverter) for the energy counters")
            need(int(self.control) in ids, f"the control model {self.control}")

    def _models(self) -> dict[int, dict]:
        """Every needed model the device answers for; one answering with a Modbus exception
        (e.g. "illegal address" for a model its chain lists) is left out, and noted once.
        """
        found = self.discover()
        out = {}
        for mid in NEEDED_MODELS[self.kind]:
            model = found.find(mid)
            if model is None or model.definition is None:
                continue
            try:
                out[mid] = read_model(self.reader, model)
            except DeviceError as exc:
                if exc.kind is not Fault.EXCEPTION:
                    raise
                if mid not in self.unreadable:
                    self.log(f"{self.name}: model {mid} listed but unreadable: {exc}")
                self.unreadable[mid] = str(exc)
            else:
                self.unreadable.pop(mid, None)
        return out

    def _request(self, what, call):
        try:
            return super()._request(what, call)
        except DeviceError as exc:
            if exc.kind in (Fault.OFFLINE, Fault.TIMEOUT):
                self.discovery = None  # another device may answer after a reconnect
            raise

    # -- ModbusDevice's interface -----------------------------------------------------------------
    def read_models(self) -> dict[int, dict]:
        """Every needed model's decoded points ``{model id: {point: value}}``."""
        models = self._models()
        self.last_models = models
        return models

    def read(self) -> dict[str, float]:
        """Every role's value in gateway units (kW, kWh, %; power and setpoint + charge)."""
        models = self.read_models()
        sources: dict[str, str] = {}
        roles = (meter_roles if self.kind == "meter" else battery_roles)(models, sources)
        if self.kind == "battery":
            v = models.get(int(self.control))
            sp = (setpoint_124 if self.control == "124" else setpoint_704)(v or {})
            if sp is not None:
                roles["setpoint"] = sp
        missing = [r for r in REQUIRED[self.kind] if roles.get(r) is None]
        if missing:
            unreadable = "".join(f"; model {m} unreadable" for m in sorted(self.unreadable))
            raise DeviceError(
                Fault.GARBAGE,
                f"{self.name}: not implemented or unscalable: "
                + ", ".join(f"{r} ({sources.get(r, ROLE_SOURCES[r])})" for r in missing)
                + unreadable,
            )
        for r in ("soc", "state_of_health"):
            if r in roles and roles[r] is not None and not 0.0 <= roles[r] <= 100.0:
                raise DeviceError(Fault.GARBAGE, f"{self.name}: {r} {roles[r]:g} % outside 0..100")
        return {k: float(v) for k, v in roles.items() if v is not None}

    def write_role(self, role: str, value: float) -> None:
        """Write the battery's setpoint (kW, + charge) through the control model, set its revert
        timer, and read it back.
        """
        if self.kind != "battery" or role != "setpoint":
            raise DeviceError(Fault.GARBAGE, f"{self.name}: cannot write {role!r}")
        if not math.isfinite(value):
            raise DeviceError(Fault.GARBAGE, f"{self.name}: not written: setpoint {value}")
        found = self.discover()
        model = found.find(int(self.control))
        if model is None:
            raise DeviceError(Fault.GARBAGE, f"{self.name}: no control model {self.control}")
        before = read_model(self.reader, model)
        writes = (self._writes_124 if self.control == "124" else self._writes_704)(
            model, before, value
        )
        for address, words in writes:
            self.reader.write(address, words)
        after = read_model(self.reader, model)
        wrong = [
            f"{n} {after.get(n)!r} (wrote {v!r})"
            for n, v in self._written.items()
            if after.get(n) is None or not math.isclose(after[n], v, abs_tol=self._tol(model, n))
        ]
        if wrong:
            raise DeviceError(
                Fault.EXCEPTION,
                f"{self.name}: setpoint {value:g} kW not taken by model {self.control}: "
                + ", ".join(wrong),
            )

    def _tol(self, model: ModelInstance, name: str) -> float:
        p = model.definition.point(name)
        sf = self._written_sf.get(p.sf, 0) if isinstance(p.sf, str) else (p.sf or 0)
        return 0.5 * 10.0**sf + 1e-9

    def _word(self, model: ModelInstance, values: dict, name: str, value) -> tuple[int, list[int]]:
        """(address, words) of point ``name`` holding ``value`` in engineering units, scaled by
        its scale factor as read from the device just now.
        """
        d = model.definition
        p = d.point(name)
        sf = 0
        if isinstance(p.sf, int):
            sf = p.sf
        elif isinstance(p.sf, str):
            sf = values.get(p.sf)
            if not isinstance(sf, int) or not -10 <= sf <= 10:
                raise DeviceError(
                    Fault.GARBAGE, f"{self.name}: {p.sf} (scale factor of {name}) is {sf!r}"
                )
            self._written_sf[p.sf] = sf
        raw = int(round(value / 10.0**sf))
        try:
            words = encode(p, raw)
            if decode(p, words) is None:
                raise ValueError(f"{name}: {raw} is the 'not implemented' value of {p.type}")
        except ValueError as exc:
            raise DeviceError(Fault.GARBAGE, f"{self.name}: not written: {exc}") from exc
        self._written[name] = raw * 10.0**sf if sf else raw
        return model.address + p.offset, words

    def _writes_124(self, model, v, kw):
        """Model 124: charge at InWRte % (StorCtl_Mod CHARGE), discharge at OutWRte %
        (DISCHARGE), idle as both limits at 0 %; rates in % of WChaMax; InOutWRte_RvrtTms set.
        """
        self._written, self._written_sf = {}, {}
        wmax = v.get("WChaMax")
        if not wmax:
            raise DeviceError(Fault.GARBAGE, f"{self.name}: 124 WChaMax is {wmax!r}")
        pct = 100.0 * abs(kw) * 1e3 / wmax
        if pct > 100.0 + 1e-6:
            raise DeviceError(
                Fault.GARBAGE,
                f"{self.name}: not written: {kw:g} kW beyond WChaMax {wmax * 1e-3:g} kW",
            )
        inw, outw = (pct, 0.0) if kw > 0 else (0.0, pct)
        mode = 1 if kw > 0 else 2 if kw < 0 else 3
        return _merge(
            [
                self._word(model, v, "OutWRte", outw),
                self._word(model, v, "InWRte", inw),
                self._word(model, v, "InOutWRte_WinTms", 0),
                self._word(model, v, "InOutWRte_RvrtTms", self.revert_s),
                self._word(model, v, "StorCtl_Mod", mode),  # last: the rates are in place
            ]
        )

    def _writes_704(self, model, v, kw):
        """Model 704: WSetMod WATTS, WSet (+ injection, so -charge), reversion to WSetRvrt 0 W
        enabled after WSetRvrtTms, then WSetEna ENABLED.
        """
        self._written, self._written_sf = {}, {}
        return _merge(
            [
                self._word(model, v, "WSetMod", 1),
                self._word(model, v, "WSet", -kw * 1e3),
                self._word(model, v, "WSetRvrt", 0),
                self._word(model, v, "WSetEnaRvrt", 1),
                self._word(model, v, "WSetRvrtTms", self.revert_s),
                self._word(model, v, "WSetEna", 1),  # last: the setpoint is in place
            ]
        )

    def close(self) -> None:
        """Close the connection (the next read discovers the device again)."""
        self.discovery = None
        super().close()
