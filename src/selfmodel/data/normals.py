"""Orienting the estimated normals of a cloud out of the body, without a viewpoint
(:func:`orient_outward`): what every ingest of clouds uses when neither normals nor the
place they were seen from are given (files, bags and arrays alike)."""

from __future__ import annotations

import numpy as np

#: How far the rays of :func:`orient_outward` look for the far side of a part, metres.
RAY_LENGTH_M = 0.2
#: Distinct points whose normals :func:`orient_outward` orients by rays (the rest follow).
MAX_ORIENTED_POINTS = 2048


def orient_outward(
    points_m: np.ndarray,
    normals: np.ndarray,
    ray_m: float = RAY_LENGTH_M,
    k: int = 16,
    max_points: int = MAX_ORIENTED_POINTS,
) -> np.ndarray:
    """The unit normals (N, 3) of a cloud (N, 3), each flipped to point out of the body.

    From each point a ray is marched along +n and along -n, in steps of a ball radius of
    1.5 times the median point spacing, for up to ``ray_m`` metres; the normal takes the side
    whose ray meets the cloud later (or never): from inside, a ray meets the far side of the
    part. Points whose two rays tie (both meet nothing, as under an unobserved face) take the
    orientation of their decided neighbours among the ``k`` nearest, spreading until nothing
    changes; the rest keep their given sign. Beyond ``max_points`` distinct points, a seeded
    subset is oriented so and every other point agrees with its nearest oriented neighbours.
    Needs no viewpoint, unlike flipping away from the centroid, which is wrong wherever the
    body is not convex (an arm: about a third of the normals)."""
    from scipy.spatial import cKDTree

    unique, first, inverse = np.unique(
        np.asarray(points_m, dtype=np.float64), axis=0, return_index=True, return_inverse=True
    )
    inverse = inverse.reshape(-1)
    n_out = np.asarray(normals, dtype=np.float64)[first].copy()
    if len(unique) <= max_points:
        return _orient_by_rays(unique, n_out, ray_m, k)[inverse]
    sub = np.random.default_rng(0).choice(len(unique), max_points, replace=False)
    n_out[sub] = _orient_by_rays(unique[sub], n_out[sub], ray_m, k)
    rest = np.setdiff1d(np.arange(len(unique)), sub)
    _, nb = cKDTree(unique[sub]).query(unique[rest], k=min(4, max_points))
    agree = np.einsum("nd,nkd->n", n_out[rest], n_out[sub][nb.reshape(len(rest), -1)])
    n_out[rest[agree < 0]] *= -1
    return n_out[inverse]


def _orient_by_rays(p_m: np.ndarray, normals: np.ndarray, ray_m: float, k: int) -> np.ndarray:
    """:func:`orient_outward` on distinct points (M, 3) with normals (M, 3)."""
    from scipy.spatial import cKDTree

    n_out = normals.copy()
    if len(p_m) < 3:
        return n_out
    tree = cKDTree(p_m)
    dist, nb = tree.query(p_m, k=min(k, len(p_m)))
    radius = 1.5 * float(np.median(dist[:, 1]))
    hit_m = np.full((2, len(p_m)), np.inf)
    for side, sign in enumerate((1.0, -1.0)):
        for t in np.arange(2 * radius, ray_m, radius)[::-1]:
            hit = tree.query_ball_point(p_m + sign * t * n_out, radius, return_length=True) > 0
            hit_m[side, hit] = t
    n_out[hit_m[0] < hit_m[1]] *= -1
    decided = hit_m[0] != hit_m[1]
    nb = nb[:, 1:]
    while not decided.all():
        todo = np.flatnonzero(~decided)
        votes = decided[nb[todo]]
        reached = votes.any(axis=1)
        if not reached.any():
            break
        agree = np.einsum("nd,nkd->nk", n_out[todo], n_out[nb[todo]]) * votes
        todo, agree = todo[reached], agree[reached].sum(axis=1)
        n_out[todo[agree < 0]] *= -1
        decided[todo] = True
    return n_out


__all__ = ["MAX_ORIENTED_POINTS", "RAY_LENGTH_M", "orient_outward"]
