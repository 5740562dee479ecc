"""Retarget one table of human motion onto a robot hand: the fit retarget stage.

Takes a glove table (human24 joint angles: fingertips by FK of the subject-scaled model) or a fingertips /
21-keypoint table (tips in the hand frame, m), picks the fingers both hands have, scales and aligns, and
solves with the one IK (``stages/ik.py`` through ``stages/retarget.py``) or maps joints directly
(``--method joint-map``). Returns the ``retarget`` table, its metadata and the printed summary;
reading and writing is the pipeline's.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from handpipe.schemas import FINGERS, arrays
from handpipe.schemas.errors import InputError

if TYPE_CHECKING:
    import pandas as pd
    import pyarrow as pa

    from handpipe.stages.handmodel import HandModel


def _as_text(col):
    """An id column as text, whatever the file stored: integral numbers without a decimal point (``12``, not ``12.0``)."""
    import math

    import pyarrow as pa

    if pa.types.is_dictionary(col.type):
        col = arrays.cast(col, col.type.value_type)
    if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
        return col

    def text(v):
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return None
        return str(int(v)) if isinstance(v, float) and v.is_integer() else str(v)
    return arrays.strings([text(v) for v in col.to_pylist()])


def _is_number(t) -> bool:
    import pyarrow as pa

    return pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_null(t)


def _first_not_number(col) -> tuple[int | None, object]:
    """(row, value) of the first value of a text column that is no number (None: every value parses)."""
    for i, v in enumerate(col.to_pylist()):
        if v is None:
            continue
        try:
            float(v)
        except (TypeError, ValueError):
            return i, v
    return None, None


def check_fingertips(df: pa.Table, src: str, row0: int = 0) -> tuple[pa.Table, list[str]]:
    """Required id and tip columns; returns the table with its ids as text and the fingers with data.  The values
    are checked where the rows are read in their stored order, so the errors name the file's own line or row
    (``check_tip_rows``, ``first_duplicate``: the command's scan, ``retarget_table`` before it sorts); ``row0`` is
    kept for callers that pass a piece's first row."""
    from handpipe.stages import retarget as rt

    names = df.column_names
    for c in ("subject", "sample"):
        if c not in names:
            raise InputError(f"{src}: expected id column {c!r} in the fingertips / keypoints table, found columns {list(names)[:12]}",)
    partial = {f: [f"{f}_tip_{a}" for a in "xyz" if f"{f}_tip_{a}" not in names] for f in FINGERS
               if any(f"{f}_tip_{a}" in names for a in "xyz")}
    partial = {f: m for f, m in partial.items() if m}
    if partial:
        missing = [c for m in partial.values() for c in m]
        raise InputError(f"{src}: expected x, y and z columns for every fingertip given, found {', '.join(missing)} missing")
    _check_tip_like(src, names)
    for c in ("subject", "session", "trial"):   # ids are strings (schema type), whatever the file stored
        if c in names:
            df = df.set_column(names.index(c), c, _as_text(df.column(c)))
    fingers = rt.tip_columns(names)
    if not fingers:
        raise InputError(f"{src}: expected fingertip columns {{finger}}_tip_x/_y/_z (m, hand frame) for at least one of "
                         f"{', '.join(FINGERS)}, found none")
    if not len(df):
        return df, []
    return df, [f for f in fingers if _finite_tips(df, f).all(axis=1).any()]


def _check_tip_like(src: str, names) -> None:
    """A finger without ``{f}_tip_x/_y/_z`` columns whose x, y and z are there under another name (``thumb_x``,
    ``Thumb_Tip_X``, ``thumbtip.x``) would be left out without a word: an InputError naming them and the names
    expected.  The other keypoints of the canonical 21 (``thumb_mcp_x`` ...) are columns of their own, not tips."""
    import re

    from handpipe.stages import retarget as rt

    have = set(names)
    known = {f"{k}_{a}" for k in rt.keypoint_names() for a in "xyz"}
    for f in FINGERS:
        want = [f"{f}_tip_{a}" for a in "xyz"]
        if any(c in have for c in want):
            continue
        axes: dict[str, list[str]] = {}
        for c in names:
            m = re.fullmatch(rf"{f}(?:[\W_]*(?:tip|end|pos(?:ition)?))?[\W_]*([xyz])", str(c), flags=re.IGNORECASE)
            if m and c not in known:
                axes.setdefault(m.group(1).lower(), []).append(str(c))
        if len(axes) == 3:
            found = [axes[a][0] for a in "xyz"]
            raise InputError(f"{src}: expected the {f} fingertip as columns {', '.join(want)}, found {', '.join(found)} "
                             f"(not used under those names: rename them to {', '.join(want)})")


def _finite_tips(t, f: str):
    """(n, 3) bool: finite x, y, z of finger ``f`` (text columns: False)."""
    import numpy as np

    out = []
    for a in "xyz":
        col = t.column(f"{f}_tip_{a}")
        out.append(np.isfinite(arrays.to_numpy(col).astype(float)) if _is_number(col.type) else np.zeros(len(col), bool))
    return np.stack(out, axis=1) if out else np.zeros((len(t), 0), bool)


ID_COLUMNS = ("subject", "session", "trial")


def _numbers(col):
    """A column as float64 (nulls NaN; text parsed, what does not parse NaN)."""
    import numpy as np
    import pyarrow as pa

    if pa.types.is_dictionary(col.type):
        col = arrays.cast(col, col.type.value_type)
    if _is_number(col.type):
        return arrays.to_numpy(col).astype(float)
    return np.array([_number_or_nan(v) for v in col.to_pylist()], float)


WRIST_TOLERANCE_M = 1e-3   # a hand-frame keypoints table's wrist: the origin, up to rounding


def check_tip_rows(t, where: Callable[[int], str]) -> None:
    """The values of fingertips rows in the order they are stored (a batch of the command's scan, or a whole table
    before sorting); ``where(i)`` names row ``i`` (``file:line`` of a CSV, ``file, row index i`` of a Parquet file).
    Raises an InputError at the first offending row of each check: an empty id (subject, session, trial, frame), a
    frame or sample that is no integer, a coordinate that is text, infinite or in millimetres, a finger with some but
    not all of its x, y, z (a missing detection has none of them).  Vectorised: a few numpy passes over the batch."""
    import numpy as np
    import pyarrow as pa

    from handpipe.stages import retarget as rt

    names = list(t.schema.names)
    n = t.num_rows
    if not n:
        return

    def first(mask) -> int | None:
        k = np.flatnonzero(mask)
        return int(k[0]) if k.size else None
    for c in ID_COLUMNS:
        if c in names and t.column(c).null_count:
            i = first(~arrays.to_numpy(arrays.compute("is_valid", t.column(c))).astype(bool))
            raise InputError(f"{where(i)}: expected a {c} id in column {c!r}, found an empty value "
                             "(every row needs its ids: subject [, session, trial, frame])")
    for c in ("frame", "sample"):
        if c not in names:
            continue
        v = _numbers(t.column(c))
        bad = first(~np.isfinite(v) | (v != np.round(v)))
        if bad is not None:
            x = t.column(c)[bad].as_py()
            found = "an empty value" if x is None or (isinstance(x, float) and np.isnan(x)) else repr(x)
            raise InputError(f"{where(bad)}: expected integer {c} ids in column {c!r}, found {found}")
    for f in rt.tip_columns(names):
        cols = [f"{f}_tip_{a}" for a in "xyz"]
        vals = []
        for c in cols:
            col = t.column(c)
            if pa.types.is_dictionary(col.type):
                col = arrays.cast(col, col.type.value_type)
            if not _is_number(col.type):
                i, v = _first_not_number(col) if (pa.types.is_string(col.type) or pa.types.is_large_string(col.type)) else (0, None)
                if i is not None:
                    raise InputError(f"{where(i)}: expected numbers (metres) in column {c!r}, found "
                                     + (repr(v) if v is not None else str(col.type)))
            vals.append(_numbers(col))
        X = np.stack(vals, axis=1)
        nan = np.isnan(X)
        part = first(nan.any(axis=1) & ~nan.all(axis=1))
        if part is not None:
            gone = [c for c, m in zip(cols, nan[part]) if m]
            raise InputError(f"{where(part)}: expected all of {', '.join(cols)} (a fingertip) or none of them (a missing "
                             f"detection of the {f}), found {', '.join(gone)} empty; fill or empty the {f}'s coordinates")
        inf = first(np.isinf(X).any(axis=1))
        if inf is not None:
            c = cols[int(np.flatnonzero(np.isinf(X[inf]))[0])]
            raise InputError(f"{where(inf)}: expected a finite coordinate (metres) in column {c!r}, found "
                             f"{X[inf, cols.index(c)]:g} (an overflow or division by zero upstream? an empty value marks "
                             "a missing fingertip)")
        with np.errstate(invalid="ignore"):
            big = first((np.abs(X) > 2.0).any(axis=1))
        if big is not None:
            k = int(np.argmax(np.abs(np.nan_to_num(X[big]))))
            raise InputError(f"{where(big)}: expected fingertip coordinates in metres (|x| < 2 m), found {X[big, k]:.4g} "
                             f"in column {cols[k]!r} (millimetres? divide by 1000)")
    if all(f"wrist_{a}" in names for a in "xyz"):
        # a keypoints table in the hand frame has its wrist at the origin (docs/keypoints.md); camera or world
        # coordinates would be retargeted as if they were hand-frame points
        W = np.stack([_numbers(t.column(f"wrist_{a}")) for a in "xyz"], axis=1)
        with np.errstate(invalid="ignore"):
            off = first(np.linalg.norm(W, axis=1) > WRIST_TOLERANCE_M)
        if off is not None:
            raise InputError(f"{where(off)}: expected keypoints in the hand frame (wrist at the origin), found the wrist "
                             f"{np.linalg.norm(W[off]) * 1e3:.0f} mm from it (camera or world coordinates? `handpipe "
                             "ingest keypoints` expresses them in the hand frame; docs/keypoints.md)")


def order_column(names) -> str | None:
    """The column that numbers a recording's frames: ``frame``, else ``sample``."""
    return "frame" if "frame" in names else ("sample" if "sample" in names else None)


def first_duplicate(t) -> tuple[int, int] | None:
    """Rows (i, j), i < j in ``t``'s order, that share their recording (subject, session, trial) and frame (``sample``
    without a frame column): None if every frame is unique.  One sort of the ids, then neighbours compared."""
    import numpy as np
    import pyarrow as pa

    names = list(t.schema.names)
    o = order_column(names)
    if o is None or t.num_rows < 2:
        return None
    keys = [c for c in ID_COLUMNS if c in names] + [o]
    cols = {}
    for k in keys:
        col = t.column(k)
        cols[k] = arrays.cast(col, col.type.value_type) if pa.types.is_dictionary(col.type) else col
    idx = arrays.to_numpy(arrays.compute("sort_indices", pa.Table.from_arrays(list(cols.values()), names=keys),
                                         options=arrays.sort_options([(k, "ascending", "at_end") for k in keys])))
    idx = idx.astype(np.int64)
    same = np.ones(len(idx) - 1, bool)
    for k in keys:
        v = arrays.to_numpy(cols[k])
        v = v[idx]
        same &= v[1:] == v[:-1]
    if not same.any():
        return None
    a = np.flatnonzero(same)
    pairs = np.sort(np.stack([idx[a], idx[a + 1]], axis=1), axis=1)
    j = int(np.argmin(pairs[:, 1]))   # the first row (in t's order) that repeats an earlier one
    return int(pairs[j, 0]), int(pairs[j, 1])


def duplicate_error(t, i: int, j: int, where: Callable[[int], str]) -> InputError:
    """The one line of rows ``i`` and ``j`` of ``t`` with the same recording and frame."""
    names = list(t.schema.names)
    o = order_column(names)
    ids = ", ".join(f"{c} {t.column(c)[j].as_py()!r}" for c in ID_COLUMNS if c in names)
    at, first = where(j), where(i)
    for sep, word in ((", row index ", "row index "), (":", "line ")):   # the same file: its line / row only
        fa, _, ra = first.rpartition(sep)
        if fa and fa == at.rpartition(sep)[0] and ra.isdigit():
            first = word + ra
            break
    return InputError(f"{at}: expected a unique {o} per subject/session/trial, found {o} {t.column(o)[j].as_py()} "
                      f"of {ids} again (first at {first}); remove the duplicate row"
                      + ("" if o == "frame" else " (without a frame column, sample numbers the frames)"))


def check_tip_data(source: str, rows: int, tip_columns: list[str], present: list[str]) -> None:
    """A fingertips table with rows and at least one finite fingertip (before the fingers are matched to a robot)."""
    if not rows:
        raise InputError(f"{source}: expected fingertip rows, found none (an empty table, or a CSV header only)")
    if tip_columns and not present:
        raise InputError(f"{source}: expected a finite fingertip in at least one row, found none in {rows} row(s) "
                         f"(every {'/'.join(tip_columns)} coordinate is empty or NaN)")



def _number_or_nan(v) -> float:
    try:
        return float(v) if v is not None else float("nan")
    except (TypeError, ValueError):
        return float("nan")


def _pandas_like(v):
    """A missing value shown as pandas shows it in an error (nan), any other as it is."""
    return float("nan") if v is None else v


def sort_frames(df):
    """Rows sorted by subject, session, trial, frame, sample (those present; stable, missing values last): a
    pandas DataFrame or a pyarrow Table."""
    from handpipe.stages.retarget import column_names

    keys = [c for c in ("subject", "session", "trial", "frame", "sample") if c in column_names(df)]
    if not hasattr(df, "column_names"):
        return df.sort_values(keys, kind="stable").reset_index(drop=True) if keys else df.reset_index(drop=True)
    if not keys or len(df) < 2:
        return df
    import pyarrow as pa

    cols = {}
    for k in keys:   # NaN is a missing value, as in pandas: last, in table order among the others (Arrow: before nulls)
        cols[k] = arrays.nan_as_null(df.column(k))
    idx = arrays.compute("sort_indices", pa.Table.from_arrays(list(cols.values()), names=list(cols)),
                         options=arrays.sort_options([(k, "ascending", "at_end") for k in keys]))
    return arrays.compute("take", df, idx)


def output_table(cols: dict[str, Any]) -> pa.Table:
    """The retarget columns (``retarget.output_columns``) as a pyarrow Table of the retarget schema's types: text ids
    as strings, integral ids with missing values as nullable integers."""
    import pyarrow as pa

    from handpipe.schemas import load_table_schema

    aschema = load_table_schema("retarget").arrow_schema(list(cols))
    out = []
    for f in aschema:
        v = cols[f.name]
        if isinstance(v, (pa.Array, pa.ChunkedArray)):
            if pa.types.is_dictionary(v.type):
                v = arrays.cast(v, v.type.value_type)
            if v.type != f.type:
                if pa.types.is_floating(v.type) and pa.types.is_integer(f.type):
                    v = arrays.nan_as_null(v)
                v = arrays.cast(v, f.type)
            out.append(v)
        else:
            out.append(arrays.from_values(v, f.type))
    return pa.Table.from_arrays(out, schema=aschema.remove_metadata())


@dataclass
class RetargetSetup:
    """What every piece of one ``fit retarget`` run shares (``setup``): the robot, the options, and the facts of
    the whole input table that a piece cannot see (its fingers, the open-hand finger lengths)."""
    hand: HandModel
    glove: bool                       # glove input (FK of the subject-scaled human24), else fingertips / keypoints
    source: str
    lengths: dict
    scale: bool
    method: str
    reference: HandModel | None
    align_fingers: bool
    tol: float
    kw: dict
    objective: str
    config: dict
    smooth: bool
    lowpass_alpha: float | None
    fingers: list[str]
    open_lengths: dict = field(default_factory=dict)   # tips input without subject lengths: measured, per subject
    notes: list[str] = field(default_factory=list)     # notes about the whole table
    joint_map: dict | None = None


def setup(hand: HandModel, *, glove: bool, source: str, lengths: dict, scale: bool, method: str, mapping: Path | None,
          reference: HandModel | None, align_fingers: bool, tol: float, max_iter: int | None, restarts: int,
          objective: str, config: dict[str, Any], smooth: bool, lowpass_alpha: float | None,
          tip_fingers: list[str] | None = None, tip_columns: list[str] | None = None,
          open_hand: pd.DataFrame | None = None) -> RetargetSetup:
    """The shared part of a run.  Fingertips input: ``tip_fingers`` are the fingers with data in the whole table
    (``check_fingertips``), ``tip_columns`` its fingers with tip columns (for the error), ``open_hand`` its rows
    flagged ``open_hand`` in table order (the finger lengths to scale to, without a subjects table)."""
    from handpipe.stages import retarget as rt
    from handpipe.stages import retarget_config as rt_config

    notes: list[str] = []
    open_lengths: dict = {}
    if glove:
        fingers = [f for f in rt.HUMAN_FINGERS_ORDER if f in hand.fingers]
        if not lengths:
            notes.append("no subjects table: glove fingertips from the unscaled human24 model")
    else:
        fingers = [f for f in (tip_fingers or []) if f in hand.fingers]
        if not fingers:
            raise InputError(f"{source}: none of its fingers ({', '.join(tip_columns or [])}) is a finger of {hand.name} "
                             f"({', '.join(hand.fingers)}); for a URDF name them with `tips`", param="tips")
        if scale and not lengths:
            if open_hand is not None and len(open_hand):
                open_lengths = rt.open_hand_lengths(open_hand, hand, fingers)
            if open_lengths:
                notes.append(f"finger lengths measured from open-hand frames of {len(open_lengths)} subject(s)")
            else:
                notes.append("no subjects table and no open-hand frames: robot not scaled")
    kw: dict = {"restarts": restarts}
    if max_iter:
        kw["max_iter"] = max_iter
    jm = rt_config.load_joint_map(mapping, hand)[0] if method == "joint-map" else None
    return RetargetSetup(hand, glove, source, dict(lengths), scale, method, reference, align_fingers, tol, kw, objective,
                         config, smooth, lowpass_alpha, fingers, open_lengths, notes, jm)


def retarget_piece(st: RetargetSetup, df: pd.DataFrame | pa.Table, *, carry: dict | None = None, row0: int = 0,
                   progress: Callable[[int], None] | None = None) -> tuple[pa.Table, dict[str, Any]]:
    """The ``retarget`` rows of one piece of the input: whole recordings, or the next consecutive frames of one
    recording with ``carry`` = the previous piece's ``info["carry"]``.  ``df``: a DataFrame (glove input) or a pyarrow
    Table (a fingertips or keypoints input, as the pieces are read: no pandas on that path).  Returns the rows as a
    pyarrow Table of the retarget schema (sorted as the whole table would be) and the piece's info: carry, notes,
    per-subject alignment rms / scaling / lengths, solve time."""
    from handpipe.stages import retarget as rt
    from handpipe.stages.handmodel import load_hand

    hand = st.hand
    kps = None
    df = sort_frames(df)
    if st.glove:
        if "sample" not in df.columns:
            df["sample"] = df["frame"].astype("int64")
        fingers, targets, hl, _, kps = rt.glove_targets(df, load_hand("human24"), hand, st.lengths)
    else:
        if "sample" not in df.column_names and "frame" in df.column_names:
            df = df.append_column("sample", df.column("frame"))  # a keypoints table has frames, not samples
        df, _ = check_fingertips(df, st.source, row0)
        fingers = st.fingers
        targets = rt.tips_array(df, fingers)
        kps = rt.human_points_from_table(df)
        hl = dict(st.lengths) or dict(st.open_lengths)
    use_lengths = hl if st.scale else None
    solve_s = 0.0
    if st.method == "joint-map":
        cols = rt.joint_map_retarget(df, hand, st.joint_map, fingers, targets, st.reference, use_lengths,
                                     st.align_fingers, st.tol)
        res: dict[str, Any] = {}
    else:
        t_solve = time.perf_counter()
        cols, res = rt.retarget_columns(hand, df, fingers, targets, lengths=use_lengths, method=st.method, tol=st.tol,
                                        reference=st.reference, per_finger=st.align_fingers, progress=progress,
                                        objective=st.objective, config=st.config, keypoints=kps, smooth=st.smooth,
                                        lowpass_alpha=st.lowpass_alpha or 1.0, carry=carry, **st.kw)
        solve_s = time.perf_counter() - t_solve
    table = output_table(cols)
    info = {"carry": res.get("carry"), "notes": list(res.get("notes", [])),
            "alignment_rms_m": dict(res.get("alignment_rms_m", {})), "scaling": dict(res.get("scaling", {})),
            "scaled_lengths_m": dict(use_lengths or {}),
            "solve_s": solve_s, "frames": table.num_rows}
    return table, info


def merge_info(infos: list[dict[str, Any]]) -> dict[str, Any]:
    """The pieces' infos (in table order) as one: notes once each in order, per-subject dicts joined, times added."""
    out: dict[str, Any] = {"notes": [], "alignment_rms_m": {}, "scaling": {}, "scaled_lengths_m": {}, "solve_s": 0.0,
                           "frames": 0}
    for i in infos:
        out["notes"] += [n for n in i["notes"] if n not in out["notes"]]
        for k in ("alignment_rms_m", "scaling", "scaled_lengths_m"):
            out[k].update(i[k])
        out["solve_s"] += i["solve_s"]
        out["frames"] += i["frames"]
    return out


def finish(st: RetargetSetup, info: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """The table's metadata and the run's notes from the merged info of all pieces."""
    from handpipe.stages import retarget as rt

    hand, name, reference = st.hand, st.hand.name, st.reference
    notes = list(st.notes)
    # the decision subject_robot took for every piece (a function of the two models)
    chir = rt.chirality(reference, hand, st.fingers) if reference is not None else None
    if chir is not None and chir.mirrored:
        notes.append(chir.note(name))
    if st.method != "joint-map":
        notes.extend(info["notes"])
        rms = info["alignment_rms_m"]
        if reference is not None and rms and st.align_fingers:
            notes.append(f"fingertips moved from the {reference.name} frame to the {name} frame finger by finger "
                         f"(open hands matched per finger; the whole-hand match would leave rms "
                         + ", ".join(f"{k} {v * 1e3:.1f} mm" for k, v in list(rms.items())[:4]) + ")")
        elif reference is not None and rms:
            notes.append(f"fingertips moved from the {reference.name} frame to the {name} frame (open-hand match, rms "
                         + ", ".join(f"{k} {v * 1e3:.1f} mm" for k, v in list(rms.items())[:4]) + ")")
    ref_name = reference.name if reference is not None else None
    joint_units = {n: ("m" if (hand.joint_types and hand.joint_types[i] == "prismatic") else "rad")
                   for i, n in enumerate(hand.joint_names)}
    meta = {"robot": name, "aligned_from": ref_name, "aligned_per_finger": bool(st.align_fingers and ref_name),
            "robot_source": hand.source, "tips": hand.meta.get("tips"), "base_link": hand.meta.get("base_link"),
            "joints": list(hand.joint_names), "joint_units": joint_units, "method": st.method, "tol_m": st.tol,
            "scaled_lengths_m": info["scaled_lengths_m"] if st.scale else {}, "fingers": list(st.fingers),
            "objective": st.objective, "scaling": info["scaling"], "smooth": st.smooth, "lowpass": st.lowpass_alpha,
            "config_sources": st.config["sources"],
            # a left robot hand: the (right-hand) targets were mirrored; with --align none nothing is
            "mirrored": bool(chir is not None and chir.mirrored),
            "chirality_rms": None if chir is None else [chir.rms_proper, chir.rms_mirrored]}
    return meta, notes


def retarget_table(hand: HandModel, *, glove_df: pd.DataFrame | None = None, tips_df: pd.DataFrame | None = None,
                   source: str, lengths: dict, scale: bool, method: str, mapping: Path | None,
                   reference: HandModel | None, align_fingers: bool, tol: float, max_iter: int | None, restarts: int,
                   objective: str, config: dict[str, Any], smooth: float | None, lowpass_alpha: float | None,
                   progress: Callable[[int], None] | None = None) -> tuple[pd.DataFrame, dict[str, Any], dict[str, Any]]:
    """The ``retarget`` table of ``glove_df`` (else ``tips_df``) on ``hand`` in one piece, its metadata and summary
    (``fit retarget`` itself runs ``setup`` / ``retarget_piece`` / ``finish`` piece by piece: bounded memory).

    ``lengths``: subject → finger → length (m) for scaling (``scale``); ``reference``: the hand model the
    tips were measured on, for the open-hand alignment (None: none); ``progress(n)`` is called as frames
    are solved.
    """
    from handpipe.stages import retarget as rt

    if glove_df is None and tips_df is None:
        raise InputError("retarget_table: expected glove_df or tips_df, found neither")
    kw = {}
    if glove_df is None:
        import pyarrow as pa

        df = pa.Table.from_pandas(tips_df, preserve_index=False)

        def where(i: int) -> str:
            return f"{source}, row index {i}"
        check_tip_rows(df, where)   # in the rows' own order: the errors name the DataFrame's row
        dup = first_duplicate(df)
        if dup is not None:
            raise duplicate_error(df, *dup, where)
        df = sort_frames(df)
        if "sample" not in df.column_names and "frame" in df.column_names:
            df = df.append_column("sample", df.column("frame"))
        df, present = check_fingertips(df, source)
        check_tip_data(source, df.num_rows, rt.tip_columns(df), present)
        kw = {"tip_fingers": present, "tip_columns": rt.tip_columns(df), "open_hand": df.to_pandas()}
    else:
        df = sort_frames(glove_df.copy())
    st = setup(hand, glove=glove_df is not None, source=source, lengths=lengths, scale=scale, method=method,
               mapping=mapping, reference=reference, align_fingers=align_fingers, tol=tol, max_iter=max_iter,
               restarts=restarts, objective=objective, config=config, smooth=bool(smooth), lowpass_alpha=lowpass_alpha, **kw)
    table, info = retarget_piece(st, df, progress=progress)
    table = table.to_pandas()
    meta, notes = finish(st, merge_info([info]))
    summary = rt.retarget_summary(table, st.fingers, tol, info["solve_s"], notes)
    summary["mirrored"] = meta["mirrored"]   # as fit retarget's summary
    return table, meta, summary
