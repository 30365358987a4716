"""Synthetic 3D shape families: a seeded, ModelNet-like stand-in with overlapping categories.

Each family is a procedural object class (cups with and without handles, bottles, bowls, boxes,
tables, chairs, lamps, vases, tori, cones...) whose *instances* draw their proportions,
thicknesses and optional parts at random. An instance is sampled as a surface point cloud
(area-weighted over its parts), jittered, partly cut away (as a depth sensor sees one side
less well), and rendered with :func:`models.views.orthographic_views`, the same path the
service uses for a client's point cloud. Several families deliberately overlap (cup / mug /
can / glass, bowl / plate, table / desk / stool, box / cube / cabinet...), so the set is not
trivially separable.

Everything is a pure function of ``(seed, family, instance, view)``: the same arguments give
the same pixels, and instances are split train/test by index, so no test object is ever a
training object seen differently.
"""

from __future__ import annotations

import hashlib
import itertools
import math
from collections.abc import Callable
from functools import partial

import numpy as np
from numpy.typing import ArrayLike, NDArray

from models.evaluation.samples import Split, ViewDataset, ViewSample
from models.views import orthographic_views

GENERATOR_VERSION = "synthetic-v1"
POINTS_PER_OBJECT = 8000

Points = NDArray[np.float64]
Vec = ArrayLike
"""A 3-vector argument: a tuple or an array."""
Rng = np.random.Generator


# ----------------------------------------------------------------------------- primitives
class Parts:
    """Surfaces with an area and a sampler each; ``sample`` spreads points by area."""

    def __init__(self) -> None:
        self.parts: list[tuple[float, Callable[[int, Rng], Points]]] = []

    def add(self, area: float, sampler: Callable[[int, Rng], Points]) -> Parts:
        self.parts.append((max(area, 1e-6), sampler))
        return self

    def sample(self, n: int, rng: Rng) -> Points:
        areas = np.array([a for a, _ in self.parts])
        counts = rng.multinomial(n, areas / areas.sum())
        chunks = [s(int(c), rng) for (_, s), c in zip(self.parts, counts, strict=True) if c > 0]
        return np.concatenate(chunks)


def _frame(axis: Vec) -> tuple[Points, Points, Points]:
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, helper)
    u /= np.linalg.norm(u)
    return a, u, np.cross(a, u)


def revolve(profile: list[tuple[float, float]], centre: Vec | None = None) -> Parts:
    """Surface of revolution around +z of a polyline of (radius, height) points."""
    c = np.zeros(3) if centre is None else np.asarray(centre, float)
    parts = Parts()
    for (r0, z0), (r1, z1) in itertools.pairwise(profile):
        length = math.hypot(r1 - r0, z1 - z0)
        area = math.pi * (r0 + r1) * length

        def seg(
            n: int, rng: Rng, r0: float = r0, z0: float = z0, r1: float = r1, z1: float = z1
        ) -> Points:
            t = rng.random(n)
            if r0 + r1 > 0:  # area-uniform along a cone segment
                w = r0 * t + 0.5 * (r1 - r0) * t * t
                w /= r0 + 0.5 * (r1 - r0)
                t = np.interp(rng.random(n), np.sort(w), np.sort(t))
            r = r0 + (r1 - r0) * t
            z = z0 + (z1 - z0) * t
            phi = rng.random(n) * 2 * math.pi
            return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1) + c

        parts.add(area, seg)
    return parts


def box(centre: Vec, size: Vec) -> Parts:
    c0, sz = np.asarray(centre, float), np.asarray(size, float)
    parts = Parts()
    for axis in range(3):
        for side in (-0.5, 0.5):
            others = [a for a in range(3) if a != axis]
            area = float(sz[others[0]] * sz[others[1]])

            def face(n: int, rng: Rng, axis: int = axis, side: float = side) -> Points:
                p = (rng.random((n, 3)) - 0.5) * sz
                p[:, axis] = side * sz[axis]
                return p + c0

            parts.add(area, face)
    return parts


