"""Boundaries that fold over: find them, and narrow the widths (never widen them) to the
nearest valid corridor, or refuse with the reason (``strict``, or a defect that is not local).

The repair, in order: 1. no boundary point beyond the local medial axis of its side (the
inscribed disc); 2. every boundary segment advances along its centerline segment; 3. no
small loops left. What changed is recorded in ``Track.repairs`` and said in a TrackWarning.
"""
from __future__ import annotations

import numpy as np

from jaxrace.path import segment_lengths
from jaxrace.track_crossings import boundary_crossings, boundary_folds
from jaxrace.track_rules import REPAIR_MAX_FRACTION, REPAIR_STRETCH, TrackError, _warn


def _boundary_problems(xy, normal, s, length, w_right, w_left):
    """Where the boundary polylines fold over or cross.

    Returns (local, overlap): local = [(side, i, j)]: segment i of that boundary runs
    against the centerline (j = i) or crosses segment j of the same boundary a short
    way along the lap (a small loop: the boundary folds); overlap = [(i, j)] crossings
    of segments far apart along the lap or of the two boundaries (indices as in
    ``boundary_crossings``).
    """
    left = xy + w_left[:, None] * normal
    right = xy - w_right[:, None] * normal
    n = len(xy)
    wmax = max(float(w_left.max()), float(w_right.max()))
    local, overlap = [], []
    for i, j in boundary_crossings(left, right):
        si, sj = s[i % n], s[j % n]
        gap = min(abs(si - sj), length - abs(si - sj))
        if (i < n) == (j < n) and gap <= 4.0 * wmax:   # a small loop: the boundary folds
            local.append(("left" if i < n else "right", int(i % n), int(j % n)))
        else:
            overlap.append((int(i), int(j)))
    for side, b in (("left", left), ("right", right)):
        local += [(side, int(k), int(k)) for k in boundary_folds(xy, b)]
    return local, overlap


def _fold_message(src, local, s, kappa, w_right, w_left) -> str:
    """Today's refusal: 'the <side> boundary folds over: <where and why>'."""
    side, k, _ = local[0]
    w, sign = (w_left, 1.0) if side == "left" else (w_right, -1.0)
    over = np.flatnonzero(w * np.maximum(sign * kappa, 0.0) >= 1.0)
    if over.size:
        m = over[np.argmax((w * np.abs(kappa))[over])]
        detail = (f"at s = {s[m]:.2f} m the {side} width {w[m]:.3f} m exceeds the radius of "
                  f"curvature {1.0 / abs(kappa[m]):.3f} m")
    else:
        detail = f"near s = {s[k]:.2f} m the widths change too fast along a turn"
    return f"{src}: the {side} boundary folds over: {detail}"


def _overlap_message(src, overlap, s, n) -> str:
    i, j = overlap[0]
    side_i = "left" if i < n else "right"
    side_j = "left" if j < n else "right"
    return (f"{src}: the {side_i} boundary at s = {s[i % n]:.2f} m crosses the {side_j} "
            f"boundary at s = {s[j % n]:.2f} m ({len(overlap)} crossing(s)): the widths make "
            f"two parts of the corridor overlap")


def _narrow_folds(xy: np.ndarray, nu: np.ndarray, w: np.ndarray, stretch: float = REPAIR_STRETCH,
                  max_sweeps: int = 500) -> None:
    """Narrow w (in place, never widen) until every boundary segment of xy + w nu advances
    along its centerline segment: (b[i+1] - b[i]) . (p[i+1] - p[i]) > 0.

    That product is |d|^2 + c w[i+1] - a w[i] (d = p[i+1] - p[i], a = nu[i].d,
    c = nu[i+1].d), linear in the two widths; a violated segment is projected (least
    change, only the widths whose narrowing helps) onto stretch x |d|^2. Sweeps repeat
    until no segment is violated (a change can break a neighbour).
    """
    n = len(xy)
    d = np.roll(xy, -1, axis=0) - xy
    dd = np.einsum("ij,ij->i", d, d)
    a = np.einsum("ij,ij->i", nu, d)
    c = np.einsum("ij,ij->i", np.roll(nu, -1, axis=0), d)
    floor = 1e-6 * float(np.median(w))
    for _ in range(max_sweeps):
        g = dd + c * np.roll(w, -1) - a * w
        bad = np.flatnonzero(g <= 1e-12 * dd)
        if not bad.size:
            return
        for i in bad:
            j = (i + 1) % n
            gi = dd[i] + c[i] * w[j] - a[i] * w[i]
            if gi > 1e-12 * dd[i]:
                continue
            ua, uc = max(a[i], 0.0), max(-c[i], 0.0)
            norm2 = ua * ua + uc * uc
            if norm2 == 0.0:
                continue
            step = (stretch * dd[i] - gi) / norm2
            w[i] = max(w[i] - step * ua, floor)
            w[j] = max(w[j] - step * uc, floor)


