"""Units, sign bits and scaling of a CAN mapping's entries: from what the DBC carries to what the model wants.

A mapping entry (:class:`SignalEntry`) is a ``"MESSAGE.Signal"`` string or an object::

    "vx_mps":        {"signal": "Kombi_1.Geschwindigkeit__Kombi_1_", "unit": "km/h"},
    "yaw_rate_rads": {"signal": "Bremse_5.BR5_Giergeschw", "sign": {"signal": "BR5_Vorzeichen", "negative_when": 1}},
    "road_wheel_angle_rad": {"signal": "Lenkwinkel_1.LW1_LRW", "unit": "deg", "scale": 0.0625}

``unit`` defaults to the DBC signal's unit; the target unit is the bundle manifest's unit for that
name (:func:`manifest_units`). ``sign`` names a sign-bit signal of the same message (a bare name or
``"MESSAGE.Signal"``, a frame carries the magnitude and its sign together) and the value meaning
negative (default 1). ``scale``/``offset`` correct the DBC's value in ``unit`` before the conversion
(a steering ratio turns steering-wheel degrees into road-wheel degrees); ``invert`` flips the axis
(a DBC whose yaw is positive clockwise). So the model's value is::

    model = gain * (±dbc) + bias      (± from the sign bit; gain, bias precomputed once at load)

and publishing an output runs it backwards (``dbc = (model - bias) / gain``, the sign bit set when
the value is negative). The conversion uses pint, imported lazily, after :data:`UNIT_SPELLINGS`
translates the spellings seen in real DBCs (``kph``, ``Grad/sec``, ``Unit_KiloMeterPerHour``, a
UTF-8 ``°`` read as cp1252...). An unknown or incompatible unit is an :class:`EdgeValueError` at
start-up naming the entry, the signal, both units and the fix.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any, Mapping

from edge.errors import EdgeValueError, import_optional

#: DBC unit spellings (stripped, lower-cased) → a pint expression. The ones pint reads as they are
#: (``m/s``, ``km/h``, ``rad``, ``bar``, ``kPa``...) need no entry; these are the ones it reads wrongly
#: (``g`` is a gram to pint) or not at all. Found in opendbc 0.3.1's DBCs, among others.
UNIT_SPELLINGS: dict[str, str] = {
    # speed
    "kph": "km/h", "kmh": "km/h", "km / h": "km/h", "km/hr": "km/h", "kph/mph": "km/h",
    "unit_kilometerperhour": "km/h", "mps": "m/s", "m/sec": "m/s", "unit_meterpersecond": "m/s",
    "mph": "mile/hour",
    # acceleration
    "m/s2": "m/s^2", "m/s²": "m/s^2", "m/sec2": "m/s^2", "m/sec^2": "m/s^2", "m/s/s": "m/s^2", "mps2": "m/s^2",
    "unit_meterpersecondsquar": "m/s^2", "unit_meterpersecsquar": "m/s^2", "unit_meterperseconsquar": "m/s^2",
    "g": "standard_gravity", "gs": "standard_gravity", "g0": "standard_gravity",
    # angle and angular rate
    "deg": "degree", "degs": "degree", "degree": "degree", "degrees": "degree", "grad": "degree", "°": "degree",
    "°grad": "degree", "unit_degreofarc": "degree",
    "deg/s": "degree/s", "deg/sec": "degree/s", "deg/sek": "degree/s", "degrees/s": "degree/s", "°/s": "degree/s",
    "grad/s": "degree/s", "grad/sec": "degree/s", "grad/sek": "degree/s", "°grad/s": "degree/s",
    "unit_degreofarcpersecon": "degree/s", "deg/s^2": "degree/s^2",
    "rad/s": "radian/s", "rad/sec": "radian/s", "rads": "radian/s",
    # rotation speed
    "rpm": "revolution/minute", "u/min": "revolution/minute", "1/min": "revolution/minute",
    "unit_minutinver": "revolution/minute", "u/sec": "revolution/second", "u/s": "revolution/second",
    # ratio
    "%": "percent", "percent": "percent", "unit_percent": "percent",
    # pressure
    "unit_bar": "bar", "unit_millibar": "millibar", "mbar": "millibar", "kpag": "kPa", "psi": "psi",
    # temperature, torque, electrics, length, time
    "c": "degC", "degc": "degC", "deg c": "degC", "°c": "degC", "degrees c": "degC", "unit_degrecelsi": "degC",
    "nm": "N*m", "unit_newtometer": "N*m", "unit_centinewtometer": "cN*m",
    "volt": "V", "volts": "V", "unit_volt": "V", "unit_millivolt": "mV", "amps": "A", "ampere": "A",
    "unit_amper": "A", "watts": "W", "unit_watt": "W",
    "meter": "m", "unit_meter": "m", "unit_centimeter": "cm", "unit_millimeter": "mm", "millimeter": "mm",
    "unit_kilometer": "km", "kilometer": "km",
    "sec": "s", "unit_secon": "s", "millisecond": "ms", "unit_millisecon": "ms", "unit_minut": "minute",
    "min": "minute", "unit_hours": "hour", "hr": "hour",
}
#: Spellings meaning "no unit": a dimensionless value (a flag, a count, a ratio of 1).
DIMENSIONLESS = frozenset({"", "1", "-", "unitless", "unit_none", "none", "counts", "count", "number", "binary"})
_ANGLES = ("radian", "degree", "revolution", "turn", "arcminute", "arcsecond", "gradian")


@dataclass
class SignalEntry:
    """One mapping entry (see the module docstring). ``name`` the feature, target or output name;
    ``signal`` the ``"MESSAGE.Signal"``; ``unit`` the entry's unit (None: the DBC's); ``sign`` the
    sign bit's signal name within the message (None: none) and ``negative_when`` its value for a
    negative number; ``scale``/``offset``/``invert`` as in the module docstring. After
    :func:`resolve_entry`: ``gain``/``bias`` (model = gain × dbc + bias), ``from_unit`` (the unit
    converted from) and ``to_unit`` (the target unit, None when the bundle names none)."""

    name: str
    signal: str
    unit: str | None = None
    sign: str | None = None
    negative_when: int = 1
    scale: float = 1.0
    offset: float = 0.0
    invert: bool = False
    gain: float = 1.0
    bias: float = 0.0
    from_unit: str | None = None
    to_unit: str | None = None

    @property
    def message_name(self) -> str:
        return self.signal.partition(".")[0]

    @property
    def signal_name(self) -> str:
        return self.signal.partition(".")[2]

    @property
    def identity(self) -> bool:
        """True when the model's value is the DBC's as it is (no conversion, no sign bit)."""
        return self.gain == 1.0 and self.bias == 0.0 and self.sign is None

    def to_model(self, dbc_value: float, negative: bool = False) -> float:
        """The model's value of a DBC value (``negative``: the sign bit says so)."""
        return self.gain * (-dbc_value if negative else dbc_value) + self.bias

    def to_dbc(self, model_value: float) -> tuple[float, bool]:
        """(the DBC value, whether the sign bit must say negative) of a model value."""
        value = (model_value - self.bias) / self.gain
        if self.sign is not None and value < 0:
            return -value, True
        return value, False


