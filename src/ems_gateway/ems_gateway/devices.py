"""A Modbus TCP device seen through its register map: whole-map reads, setpoint writes, reconnects.

No ROS here. Every failure becomes a :class:`DeviceError` with a ``kind`` the node reports:
``offline`` (no connection, or waiting out the reconnect backoff), ``timeout`` (connected, no
answer), ``exception`` (the device answered with a Modbus exception, e.g. a refused write) and
``garbage`` (a register value the map rejects). After a connection failure or timeout the client
is closed and the next attempt waits an exponentially growing backoff, so a dead device costs
one timeout per backoff period, not one per control tick.
"""

from __future__ import annotations

import dataclasses
import enum
import time

from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

from .registers import RegisterMap, RegisterValueError


class Fault(str, enum.Enum):
    """Why a request failed; the values are what the status events show."""

    OFFLINE = "offline"
    TIMEOUT = "timeout"
    EXCEPTION = "exception"
    GARBAGE = "garbage"


class DeviceError(RuntimeError):
    """``waiting``: no request was made, the device is inside its reconnect backoff."""

    def __init__(self, kind: Fault, message: str, waiting: bool = False):
        super().__init__(message)
        self.kind = kind
        self.waiting = waiting


@dataclasses.dataclass(frozen=True)
class Endpoint:
    """Where a Modbus TCP device answers: host, port and unit id."""

    host: str
    port: int
    unit_id: int


@dataclasses.dataclass(frozen=True)
class SerialEndpoint:
    """Where a Modbus RTU device answers: a serial line (e.g. RS-485) and its unit id.

    ``host`` and ``port`` name the line in messages, as an ``Endpoint``'s do.
    """

    device: str
    unit_id: int
    baudrate: int = 19200
    parity: str = "N"
    stopbits: int = 1
    bytesize: int = 8

    @property
    def host(self) -> str:
        """The serial device, for messages."""
        return self.device

    @property
    def port(self) -> str:
        """The line settings, for messages."""
        return f"{self.baudrate} {self.bytesize}{self.parity}{self.stopbits}"


def parse_endpoint(d: dict, where: str = "device") -> Endpoint | SerialEndpoint:
    """Where a device of the site file answers: ``{host, port, unit_id}`` (Modbus TCP) or
    ``{serial, baudrate, unit_id}`` (Modbus RTU); ValueError names ``where`` and the field.
    """

    def integer(key, lo, hi, default=None):
        v = d.get(key, default)
        if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
            raise ValueError(f"{where}.{key}: expected an integer {lo}..{hi}, got {v!r}")
        return v

    unit = integer("unit_id", 0, 255)
    if "serial" in d:
        if not isinstance(d["serial"], str) or not d["serial"]:
            raise ValueError(
                f"{where}.serial: expected a serial device, e.g. /dev/ttyUSB0, got {d['serial']!r}"
            )
        return SerialEndpoint(d["serial"], unit, integer("baudrate", 1200, 921600, 19200))
    if not isinstance(d.get("host"), str):
        raise ValueError(f"{where}.host: expected a host name or address, got {d.get('host')!r}")
    return Endpoint(d["host"], integer("port", 1, 65535), unit)


# one client per serial line (Modbus RTU): the port opens exclusively, its devices share it
SERIAL_LINES: dict[tuple, ModbusSerialClient] = {}


