"""``site.yaml``, version ``ems-site/1`` (docs/site-format.md): what a site declares, checked once.

Parsing only: every field is typed and range-checked here, and a bad one raises SiteError naming
``site.yaml`` and the field's path. Reading the series the file points to is the loader's job.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import pathlib
import zoneinfo

import yaml

from .data import KPI_WINDOWS, SiteError

FORMAT = "ems-site/1"
STEP_MINUTES = (5, 10, 15, 20, 30, 60)
"""Control steps a site may declare: they divide an hour, so hours and days are whole steps."""
TARIFF_KINDS = ("flat", "time_of_use", "series")
FORECASTERS = ("blend", "global")
"""blend: the global model blended with one trained on the site's history (at 60-minute steps);
global: the global model alone (the CityLearn datasets, whose buildings it was trained on)."""


@dataclasses.dataclass(frozen=True)
class Battery:
    """A building's battery rating (CityLearn's Battery attributes, the same defaults)."""

    capacity_kwh: float
    nominal_power_kw: float
    efficiency: float = 0.9
    capacity_loss_coefficient: float = 1e-5
    loss_coefficient: float = 0.0


@dataclasses.dataclass(frozen=True)
class Building:
    """One building: its id, ratings and metered history."""

    id: str
    battery: Battery
    pv_kw: float
    history: str  # the series file, relative to the site folder
    check_units: bool = True


@dataclasses.dataclass(frozen=True)
class TouRule:
    """A time-of-use rule: its prices apply where months, days and hours all match."""

    months: tuple[int, ...]
    days: tuple[int, ...]  # 1 Monday .. 7 Sunday, 8 holiday
    hours: tuple[int, ...]  # local start hour 0..23
    import_per_kwh: float
    export_per_kwh: float


@dataclasses.dataclass(frozen=True)
class Tariff:
    """Import and export prices: flat, time-of-use rules, or a series file."""

    kind: str
    import_per_kwh: float = 0.0
    export_per_kwh: float = 0.0
    rules: tuple[TouRule, ...] = ()
    file: str = ""


@dataclasses.dataclass(frozen=True)
class SiteSpec:
    """Everything ``site.yaml`` says."""

    name: str
    time_zone: str
    step_minutes: int
    buildings: tuple[Building, ...]
    tariff: Tariff
    carbon_file: str = ""
    carbon_kg_per_kwh: float | None = None
    weather_observations: str = ""
    weather_forecasts: str = ""
    holidays: tuple[str, ...] = ()
    max_gap_steps: int = 4
    currency: str = ""
    kpi_windows: str = "months"
    forecaster: str = "blend"
    devices: str = ""  # the gateway's device file, relative to the site folder
    providers: tuple[ProviderSpec, ...] = ()
    folder: pathlib.Path = pathlib.Path(".")

    def provider(self, role: str) -> ProviderSpec | None:
        """The live service the site names for ``role``, if any."""
        return next((p for p in self.providers if p.role == role), None)

    @property
    def step_hours(self) -> float:
        """The control step in hours."""
        return self.step_minutes / 60.0


def _where(path):
    return "site.yaml: " + ".".join(str(p) for p in path)


def _get(doc: dict, key: str, path, kind, default=dataclasses.MISSING):
    if key not in doc or doc[key] is None:
        if default is dataclasses.MISSING:
            raise SiteError(f"{_where([*path, key])}: missing")
        return default
    value = doc[key]
    where = _where([*path, key])
    if kind is float:
        if isinstance(value, bool):
            raise SiteError(f"{where}: {value!r} is not a number")
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise SiteError(f"{where}: {value!r} is not a number") from None
        if not math.isfinite(value):
            raise SiteError(f"{where}: {value!r} must be finite")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SiteError(f"{where}: {value!r} is not a whole number")
        return value
    if kind is bool:
        if not isinstance(value, bool):
            raise SiteError(f"{where}: {value!r} is not true or false")
        return value
    if kind is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise SiteError(f"{where}: {value!r} is not text")
        return str(value).strip()
    if kind is dict and not isinstance(value, dict):
        raise SiteError(f"{where}: expected a mapping, got {value!r}")
    if kind is list and not isinstance(value, list):
        raise SiteError(f"{where}: expected a list, got {value!r}")
    return value


def _no_unknown(doc: dict, known, path):
    unknown = sorted(str(k) for k in doc if k not in known)
    if unknown:
        raise SiteError(f"{_where([*path, unknown[0]])}: unknown key (known: {', '.join(known)})")


def _battery(doc, path) -> Battery:
    _no_unknown(doc, [f.name for f in dataclasses.fields(Battery)], path)
    values = {}
    for f in dataclasses.fields(Battery):
        value = _get(doc, f.name, path, float, f.default)
        positive = f.name in ("capacity_kwh", "nominal_power_kw", "efficiency")
        if (value <= 0 if positive else value < 0) or (f.name == "efficiency" and value > 1):
            bound = "in (0, 1]" if f.name == "efficiency" else "> 0" if positive else ">= 0"
            raise SiteError(f"{_where([*path, f.name])}: {value!r} must be {bound}")
        values[f.name] = value
    return Battery(**values)


def _ints(value, path, low, high, aliases=None) -> tuple[int, ...]:
    """A list of ints, ``a-b`` ranges or aliases (e.g. weekday) as a sorted tuple."""
    items = value if isinstance(value, list) else [value]
    out = set()
    for item in items:
        text = str(item).strip().lower()
        if aliases and text in aliases:
            out |= set(aliases[text])
            continue
        lo, sep, hi = text.partition("-")
        try:
            a, b = (int(lo), int(hi)) if sep else (int(text), int(text))
        except ValueError:
            raise SiteError(f"{_where(path)}: {item!r} is not a number or a range a-b") from None
        if not low <= a <= b <= high:
            raise SiteError(f"{_where(path)}: {item!r} must lie in {low}..{high}")
        out |= set(range(a, b + 1))
    return tuple(sorted(out))


DAY_ALIASES = {"weekday": range(1, 6), "weekend": (6, 7), "holiday": (8,), "all": range(1, 9)}


def _tariff(doc, path) -> Tariff:
    kind = _get(doc, "kind", path, str)
    if kind not in TARIFF_KINDS:
        raise SiteError(f"{_where([*path, 'kind'])}: {kind!r}; choose one of {TARIFF_KINDS}")
    if kind == "series":
        _no_unknown(doc, ["kind", "file"], path)
        return Tariff(kind, file=_get(doc, "file", path, str))
    if kind == "flat":
        _no_unknown(doc, ["kind", "import_per_kwh", "export_per_kwh"], path)
        return Tariff(
            kind,
            _get(doc, "import_per_kwh", path, float),
            _get(doc, "export_per_kwh", path, float, 0.0),
        )
    _no_unknown(doc, ["kind", "import_per_kwh", "export_per_kwh", "rules"], path)
    rules = []
    for i, rule in enumerate(_get(doc, "rules", path, list)):
        where = [*path, f"rules[{i}]"]
        if not isinstance(rule, dict):
            raise SiteError(f"{_where(where)}: expected a mapping")
        _no_unknown(rule, ["months", "days", "hours", "import_per_kwh", "export_per_kwh"], where)
        rules.append(
            TouRule(
                _ints(rule.get("months", "1-12"), [*where, "months"], 1, 12),
                _ints(rule.get("days", "all"), [*where, "days"], 1, 8, DAY_ALIASES),
                _ints(rule.get("hours", "0-23"), [*where, "hours"], 0, 23),
                _get(rule, "import_per_kwh", where, float),
                _get(rule, "export_per_kwh", where, float, 0.0),
            )
        )
    return Tariff(
        kind,
        _get(doc, "import_per_kwh", path, float),  # where no rule matches
        _get(doc, "export_per_kwh", path, float, 0.0),
        tuple(rules),
    )


SITE_KEYS = (
    "format",
    "name",
    "time_zone",
    "step_minutes",
    "currency",
    "buildings",
    "tariff",
    "carbon",
    "weather",
    "holidays",
    "max_gap_steps",
    "kpi_windows",
    "forecaster",
    "devices",
    "providers",
)
# Live services a site may name, by role: service -> (required options, optional options).
PROVIDER_SERVICES = {
    "prices": {
        "entsoe": (
            ("area",),
            (
                "api_key_env",
                "import_adder_per_kwh",
                "export_factor",
                "endpoint",
                "timeout_s",
                "deadline_s",
            ),
        )
    },
    "weather_forecasts": {
        "open-meteo": (
            ("latitude", "longitude"),
            ("url", "timeout_s", "deadline_s", "max_last_good_age_h"),
        )
    },
}


@dataclasses.dataclass(frozen=True)
class ProviderSpec:
    """A live service serving one role (prices or weather forecasts), with its options."""

    role: str
    service: str
    options: tuple[tuple[str, object], ...] = ()

    def option(self, key: str, default=None):
        """One option's value, or ``default``."""
        return dict(self.options).get(key, default)


