"""Joints looked for again during training, in the frames of the model being trained.

The chain estimate (:mod:`.chain_init`) places each joint in frames built from its own first
axes, which are a degree or two off; a small part far down the tree (a finger on a hand)
is smeared over more than its own size in them, and its joint is reported unobserved. After
part of the budget the model's axes are refined by gradient descent (to hundredths of a
degree on the built-in arms); :func:`rediscover` then builds the frames from the model's part
poses, runs :func:`.chain_init.find_unobserved_joints` on the same clouds as the estimate, and
adds what it finds to the model (:meth:`selfmodel.model.fast.FastSDFNet.add_found_joints`).
"""

from __future__ import annotations

import numpy as np
import torch

from ..normalizer import Normalizer
from .chain_init import ChainInitConfig, FoundJoints, chain_clouds, find_unobserved_joints


@torch.no_grad()
def part_frames(model, normalizer: Normalizer, q_rad: np.ndarray, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Per pose (n, dof) and joint, the model's map from world metres to the home coordinates
    (metres, q = 0) of the part right after that joint: rotations (n, dof, 3, 3), translations (n, dof, 3)."""
    dev = next(model.parameters()).device
    c, s = np.asarray(normalizer.center_m, np.float64), float(normalizer.metres_per_unit)
    Rs, ts = [], []
    for a in range(0, len(q_rad), chunk):
        qn = torch.as_tensor(normalizer.joints_to_net(np.asarray(q_rad[a : a + chunk], np.float64)), dtype=torch.float32, device=dev)
        R, t = model.kinematic(qn)  # part -> world, network units; part 0 is the base
        R = R[:, 1:].double().cpu().numpy()
        t = t[:, 1:].double().cpu().numpy()
        Rt = np.swapaxes(R, -1, -2)
        # x_home = c + (R^T ((x - c) / s - t)) s = R^T x + c - R^T c - s R^T t
        Rs.append(Rt)
        ts.append(c - np.einsum("nkij,j->nki", Rt, c) - s * np.einsum("nkij,nkj->nki", Rt, t))
    return np.concatenate(Rs), np.concatenate(ts)


def rediscover(model, ds, train_idx: np.ndarray, normalizer: Normalizer, cfg: ChainInitConfig = ChainInitConfig(),
               seed: int = 0) -> tuple[FoundJoints, dict] | None:
    """Look again for the model's unobserved joints in its own frames; add the ones found to
    the model, and let their parents give up the regions the new parts sweep
    (:meth:`~selfmodel.model.fast.FastSDFNet.hand_over`: otherwise a part trained with the new
    part's points keeps them). Returns what was found and the hand-over's report per joint;
    None when there is nothing to look for (or no learned tree)."""
    if model.cfg.kinematics != "chain" or bool(model.chain.observed.all()):
        return None
    ch = model.chain
    Y, Qc, X, Qs = chain_clouds(ds, train_idx, cfg, seed)
    found = find_unobserved_joints(Y, Qc, X, Qs, part_frames(model, normalizer, Qc), part_frames(model, normalizer, Qs),
                                   ch.parent.cpu().numpy(), ch.prismatic.cpu().numpy(), ch.observed.cpu().numpy(),
                                   ch.axis.detach().double().cpu().numpy(),
                                   normalizer.points_to_world(ch.point.detach().double().cpu().numpy()), cfg, seed)
    model.add_found_joints(found, normalizer)
    return found, model.hand_over(found.joints, normalizer, seed=seed)
