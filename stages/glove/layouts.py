"""CyberGlove layouts (which of the 23 CyberGlove byte slots a glove measures) as data.

The layouts live in ``schemas/gloves/<name>.json`` (``"kind": "glove_layout"``); a user
layout is a JSON/YAML file of the same shape.  Everything downstream works on the *active*
sensors, in slot order, named by the layout.

Which shipped layout a recording gets when none is given is data too: a layout is chosen for
the channel counts in its ``detect.channels`` (default: its number of active sensors), and for
data with all 23 slots whose DIP slots only repeat a function of the PIPs, the layout with
``detect.estimated_dips: true``.  Adding a glove is adding a layout file.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from handpipe.schemas import SchemaError, load_data_file, shipped_names
from handpipe.schemas.errors import InputError

N_SLOTS = 23


@dataclass(frozen=True)
class Layout:
    name: str
    slot_names: tuple[str, ...]        # all 23 slot names, slot order
    active: tuple[bool, ...]           # per slot: measured by this glove
    aliases: dict[str, str]            # alias (GraspDB/Shadow name, any case) -> slot name
    description: str = ""
    detect_channels: tuple[int, ...] = ()  # channel counts this layout is chosen for when none is given
    estimated_dips: bool = False           # chosen for 23-slot data whose DIP slots are PIP estimates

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
    if "n_sensors" in d and d["n_sensors"] != sum(active):
        raise SchemaError(f"{source}: glove layout field 'n_sensors': expected {sum(active)} (the active slots), found {d['n_sensors']!r}")
    det = d.get("detect", {})
    if not isinstance(det, dict) or set(det) - {"channels", "estimated_dips"}:
        raise SchemaError(f"{source}: glove layout field 'detect': expected an object with 'channels' and/or 'estimated_dips', found {det!r}")
    channels = det.get("channels", [sum(active)])
    if not (isinstance(channels, list) and all(isinstance(c, int) and c > 0 for c in channels)):
        raise SchemaError(f"{source}: glove layout field 'detect.channels': expected a list of channel counts, found {channels!r}")
    return Layout(d["name"], tuple(names), tuple(active), aliases, d.get("description", ""),
                  tuple(channels), bool(det.get("estimated_dips", False)))


def builtin_layouts() -> tuple[str, ...]:
    """Names of the shipped glove layouts (``schemas/gloves/*.json`` of kind ``glove_layout``)."""
    return tuple(n for n in shipped_names("gloves") if load_data_file("gloves", n, "glove data file").data.get("kind") == "glove_layout")


BUILTIN_LAYOUTS = builtin_layouts()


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


def detectable_channel_counts(names: tuple[str, ...] | None = None) -> list[int]:
    """The channel counts a shipped layout is chosen for."""
    return sorted({c for n in (names or BUILTIN_LAYOUTS) for c in _builtin(n).detect_channels})


def layout_for_sensor_count(n: int, estimated_dips: bool = False, *, names: tuple[str, ...] | None = None) -> Layout | None:
    """The shipped layout chosen for ``n`` channels (see the module doc), or None when none is."""
    cands = [_builtin(x) for x in (names or BUILTIN_LAYOUTS) if n in _builtin(x).detect_channels]
    if n == N_SLOTS and estimated_dips:
        cands = [c for c in cands if c.estimated_dips] or [_builtin(x) for x in (names or BUILTIN_LAYOUTS) if _builtin(x).estimated_dips]
    else:
        cands = [c for c in cands if not c.estimated_dips] or cands
    if len(cands) > 1:
        raise SchemaError(f"glove layouts {', '.join(c.name for c in cands)} are all chosen for {n} channels: "
                          "give each a distinct 'detect.channels'")
    return cands[0] if cands else None


def channel_count_hint() -> str:
    counts = detectable_channel_counts()
    return ", ".join(map(str, counts[:-1])) + f" or {counts[-1]}" if len(counts) > 1 else str(counts[0])
