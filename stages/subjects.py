"""Simulated subjects: hand sizes and the per-finger scaled 24-DoF model (Ficuciello et al.).

The five subjects of Ficuciello et al. (Table 2, finger lengths from the palm
base to the fingertip in the open hand) come first; further subjects are drawn
around them: one overall size factor per subject (adult hands vary by roughly
±6 % in length) times small per-finger deviations (±2 %), so finger proportions
stay human.  Every subject also carries the small idiosyncrasies a real
recording shows: a personal offset of the rest posture and of the grasp
postures, and a movement-speed factor.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from handpipe.schemas import FINGERS

# Ficuciello et al. Table 2, mm.
PUBLISHED_FINGER_LENGTHS_MM: dict[str, dict[str, float]] = {
    "S1": {"thumb": 115, "index": 165, "middle": 170, "ring": 160, "little": 140},
    "S2": {"thumb": 120, "index": 170, "middle": 175, "ring": 165, "little": 140},
    "S3": {"thumb": 130, "index": 173, "middle": 180, "ring": 173, "little": 155},
    "S4": {"thumb": 125, "index": 180, "middle": 185, "ring": 175, "little": 150},
    "S5": {"thumb": 140, "index": 190, "middle": 200, "ring": 185, "little": 165},
}
SIZE_SD = 0.06      # between-subject s.d. of overall hand size (fraction)
FINGER_SD = 0.02    # within-hand s.d. of each finger around the overall size (fraction)
POSTURE_SD = 0.04   # rad: personal offset of each joint in every posture (how this person grasps)


@dataclass(frozen=True)
class Subject:
    """One simulated participant."""

    id: str
    finger_lengths: dict[str, float]  # finger -> metres, palm base to fingertip (open hand)
    posture_offset: np.ndarray = field(repr=False, compare=False)  # (24,) rad, added to every grasp posture
    speed: float = 1.0  # >1: moves faster (durations divided by it)
    source: str = "published"  # "published" (Ficuciello et al.) or "random"

    def model(self, base: str = "human24"):
        """The hand model scaled to this subject's fingers (kinematics engineer's ``HandModel.scaled``)."""
        from handpipe.stages.handmodel import load_hand

        return load_hand(base).scaled(dict(self.finger_lengths))


def _offsets(rng: np.random.Generator, n_joints: int = 24) -> np.ndarray:
    return rng.normal(0.0, POSTURE_SD, n_joints)


def published_subjects(seed: int = 0) -> list[Subject]:
    """S1..S5 of Ficuciello et al. with seeded personal posture offsets and speeds."""
    out = []
    for i, (sid, mm) in enumerate(PUBLISHED_FINGER_LENGTHS_MM.items()):
        rng = np.random.default_rng([seed, 1000 + i])
        out.append(Subject(sid, {f: mm[f] / 1000.0 for f in FINGERS}, _offsets(rng),
                           float(np.clip(rng.normal(1.0, 0.08), 0.8, 1.2)), "published"))
    return out


def random_subject(sid: str, rng: np.random.Generator) -> Subject:
    """A subject drawn around the mean of the published hands."""
    mean = {f: np.mean([v[f] for v in PUBLISHED_FINGER_LENGTHS_MM.values()]) / 1000.0 for f in FINGERS}
    size = float(np.clip(rng.normal(1.0, SIZE_SD), 0.8, 1.2))
    per = np.clip(rng.normal(1.0, FINGER_SD, len(FINGERS)), 0.94, 1.06)
    lengths = {f: round(mean[f] * size * p, 5) for f, p in zip(FINGERS, per)}
    return Subject(sid, lengths, _offsets(rng), float(np.clip(rng.normal(1.0, 0.08), 0.8, 1.2)), "random")


def make_subjects(n: int, seed: int = 0) -> list[Subject]:
    """``n`` subjects: the five published ones first, then random ones (S6, S7, ...)."""
    if n < 1:
        raise ValueError(f"expected at least one subject, found n={n}")
    subjects = published_subjects(seed)[:n]
    for i in range(len(subjects), n):
        subjects.append(random_subject(f"S{i + 1}", np.random.default_rng([seed, 2000 + i])))
    return subjects


def hand_length(model) -> float:
    """Wrist to middle fingertip with the open hand (all joints zero), metres."""
    from .grasp_synthesis import hand_length as _hl

    return _hl(model)


def subjects_frame(subjects: list[Subject], models: dict | None = None) -> pd.DataFrame:
    """One row per subject: finger lengths (m), scale factors to human24, hand length (m)."""
    from handpipe.stages.handmodel import load_hand

    base = load_hand("human24").finger_lengths()
    rows = []
    for s in subjects:
        m = models[s.id] if models and s.id in models else s.model()
        row = {"subject": s.id, "source": s.source, "hand_length": hand_length(m), "speed": s.speed}
        for f in FINGERS:
            row[f"{f}_length"] = s.finger_lengths[f]
            row[f"{f}_scale"] = s.finger_lengths[f] / base[f]
        rows.append(row)
    return pd.DataFrame(rows)


# a human finger from the palm base to the tip (Ficuciello et al. Table 2: 115-200 mm); outside this the table is not
# in metres (or not finger lengths)
FINGER_LENGTH_RANGE_M = (0.02, 0.4)


def check_subject_lengths(subjects: pd.DataFrame, src: str) -> tuple[dict[str, dict[str, float]], list[str]]:
    """Finger lengths (m) per subject of a subjects table given for scaling, checked: a ``subject`` column, at least
    one ``{finger}_length_m`` column of numbers in metres, a subject on several rows only with the same lengths.
    Returns the lengths (as ``subject_lengths``) and notes on the fingers left unscaled (a column or value missing)."""
    from handpipe.schemas.errors import InputError

    if "subject" not in subjects.columns:
        raise InputError(f"{src}: expected a 'subject' column in the subjects table, found columns "
                         f"{list(subjects.columns)[:12]}")
    cols = [f"{f}_length_m" for f in FINGERS]
    have = [c for c in cols if c in subjects.columns]
    if not have:
        raise InputError(f"{src}: expected finger length columns {', '.join(cols)} (m) in the subjects table, found "
                         f"none (columns {list(subjects.columns)[:12]})")
    if subjects["subject"].isna().any():
        i = int(np.flatnonzero(subjects["subject"].isna().to_numpy())[0])
        where = f"line {i + 2}" if str(src).lower().endswith(".csv") else f"row index {i}"
        raise InputError(f"{src}: expected a subject id on every row, found an empty one on {where}")
    vals = {}
    for c in have:
        v = pd.to_numeric(subjects[c], errors="coerce")
        bad = v.isna() & subjects[c].notna()
        if bad.any():
            i = int(np.flatnonzero(bad.to_numpy())[0])
            raise InputError(f"{src}: expected numbers (m) in {c}, found {subjects[c].iloc[i]!r} for subject "
                             f"{subjects['subject'].iloc[i]}")
        vals[c] = v.to_numpy(float)
    lo, hi = FINGER_LENGTH_RANGE_M
    for c, v in vals.items():
        out = np.flatnonzero(np.isfinite(v) & ((v < lo) | (v > hi)))
        if out.size:
            i = int(out[0])
            hint = " (millimetres? divide by 1000)" if v[i] > 10 else ""
            raise InputError(f"{src}: expected finger lengths in metres ({lo}-{hi} m), found {c} {v[i]:g} for subject "
                             f"{subjects['subject'].iloc[i]}{hint}")
    subj = subjects["subject"].astype(str).to_numpy()
    first: dict[str, int] = {}
    for i, s_ in enumerate(subj.tolist()):   # one row per subject, not per frame
        j = first.setdefault(s_, i)
        if j != i and any(not (np.isnan(v[i]) and np.isnan(v[j])) and v[i] != v[j] for v in vals.values()):
            where = (f"lines {j + 2} and {i + 2}" if str(src).lower().endswith(".csv")
                     else f"row indices {j} and {i}")   # (a CSV's header is line 1)
            raise InputError(f"{src}: expected one set of finger lengths per subject, found subject {s_} on {where} "
                             "with different lengths")
    lengths = subject_lengths(subjects)
    notes = []
    missing: dict[str, list[str]] = {}
    for s_ in first:
        for f in FINGERS:
            if f not in lengths.get(s_, {}):
                missing.setdefault(f, []).append(s_)
    for f, ss in missing.items():
        who = ", ".join(ss[:5]) + (f" and {len(ss) - 5} more" if len(ss) > 5 else "")
        notes.append(f"{src}: no {f}_length_m for subject(s) {who}: that finger keeps the model's length")
    return lengths, notes


def subject_lengths(subjects: pd.DataFrame | None) -> dict[str, dict[str, float]]:
    """Finger lengths (m) per calibrated subject, from the ``subjects`` table (null lengths dropped)."""
    out: dict[str, dict[str, float]] = {}
    if subjects is None or not len(subjects):
        return out
    for _, r in subjects.iterrows():  # one row per subject, not per frame
        L = {f: float(r[f"{f}_length_m"]) for f in FINGERS if f"{f}_length_m" in r and pd.notna(r[f"{f}_length_m"])}
        if L:
            out[str(r["subject"])] = L
    return out