def parse_entry(section: str, name: str, entry: Any) -> SignalEntry:
    """A :class:`SignalEntry` from a mapping's JSON entry (a string or an object); anything else is an
    :class:`EdgeValueError` naming the key and the fix."""
    where = f"mapping {section}[{name!r}]"
    if isinstance(entry, str):
        return SignalEntry(name, _qualified(where, entry))
    if not isinstance(entry, Mapping):
        raise EdgeValueError(f"{where} must be 'MESSAGE.Signal' or an object with 'signal', got {entry!r}")
    unknown = sorted(set(entry) - {"signal", "unit", "sign", "scale", "offset", "invert"})
    if unknown:
        raise EdgeValueError(f"{where} has unknown keys {unknown}; an entry may have signal, unit, sign, scale, "
                             "offset, invert")
    signal = _qualified(where, entry.get("signal"))
    unit = entry.get("unit")
    if unit is not None and not isinstance(unit, str):
        raise EdgeValueError(f"{where}.unit must be a unit string like \"km/h\", got {unit!r}")
    numbers = {}
    for key, default in (("scale", 1.0), ("offset", 0.0)):
        value = entry.get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise EdgeValueError(f"{where}.{key} must be a finite number, got {value!r}")
        numbers[key] = float(value)
    if numbers["scale"] == 0:
        raise EdgeValueError(f"{where}.scale must not be 0 (it would erase the signal); use 1 for none")
    invert = entry.get("invert", False)
    if not isinstance(invert, bool):
        raise EdgeValueError(f"{where}.invert must be true or false, got {invert!r}")
    sign, negative_when = _parse_sign(where, signal, entry.get("sign"))
    return SignalEntry(name, signal, unit, sign, negative_when, numbers["scale"], numbers["offset"], invert)


