"""Physical models of the 14 benchmark parts (after the paper's Fig. 6) and their materials.

Geometry is in millimetres in the part's reference frame: x right, y down (as
the part appears in its reference image at angle 0), origin at the area
centroid of the filled outer contour. Mirror-symmetric parts are symmetric
about the reference frame's vertical axis (x -> -x), so a mirrored
(``flipped``) mirror-symmetric part is the same as the unflipped one at the
same angle.

Materials differ in gray level and texture pattern so an appearance
classifier can tell them apart; textures are drawn in part coordinates, so
they turn with the part.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d

#: texel size of the material tiles (mm)
TEXEL_MM = 0.5
#: half-size of the material tiles (mm); every part fits inside
TILE_HALF_MM = 80.0


@dataclass(frozen=True)
class Material:
    """A surface finish: mean gray level (0..255 under uniform light) and pattern."""

    name: str
    gray: float
    pattern: str  # brushed | grain | stripes | flat | knurl | speckle | mottled
    amplitude: float  # gray levels
    period_mm: float = 8.0


MATERIALS: dict[str, Material] = {m.name: m for m in (
    Material("brushed_steel", 140.0, "brushed", 12.0),
    Material("cast_iron", 92.0, "grain", 16.0),
    Material("striped_steel", 118.0, "stripes", 26.0, period_mm=10.0),
    Material("anodised", 72.0, "flat", 3.0),
    Material("knurled", 108.0, "knurl", 26.0, period_mm=8.0),
    Material("rubber", 52.0, "speckle", 34.0),
    Material("zinc", 158.0, "mottled", 10.0),
)}


@dataclass(frozen=True)
class PartModel:
    """One part: outer contour and holes (Nx2 mm, centroid-centred), material, physical data."""

    name: str
    outer_mm: np.ndarray  # (N, 2) counter-clockwise on screen is not required
    holes_mm: tuple[np.ndarray, ...]
    material: str
    height_mm: float
    symmetry: int  # order of rotational symmetry of the outer contour (k)
    mirror_symmetric: bool  # symmetric about the reference vertical axis
    grip_offset_mm: tuple[float, float] = (0.0, 0.0)  # from the centroid, part frame

    @property
    def radius_mm(self) -> float:
        """Max distance of the outer contour from the centroid (mm)."""
        return float(np.hypot(self.outer_mm[:, 0], self.outer_mm[:, 1]).max())

    @property
    def area_mm2(self) -> float:
        return abs(_polygon_area(self.outer_mm))


# ------------------------------------------------------------------ geometry
def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def polygon_centroid(p: np.ndarray) -> np.ndarray:
    """Area centroid of a simple polygon (shoelace formula)."""
    x, y = p[:, 0], p[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = cross.sum() / 2.0
    return np.array([((x + xn) * cross).sum() / (6 * a), ((y + yn) * cross).sum() / (6 * a)])


def circle(cx: float, cy: float, r: float, n: int = 96) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([cx + r * np.cos(t), cy + r * np.sin(t)], axis=1)


def polar_shape(r_of_theta, n: int = 720) -> np.ndarray:
    """A star-shaped contour from r(theta) (theta in radians, image frame: y down)."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = r_of_theta(t)
    return np.stack([r * np.cos(t), r * np.sin(t)], axis=1)


def rounded(poly: list[tuple[float, float]], radius: float, n_arc: int = 8) -> np.ndarray:
    """A polygon with every corner replaced by a circular fillet of ``radius`` mm."""
    p = np.asarray(poly, float)
    out = []
    n = len(p)
    for i in range(n):
        a, b, c = p[i - 1], p[i], p[(i + 1) % n]
        u, v = a - b, c - b
        lu, lv = np.linalg.norm(u), np.linalg.norm(v)
        u, v = u / lu, v / lv
        half = math.acos(float(np.clip(np.dot(u, v), -1, 1))) / 2
        d = min(radius / math.tan(half), 0.45 * lu, 0.45 * lv)
        r = d * math.tan(half)
        bis = (u + v) / np.linalg.norm(u + v)
        centre = b + bis * (r / math.sin(half))
        p0, p1 = b + u * d, b + v * d
        a0 = math.atan2(*(p0 - centre)[::-1])
        a1 = math.atan2(*(p1 - centre)[::-1])
        da = (a1 - a0 + math.pi) % (2 * math.pi) - math.pi
        for t in np.linspace(0, 1, n_arc):
            ang = a0 + da * t
            out.append(centre + r * np.array([math.cos(ang), math.sin(ang)]))
    return np.asarray(out)


