"""The kinematic-chain estimate recovers known axes from synthetic articulated clouds."""

from __future__ import annotations

import numpy as np
import pytest

from selfmodel.errors import SelfModelError
from selfmodel.train.chain_init import ChainInitConfig, estimate_chain, rotation_about


def _box_points(rng, centre, half, n):
    """n points on the surface of an axis-aligned box."""
    p = rng.uniform(-1, 1, (n, 3))
    face = rng.integers(0, 3, n)
    p[np.arange(n), face] = np.sign(p[np.arange(n), face] + 1e-9)
    return np.asarray(centre) + p * np.asarray(half)


def _chain_clouds(rng, q, axes, points, parts):
    """Each pose's cloud: part k moved by joints 1..k (product of exponentials, home = q 0). A
    part given as a function of ``rng`` is sampled anew in every pose (a camera sees other
    points of a surface in every pose)."""
    clouds = []
    for qi in q:
        pts = [parts[0]]
        R, t = np.eye(3), np.zeros(3)
        for k, (a, p) in enumerate(zip(axes, points)):
            Rj = rotation_about(a, np.array([qi[k]]))[0]
            tj = p - Rj @ p
            R, t = R @ Rj, R @ tj + t
            part = parts[k + 1](rng) if callable(parts[k + 1]) else parts[k + 1]
            pts.append(part @ R.T + t)
        clouds.append(np.concatenate(pts))
    return np.stack(clouds)


def test_two_joint_arm_axes_and_points():
    rng = np.random.default_rng(0)
    axes = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    points = np.array([[0.0, 0.0, 0.1], [0.02, 0.0, 0.2]])
    parts = [_box_points(rng, (0, 0, 0.05), (0.06, 0.06, 0.05), 400),   # static base
             _box_points(rng, (0, 0, 0.15), (0.03, 0.03, 0.05), 200),   # turret
             _box_points(rng, (0.15, 0, 0.2), (0.13, 0.02, 0.02), 400)]  # arm, out along +x
    q = rng.uniform([-2.5, -1.2], [2.5, 1.2], (600, 2))
    clouds = _chain_clouds(rng, q, axes, points, parts)
    est = estimate_chain(clouds, q, clouds[:150], q[:150], ChainInitConfig())
    for j in range(2):
        # 1 cm voxels on 10-30 cm links resolve ~2 deg; training refines the rest
        assert np.degrees(np.arccos(np.clip(est.axes[j] @ axes[j], -1, 1))) < 2.5, est.axes
        # the estimated point lies on the true axis line (within 1 cm)
        d = est.points_m[j] - points[j]
        assert np.linalg.norm(d - (d @ axes[j]) * axes[j]) < 0.01, est.points_m
    # the arm's part is centred out along +x, the base at the origin
    assert est.part_centres_m[2][0] > 0.08 and abs(est.part_centres_m[0][0]) < 0.02


def test_too_few_poses_is_one_clear_error():
    rng = np.random.default_rng(1)
    q = rng.uniform(-1, 1, (10, 3))
    with pytest.raises(SelfModelError, match="too few poses"):
        estimate_chain(rng.normal(size=(10, 50, 3)), q, rng.normal(size=(10, 50, 3)), q)


