"""Procedural shape categories: ``make(category, seed) -> Shape``.

Each shape is a union of exact primitives (``primitives.Parts``) built from a seeded
``numpy`` generator, so the SDF used for sampling is exact and its sign never fails. Design
units are metres-like; ``Shape.field`` is already in the canonical frame (docs/conventions.md): y up,
front towards +z (a chair's backrest and a car's boot at -z, a plane's nose at +z), bbox
centre at the origin, max distance from it 1 / 1.03.

Every part is at least ~0.03 thick in canonical units so a 64-128^3 grid and a small decoder
can represent it. ``Shape.description`` records the variant choices (the keys listed in
``VARIANTS``) and the main proportions.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

import dist_core as dc
from dist_core.field import Field

from .primitives import Parts, rotation

# Variant keys and the values each generator can choose (tests check they are all reached).
VARIANTS: dict[str, dict[str, tuple]] = {
    "chair": {"arms": ("none", "open", "panel"), "back": ("solid", "slatted", "rails"),
              "legs": ("straight", "turned", "tapered")},
    "table": {"top": ("rect", "round"), "base": ("legs", "pedestal"),
              "support": ("straight", "turned", "tapered", "disc", "cross", "splayed", "bent")},  # legs or foot
    "sofa": {"seats": (1, 2, 3), "arms": ("box", "rolled", "thin", "none"),
             "cushions": ("none", "seat", "seat_back")},
    "plane": {"wings": ("straight", "swept"), "engines": (0, 2, 4), "tail": ("conventional", "t_tail")},
    "car": {"body": ("sedan", "hatchback", "suv")},
}
CATEGORIES = tuple(VARIANTS)


@dataclass
class Shape:
    """A procedural shape. ``field``: canonical-frame SDF, points [P, 3] -> [P]."""

    category: str
    seed: int
    field: Field
    description: dict
    normalisation: dict = field(default_factory=dict)  # design -> canonical: centre, scale

    @property
    def name(self) -> str:
        return f"{self.category}-{self.seed:05d}"

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Exact signed distance at canonical points [P, 3] -> [P] (float32)."""
        with torch.no_grad():
            out = [self.field(torch.from_numpy(np.ascontiguousarray(c, dtype=np.float32)))
                   for c in np.array_split(points, max(1, len(points) // 65536))]
        return torch.cat(out).numpy()

    def mesh(self, resolution: int = 128) -> tuple[np.ndarray, np.ndarray]:
        """Marching cubes of ``field`` over [-1, 1]^3: (verts [V, 3] canonical, faces [F, 3])."""
        return dc.marching_cubes(self.field, resolution=resolution)

    def surface_points(self, n: int, seed: int = 0, resolution: int = 128) -> np.ndarray:
        """``n`` area-weighted points [n, 3] on the marching-cubes surface."""
        return dc.sample_surface(*self.mesh(resolution), n, seed=seed)


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _pick(rng: np.random.Generator, options: tuple, p=None):
    return options[int(rng.choice(len(options), p=p))]


def _leg(P: Parts, style: str, x: float, z: float, y0: float, y1: float, r: float) -> None:
    """A vertical leg from y0 (floor) to y1 of half-thickness ``r`` in one of the styles."""
    h = (y1 - y0) / 2
    mid = (y0 + y1) / 2
    if style == "straight":
        P.box((r, h, r), (x, mid, z))
    elif style == "tapered":
        P.cone(0.7 * r, 1.15 * r, h, (x, mid, z))
    else:  # turned: a spindle with two beads and a foot
        P.cylinder(r, h, (x, mid, z))
        for f in (0.3, 0.72):
            P.cylinder(1.55 * r, 0.35 * r + 0.012, (x, y0 + f * (y1 - y0), z), rounding=0.01)
        P.round_cone((x, y0 + 0.7 * r, z), (x, y0 + 0.15 * (y1 - y0), z), 1.3 * r, 0.95 * r)


def chair(rng: np.random.Generator) -> tuple[Parts, dict]:
    arms = _pick(rng, VARIANTS["chair"]["arms"], p=[0.5, 0.3, 0.2])
    back = _pick(rng, VARIANTS["chair"]["back"])
    legs = _pick(rng, VARIANTS["chair"]["legs"])
    hw, hd = _u(rng, 0.2, 0.29), _u(rng, 0.2, 0.27)
    st, seat_y = _u(rng, 0.04, 0.08), _u(rng, 0.4, 0.5)  # seat thickness, seat top height
    r = _u(rng, 0.02, 0.03)  # leg half-thickness
    bh, bt = _u(rng, 0.35, 0.6), _u(rng, 0.035, 0.06)  # back height above the seat, thickness
    tilt = _u(rng, 0.0, 14.0)
    inset = _u(rng, 0.0, 0.03)
    P = Parts()
    P.box((hw, st / 2, hd), (0, seat_y - st / 2, 0), rounding=min(0.012, st / 3))
    lx, lz = hw - r - inset, hd - r - inset
    for x in (-lx, lx):
        for z in (-lz, lz):
            _leg(P, legs, x, z, 0.0, seat_y - st / 2 + 0.01, r)
    stretchers = bool(rng.random() < 0.4)
    if stretchers:
        y = _u(rng, 0.1, 0.2)
        for x in (-lx, lx):
            P.box((0.016, 0.016, lz), (x, y, 0))
        P.box((lx, 0.016, 0.016), (0, y + 0.03, 0))
    # The backrest pivots about its bottom edge at the seat's rear; tilt leans it backwards.
    P.frame = (rotation("x", -tilt), np.array([0.0, seat_y - st / 2, -hd + bt / 2]))
    top = st / 2 + bh
    if back == "solid":
        P.box((hw, (top) / 2, bt / 2), (0, top / 2, 0), rounding=min(0.015, bt / 3))
    else:
        pr = max(r, 0.02)
        for x in (-(hw - pr), hw - pr):
            P.box((pr, top / 2, bt / 2), (x, top / 2, 0))
        rail = _u(rng, 0.03, 0.06)
        P.box((hw, rail, bt / 2), (0, top - rail, 0), rounding=0.01)
        if back == "slatted":
            n = int(rng.integers(2, 6))
            xs = np.linspace(-(hw - pr), hw - pr, n + 2)[1:-1]
            for x in xs:
                P.box((_u(rng, 0.018, 0.03), (top - rail) / 2, bt / 2 * 0.8), (x, (top - rail) / 2, 0))
        else:
            n = int(rng.integers(1, 4))
            for y in np.linspace(st, top - 2 * rail, n + 1)[1:]:
                P.box((hw - pr, 0.022, bt / 2 * 0.8), (0, y, 0))
    P.frame = (np.eye(3), np.zeros(3))
    ah = _u(rng, 0.18, 0.26)
    if arms == "open":
        aw = 0.025
        zb = -hd + bt
        for x in (-(hw - aw), hw - aw):
            P.box((aw, 0.02, (hd - zb) / 2 + 0.02), (x, seat_y + ah, (hd + zb) / 2), rounding=0.01)
            P.box((aw * 0.9, ah / 2, aw * 0.9), (x, seat_y + ah / 2 - 0.01, hd - 0.04))
    elif arms == "panel":
        pw = _u(rng, 0.02, 0.04)
        for x in (-(hw + pw), hw + pw):
            P.box((pw, (seat_y + ah) / 2, hd), (x, (seat_y + ah) / 2, 0), rounding=0.015)
    return P, {"arms": arms, "back": back, "legs": legs, "stretchers": stretchers,
               "seat_height": seat_y, "back_height": bh, "tilt_deg": tilt}


def table(rng: np.random.Generator) -> tuple[Parts, dict]:
    top = _pick(rng, VARIANTS["table"]["top"])
    base = _pick(rng, VARIANTS["table"]["base"], p=[0.65, 0.35])
    H = _u(rng, 0.45, 0.95)  # to bar height: half the real tables are as tall as wide
    tt = _u(rng, 0.035, 0.06)
    P = Parts()
    if top == "rect":
        hx, hz = _u(rng, 0.35, 0.9), _u(rng, 0.3, 0.5)
        P.box((hx, tt / 2, hz), (0, H - tt / 2, 0), rounding=0.012)
        reach = (hx, hz)
    else:
        R = _u(rng, 0.3, 0.6)
        P.cylinder(R, tt / 2, (0, H - tt / 2, 0), rounding=0.012)
        reach = (R, R)
    r = _u(rng, 0.022, 0.04)
    apron = shelf = False
    leg_style = None
    if base == "legs":
        leg_style = _pick(rng, ("straight", "turned", "tapered"))
        if top == "rect":
            inset = _u(rng, 0.02, 0.08)
            lx, lz = reach[0] - r - inset, reach[1] - r - inset
            spots = [(x, z) for x in (-lx, lx) for z in (-lz, lz)]
        else:
            n = int(rng.integers(3, 5))
            rr = reach[0] * _u(rng, 0.6, 0.8)
            spots = [(rr * math.cos(2 * math.pi * k / n + math.pi / 4),
                      rr * math.sin(2 * math.pi * k / n + math.pi / 4)) for k in range(n)]
        for x, z in spots:
            _leg(P, leg_style, x, z, 0.0, H - tt + 0.01, r)
        if top == "rect":
            apron = bool(rng.random() < 0.5)
            if apron:
                ah = _u(rng, 0.05, 0.1)
                y = H - tt - ah / 2 + 0.005
                P.box((lx, ah / 2, 0.016), (0, y, lz))
                P.box((lx, ah / 2, 0.016), (0, y, -lz))
                P.box((0.016, ah / 2, lz), (lx, y, 0))
                P.box((0.016, ah / 2, lz), (-lx, y, 0))
            shelf = bool(rng.random() < 0.3)
            if shelf:
                P.box((lx, 0.017, lz), (0, _u(rng, 0.12, 0.3) * H, 0))
    else:
        cr = _u(rng, 0.04, 0.09)
        P.cylinder(cr, (H - tt) / 2 + 0.01, (0, (H - tt) / 2, 0))
        foot = _pick(rng, ("disc", "cross", "splayed"), p=[0.25, 0.25, 0.5])  # most real pedestals stand on feet
        span = min(reach) * _u(rng, 0.55, 0.8)
        if foot == "disc":
            P.cylinder(span, 0.022, (0, 0.022, 0), rounding=0.01)
        elif foot == "cross":
            for ang in (45.0, 135.0):
                P.box((span, 0.025, 0.03), (0, 0.025, 0), R=rotation("y", ang), rounding=0.01)
        else:  # three or four feet sloping from low on the column to the floor (tripod tables)
            n, y0 = int(rng.integers(3, 5)), _u(rng, 0.12, 0.3) * (H - tt)
            # Real tripods bend their feet: a knee above the straight slope bows them out
            # ("spider" feet), one below it drops steeply and then runs along the floor.
            # Drawn last: tables on legs keep their shapes (pedestals changed with the foot mix).
            bent = bool(rng.random() < 0.6)
            kx, ky = _u(rng, 0.35, 0.6), _u(rng, 0.15, 0.85)
            for k in range(n):
                a = 2 * math.pi * k / n + math.pi / 2
                c, s_ = math.cos(a), math.sin(a)
                tip = (span * c, 0.02, span * s_)
                if bent:
                    knee = (kx * span * c, ky * y0 + 0.02, kx * span * s_)
                    rk = 0.02 + 0.5 * (0.7 * cr - 0.02)
                    P.round_cone((0, y0, 0), knee, 0.7 * cr, rk)
                    P.round_cone(knee, tip, rk, 0.02)
                else:
                    P.round_cone((0, y0, 0), tip, 0.7 * cr, 0.02)
            foot = "bent" if bent else foot
        leg_style = foot
    return P, {"top": top, "base": base, "support": leg_style, "apron": apron, "shelf": shelf,
               "height": H}


def sofa(rng: np.random.Generator) -> tuple[Parts, dict]:
    seats = _pick(rng, VARIANTS["sofa"]["seats"])
    arms = _pick(rng, VARIANTS["sofa"]["arms"], p=[0.35, 0.3, 0.2, 0.15])
    cushions = _pick(rng, VARIANTS["sofa"]["cushions"])
    sw = _u(rng, 0.5, 0.65)  # width per seat
    D = _u(rng, 0.75, 0.95)
    seat_y = _u(rng, 0.38, 0.46)
    bh, bt = _u(rng, 0.3, 0.45), _u(rng, 0.12, 0.2)
    aw = {"box": _u(rng, 0.1, 0.18), "rolled": _u(rng, 0.1, 0.16), "thin": 0.04, "none": 0.0}[arms]
    ah = seat_y + _u(rng, 0.12, 0.24)
    legs = bool(rng.random() < 0.6)
    leg_h = _u(rng, 0.05, 0.12) if legs else 0.0
    ct = _u(rng, 0.08, 0.13) if cushions != "none" else 0.0
    hw = seats * sw / 2
    P = Parts()
    base_top = seat_y - ct
    P.box((hw, (base_top - leg_h) / 2, D / 2),
          (0, (base_top + leg_h) / 2, 0), rounding=0.03)
    P.box((hw, (seat_y + bh - leg_h) / 2, bt / 2), (0, (seat_y + bh + leg_h) / 2, -D / 2 + bt / 2),
          rounding=0.04)
    if cushions != "none":
        for k in range(seats):
            x = -hw + sw * (k + 0.5)
            P.box((sw / 2, ct / 2 + 0.01, (D - bt) / 2), (x, seat_y - ct / 2, bt / 2), rounding=0.04)
            if cushions == "seat_back":
                P.box((sw / 2, bh * 0.4, 0.07), (x, seat_y + bh * 0.42, -D / 2 + bt + 0.05),
                      R=rotation("x", -8.0), rounding=0.05)
    for s in (-1, 1):
        x = s * (hw + aw / 2)
        if arms in ("box", "thin"):
            P.box((aw / 2 + 0.005, (ah - leg_h) / 2, D / 2), (x, (ah + leg_h) / 2, 0),
                  rounding=min(0.03, aw / 2.5))
        elif arms == "rolled":
            P.box((aw / 2, (ah - leg_h) / 2 - aw / 4, D / 2), (x, (ah + leg_h) / 2 - aw / 4, 0), rounding=0.03)
            P.cylinder(aw * 0.65, D / 2, (s * (hw + aw * 0.55), ah - aw * 0.5, 0), R=rotation("x", 90.0),
                       rounding=0.03)
    if legs:
        lx = hw + aw - 0.05
        for x in (-lx, lx):
            for z in (-(D / 2 - 0.05), D / 2 - 0.05):
                P.cone(0.022, 0.03, leg_h / 2 + 0.01, (x, leg_h / 2 + 0.01, z))
    return P, {"seats": seats, "arms": arms, "cushions": cushions, "legs": legs,
               "depth": D, "seat_width": sw}


def plane(rng: np.random.Generator) -> tuple[Parts, dict]:
    wings = _pick(rng, VARIANTS["plane"]["wings"])
    engines = _pick(rng, VARIANTS["plane"]["engines"], p=[0.3, 0.45, 0.25])
    tail = _pick(rng, VARIANTS["plane"]["tail"], p=[0.65, 0.35])
    L, R = _u(rng, 1.6, 2.2), _u(rng, 0.07, 0.12)
    P = Parts()
    nose, tail_z = L / 2, -L / 2
    P.round_cone((0, 0, nose - 0.25 * L), (0, -R * 0.2, nose - R * 0.4), R, R * 0.45)
    P.round_cone((0, 0, tail_z + 0.3 * L), (0, 0, nose - 0.25 * L), R, R)
    tail_y = R * _u(rng, 0.3, 0.6)
    P.round_cone((0, 0, tail_z + 0.3 * L), (0, tail_y, tail_z + R * 0.4), R, R * 0.4)
    span = _u(rng, 0.75, 1.1) * L / 2
    chord = _u(rng, 0.14, 0.22) * L
    wt = _u(rng, 0.04, 0.05)
    sweep = 0.0 if wings == "straight" else _u(rng, 20.0, 38.0)
    dihedral = _u(rng, 0.0, 7.0)
    wy = _pick(rng, (-0.55, 0.0, 0.6)) * R
    wz = _u(rng, -0.05, 0.08) * L
    taper = _u(rng, 0.45, 0.8) if wings == "swept" else _u(rng, 0.75, 1.0)

    def wing(root_x: float, half_span: float, root_chord: float, y: float, z: float, thick: float,
             sweep_deg: float, dihedral_deg: float, side: int, axis: str = "x") -> None:
        """A tapered, swept half-wing from x = root_x outwards (or up, for a fin)."""
        n = 3  # taper by stepping the chord down in overlapping sections
        for k in range(n):
            c = root_chord * (1 - (1 - taper) * (k + 0.5) / n)
            a0, a1 = half_span * k / n, half_span * (k + 1) / n + 0.01
            mid = (a0 + a1) / 2
            if axis == "x":
                Rw = rotation("z", side * dihedral_deg) @ rotation("y", side * sweep_deg)
                local = np.array([side * (root_x + mid), 0.0, 0.0])
                half = ((a1 - a0) / 2 + 0.0, thick / 2, c / 2)
            else:  # vertical fin: span along y, sweep leans it back
                Rw = rotation("x", -sweep_deg)
                local = np.array([0.0, root_x + mid, 0.0])
                half = (thick / 2, (a1 - a0) / 2, c / 2)
            centre = Rw @ local + np.array([0.0, y, z])
            P.box(half, centre, R=Rw, rounding=min(0.012, thick / 2.5))

    for side in (-1, 1):
        wing(0.0, span, chord, wy, wz, wt, sweep, dihedral, side)
    if engines:
        er, el = _u(rng, 0.045, 0.07), _u(rng, 0.22, 0.32)
        spots = [0.38] if engines == 2 else [0.3, 0.62]
        for f in spots:
            for side in (-1, 1):
                x = side * f * span
                zl = wz - f * span * math.tan(math.radians(sweep))  # wing mid-chord at x
                y = wy - er * 0.8 - wt / 2 + f * span * math.tan(math.radians(dihedral))
                P.round_cone((x, y, zl - el / 2 + chord * 0.3), (x, y, zl + el / 2 + chord * 0.3),
                             er * 0.8, er)
    fin_h = _u(rng, 0.14, 0.22) * L
    fin_c = _u(rng, 0.1, 0.15) * L
    fin_sweep = _u(rng, 20.0, 40.0)
    fz = tail_z + fin_c * 0.6
    wing(R * 0.3, fin_h, fin_c, tail_y, fz, 0.045, fin_sweep, 0.0, 1, axis="y")
    st_span = _u(rng, 0.2, 0.32) * L
    st_c = _u(rng, 0.08, 0.12) * L
    if tail == "conventional":
        sy, sz = tail_y, fz
    else:
        top = R * 0.3 + fin_h
        sy = tail_y + top * math.cos(math.radians(fin_sweep)) - 0.02
        sz = fz - top * math.sin(math.radians(fin_sweep))
    for side in (-1, 1):
        wing(0.0, st_span, st_c, sy, sz, 0.045, sweep * 0.8 + 5.0, 0.0, side)
    return P, {"wings": wings, "engines": engines, "tail": tail, "sweep_deg": sweep,
               "span": span, "length": L}


def car(rng: np.random.Generator) -> tuple[Parts, dict]:
    body = _pick(rng, VARIANTS["car"]["body"])
    L, W = _u(rng, 1.8, 2.2), _u(rng, 0.8, 0.95)
    suv = body == "suv"
    rw = _u(rng, 0.18, 0.23) if suv else _u(rng, 0.14, 0.18)
    clear = _u(rng, 0.14, 0.2) if suv else _u(rng, 0.08, 0.12)
    hb = _u(rng, 0.38, 0.46) if suv else _u(rng, 0.26, 0.34)
    hc = _u(rng, 0.28, 0.36) if suv else _u(rng, 0.22, 0.28)
    P = Parts()
    P.box((W / 2, hb / 2, L / 2), (0, clear + hb / 2, 0), rounding=0.06)
    lc = {"sedan": _u(rng, 0.42, 0.52), "hatchback": _u(rng, 0.52, 0.62), "suv": _u(rng, 0.62, 0.74)}[body] * L
    # Sedans sit the cabin mid-car with a boot behind; hatchbacks and SUVs end it near the rear.
    zc = _u(rng, -0.08, 0.0) * L if body == "sedan" else -L / 2 + lc / 2 + _u(rng, 0.02, 0.06)
    top_y = clear + hb + hc
    P.box((W / 2 * _u(rng, 0.82, 0.92), hc / 2 + 0.03, lc / 2), (0, top_y - hc / 2 - 0.03, zc),
          rounding=_u(rng, 0.05, 0.09))
    wz = L / 2 - _u(rng, 0.28, 0.38)
    ww = _u(rng, 0.09, 0.13)
    for x in (-(W / 2 - ww / 2 + 0.01), W / 2 - ww / 2 + 0.01):
        for z in (wz, -(wz - _u(rng, -0.03, 0.03))):
            P.cylinder(rw, ww / 2, (x, rw, z), R=rotation("z", 90.0), rounding=0.025)
    spoiler = rack = False
    if body == "sedan" and rng.random() < 0.3:
        spoiler = True
        P.box((W / 2 * 0.8, 0.018, 0.07), (0, clear + hb + 0.07, -L / 2 + 0.09), rounding=0.008)
        for x in (-W * 0.3, W * 0.3):
            P.box((0.02, 0.045, 0.02), (x, clear + hb + 0.03, -L / 2 + 0.09))
    if suv and rng.random() < 0.5:
        rack = True
        for x in (-W * 0.33, W * 0.33):
            P.box((0.02, 0.02, lc * 0.4), (x, top_y + 0.01, zc))
    return P, {"body": body, "spoiler": spoiler, "roof_rack": rack, "length": L, "wheel_radius": rw}


GENERATORS: dict[str, Callable[[np.random.Generator], tuple[Parts, dict]]] = {
    "chair": chair, "table": table, "sofa": sofa, "plane": plane, "car": car,
}


def make(category: str, seed: int) -> Shape:
    """The procedural shape ``seed`` of ``category`` (deterministic per pair)."""
    if category not in GENERATORS:
        raise KeyError(f"unknown procedural category {category!r}; known: {', '.join(CATEGORIES)}")
    # Mixing in the category keeps chair 3 and table 3 from sharing their random stream.
    rng = np.random.default_rng([int(seed), CATEGORIES.index(category)])
    parts, desc = GENERATORS[category](rng)
    f, centre, scale = parts.normalised()
    return Shape(category, int(seed), f, desc,
                 {"centre": [float(c) for c in centre], "scale": float(scale)})
