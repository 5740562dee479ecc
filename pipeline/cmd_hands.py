"""``handpipe hands list`` and ``handpipe hands show NAME``: the shipped hand models (and URDF hands), checked."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.text import Text

from . import ui
from .errors import HandpipeError
from .paths import check_out_file

hands_app = typer.Typer(rich_markup_mode=None, help="Hand models: list the shipped ones; show one with its model check; add a URDF hand.",
                        no_args_is_help=True)


@hands_app.command("list")
def list_cmd(as_json: bool = typer.Option(False, "--json", help="Print as JSON.")) -> None:
    """List shipped hand models (joints, fingers, finger lengths at zero in mm, check result)."""
    from rich.table import Table

    from handpipe.stages.handmodel import list_hands, list_joint_maps, load_hand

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
    tips: Optional[str] = typer.Option(None, "--tips", help="URDF only: fingertip link per human finger, e.g. thumb=LINK,index=LINK; the fingers not named keep the proposed links (FINGER=none leaves one out)."),
    as_json: bool = typer.Option(False, "--json", help="Print the model summary as JSON (SI units)."),
) -> None:
    """Joints with limits (deg; prismatic mm), fingers with their joints, fingertips and lengths at zero (mm), and a model check
    (limits, analytic Jacobian against finite differences)."""
    import numpy as np
    from rich.table import Table

    from handpipe.stages import retarget_config as rt_config
    from handpipe.stages.handmodel import load_hand
    from handpipe.stages.urdf_hand import load_with_tips

    h = load_with_tips(name, tips) if tips else rt_config.with_config_tips(load_hand(name))
    problems = h.check()
    s = h.summary()
    s["check"] = problems
    cfg = rt_config.load_config(h)
    s["retarget_config"] = cfg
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
    _print_config(cfg)
    if problems:
        raise HandpipeError(f"{name}: model check failed: " + "; ".join(problems))
    ui.out.print("check: ok (limits ordered, analytic Jacobian = finite differences, finite FK)")


def _print_config(cfg: dict) -> None:
    ui.out.print(f"retargeting config: {' <- '.join(cfg['sources'])}")
    sm, vec, dp = cfg["smoothing"], cfg["vector"], cfg["dexpilot"]
    ui.out.print(f"  smoothing: step_weight {sm['step_weight']:g}, chunk {sm['chunk']} frames, max_iter {sm['max_iter']}")
    ui.out.print(f"  vector: scaling {vec['scaling']}, huber_delta {vec['huber_delta'] * 1e3:g} mm, step_weight {vec['step_weight']:g}; "
                 + "; ".join(f"{v['origin']}->{v['task']} follows {v['human'][0]}->{v['human'][1]}"
                             + (f" (w {v.get('weight', 1.0):g})" if v.get("weight", 1.0) != 1.0 else "") for v in vec["vectors"]))
    ui.out.print(f"  dexpilot: fingers {', '.join(dp['fingers'])}; scaling {dp['scaling']}, huber_delta {dp['huber_delta'] * 1e3:g} mm, "
                 f"project below {dp['project_dist'] * 1e3:g} mm, release above {dp['escape_dist'] * 1e3:g} mm, "
                 f"eta1 {dp['eta1'] * 1e3:g} mm, eta2 {dp['eta2'] * 1e3:g} mm, step_weight {dp['step_weight']:g}, weights pinch {dp['pinch_weight']:g} / pair {dp['pair_weight']:g} / wrist {dp['wrist_weight']}")


@hands_app.command("add")
def add_cmd(
    urdf: Path = typer.Argument(..., help="URDF file of the robot hand."),
    tips: Optional[str] = typer.Option(None, "--tips", help="Fingertip link per human finger, e.g. thumb=link_15.0_tip,index=link_3.0_tip; the fingers not named keep the proposed links (leaf links, named from link names or by geometry), FINGER=none leaves one out."),
    out: Optional[Path] = typer.Option(None, "--out", help="Where to write the retargeting config (default: beside the URDF, <stem>.retarget.json)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing config."),
) -> None:
    """Add a URDF hand in one step: propose fingertip links, check FK and the Jacobian, write the retargeting
    config beside the model (fit retarget --robot ROBOT.urdf then uses it) and print what was found."""
    from handpipe.schemas.files import staged_path
    from handpipe.stages import retarget_config as rt_config
    from handpipe.stages.handmodel import load_hand
    from handpipe.stages.urdf_hand import load_with_tips, require_tip_links

    if not urdf.is_file():
        raise HandpipeError(f"{urdf}: URDF file not found")
    dest = out or urdf.with_name(urdf.stem + ".retarget.json")
    what = f"--out {out}" if out is not None else f"{dest} (the config beside the URDF)"
    check_out_file(dest, "--out", example=urdf.stem + ".retarget.json", may_replace=lambda p: force, label=what,
                   exists=f"{dest}: a retargeting config exists already; expected --force to overwrite it (or --out FILE)")
    h = load_with_tips(str(urdf.resolve()), tips) if tips else load_hand(str(urdf.resolve()))
    require_tip_links(h)
    problems = h.check()
    if problems:
        raise HandpipeError(f"{urdf}: model check failed: " + "; ".join(problems))
    cfg, shipped, taken = rt_config.starting_config(h)
    cfg["description"] = (f"written by `handpipe hands add {urdf.name}`"
                          + (f" from the shipped config schemas/retarget/{shipped.name} (its measured values; see its description)"
                             if shipped else "") + ": " + cfg["description"])
    rt_config.validate(cfg, h, str(dest))
    try:
        with staged_path(dest) as tmp:   # a hidden sibling, renamed into place: nothing half-written, nothing left behind
            tmp.write_text(json.dumps(cfg, indent=1) + "\n")
    except OSError as e:
        raise HandpipeError(f"{what}: could not write the config ({e.strerror or e}); expected a writable file path") from None
    ui.out.print(f"{h.name}: {h.n_joints} independent joints, palm link {h.meta.get('base_link')}")
    if h.meta.get("proposal"):
        ui.out.print(h.meta["proposal"])
    lengths = h.finger_lengths()
    for f in h.fingers:
        ch = h.chain(f)
        ui.out.print(f"  {f}: tip {ch.tip_link}, joints {' '.join(h.joint_names[i] for i in ch.vars)}, length {lengths[f] * 1e3:.1f} mm")
    ui.out.print("check: ok (limits ordered, analytic Jacobian = finite differences, finite FK)")
    if shipped:
        ui.out.print(f"started from the shipped config schemas/retarget/{shipped.name} for this URDF ("
                     + ", ".join(f"{k} {v}" for k, v in taken.items()) + "; the rest generated)")
    ui.out.print(f"wrote {dest}  (handpipe fit retarget --robot {urdf} --objective position|vector|dexpilot)")