def _cylinder_points(rng, centre, axis, radius, half_length, n):
    """n points on a closed cylinder about ``axis`` through ``centre``."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    t = rng.uniform(0, 2 * np.pi, n)
    h = rng.uniform(-half_length, half_length, n)
    r = np.where(rng.uniform(size=n) < 0.8, radius, radius * np.sqrt(rng.uniform(size=n)))
    h = np.where(r < radius, np.sign(h) * half_length, h)  # caps
    return np.asarray(centre) + h[:, None] * a + r[:, None] * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * v)


def test_tilted_axes_and_an_invisible_flange_joint():
    """Axes that are not world axes are found by the regression and the tilt search; the last
    joint turns a cylinder about its own axis: nothing the cameras see moves with it, so it is
    reported unobserved (not guessed), and its part explains nothing."""
    rng = np.random.default_rng(2)
    a0 = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    a1 = np.array([0.1, 1.0, 0.15]) / np.linalg.norm([0.1, 1.0, 0.15])
    a2 = np.array([1.0, 0.0, 0.0])   # along the arm
    axes = np.array([a0, a1, a2])
    points = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.2], [0.0, 0.0, 0.2]])
    parts = [_box_points(rng, (0, 0, 0.05), (0.06, 0.06, 0.05), 400),
             _box_points(rng, (0, 0, 0.15), (0.03, 0.03, 0.05), 200),
             _box_points(rng, (0.12, 0, 0.2), (0.1, 0.02, 0.03), 400),
             # the flange, a cylinder turned about its own axis: other points of it in every pose
             lambda r: _cylinder_points(r, (0.25, 0, 0.2), a2, 0.03, 0.02, 300)]
    q = rng.uniform([-2.5, -1.2, -3.0], [2.5, 1.2, 3.0], (800, 3))
    clouds = _chain_clouds(rng, q, axes, points, parts)
    est = estimate_chain(clouds, q, clouds[:200], q[:200], ChainInitConfig())
    assert est.parents.tolist()[:2] == [-1, 0] and not est.prismatic.any()
    for j in range(2):
        assert np.degrees(np.arccos(np.clip(abs(est.axes[j] @ axes[j]), -1, 1))) < 2.5, est.axes
        d = est.points_m[j] - points[j]
        assert np.linalg.norm(d - (d @ axes[j]) * axes[j]) < 0.01, est.points_m
    assert est.observed.tolist() == [True, True, False]
    assert est.part_radii_m[3] == 0.0
    # told to assume the serial chain: the same axes (the flange's is not in the data: the
    # cylinder is the same in every pose whatever it turns about)
    chain = estimate_chain(clouds, q, clouds[:200], q[:200], ChainInitConfig(structure="chain"))
    for j in range(2):
        assert np.degrees(np.arccos(np.clip(abs(chain.axes[j] @ axes[j]), -1, 1))) < 2.5, chain.axes


def _tree_poses(qi, parents, prismatic, axes, points):
    """Every part's pose (R, t) at joints ``qi`` (product of exponentials along its path); -1: the base."""
    T = {-1: (np.eye(3), np.zeros(3))}
    while len(T) <= len(parents):
        for j, p in enumerate(parents):
            if j not in T and p in T:
                R, t = T[p]
                if prismatic[j]:
                    Rj, tj = np.eye(3), axes[j] * qi[j]
                else:
                    Rj = rotation_about(axes[j], np.array([qi[j]]))[0]
                    tj = points[j] - Rj @ points[j]
                T[j] = (R @ Rj, R @ tj + t)
    return T


def _tree_clouds(q, parents, prismatic, axes, points, parts, rng=None):
    """Each pose's cloud of a kinematic tree. A part given as a function of ``rng`` is sampled
    anew in every pose."""
    parts = [(lambda r, x=x: x) if not callable(x) else x for x in parts]
    clouds = []
    for qi in q:
        T = _tree_poses(qi, parents, prismatic, axes, points)
        clouds.append(np.concatenate([parts[0](rng)] + [parts[j + 1](rng) @ T[j][0].T + T[j][1] for j in range(len(parents))]))
    return np.stack(clouds)