def _inscribed_radius(xy: np.ndarray, nu: np.ndarray, window: int) -> np.ndarray:
    """(N,) radius [m] of the largest disc touching the centerline at xy[k] on the side of the
    unit normals nu (N, 2) that holds none of the points within ``window`` steps along the
    lap: |d|^2 / (2 nu_k . d) minimised over d = xy[j] - xy[k] with nu_k . d > 0. A boundary
    point xy[k] + w nu_k with w below it lies before the local medial axis (no fold); on a
    circle it is the radius, before a corner the distance to the corner's bisector."""
    n = len(xy)
    rho = np.full(n, np.inf)
    idx = np.arange(n)
    for off in range(1, min(window, n // 2) + 1):
        for sgn in (1, -1):
            d = xy[(idx + sgn * off) % n] - xy
            den = 2.0 * np.einsum("ij,ij->i", nu, d)
            dd = np.einsum("ij,ij->i", d, d)
            ok = den > 1e-12 * np.sqrt(dd)
            rho = np.minimum(rho, np.where(ok, dd / np.where(ok, den, 1.0), np.inf))
    return rho


def _point_runs(idx: np.ndarray, s: np.ndarray, n: int, most: int = 6) -> str:
    """'12-17 (s = 1.20-1.70 m), 40 (s = 4.00 m)': runs of consecutive point indices."""
    idx = np.sort(np.asarray(idx, dtype=int))
    runs = []
    start = prev = int(idx[0])
    for i in idx[1:]:
        if i == prev + 1:
            prev = int(i)
            continue
        runs.append((start, prev))
        start = prev = int(i)
    runs.append((start, prev))
    if len(runs) > 1 and runs[0][0] == 0 and runs[-1][1] == n - 1:   # a run across the seam
        runs[0] = (runs[-1][0], runs[0][1])
        runs.pop()
    text = [f"{a}-{b} (s = {s[a]:.2f}-{s[b]:.2f} m)" if a != b else f"{a} (s = {s[a]:.2f} m)"
            for a, b in runs[:most]]
    if len(runs) > most:
        text.append(f"and {len(runs) - most} more run(s)")
    return ", ".join(text)


def _narrowed_widths(xy, normal, s, length, w_right, w_left):
    """Narrowed copies of the widths and the problems left: (w_left, w_right, loops, overlap)
    (``loops`` and ``overlap`` as ``local`` and ``overlap`` of ``_boundary_problems``)."""
    n = len(xy)
    wl, wr = w_left.copy(), w_right.copy()
    # 1. no boundary point beyond the local medial axis of its side (the inscribed disc)
    seg = segment_lengths(xy)
    window = int(np.ceil(4.0 * max(float(wl.max()), float(wr.max())) / max(float(np.median(seg)), 1e-12)))
    for w, nu in ((wl, normal), (wr, -normal)):
        rho = _inscribed_radius(xy, nu, window)
        over = w >= rho
        w[over] = (1.0 - REPAIR_STRETCH) * rho[over]
    # 2. every boundary segment advances along its centerline segment; 3. no small loops
    for _ in range(200):
        _narrow_folds(xy, normal, wl)
        _narrow_folds(xy, -normal, wr)
        loops, overlap = _boundary_problems(xy, normal, s, length, wr, wl)
        if not loops:
            break
        for side, i, j in loops:        # a loop the rules above left: narrow all of it by 5 %
            w = wl if side == "left" else wr
            lo, hi = min(i, j), max(i, j)
            idx = np.arange(lo, hi + 2) if hi - lo <= n // 2 else np.arange(hi, lo + n + 2)
            w[idx % n] *= 0.95
    return wl, wr, loops, overlap


def _repair_record(xy, s, w_right, w_left, dl, dr, changed) -> tuple[dict, str]:
    """What narrowing the widths by (dl, dr) (N,) changed: the ``Track.repairs`` dict and
    the warning's words for it ("at 5 point(s) 12-16 (s = ...): largest change ...")."""
    n = len(xy)
    seg = segment_lengths(xy)
    ds = 0.5 * (seg + np.roll(seg, 1))
    both = np.maximum(dl, dr)
    m = int(np.argmax(both))
    side = "left" if dl[m] >= dr[m] else "right"
    area = float(np.sum((w_left + w_right) * ds))
    removed = float(np.sum((dl + dr) * ds))
    repairs = {"count": int(changed.size), "max_change_m": float(both[m]), "s_m": float(s[m]),
               "side": side, "area_fraction": removed / area, "points": changed.tolist(),
               "left": int(np.count_nonzero(dl > 0)), "right": int(np.count_nonzero(dr > 0))}
    text = (f"at {changed.size} point(s) {_point_runs(changed, s, n)}: largest change "
            f"{both[m]:.3f} m ({side}, at s = {s[m]:.2f} m), {100.0 * removed / area:.2f} % of the corridor "
            f"area removed")
    return repairs, text


def _checked_widths(xy, normal, s, length, kappa, w_right, w_left, src, strict):
    """Check the boundaries; narrow folded widths unless ``strict`` (see ``from_arrays``).

    Returns (w_right, w_left, repairs dict). Raises TrackError if the corridor is invalid
    and cannot (or, strict, may not) be repaired locally.
    """
    n = len(xy)
    local, overlap = _boundary_problems(xy, normal, s, length, w_right, w_left)
    if not local and not overlap:
        return w_right, w_left, {}
    if not local:
        raise TrackError(_overlap_message(src, overlap, s, n))
    fold = _fold_message(src, local, s, kappa, w_right, w_left)
    if strict:
        raise TrackError(fold)
    wl, wr, loops, overlap = _narrowed_widths(xy, normal, s, length, w_right, w_left)
    dl, dr = w_left - wl, w_right - wr
    changed = np.flatnonzero((dl > 0) | (dr > 0))
    if changed.size > REPAIR_MAX_FRACTION * n:
        raise TrackError(f"{fold}; narrowing the widths to a valid corridor would change "
                         f"{changed.size} of {n} points ({100.0 * changed.size / n:.0f} %), more than "
                         f"a local repair ({100 * REPAIR_MAX_FRACTION:.0f} %): the widths look wrong "
                         f"along the lap")
    if loops:
        raise TrackError(f"{fold} (narrowing the widths did not remove the fold)")
    if overlap:
        raise TrackError(_overlap_message(src, overlap, s, n))
    repairs, changes = _repair_record(xy, s, w_right, w_left, dl, dr, changed)
    _warn(f"{fold}; narrowed the widths (never widened) {changes}. "
          f"Pass strict=True to refuse such files instead.")
    return wr, wl, repairs