def _qualified(where: str, signal: Any) -> str:
    if not isinstance(signal, str) or signal.count(".") != 1 or not all(signal.split(".")):
        raise EdgeValueError(f"{where} must name its signal as 'MESSAGE.Signal', got {signal!r}")
    return signal


def _parse_sign(where: str, signal: str, sign: Any) -> tuple[str | None, int]:
    """(the sign bit's signal name in the entry's message, the value meaning negative)."""
    if sign is None:
        return None, 1
    negative_when: Any = 1
    if isinstance(sign, Mapping):
        negative_when = sign.get("negative_when", 1)
        sign = sign.get("signal")
    if not isinstance(sign, str) or not sign or negative_when not in (0, 1) or isinstance(negative_when, bool):
        raise EdgeValueError(f"{where}.sign must be the sign bit's signal name, or {{\"signal\": NAME, "
                             f"\"negative_when\": 0 or 1}}; got {sign!r} (negative_when {negative_when!r})")
    message, dot, name = sign.rpartition(".")
    if dot and message != signal.partition(".")[0]:
        raise EdgeValueError(f"{where}.sign {sign!r} is in another message than {signal!r}: the sign bit must "
                             "travel in the magnitude's frame (name a signal of that message)")
    return name, int(negative_when)


@functools.lru_cache(maxsize=1)
def _registry() -> Any:
    pint = import_optional("pint", "pint (the CAN mapping's unit conversion)", "drivers")
    return pint.UnitRegistry()


def pint_unit(spelling: str | None) -> Any:
    """The pint unit of a DBC unit spelling (pint's dimensionless for :data:`DIMENSIONLESS`); an
    :class:`EdgeValueError` when neither :data:`UNIT_SPELLINGS` nor pint knows it."""
    key = _normalise(spelling)
    ureg = _registry()
    if key in DIMENSIONLESS:
        return ureg.dimensionless
    try:
        return ureg.Unit(UNIT_SPELLINGS.get(key, (spelling or "").strip().replace("Â°", "°")))
    except Exception as exc:  # pint's UndefinedUnitError, its DefinitionSyntaxError, a tokenizer error...
        raise EdgeValueError(f"unknown unit {spelling!r}") from exc


def _normalise(spelling: str | None) -> str:
    return (spelling or "").strip().replace("Â°", "°").lower()


def conversion(from_unit: str | None, to_unit: str | None) -> tuple[float, float]:
    """(k, b) with ``to = k × from + b``; an :class:`EdgeValueError` saying why when none exists (an
    unknown spelling, other dimensions, an angle against a non-angle: pint counts both dimensionless)."""
    source, target = pint_unit(from_unit), pint_unit(to_unit)
    if _is_angle(source) != _is_angle(target):
        raise EdgeValueError("one is an angle and the other is not")
    ureg = _registry()
    try:
        zero = ureg.Quantity(0.0, source).to(target).magnitude
        one = ureg.Quantity(1.0, source).to(target).magnitude
    except Exception as exc:  # pint's DimensionalityError
        raise EdgeValueError(f"they measure different things ({exc})") from exc
    return float(one - zero), float(zero)


