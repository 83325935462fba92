"""Raw (CDR) messages: the class of a type name, the stamp a message starts with."""
from __future__ import annotations

import importlib
import struct

from .. import interface as m
from .parameters import StartupParameterError


class StartupError(StartupParameterError):
    """Bad configuration or an unusable bag directory: one line, exit status 2."""


def message_class(type_name: str):
    """The Python class of 'pkg/msg/Type' (or 'pkg/Type'); StartupError if not installed."""
    try:
        pkg, name = m.split_type(type_name)
    except ValueError as exc:
        raise StartupError(str(exc)) from None
    try:
        return getattr(importlib.import_module(f'{pkg}.msg'), name)
    except (ImportError, AttributeError):
        raise StartupError(f'message type {type_name} is not installed') from None


def type_name_of(cls) -> str:
    return f'{cls.__module__.split(".")[0]}/msg/{cls.__name__}'


def leading_stamp_ns(data: bytes) -> int | None:
    """The builtin_interfaces/Time a CDR message starts with, in ns; None if it cannot be one."""
    if len(data) < 12:
        return None
    sec, nsec = struct.unpack_from('<iI' if data[1] & 1 else '>iI', data, 4)
    if sec < 0 or nsec >= 1_000_000_000:
        return None
    return sec * 1_000_000_000 + nsec
