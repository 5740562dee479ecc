"""CyberGlove layouts (which of the 23 CyberGlove byte slots a glove measures) as data.

The layouts live in ``schemas/gloves/<name>.json``; a user layout is a JSON file
of the same shape.  Everything downstream works on the *active* sensors, in
slot order, named by the layout.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from handpipe.schemas.errors import InputError
from handpipe.schemas import SchemaError, load_data_file

N_SLOTS = 23
BUILTIN_LAYOUTS = ("cyberglove18", "cyberglove22")


@dataclass(frozen=True)
class Layout:
    name: str
    slot_names: tuple[str, ...]        # all 23 slot names, slot order
    active: tuple[bool, ...]           # per slot: measured by this glove
    aliases: dict[str, str]            # alias (GraspDB/Shadow name, any case) -> slot name
    description: str = ""

    @property
    def active_slots(self) -> list[int]:
        """0-based indices of the measured slots."""
        return [i for i, a in enumerate(self.active) if a]

    @property
    def sensors(self) -> tuple[str, ...]:
        return tuple(n for n, a in zip(self.slot_names, self.active) if a)

    @property
    def n_sensors(self) -> int:
        return sum(self.active)

    def resolve(self, name: str) -> str | None:
        """Canonical slot name for a layout/GraspDB/Shadow sensor name, or None."""
        if name in self.slot_names:
            return name
        return self.aliases.get(name.lower())

    def sensor_index(self, name: str) -> int | None:
        """Index among the active sensors, or None if unknown/inactive."""
        n = self.resolve(name)
        return self.sensors.index(n) if n in self.sensors else None

    def to_dict(self) -> dict:
        return {"name": self.name, "sensors": list(self.sensors), "active_slots": [i + 1 for i in self.active_slots]}


def _from_dict(d: dict, source: str) -> Layout:
    for key in ("name", "slots"):
        if key not in d:
            raise SchemaError(f"{source}: glove layout is missing field {key!r}")
    slots = d["slots"]
    if len(slots) != N_SLOTS:
        raise SchemaError(f"{source}: glove layout field 'slots': expected {N_SLOTS} CyberGlove slots, found {len(slots)}")
    names, active, aliases = [], [], {}
    for i, s in enumerate(slots):
        for key in ("name", "active"):
            if key not in s:
                raise SchemaError(f"{source}: glove layout slot #{i + 1} is missing field {key!r}")
        if not isinstance(s["active"], bool):
            raise SchemaError(f"{source}: glove layout slot {s['name']!r} field 'active': expected true/false, found {s['active']!r}")
        names.append(str(s["name"]))
        active.append(s["active"])
        for a in s.get("aliases", []):
            aliases[str(a).lower()] = str(s["name"])
        aliases[str(s["name"]).lower()] = str(s["name"])
    if len(set(names)) != len(names):
        raise SchemaError(f"{source}: glove layout has duplicate slot names")
    return Layout(d["name"], tuple(names), tuple(active), aliases, d.get("description", ""))


@lru_cache(maxsize=None)
def _builtin(name: str) -> Layout:
    f = load_data_file("gloves", name, "glove layout")
    return _from_dict(f.data, str(f.path))


def load_layout(spec: str | Path) -> Layout:
    """A built-in layout by name (``cyberglove18``, ``cyberglove22``) or a layout JSON file."""
    s = str(spec)
    if s in BUILTIN_LAYOUTS:
        return _builtin(s)
    if not Path(s).is_file():
        raise InputError(f"{s}: expected a glove layout ({', '.join(BUILTIN_LAYOUTS)}) or a layout JSON/YAML file, found neither")
    f = load_data_file("gloves", s, "glove layout")
    return _from_dict(f.data, str(f.path))


def layout_for_sensor_count(n: int) -> Layout:
    """The built-in layout whose active sensor count (or 23 slots) matches ``n`` channels."""
    if n == 18:
        return load_layout("cyberglove18")
    if n in (22, N_SLOTS):
        return load_layout("cyberglove22")
    raise InputError(f"expected 18, 22 or 23 glove channels, found {n} (give a `layout` file for another glove)", param="layout")
