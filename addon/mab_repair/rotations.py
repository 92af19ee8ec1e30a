"""Vectorised rotation conversions in Blender's conventions (numpy only, no bpy).

Blender's Euler order names the axes in the order they are applied: 'XYZ' is the matrix
Rz @ Ry @ Rx. Quaternions are (w, x, y, z). Every function takes arrays of any leading shape, so
a whole take converts in one call instead of one mathutils call per key (which is what makes a
10,000-frame repair fit in its time budget).
"""

import numpy as np

EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
_AXIS = {"X": 0, "Y": 1, "Z": 2}


def normalize(q):
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    # A zero quaternion (an unset curve) acts as no rotation, as Blender treats it.
    out = np.where(n > 1e-12, q / np.where(n > 1e-12, n, 1.0), 0.0)
    out[..., 0] = np.where(n[..., 0] > 1e-12, out[..., 0], 1.0)
    return out


def multiply(a, b):
    """Hamilton product a * b (apply b first, then a)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        axis=-1,
    )


def conjugate(q):
    q = np.array(q, dtype=np.float64)
    q[..., 1:] *= -1.0
    return q


def rotate(q, v):
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def from_axis(axis, angle):
    angle = np.asarray(angle, dtype=np.float64)
    q = np.zeros(angle.shape + (4,))
    q[..., 0] = np.cos(angle * 0.5)
    q[..., 1 + axis] = np.sin(angle * 0.5)
    return q


def from_euler(angles, order):
    """Euler angles (..., 3) in radians, indexed x, y, z, to quaternions."""
    angles = np.asarray(angles)
    if angles.dtype != np.float32:
        angles = angles.astype(np.float64)
    return np.stack(from_euler_split(angles[..., 0], angles[..., 1], angles[..., 2], order),
                    axis=-1)


def from_euler_split(x, y, z, order):
    """(w, x, y, z) quaternion components from x, y, z angle arrays of one shape.

    The closed form of q_k * q_j * q_i (axes i, j, k in application order, P = +1 for an even
    permutation of xyz): one pass over the arrays, which matters for a 10,000-frame take. Taking
    the angles as separate (contiguous) arrays spares strided access; float32 angles (keys as
    Blender stores them) are computed in float32, as exact as the keys and twice as fast.
    """
    dtype = np.float32 if all(np.asarray(a).dtype == np.float32 for a in (x, y, z)) \
        else np.float64
    ang = [np.asarray(a, dtype=dtype) for a in (x, y, z)]
    i, j, k = (_AXIS[c] for c in order)
    p = dtype(_parity(order))
    half = [np.multiply(ang[a], dtype(0.5)) for a in (i, j, k)]
    ci, cj, ck = (np.cos(h) for h in half)
    si, sj, sk = (np.sin(h, out=h) for h in half)
    ckcj = ck * cj
    sksj = sk * sj
    skcj = np.multiply(sk, cj, out=cj)
    cksj = np.multiply(ck, sj, out=ck)
    out = [None] * 4
    out[0] = ckcj * ci
    out[0] += p * sksj * si
    out[1 + i] = ckcj * si
    out[1 + i] -= p * sksj * ci
    out[1 + j] = cksj * ci
    out[1 + j] += p * skcj * si
    out[1 + k] = skcj * ci
    out[1 + k] -= p * cksj * si
    return tuple(out)


def to_matrix(q):
    q = normalize(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - w * z)
    m[..., 0, 2] = 2 * (x * z + w * y)
    m[..., 1, 0] = 2 * (x * y + w * z)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - w * x)
    m[..., 2, 0] = 2 * (x * z - w * y)
    m[..., 2, 1] = 2 * (y * z + w * x)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def from_matrix(m):
    """Rotation matrices (..., 3, 3) to unit quaternions with w >= 0."""
    m = np.asarray(m, dtype=np.float64)
    # Shepperd's method: pick the largest of the four candidates so the division is stable.
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cand = np.stack(
        (tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]), axis=-1
    )
    pick = np.argmax(cand, axis=-1)
    q = np.empty(m.shape[:-2] + (4,))
    s0 = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2
    s1 = np.sqrt(np.maximum(1.0 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], 1e-300)) * 2
    s2 = np.sqrt(np.maximum(1.0 + m[..., 1, 1] - m[..., 0, 0] - m[..., 2, 2], 1e-300)) * 2
    s3 = np.sqrt(np.maximum(1.0 + m[..., 2, 2] - m[..., 0, 0] - m[..., 1, 1], 1e-300)) * 2
    options = (
        (0.25 * s0, (m[..., 2, 1] - m[..., 1, 2]) / s0, (m[..., 0, 2] - m[..., 2, 0]) / s0,
         (m[..., 1, 0] - m[..., 0, 1]) / s0),
        ((m[..., 2, 1] - m[..., 1, 2]) / s1, 0.25 * s1, (m[..., 0, 1] + m[..., 1, 0]) / s1,
         (m[..., 0, 2] + m[..., 2, 0]) / s1),
        ((m[..., 0, 2] - m[..., 2, 0]) / s2, (m[..., 0, 1] + m[..., 1, 0]) / s2, 0.25 * s2,
         (m[..., 1, 2] + m[..., 2, 1]) / s2),
        ((m[..., 1, 0] - m[..., 0, 1]) / s3, (m[..., 0, 2] + m[..., 2, 0]) / s3,
         (m[..., 1, 2] + m[..., 2, 1]) / s3, 0.25 * s3),
    )
    for k, opt in enumerate(options):
        sel = pick == k
        for c in range(4):
            q[..., c] = np.where(sel, opt[c], q[..., c] if k else 0.0)
    q = normalize(q)
    return np.where(q[..., :1] < 0, -q, q)


def _parity(order):
    i, j, k = (_AXIS[c] for c in order)
    return 1.0 if (j - i) % 3 == 1 else -1.0


def to_euler_pair(q, order):
    """Both Euler solutions (..., 3) of each quaternion, angles indexed x, y, z.

    The second solution is (a + pi, pi - b, c + pi) in application order; both describe the same
    rotation, and which one continues a curve smoothly depends on its neighbours.
    """
    m = to_matrix(q)
    i, j, k = (_AXIS[c] for c in order)
    s = _parity(order)
    a = np.arctan2(s * m[..., k, j], m[..., k, k])
    b = np.arctan2(-s * m[..., k, i], np.hypot(m[..., i, i], m[..., j, i]))
    c = np.arctan2(s * m[..., j, i], m[..., i, i])
    first = np.empty(m.shape[:-2] + (3,))
    first[..., i], first[..., j], first[..., k] = a, b, c
    second = np.empty_like(first)
    second[..., i] = a + np.pi
    second[..., j] = np.pi - b
    second[..., k] = c + np.pi
    return first, second


def wrap_near(angles, reference):
    """Add multiples of 2*pi to each angle so it lies within pi of its reference."""
    return angles + 2 * np.pi * np.round((reference - angles) / (2 * np.pi))


def to_euler_near(q, order, reference):
    """Euler angles (..., 3) for q, choosing for each the solution nearest to `reference`.

    `reference` (same shape) is what the curve is expected to hold there (in practice the
    interpolation of the keys around a repaired range), so written keys continue the curve
    without 360-degree jumps or flips to the twin solution.
    """
    first, second = to_euler_pair(q, order)
    first = wrap_near(first, reference)
    second = wrap_near(second, reference)
    d1 = np.sum((first - reference) ** 2, axis=-1, keepdims=True)
    d2 = np.sum((second - reference) ** 2, axis=-1, keepdims=True)
    return np.where(d2 < d1, second, first)


def unwrap_along(angles, axis=0, start=None):
    """Remove 2*pi steps between neighbours along `axis`, anchored to `start` if given."""
    out = np.unwrap(angles, axis=axis)
    if start is not None:
        first = np.take(out, [0], axis=axis)
        out = out + 2 * np.pi * np.round((np.expand_dims(start, axis) - first) / (2 * np.pi))
    return out


def from_axis_angle(aa):
    """Blender axis-angle (angle, x, y, z) to quaternions."""
    aa = np.asarray(aa, dtype=np.float64)
    angle = aa[..., 0]
    axis = aa[..., 1:]
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    axis = np.where(n > 1e-12, axis / np.where(n > 1e-12, n, 1.0), np.array([0.0, 1.0, 0.0]))
    q = np.empty(aa.shape[:-1] + (4,))
    q[..., 0] = np.cos(angle * 0.5)
    q[..., 1:] = axis * np.sin(angle * 0.5)[..., None]
    return q


def to_axis_angle(q):
    q = normalize(q)
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1)
    angle = 2 * np.arctan2(s, q[..., 0])
    axis = np.where(
        (s > 1e-12)[..., None], q[..., 1:] / np.where(s > 1e-12, s, 1.0)[..., None],
        np.array([0.0, 1.0, 0.0]),
    )
    out = np.empty(q.shape[:-1] + (4,))
    out[..., 0] = angle
    out[..., 1:] = axis
    return out


def align_signs(q, reference):
    """Flip each quaternion to the hemisphere of its reference (q and -q are one rotation, but
    interpolating a curve between them swings through a full turn)."""
    dot = np.sum(q * reference, axis=-1, keepdims=True)
    return np.where(dot < 0, -q, q)