def _bump(t: np.ndarray, centre_deg: float, half_width_deg: float) -> np.ndarray:
    """A smooth 0..1 plateau of angular half width around ``centre_deg`` (radians in, 0..1 out)."""
    d = np.abs((t - np.radians(centre_deg) + np.pi) % (2 * np.pi) - np.pi)
    hw = np.radians(half_width_deg)
    edge = np.radians(6.0)
    return np.clip((hw + edge - d) / edge, 0.0, 1.0)


def _gear(t: np.ndarray, teeth: int, r_root: float, r_tip: float) -> np.ndarray:
    # tooth centred at theta = -90 deg (top of the image): symmetric about the vertical axis
    phase = ((t + np.pi / 2) * teeth / (2 * np.pi)) % 1.0
    d = np.minimum(phase, 1.0 - phase)  # 0 at a tooth centre, 0.5 mid-gap
    w = np.clip((0.30 - d) / 0.08, 0.0, 1.0)
    return r_root + (r_tip - r_root) * w


def _centred(outer: np.ndarray, holes: list[np.ndarray]) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    c = polygon_centroid(outer)
    if _polygon_area(outer) < 0:  # orient every contour the same way
        outer = outer[::-1]
    return outer - c, tuple(h - c for h in holes)


def _part(name, outer, holes, material, height, symmetry, mirror, grip=(0.0, 0.0)) -> PartModel:
    o, hs = _centred(np.asarray(outer, float), [np.asarray(h, float) for h in holes])
    return PartModel(name, o, hs, material, float(height), symmetry, mirror, grip)


def _tab_plate() -> np.ndarray:
    """Contour shared by the three tab plates (same shape, different materials)."""
    return rounded([(-56, -24), (18, -38), (30, -22), (52, -12), (50, 22), (14, 40), (-30, 34), (-30, 18), (-46, 18), (-56, 8)], 4)


@functools.lru_cache(maxsize=1)
def part_models() -> tuple[PartModel, ...]:
    """The 14 benchmark parts, in the order of the paper's Fig. 6 numbering."""
    gear = polar_shape(lambda t: _gear(t, 6, 40.0, 52.0))
    flange = polar_shape(lambda t: 46.0 + 18.0 * _bump(t, 35, 14) + 18.0 * _bump(t, 145, 14) - 7.0 * _bump(t, -90, 7))
    tri = polar_shape(lambda t: 36.0 + 14.0 * np.cos(3 * (t + np.pi / 2)))
    washer = polar_shape(lambda t: 40.0 + 22.0 * _bump(t, 90, 12))
    # C clamp: outer arc with a lug, gap on the right, inner arc back
    ta = np.radians(np.linspace(28, 332, 240))
    r_out = 52.0 + 12.0 * _bump(ta, 125, 14)
    tb = np.radians(np.linspace(332, 28, 160))
    clamp = np.concatenate([np.stack([r_out * np.cos(ta), r_out * np.sin(ta)], 1),
                            np.stack([28 * np.cos(tb), 28 * np.sin(tb)], 1)])
    return (
        _part("bracket", rounded([(-62, -30), (38, -30), (38, -12), (70, -12), (70, 22), (52, 30), (-18, 30), (-18, 16), (-62, 16)], 3),
              [circle(-45, -8, 6), circle(56, 6, 6)], "brushed_steel", 12, 1, False, (-10.0, 0.0)),
        _part("flange", flange, [circle(0, 0, 18), circle(40, 29, 5), circle(-40, 29, 5)], "cast_iron", 25, 1, True),
        _part("gear6", gear, [circle(0, 0, 12)], "striped_steel", 20, 6, True),
        _part("plate2", rounded([(-62, -34), (62, -34), (62, 34), (-62, 34)], 9), [circle(-42, 0, 7), circle(42, 0, 7), circle(0, 0, 12)],
              "anodised", 8, 2, True),
        _part("l_piece", rounded([(-50, -48), (-22, -48), (-22, 22), (58, 22), (58, 46), (-50, 46)], 3), [circle(-36, 30, 5)],
              "striped_steel", 15, 1, False, (-36.0, 20.0)),
        _part("tab_knurl", _tab_plate(), [circle(0, 0, 8)], "knurled", 18, 1, False),
        _part("hook", rounded([(-40, -52), (12, -52), (12, 14), (30, 14), (30, -10), (50, -10), (50, 44), (-8, 44), (-8, -26), (-40, -26)], 4),
              [circle(-20, -40, 6)], "cast_iron", 22, 1, False, (-22.0, -38.0)),
        _part("tab_rubber", _tab_plate(), [circle(0, 0, 8)], "rubber", 18, 1, False),
        _part("washer_tab", washer, [circle(0, 0, 18)], "zinc", 6, 1, True),
        _part("tab_anodised", _tab_plate(), [circle(0, 0, 8)], "anodised", 18, 1, False),
        _part("wedge", rounded([(-58, 36), (62, 36), (20, 10), (-34, -52)], 6), [circle(-18, 18, 7)], "cast_iron", 30, 1, False),
        _part("clamp", clamp, [], "brushed_steel", 16, 1, False, (-40.0, 0.0)),
        _part("cross_plate", rounded([(-12, -64), (12, -64), (12, -12), (52, -12), (52, 12), (12, 12), (12, 38), (-12, 38),
                                      (-12, 12), (-52, 12), (-52, -12), (-12, -12)], 3), [circle(0, 0, 6)], "rubber", 10, 1, True),
        _part("tri_plate", tri, [circle(0, 0, 10)], "zinc", 14, 3, True),
    )


