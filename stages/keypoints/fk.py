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


FLOATING_JOINTS = ("palm_tx", "palm_ty", "palm_tz", "palm_rz", "palm_ry", "palm_rx")
FLOATING_LIMITS = (0.05, 0.05, 0.05, 0.6, 0.6, 0.6)  # m, m, m, rad, rad, rad: a correction of the hand frame, not a pose


def floating_keypoint_model(model: HandModel, layout: KeypointLayout | None = None) -> HandModel:
    """The keypoint model (every keypoint, the root too) on a floating palm: six extra independent joints
    ``palm_tx … palm_rx`` (translations, then z-y-x rotations) move the whole hand in its frame, so one IK
    fits the hand frame and the joint angles together (the model's own joints keep their indices)."""
    from ..handmodel import Step, rot

    layout = layout or load_keypoint_layout()
    key = f"floating_keypoint_model:{layout.name}"
    if key in model._cache:
        return model._cache[key]
    kp = keypoint_model(model, layout)
    n, nb = model.n_joints, len(FLOATING_JOINTS)

    def M(T):
        return Step("M", T, scalable=False)
    # translations along x, y, z and rotations about z, y, x, each as a joint along / about a local z axis
    base = [M(rot("y", np.pi / 2)), Step("P", joint=0), M(rot("y", -np.pi / 2)),
            M(rot("x", -np.pi / 2)), Step("P", joint=1), M(rot("x", np.pi / 2)),
            Step("P", joint=2), Step("R", joint=3),
            M(rot("x", -np.pi / 2)), Step("R", joint=4), M(rot("x", np.pi / 2)),
            M(rot("y", np.pi / 2)), Step("R", joint=5), M(rot("y", -np.pi / 2))]
    Cb = np.zeros((nb, n + nb))
    Cb[:, n:] = np.eye(nb)

    def lift(ch: Chain, name: str) -> Chain:
        steps = [Step(s.kind, s.M, s.joint + nb if s.kind in ("R", "P") else s.joint, s.scalable) for s in ch.steps]
        C = np.vstack([Cb, np.hstack([ch.C, np.zeros((len(ch.C), nb))])])
        return replace(ch, finger=name, steps=tuple(base + steps), joint_names=FLOATING_JOINTS + ch.joint_names,
                       C=C, c0=np.r_[np.zeros(nb), ch.c0], tip_link=name)
    root = layout.names[[i for i, p in enumerate(layout.parents) if p < 0][0]]
    empty = Chain(root, (M(np.eye(4)),), (), np.zeros((0, n)), np.zeros(0), root)
    chains = [lift(empty, root)] + [lift(ch, ch.finger) for ch in kp.chains]
    chains.sort(key=lambda c: layout.index(c.finger))
    lim = np.array(FLOATING_LIMITS)
    fl = replace(model, joint_names=model.joint_names + FLOATING_JOINTS, lower=np.r_[model.lower, -lim],
                 upper=np.r_[model.upper, lim], chains=tuple(chains),
                 joint_types=(model.joint_types or ("revolute",) * n) + ("prismatic",) * 3 + ("revolute",) * 3)
    model._cache[key] = fl
    return fl
