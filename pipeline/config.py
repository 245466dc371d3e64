"""Typed dataclass configs with command-line overrides.

Every stage declares a dataclass; `parse(Config, argv)` turns each field into `--field-name VALUE`
(type from the annotation, default from the dataclass, help from `field(metadata={"help": ...})`).
argparse does the work; this module only maps dataclass fields onto it.
"""
from __future__ import annotations

import argparse
import dataclasses
import types
import typing


def _caster(tp):
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:  # Optional[X] / X | None
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _caster(args[0]) if len(args) == 1 else str
    if tp is bool:
        def to_bool(v: str) -> bool:
            if v.lower() in ("1", "true", "yes", "on"):
                return True
            if v.lower() in ("0", "false", "no", "off"):
                return False
            raise argparse.ArgumentTypeError(f"expected 1/0/true/false, got {v!r}")
        return to_bool
    return tp if tp in (int, float, str) else str


def parse(cls, argv: list[str] | None, prog: str | None = None, description: str | None = None):
    hints = typing.get_type_hints(cls)
    p = argparse.ArgumentParser(prog=prog, description=description or (cls.__doc__ or "").strip())
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        p.add_argument("--" + f.name.replace("_", "-"), dest=f.name, type=_caster(hints[f.name]),
                       default=default, required=f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING,
                       help=f"{f.metadata.get('help', '')} (default: {default})".replace("%", "%%"))  # argparse %-formats help
    return cls(**vars(p.parse_args(argv)))