def _providers(doc, path) -> tuple[ProviderSpec, ...]:
    _no_unknown(doc, list(PROVIDER_SERVICES), path)
    out = []
    for role, services in PROVIDER_SERVICES.items():
        if role not in doc:
            continue
        where = [*path, role]
        entry = _get(doc, role, path, dict)
        service = _get(entry, "service", where, str)
        if service not in services:
            raise SiteError(
                f"{_where([*where, 'service'])}: {service!r}; choose one of {tuple(services)}"
            )
        required, optional = services[service]
        _no_unknown(entry, ["service", *required, *optional], where)
        options = []
        for key in (*required, *optional):
            if key not in entry:
                if key in required:
                    raise SiteError(f"{_where([*where, key])}: missing")
                continue
            text = key in ("area", "api_key_env", "endpoint", "url")
            options.append((key, _get(entry, key, where, str if text else float)))
        out.append(ProviderSpec(role, service, tuple(options)))
    return tuple(out)


def parse(doc, folder: pathlib.Path) -> SiteSpec:
    """The SiteSpec of a parsed ``site.yaml`` document; SiteError names the first bad field."""
    if not isinstance(doc, dict):
        raise SiteError("site.yaml: expected a mapping at the top")
    version = _get(doc, "format", [], str)
    if version != FORMAT:
        raise SiteError(f"site.yaml: format: {version!r}; this EMS reads {FORMAT!r}")
    _no_unknown(doc, SITE_KEYS, [])
    time_zone = _get(doc, "time_zone", [], str)
    try:
        zoneinfo.ZoneInfo(time_zone)
    except (zoneinfo.ZoneInfoNotFoundError, ValueError):
        raise SiteError(f"site.yaml: time_zone: {time_zone!r} is not an IANA time zone") from None
    step = _get(doc, "step_minutes", [], int)
    if step not in STEP_MINUTES:
        raise SiteError(f"site.yaml: step_minutes: {step}; choose one of {STEP_MINUTES}")
    buildings, seen = [], set()
    for i, b in enumerate(_get(doc, "buildings", [], list)):
        path = [f"buildings[{i}]"]
        if not isinstance(b, dict):
            raise SiteError(f"{_where(path)}: expected a mapping")
        _no_unknown(b, ["id", "battery", "pv", "history", "check_units"], path)
        bid = _get(b, "id", path, str)
        if not bid or bid in seen:
            raise SiteError(f"{_where([*path, 'id'])}: {bid!r} is empty or repeated")
        seen.add(bid)
        pv = _get(b, "pv", path, dict, {})
        _no_unknown(pv, ["nominal_power_kw"], [*path, "pv"])
        pv_kw = _get(pv, "nominal_power_kw", [*path, "pv"], float, 0.0)
        if pv_kw < 0:
            raise SiteError(f"{_where([*path, 'pv', 'nominal_power_kw'])}: must be >= 0")
        buildings.append(
            Building(
                bid,
                _battery(_get(b, "battery", path, dict), [*path, "battery"]),
                pv_kw,
                _get(b, "history", path, str),
                _get(b, "check_units", path, bool, True),
            )
        )
    if not buildings:
        raise SiteError("site.yaml: buildings: empty (a site needs at least one)")
    carbon = _get(doc, "carbon", [], dict)
    _no_unknown(carbon, ["file", "kg_per_kwh"], ["carbon"])
    if ("file" in carbon) == ("kg_per_kwh" in carbon):
        raise SiteError("site.yaml: carbon: give exactly one of file, kg_per_kwh")
    constant = _get(carbon, "kg_per_kwh", ["carbon"], float, None)
    if constant is not None and constant < 0:
        raise SiteError("site.yaml: carbon.kg_per_kwh: must be >= 0")
    weather = _get(doc, "weather", [], dict)
    _no_unknown(weather, ["observations", "forecasts"], ["weather"])
    holidays = []
    for i, day in enumerate(_get(doc, "holidays", [], list, [])):
        try:
            holidays.append(str(datetime.date.fromisoformat(str(day))))
        except ValueError:
            raise SiteError(
                f"site.yaml: holidays[{i}]: {day!r} is not a date YYYY-MM-DD"
            ) from None
    max_gap = _get(doc, "max_gap_steps", [], int, 4)
    if max_gap < 0:
        raise SiteError("site.yaml: max_gap_steps: must be >= 0")
    kpi_windows = _get(doc, "kpi_windows", [], str, "months")
    if kpi_windows not in KPI_WINDOWS:
        raise SiteError(f"site.yaml: kpi_windows: {kpi_windows!r}; choose one of {KPI_WINDOWS}")
    forecaster = _get(doc, "forecaster", [], str, "blend")
    if forecaster not in FORECASTERS:
        raise SiteError(f"site.yaml: forecaster: {forecaster!r}; choose one of {FORECASTERS}")
    return SiteSpec(
        forecaster=forecaster,
        kpi_windows=kpi_windows,
        name=_get(doc, "name", [], str),
        time_zone=time_zone,
        step_minutes=step,
        buildings=tuple(buildings),
        tariff=_tariff(_get(doc, "tariff", [], dict), ["tariff"]),
        carbon_file=_get(carbon, "file", ["carbon"], str, ""),
        carbon_kg_per_kwh=constant,
        weather_observations=_get(weather, "observations", ["weather"], str),
        weather_forecasts=_get(weather, "forecasts", ["weather"], str, ""),
        holidays=tuple(holidays),
        max_gap_steps=max_gap,
        currency=_get(doc, "currency", [], str, ""),
        devices=_get(doc, "devices", [], str, ""),
        providers=_providers(_get(doc, "providers", [], dict, {}), ["providers"]),
        folder=pathlib.Path(folder),
    )