def test_a_branched_body_with_a_slide_listed_in_any_order():
    """Two arms on a torso, one ending in a prismatic slide, the joints listed scrambled: every
    joint's parent and type are found, and the axes."""
    rng = np.random.default_rng(0)
    # joint vector: [R_shoulder, L_slide, L_shoulder, R_elbow, L_elbow]
    parents = [-1, 4, -1, 0, 2]
    prismatic = [False, True, False, False, False]
    axes = np.array([[0, 0, 1], [1, 0, 0], [0, 0, 1], [1, 0, 0], [0, 1, 0]], float)
    points = np.array([[-0.1, 0, 0.3], [0.35, 0, 0.3], [0.1, 0, 0.3], [-0.2, 0, 0.3], [0.25, 0, 0.3]])
    parts = [_box_points(rng, (0, 0, 0.15), (0.08, 0.06, 0.15), 500),
             _box_points(rng, (-0.15, 0, 0.3), (0.05, 0.03, 0.03), 250),    # right upper arm
             _box_points(rng, (0.38, 0, 0.3), (0.03, 0.015, 0.015), 150),    # the slide
             _box_points(rng, (0.17, 0, 0.3), (0.07, 0.03, 0.03), 300),     # left upper arm
             _box_points(rng, (-0.28, 0, 0.26), (0.08, 0.02, 0.04), 300),   # right forearm
             _box_points(rng, (0.3, 0, 0.3), (0.05, 0.025, 0.025), 250)]    # left forearm
    lo = np.where(prismatic, -0.04, -1.5)
    q = rng.uniform(lo, -lo, (600, 5))
    clouds = _tree_clouds(q, parents, prismatic, axes, points, parts)
    cfg = ChainInitConfig(screen_points=15000)
    est = estimate_chain(clouds, q, clouds[:150], q[:150], cfg)
    assert est.parents.tolist() == parents
    assert est.prismatic.tolist() == prismatic
    assert est.observed.all()
    for j in range(5):
        assert np.degrees(np.arccos(np.clip(abs(est.axes[j] @ axes[j]), -1, 1))) < 3.0, (j, est.axes)
        if not prismatic[j]:
            d = est.points_m[j] - points[j]
            assert np.linalg.norm(d - (d @ axes[j]) * axes[j]) < 0.01, (j, est.points_m)


def test_a_hand_rolled_about_its_own_downward_axis_with_two_fingers():
    """A wrist that rolls a hand centred on its own axis, the axis pointing down (-z) at home,
    and two fingers sliding on the hand (the panda's hand): the hand's centroid hardly moves
    with the roll, so the regression cannot give the axis' sign, and no positive world axis
    undoes the roll (undoing -z as +z doubles it); the roll and both slides are found."""
    rng = np.random.default_rng(3)
    # joint vector: [turret, finger_a, roll, finger_b]
    parents = [-1, 2, 0, 2]
    prismatic = [False, True, False, True]
    axes = np.array([[0, 0, 1], [0, 1, 0], [0, 0, -1], [0, -1, 0]], float)
    points = np.array([[0, 0, 0.1], [0.2, 0.05, 0.38], [0.2, 0, 0.45], [0.2, -0.05, 0.38]])
    parts = [_box_points(rng, (0, 0, 0.05), (0.06, 0.06, 0.05), 400),      # static base
             _box_points(rng, (0.1, 0, 0.42), (0.12, 0.03, 0.03), 400),     # turret and arm to the wrist
             _box_points(rng, (0.2, 0.05, 0.37), (0.012, 0.01, 0.025), 150),  # finger a
             _box_points(rng, (0.2, 0, 0.42), (0.025, 0.1, 0.02), 350),     # the hand, centred on the roll axis
             _box_points(rng, (0.2, -0.05, 0.37), (0.012, 0.01, 0.025), 150)]  # finger b
    hi = np.array([2.5, 0.04, 2.8, 0.04])
    lo = np.array([-2.5, 0.0, -2.8, 0.0])
    q = rng.uniform(lo, hi, (600, 4))
    clouds = _tree_clouds(q, parents, prismatic, axes, points, parts)
    est = estimate_chain(clouds, q, clouds[:200], q[:200], ChainInitConfig(screen_points=15000))
    assert est.parents.tolist() == parents, est.parents
    assert est.prismatic.tolist() == prismatic
    assert est.observed.all()
    for j in range(4):
        assert np.degrees(np.arccos(np.clip(abs(est.axes[j] @ axes[j]), -1, 1))) < 3.0, (j, est.axes)