class ModbusDevice:
    """One Modbus TCP device, read and written through its register map, reconnecting."""

    def __init__(
        self,
        name: str,
        endpoint: Endpoint,
        regmap: RegisterMap,
        timeout_s: float = 0.5,
        backoff_min_s: float = 0.5,
        backoff_max_s: float = 30.0,
        clock=time.monotonic,
    ):
        self.name = name
        self.endpoint = endpoint
        self.map = regmap
        self.timeout_s = timeout_s
        self.backoff_min_s = backoff_min_s
        self.backoff_max_s = backoff_max_s
        self.clock = clock
        self.backoff_s = 0.0
        self.retry_at = 0.0
        self.online = False  # the last request got an answer
        self.last_words: dict[int, int] = {}
        self._client: ModbusTcpClient | None = None

    def _connected_client(self) -> ModbusTcpClient:
        now = self.clock()
        if now < self.retry_at:
            raise DeviceError(
                Fault.OFFLINE,
                f"{self.name}: offline, next reconnect attempt in {self.retry_at - now:.1f} s",
                waiting=True,
            )
        if self._client is None:
            self._client = self._new_client()
        if not self._client.connected and not self._client.connect():
            self._fail()
            raise DeviceError(
                Fault.OFFLINE,
                f"{self.name}: cannot connect to {self.endpoint.host}:"
                f"{self.endpoint.port} (retry in {self.backoff_s:.1f} s)",
            )
        return self._client

    def _new_client(self):
        """Modbus TCP for an ``Endpoint``; for a ``SerialEndpoint`` (Modbus RTU) the line's one
        client, shared by its devices (a meter and a battery inverter on one RS-485 bus): one
        device closing it after a failure is reopened by the next request of any.
        """
        e = self.endpoint
        if not isinstance(e, SerialEndpoint):
            return ModbusTcpClient(
                e.host, port=e.port, timeout=self.timeout_s, retries=0, reconnect_delay=0
            )
        key = (e.device, e.baudrate, e.parity, e.stopbits, e.bytesize)
        if key not in SERIAL_LINES:
            SERIAL_LINES[key] = ModbusSerialClient(
                e.device,
                baudrate=e.baudrate,
                parity=e.parity,
                stopbits=e.stopbits,
                bytesize=e.bytesize,
                timeout=self.timeout_s,
                retries=0,
                reconnect_delay=0,
            )
        return SERIAL_LINES[key]

    def _fail(self) -> None:
        """Close the connection and schedule the next attempt (exponential backoff)."""
        self.online = False
        if self._client is not None:
            self._client.close()
            self._client = None
        self.backoff_s = min(self.backoff_max_s, max(self.backoff_min_s, 2 * self.backoff_s))
        self.retry_at = self.clock() + self.backoff_s

    def _request(self, what: str, call):
        client = self._connected_client()
        try:
            response = call(client)
        except (ConnectionException, ModbusIOException, ModbusException, OSError) as exc:
            # connected but no answer (ModbusIOException) is a timeout; the rest a lost connection
            self._fail()
            kind = Fault.TIMEOUT if isinstance(exc, ModbusIOException) else Fault.OFFLINE
            raise DeviceError(
                kind, f"{self.name}: {what}: {kind.value} ({exc}); retry in {self.backoff_s:.1f} s"
            ) from exc
        self.online = True
        self.backoff_s = 0.0
        if response.isError():
            code = getattr(response, "exception_code", "?")
            raise DeviceError(
                Fault.EXCEPTION, f"{self.name}: {what}: device answered Modbus exception {code}"
            )
        return response

    def read_words(self) -> dict[int, int]:
        """All registers of the map, ``{address: word}``, one request per contiguous block."""
        words = {}
        for start, count in self.map.blocks():
            response = self._request(
                f"read {start}+{count}",
                lambda c, s=start, n=count: c.read_holding_registers(
                    s, count=n, device_id=self.endpoint.unit_id
                ),
            )
            if len(response.registers) != count:
                raise DeviceError(
                    Fault.GARBAGE,
                    f"{self.name}: read {start}+{count}: got {len(response.registers)} registers",
                )
            words.update(zip(range(start, start + count), response.registers))
        return words

    def read(self) -> dict[str, float]:
        """Every role's value in gateway units (kW, kWh, %)."""
        words = self.read_words()
        try:
            values = self.map.decode(words)
        except RegisterValueError as exc:
            raise DeviceError(Fault.GARBAGE, f"{self.name}: rejected register {exc}") from exc
        self.last_words = words  # scale factors for writes come only from a reading that decoded
        return values

    def write_role(self, role: str, value: float) -> None:
        """Write ``value`` (gateway units) to the register with ``role``, scaled by the last good
        reading's scale factor.
        """
        reg = self.map.by_role(role)
        if not self.last_words:
            raise DeviceError(Fault.OFFLINE, f"{self.name}: {reg.name}: no scale factor read yet")
        try:
            words = self.map.encode(reg, value, self.map.scale_factor(self.last_words, reg))
        except (RegisterValueError, ValueError) as exc:
            raise DeviceError(Fault.GARBAGE, f"{self.name}: not written: {exc}") from exc
        self._request(
            f"write {reg.name}",
            lambda c: c.write_registers(reg.address, words, device_id=self.endpoint.unit_id),
        )

    def close(self) -> None:
        """Close the connection, if one is open."""
        if self._client is not None:
            self._client.close()
            self._client = None
