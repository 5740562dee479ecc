"""The tables of a synergy fit, computed from streamed joint-angle batches.

``fit_synergy_tables`` reads the rows once for the PCA (frame rows: streamed moments; ``group_by``:
one row of C per group — the mean over subjects of each subject's mean), once more for the
frame-level weights, and returns the ``synergies``, ``synergy_weights``, ``synergy_ranges`` and
``synergy_trajectories`` tables (rad) with their metadata and a summary.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np
import pandas as pd

from handpipe.schemas import load_table_schema
from handpipe.schemas.errors import HandpipeError

from .batches import Progress, Rows, no_progress, positions
from .synergies import Moments, Synergies, reach_to_grasp, weight_ranges

ID_COLUMNS = ("subject", "session", "trial", "frame", "t", "grasp", "object", "phase")


@dataclass
class FitTables:
    """A fit's tables (name -> DataFrame), their Parquet metadata, and a summary for the CLI / manifest."""

    tables: dict[str, pd.DataFrame]
    metadata: dict[str, dict[str, Any]] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)


def fit_synergy_tables(rows: Rows, joints: list[str], *, columns: list[str], n_rows: int, label: str,
                       group_by: Optional[list[str]] = None, filters: Optional[dict[str, list[str]]] = None,
                       n_components: int = 3, standardize: bool = False, lower=None, upper=None,
                       open_posture: str = "zeros", t_open: float = 3.0, t_close: float = 3.0, rate: float = 10.0,
                       weights: bool = True, weights_sink: Optional[Callable[[pd.DataFrame], None]] = None,
                       progress: Progress = no_progress) -> FitTables:
    """The four tables of a synergy fit of the joint-angle rows ``rows`` (see the module doc).

    ``columns`` / ``n_rows`` / ``label`` describe the table (its columns, row count and name for messages).
    Frame-level weights (no ``group_by``) go batch by batch to ``weights_sink`` (a conformed
    ``synergy_weights`` DataFrame per batch) when one is given, and the returned tables then have no
    ``synergy_weights`` (unless no batch had a usable row); without a sink they are one table.
    """
    counter: dict[str, int] = {}
    J = len(joints)
    streamed: list[pd.DataFrame] = []
    n_sunk = 0  # weight rows handed to weights_sink
    id_cols = [c for c in ID_COLUMNS if c in columns]
    if group_by:
        bad = [g for g in group_by if g not in columns]
        if bad:
            raise HandpipeError(f"group_by={','.join(group_by)}: expected column(s) of {label}, found no {', '.join(bad)} "
                                f"(columns: {', '.join(columns[:30])})", param="group_by")
        id_cols = list(dict.fromkeys(id_cols + group_by))
    grasp_sums: dict[Any, list] = {}
    with progress("synergies: reading", n_rows) as bar:
        if group_by:
            keys = list(group_by) + (["subject"] if "subject" in columns and "subject" not in group_by else [])
            sums: dict[tuple, list] = {}
            for b in rows(keys, counter):
                if len(b.X):
                    g = pd.DataFrame(b.X, columns=range(J))
                    kdf = b.ids[keys].astype(object).where(b.ids[keys].notna(), None)
                    grp = g.groupby([kdf[k] for k in keys], dropna=False, sort=False)
                    s, c = grp.sum(), grp.size()
                    assert s.index.equals(c.index)
                    # sum() and size() of one groupby share their index order; zip by position
                    # (a label lookup cannot find keys holding NaN, e.g. the open hand's object)
                    for key, row, cnt in zip(s.index, s.to_numpy(), c.to_numpy()):
                        key = key if isinstance(key, tuple) else (key,)
                        acc = sums.setdefault(key, [np.zeros(J), 0])
                        acc[0] += row
                        acc[1] += int(cnt)
                bar.advance(b.n_read)
            C, crows = group_matrix(sums, group_by, keys)
            syn = Synergies(n_components=n_components, standardize=standardize, solver="svd").fit(C, joints)
        else:
            mom = Moments.zeros(J)
            for b in rows([c for c in ("grasp",) if c in columns], counter):
                mom = mom + Moments.of(b.X)
                if "grasp" in b.ids.columns and len(b.X):
                    codes, labels = pd.factorize(b.ids["grasp"], use_na_sentinel=False)
                    sums_g, cnts = group_sums(b.X, codes, len(labels))
                    for key, row, cnt in zip([None if pd.isna(v) else v for v in labels], sums_g, cnts):
                        acc = grasp_sums.setdefault(key, [np.zeros(J), 0])
                        acc[0] += row
                        acc[1] += int(cnt)
                bar.advance(b.n_read)
            if mom.n < 2:
                raise HandpipeError(f"{label}: expected at least 2 usable rows, found {mom.n} "
                                    f"({counter.get('nonfinite', 0)} non-finite, {counter.get('filtered_out', 0)} left out by the `filters`)",
                                    param="filters")
            syn = Synergies(n_components=n_components, standardize=standardize, solver="moments").fit_moments(mom, joints)
    warnings = check_synergy_rows(syn, len(C) if group_by else syn.n_samples_, J, label, group_by)
    K = syn.n_components_
    acols = [f"alpha_{k}" for k in range(1, K + 1)]
    # weights of the rows of C
    if group_by:
        alpha = syn.transform(C)
        rms, mx = syn.reconstruction_error(C)
        w = crows.copy()
        for i, c in enumerate(acols):
            w[c] = alpha[:, i]
        w["reconstruction_rms"], w["reconstruction_max"] = rms, mx
        amin, amax = alpha.min(axis=0), alpha.max(axis=0)
    else:
        # frame rows: weights are written batch by batch into a compressed in-memory Parquet file, so memory stays
        # at the compressed size (~40 MB per million frames) instead of a DataFrame of every frame
        amin, amax = np.full(K, np.inf), np.full(K, -np.inf)
        with progress("synergies: weights", n_rows) as bar:
            for b in rows(id_cols if weights else [], {}):
                if not len(b.X):
                    continue
                alpha = syn.transform(b.X)
                amin, amax = np.minimum(amin, alpha.min(axis=0)), np.maximum(amax, alpha.max(axis=0))
                if weights:
                    rms, mx = syn.reconstruction_error(b.X)
                    d = b.ids.copy()
                    d.insert(0, "row", positions(b))
                    for i, c in enumerate(acols):
                        d[c] = alpha[:, i]
                    d["reconstruction_rms"], d["reconstruction_max"] = rms, mx
                    d = conform_ids(d, "synergy_weights", acols + ["reconstruction_rms", "reconstruction_max"])
                    if weights_sink is not None:
                        weights_sink(d)
                        n_sunk += len(d)
                    else:
                        streamed.append(d)
                bar.advance(b.n_read)
        w = pd.concat(streamed, ignore_index=True) if streamed else pd.DataFrame({"row": pd.Series([], dtype="int64")})
    weights_df = conform_ids(w, "synergy_weights", acols + ["reconstruction_rms", "reconstruction_max"]) if (weights or group_by) else \
        conform_ids(pd.DataFrame({"row": pd.Series([], dtype="int64")}), "synergy_weights", acols + ["reconstruction_rms", "reconstruction_max"])
    ranges = weight_ranges(syn, lower, upper, np.vstack([amin, amax]) if np.isfinite(amin).all() else None)
    # reach-to-grasp trajectories
    if open_posture == "zeros":
        c_open = np.zeros(J)
        if lower is not None:
            c_open = np.clip(c_open, lower, upper)
    else:
        if group_by:
            hit = [i for i, g in enumerate(crows["group"]) if open_posture in (g, *(str(crows.iloc[i].get(k)) for k in group_by))]
            if not hit:
                raise HandpipeError(f"open_posture={open_posture!r}: expected 'zeros' or a value of group_by={','.join(group_by)}",
                                    param=("open_posture", "group_by"))
            c_open = C[hit[0]]
        else:
            if open_posture not in grasp_sums:
                raise HandpipeError(f"open_posture={open_posture!r}: expected 'zeros' or a grasp label of the table", param="open_posture")
            s, n = grasp_sums[open_posture]
            c_open = s / n
    a_open = syn.transform(c_open[None])[0]
    if group_by:
        tgt_alpha, tgt_grasp, tgt_group = alpha, crows.get("grasp", pd.Series([None] * len(crows))), crows["group"]
    else:
        labels = [k for k in grasp_sums if k is not None and k != open_posture]
        labels.sort(key=str)
        Cg = np.array([grasp_sums[k][0] / grasp_sums[k][1] for k in labels]).reshape(len(labels), J)
        tgt_alpha = syn.transform(Cg) if len(labels) else np.zeros((0, K))
        tgt_grasp, tgt_group = pd.Series(labels, dtype=object), pd.Series([None] * len(labels), dtype=object)
    tr = reach_to_grasp(syn, tgt_alpha, a_open, t_open, t_close, rate)
    traj = pd.DataFrame({"row": tr["row"], "grasp": np.asarray(tgt_grasp, dtype=object)[tr["row"]] if len(tgt_alpha) else [],
                         "group": np.asarray(tgt_group, dtype=object)[tr["row"]] if len(tgt_alpha) else [],
                         "t": tr["t"], "phase": tr["phase"]})
    for i, c in enumerate(acols):
        traj[c] = tr["alpha"][:, i]
    for i, j in enumerate(joints):
        traj[j] = tr["joints"][:, i]
    meta = {"joints": joints, "mean": dict(zip(joints, syn.mean_.tolist())), "scale": dict(zip(joints, syn.scale_.tolist())),
            "n_components": K, "standardize": standardize, "n_rows_of_C": int(len(C) if group_by else syn.n_samples_),
            "group_by": group_by, "filters": filters, "source": label, "open_posture": dict(zip(joints, c_open.tolist()))}
    summary = {"rows_of_C": meta["n_rows_of_C"], "frames_used": counter.get("rows", 0),
               "nonfinite_rows_skipped": counter.get("nonfinite", 0), "rows_filtered_out": counter.get("filtered_out", 0),
               "explained_variance_ratio": [round(float(x), 6) for x in syn.explained_variance_ratio_[:K]], "warnings": warnings}
    tables = {"synergies": syn.to_frame(), "synergy_weights": weights_df, "synergy_ranges": ranges, "synergy_trajectories": traj}
    if n_sunk:
        del tables["synergy_weights"]  # streamed to the sink
    return FitTables(
        tables=tables, summary=summary,
        metadata={"synergies": meta, "synergy_weights": {"n_components": K}, "synergy_trajectories": {"t_open": t_open, "t_close": t_close, "rate_hz": rate}},
    )


