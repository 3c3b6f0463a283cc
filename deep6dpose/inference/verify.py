"""Pose hypotheses of each detection, refined on the image and verified against it.

For every detected object region a few *hypotheses* are refined with the region refiner
(:mod:`deep6dpose.inference.region`) and the one the image agrees with best is kept:

- starts: the network's pose (regressed, or PnP's), the other of the two where the checkpoint has both, and
  optionally a few depth perturbations (``depth_steps``; off by default: validation renders gained nothing);
- classes: the other classes the network saw in the same box above a low score; each brings its own pose from
  the class-specific pose head and may replace the detection's label;
- each start is also scored unrefined, so a refinement that makes things worse is not kept.

The verification score of a pose (:func:`verification_scores`) is the mean colour agreement along its contour
(:func:`deep6dpose.inference.region.contour_score`, with histograms from the detection's mask, the same for every
hypothesis) plus ``iou_weight`` times the overlap of its outline with the predicted mask. Hypotheses of other
classes pay ``class_penalty`` per unit of score below the detection's own class, so a weak class only wins where
the image clearly prefers it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from deep6dpose.inference.region import (ColourImage, Histograms, RegionOptions, contour_score, refine_region,
                                         silhouette_iou)
from deep6dpose.inference.viewpoints import ViewpointModel

__all__ = ["Hypothesis", "ClassAlternative", "VerifyOptions", "Verified", "verify_region", "refine_detections"]


@dataclass
class Hypothesis:
    """One candidate of a detection: its object, network score and starting pose.

    Attributes:
        obj_id: BOP id; score: the network's score of that class for the box; R: (3, 3); t: (3,) mm;
        source: where it came from (``"regress"``, ``"pnp"``, ``"regress, depth -8%"``, ``"class"``).
    """

    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    source: str


@dataclass
class ClassAlternative:
    """Another class the network gave a detection's box (below the score threshold), with that class's pose.

    Attributes:
        obj_id, name: the class; score: its network score; R: (3, 3); t: (3,) mm from its pose head.
    """

    obj_id: int
    name: str
    score: float
    R: np.ndarray
    t: np.ndarray


@dataclass
class VerifyOptions:
    """Settings of :func:`verify_region` (chosen on validation renders, docs/refinement.md).

    Attributes:
        depth_steps: relative depth perturbations added as starts (e.g. (-0.08, 0.08)).
        iou_weight: weight of the outline's overlap with the mask in the score.
        class_penalty: score paid per unit of network score a class hypothesis is below the detection's class.
        keep_after_coarse: hypotheses kept after the coarsest scale (the rest are dropped by their score).
        class_score: the lowest network score of another class of the box that becomes a hypothesis (0: none, and
            the network's heads then run at the caller's threshold only, as without refinement);
            class_iou: the box IoU at which another class's box counts as the same box; max_classes: at most this
            many other classes per detection.
        keep_unrefined: the network's own starts also compete unrefined (False: a refined pose always wins, the
            refiner alone).
        region: the refiner's settings.
    """

    depth_steps: Sequence[float] = ()
    iou_weight: float = 0.5
    class_penalty: float = 0.5
    keep_after_coarse: int = 3
    class_score: float = 0.1
    class_iou: float = 0.7
    max_classes: int = 2
    keep_unrefined: bool = True
    region: RegionOptions = field(default_factory=RegionOptions)

    @property
    def class_hypotheses(self) -> bool:
        """Whether the box's other classes become hypotheses (``class_score`` > 0 and ``max_classes`` > 0); when
        not, the network's heads need not run below the caller's score threshold."""
        return self.class_score > 0 and self.max_classes > 0


@dataclass
class Verified:
    """The winner of :func:`verify_region`: its hypothesis, refined pose and score.

    Attributes:
        hypothesis: the winning :class:`Hypothesis`; R: (3, 3), t: (3,) mm its final pose; refined: whether the
        pose is the refined one (False: the start scored better unrefined); score: its verification score;
        scores: every candidate's (source, obj_id, refined, score), for inspection.
    """

    hypothesis: Hypothesis
    R: np.ndarray
    t: np.ndarray
    refined: bool
    score: float
    scores: list[tuple[str, int, bool, float]]


def expand_starts(hyps: Sequence[Hypothesis], vms: Mapping[int, ViewpointModel], o: VerifyOptions) -> list[Hypothesis]:
    """The hypotheses plus their depth perturbations, for the first hypothesis of each class."""
    out = list(hyps)
    seen = set()
    for h in hyps:
        if h.obj_id in seen:
            continue
        seen.add(h.obj_id)
        for d in o.depth_steps:
            out.append(Hypothesis(h.obj_id, h.score, h.R, h.t * (1.0 + d), f"{h.source}, depth {100 * d:+.0f}%"))
    return out


def verification_scores(img: ColourImage, K: np.ndarray, vm: ViewpointModel, R: np.ndarray, t: np.ndarray,
                        hist: Histograms, mask: np.ndarray, box: np.ndarray, blocked: np.ndarray | None,
                        o: VerifyOptions) -> np.ndarray:
    """(B,) verification scores of B poses R (B, 3, 3), t (B, 3) of one object against the image and the mask."""
    c, used = contour_score(img, K, vm, R, t, Histograms(np.repeat(hist.fg[:1], len(R), 0),
                                                          np.repeat(hist.bg[:1], len(R), 0)),
                            blocked, scale=2, options=o.region)
    iou = silhouette_iou(vm, R, t, K, mask, box, blocked)
    # a pose whose contour is mostly unusable (off the image, hidden) says little: its colour term shrinks to chance
    c = 0.5 + (c - 0.5) * np.minimum(1.0, used / 0.5)
    return c + o.iou_weight * iou


def verify_region(img: ColourImage, K: np.ndarray, hyps: Sequence[Hypothesis], vms: Mapping[int, ViewpointModel],
                  mask: np.ndarray, box: np.ndarray, blocked: np.ndarray | None = None,
                  options: VerifyOptions | None = None) -> Verified | None:
    """Refine and verify one detection's hypotheses; the best by verification score wins.

    Args:
        img: the quantised image; K: (3, 3); hyps: the detection's hypotheses (its own class first, its own pose
            first); vms: obj_id -> viewpoint model (hypotheses of objects without one are skipped); mask: (H, W)
            the detection's predicted mask; box: (4,) x1, y1, x2, y2; blocked: other detections' masks.
    Returns:
        the :class:`Verified` winner, or None when no hypothesis has a viewpoint model.
    """
    o = options or VerifyOptions()
    hyps = [h for h in hyps if h.obj_id in vms]
    if not hyps:
        return None
    own_score = hyps[0].score
    starts = expand_starts(hyps, vms, o)
    hist0 = Histograms.from_mask(img, mask, box, 1, erode=o.region.hist_erode, margin=o.region.hist_margin)
    cands: list[tuple[Hypothesis, np.ndarray, np.ndarray, bool, float]] = []
    by_obj: dict[int, list[int]] = {}
    for i, h in enumerate(starts):
        by_obj.setdefault(h.obj_id, []).append(i)
    coarse = RegionOptions(**{**o.region.__dict__, "scales": tuple(o.region.scales[:1])})
    fine = RegionOptions(**{**o.region.__dict__, "scales": tuple(o.region.scales[1:])})
    for oid, idx in by_obj.items():
        vm = vms[oid]
        R0 = np.stack([np.asarray(starts[i].R, np.float64) for i in idx])
        t0 = np.stack([np.asarray(starts[i].t, np.float64) for i in idx])
        penalty = np.array([o.class_penalty * max(0.0, own_score - starts[i].score) for i in idx])
        s0 = verification_scores(img, K, vm, R0, t0, hist0, mask, box, blocked, o) - penalty
        for k, i in enumerate(idx):
            if o.keep_unrefined and i < len(hyps):  # the network's own poses, unrefined
                cands.append((starts[i], R0[k], t0[k], False, float(s0[k])))
        hist = Histograms(np.repeat(hist0.fg, len(idx), 0), np.repeat(hist0.bg, len(idx), 0))
        R1, t1, hist = refine_region(img, K, vm, R0, t0, hist, blocked, mask, coarse)
        if fine.scales:
            s1 = verification_scores(img, K, vm, R1, t1, hist0, mask, box, blocked, o) - penalty
            keep = np.argsort(-s1, kind="stable")[: max(1, o.keep_after_coarse)]
            R2, t2, _ = refine_region(img, K, vm, R1[keep], t1[keep], hist.take(keep), blocked, mask, fine)
            idx_k = [idx[j] for j in keep]
            pen_k = penalty[keep]
        else:
            R2, t2, idx_k, pen_k = R1, t1, idx, penalty
        s2 = verification_scores(img, K, vm, R2, t2, hist0, mask, box, blocked, o) - pen_k
        for k, i in enumerate(idx_k):
            cands.append((starts[i], R2[k], t2[k], True, float(s2[k])))
    best = max(range(len(cands)), key=lambda j: (cands[j][4], -j))
    h, R, t, refined, score = cands[best]
    return Verified(h, R, t, refined, score, [(c[0].source, c[0].obj_id, c[3], c[4]) for c in cands])


def refine_detections(rgb: np.ndarray, K: np.ndarray, dets: list, alternatives: Sequence[Sequence] | None,
                      classes: Sequence[Sequence[ClassAlternative]] | None, vms: Mapping[int, ViewpointModel],
                      options: VerifyOptions | None = None) -> None:
    """Refine and verify the detections of one image in place (the Predictor's ``refine=True``).

    Each detection with a viewpoint model gets its hypotheses (its pose, its other poses in ``alternatives``,
    the other classes of its box in ``classes``) refined and verified (:func:`verify_region`); the winner's pose,
    class (obj_id, name; the score becomes that class's network score) and ``hypothesis`` / ``verification`` /
    ``refined`` are written into it. Detections of objects without a model keep the network's pose (their
    ``hypothesis`` stays None). The other detections' masks mark where a contour may be hidden.

    Args:
        rgb: (H, W, 3) uint8 the image at the resolution of the masks; K: (3, 3) its intrinsics.
        dets: :class:`deep6dpose.structures.Detection` list; alternatives: per detection a list of (R, t) other
            starts (the regressed pose where PnP won), or None; classes: per detection its
            :class:`ClassAlternative` list, or None; vms: obj_id -> viewpoint model.
    """
    o = options or VerifyOptions()
    if not dets:
        return
    img = ColourImage(rgb, o.region.bins)
    count = np.zeros(dets[0].mask.shape, np.int16)
    for d in dets:
        count += d.mask
    for j, d in enumerate(dets):
        if not d.mask.any():
            continue
        hyps = [Hypothesis(d.obj_id, d.score, d.R, d.t, d.pose_source)]
        for R, t in (alternatives[j] if alternatives else ()):
            hyps.append(Hypothesis(d.obj_id, d.score, R, t, "regress" if d.pose_source == "pnp" else "pnp"))
        names = {d.obj_id: d.name}
        for c in (classes[j] if classes else ()):
            hyps.append(Hypothesis(c.obj_id, c.score, c.R, c.t, "class"))
            names[c.obj_id] = c.name
        if d.obj_id not in vms:
            continue  # its own class has no model: the network's pose stays, and so does its class
        blocked = (count - d.mask) > 0
        blocked &= ~d.mask
        v = verify_region(img, K, hyps, vms, d.mask, d.box, blocked, o)
        if v is None:
            continue
        h = v.hypothesis
        d.R, d.t, d.refined = np.asarray(v.R, np.float64), np.asarray(v.t, np.float64), bool(v.refined)
        d.hypothesis, d.verification = h.source, float(v.score)
        if h.obj_id != d.obj_id:
            d.obj_id, d.name, d.score = h.obj_id, names[h.obj_id], float(h.score)
