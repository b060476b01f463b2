"""Build devices from address strings, like pyserial's ``serial_for_url``.

``open_robot("ur://127.0.0.2")``, ``open_camera("oak://")``, ``open_instrument("serial:///dev/pts/3")``.
Schemes are registered by the modules that implement them; simulators register their own
(``sim://``) from outside ``drivers/`` so this package never imports ``mocks/``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any
from urllib.parse import urlsplit

from drivers.errors import AddressError

_FACTORIES: dict[str, dict[str, Callable[..., Any]]] = {"robot": {}, "camera": {}, "instrument": {}}
_BUILTIN_MODULES = {
    "robot": {"ur": "drivers.ur", "kuka-rsi": "drivers.kuka_rsi"},
    "camera": {"oak": "drivers.oak", "replay": "drivers.replay"},
    "instrument": {"serial": "drivers.serial_instrument", "loop": "drivers.serial_instrument"},
}


def register(kind: str, scheme: str, factory: Callable[..., Any]) -> None:
    """Register ``factory(address, **options)`` for addresses ``scheme://...`` of a device kind."""
    _FACTORIES[kind][scheme] = factory


def _open(kind: str, address: str, **options: Any) -> Any:
    scheme = urlsplit(address).scheme
    if not scheme:
        raise AddressError(f"{kind} address {address!r} has no scheme (expected e.g. 'ur://127.0.0.1')")
    if scheme not in _FACTORIES[kind] and scheme in _BUILTIN_MODULES[kind]:
        import importlib

        importlib.import_module(_BUILTIN_MODULES[kind][scheme])  # registers itself on import
    try:
        factory = _FACTORIES[kind][scheme]
    except KeyError:
        known = ", ".join(sorted(set(_FACTORIES[kind]) | set(_BUILTIN_MODULES[kind])))
        raise AddressError(f"unknown {kind} scheme {scheme!r} in {address!r} (known: {known})") from None
    return factory(address, **options)


def open_robot(address: str, **options: Any) -> Any:
    return _open("robot", address, **options)


def open_camera(address: str, **options: Any) -> Any:
    return _open("camera", address, **options)


def open_instrument(address: str, **options: Any) -> Any:
    return _open("instrument", address, **options)