def check_synergy_rows(syn: Synergies, n: int, J: int, label: str, group_by: Optional[list[str]]) -> list[str]:
    """An error when the ``n`` rows of C cannot give the requested synergies (a PCA of n rows has at most n - 1
    with variance; no variance at all); warnings when the PCA is rank-deficient (fewer rows than joints) or a kept
    synergy explains no variance."""
    K = syn.n_components_
    rows = f"{n} rows of C" + (f" (groups of {','.join(group_by)})" if group_by else "")
    if n <= K:
        raise HandpipeError(f"{label}: expected more rows of C than n_components={K} (a PCA of n rows has at most n - 1 "
                            f"synergies), found {rows}; lower `n_components` or use more data", param="n_components")
    if not syn.eigenvalues_.sum() > 1e-12:   # rad²: below a micro-radian of spread, rounding noise of constant joints
        raise HandpipeError(f"{label}: expected joint angles that vary, found every joint constant over {rows}")
    out = []
    if n < J:
        out.append(f"{label}: {rows} for {J} joints: the PCA is rank-deficient (at most {n - 1} synergies carry variance)")
    dead = [k + 1 for k in range(K) if syn.explained_variance_ratio_[k] < 1e-12]
    if dead:
        out.append(f"{label}: synergies {', '.join(map(str, dead))} of the {K} kept explain no variance (the data have rank "
                   f"{K - len(dead)}); lower `n_components`")
    return out


