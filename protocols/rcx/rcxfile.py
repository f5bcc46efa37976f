"""Parse ``.rcx`` program images as written by ``nqc -O``.

Layout (little-endian), per NQC's rcxifile.h and checked
against nqc 3.1 output:

    "RCXI"  version u16 (0x0102)  fragments u16  symbols u16  target u8  reserved u8
    fragment:  type u8 (0 task, 1 sub)  index u8  length u16  code, padded to 4 bytes
    symbol:    type u8 (0 task, 1 sub, 2 variable)  index u8  length u16  name, NUL-terminated
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass
from pathlib import Path

MAGIC = b"RCXI"
_HEADER = struct.Struct("<4sHHHBB")
_ITEM = struct.Struct("<BBH")


class RcxFileError(ValueError):
    """Not a well-formed .rcx image."""


class FragmentKind(enum.IntEnum):
    TASK = 0
    SUB = 1


class SymbolKind(enum.IntEnum):
    TASK = 0
    SUB = 1
    VARIABLE = 2


class Target(enum.IntEnum):
    """nqc's ``-T`` targets as the image's target byte records them."""

    RCX = 0
    CYBERMASTER = 1
    SCOUT = 2
    RCX2 = 3
    SPYBOTICS = 4
    SWAN = 5


@dataclass(frozen=True)
class Fragment:
    kind: FragmentKind
    index: int
    code: bytes


@dataclass(frozen=True)
class Symbol:
    kind: SymbolKind
    index: int
    name: str


@dataclass(frozen=True)
class RcxImage:
    version: int
    target: int
    fragments: tuple[Fragment, ...]
    symbols: tuple[Symbol, ...]

    @property
    def tasks(self) -> tuple[Fragment, ...]:
        return tuple(f for f in self.fragments if f.kind is FragmentKind.TASK)

    @property
    def subs(self) -> tuple[Fragment, ...]:
        return tuple(f for f in self.fragments if f.kind is FragmentKind.SUB)

    @property
    def code_size(self) -> int:
        return sum(len(f.code) for f in self.fragments)

    def variables(self) -> dict[str, int]:
        return {s.name: s.index for s in self.symbols if s.kind is SymbolKind.VARIABLE}


def _take(data: bytes, offset: int, size: int, what: str) -> bytes:
    if offset + size > len(data):
        raise RcxFileError(f"truncated .rcx image: {what} needs {size} bytes at offset {offset}, file has {len(data)}")
    return data[offset : offset + size]


def parse_rcx(data: bytes) -> RcxImage:
    magic, version, n_fragments, n_symbols, target, _reserved = _HEADER.unpack(_take(data, 0, _HEADER.size, "header"))
    if magic != MAGIC:
        raise RcxFileError(f"not an .rcx image: starts {magic!r}, expected {MAGIC!r}")
    offset = _HEADER.size
    fragments = []
    for i in range(n_fragments):
        kind, index, length = _ITEM.unpack(_take(data, offset, _ITEM.size, f"fragment {i} header"))
        offset += _ITEM.size
        try:
            kind = FragmentKind(kind)
        except ValueError:
            raise RcxFileError(f"fragment {i} has unknown type {kind}") from None
        fragments.append(Fragment(kind, index, _take(data, offset, length, f"fragment {i} code")))
        offset += length + (-length) % 4
    symbols = []
    for i in range(n_symbols):
        kind, index, length = _ITEM.unpack(_take(data, offset, _ITEM.size, f"symbol {i} header"))
        offset += _ITEM.size
        name = _take(data, offset, length, f"symbol {i} name")
        offset += length
        try:
            kind = SymbolKind(kind)
        except ValueError:
            raise RcxFileError(f"symbol {i} has unknown type {kind}") from None
        symbols.append(Symbol(kind, index, name.rstrip(b"\0").decode("ascii", "replace")))
    return RcxImage(version, target, tuple(fragments), tuple(symbols))


def load_rcx(path: str | Path) -> RcxImage:
    return parse_rcx(Path(path).read_bytes())
