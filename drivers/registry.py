"""Build devices from address strings, like pyserial's ``serial_for_url``.

``open_robot("ur://127.0.0.2")``, ``open_camera("oak://")``, ``open_instrument("serial:///dev/pts/3")``.
Schemes are registered by the modules that implement them; simulators register their own
(``sim://``) from outside ``drivers/`` so this package never imports ``mocks/``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal, TypeVar, overload
from urllib.parse import urlsplit

from drivers.errors import AddressError
from drivers.protocols import Camera, Instrument, Robot

# Any only in register()'s implementation signature: its overloads carry the types.

Kind = Literal["robot", "camera", "instrument"]
D = TypeVar("D", Robot, Camera, Instrument)

# One table per device kind, so each opener returns its Protocol: factory(address, **options).
_ROBOTS: dict[str, Callable[..., Robot]] = {}
_CAMERAS: dict[str, Callable[..., Camera]] = {}
_INSTRUMENTS: dict[str, Callable[..., Instrument]] = {}
_BUILTIN_MODULES: dict[Kind, dict[str, str]] = {
    "robot": {"ur": "drivers.ur", "kuka-rsi": "drivers.kuka_rsi"},
    "camera": {"oak": "drivers.oak", "replay": "drivers.replay"},
    "instrument": {"serial": "drivers.serial_instrument", "loop": "drivers.serial_instrument"},
}


@overload
def register(kind: Literal["robot"], scheme: str, factory: Callable[..., Robot]) -> None: ...
@overload
def register(kind: Literal["camera"], scheme: str, factory: Callable[..., Camera]) -> None: ...
@overload
def register(kind: Literal["instrument"], scheme: str, factory: Callable[..., Instrument]) -> None: ...
def register(kind: Kind, scheme: str, factory: Callable[..., Any]) -> None:
    """Register ``factory(address, **options)`` for addresses ``scheme://...`` of a device kind."""
    if kind == "robot":
        _ROBOTS[scheme] = factory
    elif kind == "camera":
        _CAMERAS[scheme] = factory
    elif kind == "instrument":
        _INSTRUMENTS[scheme] = factory
    else:
        raise ValueError(f"unknown device kind {kind!r} (robot, camera or instrument)")


def _open(kind: Kind, factories: dict[str, Callable[..., D]], address: str, **options: object) -> D:
    scheme = urlsplit(address).scheme
    if not scheme:
        raise AddressError(f"{kind} address {address!r} has no scheme (expected e.g. 'ur://127.0.0.1')")
    builtin = _BUILTIN_MODULES[kind]
    if scheme not in factories and scheme in builtin:
        import importlib

        importlib.import_module(builtin[scheme])  # registers itself on import
    try:
        factory = factories[scheme]
    except KeyError:
        known = ", ".join(sorted(set(factories) | set(builtin)))
        raise AddressError(f"unknown {kind} scheme {scheme!r} in {address!r} (known: {known})") from None
    return factory(address, **options)


def open_robot(address: str, **options: object) -> Robot:
    """The robot at ``address`` (not yet connected); AddressError for an unknown scheme."""
    return _open("robot", _ROBOTS, address, **options)


def open_camera(address: str, **options: object) -> Camera:
    """The camera at ``address`` (not yet opened); AddressError for an unknown scheme."""
    return _open("camera", _CAMERAS, address, **options)


def open_instrument(address: str, **options: object) -> Instrument:
    """The instrument at ``address`` (not yet connected); AddressError for an unknown scheme."""
    return _open("instrument", _INSTRUMENTS, address, **options)