def test_a_turret_symmetric_about_its_own_joint_gets_its_own_part(monkeypatch):
    """A round turret (a cylinder about the waist axis, with a small tab) looks static in the
    base's frame too: the greedy growth gives it to the base, and the waist's frame gets
    whatever of the arm lies near the shoulder axis. The final assignment gives every point to
    the frame holding it most still (ties to the frame farther from the base): the turret's
    part sits on the turret, the arm's on the arm."""
    from selfmodel.train import chain_init

    rng = np.random.default_rng(5)
    axes = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    points = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.2]])
    tab = _box_points(rng, (0.04, 0.0, 0.14), (0.01, 0.01, 0.01), 40)
    parts = [_box_points(rng, (0, 0, 0.05), (0.08, 0.06, 0.05), 400),
             lambda r: np.concatenate([_cylinder_points(r, (0, 0, 0.15), (0, 0, 1), 0.03, 0.05, 260), tab]),
             _box_points(rng, (0.12, 0, 0.2), (0.12, 0.02, 0.02), 400)]
    q = rng.uniform([-2.5, -1.5], [2.5, 1.5], (300, 2))
    clouds = _chain_clouds(rng, q, axes, points, parts)
    est = estimate_chain(clouds, q, clouds[:120], q[:120], ChainInitConfig())
    assert est.parents.tolist() == [-1, 0]
    turret = np.array([0.0, 0.0, 0.15])
    assert np.linalg.norm(est.part_centres_m[1] - turret) < 0.02 and est.part_radii_m[1] < 0.06, est.part_centres_m
    assert est.part_centres_m[2][0] > 0.08 and abs(est.part_centres_m[2][2] - 0.2) < 0.02
    # the greedy growth alone leaves the turret's part elsewhere (the control)
    monkeypatch.setattr(chain_init._Estimator, "assign_parts", lambda self: None)
    greedy = estimate_chain(clouds, q, clouds[:120], q[:120], ChainInitConfig())
    assert np.linalg.norm(greedy.part_centres_m[1] - turret) > 0.02 or greedy.part_radii_m[1] > 0.06


def _tree_frames(q, parents, prismatic, axes, points):
    """Per pose and joint, the true map from world points to the home coordinates of the part
    after the joint: the inverse of its pose (rotations (n, dof, 3, 3), translations (n, dof, 3))."""
    n, dof = q.shape
    R_out, t_out = np.zeros((n, dof, 3, 3)), np.zeros((n, dof, 3))
    for i, qi in enumerate(q):
        T = _tree_poses(qi, parents, prismatic, axes, points)
        for j in range(dof):
            R, t = T[j]
            R_out[i, j], t_out[i, j] = R.T, -R.T @ t
    return R_out, t_out


def test_fingers_reported_unobserved_are_found_in_finer_frames():
    """The hand of the test above, its two finger slides reported unobserved (as the first
    estimate does on the panda, whose frames smear its hand): given exact frames for the other
    joints (what training's refined axes give), both slides are found on the hand with their
    axes; a finger that no camera sees stays unobserved (the control)."""
    from selfmodel.train.chain_init import find_unobserved_joints

    rng = np.random.default_rng(3)
    parents = [-1, 2, 0, 2]
    prismatic = [False, True, False, True]
    axes = np.array([[0, 0, 1], [0, 1, 0], [0, 0, -1], [0, -1, 0]], float)
    points = np.array([[0, 0, 0.1], [0.2, 0.05, 0.38], [0.2, 0, 0.45], [0.2, -0.05, 0.38]])
    # every pose sees other points of each surface, as a camera does
    boxes = [((0, 0, 0.05), (0.06, 0.06, 0.05), 400), ((0.1, 0, 0.42), (0.12, 0.03, 0.03), 400),
             ((0.2, 0.05, 0.37), (0.012, 0.01, 0.025), 150), ((0.2, 0, 0.42), (0.025, 0.1, 0.02), 350),
             ((0.2, -0.05, 0.37), (0.012, 0.01, 0.025), 150)]
    parts = [lambda r, b=b: _box_points(r, *b) for b in boxes]
    hi, lo = np.array([2.5, 0.04, 2.8, 0.04]), np.array([-2.5, 0.0, -2.8, 0.0])
    q = rng.uniform(lo, hi, (400, 4))
    frames = _tree_frames(q, parents, prismatic, axes, points)
    observed = np.array([True, False, True, False])
    guess_axes = np.where(observed[:, None], axes, np.array([0.0, 0.0, 1.0]))
    cfg = ChainInitConfig(screen_points=15000)

    def find(clouds):
        return find_unobserved_joints(clouds, q, clouds[:200], q[:200], frames, tuple(a[:200] for a in frames),
                                      [-1, -1, 0, 0], [False] * 4, observed, guess_axes, points, cfg)

    found = find(_tree_clouds(q, parents, prismatic, axes, points, parts, rng))
    assert sorted(found.joints) == [1, 3]
    for i, j in enumerate(found.joints):
        assert found.parents[i] == 2 and found.prismatic[i]
        assert np.degrees(np.arccos(np.clip(found.axes[i] @ axes[j], -1, 1))) < 3.0, (j, found.axes)
        assert found.part_radii_m[i] > 0
    unseen = parts[:4] + [np.zeros((0, 3))]  # finger b: no camera sees it
    control = find(_tree_clouds(q, parents, prismatic, axes, points, unseen, rng))
    assert control.joints == (1,)