def read(folder) -> SiteSpec:
    """Read and check ``folder/site.yaml``."""
    folder = pathlib.Path(folder)
    path = folder / "site.yaml"
    if not folder.is_dir():
        raise SiteError(f"site: {folder} is not a folder")
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise SiteError(f"site.yaml: no such file in {folder}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SiteError(f"site.yaml: cannot read it ({exc})") from None
    except yaml.YAMLError as exc:
        raise SiteError(f"site.yaml: not valid YAML ({exc})") from None
    return parse(doc, folder)


def to_yaml(spec: SiteSpec) -> str:
    """The ``site.yaml`` text of ``spec`` (what the importers write)."""
    tariff = {"kind": spec.tariff.kind}
    if spec.tariff.kind == "series":
        tariff["file"] = spec.tariff.file
    else:
        tariff.update(
            import_per_kwh=spec.tariff.import_per_kwh, export_per_kwh=spec.tariff.export_per_kwh
        )
        if spec.tariff.rules:
            tariff["rules"] = [
                dict(
                    months=list(r.months),
                    days=list(r.days),
                    hours=list(r.hours),
                    import_per_kwh=r.import_per_kwh,
                    export_per_kwh=r.export_per_kwh,
                )
                for r in spec.tariff.rules
            ]
    doc = {
        "format": FORMAT,
        "name": spec.name,
        "time_zone": spec.time_zone,
        "step_minutes": spec.step_minutes,
        "currency": spec.currency,
        "buildings": [
            {
                "id": b.id,
                "battery": dataclasses.asdict(b.battery),
                "pv": {"nominal_power_kw": b.pv_kw},
                "history": b.history,
                **({} if b.check_units else {"check_units": False}),
            }
            for b in spec.buildings
        ],
        "tariff": tariff,
        "carbon": {"file": spec.carbon_file}
        if spec.carbon_file
        else {"kg_per_kwh": spec.carbon_kg_per_kwh},
        "weather": {
            "observations": spec.weather_observations,
            **({"forecasts": spec.weather_forecasts} if spec.weather_forecasts else {}),
        },
        "holidays": list(spec.holidays),
        "max_gap_steps": spec.max_gap_steps,
        "kpi_windows": spec.kpi_windows,
        "forecaster": spec.forecaster,
    }
    if spec.devices:
        doc["devices"] = spec.devices
    if spec.providers:
        doc["providers"] = {
            p.role: {"service": p.service, **dict(p.options)} for p in spec.providers
        }
    return yaml.safe_dump(doc, sort_keys=False)
