"""``handpipe hands list`` and ``handpipe hands show NAME``: the shipped hand models (and URDF hands), checked."""
from __future__ import annotations

import json
from typing import Optional

import numpy as np
import typer
from rich.table import Table
from rich.text import Text

from handpipe.stages.handmodel import list_hands, list_joint_maps, load_hand
from handpipe.stages.urdf_hand import parse_tips

from . import ui
from .errors import HandpipeError

hands_app = typer.Typer(help="Hand models: list the shipped ones, show joints, limits and finger lengths, and check a model.",
                        no_args_is_help=True)


@hands_app.command("list")
def list_cmd(as_json: bool = typer.Option(False, "--json", help="Print as JSON.")) -> None:
    """List shipped hand models (joints, fingers, finger lengths at zero in mm, check result)."""
    rows = []
    for n in list_hands():
        h = load_hand(n)
        problems = h.check()
        rows.append({"name": n, "joints": h.n_joints, "fingers": list(h.fingers),
                     "finger_lengths_mm": {f: round(v * 1e3, 1) for f, v in h.finger_lengths().items()},
                     "check": "ok" if not problems else "; ".join(problems), "description": h.description})
    if as_json:
        ui.out.print_json(json.dumps({"hands": rows, "joint_maps": list_joint_maps()}))
        return
    t = Table(title="hand models (schemas/hands/)")
    for c in ("name", "joints", "fingers", "finger lengths at zero (mm)", "check"):
        t.add_column(c)
    for r in rows:
        t.add_row(r["name"], str(r["joints"]), " ".join(r["fingers"]),
                  " ".join(f"{f}={v:g}" for f, v in r["finger_lengths_mm"].items()), r["check"])
    ui.out.print(t)
    ui.out.print("joint maps (fit retarget --method joint-map): " + (", ".join(list_joint_maps()) or "none"))
    ui.out.print("URDF hands load directly: handpipe hands show path/to/hand.urdf [--tips thumb=LINK,...]")


@hands_app.command("show")
def show_cmd(
    name: str = typer.Argument(..., help="Shipped model name, a model .json, or a .urdf file."),
    tips: Optional[str] = typer.Option(None, "--tips", help="URDF only: fingertip link per human finger, e.g. thumb=LINK,index=LINK."),
    as_json: bool = typer.Option(False, "--json", help="Print the model summary as JSON (SI units)."),
) -> None:
    """Joints with limits (deg; prismatic mm), fingers with their joints, fingertips and lengths at zero (mm), and a model check
    (limits, analytic Jacobian against finite differences)."""
    h = load_hand(name, tips=parse_tips(tips)) if tips else load_hand(name)
    problems = h.check()
    s = h.summary()
    s["check"] = problems
    if as_json:
        ui.out.print_json(json.dumps(s, default=float))
        if problems:
            raise HandpipeError(f"{name}: model check failed: " + "; ".join(problems))
        return
    ui.out.print(Text.assemble((h.name, "bold"), f" — {h.description}"))
    if h.source:
        ui.out.print(f"source: {h.source}")
    if h.meta.get("proposal"):
        ui.out.print(h.meta["proposal"])
    t = Table(title=f"{h.name}: {h.n_joints} independent joints")
    for c in ("joint", "type", "lower", "upper", "unit"):
        t.add_column(c)
    for j in s["joints"]:
        pris = j["type"] == "prismatic"
        k = 1e3 if pris else 180 / np.pi
        t.add_row(j["name"], j["type"], f"{j['lower'] * k:.2f}", f"{j['upper'] * k:.2f}", "mm" if pris else "deg")
    ui.out.print(t)
    f_t = Table(title="fingers (all joints at zero)")
    for c in ("finger", "joints", "chain joints (coupled)", "tip (mm)", "length (mm)"):
        f_t.add_column(c)
    for f, d in s["fingers"].items():
        coupled = [c for c in d["chain_joints"] if c not in d["joints"]]
        f_t.add_row(f, " ".join(d["joints"]), " ".join(coupled) or "-",
                    "(" + ", ".join(f"{v * 1e3:.1f}" for v in d["tip_at_zero_m"]) + ")", f"{s['finger_lengths_m'][f] * 1e3:.1f}")
    ui.out.print(f_t)
    if h.actuation is not None:
        ui.out.print(f"actuation matrix J_a ({len(h.actuation['joints'])} joints × {len(h.actuation['actuators'])} actuators): "
                     + ", ".join(h.actuation["actuators"]))
    if s["idle_joints"]:
        ui.out.print(Text("note:", style="yellow"), "joints that move no fingertip (retargeting leaves them at mid-range; "
                     "name a link beyond them with --tips): " + ", ".join(s["idle_joints"]))
    if problems:
        raise HandpipeError(f"{name}: model check failed: " + "; ".join(problems))
    ui.out.print("check: ok (limits ordered, analytic Jacobian = finite differences, finite FK)")


def register(groups: dict) -> None:
    groups["app"].add_typer(hands_app, name="hands")