def group_sums(X: np.ndarray, codes: np.ndarray, n_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """Row sums and counts per group code (one sort + reduceat, no Python loop over rows)."""
    if n_groups == 1:
        return X.sum(axis=0, keepdims=True), np.array([len(X)])
    order = np.argsort(codes, kind="stable")
    cnts = np.bincount(codes, minlength=n_groups)
    starts = np.concatenate([[0], np.cumsum(cnts)[:-1]])
    sums = np.add.reduceat(X[order], starts, axis=0)
    sums[cnts == 0] = 0  # reduceat of an empty slice repeats the next row
    return sums, cnts


def group_matrix(sums: dict[tuple, list], group_by: list[str], keys: list[str]) -> tuple[np.ndarray, pd.DataFrame]:
    """C: one row per --group-by value; with a subject column, the mean over subjects of each subject's mean."""
    ng = len(group_by)
    per: dict[tuple, list] = {}
    for key, (s, n) in sums.items():
        g = key[:ng]
        acc = per.setdefault(g, [[], 0])
        acc[0].append(s / n)
        acc[1] += n
    groups = sorted(per, key=lambda g: tuple("" if v is None else str(v) for v in g))
    if len(groups) < 2:
        raise HandpipeError(f"group_by={','.join(group_by)}: expected at least 2 groups to fit synergies, found {len(groups)}", param="group_by")
    C = np.array([np.mean(per[g][0], axis=0) for g in groups])
    rows = pd.DataFrame({"row": np.arange(len(groups))})
    for i, col in enumerate(group_by):
        rows[col] = [g[i] for g in groups]
    rows["group"] = [",".join(f"{c}={v}" for c, v in zip(group_by, g)) for g in groups]
    rows["n_frames"] = [per[g][1] for g in groups]
    rows["n_subjects"] = [len(per[g][0]) for g in groups]
    return C, rows


def conform_ids(df: pd.DataFrame, schema: str, value_cols: list[str]) -> pd.DataFrame:
    """Put every declared column in place (null where the row has no such id) and order them."""
    sch = load_table_schema(schema)
    out = {}
    n = len(df)
    for c in sch.columns:
        if c.name in df.columns:
            out[c.name] = df[c.name]
        elif c.name in ("n_frames", "n_subjects"):
            out[c.name] = np.ones(n, dtype=np.int64)
        else:
            out[c.name] = pd.Series([None] * n, dtype=object)
    for c in value_cols:
        out[c] = df[c] if c in df.columns else np.zeros(n)
    res = pd.DataFrame(out)
    for c in ("subject", "session", "trial", "grasp", "object", "phase", "group"):
        if c in res.columns:
            res[c] = res[c].astype(object).where(res[c].notna(), None).astype("string")  # vectorised; None -> <NA>
    return res