def _is_angle(unit: Any) -> bool:
    return any(str(name) in _ANGLES for name in unit._units)


def resolve_entry(entry: SignalEntry, section: str, dbc_unit: str | None, target_unit: str | None) -> SignalEntry:
    """A copy of ``entry`` with its gain and bias from its unit (or ``dbc_unit``, the DBC signal's) to
    ``target_unit`` (the bundle's; None: no conversion, the value goes in the entry's unit). An
    :class:`EdgeValueError` names the entry, the signal, both units and the fix."""
    entry = dataclasses.replace(entry)
    entry.from_unit = entry.unit if entry.unit is not None else dbc_unit
    entry.to_unit = target_unit
    k, b = 1.0, 0.0
    if target_unit is not None:
        try:
            k, b = conversion(entry.from_unit, target_unit)
        except EdgeValueError as exc:
            source = "the entry's" if entry.unit is not None else "the DBC's"
            raise EdgeValueError(
                f"mapping {section}[{entry.name!r}]: signal {entry.signal} is in {entry.from_unit or 'no unit'!r} "
                f"({source}), the model wants {target_unit!r}: cannot convert ({exc}). Fix: give the entry the "
                f"signal's real unit (\"unit\": \"km/h\", \"g\", \"deg/s\"...), or \"unit\": {target_unit!r} with "
                "\"scale\"/\"offset\" that convert it, or map another signal"
            ) from None
    sign = -1.0 if entry.invert else 1.0
    entry.gain = sign * k * entry.scale
    entry.bias = sign * k * entry.offset + b
    return entry


def manifest_units(model: Any) -> dict[str, str]:
    """Name → unit of every named input and output feature of a loaded model or a manifest (empty
    when it names none). A tensor with one unit gives it to all its features."""
    manifest = getattr(model, "manifest", model)
    units: dict[str, str] = {}
    for spec in (*getattr(manifest, "inputs", ()), *getattr(manifest, "outputs", ())):
        names, spec_units = list(spec.feature_names or ()), list(spec.units or ())
        if len(spec_units) == 1:
            spec_units *= len(names)
        if len(spec_units) == len(names):
            units.update({n: u for n, u in zip(names, spec_units, strict=True) if n not in units})
    return units


def resolve_mapping(mapping: Any, db: Any, units: Mapping[str, str]) -> tuple[dict[str, SignalEntry],
                                                                              dict[str, SignalEntry]]:
    """(``"MESSAGE.Signal"`` → resolved entry of the features and targets, output name → resolved
    entry) of a :class:`~edge.drivers.can_mapping.SignalMapping` against ``db`` and the model's
    ``units``. A signal mapped twice with different conversions is an :class:`EdgeValueError`."""
    from edge.drivers.can_mapping import find_signal

    tracked: dict[str, SignalEntry] = {}
    for section in ("features", "targets"):
        for name, entry in mapping.entries[section].items():
            resolved = resolve_entry(entry, section, find_signal(db, entry.signal)[1].unit, units.get(name))
            known = tracked.setdefault(entry.signal, resolved)
            if (known.gain, known.bias, known.sign) != (resolved.gain, resolved.bias, resolved.sign):
                raise EdgeValueError(f"mapping {section}[{name!r}]: signal {entry.signal} is mapped twice with "
                                     "different conversions; expected one: map it once")
    outputs = {name: resolve_entry(e, "outputs", find_signal(db, e.signal)[1].unit, units.get(name))
               for name, e in mapping.entries["outputs"].items()}
    return tracked, outputs