def test_a_short_slide_is_not_taken_for_a_turn_about_a_far_line():
    """A finger's short slide (4 cm) is imitated by a turn through 0.04 rad about a line a metre
    away: at the voxels' resolution the two undo the motion equally well, and a turn with its
    extra freedom (a line, not a direction) can score higher on a smeared part. The tie goes
    to the slide, the joint the data show. A genuine turn (a link swinging about its own end,
    through two radians) keeps its type even when a slide scores nearly as well (the control)."""
    from types import SimpleNamespace

    from selfmodel.train.chain_init import _Estimator, _LineSearch, _Voxels

    rng = np.random.default_rng(11)
    cfg = ChainInitConfig()
    vox = _Voxels(cfg.voxel_m)
    est = SimpleNamespace(cfg=cfg, vox=vox)
    # the slide: a small box moved along +y by q metres, q in [0, 0.04]
    q = rng.uniform(0.0, 0.04, 300)
    finger = np.concatenate([_box_points(rng, (0.2, 0.05, 0.37), (0.012, 0.01, 0.025), 40) for _ in q])
    qp = np.repeat(q, 40)
    slide_axis = np.array([0.0, 1.0, 0.0])
    P = finger + qp[:, None] * slide_axis
    # the turn that imitates it: about +z through a line 1 m from the finger along -x, so that
    # turning by q moves the finger by about q metres along +y
    turn_axis, turn_point = np.array([0.0, 0.0, 1.0]), np.array([-0.8, 0.05, 0.0])
    slide_gain = _LineSearch(vox, P, qp, cfg, True, gain_only=True).score(slide_axis, P.mean(0))
    turn_gain = _LineSearch(vox, P, qp, cfg, False, gain_only=True).score(turn_axis, turn_point)
    assert turn_gain > 0.9 * slide_gain  # the premise: the far turn undoes the slide about as well
    slide = (1.0, True, slide_axis, P.mean(0))
    for lead in (1.05, 1.2, 1.6):  # ... and scores higher, on its extra freedom
        assert _Estimator._simpler(est, (lead, False, turn_axis, turn_point), slide, P, qp)[1], lead
    assert not _Estimator._simpler(est, (2.5, False, turn_axis, turn_point), slide, P, qp)[1]  # a clear win stays a turn
    # the control: a 10 cm link swinging about its own end through two radians
    q2 = rng.uniform(-1.0, 1.0, 300)
    link = np.concatenate([_box_points(rng, (0.05, 0.0, 0.3), (0.05, 0.01, 0.01), 40) for _ in q2])
    q2p = np.repeat(q2, 40)
    axis, point = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.3])
    P2 = _undo_turn(link, axis, point, -q2p)
    chosen = _Estimator._simpler(est, (1.0, False, axis, point), (0.95, True, np.array([0.0, 1.0, 0.0]), P2.mean(0)), P2, q2p)
    assert not chosen[1]


def _undo_turn(P, axis, point, q):
    """Points P (M, 3) turned by q (M,) radians about the line (axis, point)."""
    R = rotation_about(axis, q)
    return np.einsum("mij,mj->mi", R, P - point) + point