def part_model(name: str) -> PartModel:
    for p in part_models():
        if p.name == name:
            return p
    raise KeyError(name)


# ----------------------------------------------------------------- textures
@functools.lru_cache(maxsize=None)
def material_tile(name: str) -> np.ndarray:
    """Gray-level texture of a material on a square tile in part mm (float32, TEXEL_MM per texel).

    Texel (i, j) sits at part coordinates (j, i) * TEXEL_MM - TILE_HALF_MM.
    """
    m = MATERIALS[name]
    n = int(round(2 * TILE_HALF_MM / TEXEL_MM)) + 1
    c = np.arange(n, dtype=np.float32) * TEXEL_MM - TILE_HALF_MM
    u, v = np.meshgrid(c, c)
    rng = np.random.default_rng(sum(map(ord, name)))  # reproducible per material
    if m.pattern == "stripes":
        pat = np.tanh(2.5 * np.sin(2 * np.pi * u / m.period_mm))
    elif m.pattern == "knurl":
        pat = np.sin(2 * np.pi * (u + v) / (m.period_mm * 1.4142)) * np.sin(2 * np.pi * (u - v) / (m.period_mm * 1.4142))
    elif m.pattern == "brushed":
        streak = gaussian_filter1d(rng.standard_normal(n).astype(np.float32), 1.5)
        pat = np.repeat((streak / (streak.std() + 1e-6))[:, None], n, axis=1)
        pat += 0.4 * np.sin(2 * np.pi * v / 22.0)
    elif m.pattern == "grain":
        g = cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), 3.0)
        pat = g / (g.std() + 1e-6)
    elif m.pattern == "speckle":
        pat = np.full((n, n), -0.2, np.float32)
        k = n * n // 60
        ij = rng.integers(0, n, size=(k, 2))
        for i, j in ij:
            cv2.circle(pat, (int(j), int(i)), 2, 1.5, -1)
        pat = cv2.GaussianBlur(pat, (0, 0), 1.0)
    elif m.pattern == "mottled":
        g = cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), 12.0)
        pat = g / (g.std() + 1e-6)
    else:  # flat
        g = cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), 1.0)
        pat = g / (g.std() + 1e-6)
    return (m.gray + m.amplitude * np.clip(pat, -1.8, 1.8)).astype(np.float32)
