"""Ray-geometry intersections in each geom's local frame, for the ray caster (:mod:`mjxrl.render`).

``o``, ``d`` broadcast ``[..., 3]``; each ``_hit_*`` returns the entering ``t`` or ``inf``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mjxrl.scene import INF, PRECISION, G

# --- intersections (local frames; o, d broadcast [..., 3]; return the entering t or inf) ---


def _first_root(b: jax.Array, c: jax.Array, a: jax.Array | float = 1.0) -> jax.Array:
    """Smaller root of a t^2 + 2 b t + c = 0 when real and positive (the ray enters there)."""
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    return jnp.where((disc >= 0) & (t > 0), t, INF)


def _hit_plane(o, d, size):
    t = -o[..., 2] / jnp.where(d[..., 2] < 0, d[..., 2], -1.0)
    p = o + t[..., None] * d
    inside = ((size[..., 0] <= 0) | (jnp.abs(p[..., 0]) <= size[..., 0])) & \
             ((size[..., 1] <= 0) | (jnp.abs(p[..., 1]) <= size[..., 1]))
    return jnp.where((d[..., 2] < 0) & (o[..., 2] > 0) & inside & (t > 0), t, INF)


def _hit_sphere(o, d, size):
    r = size[..., 0]
    return _first_root(jnp.sum(o * d, -1), jnp.sum(o * o, -1) - r * r)


def _hit_ellipsoid(o, d, size):
    os, ds = o / size, d / size
    return _first_root(jnp.sum(os * ds, -1), jnp.sum(os * os, -1) - 1.0, jnp.sum(ds * ds, -1))


def _hit_side(o, d, r, h):
    """The lateral surface of the z-axis cylinder of radius r, |z| <= h."""
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - r * r
    t = _first_root(b, c, jnp.maximum(a, 1e-12))
    return jnp.where(jnp.abs(o[..., 2] + t * d[..., 2]) <= h, t, INF)


def _hit_capsule(o, d, size):
    # the lateral surface first; where its hit lies beyond an end, only that end's sphere can be hit
    # (a ray parallel to the axis gives t -> -inf there, which picks the near end)
    r, h = size[..., 0], size[..., 1]
    a = jnp.maximum(d[..., 0] ** 2 + d[..., 1] ** 2, 1e-12)
    b = o[..., 0] * d[..., 0] + o[..., 1] * d[..., 1]
    c = o[..., 0] ** 2 + o[..., 1] ** 2 - r * r
    disc = b * b - a * c
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
    z = o[..., 2] + t * d[..., 2]
    side = jnp.where((disc >= 0) & (t > 0) & (jnp.abs(z) <= h), t, INF)
    oz = o[..., 2] - jnp.where(z > 0, h, -h)
    bs = b + oz * d[..., 2]
    cs = c + oz * oz  # |o - end|^2 - r^2
    return jnp.where(disc >= 0, jnp.minimum(side, _first_root(bs, cs)), INF)


def _hit_cylinder(o, d, size):
    r, h = size[..., 0], size[..., 1]
    t = _hit_side(o, d, r, h)
    dz = jnp.where(jnp.abs(d[..., 2]) > 1e-12, d[..., 2], 1e-12)
    cap = (jnp.where(dz < 0, h, -h) - o[..., 2]) / dz  # the cap facing the ray
    p = o + cap[..., None] * d
    ok = (cap > 0) & (p[..., 0] ** 2 + p[..., 1] ** 2 <= r * r) & (jnp.abs(o[..., 2]) >= h)
    return jnp.minimum(t, jnp.where(ok, cap, INF))


def _hit_box(o, d, size):
    inv = 1.0 / jnp.where(jnp.abs(d) > 1e-12, d, 1e-12)
    t1, t2 = (-size - o) * inv, (size - o) * inv
    near = jnp.max(jnp.minimum(t1, t2), -1)
    far = jnp.min(jnp.maximum(t1, t2), -1)
    return jnp.where((near <= far) & (near > 0), near, INF)


def dot3(a, b):
    """a.b over the last axis of length 3, written out: XLA fuses it into what consumes it
    (an einsum becomes a separate dot whose [rays, geoms, planes] output is materialised)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def hit_polytope(o, d, planes):
    """Convex polytopes {x: n.x <= h}: planes [..., K, 4]; o, d [..., 3] broadcast against planes[..., 0, :]."""
    n, h = planes[..., :3], planes[..., 3]
    den = dot3(d[..., None, :], n)
    num = h - dot3(o[..., None, :], n)
    t = num / jnp.where(den == 0, 1.0, den)
    enter = jnp.max(jnp.where(den < 0, t, -INF), -1)
    leave = jnp.min(jnp.where(den > 0, t, INF), -1)
    outside = jnp.any((den == 0) & (num < 0), -1)
    return jnp.where((enter <= leave) & (enter > 0) & ~outside, enter, INF)


HIT = {int(G.mjGEOM_PLANE): _hit_plane, int(G.mjGEOM_SPHERE): _hit_sphere, int(G.mjGEOM_CAPSULE): _hit_capsule,
        int(G.mjGEOM_ELLIPSOID): _hit_ellipsoid, int(G.mjGEOM_CYLINDER): _hit_cylinder, int(G.mjGEOM_BOX): _hit_box}


def local_normal(gtype: jax.Array, p: jax.Array, size: jax.Array, planes: jax.Array | None, d: jax.Array):
    """Outward unit normal at local hit point ``p`` of the geom type ``gtype`` (per ray)."""
    r, h = size[..., 0:1], size[..., 1:2]
    axis = jnp.zeros_like(p).at[..., 2].set(1.0)
    seg = p - axis * jnp.clip(p[..., 2:3], -h, h)  # capsule: from the nearest point of its segment
    cyl_cap = jnp.abs(p[..., 2:3]) / jnp.maximum(h, 1e-9) > jnp.linalg.norm(p[..., :2], axis=-1, keepdims=True) / r
    cyl = jnp.where(cyl_cap, axis * jnp.sign(p[..., 2:3]), p * jnp.array([1.0, 1.0, 0.0]))
    rel = jnp.abs(p) / jnp.maximum(size, 1e-9)
    box = jax.nn.one_hot(jnp.argmax(rel, -1), 3) * jnp.sign(p)
    options = {G.mjGEOM_PLANE: axis, G.mjGEOM_SPHERE: p, G.mjGEOM_CAPSULE: seg,
               G.mjGEOM_ELLIPSOID: p / jnp.maximum(size, 1e-9) ** 2, G.mjGEOM_CYLINDER: cyl, G.mjGEOM_BOX: box}
    if planes is not None:
        n, off = planes[..., :3], planes[..., 3]
        den = jnp.einsum("rj,rkj->rk", d, n, precision=PRECISION)
        num = off - jnp.einsum("rj,rkj->rk", p - d * 1e-3, n, precision=PRECISION)
        t = jnp.where(den < 0, num / jnp.where(den == 0, 1.0, den), -INF)
        options[G.mjGEOM_MESH] = jnp.take_along_axis(n, jnp.argmax(t, -1)[:, None, None], 1)[:, 0]
    out = jnp.zeros_like(p)
    for t_code, v in options.items():
        out = jnp.where((gtype == int(t_code))[..., None], v, out)
    return out / jnp.maximum(jnp.linalg.norm(out, axis=-1, keepdims=True), 1e-12)


# --- casting -----------------------------------------------------------------------------