def rod(p0: Vec, p1: Vec, radius: float) -> Parts:
    """Lateral surface of a cylinder between two points."""
    q0, q1 = np.asarray(p0, float), np.asarray(p1, float)
    a, u, v = _frame(q1 - q0)
    length = float(np.linalg.norm(q1 - q0))

    def sample(n: int, rng: Rng) -> Points:
        t = rng.random(n)[:, None] * length
        phi = rng.random(n)[:, None] * 2 * math.pi
        return q0 + a * t + radius * (np.cos(phi) * u + np.sin(phi) * v)

    return Parts().add(2 * math.pi * radius * length, sample)


def disc(centre: Vec, radius: float, normal: Vec = (0, 0, 1)) -> Parts:
    c = np.asarray(centre, float)
    _, u, v = _frame(np.asarray(normal, float))

    def sample(n: int, rng: Rng) -> Points:
        r = radius * np.sqrt(rng.random(n))[:, None]
        phi = rng.random(n)[:, None] * 2 * math.pi
        return c + r * (np.cos(phi) * u + np.sin(phi) * v)

    return Parts().add(math.pi * radius * radius, sample)


def ellipsoid(centre: Vec, radii: Vec) -> Parts:
    c0, rad = np.asarray(centre, float), np.asarray(radii, float)

    def sample(n: int, rng: Rng) -> Points:
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return c0 + d * rad

    p = 1.6
    a, b, c = (float(v) for v in rad)
    area = 4 * math.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p)
    return Parts().add(area, sample)


def torus_arc(
    centre: Vec,
    big: float,
    small: float,
    axis: Vec = (0, 0, 1),
    start: float = 0.0,
    span: float = 2 * math.pi,
    x_dir: Vec | None = None,
) -> Parts:
    """A torus (or an arc of one, a handle) around ``axis``."""
    c0 = np.asarray(centre, float)
    a, u, v = _frame(np.asarray(axis, float))
    if x_dir is not None:
        xd = np.asarray(x_dir, float)
        u = xd - a * float(np.dot(xd, a))
        u /= np.linalg.norm(u)
        v = np.cross(a, u)

    def sample(n: int, rng: Rng) -> Points:
        th = (start + rng.random(n) * span)[:, None]
        ph = rng.random(n)[:, None] * 2 * math.pi
        radial = np.cos(th) * u + np.sin(th) * v
        return c0 + (big + small * np.cos(ph)) * radial + small * np.sin(ph) * a

    return Parts().add(span * big * 2 * math.pi * small, sample)


def merge(*groups: Parts) -> Parts:
    out = Parts()
    for g in groups:
        out.parts += g.parts
    return out


def legs(xs: float, ys: float, z0: float, z1: float, radius: float, n: int = 4) -> Parts:
    if n == 3:
        corners = [(xs * math.cos(a), ys * math.sin(a)) for a in (0, 2.094, 4.189)]
    else:
        corners = [(sx * xs, sy * ys) for sx in (-1, 1) for sy in (-1, 1)]
    return merge(*[rod((x, y, z0), (x, y, z1), radius) for x, y in corners])


