"""Tiny name -> class registries and the variant-string syntax shared by samplers and fusions.

A variant string is ``name`` or ``name:opt,opt,key=value``: ``lrps:no_modulation``,
``spma:gate=uniform,topk=off``.  A bare ``opt`` means ``opt=True``.
"""
from __future__ import annotations


def parse_spec(spec: str) -> tuple[str, dict[str, str | bool]]:
    """``"spma:gate=uniform,text_ca=off"`` -> ("spma", {"gate": "uniform", "text_ca": "off"})."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"empty variant string {spec!r}")
    name, _, rest = spec.strip().partition(":")
    opts: dict[str, str | bool] = {}
    for part in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, val = part.partition("=")
        opts[key.strip()] = val.strip() if eq else True
    return name.strip().lower(), opts


class Registry:
    """``REG.register("name")(cls)``; ``REG.get("name")`` raises a ValueError listing the names."""

    def __init__(self, kind: str):
        self.kind, self._items = kind, {}

    def register(self, name: str):
        def deco(cls):
            self._items[name] = cls
            return cls
        return deco

    def get(self, name: str):
        if name not in self._items:
            raise ValueError(f"unknown {self.kind} {name!r}; choose one of {sorted(self._items)}")
        return self._items[name]

    def names(self) -> list[str]:
        return sorted(self._items)


def as_bool(value, what: str) -> bool:
    if isinstance(value, bool):
        return value
    v = str(value).lower()
    if v in ("1", "true", "on", "yes"):
        return True
    if v in ("0", "false", "off", "no"):
        return False
    raise ValueError(f"{what}: expected on/off, got {value!r}")
