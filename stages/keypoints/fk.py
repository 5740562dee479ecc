"""Forward kinematics of a hand model to the canonical 21 keypoints.

Which model point is which keypoint is data (``schemas/keypoints/canonical21.json``, ``models``): the
hand-frame origin, the origin of a chain joint's axis, or a finger's tip.  Each keypoint becomes a
chain of its own — the finger chain cut just before that joint — so one ``HandModel`` (the *keypoint
model*) has a "finger" per keypoint: its ``fingertips`` are the keypoints, its ``jacobians`` theirs,
and the batched IK solver of ``stages.retarget`` fits all keypoints of a finger at once through its
public API.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from handpipe.schemas import KeypointLayout, load_keypoint_layout

from ..handmodel import Chain, HandModel, HandModelError


def _cut(ch: Chain, k: int, name: str) -> Chain:
    """The chain up to (not including) chain joint ``k``: its end is the origin of that joint's axis."""
    for i, s in enumerate(ch.steps):
        if s.kind in ("R", "P") and s.joint == k:
            return replace(ch, finger=name, steps=ch.steps[:i], joint_names=ch.joint_names[:k],
                           C=ch.C[:k], c0=ch.c0[:k], tip_link=name)
    raise HandModelError(f"finger {ch.finger!r}: chain joint #{k} has no step")  # a compiled chain always has it


def keypoint_model(model: HandModel, layout: KeypointLayout | None = None) -> HandModel:
    """``model`` with one chain per non-root keypoint (chain name = keypoint name), in layout order.

    Cached on the model (a scaled copy starts with an empty cache and builds its own)."""
    layout = layout or load_keypoint_layout()
    key = f"keypoint_model:{layout.name}"
    if key in model._cache:
        return model._cache[key]
    points = layout.model_points(model.name)
    root = [n for n, p in zip(layout.names, layout.parents) if p < 0]
    chains = []
    for name in layout.names:
        spec = points[name]
        at = spec["at"]
        if at == "origin":
            if name not in root:
                raise HandModelError(f"schemas/keypoints/{layout.name}.json: models.{model.name}.points.{name}: "
                                     f"expected 'origin' only for the root joint {root[0]!r}, found it on {name!r}")
            continue
        if at == "tip":
            chains.append(replace(model.chain(spec["finger"]), finger=name, tip_link=name))
            continue
        owner = [ch for ch in model.chains if spec["joint"] in ch.joint_names]
        if not owner:
            raise HandModelError(f"schemas/keypoints/{layout.name}.json: models.{model.name}.points.{name}.joint: "
                                 f"expected a chain joint of hand {model.name!r}, found {spec['joint']!r}")
        ch = owner[0]
        chains.append(_cut(ch, ch.joint_names.index(spec["joint"]), name))
    kp = replace(model, chains=tuple(chains))
    model._cache[key] = kp
    return kp


def movable_keypoints(model: HandModel, layout: KeypointLayout | None = None) -> tuple[str, ...]:
    """Keypoints some joint moves (the fit targets); the others sit where the model's palm puts them."""
    kp = keypoint_model(model, layout)
    return tuple(ch.finger for ch in kp.chains if len(ch.vars))


def keypoints21(model: HandModel, q, layout: KeypointLayout | None = None) -> np.ndarray:
    """Joint angles q (N, n_joints) or (n_joints,) → the 21 keypoints (N, 21, 3) m in the hand frame.

    The root keypoint (wrist) is the hand-frame origin."""
    layout = layout or load_keypoint_layout()
    kp = keypoint_model(model, layout)
    tips = kp.fingertips(q)  # (N, 20, 3): the keypoint chains in layout order without the root
    out = np.zeros((tips.shape[0], layout.n, 3))
    idx = [layout.index(ch.finger) for ch in kp.chains]
    out[:, idx] = tips
    return out