def U(rng: Rng, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


# ----------------------------------------------------------------------------- families
def _cup(rng: Rng, handle: bool) -> Parts:
    r, h = U(rng, 0.3, 0.45), U(rng, 0.7, 1.1)
    taper = U(rng, 0.8, 1.0)
    body = revolve([(0, 0), (r * taper, 0), (r, h)])
    if not handle:
        return body
    return merge(
        body,
        torus_arc(
            (r, 0, h / 2),
            h * U(rng, 0.22, 0.32),
            0.03,
            axis=(0, 1, 0),
            start=-math.pi / 2,
            span=math.pi,
            x_dir=(1, 0, 0),
        ),
    )


def cup(rng: Rng) -> Parts:
    return _cup(rng, True)


def cup_no_handle(rng: Rng) -> Parts:
    return _cup(rng, False)


def mug(rng: Rng) -> Parts:
    r, h = U(rng, 0.4, 0.5), U(rng, 0.8, 1.0)
    body = revolve([(0, 0), (r, 0), (r, h)])
    return merge(
        body,
        torus_arc(
            (r, 0, h / 2),
            h * 0.35,
            0.06,
            axis=(0, 1, 0),
            start=-math.pi / 2,
            span=math.pi,
            x_dir=(1, 0, 0),
        ),
    )


def can(rng: Rng) -> Parts:
    r, h = U(rng, 0.3, 0.4), U(rng, 0.9, 1.3)
    return revolve([(0, 0), (r, 0), (r, h), (0, h)])


def glass(rng: Rng) -> Parts:
    r, h = U(rng, 0.25, 0.35), U(rng, 1.0, 1.5)
    return revolve([(0, 0), (r * U(rng, 0.6, 0.8), 0), (r, h)])


def bottle(rng: Rng) -> Parts:
    r, h = U(rng, 0.25, 0.35), U(rng, 0.9, 1.4)
    neck, nh = r * U(rng, 0.25, 0.4), U(rng, 0.3, 0.6)
    return revolve([(0, 0), (r, 0), (r, h), (neck, h + 0.25), (neck, h + 0.25 + nh)])


def wine_bottle(rng: Rng) -> Parts:
    r, h = U(rng, 0.22, 0.3), U(rng, 1.2, 1.6)
    neck = r * 0.3
    return revolve([(0, 0), (r, 0), (r, h), (r * 0.8, h + 0.1), (neck, h + 0.35), (neck, h + 0.9)])


def bowl(rng: Rng) -> Parts:
    r, d = U(rng, 0.6, 0.9), U(rng, 0.3, 0.5)
    prof = [(r * math.sin(a), d * (1 - math.cos(a))) for a in np.linspace(0, 1.45, 8)]
    return revolve(prof)


def plate(rng: Rng) -> Parts:
    r = U(rng, 0.8, 1.1)
    return revolve([(0, 0), (r * 0.7, 0), (r, U(rng, 0.06, 0.14))])


def vase(rng: Rng) -> Parts:
    r, h = U(rng, 0.3, 0.45), U(rng, 1.2, 1.8)
    belly, neck = U(rng, 1.2, 1.6), U(rng, 0.4, 0.7)
    return revolve([(0, 0), (r, 0), (r * belly, h * 0.35), (r * neck, h * 0.8), (r * 0.8, h)])


def flowerpot(rng: Rng) -> Parts:
    r, h = U(rng, 0.35, 0.5), U(rng, 0.6, 0.9)
    pot = revolve([(0, 0), (r * 0.7, 0), (r, h)])
    return merge(pot, ellipsoid((0, 0, h + 0.35), (0.5, 0.5, U(rng, 0.35, 0.6))))


def bucket(rng: Rng) -> Parts:
    r, h = U(rng, 0.45, 0.6), U(rng, 0.7, 0.9)
    body = revolve([(0, 0), (r * 0.8, 0), (r, h)])
    return merge(
        body, torus_arc((0, 0, h), r, 0.02, axis=(0, 1, 0), start=0, span=math.pi, x_dir=(1, 0, 0))
    )


def cone(rng: Rng) -> Parts:
    r, h = U(rng, 0.4, 0.7), U(rng, 0.8, 1.6)
    return revolve([(0, 0), (r, 0), (0, h)])


def funnel(rng: Rng) -> Parts:
    r, h = U(rng, 0.5, 0.7), U(rng, 0.5, 0.8)
    return revolve([(0.06, 0), (0.06, U(rng, 0.4, 0.7)), (r, h + 0.6)])


def hourglass(rng: Rng) -> Parts:
    r, h = U(rng, 0.4, 0.55), U(rng, 1.0, 1.5)
    return revolve([(0, 0), (r, 0), (r * U(rng, 0.1, 0.25), h / 2), (r, h), (0, h)])


def bell(rng: Rng) -> Parts:
    r, h = U(rng, 0.5, 0.7), U(rng, 0.8, 1.1)
    prof = [(r * (1 - 0.65 * (z / h) ** 0.6), z) for z in np.linspace(0, h, 8)] + [(0, h)]
    return revolve(prof)


def lampshade(rng: Rng) -> Parts:
    return revolve([(U(rng, 0.5, 0.7), 0), (U(rng, 0.25, 0.4), U(rng, 0.5, 0.8))])


def cylinder(rng: Rng) -> Parts:
    r, h = U(rng, 0.15, 0.3), U(rng, 1.2, 2.0)
    return revolve([(0, 0), (r, 0), (r, h), (0, h)])


def tube(rng: Rng) -> Parts:
    r, h = U(rng, 0.3, 0.5), U(rng, 1.0, 1.6)
    return merge(revolve([(r, 0), (r, h)]), revolve([(r * 0.8, 0), (r * 0.8, h)]))


def sphere(rng: Rng) -> Parts:
    r = U(rng, 0.5, 0.7)
    return ellipsoid((0, 0, 0), (r, r * U(rng, 0.95, 1.05), r * U(rng, 0.95, 1.05)))


def egg(rng: Rng) -> Parts:
    r = U(rng, 0.4, 0.5)
    return ellipsoid((0, 0, 0), (r, r, r * U(rng, 1.3, 1.7)))


def capsule(rng: Rng) -> Parts:
    r, h = U(rng, 0.2, 0.3), U(rng, 0.8, 1.4)
    return merge(
        revolve([(r, 0), (r, h)]), ellipsoid((0, 0, 0), (r, r, r)), ellipsoid((0, 0, h), (r, r, r))
    )


def torus(rng: Rng) -> Parts:
    return torus_arc((0, 0, 0), U(rng, 0.5, 0.7), U(rng, 0.15, 0.3))


def ring(rng: Rng) -> Parts:
    return torus_arc((0, 0, 0), U(rng, 0.6, 0.8), U(rng, 0.04, 0.08))


def dumbbell(rng: Rng) -> Parts:
    length, r = U(rng, 1.0, 1.5), U(rng, 0.2, 0.35)
    return merge(
        rod((0, 0, 0), (0, 0, length), 0.06),
        ellipsoid((0, 0, 0), (r, r, r)),
        ellipsoid((0, 0, length), (r, r, r)),
    )


def mushroom(rng: Rng) -> Parts:
    h, r = U(rng, 0.5, 0.9), U(rng, 0.4, 0.7)
    cap = revolve([(r * math.sin(a), h + r * 0.6 * math.cos(a)) for a in np.linspace(0, 1.57, 7)])
    return merge(rod((0, 0, 0), (0, 0, h), U(rng, 0.08, 0.15)), cap, disc((0, 0, h), r))


def box_(rng: Rng) -> Parts:
    return box((0, 0, 0), (U(rng, 0.8, 1.4), U(rng, 0.5, 0.9), U(rng, 0.3, 0.6)))


def cube(rng: Rng) -> Parts:
    s = U(rng, 0.8, 1.0)
    return box((0, 0, 0), (s, s * U(rng, 0.9, 1.1), s * U(rng, 0.9, 1.1)))


def plank(rng: Rng) -> Parts:
    return box((0, 0, 0), (U(rng, 1.5, 2.2), U(rng, 0.3, 0.5), U(rng, 0.04, 0.1)))


def pyramid(rng: Rng) -> Parts:
    s, h = U(rng, 0.8, 1.2), U(rng, 0.6, 1.2)
    apex = np.array([0, 0, h])
    base = [
        np.array(c)
        for c in ((-s / 2, -s / 2, 0), (s / 2, -s / 2, 0), (s / 2, s / 2, 0), (-s / 2, s / 2, 0))
    ]
    parts = box((0, 0, 0), (s, s, 1e-3))
    for a, b in zip(base, base[1:] + base[:1], strict=True):
        parts = merge(parts, _triangle(a, b, apex))
    return parts


def _triangle(a: Points, b: Points, c: Points) -> Parts:
    area = 0.5 * float(np.linalg.norm(np.cross(b - a, c - a)))

    def sample(n: int, rng: Rng) -> Points:
        u, v = rng.random((n, 1)), rng.random((n, 1))
        flip = (u + v) > 1
        u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
        return a + u * (b - a) + v * (c - a)

    return Parts().add(area, sample)


def prism(rng: Rng) -> Parts:
    w, h, d = U(rng, 0.8, 1.2), U(rng, 0.6, 1.0), U(rng, 1.2, 1.8)
    a, b, c = np.array([-w / 2, 0, 0]), np.array([w / 2, 0, 0]), np.array([0, 0, h])
    off = np.array([0, d, 0])
    parts = merge(_triangle(a, b, c), _triangle(a + off, b + off, c + off))
    for p, q in ((a, b), (b, c), (c, a)):
        parts = merge(parts, _triangle(p, q, q + off), _triangle(p, q + off, p + off))
    return parts


def tent(rng: Rng) -> Parts:
    w, h, d = U(rng, 1.2, 1.6), U(rng, 0.7, 1.0), U(rng, 1.4, 2.0)
    a, b, c = np.array([-w / 2, 0, 0]), np.array([w / 2, 0, 0]), np.array([0, 0, h])
    off = np.array([0, d, 0])
    return merge(
        _triangle(a, c, c + off),
        _triangle(a, c + off, a + off),
        _triangle(b, c, c + off),
        _triangle(b, c + off, b + off),
        rod(c - off * 0.1, c + off * 1.1, 0.02),
    )


def table(rng: Rng) -> Parts:
    w, d, h = U(rng, 1.2, 1.8), U(rng, 0.7, 1.0), U(rng, 0.6, 0.9)
    top = box((0, 0, h), (w, d, U(rng, 0.04, 0.08)))
    return merge(top, legs(w / 2 - 0.08, d / 2 - 0.08, 0, h, U(rng, 0.03, 0.06)))


def desk(rng: Rng) -> Parts:
    w, d, h = U(rng, 1.4, 1.8), U(rng, 0.6, 0.8), U(rng, 0.7, 0.8)
    top = box((0, 0, h), (w, d, 0.05))
    drawers = box((w / 2 - 0.25, 0, h / 2), (0.45, d * 0.95, h))
    return merge(top, drawers, legs(w / 2 - 0.05, d / 2 - 0.05, 0, h, 0.03))


def round_table(rng: Rng) -> Parts:
    r, h = U(rng, 0.6, 0.9), U(rng, 0.6, 0.9)
    return merge(
        disc((0, 0, h), r),
        rod((0, 0, 0), (0, 0, h), U(rng, 0.05, 0.1)),
        disc((0, 0, 0.01), r * U(rng, 0.3, 0.5)),
    )


def stool(rng: Rng) -> Parts:
    r, h = U(rng, 0.25, 0.35), U(rng, 0.6, 0.9)
    n = 3 if rng.random() < 0.5 else 4
    return merge(disc((0, 0, h), r), legs(r * 0.8, r * 0.8, 0, h, 0.03, n=n))


def chair(rng: Rng) -> Parts:
    w, h, back = U(rng, 0.45, 0.6), U(rng, 0.42, 0.5), U(rng, 0.4, 0.7)
    seat = box((0, 0, h), (w, w, 0.05))
    backrest = box((0, -w / 2, h + back / 2), (w, 0.04, back))
    return merge(seat, backrest, legs(w / 2 - 0.04, w / 2 - 0.04, 0, h, 0.025))


def armchair(rng: Rng) -> Parts:
    w, h = U(rng, 0.7, 0.9), U(rng, 0.35, 0.45)
    seat = box((0, 0, h / 2), (w, w, h))
    back = box((0, -w / 2, h + 0.3), (w, 0.12, 0.6))
    arms = merge(
        box((-w / 2, 0, h + 0.15), (0.12, w, 0.3)), box((w / 2, 0, h + 0.15), (0.12, w, 0.3))
    )
    return merge(seat, back, arms)


def sofa(rng: Rng) -> Parts:
    w, d, h = U(rng, 1.6, 2.2), U(rng, 0.7, 0.9), U(rng, 0.35, 0.45)
    parts = merge(box((0, 0, h / 2), (w, d, h)), box((0, -d / 2, h + 0.25), (w, 0.15, 0.5)))
    if rng.random() < 0.8:
        parts = merge(
            parts,
            box((-w / 2, 0, h + 0.1), (0.15, d, 0.2)),
            box((w / 2, 0, h + 0.1), (0.15, d, 0.2)),
        )
    return parts


def bench(rng: Rng) -> Parts:
    w, d, h = U(rng, 1.4, 2.0), U(rng, 0.3, 0.4), U(rng, 0.4, 0.5)
    return merge(box((0, 0, h), (w, d, 0.05)), legs(w / 2 - 0.1, d / 2 - 0.05, 0, h, 0.03))


def bed(rng: Rng) -> Parts:
    w, length, h = U(rng, 1.0, 1.6), U(rng, 1.9, 2.1), U(rng, 0.3, 0.5)
    return merge(
        box((0, 0, h / 2), (w, length, h)),
        box((0, -length / 2, h + 0.3), (w, 0.06, U(rng, 0.5, 0.9))),
    )


def bookshelf(rng: Rng) -> Parts:
    w, d, h = U(rng, 0.8, 1.2), U(rng, 0.3, 0.4), U(rng, 1.4, 2.0)
    n = int(rng.integers(3, 6))
    sides = merge(
        box((-w / 2, 0, h / 2), (0.03, d, h)),
        box((w / 2, 0, h / 2), (0.03, d, h)),
        box((0, d / 2, h / 2), (w, 0.02, h)),
    )
    shelves = merge(*[box((0, 0, h * i / n), (w, d, 0.03)) for i in range(n + 1)])
    return merge(sides, shelves)


def cabinet(rng: Rng) -> Parts:
    return box((0, 0, 0), (U(rng, 0.8, 1.1), U(rng, 0.4, 0.6), U(rng, 0.8, 1.2)))


def bathtub(rng: Rng) -> Parts:
    w, length, h = U(rng, 0.7, 0.9), U(rng, 1.5, 1.8), U(rng, 0.5, 0.6)
    walls = merge(
        box((0, -length / 2, h / 2), (w, 0.05, h)),
        box((0, length / 2, h / 2), (w, 0.05, h)),
        box((-w / 2, 0, h / 2), (0.05, length, h)),
        box((w / 2, 0, h / 2), (0.05, length, h)),
    )
    return merge(walls, box((0, 0, 0.02), (w, length, 0.04)))


def monitor(rng: Rng) -> Parts:
    w, h = U(rng, 0.9, 1.3), U(rng, 0.55, 0.8)
    screen = box((0, 0, 0.35 + h / 2), (w, 0.05, h))
    return merge(
        screen, rod((0, 0.05, 0), (0, 0.05, 0.4), 0.04), box((0, 0.05, 0), (0.4, 0.25, 0.03))
    )


def laptop(rng: Rng) -> Parts:
    w, d = U(rng, 0.9, 1.1), U(rng, 0.6, 0.75)
    ang = U(rng, 1.6, 2.1)
    base = box((0, 0, 0.02), (w, d, 0.04))
    hinge = np.array([0, -d / 2, 0.04])
    up = np.array([0, -math.cos(ang), math.sin(ang)]) * d
    a, b = hinge + np.array([-w / 2, 0, 0]), hinge + np.array([w / 2, 0, 0])
    return merge(base, _triangle(a, b, b + up), _triangle(a, b + up, a + up))


def door(rng: Rng) -> Parts:
    return box((0, 0, 0), (U(rng, 0.8, 1.0), U(rng, 0.04, 0.07), U(rng, 1.9, 2.2)))


def floor_lamp(rng: Rng) -> Parts:
    h = U(rng, 1.4, 1.9)
    shade = revolve([(U(rng, 0.25, 0.35), h), (U(rng, 0.12, 0.2), h + 0.3)])
    return merge(disc((0, 0, 0.01), U(rng, 0.2, 0.3)), rod((0, 0, 0), (0, 0, h), 0.025), shade)


def desk_lamp(rng: Rng) -> Parts:
    a1, a2 = U(rng, 0.4, 0.6), U(rng, 0.35, 0.5)
    elbow = np.array([U(rng, 0.1, 0.25), 0, a1])
    head = elbow + np.array([a2, 0, U(rng, -0.05, 0.15)])
    shade_axis = np.array([0.3, 0, -1.0])
    shade = cone_at(head, shade_axis, U(rng, 0.12, 0.18), 0.2)
    return merge(
        disc((0, 0, 0.01), 0.18), rod((0, 0, 0), elbow, 0.02), rod(elbow, head, 0.02), shade
    )


def cone_at(apex: Vec, axis: Vec, radius: float, height: float) -> Parts:
    a, u, v = _frame(np.asarray(axis, float))
    tip = np.asarray(apex, float)

    def sample(n: int, rng: Rng) -> Points:
        t = np.sqrt(rng.random(n))[:, None]
        phi = rng.random(n)[:, None] * 2 * math.pi
        return tip + a * t * height + t * radius * (np.cos(phi) * u + np.sin(phi) * v)

    return Parts().add(math.pi * radius * math.hypot(radius, height), sample)


def teapot(rng: Rng) -> Parts:
    r = U(rng, 0.45, 0.55)
    body = ellipsoid((0, 0, r * 0.8), (r, r, r * U(rng, 0.7, 0.9)))
    spout = rod((r * 0.8, 0, r * 0.6), (r * 1.5, 0, r * 1.2), 0.06)
    handle = torus_arc(
        (-r, 0, r * 0.8),
        r * 0.4,
        0.04,
        axis=(0, 1, 0),
        start=math.pi / 2,
        span=math.pi,
        x_dir=(1, 0, 0),
    )
    return merge(body, spout, handle, ellipsoid((0, 0, r * 1.6), (0.08, 0.08, 0.06)))


def kettlebell(rng: Rng) -> Parts:
    r = U(rng, 0.4, 0.5)
    return merge(
        ellipsoid((0, 0, 0), (r, r, r)),
        torus_arc(
            (0, 0, r * 0.9), r * 0.55, 0.06, axis=(0, 1, 0), start=0, span=math.pi, x_dir=(1, 0, 0)
        ),
    )


def helix(rng: Rng) -> Parts:
    radius, turns, h = U(rng, 0.35, 0.5), U(rng, 3, 6), U(rng, 1.0, 1.6)

    def sample(n: int, rng: Rng) -> Points:
        t = rng.random(n)
        th = t * turns * 2 * math.pi
        centre = np.stack([radius * np.cos(th), radius * np.sin(th), t * h], 1)
        return centre + rng.normal(scale=0.03, size=(n, 3))

    return Parts().add(1.0, sample)


def cross(rng: Rng) -> Parts:
    a, t = U(rng, 1.2, 1.6), U(rng, 0.2, 0.3)
    return merge(box((0, 0, 0), (a, t, t)), box((0, 0, 0), (t, t, a * U(rng, 1.0, 1.4))))


def arch(rng: Rng) -> Parts:
    w, h = U(rng, 0.9, 1.3), U(rng, 0.8, 1.2)
    return merge(
        box((-w / 2, 0, h / 2), (0.15, 0.3, h)),
        box((w / 2, 0, h / 2), (0.15, 0.3, h)),
        torus_arc((0, 0, h), w / 2, 0.08, axis=(0, 1, 0), start=0, span=math.pi, x_dir=(1, 0, 0)),
    )


def star(rng: Rng) -> Parts:
    n = int(rng.integers(5, 7))
    r_out, thick = U(rng, 0.8, 1.0), U(rng, 0.1, 0.2)
    arms = [box((0, 0, 0), (r_out, 0.2, thick)) for _ in range(n)]
    pts = Parts()
    for i, arm in enumerate(arms):
        ang = 2 * math.pi * i / n
        rot = np.array(
            [[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0], [0, 0, 1]]
        )
        for area, sampler in arm.parts:
            pts.add(area, partial(_rotated, sampler, np.array([r_out / 2, 0, 0]), rot))
    return pts


def _rotated(
    sampler: Callable[[int, Rng], Points], shift: Points, rot: Points, n: int, rng: Rng
) -> Points:
    return (sampler(n, rng) + shift) @ rot.T


FAMILIES: dict[str, Callable[[Rng], Parts]] = {
    "cup": cup,
    "cup_no_handle": cup_no_handle,
    "mug": mug,
    "can": can,
    "glass": glass,
    "bottle": bottle,
    "wine_bottle": wine_bottle,
    "bowl": bowl,
    "plate": plate,
    "vase": vase,
    "flowerpot": flowerpot,
    "bucket": bucket,
    "cone": cone,
    "funnel": funnel,
    "hourglass": hourglass,
    "bell": bell,
    "lampshade": lampshade,
    "cylinder": cylinder,
    "tube": tube,
    "sphere": sphere,
    "egg": egg,
    "capsule": capsule,
    "torus": torus,
    "ring": ring,
    "dumbbell": dumbbell,
    "mushroom": mushroom,
    "box": box_,
    "cube": cube,
    "plank": plank,
    "pyramid": pyramid,
    "prism": prism,
    "tent": tent,
    "table": table,
    "desk": desk,
    "round_table": round_table,
    "stool": stool,
    "chair": chair,
    "armchair": armchair,
    "sofa": sofa,
    "bench": bench,
    "bed": bed,
    "bookshelf": bookshelf,
    "cabinet": cabinet,
    "bathtub": bathtub,
    "monitor": monitor,
    "laptop": laptop,
    "door": door,
    "floor_lamp": floor_lamp,
    "desk_lamp": desk_lamp,
    "teapot": teapot,
    "kettlebell": kettlebell,
    "helix": helix,
    "cross": cross,
    "arch": arch,
    "star": star,
}
"""Shape family name -> instance generator (random proportions and parts)."""


def _seed(*parts: object) -> int:
    digest = hashlib.sha256(":".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(digest[:8], "little")


def instance_points(family: str, instance: int, view: int, seed: int = 0) -> Points:
    """The point cloud of one observation of one instance (deterministic).

    The instance's shape comes from ``(seed, family, instance)``; the observation (point
    sample, jitter, the cut that hides part of one side) from ``view`` as well.
    """
    shape_rng = np.random.default_rng(_seed(GENERATOR_VERSION, seed, family, instance))
    parts = FAMILIES[family](shape_rng)
    obs = np.random.default_rng(_seed(GENERATOR_VERSION, seed, family, instance, "view", view))
    pts = parts.sample(POINTS_PER_OBJECT, obs)
    extent = float(np.ptp(pts, axis=0).max())
    pts = pts + obs.normal(scale=0.008 * extent, size=pts.shape)
    # A depth sensor sees one side: drop up to a quarter of the points beyond a random plane.
    direction = obs.normal(size=3)
    direction /= np.linalg.norm(direction)
    proj = (pts - pts.mean(0)) @ direction
    keep = proj < np.quantile(proj, 1.0 - obs.uniform(0.0, 0.25))
    pts = pts[keep]
    # A random pose: the views are taken in the cloud's own principal frame anyway.
    q = np.linalg.qr(obs.normal(size=(3, 3)))[0]
    return pts @ q.T * obs.uniform(0.5, 2.0)


def _render(family: str, instance: int, view: int, seed: int, image_size: int) -> NDArray[np.uint8]:
    return orthographic_views(instance_points(family, instance, view, seed), image_size=image_size)


def synthetic_dataset(
    n_categories: int = 40,
    n_instances: int = 30,
    views_per_instance: int = 1,
    test_fraction: float = 1 / 3,
    seed: int = 0,
) -> ViewDataset:
    """The first ``n_categories`` families (in :data:`FAMILIES` order), instances split by index.

    Instances ``0 .. n_train - 1`` train and the rest test, so train and test objects are
    different shapes, not different looks at the same shape.
    """
    if not 2 <= n_categories <= len(FAMILIES):
        raise ValueError(f"n_categories must be in [2, {len(FAMILIES)}], got {n_categories}")
    if n_instances < 2:
        raise ValueError("n_instances must be >= 2 (one train, one test)")
    n_test = min(n_instances - 1, max(1, round(n_instances * test_fraction)))
    n_train = n_instances - n_test
    samples: list[ViewSample] = []
    for family in list(FAMILIES)[:n_categories]:
        for i in range(n_instances):
            split: Split = "train" if i < n_train else "test"
            for v in range(views_per_instance):
                samples.append(
                    ViewSample(
                        category=family,
                        instance=f"{family}-{i:03d}",
                        split=split,
                        key=f"{family}/{i}/{v}",
                        render=partial(_render, family, i, v, seed),
                    )
                )
    params = {
        "generator": GENERATOR_VERSION,
        "n_categories": n_categories,
        "n_instances": n_instances,
        "views_per_instance": views_per_instance,
        "test_fraction": test_fraction,
        "seed": seed,
        "points": POINTS_PER_OBJECT,
    }
    return ViewDataset(f"synthetic{n_categories}", params, samples)
