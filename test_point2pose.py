"""The paper's claims, one test each: the model (point2pose.py), the data (data.py), the CLIs (train.py,
sample.py). Run: python -m pytest -q test_point2pose.py (-m "not slow": without the trainings, subprocesses
and data builds, in about half a minute)"""
import ast
import contextlib
import copy
import dataclasses
import inspect
import itertools
import json
import math
import os
import pickle
import re
import signal
import subprocess
import sys
import time
import types
import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import data
import point2pose
import sample
import train
from point2pose import (
    Point2Pose, Point2PoseConfig, angular_error, ball_query, ddim_step, ddpm_schedule, cfm_perturb,
    farthest_point_sample, group_patches, knn, matrix_to_rotation_6d, mpjpe, ot_pair, pose_loss,
    rotation_6d_to_matrix, smooth_l1, spatial_partition, SMPL_PARENTS,
)

torch.set_num_threads(1)  # 2 threads on 2 shared cores are many times slower than 1

# A small model for the tests that train; the widths are the only difference from the defaults.
SMALL = dict(G=16, M=8, k1=32, k2=32, d_model=64, k_p=64, gcn_width=32, k_x=32, d_denoiser=64)


def random_rotations(n, g):
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1).view(n, 3, 3)


def clouds(B, N, seed=0, duplicates=False):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(B, N, 3, generator=g)
    if duplicates:                                     # every point appears twice, some three times
        p[:, N // 2:] = p[:, : N - N // 2]
        p[:, -3:] = p[:, :3]
    return p


# ---------------------------------------------------------------------------------------------- geometry

def brute_force_fps(p, n):
    p = p.numpy().astype(np.float32)
    idx, dist = [0], np.full(len(p), np.inf, dtype=np.float32)
    for _ in range(n - 1):
        d = p - p[idx[-1]]
        dist = np.minimum(dist, d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
        idx.append(int(np.argmax(dist)))
    return idx


@pytest.mark.parametrize("duplicates", [False, True])
def test_fps_matches_brute_force_index_sequence(duplicates):
    p = clouds(5, 200, seed=1, duplicates=duplicates)
    got = farthest_point_sample(p, 40)
    for b in range(5):
        assert got[b].tolist() == brute_force_fps(p[b], 40)


def test_fps_raises_when_asked_for_more_points_than_the_cloud_has():
    with pytest.raises(ValueError, match="n=11"):
        farthest_point_sample(torch.rand(2, 10, 3), 11)


def test_fps_rejects_nan_and_wrong_shape():
    p = torch.rand(1, 10, 3)
    p[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        farthest_point_sample(p, 4)
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        farthest_point_sample(torch.rand(10, 3), 4)


@pytest.mark.parametrize("duplicates", [False, True])
def test_knn_matches_full_sort(duplicates):
    p = clouds(3, 120, seed=2, duplicates=duplicates)
    q = p[:, :10] + 0.01
    got = knn(q, p, 7)
    d_all = ((q[:, :, None] - p[:, None]) ** 2).sum(-1)
    full = torch.sort(d_all, dim=-1, stable=True)
    d_got = torch.gather(d_all, 2, got)
    assert torch.equal(d_got, full.values[..., :7])            # the k smallest distances, nearest first
    if not duplicates:                                          # distinct distances: the same indices
        assert torch.equal(got, full.indices[..., :7])
    assert all(len(set(row)) == 7 for row in got.reshape(-1, 7).tolist())


def test_ball_query_takes_first_points_within_radius_in_index_order():
    p = clouds(2, 100, seed=3)
    c = p[:, :5]
    got = ball_query(c, p, 0.3, 8)
    for b in range(2):
        for g in range(5):
            inside = [j for j in range(100) if ((p[b, j] - c[b, g]) ** 2).sum() <= 0.09][:8]
            assert got[b, g].tolist() == inside + [inside[0]] * (8 - len(inside))


def test_group_patches_are_relative_to_fps_centres():
    p = clouds(2, 64, seed=4)
    patches, centres, idx = group_patches(p, 8, 5)
    assert patches.shape == (2, 8, 5, 3) and centres.shape == (2, 8, 3)
    assert torch.equal(idx, farthest_point_sample(p, 8))
    assert torch.allclose(patches[:, :, 0], torch.zeros(2, 8, 3))   # the centre is its own nearest point


def test_f_local_is_the_mini_pointnet_of_each_patch_on_its_points_and_the_patch_max():
    """Point-BERT's mini-PointNet (subsec:method_pc_enc): h = local1(patch / r) per point, then local2([h; max_M h])
    per point, max over the M points, local3; written here with the concatenation the encoder never builds."""
    torch.manual_seed(0)
    enc = point2pose.PointEncoder(Point2PoseConfig(no_global=True))   # F_p = F_local
    p = clouds(2, 64, seed=5)
    h = enc.local1(group_patches(p, enc.cfg.G, enc.cfg.M)[0] / enc.cfg.sa_radius)   # (B, G, M, 64)
    h = torch.cat([h, h.max(2, keepdim=True)[0].expand_as(h)], -1)                 # [h; max_M h] (B, G, M, 128)
    f_local = enc.local3(F.relu(enc.local2(h)).max(2)[0])                           # (B, G, k1)
    assert torch.allclose(enc.features(p)[0], f_local, atol=1e-5)


@pytest.mark.parametrize("model", ["point2pose", "movin"])
def test_set_abstraction_relu_after_the_max_equals_pointnet_pp_relu_per_point_values_and_gradients(model):
    """PointNet++'s SA takes ReLU per point of a ball, then the max; the code takes the max, then ReLU (monotone).
    A copy whose sa1 ends in a per-point ReLU is the SA as written (the later ReLU is then idempotent)."""
    torch.manual_seed(0)
    cfg = Point2PoseConfig(model=model, G=16, M=8, N=64, no_local=True)
    fast = point2pose.build_model(cfg)
    literal = copy.deepcopy(fast)

    def sa1(m):                                                     # the first MLP of the SA, in either model
        return (m.point_encoder if model == "point2pose" else m).sa1

    sa1(literal).append(torch.nn.ReLU())
    points = clouds(8, 64, seed=3).view(2, 4, 64, 3) - 0.5                          # (B, T, N, 3), about 1 m
    history = torch.randn(2, 3, cfg.J, 9, generator=torch.Generator().manual_seed(1))
    outs = [m.point_encoder(points) if model == "point2pose" else m.encode(points, history) for m in (fast, literal)]
    assert torch.allclose(outs[0], outs[1], atol=1e-6)
    for m, out in zip((fast, literal), outs):
        out.square().sum().backward()
    for a, b in zip(sa1(fast).parameters(), sa1(literal).parameters()):
        assert a.grad.abs().sum() > 0 and torch.allclose(a.grad, b.grad, atol=1e-5)


def test_rotation_6d_round_trip():
    R = random_rotations(500, torch.Generator().manual_seed(5))
    assert torch.allclose(rotation_6d_to_matrix(matrix_to_rotation_6d(R)), R, atol=1e-10)


def test_rotation_6d_of_random_vectors_is_a_rotation():
    R = rotation_6d_to_matrix(torch.randn(500, 6, generator=torch.Generator().manual_seed(6)))
    eye = torch.eye(3).expand(500, 3, 3)
    assert torch.allclose(R.transpose(-1, -2) @ R, eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(R), torch.ones(500), atol=1e-5)


def test_spatial_partition_has_root_centripetal_centrifugal_subsets():
    A = spatial_partition(SMPL_PARENTS)
    assert A.shape == (3, 24, 24)
    assert (A[0].diagonal() > 0).all() and (A[0] - torch.diag(A[0].diagonal())).abs().sum() == 0
    for j, p in enumerate(SMPL_PARENTS):
        if p >= 0:
            assert A[1, j, p] > 0 and A[2, p, j] > 0      # parent is centripetal, child centrifugal
    assert (A[1] > 0).sum() == 23 and (A[2] > 0).sum() == 23


# ---------------------------------------------------------------------------------------------- OT

def plan_cost(x0, x1, p):
    return float(((x0[p] - x1) ** 2).sum())


@pytest.mark.parametrize("B", [1, 2, 3, 4, 5, 6])
def test_ot_pair_is_optimal_over_all_permutations(B):
    g = torch.Generator().manual_seed(B)
    for _ in range(5):
        x0, x1 = torch.randn(B, 7, generator=g), torch.randn(B, 7, generator=g)
        p = ot_pair(x0, x1)
        assert sorted(p.tolist()) == list(range(B))
        best = min(plan_cost(x0, x1, list(q)) for q in itertools.permutations(range(B)))
        assert plan_cost(x0, x1, p) == pytest.approx(best, rel=1e-6)



def test_ot_pair_is_optimal_when_one_point_is_nearest_to_every_column():
    """Column reduction then matches one column only; the augmenting paths must do the rest."""
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        x1 = torch.randn(6, 4, generator=g)
        x0 = torch.cat([x1.mean(0, keepdim=True), 5 + torch.randn(5, 4, generator=g)])   # row 0 nearest to all
        x0 = x0[torch.randperm(6, generator=g)]
        p = ot_pair(x0, x1)
        best = min(plan_cost(x0, x1, list(q)) for q in itertools.permutations(range(6)))
        assert sorted(p.tolist()) == list(range(6)) and plan_cost(x0, x1, p) == pytest.approx(best, rel=1e-6)

@pytest.mark.parametrize("B", [4, 7, 8])
def test_ot_pair_is_optimal_on_tied_costs(B):
    """Corners of the unit cube: many plans share the optimal cost, and rows tie for their cheapest column."""
    g = torch.Generator().manual_seed(B)
    perms = np.array(list(itertools.permutations(range(B))))            # (B!, B)
    for _ in range(5):
        x0, x1 = torch.randint(0, 2, (B, 3), generator=g).double(), torch.randint(0, 2, (B, 3), generator=g).double()
        p = ot_pair(x0, x1)
        C = ((x0[:, None] - x1[None]) ** 2).sum(-1).numpy()             # C[a, k]: x0[a] with x1[k]
        assert sorted(p.tolist()) == list(range(B))
        assert C[p.numpy(), np.arange(B)].sum() == C[perms, np.arange(B)].sum(1).min()


def test_ot_pair_is_optimal_and_ends_when_rows_differ_by_rounding_error():
    """Near-identical x0 rows outbid each other for the same column by gaps of ~1e-16 (a price war in the row
    reduction); the assignment must still end (here: within 20 s of this process's CPU time, so that a busy
    machine does not fail it), and be optimal."""
    def hung(*_):
        raise TimeoutError("ot_pair did not end")
    g = torch.Generator().manual_seed(0)
    perms = list(itertools.permutations(range(6)))
    signal.signal(signal.SIGPROF, hung)
    signal.setitimer(signal.ITIMER_PROF, 20)
    try:
        for scale in (1e-16, 1e-13, 1e-10):
            for _ in range(20):
                x0 = torch.randn(1, 5, generator=g, dtype=torch.float64) + scale * torch.randn(6, 5, generator=g, dtype=torch.float64)
                x1 = torch.randn(6, 5, generator=g, dtype=torch.float64)
                p = ot_pair(x0, x1)
                assert sorted(p.tolist()) == list(range(6))
                assert plan_cost(x0, x1, p) <= min(plan_cost(x0, x1, list(q)) for q in perms) + 1e-9
    finally:
        signal.setitimer(signal.ITIMER_PROF, 0)


def test_ot_pair_of_non_finite_points_is_a_permutation():
    x = torch.randn(5, 4)
    x[2, 1] = math.nan
    assert sorted(ot_pair(x, torch.randn(5, 4)).tolist()) == list(range(5))


def test_ot_pair_on_64_has_no_improving_two_swap():
    g = torch.Generator().manual_seed(7)
    x0, x1 = torch.randn(64, 72, generator=g, dtype=torch.float64), torch.randn(64, 72, generator=g, dtype=torch.float64)
    p = ot_pair(x0, x1)
    C = ((x0[:, None] - x1[None]) ** 2).sum(-1)                  # C[a, k]: x0[a] with x1[k]
    cur = C[p, torch.arange(64)]                                 # (64,) cost of each pair
    # pair k takes x0[p[l]] and pair l takes x0[p[k]]: gain = cur[k] + cur[l] - C[p[l], k] - C[p[k], l]
    Cp = C[p]                                                    # Cp[l, k] = C[p[l], k]
    gain = cur[:, None] + cur[None, :] - Cp.T - Cp               # gain[k, l]
    assert gain.max() <= 1e-9
    identity = plan_cost(x0, x1, torch.arange(64))
    assert plan_cost(x0, x1, p) < identity


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ot_pair_on_32_has_no_improving_exchange_cycle(dtype):
    """An exact certificate of optimality at a B that brute force cannot reach: a permutation p is a cheapest
    assignment iff no cycle of columns k_1 -> k_2 -> ... -> k_1, each taking the next one's row, lowers the cost,
    i.e. iff the graph with edges W[k, l] = C[p[l], k] - C[p[k], k] has no negative cycle (Floyd-Warshall)."""
    g = torch.Generator().manual_seed(13)
    normal = [torch.randn(32, 72, generator=g, dtype=dtype) for _ in range(2)]
    corners = [torch.randint(0, 2, (32, 3), generator=g).to(dtype) for _ in range(2)]   # tied costs
    for x0, x1 in (normal, corners):
        p = ot_pair(x0, x1)
        assert sorted(p.tolist()) == list(range(32))
        C = ((x0.double()[:, None] - x1.double()[None]) ** 2).sum(-1)   # C[a, k]: x0[a] with x1[k]
        D = C[p].T - C[p, torch.arange(32)][:, None]                    # W[k, l]: column k takes row p[l]
        for m in range(32):                                             # shortest walks through columns 0..m
            D = torch.minimum(D, D[:, m:m + 1] + D[m:m + 1])
        assert D.diagonal().min() >= -1e-9


# ---------------------------------------------------------------------------------------------- losses, DM, CFM

def test_smooth_l1_equals_torch_with_beta_001():
    g = torch.Generator().manual_seed(8)
    a = torch.randn(1000, generator=g) * 0.02
    b = torch.randn(1000, generator=g) * 0.02
    ref = F.smooth_l1_loss(a, b, reduction="none", beta=0.01)
    assert torch.allclose(smooth_l1(a, b), ref, atol=1e-7)
    d = (a - b).abs()                                           # the paper's constants, eq:smooth_l1
    assert torch.allclose(smooth_l1(a, b), torch.where(d < 0.01, 50 * d * d, d - 0.005), atol=1e-7)


def test_pose_loss_divides_by_J():
    pred, gt = torch.zeros(2, 24, 9), torch.full((2, 24, 9), 1.0)
    assert pose_loss(pred, gt).item() == pytest.approx(9 * (1 - 0.005))


def test_schedule_is_monotone_and_ends_near_noise():
    abar = ddpm_schedule(20)
    assert abar.shape == (21,) and abar[0] == 1
    assert (abar[1:] < abar[:-1]).all()
    assert abar[-1] <= 0.01
    assert ddpm_schedule(20, "linear")[-1] > 0.5               # why the paper's wording is not followed


def test_ddim_step_with_oracle_x0_lands_on_the_previous_marginal():
    g = torch.Generator().manual_seed(9)
    x0, eps = torch.randn(4, 24, 9, generator=g, dtype=torch.float64), torch.randn(4, 24, 9, generator=g, dtype=torch.float64)
    abar = ddpm_schedule(20)
    for i in range(20, 0, -1):
        x_i = abar[i].sqrt() * x0 + (1 - abar[i]).sqrt() * eps
        x_prev = ddim_step(x_i, x0, abar[i], abar[i - 1], eta=0.0, noise=torch.zeros_like(x0))
        target = abar[i - 1].sqrt() * x0 + (1 - abar[i - 1]).sqrt() * eps
        assert torch.allclose(x_prev, target, atol=1e-9)
    assert torch.allclose(x_prev, x0, atol=1e-12)               # the last step (abar_0 = 1) returns x0


def test_ddim_sigma_at_eta_one_is_the_papers_sigma_t():
    x_i, x0 = torch.zeros(1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64)
    a, ap = 0.3, 0.6
    sigma_t = math.sqrt((1 - ap) * (ap - a) / (ap * (1 - a)))
    out = ddim_step(x_i, x0, a, ap, eta=1.0, noise=torch.ones(1, dtype=torch.float64))
    assert out.item() == pytest.approx(sigma_t)


def test_cfm_perturb_returns_the_pairs_ends_at_t0_and_t1():
    g = torch.Generator().manual_seed(10)
    z0, z1, eps = (torch.randn(8, 24, 9, generator=g) for _ in range(3))
    assert torch.equal(cfm_perturb(z0, z1, 0.0, 0.0, eps), z0)
    assert torch.equal(cfm_perturb(z0, z1, 1.0, 0.0, eps), z1)
    assert torch.allclose(cfm_perturb(z0, z1, 0.25, 0.1, eps), 0.25 * z1 + 0.75 * z0 + 0.1 * eps)


def test_training_noise_is_ot_paired_with_the_targets_per_factor():
    """Perturb_OT-CFM at i = 0 with sigma = 0 is the noise Z_0 of (Z_0, Z_I) ~ pi(eps, X^gt): rows of one N(0, I)
    draw of the generator, in the order that pairs them with the batch's poses at least cost, J and R apart."""
    model = Point2Pose(Point2PoseConfig(sigma=0.0, **SMALL))
    g = torch.Generator().manual_seed(11)
    x1 = torch.randn(6, 24, 9, generator=g)
    z0 = model.perturb(x1, torch.zeros(6, dtype=torch.long), torch.Generator().manual_seed(12))
    g = torch.Generator().manual_seed(12)
    draws = [torch.randn(6, 24, 9, generator=g) for _ in range(2)]    # the perturbation's eps and Z_0
    plans = []
    for sl in (slice(0, 3), slice(3, 9)):                       # J and R are paired apart (factorized)
        a, b = z0[..., sl].flatten(1), x1[..., sl].flatten(1)
        match = [(a[:, None] == d[..., sl].flatten(1)[None]).all(-1) for d in draws]   # (6, 6): row r is d's row q
        plan = next(m.int().argmax(1).tolist() for m in match if (m.sum(0) == 1).all() and (m.sum(1) == 1).all())
        best = min(plan_cost(a, b, list(q)) for q in itertools.permutations(range(6)))
        assert plan_cost(a, b, torch.arange(6)) == pytest.approx(best, rel=1e-6)
        plans.append(plan)
    assert plans[0] != plans[1]                                  # here the two factors' plans differ


# ---------------------------------------------------------------------------------------------- metrics

def test_mpjpe_is_mean_joint_distance_in_mm():
    gt = torch.zeros(2, 24, 3)
    pred = gt.clone()
    pred[..., 0] = 0.03
    pred[..., 1] = 0.04
    assert mpjpe(pred, gt) == pytest.approx(50.0)


def test_angular_error_is_mean_geodesic_angle_in_degrees():
    ang = torch.tensor([0.1, 0.5, 1.0, 2.0])
    c, s = ang.cos(), ang.sin()
    z, o = torch.zeros(4), torch.ones(4)
    Rz = torch.stack([c, -s, z, s, c, z, z, z, o], -1).view(4, 3, 3)
    e = angular_error(matrix_to_rotation_6d(Rz), matrix_to_rotation_6d(torch.eye(3).expand(4, 3, 3)))
    assert e == pytest.approx(float(ang.mean()) * 180 / math.pi, rel=1e-4)


# ---------------------------------------------------------------------------------------------- the model

def batch(B, T, N, J=24, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, T, N, 3, generator=g) * 0.3, torch.randn(B, T - 1, J, 9, generator=g) * 0.2,
            torch.randn(B, J, 9, generator=g) * 0.2)


@pytest.mark.parametrize("T", [2, 3, 4])
@pytest.mark.parametrize("N", [32, 256])
def test_shapes_through_encode_denoise_loss_sample(T, N):
    model = Point2Pose(Point2PoseConfig(T=4, **SMALL))
    P, H, X = batch(2, T, N)
    f_px = model.encode(P, H)
    assert f_px.shape == (2, 24, model.cfg.k_p + model.cfg.k_x)
    assert model.denoise(X, f_px, torch.tensor([0, 5])).shape == (2, 24, 9)
    assert model.loss(P, H, X).dim() == 0
    for method in ("dm", "cfm"):
        assert model.sample(P, H, method=method, steps=3).shape == (2, 24, 9)


ABLATIONS = ["no_global", "no_local", "no_temporal_attn", "no_spatial_attn", "no_pose_point",
             "joint_denoiser", "pc_last_frame_only", "regression"]


@pytest.mark.parametrize("flag", ABLATIONS)
def test_every_ablation_builds_trains_one_step_and_samples(flag):
    cfg = Point2PoseConfig(**SMALL, **{flag: True})
    model = Point2Pose(cfg)
    P, H, X = batch(4, 4, 64)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in model.parameters()]
    loss = model.loss(P, H, X)
    loss.backward()
    opt.step()
    assert torch.isfinite(loss)
    assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters()))
    assert model.sample(P, H, steps=2).shape == (4, 24, 9)


def test_ablation_e_ignores_the_pose_history():
    model = Point2Pose(Point2PoseConfig(no_pose_point=True, **SMALL))
    P, H, _ = batch(2, 4, 64)
    assert torch.equal(model.encode(P, H), model.encode(P, torch.randn_like(H)))
    a, b = (model.sample(P, h, generator=torch.Generator().manual_seed(0), steps=2) for h in (H, torch.randn_like(H)))
    assert torch.equal(a, b)                                             # nor through the heading frame


def test_rotation_denoiser_residual_flag_adds_the_noisy_rotations():
    model = Point2Pose(Point2PoseConfig(rotation_residual=True, **SMALL))
    for p in model.denoiser_R.f_w.parameters():
        torch.nn.init.zeros_(p)
    P, H, X = batch(2, 4, 64)
    out = model.denoise(X, model.encode(P, H), 3)
    assert torch.equal(out[..., 3:], X[..., 3:])


def test_denoise_is_the_coordinate_denoiser_then_the_rotation_denoiser_on_its_j_pred():
    """eq:denoising_coord_rotation: J_pred = f_J(J_noisy, F_px, e_i, e_J); R_pred = f_R(R_noisy, J_pred, F_px, e_i,
    e_J), whose keys are f^K_R([J_pred; F_px]) (eq:rotation_attn_qkv); X_pred = [J_pred; R_pred]."""
    from point2pose import embeddings
    model = Point2Pose(Point2PoseConfig(**SMALL))
    P, H, X = batch(3, 4, 64)
    i = torch.tensor([0, 7, 20])
    with torch.no_grad():
        f_px, e = model.encode(P, H), embeddings(i, 24)
        j_pred = model.denoiser_J(X[..., :3], model.denoiser_J.keys(f_px), e)
        r_pred = model.denoiser_R(X[..., 3:], model.denoiser_R.keys(torch.cat([j_pred, f_px], -1)), e)
        assert torch.allclose(model.denoise(X, f_px, i), torch.cat([j_pred, r_pred], -1), atol=1e-6)


@pytest.mark.parametrize("generative", ["dm", "cfm"])
def test_sample_is_the_j_chain_to_its_end_then_the_r_chain_on_its_j_preds(generative):
    """alg:algorithm_inference written out: F_px once; the J chain from J_I ~ N(0, I) to its end by
    eq:dm_inference_perturb_coord (DM) or eq:cfm_inference_perturb (OT-CFM, i = 0 is noise);
    then the R chain the same way, its denoiser at level i reading the J chain's J_pred_i. The output is the last
    level's prediction (DM: abar_0 = 1 makes the last step return it; OT-CFM: the step to t = 1 is not taken).
    The noise is the sampler's own draws, `window_noise`: n per window, J from its first 3 channels, R the last 6."""
    from point2pose import embeddings, window_noise
    model = Point2Pose(Point2PoseConfig(generative=generative, **SMALL)).eval()
    cfg, steps, B = model.cfg, 5, 2
    P, H, _ = batch(B, 4, 64)
    got = model.sample(P, H, generator=torch.Generator().manual_seed(1), steps=steps)
    n = steps + 1 if generative == "dm" else 2 * steps - 1
    noise = window_noise(B, n, cfg.J, torch.Generator().manual_seed(1), "cpu")   # (n, B, J, 9)
    if generative == "dm":                                              # i = I, ..., 0 (a DDIM subsequence)
        levels = torch.linspace(cfg.I, 0, steps + 1).round().long().tolist()
    else:                                                               # i = t I, t = 0, 1/steps, ..., 1
        levels = [k / steps * cfg.I for k in range(steps + 1)]

    def step(x, pred, k, channels):                                   # X_noisy at level k -> level k + 1
        i, i_next = levels[k], levels[k + 1]
        if generative == "dm":
            a, a_prev = float(model.abar[i]), float(model.abar[i_next])
            eps_i = (x - math.sqrt(a) * pred) / math.sqrt(1 - a)
            sigma = cfg.eta * math.sqrt((1 - a_prev) * (a_prev - a) / (a_prev * (1 - a)))
            eps = noise[k + 1][..., channels]
            return math.sqrt(a_prev) * pred + math.sqrt(max(0.0, 1 - a_prev - sigma ** 2)) * eps_i + sigma * eps
        t_next = i_next / cfg.I
        eps, z0 = noise[2 * k + 1][..., channels], noise[2 * k + 2][..., channels]
        return t_next * pred + (1 - t_next) * z0 + cfg.sigma * eps      # Perturb_OT-CFM(X_pred_i, i + 1)

    with torch.no_grad():
        f_px = model.encode(P, H)
        e = [embeddings(torch.full((B,), float(i)), cfg.J) for i in levels[:-1]]
        x, j_preds = noise[0][..., :3], []
        for k in range(steps):                                          # the J chain to its end
            j_preds.append(model.denoiser_J(x, model.denoiser_J.keys(f_px), e[k]))
            if k < steps - 1:
                x = step(x, j_preds[k], k, slice(0, 3))
        x = noise[0][..., 3:]
        for k in range(steps):                                          # then the R chain
            r_pred = model.denoiser_R(x, model.denoiser_R.keys(torch.cat([j_preds[k], f_px], -1)), e[k])
            if k < steps - 1:
                x = step(x, r_pred, k, slice(3, 9))
    assert torch.allclose(got, torch.cat([j_preds[-1], r_pred], -1), atol=1e-5)


def test_history_augmentation_replaces_a_fraction_p_with_noise_and_offsets_the_rest():
    cfg = Point2PoseConfig(history_noise_p=0.25, history_jitter=0.02, **SMALL)
    H = torch.zeros(4000, 3, 24, 9)
    out = train.augment_history(cfg, H, torch.Generator().manual_seed(0))
    replaced = out.abs().amax((1, 2, 3)) > 0.5                 # N(0, 1) noise vs offsets of std <= 0.02
    assert abs(replaced.float().mean().item() - 0.25) < 0.03
    kept = out[~replaced]
    assert torch.allclose(kept[:, 0], kept[:, 2])               # one offset per window: velocity unchanged
    assert 0.005 < kept.std().item() < 0.02
    off = Point2PoseConfig(history_noise_p=0.0, history_jitter=0.0, history_turn_p=0.0, **SMALL)
    assert torch.equal(train.augment_history(off, H + 1.0, torch.Generator().manual_seed(0)), H + 1.0)


def test_rot_z_turns_x_towards_y_and_inverts_with_the_opposite_angle():
    from point2pose import rot_z
    a = torch.tensor([math.pi / 2, 0.3, -2.5])
    assert torch.allclose(rot_z(a[:1])[0] @ torch.tensor([1.0, 0, 0]), torch.tensor([0.0, 1, 0]), atol=1e-6)
    assert torch.allclose(rot_z(a) @ rot_z(-a), torch.eye(3).expand(3, 3, 3), atol=1e-6)
    assert torch.allclose(torch.linalg.det(rot_z(a)), torch.ones(3))


def test_history_turn_turns_a_fraction_p_of_histories_about_z_as_a_whole():
    """history_turn_p: the history of a window turns about z by one uniform angle (all its frames, the
    coordinates and the root's rotation), as a rollout that lost its heading; the rest stays as it was."""
    from point2pose import rot_z, rotate_pose
    cfg = Point2PoseConfig(history_noise_p=0.0, history_jitter=0.0, history_turn_p=0.5, **SMALL)
    g = torch.Generator().manual_seed(0)
    R = random_rotations(2000 * 3 * 24, g).float().view(2000, 3, 24, 3, 3)
    H = torch.cat([torch.randn(2000, 3, 24, 3, generator=g), matrix_to_rotation_6d(R)], -1)
    out = train.augment_history(cfg, H, torch.Generator().manual_seed(1))
    psi = lambda X: torch.atan2(X[:, :, 0, 4], X[:, :, 0, 3])         # (B, T-1) root headings
    turn = (psi(out) - psi(H) + math.pi) % (2 * math.pi) - math.pi     # (B, T-1)
    assert torch.allclose(turn, turn[:, :1].expand_as(turn), atol=1e-4)  # one angle per window
    turned = turn[:, 0].abs() > 1e-4
    assert abs(turned.float().mean().item() - 0.5) < 0.05
    assert abs(turn[turned, 0].abs().mean().item() - math.pi / 2) < 0.15   # |U(-pi, pi)| has mean pi/2
    assert torch.allclose(out, rotate_pose(H, rot_z(turn[:, 0])), atol=1e-4)        # the whole pose turns, joints included


def test_own_error_history_offsets_every_history_frame_by_the_models_error_on_the_window():
    """history_self_p: with probability p a window's history moves, all its frames alike, by u (X_pred - X_gt),
    u ~ U(0, 2), X_pred the model's own sample of the window; p = 0, a model that reads no history, or one whose
    sample is the target, leaves the history as it was."""
    model = Point2Pose(Point2PoseConfig(history_self_p=1.0, **SMALL)).eval()
    P, H, X = batch(6, 4, 64)
    own_error = lambda P, H, X: train.own_error_history(model, P, H, X, torch.Generator().manual_seed(0))
    d = own_error(P, H, X) - H                                          # (B, T-1, J, 9)
    assert torch.allclose(d[:, 0], d[:, 2], atol=1e-6) and d.abs().amax((1, 2, 3)).min() > 0
    model.cfg.history_self_p = 0.0
    assert own_error(P, H, X) is H
    for kw in (dict(no_pose_point=True), dict(regression=True)):          # models that read no history: none
        assert train.own_error_history(Point2Pose(Point2PoseConfig(history_self_p=1.0, **kw, **SMALL)), P, H, X) is H
    model.cfg.history_self_p = 1.0
    err = torch.linspace(-1, 1, 9)                                      # a model off by a known error
    model.sample = lambda points, history, *args, **kwargs: history[:, -1] + err
    d = own_error(P, torch.zeros_like(H), torch.zeros_like(X))          # X_pred - X_gt = err
    u = d[:, 0, 0, -1]                                                  # the last channel is off by +1
    assert torch.allclose(d, u.view(-1, 1, 1, 1) * err, atol=1e-6) and 0 < u.min() and u.max() <= 2
    model.cfg.history_self_p = 0.5                                      # a fraction p of 2000 windows
    u = own_error(P[:1].expand(2000, -1, -1, -1), torch.zeros(2000, 3, 24, 9), torch.zeros(2000, 24, 9))[:, 0, 0, -1]
    assert abs((u > 0).float().mean().item() - 0.5) < 0.05 and abs(u[u > 0].mean().item() - 1) < 0.1
    model.cfg.history_self_p = 1.0
    model.sample = lambda points, history, *args, **kwargs: X[:len(points)]   # no error, no offset
    assert torch.equal(own_error(P, H, X), H)


def test_heading_frame_turns_the_root_to_heading_zero_and_back():
    from point2pose import heading_rotation, rotate_pose
    g = torch.Generator().manual_seed(0)
    R = random_rotations(2 * 3 * 24, g).float().view(2, 3, 24, 3, 3)
    X = torch.cat([torch.randn(2, 3, 24, 3, generator=g), matrix_to_rotation_6d(R)], -1)  # (B, T-1, J, 9)
    Rz = heading_rotation(X[:, -1, 0, 3:])
    Y = rotate_pose(X, Rz)
    assert torch.allclose(Y[:, -1, 0, 4], torch.zeros(2), atol=1e-6) and (Y[:, -1, 0, 3] > 0).all()  # heading 0
    assert torch.allclose(rotation_6d_to_matrix(Y[..., 0, 3:]), Rz[:, None] @ R[:, :, 0], atol=1e-5)
    assert torch.equal(Y[..., 1:, 3:], X[..., 1:, 3:])                  # rotations relative to a parent do not turn
    assert torch.allclose(rotate_pose(Y, Rz.transpose(1, 2)), X, atol=1e-5)


def test_to_heading_frame_turns_clouds_and_history_alike_to_the_last_roots_heading_plus_a_turn():
    """to_heading_frame: one R_z(-(psi + turn)) per window for its clouds and its history, psi the last history
    pose's root heading, so that heading becomes -turn; off without heading_frame and for ablation (e)."""
    from point2pose import heading_rotation, rotate_pose, to_heading_frame
    P, H, _ = batch(3, 4, 64)
    H[..., 3:] = matrix_to_rotation_6d(random_rotations(3 * 3 * 24, torch.Generator().manual_seed(1)).float()).view(3, 3, 24, 6)
    turn = torch.tensor([0.0, 0.5, -3.0])
    p, h, Rz = to_heading_frame(Point2PoseConfig(heading_frame=True, **SMALL), P, H, turn)
    assert torch.allclose(Rz, heading_rotation(H[:, -1, 0, 3:], turn))
    assert torch.allclose(p, torch.einsum("bij,btnj->btni", Rz, P), atol=1e-6) and torch.allclose(h, rotate_pose(H, Rz))
    assert torch.allclose(torch.atan2(h[:, -1, 0, 4], h[:, -1, 0, 3]), -turn, atol=1e-5)
    for off in (dict(heading_frame=False), dict(heading_frame=True, no_pose_point=True)):
        p, h, Rz = to_heading_frame(Point2PoseConfig(**off, **SMALL), P, H, turn)
        assert p is P and h is H and Rz is None


def test_heading_frame_makes_the_prediction_turn_with_the_world():
    """Turning the clouds and the history about z by any angle turns the sampled pose by the same angle."""
    from point2pose import rot_z, rotate_pose
    model = Point2Pose(Point2PoseConfig(heading_frame=True, **SMALL)).eval()
    P, H, _ = batch(3, 4, 64)
    H[..., 3:] = matrix_to_rotation_6d(random_rotations(3 * 3 * 24, torch.Generator().manual_seed(1)).float()).view(3, 3, 24, 6)
    Rz = rot_z(torch.tensor([0.7, -2.0, 3.0]))
    x = model.sample(P, H, generator=torch.Generator().manual_seed(0), steps=3)
    y = model.sample(P @ Rz.transpose(1, 2)[:, None], rotate_pose(H, Rz), generator=torch.Generator().manual_seed(0), steps=3)
    assert torch.allclose(y, rotate_pose(x, Rz), atol=1e-4)
    off = Point2Pose(Point2PoseConfig(heading_frame=False, **SMALL)).eval()
    x = off.sample(P, H, generator=torch.Generator().manual_seed(0), steps=3)
    y = off.sample(P @ Rz.transpose(1, 2)[:, None], rotate_pose(H, Rz), generator=torch.Generator().manual_seed(0), steps=3)
    assert not torch.allclose(y, rotate_pose(x, Rz), atol=1e-2)       # without it the model is not equivariant


def test_embeddings_are_as_written():
    from point2pose import embeddings
    e = embeddings(torch.tensor([7]), 24)
    assert torch.allclose(e[0, 5, :3], torch.tensor([7.0, math.sin(7), math.cos(7)]))
    assert torch.allclose(e[0, 5, 3:], torch.tensor([5.0, math.sin(5), math.cos(5)]))


@pytest.mark.parametrize("bad, message", [
    (lambda P, H: (P[0], H), r"points must be \(B, T, N, 3\) .*, got \(4, 64, 3\)"),
    (lambda P, H: (torch.cat([P, P[:, :1]], 1), torch.cat([H, H[:, :1]], 1)), r"2 <= T <= 4 .*, got \(2, 5, 64, 3\)"),
    (lambda P, H: (P, H[:, :, :20]), r"history must be \(2, 3, 24, 9\) \(B, T-1, J, 9\), got \(2, 3, 20, 9\)"),
    (lambda P, H: (P, H[:, :1]), r"history must be \(2, 3, 24, 9\)"),
    (lambda P, H: (P.index_fill(2, torch.tensor([3]), float("nan")), H), "points contains NaN or inf values"),
    (lambda P, H: (P, H.index_fill(2, torch.tensor([1]), float("inf"))), "history contains NaN or inf values"),
    (lambda P, H: (P[:, :, :4], H), r"N >= max\(M, G\) = 16, got \(2, 4, 4, 3\)"),
])
def test_bad_inputs_raise_clear_errors(bad, message):
    model = Point2Pose(Point2PoseConfig(**SMALL))
    P, H, X = batch(2, 4, 64)
    P, H = bad(P, H)
    with pytest.raises(ValueError, match=message):
        model.loss(P, H, X)


def test_the_configs_defaults_are_the_papers_model_and_the_cpu_preset_lists_its_additions():
    cfg = Point2PoseConfig()
    assert (cfg.T, cfg.N, cfg.J, cfg.I, cfg.lr, cfg.weight_decay, cfg.batch_size, cfg.epochs) == \
        (4, 256, 24, 20, 1e-4, 1e-4, 32, 30)                       # subsec:exp_imple, sec:supp_exp_detail
    assert cfg.rotation_residual and cfg.train_i_closed and cfg.eta == 1   # eq:rotation_attn; i ~ U[0, I]; sigma_t
    assert not (cfg.heading_frame or cfg.history_noise_p or cfg.history_jitter or cfg.history_turn_p or cfg.history_self_p)
    assert train.PRESETS["paper"] == {"epochs": 20} and train.MOVIN_PRESETS["paper"]["epochs"] == 60   # MVPose3D's
    assert train.MOVIN_PRESETS["cpu"]["epochs"] == 3 * train.PRESETS["cpu"]["epochs"]           # its 3 : 1
    cpu = Point2PoseConfig(**train.PRESETS["cpu"])
    differ = {f.name for f in dataclasses.fields(cfg) if getattr(cfg, f.name) != getattr(cpu, f.name)}
    assert differ == set(train.PRESETS["cpu"])


def test_config_rejects_unknown_generative_process():
    with pytest.raises(ValueError, match="^generative must be one of 'dm', 'cfm', got 'gan'$"):
        Point2PoseConfig(generative="gan")


def test_same_seed_same_samples_different_seed_different_samples():
    model = Point2Pose(Point2PoseConfig(**SMALL)).eval()
    P, H, _ = batch(2, 4, 64)
    for method in ("dm", "cfm"):
        a = model.sample(P, H, method=method, generator=torch.Generator().manual_seed(1))
        b = model.sample(P, H, method=method, generator=torch.Generator().manual_seed(1))
        c = model.sample(P, H, method=method, generator=torch.Generator().manual_seed(2))
        assert torch.equal(a, b) and not torch.allclose(a, c)



def windowed_rollout(model, clouds, h0, method, g, T):
    """The rollout the tracker replaces: model.sample on the stacked windows of the centred clouds (B, F, N, 3)."""
    P, hist = clouds - clouds.mean(2, keepdim=True), list(h0.unbind(1))
    for f in range(T - 1, clouds.shape[1]):
        hist.append(model.sample(P[:, f - T + 1:f + 1], torch.stack(hist[-(T - 1):], 1), method=method, generator=g))
    return torch.stack(hist, 1)                                           # (B, F, J, 9)


@pytest.mark.parametrize("extra", [{}, {"heading_frame": False}])
@pytest.mark.parametrize("method", ["dm", "cfm"])
@pytest.mark.parametrize("B,frames", [(1, None), (3, None), (2, 3)])
def test_tracker_reproduces_the_windowed_rollout(extra, method, B, frames):
    cfg = Point2PoseConfig(**{**train.PRESETS["cpu"], **SMALL, "N": 64, "I": 4, "generative": method, **extra})
    heading_frame = cfg.heading_frame
    model = Point2Pose(cfg).eval()
    T = frames or cfg.T
    g = torch.Generator().manual_seed(0)
    clouds = torch.randn(B, 7, 64, 3, generator=g) * 0.4 + torch.tensor([2.0, -1.0, 0.9])   # world frame, N points
    h0 = torch.randn(B, T - 1, cfg.J, 9, generator=g) * 0.3
    ref = windowed_rollout(model, clouds, h0, method, torch.Generator().manual_seed(5), T)
    tracker = point2pose.Point2PoseTracker(model, method, generator=torch.Generator().manual_seed(5), batch=B, frames=frames)
    tracker.reset(h0)
    got = torch.stack([tracker.step(clouds[:, f] if B > 1 else clouds[0, f])[0].view(B, cfg.J, 9) for f in range(7)], 1)
    assert torch.equal(got[:, :T - 1], h0)                                # the initial frames give the initial poses
    assert torch.allclose(got, ref, atol=1e-6, rtol=0)
    if heading_frame:                                                     # the same numbers in the same order
        assert torch.equal(got, ref)


def test_tracker_starts_from_noise_drawn_from_its_generator():
    model = Point2Pose(Point2PoseConfig(**{**SMALL, "N": 64, "I": 2})).eval()
    clouds = torch.randn(1, 6, 64, 3, generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(7)
    noise = torch.randn(3, 24, 9, generator=g)                            # sample.py --init noise
    ref = windowed_rollout(model, clouds, noise[None], "cfm", g, 4)
    tracker = point2pose.Point2PoseTracker(model, generator=torch.Generator().manual_seed(7))
    got = torch.stack([tracker.step(clouds[0, f])[0] for f in range(6)])
    assert torch.equal(got, ref[0])


def test_tracker_streams_advance_apart():
    model = Point2Pose(Point2PoseConfig(**{**SMALL, "N": 64, "regression": True})).eval()   # no noise drawn
    clouds = torch.randn(2, 6, 64, 3, generator=torch.Generator().manual_seed(0))
    h0 = torch.randn(2, 3, 24, 9, generator=torch.Generator().manual_seed(1))
    tracker = point2pose.Point2PoseTracker(model, batch=2)
    tracker.reset(h0)
    got = [tracker.step(clouds[1:, f], streams=[1])[0] for f in range(2)]   # stream 0 joins at frame 2
    got += [tracker.step(torch.stack([clouds[0, f - 2], clouds[1, f]]))[0] for f in range(2, 6)]
    assert tracker.seen.tolist() == [4, 6]
    for b, frames in ((0, range(4)), (1, range(6))):
        alone = point2pose.Point2PoseTracker(model)
        alone.reset(h0[b])
        want = torch.stack([alone.step(clouds[b, f])[0] for f in frames])
        mine = torch.stack([x[-1] for x in got]) if b == 1 else torch.stack([x[0] for x in got[2:]])
        assert torch.allclose(mine, want, atol=1e-6)


def test_tracker_pads_sparse_clouds_and_samples_dense_ones_by_fps():
    model = Point2Pose(Point2PoseConfig(**{**SMALL, "N": 64, "I": 2})).eval()
    g = torch.Generator().manual_seed(1)
    for n in (2, 20, 64, 500):
        cloud = torch.randn(n, 3, generator=g, dtype=torch.float64) + 3
        P = point2pose.sample_cloud(cloud, 64, torch.Generator().manual_seed(0))
        assert P.shape == (64, 3)
        rows = (P[:, None] == cloud[None]).all(-1)                       # (64, n): which point each row is
        assert rows.any(1).all() and rows.any(0).sum() == min(n, 64)      # all kept when sparse, N distinct when dense
        if n > 64:
            assert torch.equal(P, cloud[farthest_point_sample(cloud[None], 64)[0]])
        tracker = point2pose.Point2PoseTracker(model, generator=torch.Generator().manual_seed(0))
        tracker.reset(torch.zeros(24, 9))                                 # no noise drawn: the padding is the first draw
        pose, centre = tracker.step(cloud)
        assert torch.equal(pose, torch.zeros(24, 9)) and torch.allclose(centre.double(), P.mean(0), atol=1e-5)
    with pytest.raises(ValueError, match="n >= 1"):
        tracker.step(torch.zeros(0, 3))
    with pytest.raises(ValueError, match="NaN"):
        tracker.step(torch.full((70, 3), math.nan))


def sample_with_windows_4_to_7_replaced(model, seed=0):
    """Two batches of 8 windows that share windows 0-3, sampled with one generator seed each."""
    (P, H, _), (P2, H2, _) = batch(8, 4, 64), batch(8, 4, 64, seed=1)
    P2, H2 = torch.cat([P[:4], P2[4:]]), torch.cat([H[:4], H2[4:]])
    return [model.sample(p, h, generator=torch.Generator().manual_seed(seed), steps=4) for p, h in ((P, H), (P2, H2))]


@pytest.mark.parametrize("generative", ["dm", "cfm"])
def test_a_windows_prediction_does_not_depend_on_the_other_windows_in_its_batch(generative):
    torch.manual_seed(0)
    model = Point2Pose(Point2PoseConfig(generative=generative, **SMALL)).eval()
    a, b = sample_with_windows_4_to_7_replaced(model)
    assert not torch.equal(a[4:], b[4:])
    assert torch.equal(a[:4], b[:4])


def test_a_windows_noise_does_not_depend_on_the_batch_size():
    from point2pose import window_noise
    a, b = (window_noise(B, 3, 24, torch.Generator().manual_seed(0), "cpu") for B in (8, 5))
    assert a.shape == (3, 8, 24, 9) and torch.equal(a[:, :5], b)
    model = Point2Pose(Point2PoseConfig(**SMALL)).eval()
    P, H, _ = batch(8, 4, 64)
    a, b = (model.sample(P[:B], H[:B], generator=torch.Generator().manual_seed(0), steps=3) for B in (8, 5))
    assert torch.equal(a[:5], b)                                        # nor the sample of its first windows


def overfit(generative, ds, steps=600):
    """One fixed batch of 8 windows of the tiny toy set, the cpu preset's model at the SMALL widths without the
    random turn of its heading frame (a regulariser that would set the loss floor; the history augmentation is
    train.py's and does not run here), AdamW at 2e-3 (a short run)."""
    torch.manual_seed(0)
    model = Point2Pose(Point2PoseConfig(**{**train.PRESETS["cpu"], **SMALL, "generative": generative, "heading_jitter": 0.0}))
    items = [ds[int(k)] for k in np.linspace(0, len(ds) - 1, 8).round()]
    P, H, X = (torch.stack([it[key] for it in items]) for key in ("points", "history", "target"))
    g = torch.Generator().manual_seed(3)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.0)
    losses = []
    for _ in range(steps):
        loss = model.loss(P, H, X, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    model.eval()
    pred = model.sample(P, H, generator=torch.Generator().manual_seed(0))
    return np.mean(losses[:10]), np.mean(losses[-10:]), mpjpe(pred[..., :3], X[..., :3])


@pytest.mark.parametrize("generative", ["dm", "cfm"])
def test_overfitting_one_batch_loss_falls_5x_and_sample_recovers_joints(generative, tiny_train):
    first, last, err = overfit(generative, tiny_train)
    assert last < first / 5, (first, last)
    assert err < 20.0, err


@pytest.mark.parametrize("kw", [dict(generative="cfm"), dict(generative="dm", **train.PRESETS["cpu"]),
                                dict(model="movin")], ids=["cfm", "dm_cpu_preset", "movin"])
def test_the_mean_of_the_losses_and_gradients_of_row_blocks_is_the_whole_batchs(kw):
    model = point2pose.build_model(Point2PoseConfig(**SMALL, **kw))
    P, H, X = batch(8, 4, 64)

    def loss_and_grads(rows):
        model.zero_grad()
        loss = model.loss(P, H, X, generator=torch.Generator().manual_seed(1), rows=rows)
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in model.parameters()]
    whole, halves = loss_and_grads(None), [loss_and_grads(slice(k, k + 4)) for k in (0, 4)]
    assert torch.allclose((halves[0][0] + halves[1][0]) / 2, whole[0], rtol=1e-5)   # OT plan and noise: the batch's
    assert all(torch.allclose((a + b) / 2, g, rtol=1e-4, atol=1e-6) for a, b, g in zip(halves[0][1], halves[1][1], whole[1]))


# ==================================================================================================== data.py

@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def tiny_train(tiny_root):
    return data.ToyMVPose3D("train", T=4, N=64, size="tiny", root=tiny_root, workers=1)


def _rendered_frames(actions=("boxing", "jump_rotate_180", "running_circle"), frame=8, scale=0.5):
    """Frames rendered by each of the four sensors: (sensor, depth, clean depth, body mask, ends, radii)."""
    sub, sensors = data.make_subject(11), data.make_sensors(scale)
    out = []
    for a in actions:
        _, _, P, G = data.make_motion(a, sub, 2, frame + 1)
        ends = data.capsule_ends(P, G, sub["scale"])[frame]
        rng = np.random.default_rng(0)
        for s in sensors:
            out.append((s,) + data.render_depth(s, ends, sub["radii"], rng) + (ends, sub["radii"]))
    return out


# --- skeleton and motions ---------------------------------------------------------------------------------

def test_parents_are_smpl_and_lr_pairs_mirror_names():
    assert data.PARENTS == tuple(point2pose.SMPL_PARENTS) == (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13,
                                                              14, 16, 17, 18, 19, 20, 21)
    assert len(data.JOINT_NAMES) == 24 and len(data.LR_PAIRS) == 9
    for l, r in data.LR_PAIRS:
        assert data.JOINT_NAMES[l].replace("left", "right") == data.JOINT_NAMES[r]
        assert data.PARENTS[l] == data.PARENTS[r] or data.LR_PAIRS.count((data.PARENTS[l], data.PARENTS[r])) == 1


def test_identity_pose_gives_the_rest_skeleton():
    off = data.make_subject(4)["offsets"]
    root = np.array([[0.3, -0.2, 0.9]])
    P = data.forward_kinematics(np.eye(3)[None, None].repeat(24, 1), root, off)[0]
    want = np.zeros((24, 3))
    for j, p in enumerate(data.PARENTS):
        want[j] = root[0] if p < 0 else want[p] + off[j]
    np.testing.assert_allclose(P, want, atol=1e-12)


@pytest.mark.parametrize("action", ["kick", "jump_rotate_180", "running_circle", "sit_to_stand"])
def test_forward_kinematics_keeps_bone_lengths_over_a_whole_motion(action):
    sub = data.make_subject(7)
    _, _, P, _ = data.make_motion(action, sub, 1, 60)
    for j, p in enumerate(data.PARENTS[1:], 1):
        length = np.linalg.norm(P[:, j] - P[:, p], axis=-1)
        np.testing.assert_allclose(length, np.linalg.norm(sub["offsets"][j]), rtol=1e-9)


def test_subjects_span_150_to_195_cm_vary_in_girth_and_proportions_and_test_is_not_a_copy():
    subs = {s: data.make_subject(s) for s in data.TRAIN_SUBJECTS + data.VAL_SUBJECTS + data.TEST_SUBJECTS}
    hs = np.array([v["height"] for v in subs.values()])
    assert hs.min() >= 1.50 and hs.max() <= 1.95 and hs.max() - hs.min() > 0.35
    for s in (1, 17, 43, 46):                                     # exact standing height from the capsules
        lo, hi = data._standing(subs[s]["offsets"], subs[s]["radii"], subs[s]["scale"])
        assert abs((hi - lo)[0] - subs[s]["height"]) < 1e-9
    base = np.array([c[4] for c in data.CAPSULES])
    girth = np.array([v["radii"][0] / v["scale"] / base[0] for v in subs.values()])   # hips, relative to height
    assert girth.min() < 0.8 and girth.max() > 1.2                 # about +-30%
    legs = np.array([np.linalg.norm(v["offsets"][4]) / v["height"] for v in subs.values()])
    assert 1.08 < legs.max() / legs.min() < 1.4                    # limb ratios vary, within about +-8% each
    splits = [set(data.TRAIN_SUBJECTS), set(data.VAL_SUBJECTS), set(data.TEST_SUBJECTS)]
    assert all(not a & b for a, b in itertools.combinations(splits, 2))
    for t in data.VAL_SUBJECTS + data.TEST_SUBJECTS:               # no held-out body equals a training body
        d = min(np.abs(subs[t]["offsets"] - subs[s]["offsets"]).max() for s in data.TRAIN_SUBJECTS)
        assert d > 0.005, (t, d)


def _motion_check(a, sub, take, F=60, radius=1.0):
    R, root, P, G = data.make_motion(a, sub, take, F, radius=radius)
    speed = np.linalg.norm(np.diff(P, axis=0), axis=-1).max() * data.FPS_HZ
    assert speed < 12.0, (a, speed)                                # m/s: no joint teleports between frames
    lo, _ = data._standing(sub["offsets"], sub["radii"], sub["scale"], R)
    contact = lo + root[:, 2]                                      # the lowest body point's height
    assert contact.min() > -1e-9 and contact.min() < 0.05          # never below the floor, and on it
    if a not in data.FLIGHT:
        np.testing.assert_allclose(contact, 0, atol=1e-9)          # no flight phase: on the floor in every frame
    assert np.linalg.norm(root[:, :2], axis=-1).max() <= radius + 1e-9   # inside the studio's capture area
    for j in (4, 5):                                                # knees: flexion only, at most 2.5 rad
        flex = np.arctan2(-R[:, j, 1, 2], R[:, j, 2, 2])            # R = Rx Ry Rz: rx = atan2(-R12, R22)
        assert flex.min() >= -1e-9 and flex.max() <= 2.5 + 1e-9, (a, flex.min(), flex.max())
    for j, sign in ((18, -1), (19, 1)):                             # elbows: flexion only, at most 2.6 rad
        flex = sign * np.arctan2(-R[:, j, 0, 1], R[:, j, 0, 0])     # rz = atan2(-R01, R00)
        assert flex.min() >= -0.05 - 1e-9 and flex.max() <= 2.6 + 1e-9, (a, flex.min(), flex.max())
    for j in range(1, 24):                                          # bone lengths are the subject's
        np.testing.assert_allclose(np.linalg.norm(P[:, j] - P[:, data.PARENTS[j]], axis=-1),
                                   np.linalg.norm(sub["offsets"][j]), rtol=1e-9)
    return R, root, P


@pytest.mark.parametrize("family", data.FAMILIES)
def test_every_family_is_smooth_stays_in_joint_limits_and_on_the_floor(family):
    for sid, take in ((2, 0), (17, 5), (44, 1)):
        _motion_check(family, data.make_subject(sid), take)


def test_takes_of_one_family_vary_in_tempo_amplitude_side_heading_and_path():
    sub = data.make_subject(5)
    X = [_canonical("kick", k, sub, F=60) for k in range(6)]
    within = [_pose_distance(X[0], x) for x in X[1:]]
    assert min(within) > 0.02, within                              # no two takes are the same motion
    kicking = [np.abs(x[:, 7, 2] - x[:, 8, 2]).argmax() for x in X]   # which ankle is raised higher
    sides = {int(np.sign(x[k, 7, 2] - x[k, 8, 2])) for x, k in zip(X, kicking)}
    assert sides == {-1, 1}                                        # left and right kicks both occur
    headings = [data.make_motion("kick", sub, k, 2)[0][0, 0] @ [0, -1.0, 0] for k in range(12)]
    yaw = np.arctan2([h[0] for h in headings], [-h[1] for h in headings])
    assert np.ptp(np.sort(yaw)) > np.pi                            # facing every way, not 4 fixed directions


def test_free_motion_is_band_limited_and_reaches_crouching_and_kneeling():
    low, high, pelvis = 0.0, 0.0, []
    for sid in range(1, 41):
        sub = data.make_subject(sid)
        R, root, P = _motion_check("free_motion", sub, sid, F=90, radius=2.0)
        pelvis.append(root[:, 2].min() / sub["height"] * 1.7)      # as for a 1.70 m subject
        spec = np.abs(np.fft.rfft(P[:, [20, 21, 7, 8]] - P[:, :1], axis=0)) ** 2
        freq = np.fft.rfftfreq(90, 1 / data.FPS_HZ)
        low, high = low + spec[(freq > 0) & (freq <= 2.5)].sum(), high + spec[freq > 3.5].sum()
    assert high < 0.02 * low, high / low                           # the power lies below about 2 Hz
    assert min(pelvis) < 0.5 and np.median(pelvis) > 0.7           # down to a crouch, mostly upright


def test_free_motion_holds_postures_at_the_ends_of_the_torso_and_arm_ranges():
    """Not only the middles of the ranges: one hand above the head while the other is below its shoulder, and
    the spine bent to the side by over 0.3 rad (its three joints as one), each in a good part of the frames."""
    asym, side = [], []
    for sid in range(1, 41):
        R, _, P = _motion_check("free_motion", data.make_subject(sid), sid, F=90)
        up = P[:, [22, 23], 2] > P[:, 15:16, 2]                    # a hand above the head
        down = P[:, [22, 23], 2] < P[:, [16, 17], 2]               # a hand below its shoulder
        asym.append((up[:, 0] & down[:, 1]) | (up[:, 1] & down[:, 0]))
        side.append(np.abs(np.arcsin(np.clip(R[:, [3, 6, 9], 0, 2], -1, 1)).sum(1)) > 0.3)   # R = Rx Ry Rz: ry
    assert np.mean(asym) > 0.2 and np.mean(side) > 0.3, (np.mean(asym), np.mean(side))


def _yaw(R):
    """The root's heading (F,) unwrapped, from local_R (F, J, 3, 3): where its -y (the facing direction) points."""
    f = R[:, 0] @ np.array([0, -1.0, 0])
    return np.unwrap(np.arctan2(f[:, 0], -f[:, 1]))


def _lowest(sub, P, G):
    """(F,) the joint nearest the floor's capsule-bottom, and (F,) that height, per frame."""
    ends = data.capsule_ends(P, G, sub["scale"])                   # (F, C, 2, 3)
    z = ends[..., 2] - sub["radii"][:, None]                        # (F, C, 2)
    c = z.reshape(len(z), -1).argmin(1)
    joint = np.array([data.CAPSULES[i // 2][2 * (i % 2)] for i in c])
    return joint, z.reshape(len(z), -1).min(1)


@pytest.mark.parametrize("family", data.EXTRA_FAMILIES)
def test_the_motions_real_people_make_are_written_inside_the_joint_limits(family):
    """Clipping to the joint limits is a guard, not the motion: before it, no angle goes past a limit by more
    than 0.1 rad (a clipped spin or kneel would freeze in a pose no one makes)."""
    for sid in (3, 21, 44):
        for take in range(4):
            m, _ = data.motion_take(family, data.make_subject(sid), take, 90)
            past = np.maximum(m.A - data._LIMITS[..., 1], data._LIMITS[..., 0] - m.A).max()
            assert past < 0.1, (family, sid, take, past)


def test_a_spin_turns_up_to_1_5_turns_a_second_on_its_feet():
    rates = []
    for sid in (1, 9, 43, 46):
        sub = data.make_subject(sid)
        for take in range(5):
            R, root, P, G = data.make_motion("spin", sub, take, 120)
            rates.append(np.abs(np.diff(_yaw(R))).max() * data.FPS_HZ / (2 * np.pi))
            joint, z = _lowest(sub, P, G)
            assert np.isin(joint, [7, 8, 10, 11]).all(), set(joint) # a foot or ankle is the lowest point
            np.testing.assert_allclose(z, 0, atol=1e-9)             # and it stands on the floor
    assert 1.0 < max(rates) <= 1.55 and min(rates) > 0.5, (min(rates), max(rates))   # turns a second


def test_a_kneel_puts_a_knee_on_the_floor_and_reach_floor_bends_the_torso_far():
    for sid in (2, 30, 43, 46):
        sub = data.make_subject(sid)
        for take in range(4):
            R, root, P, G = data.make_motion("kneel", sub, take, 150)
            joint, z = _lowest(sub, P, G)
            knee = P[:, [4, 5], 2].min(1) - sub["radii"][15]        # the shin capsule's radius at the knee
            assert knee.min() < 0.04, (sid, take, knee.min())       # a knee down on the floor
            assert root[:, 2].min() < 0.4 * sub["height"]           # the pelvis low, as in kneeling
            R, root, P, G = data.make_motion("reach_floor", sub, take, 150)
            up = P[:, 12] - P[:, 0]                                 # pelvis to neck
            lean = np.degrees(np.arccos(up[:, 2] / np.linalg.norm(up, axis=1)))
            assert lean.max() > 60, (sid, take, lean.max())         # the torso far from upright
            assert (P[:, [22, 23], 2].min(1) < P[:, [4, 5], 2].max(1)).any()   # a hand below the knees


def test_jogging_reverses_and_squat_lunge_goes_deep():
    for sid in (4, 44):
        sub = data.make_subject(sid)
        turned = []
        for take in range(4):
            R, root, P, G = data.make_motion("jogging", sub, take, 150, radius=8.0)
            v = np.diff(root[:, :2], axis=0)
            turned.append(np.abs(np.diff(_yaw(R)[[0, -1]])) > 2.5)   # the heading comes about over 5 s
            assert np.linalg.norm(v, axis=1).mean() * data.FPS_HZ > 0.5      # it runs, not in place
            R, root, P, G = data.make_motion("squat_lunge", sub, take, 150)
            assert root[:, 2].min() < 0.4 * sub["height"], (sid, take)   # standing, the pelvis is at 0.53
        assert any(turned)


def test_chained_takes_blend_their_motions_without_a_jump():
    """make_chain: at least three motions in 10 s, each frame's joints, root and angles moving as little from the
    last as inside one motion (no cut), on the floor, inside the limits, and each frame labelled."""
    for sid, take in ((5, 0), (43, 1), (46, 2)):
        sub = data.make_subject(sid)
        fams = data.chain_families("default", "long", take)
        R, root, P, G, label = data.make_chain(sub, take, 300, fams)
        names = [data.FAMILIES[i] for i in dict.fromkeys(label)]
        assert len(names) >= 3 and set(names) <= set(fams), names
        step = np.linalg.norm(np.diff(P, axis=0), axis=-1).max(1) * data.FPS_HZ   # (F-1,) fastest joint, m/s
        assert step.max() < 12.0, step.max()
        assert np.linalg.norm(np.diff(root[:, :2], axis=0), axis=-1).max() * data.FPS_HZ < 4.0   # root m/s
        rot = np.arccos(np.clip((np.einsum("fjab,fjab->fj", R[1:], R[:-1]) - 1) / 2, -1, 1))    # per joint, rad
        assert rot.max() < 0.6, rot.max()                           # no joint snaps to another angle
        lo, _ = data._standing(sub["offsets"], sub["radii"], sub["scale"], R)
        assert (lo + root[:, 2]).min() > -1e-9                      # never below the floor
        assert np.abs(np.diff(root[:, 2])).max() * data.FPS_HZ < 3.0   # the lift blends as well


def test_a_hard_cut_between_two_motions_is_what_the_chain_test_catches():
    """The chain test's bounds fail on two motions put one after the other without a blend."""
    sub = data.make_subject(5)
    R1, _, P1, _ = data.make_motion("kneel", sub, 0, 60)
    R2, _, P2, _ = data.make_motion("spin", sub, 0, 60)
    R = np.concatenate([R1, R2])
    rot = np.arccos(np.clip((np.einsum("fjab,fjab->fj", R[1:], R[:-1]) - 1) / 2, -1, 1))
    assert rot.max() > 0.6


def test_random_sensors_keep_the_body_in_view_and_novel_ones_are_apart():
    sub = data.make_subject(8)
    lo, hi = data.NOVEL_AZIMUTH
    for k in range(16):
        novel = k % 2 == 1
        _, _, P, G = data.make_motion(data.FAMILIES[k], sub, k, 16, radius=2.0)
        ends = data.capsule_ends(P, G, sub["scale"])
        body = data.body_points(ends, sub["radii"])
        rng = np.random.default_rng(k)
        s, noise = data.draw_sensor(rng, body, novel=novel)
        C = s["T_ext"][:3, 3]
        az = np.arctan2(*(C[:2] - body.mean(0)[:2])[::-1]) % (2 * np.pi)
        assert (lo <= az <= hi) == novel and (1.2 <= C[2] <= 1.8 if novel else 2.0 <= C[2] <= 3.0)
        assert np.linalg.norm(C[:2] - body.mean(0)[:2]) >= 1.9 and (np.abs(C[:2]) < 5).all()
        for f in (0, 15):                                          # no body pixel on the image's border
            _, _, mask = data.render_depth(s, ends[f], sub["radii"], rng, **noise)
            assert mask.sum() > 50 and not (mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def _canonical(action, rep, sub, F=90, vary=True):
    """Joints with the root's heading removed (its tilt kept) and the root at the origin."""
    R, _, _, _ = data.make_motion(action, sub, rep, F, vary=vary)
    f = R[:, 0] @ np.array([0, -1.0, 0])                            # facing direction
    yaw = np.arctan2(f[:, 0], -f[:, 1])
    R = R.copy()
    R[:, 0] = data.euler_to_matrix(np.stack([0 * yaw, 0 * yaw, -yaw], -1)) @ R[:, 0]
    return data.forward_kinematics(R, np.zeros((F, 3)), sub["offsets"])


def _pose_distance(A, B):
    """Symmetric chamfer distance between two pose sets (F, J, 3), with MPJPE as the pose metric (m)."""
    d = np.linalg.norm(A[:, None] - B[None], axis=-1).mean(-1)     # (Fa, Fb)
    return 0.5 * (d.min(1).mean() + d.min(0).mean())


def test_the_18_actions_are_distinct():
    """In their plain form (vary=False), two families are at least 3 cm apart per joint, several times the
    sensor noise; the chamfer distance makes the measure independent of timing."""
    assert len(data.ACTIONS) == len(set(data.ACTIONS)) == 18 and data.FAMILIES[18] == "free_motion"
    sub = data.make_subject(1)
    X = [_canonical(a, 0, sub, F=75, vary=False) for a in data.ACTIONS]
    between = min(_pose_distance(X[i], X[j]) for i in range(18) for j in range(i + 1, 18))
    assert between > 0.03, between


# --- rendering and segmentation ----------------------------------------------------------------------------

def test_depth_rendering_is_closest_surface_with_self_occlusion():
    s = data.make_sensors(0.25)[0]
    C = s["T_ext"][:3, 3]
    ends = np.array([[[0, 0, 1.0], [0, 0, 1.0]], [[0, 0, 1.5], [0, 0, 1.5]]])  # two spheres
    toward = C - ends[1, 0]
    ends[1] = ends[0] + 0.5 * toward / np.linalg.norm(toward)      # the second sits in front of the first
    depth, clean, mask = data.render_depth(s, ends, np.array([0.2, 0.1]), np.random.default_rng(0), noise=0,
                                           stray=0, edge=0)
    assert mask.any() and (clean <= s["ref_depth"]).all()
    v, u = np.unravel_index(np.argmin(np.where(mask, clean, np.inf)), clean.shape)
    pz = (ends[1, 0] - C) @ s["T_ext"][:3, :3]                     # near sphere's centre in the sensor frame
    assert abs(clean[v, u] - (pz[2] - 0.1)) < 0.02                 # the nearer sphere hides the farther one


def test_ray_casting_finds_the_first_surface_crossing_of_a_march_along_each_ray():
    """ray_capsules against a brute-force reference: march each ray in 1 mm steps of depth and take the first
    depth at which capsule_sdf turns negative; a third of the pixels of an image, rays that only graze a capsule
    set aside."""
    rng = np.random.default_rng(3)
    s = data.make_sensors(0.25)[1]
    C = s["T_ext"][:3, 3]
    centre = np.array([0.0, 0.0, 1.0])
    ends = centre + rng.normal(0, 0.35, (9, 2, 3))                  # crossing and overlapping capsules
    ends[0, 1] = ends[0, 0]                                         # one of them a sphere
    radii = rng.uniform(0.04, 0.15, 9)
    rays = s["rays"][::3]                                           # every third pixel
    got = data.ray_capsules(C, rays, ends, radii)                   # (R,) depth along the optical axis
    step = 0.001
    z = (ends.reshape(-1, 3) - C) @ s["T_ext"][:3, :3][:, 2]        # the ends' depths: march a little beyond them
    depths = np.arange(z.min() - 0.3, z.max() + 0.3, step)
    want, graze = np.full(len(got), np.inf), np.zeros(len(got), bool)
    for r in range(len(got)):
        sdf = data.capsule_sdf(C + depths[:, None] * rays[r], ends, radii)
        inside = np.flatnonzero(sdf <= 0)
        if len(inside):
            want[r] = depths[inside[0]]
        graze[r] = 0 < sdf.min() < 0.002 or 0 < len(inside) < 5
    ok = ~graze
    assert np.isfinite(want[ok]).sum() > 100 and (~np.isfinite(want[ok])).sum() > 100   # hits and misses both
    assert np.array_equal(np.isfinite(got[ok]), np.isfinite(want[ok]))
    hit = ok & np.isfinite(want)
    assert np.abs(got[hit] - want[hit]).max() < 2 * step


def test_segment_human_recall_at_least_90_and_precision_at_least_98_percent():
    kept, visible, on_body, total = 0, 0, 0, 0
    for s, depth, clean, mask, ends, radii in _rendered_frames():
        P, pix = data.segment_human(depth, s["ref_depth"], s["K"], s["T_ext"], return_pixels=True)
        kept += mask.reshape(-1)[pix].sum()
        visible += mask.sum()
        on_body += (np.abs(data.capsule_sdf(P, ends, radii)) < 0.02).sum()
        total += len(P)
    recall, precision = kept / visible, on_body / total
    assert recall >= 0.90, recall
    assert precision >= 0.98, precision


def test_segment_human_removes_injected_outlier_clusters():
    s, depth, clean, mask, ends, radii = _rendered_frames(("attention",))[0]
    depth = depth.copy()
    vs, us = np.nonzero(mask)
    depth[5:10, 5:10] = 2.0                                        # a blob far from the body in the image
    v0, u0 = vs.min(), int(np.median(us))                          # a blob touching the head, 0.6 m nearer
    depth[v0 - 4:v0 + 1, u0 - 2:u0 + 3] = clean[v0, u0] - 0.6
    P = data.segment_human(depth, s["ref_depth"], s["K"], s["T_ext"])
    assert len(P) > 0.8 * mask.sum()
    assert np.abs(data.capsule_sdf(P, ends, radii)).max() < 0.05   # nothing of either blob survives


def test_dbscan_two_blobs_and_noise():
    rng = np.random.default_rng(0)
    a, b = rng.normal(0, 0.02, (40, 3)), rng.normal(0, 0.02, (30, 3)) + [1, 0, 0]
    noise = np.array([[0.5, 0.5, 0.5], [-1, 1, 0], [2, -1, 1]])
    lab = data.dbscan(np.concatenate([a, b, noise]), eps=0.1, min_samples=5)
    assert (lab[:40] == 0).all() and (lab[40:70] == 1).all() and (lab[70:] == -1).all()


def test_dbscan_chain_and_min_samples_counts_the_point_itself():
    chain = np.c_[np.arange(10) * 0.09, np.zeros(10), np.zeros(10)]
    assert (data.dbscan(chain, eps=0.1, min_samples=3) == 0).all()   # ends are border points of one cluster
    assert (data.dbscan(chain, eps=0.1, min_samples=4) == -1).all()  # no point has 4 within eps
    pair = np.array([[0, 0, 0], [0.05, 0, 0.0]])
    assert (data.dbscan(pair, eps=0.1, min_samples=2) == 0).all()
    assert (data.dbscan(chain * 2, eps=0.1, min_samples=1) == np.arange(10)).all()  # singletons, in order


def test_knn_mean_distance_equals_brute_force_with_outliers_duplicates_and_sparse_parts():
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.normal(0, 0.05, (400, 3)), rng.normal(0, 0.5, (150, 3)),   # dense core, sparse halo
                        rng.uniform(-5, 5, (20, 3)), np.repeat(rng.normal(0, 0.05, (3, 3)), 12, 0)])   # outliers, duplicates
    for k in (1, 8, 20):
        d = np.linalg.norm(x[:, None] - x[None], axis=-1)
        want = np.sort(d, axis=1)[:, 1:k + 1].mean(1)
        np.testing.assert_allclose(data.knn_mean_distance(x, k), want, rtol=1e-12, atol=1e-15)


def test_statistical_outlier_removal_matches_its_definition():
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.normal(0, 0.1, (200, 3)), rng.uniform(-1, 1, (10, 3))])
    k, std_ratio = 8, 1.0
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    mean_k = np.sort(d, axis=1)[:, 1:k + 1].mean(1)                # itself excluded (its distance 0 is first)
    want = mean_k <= mean_k.mean() + std_ratio * mean_k.std(ddof=1)
    np.testing.assert_array_equal(data.statistical_outlier_removal(x, k, std_ratio), want)
    assert want[:200].mean() > 0.9 and want[200:].sum() <= 2       # (an outlier may land inside the blob)


def test_gpc_removes_a_planted_stray_cluster_and_keeps_the_body():
    s, depth, clean, mask, ends, radii = _rendered_frames(("walking_in_place",))[0]
    body = data.segment_human(depth, s["ref_depth"], s["K"], s["T_ext"])
    rng = np.random.default_rng(0)
    stray = rng.normal(0, 0.05, (40, 3)) + body.mean(0) + [1.2, 0.0, 0.3]
    noise = rng.uniform([-2, -2, 0], [2, 2, 2.5], (15, 3))
    keep = data.gpc(np.concatenate([body, stray, noise]))
    assert keep[:len(body)].mean() > 0.97
    assert not keep[len(body):len(body) + 40].any() and keep[len(body) + 40:].mean() < 0.2



def test_gpc_brings_noisy_clouds_back_to_the_body_surface():
    # sec:supp_gpc: "effectively eliminates noisy points"; stray and mixed pixels put raw clouds far off the body
    out = data.gpc_check(n_frames=4)
    assert out["GPC(raw)"][0] < 0.2 * out["raw"][0] and out["GPC(raw)"][1] < 0.5 * out["raw"][1]


def test_gpc_dataset_filters_every_cloud_before_fps_and_caches_the_masks(tiny_root, tiny_train):
    plain = tiny_train
    filtered = data.ToyMVPose3D("train", T=4, N=64, size="tiny", root=tiny_root, gpc=True)
    again = data.ToyMVPose3D("train", T=4, N=64, size="tiny", root=tiny_root, gpc=True)   # from the cache
    for f in range(0, 12, 5):
        c = plain.raw_cloud(0, f)
        np.testing.assert_array_equal(filtered.raw_cloud(0, f), c[data.gpc(c)] if data.gpc(c).any() else c)
    np.testing.assert_array_equal(again._points.numpy(), filtered._points.numpy())
    assert len(filtered) == len(plain)

def test_dataset_items_have_the_documented_shapes(tiny_train):
    ds = tiny_train
    item = ds[0]
    assert item["points"].shape == (4, 64, 3) and item["points"].dtype == torch.float32
    assert item["center"].shape == (4, 3) and item["history"].shape == (3, 24, 9) and item["target"].shape == (24, 9)
    torch.testing.assert_close(item["points"].mean(1), torch.zeros(4, 3), atol=1e-5, rtol=0)
    assert isinstance(item["sequence"], int) and item["action"] in ds.actions and item["frame"] == 3
    assert ds.parents == data.PARENTS and ds.J == 24 and len(ds.actions) == 19 + 8 + 1   # + chained takes
    nxt = ds[1]                                                    # consecutive windows of one sequence
    assert nxt["sequence"] == item["sequence"] and nxt["frame"] == 4
    torch.testing.assert_close(nxt["history"][:2], item["history"][1:])
    torch.testing.assert_close(nxt["history"][2], item["target"])
    seq = ds.sequence(0)
    F = seq["pose"].shape[0]
    assert seq["points"].shape == (F, 64, 3) and seq["center"].shape == (F, 3) and seq["pose"].shape == (F, 24, 9)
    torch.testing.assert_close(seq["pose"][3], item["target"])
    raw = ds.raw_cloud(0, 3)
    assert raw.ndim == 2 and raw.shape[1] == 3 and len(raw) >= 64
    torch.testing.assert_close(item["points"][-1] + item["center"][-1], seq["points"][3] + seq["center"][3])
    assert len(ds) == sum(ds.sequence(k)["pose"].shape[0] - 3 for k in range(ds.num_sequences))


def test_pose_is_root_relative_joints_and_local_6d(tiny_train):
    X = tiny_train.sequence(1)["pose"]                             # (F, J, 9)
    assert torch.all(X[:, 0, :3] == 0)
    R = point2pose.rotation_6d_to_matrix(X[..., 3:])
    torch.testing.assert_close(point2pose.matrix_to_rotation_6d(R), X[..., 3:], atol=1e-5, rtol=0)
    J = tiny_train._joints[tiny_train._start[1]:tiny_train._start[2]]
    P = data.forward_kinematics(R.double().numpy(), J[:, 0], data.make_subject(tiny_train.sequence(1)["subject"])
                                ["offsets"])
    np.testing.assert_allclose(P - P[:, :1], X[..., :3].numpy(), atol=1e-4)  # FK of the 6D gives the joints


def test_splits_have_disjoint_subjects_and_training_never_sees_the_unseen_families(tiny_root, tiny_train):
    ds = {sp: data.ToyMVPose3D(sp, T=4, N=64, size="tiny", root=tiny_root) for sp in data.SPLITS[1:]}
    ds["train"] = tiny_train
    subj = {sp: {d.sequence(k)["subject"] for k in range(d.num_sequences)} for sp, d in ds.items()}
    assert all(subj.values()) and subj["novel_sensor"] == subj["test"]
    for a, b in itertools.combinations(("train", "val", "test"), 2):
        assert not subj[a] & subj[b], (a, b)
    fams = {sp: {d.sequence(k)["action"] for k in range(d.num_sequences)} for sp, d in ds.items()}
    assert not (fams["train"] | fams["val"]) & set(data.UNSEEN_ACTIONS) and fams["test"] & set(data.UNSEEN_ACTIONS)
    novel, test = ds["novel_sensor"], ds["test"]                    # the same takes, another sensor
    names = [test.sequence(k)["name"] for k in range(test.num_sequences)]
    for k in range(novel.num_sequences):
        t = names.index(novel.sequence(k)["name"])
        torch.testing.assert_close(novel.sequence(k)["pose"], test.sequence(t)["pose"])
        assert not np.allclose(novel.sensors[k], test.sensors[t])


def test_the_long_split_is_chained_takes_of_the_test_subjects_some_with_the_unseen_families(tiny_root, tiny_train):
    seen = {m for k in range(tiny_train.num_sequences) for m in tiny_train.sequence(k)["motion"]}
    assert not seen & set(data.UNSEEN_ACTIONS)                      # no training frame
    long = data.ToyMVPose3D("long", T=4, N=64, size="tiny", root=tiny_root)
    subjects = {long.sequence(k)["subject"] for k in range(long.num_sequences)}
    assert subjects <= set(data.TEST_SUBJECTS) and not subjects & set(data.TRAIN_SUBJECTS + data.VAL_SUBJECTS)
    s = long.sequence(0)
    assert s["action"] == data.CHAIN and len(s["motion"]) == len(s["pose"]) and len(set(s["motion"])) >= 2
    default = [tk for tk in data.takes("default") if tk[0] == "long"]
    assert len(default) == 8 and {tk[4] for tk in default} == {10 * data.FPS_HZ}   # 10 s takes
    assert {tk[1] for tk in default} == set(data.TEST_SUBJECTS)
    with_unseen = [tk for tk in default if set(data.chain_families("default", "long", tk[3])) & set(data.UNSEEN_ACTIONS)]
    assert 0 < len(with_unseen) < len(default)                      # some of them, not all
    for split in ("train", "val"):                                 # training and validation chains: seen families only
        assert not set(data.chain_families("default", split, 1)) & set(data.UNSEEN_ACTIONS)
    train = [tk for tk in data.takes("default") if tk[0] == "train" and tk[2] == data.CHAIN]
    assert len(train) >= 10 and all(tk[4] >= 10 * data.FPS_HZ for tk in train)   # training uses long takes too


def test_dataset_is_deterministic_for_a_seed_and_n_changes_without_rebuilding(tiny_root, tiny_train, tmp_path):
    other = data.ToyMVPose3D("train", T=4, N=64, size="tiny", root=str(tmp_path), workers=2)  # a fresh build
    for k in (0, len(other) // 2, len(other) - 1):
        a, b = tiny_train[k], other[k]
        for key in ("points", "center", "history", "target"):
            torch.testing.assert_close(a[key], b[key], atol=0, rtol=0)
    path = [os.path.join(tiny_root, f) for f in os.listdir(tiny_root) if f.endswith("views1_v%d.npz" % data.VERSION)][0]
    mtime = os.path.getmtime(path)
    t0 = time.process_time()                                              # CPU time: a busy machine does not fail it
    ds = data.ToyMVPose3D("train", T=3, N=32, size="tiny", root=tiny_root)
    assert time.process_time() - t0 < 5 and os.path.getmtime(path) == mtime
    assert ds[0]["points"].shape == (3, 32, 3)


def test_frames_with_too_few_points_are_padded_and_counted(tiny_train, tiny_root):
    big = data.ToyMVPose3D("train", T=4, N=512, size="tiny", root=tiny_root)
    sizes = [len(big.raw_cloud(k, f)) for k in range(big.num_sequences) for f in range(len(big.sequence(k)["pose"]))]
    assert big.n_padded == sum(n < 512 for n in sizes) > 0
    assert tiny_train.n_padded == sum(n < 64 for n in sizes)


def test_fused_views_have_more_points(tiny_root, tiny_train):
    four = data.ToyMVPose3D("train", T=4, N=64, views=4, size="tiny", root=tiny_root)
    assert len(four.raw_cloud(0, 0)) > 2 * len(tiny_train.raw_cloud(0, 0))
    torch.testing.assert_close(four.sequence(0)["pose"], tiny_train.sequence(0)["pose"])


# --- the npz loader -----------------------------------------------------------------------------------------

def _npz_arrays(J=24, parents=data.PARENTS, frames=(6, 5), seed=0):
    rng = np.random.default_rng(seed)
    F = sum(frames)
    sizes = rng.integers(40, 90, F)
    R = data.euler_to_matrix(rng.normal(0, 0.3, (F, J, 3)))
    return dict(points=rng.normal(0, 0.3, (sizes.sum(), 3)).astype(np.float32), cloud_sizes=sizes,
                joints=rng.normal(0, 0.5, (F, J, 3)), rotations=R, parents=np.array(parents),
                sequence_ids=np.repeat(np.arange(len(frames)) + 10, frames), subjects=np.full(F, 3),
                actions=np.array(["walk"] * F))


def test_npz_loader_round_trip(tmp_path):
    arr = _npz_arrays()
    path = tmp_path / "real.npz"
    np.savez(path, **arr)
    ds = data.NpzSequences(str(path), T=4, N=32)
    assert ds.num_sequences == 2 and len(ds) == (6 - 3) + (5 - 3) and ds.J == 24 and ds.parents == data.PARENTS
    item = ds[3]                                                   # the first window of the second sequence
    assert item["sequence"] == 1 and item["frame"] == 3 and item["subject"] == 3 and item["action"] == "walk"
    want = np.concatenate([arr["joints"] - arr["joints"][:, :1], data.rotation_6d(arr["rotations"])], -1)
    np.testing.assert_allclose(item["target"].numpy(), want[6 + 3], atol=1e-6)
    np.testing.assert_allclose(ds.raw_cloud(1, 0), arr["points"][arr["cloud_sizes"][:6].sum():][:arr["cloud_sizes"][6]])
    assert item["points"].shape == (4, 32, 3)


def test_npz_loader_takes_the_skeleton_from_the_file_itop_15_joints(tmp_path):
    # ITOP's 15 joints reordered torso first: torso, neck, head, r/l shoulder, r/l elbow, r/l hand, r/l hip,
    # r/l knee, r/l foot
    itop = (-1, 0, 1, 1, 1, 3, 4, 5, 6, 0, 0, 9, 10, 11, 12)
    arr = _npz_arrays(J=15, parents=itop)
    del arr["rotations"]                                           # ITOP has joint positions only
    np.savez(tmp_path / "itop.npz", **arr)
    ds = data.NpzSequences(str(tmp_path / "itop.npz"), T=4, N=16)
    assert ds.J == 15 and ds.parents == itop and ds[0]["target"].shape == (15, 9)
    torch.testing.assert_close(ds.sequence(0)["root"], torch.as_tensor(arr["joints"][:6, 0], dtype=torch.float32))


@pytest.mark.parametrize("break_it, message", [
    (lambda a: a.pop("joints"), "missing key 'joints'"),
    (lambda a: a.update(joints=a["joints"][..., :2]), "'joints' has shape"),
    (lambda a: a["points"].__setitem__((3, 1), np.nan), "'points' contains NaN"),
    (lambda a: a.update(sequence_ids=np.r_[np.zeros(9, int), [1, 1]]), "sequence 1 has 2 frames, fewer than T = 4"),
    (lambda a: a.update(cloud_sizes=a["cloud_sizes"] + 1), "'cloud_sizes' must be >= 1 and sum"),
    (lambda a: a.update(parents=np.r_[-1, 2, np.zeros(22, int)]), "'parents' must be -1"),
    (lambda a: a.update(sequence_ids=np.r_[np.zeros(4, int), np.ones(4, int), np.zeros(3, int)]), "contiguous"),
])
def test_npz_loader_raises_a_clear_error_for_each_malformed_file(tmp_path, break_it, message):
    arr = _npz_arrays()
    break_it(arr)
    np.savez(tmp_path / "bad.npz", **arr)
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        data.NpzSequences(str(tmp_path / "bad.npz"), T=4, N=16)


# --- motion capture in, clouds out ----------------------------------------------------------------------

def _rodrigues(aa):
    """Axis-angle (..., 3) -> rotation matrices, as the exponential of the skew matrix (independent of data.py)."""
    aa = torch.as_tensor(aa, dtype=torch.float64)
    K = torch.zeros(aa.shape[:-1] + (3, 3), dtype=torch.float64)
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -aa[..., 2], aa[..., 1], -aa[..., 0]
    return torch.linalg.matrix_exp(K - K.transpose(-1, -2)).numpy()


def _amass_file(path, F, rate, columns=156, seed=0):
    """An AMASS-layout file of smooth random body rotations, standing up in the z-up world (root Rx(90 deg))."""
    rng = np.random.default_rng(seed)
    t = np.arange(F)[:, None] / rate
    poses = np.zeros((F, columns))
    poses[:, 3:66] = 0.3 * np.sin(2 * np.pi * rng.uniform(0.2, 1.5, 63) * t + rng.uniform(0, 6, 63))
    if columns == 72:
        poses[:, 66:] = 0.2
    poses[:, :3] = [np.pi / 2, 0, 0]
    trans = np.c_[np.linspace(0, 1, F), np.zeros(F), np.full(F, 0.9)]
    np.savez(path, poses=poses, trans=trans, mocap_framerate=np.array(float(rate)))
    return poses, trans


@pytest.mark.parametrize("columns", [72, 156])
def test_amass_file_comes_back_with_the_same_joints_and_its_points_lie_on_the_body(tmp_path, columns):
    poses, trans = _amass_file(tmp_path / "clip.npz", 12, 30, columns)
    out = data.render_amass([str(tmp_path / "clip.npz")], str(tmp_path / "out.npz"), seed=3)
    z = dict(np.load(out))
    sub = data.make_subject(int(z["subjects"][0]))
    C = data.C_SMPL
    G = _rodrigues(poses[:, :72].reshape(-1, 24, 3))               # SMPL's local rotations, its own frames
    if columns != 72:
        G[:, 22:] = np.eye(3)                                      # SMPL-H: the hands keep their rest rotation
    want = np.zeros((12, 24, 3))
    for j, p in enumerate(data.PARENTS):                           # SMPL's forward kinematics, SMPL's offsets
        if p >= 0:
            G[:, j] = G[:, p] @ G[:, j]
            want[:, j] = want[:, p] + G[:, p] @ (C.T @ sub["offsets"][j])
    np.testing.assert_allclose(z["joints"] - z["joints"][:, :1], want, atol=1e-5)
    np.testing.assert_allclose(z["joints"][:, 0, :2].mean(0), 0, atol=1e-5)   # the clip is centred
    np.testing.assert_allclose(z["joints"][:, 0, 0] - z["joints"][0, 0, 0], trans[:, 0], atol=1e-5)
    lo, _ = data._standing(sub["offsets"], sub["radii"], sub["scale"], z["rotations"].astype(float))
    assert abs((lo + z["joints"][:, 0, 2]).min()) < 1e-4           # its lowest point touches the floor
    P, Gw = data.forward_kinematics(z["rotations"], z["joints"][:, 0], sub["offsets"], return_global=True)
    ends = data.capsule_ends(P, Gw, sub["scale"])
    clouds = np.split(z["points"], np.cumsum(z["cloud_sizes"])[:-1])
    on = np.concatenate([np.abs(data.capsule_sdf(c, e, sub["radii"])) < 0.03 for c, e in zip(clouds, ends)])
    assert len(on) > 12 * 100 and on.mean() > 0.97
    ds = data.NpzSequences(out, T=4, N=64)                         # what --dataset npz:OUT.npz reads
    assert ds.num_sequences == 1 and len(ds) == 9 and ds.actions == ["clip"]


def test_amass_is_resampled_to_30_fps(tmp_path):
    poses, trans = _amass_file(tmp_path / "a60.npz", 21, 60)
    np.savez(tmp_path / "a30.npz", poses=poses[::2], trans=trans[::2], mocap_framerate=np.array(30.0))
    R60, root60 = data.read_amass(tmp_path / "a60.npz")
    R30, root30 = data.read_amass(tmp_path / "a30.npz")
    assert len(R60) == len(R30) == 11
    np.testing.assert_allclose(R60, R30, atol=1e-12)
    np.testing.assert_allclose(root60, root30, atol=1e-12)
    _amass_file(tmp_path / "a45.npz", 10, 45)                      # 9 / 45 s -> frames at 0, 1/30, ... 0.2 s
    R45, _ = data.read_amass(tmp_path / "a45.npz")
    assert len(R45) == 7 and np.allclose(R45 @ np.swapaxes(R45, -1, -2), np.eye(3), atol=1e-9)


def test_amass_smplx_files_name_the_rate_mocap_frame_rate_and_their_pickled_keys_are_not_read(tmp_path):
    poses, trans = _amass_file(tmp_path / "framerate.npz", 12, 30, 165)
    np.savez(tmp_path / "smplx.npz", poses=poses, trans=trans, mocap_frame_rate=np.array(30.0),
             markers_latent_vids=np.array([{"a": 1}], dtype=object))   # an object array: it would need pickles
    for got, want in zip(data.read_amass(tmp_path / "smplx.npz"), data.read_amass(tmp_path / "framerate.npz")):
        np.testing.assert_array_equal(got, want)


# --- plots --------------------------------------------------------------------------------------------------

def test_plots_write_png_and_gif(tmp_path, tiny_train):
    seq = tiny_train.sequence(0)
    X = seq["pose"][..., :3].numpy()
    frames = [dict(points=seq["points"][f].numpy(), pred=X[f] + 0.02, gt=X[f], title=f"frame {f}") for f in (0, 5)]
    data.save_prediction_png(str(tmp_path / "p.png"), frames, data.PARENTS)
    data.save_sequence_gif(str(tmp_path / "s.gif"), [p.numpy() for p in seq["points"][:3]], X[:3], X[:3],
                           data.PARENTS, fps=5)
    assert open(tmp_path / "p.png", "rb").read(4) == b"\x89PNG"
    assert open(tmp_path / "s.gif", "rb").read(3) == b"GIF"


# ==================================================================================================== train.py and sample.py

TINY = ["--N", "64", "--G", "8", "--M", "8", "--k1", "16", "--k2", "16", "--d-model", "32", "--k-p", "32",
        "--gcn-width", "16", "--k-x", "16", "--d-denoiser", "32", "--I", "4", "--sa-nsample", "8"]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("data_cache"))


def train_args(out, data_root, *extra):
    return ["--out", str(out), "--data-size", "tiny", "--data-root", data_root, "--device", "cpu",
            "--log-every", "1", "--eval-every", "2", *TINY, *extra]


def console_of(run):
    """The file that holds what train.py printed for the `trained` run, beside its --out folder."""
    return run.parent / (run.name + ".console.txt")


@pytest.fixture(scope="module")
def trained(tmp_path_factory, data_root):
    """A 2-epoch tiny run (4 steps); its stdout and stderr (the data build's too, where it builds data_root) go
    to console_of(out), as `python train.py ... > FILE 2>&1` writes them."""
    out = tmp_path_factory.mktemp("run")
    with open(console_of(out), "w") as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
        train.main(train_args(out, data_root, "--epochs", "2"))
    return out


def losses(out):
    with open(os.path.join(out, "log.jsonl")) as f:
        return [(r["step"], r["loss"]) for r in map(json.loads, f) if "loss" in r]


QUICK = ["--steps", "1", "--max-seqs", "1"]  # one sampling step, one test sequence


def rows(rep, kind, section=0):
    """The rows of one section of table `kind` in a report of sample.main (its --json)."""
    return rep["tables"][kind]["sections"][section]["rows"]


def test_from_checkpoint_rebuilds_the_trained_model_from_its_own_config(trained):
    path = str(trained / "best.pt")
    model = Point2Pose.from_checkpoint(path)
    ckpt = torch.load(path, weights_only=True)
    assert model.cfg == point2pose.config_from_dict(ckpt["config"])
    assert all(torch.equal(v, ckpt["model"][k]) for k, v in model.state_dict().items())
    with pytest.raises(point2pose.CheckpointError, match="not found"):
        Point2Pose.from_checkpoint(str(trained / "missing.pt"))


def unknown_flags(text):
    """The flags of the `python train.py ...` / `python sample.py ...` / `python data.py ...` commands in text
    that the three command lines (their build_parser) do not have, and how many flags the commands name."""
    import re
    parsers = {"train.py": train.build_parser(), "sample.py": sample.build_parser(), "data.py": data.build_parser()}
    known = {k: {o for a in p._actions for o in a.option_strings} for k, p in parsers.items()}
    named = [(script, flag) for script, rest in re.findall(r"python (train\.py|sample\.py|data\.py)([^\n`|#]*)", text)
             for flag in re.findall(r"(?<![\w-])(--[a-z][a-z0-9-]*)", rest)]
    return [f"python {script} ... {flag}: no such flag" for script, flag in named if flag not in known[script]], len(named)


def test_every_flag_in_the_readme_commands_exists():
    readme = open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "README.md")).read()
    bad, seen = unknown_flags(readme)
    assert not bad and seen > 20, bad


@pytest.mark.parametrize("module", [train, sample, data], ids=lambda m: m.__name__)
def test_every_flag_in_a_clis_usage_examples_exists(module):
    import re                                                # the examples at the top of its --help, each command
    commands = [re.split(r" {2,}", ln.strip())[0] for ln in module.__doc__.splitlines()]   # before its comment
    bad, seen = unknown_flags("\n".join(commands))
    assert not bad and seen > 0, bad


def test_help_lists_every_config_field(capsys):
    with pytest.raises(SystemExit) as e:
        train.main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    flat = " ".join(text.split())
    for f in dataclasses.fields(point2pose.Point2PoseConfig):
        assert "--" + f.name.replace("_", "-") in text
        assert " ".join(f.metadata["help"].split()) in flat               # its paper symbol and meaning
    with pytest.raises(SystemExit):
        sample.main(["--help"])
    assert "--history" in capsys.readouterr().out


def test_preset_paper_and_dry_run_print_the_resolved_config_without_loading_data(tmp_path, capsys):
    root, out = tmp_path / "cache", tmp_path / "run"
    cfg = train.main(["--dry-run", "--preset", "paper", "--data-root", str(root), "--out", str(out)])
    assert cfg == Point2PoseConfig(epochs=20) and "lr = 0.0001" in capsys.readouterr().out   # MVPose3D's 20 epochs
    cfg = train.main(["--dry-run", "--lr", "5e-4", "--data-root", str(root), "--out", str(out)])
    assert cfg == Point2PoseConfig(**{**train.PRESETS["cpu"], "lr": 5e-4})   # the cpu preset, then flags
    assert not root.exists() and not out.exists()


def test_no_function_is_longer_than_50_lines():
    long = []
    for name in ("point2pose.py", "data.py", "train.py", "sample.py"):
        with open(os.path.join(HERE, name)) as f:
            tree = ast.parse(f.read())
        long += [f"{name}:{n.lineno} {n.name}: {n.end_lineno - n.lineno + 1} lines" for n in ast.walk(tree)
                 if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > 50]
    assert not long, long


def test_config_flags_parse_by_type():
    args = train.build_parser().parse_args(["--T", "3", "--sigma", "0.1", "--no-global", "--generative", "dm",
                                            "--parents=" + ",".join(["-1"] + ["0"] * 23)])
    assert (args.T, args.sigma, args.no_global, args.generative) == (3, 0.1, True, "dm")
    assert args.parents == (-1,) + (0,) * 23
    assert train.build_parser().parse_args(["--no-global=false"]).no_global is False
    assert not hasattr(args, "lr")  # unset flags keep the dataclass default (or the checkpoint's on --resume)
    with pytest.raises(SystemExit):
        train.build_parser().parse_args(["--generative", "gan"])


def test_end_to_end(trained, data_root, tmp_path, capsys):
    for name in ("last.pt", "best.pt"):
        ckpt = torch.load(trained / name, weights_only=True)
        assert ckpt["format"] == point2pose.FORMAT and ckpt["step"] == 4 and ckpt["epoch"] == 2
        assert {"config", "model", "optimizer", "metrics", "rng", "run"} <= set(ckpt)
        assert isinstance(ckpt["config"]["parents"], list) and ckpt["config"]["N"] == 64
        assert point2pose.config_from_dict(ckpt["config"]).parents == point2pose.SMPL_PARENTS
        assert all(isinstance(v, (int, float)) for v in ckpt["metrics"].values())
    assert not list(trained.glob("*.tmp"))
    png, js, gif = tmp_path / "pred.png", tmp_path / "m.json", tmp_path / "seq.gif"
    capsys.readouterr()
    sample.main(["--ckpt", str(trained / "best.pt"), "--data-root", data_root, "--plot", str(png), "--gif", str(gif),
                 "--json", str(js), "--device", "cpu"])
    out = capsys.readouterr().out
    assert "Point2Pose_OT-CFM" in out and "repeat last frame" in out and "constant velocity" in out
    assert "MPJPE (mm)" in out and "walking_in_place" in out
    assert png.stat().st_size > 10_000 and gif.stat().st_size > 1_000
    report = json.loads(js.read_text())
    ov = report["eval"]["overall"]
    assert report["eval"]["frames"] == 5 * (12 - 3)  # tiny: 5 held-out sequences of 12 frames
    for k in ("pred", "repeat_last", "const_vel"):
        assert 0 < ov[k]["mpjpe"] < 5000 and 0 <= ov[k]["angular"] <= 180
    # the printed number is the json's
    assert f"{ov['pred']['mpjpe']:.2f}" in out


def test_progress_written_to_a_file_is_short_lines_without_carriage_returns(trained, data_root, tmp_path):
    """data.Progress off a terminal: a plain line at most every 10 s and the final one, no line redrawn with \\r,
    for train.py (its steps; the data build's where it built the set) and sample.py (its evaluation)."""
    with open(tmp_path / "sample.txt", "w") as f, contextlib.redirect_stdout(f), contextlib.redirect_stderr(f):
        sample.main(["--ckpt", str(trained / "best.pt"), "--data-root", data_root, *QUICK, "--no-generalisation"])
    for path, last in ((console_of(trained), "train: 4/4 steps in "),
                       (tmp_path / "sample.txt", "test: gt history, init gt, T=4->4, N=64, noise 0: 9/9 frames in ")):
        text = path.read_bytes().decode()                               # read_text would turn each \r into \n
        lines = text.split("\n")
        assert "\r" not in text and any(ln.startswith(last) for ln in lines), text
        assert max(map(len, lines)) <= 200, max(lines, key=len)


@pytest.mark.parametrize("history", ["gt", "ar"])
def test_generalisation_protocols_split_the_test_frames_by_family_and_compare_the_same_takes(trained, data_root,
                                                                                            capsys, history):
    rep = sample.main(["--ckpt", str(trained / "best.pt"), "--data-root", data_root, "--steps", "1",
                       "--history", history])
    g, ev = rep["generalisation"], rep["eval"]
    assert g["seen"]["frames"] + g["unseen"]["frames"] == ev["frames"]   # every test frame, in one of the two
    assert g["unseen"]["frames"] == ev["frames"] // 5                  # tiny: sit_to_stand of 5 families
    assert g["fixed_sensor"]["frames"] == g["novel_sensor"]["frames"]  # the same takes, another sensor
    assert g["gap_unseen"] == pytest.approx(g["unseen"]["pred"]["mpjpe"] / g["seen"]["pred"]["mpjpe"])
    assert g["gap_novel_sensor"] == pytest.approx(g["novel_sensor"]["pred"]["mpjpe"] / g["fixed_sensor"]["pred"]["mpjpe"])
    assert "generalisation (Point2Pose_OT-CFM" in capsys.readouterr().out


def test_tracking_protocol_rolls_out_from_noise_on_test_and_on_the_long_split(trained, data_root, capsys):
    """After the main table: rollouts from noise on the test split (seen against unseen families) and on the long
    split's chained takes, with the drift over 3 s spans, the error per second and per motion (--json too)."""
    rep = sample.main(["--ckpt", str(trained / "best.pt"), "--data-root", data_root, "--steps", "1"])
    tr, out = rep["tracking"], capsys.readouterr().out
    assert "tracking (Point2Pose_OT-CFM, rollouts from noise" in out and "long split per motion" in out
    assert tr["long"]["drift"]["span_frames"] == 3 * data.FPS_HZ
    assert tr["long_vs_test"] == pytest.approx(tr["long"]["overall"]["pred"]["mpjpe"] / tr["test"]["mpjpe"])
    assert tr["gap_unseen"] == pytest.approx(tr["unseen"]["pred"]["mpjpe"] / tr["seen"]["pred"]["mpjpe"])
    long = data.make_dataset("toy", "long", 4, 64, size="tiny", root=data_root)
    motions = set(long.sequence(0)["motion"])
    assert set(tr["long"]["per_motion"]) == motions and len(motions) >= 2     # a chained take: several motions
    frames = long.sequence(0)["pose"].shape[0]
    assert len(tr["per_second_mpjpe"]) == math.ceil(frames / data.FPS_HZ)   # predicted frames t = 3 .. F-1
    for v in (tr["test"], tr["long"]["overall"]["pred"]):
        assert 0 < v["pa_mpjpe"] < v["mpjpe"]                                # the placement is part of MPJPE


def test_pa_mpjpe_removes_a_similarity_and_beats_every_other_rotation():
    """PA-MPJPE is 0 for a prediction that is the truth rotated, scaled and moved; for another prediction it is
    the error after the best such transform, no worse than 2000 random rotations each with its best scale and shift."""
    g = torch.Generator().manual_seed(0)
    gt = torch.randn(3, 24, 3, generator=g, dtype=torch.float64) * 0.3
    Q, _ = torch.linalg.qr(torch.randn(3, 3, 3, generator=g, dtype=torch.float64))
    Q = Q * torch.sign(torch.linalg.det(Q))[:, None, None]              # proper rotations
    moved = 1.3 * gt @ Q.transpose(-1, -2) + torch.tensor([0.5, -0.2, 0.1], dtype=torch.float64)
    assert sample.pa_mpjpe(moved, gt) < 1e-6 and sample.pa_mpjpe(moved, gt) < sample.mpjpe(moved, gt)
    pred = gt[:1] + 0.05 * torch.randn(1, 24, 3, generator=g, dtype=torch.float64)
    pred = pred @ Q[0].T
    p, t = pred[0] - pred[0].mean(0), gt[0] - gt[0].mean(0)
    R, _ = torch.linalg.qr(torch.randn(2000, 3, 3, generator=g, dtype=torch.float64))
    R = R * torch.sign(torch.linalg.det(R))[:, None, None]
    pr = p @ R.transpose(-1, -2)                                        # (2000, J, 3)
    s = (pr * t).sum((-2, -1)) / pr.pow(2).sum((-2, -1))                # the best scale for each rotation
    brute = 1000 * (s[:, None, None] * pr - t).norm(dim=-1).mean(-1)
    closed = sample.pa_mpjpe(pred, gt[:1])
    assert closed <= brute.min() + 1e-9 and closed < sample.mpjpe(pred, gt[:1])


def test_autoregressive_and_options(trained, data_root, capsys):
    rep = sample.main(["--ckpt", str(trained / "best.pt"), "--data-root", data_root, "--history", "ar", "--init", "noise",
                       "--infer-frames", "3", "--points", "32", "--noise", "0.01", "--steps", "2", "--method", "cfm"])
    out = capsys.readouterr().out
    assert "drift:" in out and "T=4->3" in out and "N=32" in out and "Point2Pose_OT-CFM" in out
    d = rep["eval"]["drift"]
    assert d["first_mpjpe"] > 0 and d["ratio"] > 0 and d["span_frames"] == 30
    # ar baselines start from the same initial frames: repeat-last stays at frame T-2
    res = sample.evaluate(sample._load(str(trained / "best.pt"), "cpu")[0],
                          sample.load_sequences(data.make_dataset("toy", "test", 4, 64, size="tiny", root=data_root)),
                          history="ar", steps=1)
    assert torch.equal(res["repeat_last"][0], res["repeat_last"][8])
    assert torch.allclose(res["const_vel"][2] - res["const_vel"][1], res["const_vel"][1] - res["const_vel"][0], atol=1e-5)


def test_a_method_other_than_the_checkpoints_generative_process_is_refused(trained, data_root, capsys):
    for argv in (["--ckpt", str(trained / "best.pt")], ["--table", "t", str(trained)]):
        with pytest.raises(SystemExit) as e:
            sample.main([*argv, "--method", "dm", "--data-root", data_root, "--steps", "1", "--max-seqs", "1"])
        err = capsys.readouterr().err.strip()
        assert e.value.code == 2 and err.startswith("error: --method dm does not match") and len(err.splitlines()) == 1, err
        assert "Point2Pose_OT-CFM" in err


def test_tables_print_the_one_checkpoint_tables_with_the_papers_rows(trained, data_root, capsys):
    rep = sample.main(["--ckpt", str(trained / "best.pt"), "--data-root", data_root, "--tables", *QUICK,
                       "--no-generalisation"])
    out = capsys.readouterr().out
    for t in ("tab:cmp_baselines ", "tab:cmp_baselines_ar", "tab:cmp_lack_prior", "tab:cmp_noisy", "tab:cmp_novel_sensor"):
        assert t in out
    assert "T=4 -> T=3" in out and "Start from noise" in out and "N=64 -> N=32" in out
    assert list(rep["tables"]) == list(sample.ONE_CHECKPOINT)
    assert [r["label"] for r in rows(rep, "cmp_novel_sensor")] == [   # N = 64, then the fewer points down to 32
        "Point2Pose_OT-CFM (Ours): T=4 -> T=3, N=64", "Point2Pose_OT-CFM (Ours): T=4 -> T=3, N=64 -> N=32"]


def test_resume_gives_the_same_losses(tmp_path, data_root):
    full, split = tmp_path / "full", tmp_path / "split"
    train.main(train_args(full, data_root, "--epochs", "4"))
    train.main(train_args(split, data_root, "--epochs", "4", "--stop-after", "3"))
    assert torch.load(split / "last.pt", weights_only=True)["step"] == 3
    train.main(["--resume", "--out", str(split), "--data-root", data_root, "--log-every", "1", "--eval-every", "2"])
    assert len(losses(full)) == 8 and losses(split) == losses(full)  # exactly, step by step
    a, b = (torch.load(p / "last.pt", weights_only=True)["model"] for p in (full, split))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_training_with_the_history_recipe_stopped_and_resumed_gives_the_same_losses(tmp_path, data_root):
    flags = ("--epochs", "2", "--history-self-p", "0.5", "--history-noise-p", "0.3", "--history-turn-p", "0.5")
    full, split = tmp_path / "full", tmp_path / "split"
    train.main(train_args(full, data_root, *flags))
    train.main(train_args(split, data_root, *flags, "--stop-after", "3"))        # mid-epoch
    train.main(["--resume", "--out", str(split), "--data-root", data_root, "--log-every", "1", "--eval-every", "2"])
    assert torch.load(split / "last.pt", weights_only=True)["config"]["history_self_p"] == 0.5   # resumed with it
    assert len(losses(full)) == 4 and losses(split) == losses(full)            # exactly, step by step


def torchrun(nproc, *args):
    """train.py under `torchrun --standalone --nproc_per_node nproc`, one thread each: (exit code, output)."""
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(nproc),
                        os.path.join(HERE, "train.py"), "--threads", "1", *map(str, args)], capture_output=True,
                       text=True, timeout=900, env={**os.environ, "OMP_NUM_THREADS": "1"})  # a guard against a hang
    return r.returncode, r.stdout + r.stderr


def test_two_torchrun_processes_stopped_and_resumed_give_the_one_process_losses(tmp_path, data_root):
    one, two = tmp_path / "one", tmp_path / "two"
    train.main(train_args(one, data_root, "--batch-size", "8", "--stop-after", "4"))   # builds the tiny set
    code, out = torchrun(2, *train_args(two, data_root, "--batch-size", "8", "--stop-after", "2"))
    assert code == 0 and out.count("stopped at step 2/") == 1, out   # rank 0 alone prints
    code, out = torchrun(2, "--resume", "--out", two, "--data-root", data_root, "--stop-after", "4",
                         "--log-every", "1", "--eval-every", "2")
    assert code == 0 and "torchrun: 2 processes (gloo), each runs 4 rows of every batch of 8" in out, out
    (steps_one, loss_one), (steps_two, loss_two) = zip(*losses(one)), zip(*losses(two))
    assert steps_two == steps_one == (1, 2, 3, 4)   # one log line per step: rank 0 alone writes
    assert np.allclose(loss_two, loss_one, rtol=1e-5, atol=0), (loss_two, loss_one)


def test_a_global_batch_that_the_processes_cannot_share_evenly_is_refused(monkeypatch, capsys):
    monkeypatch.setenv("WORLD_SIZE", "3")
    with pytest.raises(SystemExit) as e:
        train.init_distributed("cpu", 8)
    assert e.value.code == 2        # a refused flag
    one_line(capsys.readouterr().err, "--batch-size 8 is the global batch; it must be divisible by the 3 processes")


def test_ctrl_c_saves_then_exits(tmp_path, data_root, monkeypatch):
    real_loss, calls = point2pose.Point2Pose.loss, []

    def loss(self, *a, **k):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C during step 3
        return real_loss(self, *a, **k)

    monkeypatch.setattr(point2pose.Point2Pose, "loss", loss)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)   # as in a terminal (a background job ignores it)
    try:
        with pytest.raises(SystemExit) as e:                            # exit code 130, after saving
            train.main(train_args(tmp_path, data_root, "--epochs", "50", "--eval-every", "100"))
        assert e.value.code == 130 and torch.load(tmp_path / "last.pt", weights_only=True)["step"] == 3
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler   # the handler is given back
    finally:
        signal.signal(signal.SIGINT, before)


def test_nan_loss_stops_and_keeps_last_good(tmp_path, data_root, monkeypatch):
    real_loss, calls = point2pose.Point2Pose.loss, []

    def loss(self, *a, **k):
        calls.append(1)
        out = real_loss(self, *a, **k)
        return out * float("nan") if len(calls) == 3 else out

    monkeypatch.setattr(point2pose.Point2Pose, "loss", loss)
    with pytest.raises(SystemExit) as e:
        train.main(train_args(tmp_path, data_root, "--epochs", "5"))
    assert "non-finite loss" in str(e.value.code) and "step 3" in str(e.value.code)
    assert torch.load(tmp_path / "last.pt", weights_only=True)["step"] == 2


def test_train_bench_gives_gflops_against_the_matmul_peak_and_profiles_the_largest_ops(capsys):
    r = train.main(["--bench", "--bench-steps", "1", "--peak-size", "256", "--device", "cpu", "--profile", "5", *TINY])
    assert r["gflop_per_step"] > 0 and r["peak_gflops"] > 0 and "GFLOP/s" in capsys.readouterr().out
    top = [ms for _, ms in r["profile_top"]]  # the profile: 5 ops, the largest first, a share of products
    assert len(top) == 5 and top == sorted(top, reverse=True) and 0 < r["profile_matmul_share"] < 1


def test_sample_bench_streams_a_checkpoint_frame_by_frame_with_its_own_sampler(trained, data_root):
    r = sample.main(["--bench", "--ckpt", str(trained / "best.pt"), "--data-root", data_root, "--bench-frames", "4"])
    assert set(r["bench"]) == {point2pose.load_checkpoint(str(trained / "best.pt"))[1].generative}
    assert all(b["stream_fps"] > 0 and b["sample_cloud_ms_per_frame"] > 0 and b["batched_frames_per_s"] > 0
               for b in r["bench"].values())


# -----------------------------------------------------------------------------
# checkpoints that must be refused with one line, exit code 2


def refused(path, capsys, data_root):
    with pytest.raises(SystemExit) as e:
        sample.main(["--ckpt", str(path), "--data-root", data_root])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and err.startswith("error:") and len(err.splitlines()) == 1, err
    return err


class Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_bad_checkpoints(trained, tmp_path, capsys, data_root):
    good = torch.load(trained / "best.pt", weights_only=True)
    assert "not found" in refused(tmp_path / "missing.pt", capsys, data_root)

    raw = (trained / "best.pt").read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[:len(raw) // 2])
    (tmp_path / "notes.txt").write_text("my notes\n")
    (tmp_path / "empty.pt").write_bytes(b"")
    for name in ("trunc.pt", "notes.txt", "empty.pt"):
        err = refused(tmp_path / name, capsys, data_root)
        assert "not a checkpoint" in err and "weights_only" not in err, err

    torch.save({"state_dict": good["model"]}, tmp_path / "foreign.pt")
    assert "not a Point2Pose checkpoint" in refused(tmp_path / "foreign.pt", capsys, data_root)
    torch.save(good["model"], tmp_path / "bare.pt")
    assert "not a Point2Pose checkpoint" in refused(tmp_path / "bare.pt", capsys, data_root)

    torch.save({**good, "config": {**good["config"], "widht": 3}}, tmp_path / "unknown.pt")
    assert "unknown fields ['widht'], missing fields []" in refused(tmp_path / "unknown.pt", capsys, data_root)
    torch.save({**good, "config": {**good["config"], "k1": 32}}, tmp_path / "mismatch.pt")
    assert "do not match" in refused(tmp_path / "mismatch.pt", capsys, data_root)

    marker = tmp_path / "pwned"
    torch.save({"format": point2pose.FORMAT, "config": Evil(marker)}, tmp_path / "evil.pt")
    with open(tmp_path / "evil.pkl", "wb") as f:
        pickle.dump(Evil(marker), f)
    assert "refused to unpickle" in refused(tmp_path / "evil.pt", capsys, data_root)
    assert "not a checkpoint" in refused(tmp_path / "evil.pkl", capsys, data_root)
    assert not marker.exists()


# ==================================================================================================== bad input: one line each

HERE = os.path.dirname(os.path.abspath(__file__))


def run_cli(script, *args):
    """Run a CLI as a user would: (exit code, stderr)."""
    r = subprocess.run([sys.executable, os.path.join(HERE, script), *map(str, args)], capture_output=True, text=True,
                       timeout=300)
    return r.returncode, r.stderr


def run_main(module, capsys, *args):
    """A CLI's main(argv) in this process, for the refusals that must come before anything loads: (exit code,
    stderr), as the interpreter would give them for that SystemExit."""
    capsys.readouterr()
    try:
        module.main([*map(str, args)])
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else int(e.code is not None)
        if isinstance(e.code, str):
            print(e.code, file=sys.stderr)
    return code, capsys.readouterr().err


def one_line(err, message):
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()]
    assert "Traceback" not in err and lines and lines[-1].startswith("error:") and message in lines[-1], err
    assert sum(ln.startswith("error:") for ln in lines) == 1, err


@pytest.mark.parametrize("kw, message", [
    (dict(N=0), "N must be an integer >= 1, got 0"),
    (dict(T=1), "T must be an integer >= 2"),
    (dict(I=0), "I must be an integer >= 1"),
    (dict(batch_size=-4), "batch_size must be an integer >= 1"),
    (dict(epochs=0), "epochs must be an integer >= 1"),
    (dict(lr=float("nan")), "lr must be a finite number > 0, got nan"),
    (dict(lr=-1.0), "lr must be a finite number > 0"),
    (dict(history_noise_p=2.0), "history_noise_p must be a finite number in [0, 1]"),
    (dict(G=8, M=8, N=4), "need N >= 8 points, got N=4"),
    (dict(parents=(-1,) + (5,) * 23), "parents must be -1 for joint 0"),
    (dict(schedule="square"), "schedule must be one of 'cosine', 'linear', got 'square'"),
    (dict(eta=2), "eta must be a finite number in [0, 1], got 2"),
    (dict(sa_radius=0.0), "sa_radius must be a finite number > 0, got 0.0"),
    (dict(T=1.5), "T must be an integer >= 2, got 1.5"),
])
def test_config_refuses_each_out_of_range_field(kw, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[")):
        Point2PoseConfig(**kw)


@pytest.mark.parametrize("bad, message", [
    (lambda P, H: dict(points=P.numpy()), "points must be a floating-point torch.Tensor (metres), got numpy.ndarray"),
    (lambda P, H: dict(points=P.long()), "points must be a floating-point torch.Tensor (metres), got torch.int64"),
    (lambda P, H: dict(history=H.bool()), "history must be a floating-point torch.Tensor (metres), got torch.bool"),
    (lambda P, H: dict(points=P[:0], history=H[:0]), "points must be (B, T, N, 3) with B >= 1"),
    (lambda P, H: dict(steps=0), "steps must be an integer in [1, I=20], got 0"),
    (lambda P, H: dict(steps=-1), "steps must be an integer in [1, I=20]"),
    (lambda P, H: dict(steps=21), "steps must be an integer in [1, I=20]"),
    (lambda P, H: dict(points=P * 1e30), "non-finite prediction: the input points reach"),
    (lambda P, H: dict(points=P.double() * 1e300), "points contains values beyond the range of torch.float32"),
])
@pytest.mark.filterwarnings("ignore:overflow encountered")  # FPS squares the distances of the 1e30 case
def test_model_api_refuses_bad_input_with_one_line(bad, message):
    model = Point2Pose(Point2PoseConfig(**SMALL)).eval()
    P, H, _ = batch(2, 4, 64)
    kw = {"points": P, "history": H, **bad(P, H)}
    with pytest.raises(ValueError) as e:
        model.sample(**kw)
    assert message in str(e.value) and "\n" not in str(e.value)


@pytest.mark.filterwarnings("ignore:overflow encountered")
@pytest.mark.parametrize("kind", ["point2pose", "movin"])
def test_the_loss_refuses_a_non_finite_result_as_sample_does(kind):
    cfg = Point2PoseConfig(**(MOVIN_SMALL if kind == "movin" else SMALL))
    model = point2pose.build_model(cfg)
    P, H, X = batch(2, 4, 64)
    with pytest.raises(ValueError, match=r"^non-finite loss: the input points reach 1\.\d+e\+30 m; the model expects metres"):
        model.loss(P * 1e30, H, X)
    assert torch.isfinite(model.loss(P, H, X))


def test_float64_and_float16_inputs_are_cast_to_the_models_dtype():
    model = Point2Pose(Point2PoseConfig(**SMALL)).eval()
    P, H, X = batch(2, 4, 64)
    want = model.sample(P, H, generator=torch.Generator().manual_seed(0))
    got = model.sample(P.double(), H.double(), generator=torch.Generator().manual_seed(0))
    assert got.dtype == torch.float32 and torch.equal(got, want)
    assert model.sample(P.half(), H.half(), generator=torch.Generator().manual_seed(0)).dtype == torch.float32
    torch.manual_seed(0)
    assert torch.isfinite(model.loss(P.double(), H.half(), X.double()))


@pytest.mark.parametrize("flags, message", [
    (["--N", "0"], "argument --N: must be an integer >= 1, got 0"),
    (["--T", "1"], "argument --T: must be an integer >= 2"),
    (["--I", "0"], "argument --I: must be an integer >= 1"),
    (["--batch-size", "-4"], "argument --batch-size: must be an integer >= 1"),
    (["--epochs", "0"], "argument --epochs: must be an integer >= 1"),
    (["--eval-every", "0"], "argument --eval-every: must be an integer >= 1"),
    (["--log-every", "0"], "argument --log-every: must be an integer >= 1"),
    (["--val-windows", "0"], "argument --val-windows: must be an integer >= 1"),
    (["--views", "0"], "argument --views: must be an integer in [1, 4]"),
    (["--threads", "-1"], "argument --threads: must be an integer >= 0"),
    (["--lr", "nan"], "argument --lr: must be a finite number > 0, got nan"),
    (["--history-noise-p", "2"], "argument --history-noise-p: must be a finite number in [0, 1]"),
    (["--N", "16"], "G=32 patch centres of M=16 points need N >= 32"),
    (["--resume", "--overwrite"], "give one of them"),
])
def test_train_refuses_bad_flags_before_anything_loads_or_is_written(tmp_path, capsys, flags, message):
    code, err = run_main(train, capsys, "--out", tmp_path / "out", "--data-root", tmp_path / "cache", *flags)
    assert code == 2 and not (tmp_path / "out").exists() and not (tmp_path / "cache").exists()
    one_line(err, message)


@pytest.mark.parametrize("flags, message", [
    (["--points", "0"], "argument --points: must be an integer >= 1, got 0"),
    (["--points", "1"], "--points must be in [8, 64]"),
    (["--points", "100000"], "--points must be in [8, 64]"),
    (["--noise", "-0.01"], "argument --noise: must be a finite number >= 0"),
    (["--noise", "nan"], "argument --noise: must be a finite number >= 0, got nan"),
    (["--max-seqs", "0"], "argument --max-seqs: must be an integer >= 1"),
    (["--bench-frames", "0"], "argument --bench-frames: must be an integer >= 1"),
    (["--json", "{tmp}"], "is a directory"),
    (["--plot", "/sys/p2p.png"], "cannot write in /sys"),
    (["--table", "t"], "--table K takes the runs to evaluate: --table K RUN [RUN ...]"),
    (["{tmp}/run"], "{tmp}/run: a RUN is evaluated by --table K (or give --ckpt PATH)"),
    (["--table", "t", "{tmp}/run"], "--table K RUN... takes its checkpoints as RUNs; leave --ckpt out"),
    (["--table", "tab:ablation", "{tmp}/run"], "argument --table: no table 'tab:ablation'; choose from cmp_baselines"),
    (["--table", "t,sprase", "{tmp}/run"], "argument --table: no table 'sprase'"),
    (["--dataset", "foo"], "argument --dataset: must be toy or npz:FILE.npz[,FILE.npz], got 'foo'"),
    (["--plot-tables", "{tmp}/bars"], "--plot-tables draws the tables of --table K RUN... or --ckpt PATH --tables"),
    (["--plot-drift", "/sys/d.png"], "cannot write in /sys"),
])
def test_sample_refuses_bad_flags_before_evaluating(trained, data_root, tmp_path, capsys, flags, message):
    flags = [f.replace("{tmp}", str(tmp_path)) for f in flags]
    code, err = run_main(sample, capsys, "--ckpt", trained / "best.pt", "--data-root", data_root, *flags)
    assert code == 2 and not list(tmp_path.iterdir()) and not [n for n in os.listdir(data_root) if "N100000" in n]
    one_line(err, message.replace("{tmp}", str(tmp_path)))


def _broken_npz(arr, key, value):
    """arr with arr[key] = value (None: deleted)."""
    arr = dict(arr)
    arr.pop(key) if value is None else arr.update({key: value})
    return arr


@pytest.mark.parametrize("write, message", [
    (lambda p, a: np.savez(p, **_broken_npz(a, "sequence_ids", None)), "missing key 'sequence_ids', expected sequence_ids (F,) int"),
    (lambda p, a: np.savez(p, **{k: v[:0] if k != "parents" else v for k, v in a.items()}), "no frames"),
    (lambda p, a: p.write_text("points,joints\n1,2\n"), "not an .npz archive"),
    (lambda p, a: np.save(open(p, "wb"), a["joints"]), "a single .npy array"),
    (lambda p, a: p.write_bytes(b""), "empty file"),
    (lambda p, a: (np.savez(p, **a), p.write_bytes(p.read_bytes()[:2000])), "unreadable .npz (truncated or corrupt?)"),
    (lambda p, a: np.savez(p, **_broken_npz(a, "cloud_sizes", a["cloud_sizes"].astype(float))),
     "'cloud_sizes' has dtype float64, expected (F,) int"),
    (lambda p, a: np.savez(p, **_broken_npz(a, "sequence_ids", a["sequence_ids"].astype(str))), "'sequence_ids' has dtype <U"),
    (lambda p, a: np.savez(p, **_broken_npz(a, "rotations", np.full_like(a["rotations"], 5.0))),
     "'rotations'[0, 0] is not a rotation"),
    (lambda p, a: np.savez(p, **_broken_npz(a, "rotations", -a["rotations"])), "is not a rotation"),  # det -1
    (lambda p, a: np.savez(p, **_broken_npz(a, "cloud_sizes", a["cloud_sizes"][:5])),
     "'cloud_sizes' has shape (5,), expected (F,) int with F = 11 from 'joints'"),
    (lambda p, a: np.savez(p, **_broken_npz(a, "parents", np.r_[-1, 3, np.zeros(22, int)])), "'parents' must be -1"),
])
def test_npz_loader_names_the_file_the_key_and_what_was_expected(tmp_path, write, message):
    path = tmp_path / "bad.npz"
    write(path, _npz_arrays())
    with pytest.raises(ValueError) as e:
        data.NpzSequences(str(path), T=4, N=16)
    assert str(e.value).startswith(str(path)) and message in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ValueError, match="fewer than T = 7"):          # windows longer than the sequences
        np.savez(tmp_path / "good.npz", **_npz_arrays())
        data.NpzSequences(str(tmp_path / "good.npz"), T=7, N=16)


@pytest.mark.parametrize("script", ["train.py", "sample.py"])
def test_clis_report_a_malformed_npz_in_one_line_and_write_nothing(trained, tmp_path, script):
    bad = tmp_path / "bad.npz"
    np.savez(bad, **_broken_npz(_npz_arrays(), "rotations", np.full((11, 24, 3, 3), 5.0)))
    np.savez(tmp_path / "good.npz", **_npz_arrays())
    if script == "train.py":
        args = ["--out", tmp_path / "out", "--dataset", f"npz:{bad},{tmp_path / 'good.npz'}", *TINY[:6]]
    else:
        args = ["--ckpt", trained / "best.pt", "--dataset", f"npz:{bad}", "--json", tmp_path / "m.json"]
    code, err = run_cli(script, *args)
    assert code == 1 and not list((tmp_path / "out").glob("*")) and not (tmp_path / "m.json").exists()
    one_line(err, "'rotations'[0, 0] is not a rotation")


def test_train_takes_a_15_joint_skeleton_from_the_file(tmp_path, capsys):
    itop = (-1, 0, 1, 1, 1, 3, 4, 5, 6, 0, 0, 9, 10, 11, 12)
    np.savez(tmp_path / "itop.npz", **_npz_arrays(J=15, parents=itop))
    np.savez(tmp_path / "itop_val.npz", **_npz_arrays(J=15, parents=itop, seed=1))   # train and val: two files
    spec = f"npz:{tmp_path / 'itop.npz'},{tmp_path / 'itop_val.npz'}"
    train.main(["--out", str(tmp_path / "run"), "--dataset", spec, "--epochs", "1", "--device", "cpu", "--batch-size", "4",
                *TINY])                                              # 5 windows: a batch of at most 5
    assert "J=15 joints" in capsys.readouterr().out
    assert torch.load(tmp_path / "run" / "last.pt", weights_only=True)["config"]["parents"] == list(itop)
    with pytest.raises(SystemExit) as e:                              # an explicit skeleton must agree
        train.main(["--out", str(tmp_path / "run2"), "--dataset", spec, "--J", "24", "--parents=" + ",".join(
            map(str, data.PARENTS)), *TINY])
    assert "the data's skeleton has J=15" in str(e.value.code) and not (tmp_path / "run2").exists()


@pytest.mark.parametrize("setup, flags, message", [
    ("run", [], "already holds a run (last.pt, best.pt, log.jsonl); continue it with --resume or replace it with --overwrite"),
    ("file", [], "is a file, not a directory"),
    ("readonly", [], "is not a writable directory"),
])
def test_train_refuses_an_out_it_cannot_or_should_not_write(trained, tmp_path, setup, flags, message):
    out = {"run": tmp_path / "run", "file": tmp_path / "f.txt", "readonly": "/sys/p2p_run"}[setup]
    if setup == "run":
        out.mkdir()
        for n in ("last.pt", "best.pt", "log.jsonl"):
            (out / n).write_bytes((trained / n).read_bytes())
    if setup == "file":
        out.write_text("notes")
    before = {p.name: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    code, err = run_cli("train.py", "--out", out, "--data-root", tmp_path / "cache", *flags)
    assert code == 1 and not (tmp_path / "cache").exists()        # refused before the data loads
    assert {p.name: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    one_line(err, message)


@pytest.mark.parametrize("flags, message", [(["--T", "13"], "fewer than T = 13"),
                                            (["--dataset", "foo"], "argument --dataset: must be toy or npz:")])
def test_a_refused_run_leaves_no_folder_it_created(tmp_path, data_root, capsys, flags, message):
    code, err = run_main(train, capsys, *train_args(tmp_path / "new" / "out", data_root, *flags))
    assert code == {"--T": 1, "--dataset": 2}[flags[0]] and not (tmp_path / "new").exists()
    one_line(err, message)


def test_overwrite_replaces_the_run(tmp_path, data_root):
    train.main(train_args(tmp_path, data_root, "--epochs", "2"))
    train.main(train_args(tmp_path, data_root, "--epochs", "1", "--overwrite"))
    assert [s for s, _ in losses(tmp_path)] == [1, 2]
    assert torch.load(tmp_path / "best.pt", weights_only=True)["step"] == 2


@pytest.mark.parametrize("fail_from, kept", [(1, "nothing was written"), (3, "last.pt is kept as it was")])
def test_a_full_disk_is_one_line_in_our_words_and_true_about_what_is_kept(tmp_path, data_root, monkeypatch, fail_from,
                                                                          kept):
    real_open, calls = open, []

    def full(path, mode="r", *a, **k):  # a checkpoint's temporary file meets a full disk after part of it
        if str(path).endswith(".pt.tmp"):
            calls.append(path)
            if len(calls) >= fail_from:  # calls 1, 2: step 2's last.pt and best.pt
                with real_open(path, mode) as f:
                    f.write(b"partial")
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_open(path, mode, *a, **k)

    monkeypatch.setattr(point2pose, "open", full, raising=False)
    with pytest.raises(SystemExit) as e:
        train.main(train_args(tmp_path, data_root, "--epochs", "2"))
    assert e.value.code == f"error: could not write {tmp_path / 'last.pt'} (No space left on device); {kept}"
    assert not list(tmp_path.glob("*.tmp"))
    if fail_from == 3:
        assert torch.load(tmp_path / "last.pt", weights_only=True)["step"] == 2


def test_a_full_disk_while_a_log_record_is_written_leaves_only_whole_records(tmp_path, data_root, monkeypatch):
    real_open = open

    class Full:  # log.jsonl's file: the 3rd record gets half written, then the disk is full
        def __init__(self, f):
            self.f, self.n = f, 0

        def write(self, b):
            self.n += 1
            if self.n == 3:
                self.f.write(b[:len(b) // 2])
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return self.f.write(b)

        def __getattr__(self, name):
            return getattr(self.f, name)

    monkeypatch.setattr(train, "open", lambda p, mode="r", *a, **k: (Full if mode == "ab" else lambda f: f)(
        real_open(p, mode, *a, **k)), raising=False)
    with pytest.raises(SystemExit) as e:
        train.main(train_args(tmp_path, data_root, "--epochs", "2"))
    assert e.value.code.startswith(f"error: could not write {tmp_path / 'log.jsonl'} (No space left on device); its "
                                   "earlier records are whole")
    text = (tmp_path / "log.jsonl").read_text()
    assert text.endswith("\n") and len([json.loads(ln) for ln in text.splitlines()]) == 2


def test_overwrite_keeps_the_old_run_until_the_new_one_writes_its_first_checkpoint(tmp_path, data_root, monkeypatch):
    train.main(train_args(tmp_path, data_root, "--epochs", "2"))
    before = _files(tmp_path)
    real_loss = point2pose.Point2Pose.loss
    monkeypatch.setattr(point2pose.Point2Pose, "loss", lambda self, *a, **k: real_loss(self, *a, **k) * float("nan"))
    with pytest.raises(SystemExit) as e:
        train.main(train_args(tmp_path, data_root, "--epochs", "1", "--overwrite"))
    assert e.value.code.endswith(f"the old run in {tmp_path} is kept as it was (this run wrote no checkpoint)")
    assert "non-finite loss" in e.value.code and _files(tmp_path) == before   # best.pt, last.pt, log.jsonl as they were


def test_resume_drops_a_torn_last_log_line(tmp_path, data_root, capsys):
    train.main(train_args(tmp_path, data_root, "--epochs", "2", "--stop-after", "3"))
    with open(tmp_path / "log.jsonl", "a") as f:
        f.write('{"step": 4, "lo')
    train.main(["--resume", "--out", str(tmp_path), "--data-root", data_root, "--log-every", "1", "--eval-every", "2"])
    assert "dropped its torn last line" in capsys.readouterr().out
    assert [s for s, _ in losses(tmp_path)] == [1, 2, 3, 4]


@pytest.mark.parametrize("which", ["toy set", "FPS cache"])
def test_a_damaged_cache_is_reported_and_rebuilt(data_root, tmp_path, capsys, which):
    good = data.ToyMVPose3D("train", T=4, N=64, size="tiny", root=data_root)[5]
    root = tmp_path / "cache"
    root.mkdir()
    for n in os.listdir(data_root):                                # a copy of the tiny set and its FPS caches
        if n.startswith("toymvpose3d_tiny_seed0_views1_") and ("fps" not in n or "_N64_" in n):
            (root / n).write_bytes((open(os.path.join(data_root, n), "rb")).read())
    fps = [n for n in os.listdir(root) if n.endswith("_train_N64_fps.npz")]
    name = fps[0] if which == "FPS cache" else next(n for n in os.listdir(root) if not n.endswith("_fps.npz"))
    (root / name).write_bytes((root / name).read_bytes()[:3000])
    capsys.readouterr()
    ds = data.ToyMVPose3D("train", T=4, N=64, size="tiny", root=str(root), workers=1)
    err = capsys.readouterr().err
    assert f"{root / name}: unreadable .npz" in err and "deleting the damaged cache and building it again" in err
    assert torch.equal(ds[5]["points"], good["points"]) and data.read_npz(str(root / name))


# ==================================================================================================== MOVIN baseline

MOVIN_SMALL = dict(model="movin", G=16, M=8, d_model=64, z_dim=16)


@pytest.mark.parametrize("T", [2, 4])
def test_movin_shapes_through_loss_and_sample_and_a_shorter_window_runs(T):
    g = torch.Generator().manual_seed(0)
    model = point2pose.build_model(Point2PoseConfig(T=4, N=64, **MOVIN_SMALL))
    assert isinstance(model, point2pose.Movin) and isinstance(point2pose.build_model(Point2PoseConfig(**SMALL)), Point2Pose)
    P, H, X = torch.randn(3, T, 64, 3, generator=g) * 0.3, torch.randn(3, T - 1, 24, 9, generator=g), torch.randn(3, 24, 9, generator=g)
    rec, kl = model.terms(P, H, X, generator=g)
    assert rec.shape == kl.shape == () and kl >= 0
    assert torch.allclose(model.loss(P, H, X, generator=torch.Generator().manual_seed(1)),
                          sum(t * w for t, w in zip(model.terms(P, H, X, generator=torch.Generator().manual_seed(1)), (1, model.cfg.beta))))
    model.loss(P, H, X, generator=g).backward()
    assert model.sample(P, H, generator=g).shape == (3, 24, 9)
    for bad in (dict(method="cfm"), dict(steps=2)):
        with pytest.raises(ValueError, match="MOVIN"):
            model.sample(P, H, **bad)


def test_forward_is_the_loss_for_both_models_with_the_arguments_torchrun_passes():
    """DistributedDataParallel calls forward: it must take what train.py gives loss (rows, check_finite) and
    return the same number."""
    P, H, X = batch(3, 4, 64)
    for cfg in (Point2PoseConfig(N=64, **MOVIN_SMALL), Point2PoseConfig(**SMALL)):
        model = point2pose.build_model(cfg)
        args = dict(rows=slice(0, 2), check_finite=False)
        assert torch.equal(model(P, H, X, generator=torch.Generator().manual_seed(0), **args),
                           model.loss(P, H, X, generator=torch.Generator().manual_seed(0), **args))


def test_movin_gaussian_kl_is_zero_for_equal_gaussians_and_matches_torch():
    g = torch.Generator().manual_seed(0)
    mq, lq, mp, lp = (torch.randn(5, 7, generator=g) for _ in range(4))
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(mq, (0.5 * lq).exp()),
                                            torch.distributions.Normal(mp, (0.5 * lp).exp())).sum(-1).mean()
    assert torch.allclose(point2pose.gaussian_kl(mq, lq, mp, lp), ref, atol=1e-5)
    assert point2pose.gaussian_kl(mq, lq, mq, lq).abs() < 1e-6


@pytest.fixture(scope="module")
def movin_overfit(tiny_train):
    """300 AdamW steps (lr 1e-3) of MOVIN's default widths on one fixed batch of 8 tiny-set windows."""
    torch.manual_seed(0)
    model = point2pose.Movin(Point2PoseConfig(model="movin", N=64))
    items = [tiny_train[int(k)] for k in np.linspace(0, len(tiny_train) - 1, 8).round()]
    P, H, X = (torch.stack([it[key] for it in items]) for key in ("points", "history", "target"))
    g = torch.Generator().manual_seed(3)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.0)
    losses, kls = [], []
    for _ in range(300):
        rec, kl = model.terms(P, H, X, generator=g)
        loss = rec + model.cfg.beta * kl
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        kls.append(kl.item())
    return model.eval(), (P, H, X), losses, kls


def test_movin_kl_between_posterior_and_prior_falls_during_training(movin_overfit):
    _, _, _, kls = movin_overfit
    assert np.mean(kls[-10:]) < np.mean(kls[:10]) / 5, (np.mean(kls[:10]), np.mean(kls[-10:]))


def test_movin_overfitting_one_batch_loss_falls_5x_and_prior_samples_recover_joints(movin_overfit):
    model, (P, H, X), losses, _ = movin_overfit
    assert np.mean(losses[-10:]) < np.mean(losses[:10]) / 5
    for seed in range(3):                                                # z ~ p(z | c), not the posterior's mean
        err = mpjpe(model.sample(P, H, generator=torch.Generator().manual_seed(seed))[..., :3], X[..., :3])
        assert err < 20.0, (seed, err)


def test_movin_prior_samples_differ_by_seed_and_repeat_for_the_same_seed():
    g = torch.Generator().manual_seed(0)
    model = point2pose.Movin(Point2PoseConfig(N=64, **MOVIN_SMALL)).eval()
    P, H = torch.randn(4, 4, 64, 3, generator=g) * 0.3, torch.randn(4, 3, 24, 9, generator=g)
    a, b, c = (model.sample(P, H, generator=torch.Generator().manual_seed(s)) for s in (1, 1, 2))
    assert torch.equal(a, b) and not torch.allclose(a, c)
    first_two = model.sample(P[:2], H[:2], generator=torch.Generator().manual_seed(1))   # window b's z: seed and b
    assert torch.allclose(first_two, a[:2], atol=1e-6)


def test_a_checkpoints_config_round_trips_and_one_of_another_config_is_refused_by_name():
    for cfg in (Point2PoseConfig(N=64, **MOVIN_SMALL), Point2PoseConfig(**SMALL)):
        d = point2pose.config_to_dict(cfg)                              # plain data: the checkpoint's and the json's
        assert json.loads(json.dumps(d)) == d and point2pose.config_from_dict(d) == cfg
    with pytest.raises(ValueError, match=r"unknown fields \['foo'\], missing fields \['sigma'\]"):
        point2pose.config_from_dict({**{k: v for k, v in d.items() if k != "sigma"}, "foo": 1})


@pytest.fixture(scope="module")
def movin_trained(tmp_path_factory, data_root):
    out = tmp_path_factory.mktemp("movin")
    train.main(["--out", str(out), "--data-size", "tiny", "--data-root", data_root, "--device", "cpu", "--log-every", "1",
                "--eval-every", "2", "--N", "64", "--G", "8", "--d-model", "32", "--sa-nsample", "8",   # TINY's MOVIN fields
                "--model", "movin", "--z-dim", "8", "--epochs", "2"])
    return out


def test_movin_trains_at_a_constant_rate_and_round_trips_through_sample_py(movin_trained, data_root, capsys):
    ckpt = torch.load(movin_trained / "best.pt", weights_only=True)
    assert ckpt["config"]["model"] == "movin" and ckpt["config"]["lr"] == 1e-4
    with open(movin_trained / "log.jsonl") as f:
        assert {r["lr"] for r in map(json.loads, f) if "lr" in r} == {1e-4}   # no schedule
    model, cfg, _ = point2pose.load_checkpoint(str(movin_trained / "best.pt"))
    assert isinstance(model, point2pose.Movin) and cfg.z_dim == 8
    argv = ["--ckpt", str(movin_trained / "best.pt"), "--data-root", data_root, "--max-seqs", "1", "--no-generalisation"]
    for extra in ([], ["--history", "ar"], ["--history", "ar", "--init", "noise"]):
        rep = sample.main(argv + extra)
        assert rep["eval"]["method"] == "movin" and math.isfinite(rep["eval"]["overall"]["pred"]["mpjpe"])
    assert "MOVIN" in capsys.readouterr().out
    for bad in (["--method", "cfm"], ["--steps", "1"]):
        with pytest.raises(SystemExit) as e:
            sample.main(argv + bad)
        err = capsys.readouterr().err.strip()
        assert e.value.code == 2 and "MOVIN checkpoint" in err and len(err.splitlines()) == 1, err


def test_tables_with_a_baseline_checkpoint_have_a_movin_row_where_the_paper_has_one(trained, movin_trained, data_root):
    rep = sample.main(["--ckpt", str(trained / "best.pt"), "--baseline-ckpt", str(movin_trained / "best.pt"),
                       "--data-root", data_root, "--tables", "--steps", "1", "--max-seqs", "1", "--no-generalisation"])
    for table in rep["tables"]:
        labels = [r["label"] for r in rows(rep, table)]
        assert ("MOVIN" in labels) == (table in ("cmp_baselines", "cmp_baselines_ar")), (table, labels)


# --- sample.py --table K RUN...: seeds as mean and range, each row against Ours ------------------------------

@pytest.fixture(scope="module")
def other_runs(trained, tmp_path_factory):
    """Runs made from the `trained` checkpoint without training: "seed1", a run folder of its config at seed 1
    (its weights nudged, so its numbers differ), and "no_frame", its config with heading_frame=False (the frame
    has no parameters)."""
    d = tmp_path_factory.mktemp("other_runs")
    good = torch.load(trained / "best.pt", weights_only=True)
    model, g = Point2Pose.from_checkpoint(str(trained / "best.pt")), torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.02 * torch.randn(p.shape, generator=g))
    os.makedirs(d / "seed1")
    torch.save({**good, "model": model.state_dict(), "run": {**good["run"], "seed": 1}}, d / "seed1" / "best.pt")
    torch.save({**good, "config": {**good["config"], "heading_frame": False}}, d / "no_frame.pt")
    return {"seed1": d / "seed1", "no_frame": d / "no_frame.pt"}


def test_the_seeds_of_a_config_are_one_row_with_their_mean_and_range_judged_against_ours(trained, other_runs,
                                                                                         data_root, capsys):
    rep = sample.main(["--table", "ablation", str(other_runs["no_frame"]), str(trained), str(other_runs["seed1"]),
                       "--data-root", data_root, *QUICK])
    no_frame, ours = rows(rep, "ablation")                               # a row per config, in first-seen order
    assert ours["label"] == "Point2Pose_OT-CFM (Ours)" and [r["seed"] for r in ours["runs"]] == [0, 1]
    m = [r["mpjpe"] for r in ours["runs"]]
    assert m[0] != m[1] and ours["mpjpe"] == {"mean": pytest.approx(sum(m) / 2), "lo": min(m), "hi": max(m), "n": 2}
    assert ours["vs_ours"] == "Ours" and no_frame["vs_ours"] == sample.versus(no_frame["mpjpe"], ours["mpjpe"])
    assert "mean (range) over seeds 0 1" in capsys.readouterr().out


def test_the_main_table_has_a_row_per_model_and_preset_in_three_protocols(trained, movin_trained, tmp_path, data_root):
    good, paper = torch.load(trained / "best.pt", weights_only=True), Point2PoseConfig()
    recipe = {k: getattr(paper, k) for k in sample.CPU_PRESET}             # no parameter depends on these fields
    torch.save({**good, "config": {**good["config"], **recipe}, "run": {**good["run"], "preset": "paper"}},
               tmp_path / "paper.pt")
    rep = sample.main(["--table", "main", str(trained), str(tmp_path / "paper.pt"), str(movin_trained / "best.pt"),
                       "--data-root", data_root, *QUICK])
    sections = rep["tables"]["main"]["sections"]
    assert [[r["label"] for r in s["rows"]] for s in sections] == [[
        "Point2Pose_OT-CFM, cpu preset (Ours)", "Point2Pose_OT-CFM, paper preset", "MOVIN, cpu preset"]] * 3
    assert [(p["history"], p["init"], p["split"]) for p in (s["rows"][0]["protocol"] for s in sections)] == [
        ("gt", "gt", "test"), ("ar", "noise", "test"), ("ar", "noise", "long")]


def test_tables_joined_by_commas_are_the_tables_asked_alone(trained, other_runs, data_root):
    both = sample.main(["--table", "t,supp_ablation", str(trained), str(other_runs["seed1"]), "--data-root", data_root,
                        *QUICK])
    assert list(both["tables"]) == ["t", "supp_ablation"]
    alone = sample.main(["--table", "supp_ablation", str(trained), str(other_runs["seed1"]), "--data-root", data_root,
                         *QUICK])
    assert both["tables"]["supp_ablation"] == alone["tables"]["supp_ablation"]


def test_a_run_named_twice_counts_once(trained, data_root):
    rep = sample.main(["--table", "t", str(trained), str(trained / "best.pt"), "--data-root", data_root, *QUICK])
    (row,) = rows(rep, "t")
    assert row["mpjpe"]["n"] == 1


def test_a_run_that_cannot_be_read_or_has_other_data_is_one_line_and_the_others_are_evaluated(trained, tmp_path,
                                                                                             data_root, capsys):
    good = torch.load(trained / "best.pt", weights_only=True)
    torch.save({**good, "run": {**good["run"], "data_size": "default"}}, tmp_path / "other_data.pt")
    (tmp_path / "junk.pt").write_text("x")
    runs = [trained / "best.pt", tmp_path / "junk.pt", tmp_path / "missing", tmp_path / "other_data.pt", trained / "last.pt"]
    with pytest.raises(SystemExit) as e:
        sample.main(["--table", "cmp_baselines", *map(str, runs), "--data-root", data_root,
                     "--json", str(tmp_path / "t.json"), *QUICK])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    assert e.value.code == 1 and [ln.split(": ")[1] for ln in err] == list(map(str, runs[1:4])), err
    assert "data_size 'default' (others: 'tiny')" in err[2]
    table = rows(json.loads((tmp_path / "t.json").read_text()), "cmp_baselines")   # the json is written all the same
    assert [r["label"] for r in table] == ["repeat last frame", "constant velocity", "Point2Pose_OT-CFM (Ours)"]
    assert table[2]["mpjpe"]["n"] == 2                                     # best.pt and last.pt: one config


@pytest.mark.parametrize("flags, message", [
    (["--history", "ar"], "--history applies to --ckpt PATH, not to --table K RUN... (each row of a table has its protocol)"),
    (["--points", "32"], "--points applies to --ckpt PATH"),
    (["--tables"], "--tables applies to --ckpt PATH"),
    (["--gif", "{tmp}/seq.gif"], "--gif applies to --ckpt PATH"),
])
def test_a_table_of_runs_refuses_the_flags_of_one_checkpoint(trained, data_root, tmp_path, capsys, flags, message):
    flags = [f.replace("{tmp}", str(tmp_path)) for f in flags]
    code, err = run_main(sample, capsys, "--table", "t", trained, "--data-root", data_root, *flags)
    assert code == 2 and not list(tmp_path.iterdir())
    one_line(err, message)


def test_ablation_rows_name_the_fields_that_differ_from_ours_heading_frame_included(trained, other_runs, data_root):
    rep = sample.main(["--table", "ablation", str(other_runs["no_frame"]), str(trained), "--data-root", data_root,
                       *QUICK])
    assert [r["label"] for r in rows(rep, "ablation")] == ["Ours w/o heading frame (heading_frame=False)",
                                                           "Point2Pose_OT-CFM (Ours)"]


def test_sparse_table_rows_use_the_papers_window_for_their_N(trained, data_root, monkeypatch):
    assert sample.SPARSE_T1[128] == 2  # tab:cmp_sparse: T=4 -> T=2 at N=128, T=4 -> T=3 at N=256 and N=64
    argv = ["--table", "sparse", str(trained), "--data-root", data_root, *QUICK]
    monkeypatch.setitem(sample.SPARSE_T1, 64, 2)                         # the tiny checkpoint has N = 64
    assert rows(sample.main(argv), "sparse")[0]["label"] == "Point2Pose_OT-CFM (Ours): T=4 -> T=2, N=64"
    monkeypatch.delitem(sample.SPARSE_T1, 64)                            # an N the paper has no row for
    assert rows(sample.main(argv), "sparse")[0]["label"].endswith("T=4 -> T=3, N=64")
    assert rows(sample.main(argv + ["--infer-frames", "4"]), "sparse")[0]["label"].endswith("T=4 -> T=4, N=64")


def test_ours_is_the_row_without_an_ablation_nearest_to_the_cpu_preset_or_its_runs_preset():
    def run(preset="cpu", **fields):
        return [types.SimpleNamespace(cfg=Point2PoseConfig(**fields), run={"preset": preset})]
    cpu = sample.CPU_PRESET
    assert sample.reference([run(), run(**cpu, no_global=True), run(**cpu)]) == 2     # the cpu preset's config
    assert sample.reference([run(**cpu, regression=True), run(**{**cpu, "lr": 1e-3})]) == 1   # an ablation never
    assert sample.reference([run(**cpu, model="movin"), run(**cpu, T=2)]) == 1         # nor MOVIN
    assert sample.reference([run("paper", lr=1e-3), run("paper")]) == 1   # a paper run: nearest to the paper's


def test_samples_copy_of_the_cpu_preset_is_train_pys():
    assert sample.CPU_PRESET == train.PRESETS["cpu"]   # sample.py does not import train.py

def test_seed_stats_are_mean_and_range_and_overlapping_ranges_tie():
    assert sample.seed_stats([3.0, 1.0, 2.0]) == {"mean": 2.0, "lo": 1.0, "hi": 3.0, "n": 3}
    ours = sample.seed_stats([10.0, 12.0])
    assert sample.versus(sample.seed_stats([11.0, 15.0]), ours) == "tie"
    assert sample.versus(sample.seed_stats([12.0, 13.0]), ours) == "tie"         # touching ends overlap
    assert sample.versus(sample.seed_stats([8.0, 9.9]), ours) == "better"
    assert sample.versus(sample.seed_stats([12.5]), ours) == "worse"
    assert sample.versus(None, ours) == "" and sample.seed_stats([]) is None


def test_plot_tables_draws_a_bar_chart_per_table_of_the_runs(trained, data_root, tmp_path):
    sample.main(["--table", "supp_ablation", str(trained), "--plot-tables", str(tmp_path / "bars"), "--data-root",
                 data_root, *QUICK])
    assert open(tmp_path / "bars" / "table_supp_ablation.png", "rb").read(4) == b"\x89PNG"


def test_drift_plot_has_a_curve_per_model_and_trivial_baseline(trained, movin_trained, data_root, tmp_path):
    rep = sample.main(["--ckpt", str(trained / "best.pt"), "--baseline-ckpt", str(movin_trained / "best.pt"),
                       "--plot-drift", str(tmp_path / "drift.png"), "--data-root", data_root, "--steps", "1",
                       "--max-seqs", "2", "--no-generalisation"])
    curves = rep["drift_curves"]
    assert [k.split(" (")[0] for k in curves] == ["Point2Pose_OT-CFM", "MOVIN", "repeat last frame", "constant velocity"]
    c = curves["repeat last frame"]
    assert c["t"] == list(range(3, 12)) and all(lo <= hi for lo, hi in zip(c["q25"], c["q75"]))
    assert open(tmp_path / "drift.png", "rb").read(4) == b"\x89PNG"
    rep = sample.main(["--ckpt", str(trained / "best.pt"), "--plot-drift", str(tmp_path / "noise.png"), "--split",
                       "long", "--history", "ar", "--init", "noise", "--data-root", data_root, "--steps", "1",
                       "--no-generalisation"])
    assert list(rep["drift_curves"]) == ["Point2Pose_OT-CFM (T=4 -> T=4)"]   # no baseline extrapolating noise
    assert rep["eval"]["split"] == "long" and rep["drift_curves"][list(rep["drift_curves"])[0]]["t"][-1] == 109


def test_gif_with_a_baseline_checkpoint_shows_the_two_models_side_by_side(trained, movin_trained, data_root, tmp_path):
    from PIL import Image
    argv = ["--ckpt", str(trained / "best.pt"), "--data-root", data_root, "--steps", "1", "--max-seqs", "1",
            "--no-generalisation"]
    sample.main(argv + ["--gif", str(tmp_path / "one.gif")])
    sample.main(argv + ["--gif", str(tmp_path / "two.gif"), "--baseline-ckpt", str(movin_trained / "best.pt")])
    one, two = Image.open(tmp_path / "one.gif"), Image.open(tmp_path / "two.gif")
    assert two.format == "GIF" and two.size[0] == 2 * one.size[0] and two.n_frames == one.n_frames == 9


# --- slow tests: trainings, subprocesses and data builds (python -m pytest -m "not slow" runs the rest) -----------

SLOW_FIXTURES = {"trained", "movin_trained", "movin_overfit", "data_root", "tiny_train", "tiny_root", "other_runs"}
SLOW_TESTS = {
    "test_a_damaged_cache_is_reported_and_rebuilt", "test_end_to_end", "test_fused_views_have_more_points",
    "test_clis_report_a_malformed_npz_in_one_line_and_write_nothing", "test_every_ablation_builds_trains_one_step_and_samples",
    "test_train_bench_gives_gflops_against_the_matmul_peak_and_profiles_the_largest_ops",
    "test_dataset_is_deterministic_for_a_seed_and_n_changes_without_rebuilding", "test_the_18_actions_are_distinct",
    "test_gif_with_a_baseline_checkpoint_shows_the_two_models_side_by_side", "test_plots_write_png_and_gif",
    "test_overfitting_one_batch_loss_falls_5x_and_sample_recovers_joints", "test_overwrite_replaces_the_run",
    "test_resume_drops_a_torn_last_log_line", "test_resume_gives_the_same_losses",
    "test_sample_refuses_bad_flags_before_evaluating", "test_train_refuses_an_out_it_cannot_or_should_not_write",
    "test_train_refuses_bad_flags_before_anything_loads_or_is_written",
    "test_two_torchrun_processes_stopped_and_resumed_give_the_one_process_losses", "test_gpc_brings_noisy_clouds_back_to_the_body_surface"}
warnings.filterwarnings("ignore", message="Unknown pytest.mark.slow", category=pytest.PytestUnknownMarkWarning)
for _name, _test in list(globals().items()):
    if _name.startswith("test_") and callable(_test) and (
            _name in SLOW_TESTS or SLOW_FIXTURES & set(inspect.signature(_test).parameters)):
        globals()[_name] = pytest.mark.slow(_test)


# ---- bad input: data.py and sample.py

import errno  # noqa: E402  (this section's own import: the section is appended to the file)


def _raiser(exc):
    def raise_it(*args, **kwargs):
        raise exc
    return raise_it


def _small_ckpt(path, run=None, **fields):
    """An untrained checkpoint of the small test model (N = 64) in train.py's format, with its run options."""
    cfg = Point2PoseConfig(**{"N": 64, **SMALL, **fields})
    torch.manual_seed(0)
    point2pose.save_checkpoint(str(path), {"format": point2pose.FORMAT, "config": point2pose.config_to_dict(cfg),
                                           "model": point2pose.build_model(cfg).state_dict(), "step": 0,
                                           "run": {"dataset": "toy", "data_size": "tiny", "seed": 0, **(run or {})}})
    return path


def _interrupted_line(err, message):
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()]
    assert "Traceback" not in err and lines[-1] == f"interrupted: {message}", err
    assert sum("interrupted" in ln for ln in lines) == 1, err


def _full_disk(monkeypatch, module, name):
    """module.name (np.savez, json.dump) writes part of its output into its file, then raises ENOSPC, as a full
    disk does."""
    def full(*args, **kwargs):
        f = next(a for a in args if hasattr(a, "write"))
        f.write(b"partial" if "b" in f.mode else "partial")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(module, name, full)


def _read_only(path, monkeypatch):
    """Make the folder path read-only: chmod where permissions hold, else (root ignores them) probe_dir fails."""
    os.makedirs(path, exist_ok=True)
    if os.geteuid() != 0:
        os.chmod(path, 0o555)
        return
    real = data.probe_dir

    def probe(d):
        if os.path.realpath(d).startswith(os.path.realpath(path)):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS))
        return real(d)
    monkeypatch.setattr(data, "probe_dir", probe)


def test_outputs_are_kept_without_overwrite_and_an_input_is_never_an_output(tmp_path, capsys):
    _amass_file(tmp_path / "a.npz", 12, 30)
    (tmp_path / "keep.npz").write_bytes(b"earlier output")
    (tmp_path / "m.json").write_text('{"good": 1}')
    mocap = (tmp_path / "a.npz").read_bytes()
    for module, args, message in [
            (data, ["--render-amass", "a.npz", "--out", "keep.npz"], "--out keep.npz exists; give --overwrite to replace it"),
            (data, ["--render-amass", "a.npz", "--out", "a.npz", "--overwrite"], "--out a.npz is also an input (--render-amass a.npz)"),
            (data, ["--render-amass", "a.npz", "--out", "o.npz", "--show", "o.npz"], "--out and --show name one file, o.npz"),
            (sample, ["--ckpt", "a.npz", "--json", "m.json"], "--json m.json exists; give --overwrite to replace it"),
            (sample, ["--ckpt", "a.npz", "--json", "./a.npz", "--overwrite"], "--json ./a.npz is also an input (--ckpt a.npz)"),
            (sample, ["--table", "t", str(tmp_path), "--json", "best.pt"], "is also an input (RUN"),
            (sample, ["--ckpt", "x.pt", "--dataset", "npz:a.npz", "--plot", "a.npz", "--overwrite"], "--plot a.npz is also an input (--dataset a.npz)"),
            (sample, ["--ckpt", "x.pt", "--plot", "p.png", "--gif", "p.png"], "--plot and --gif name one file, p.png")]:
        with contextlib.chdir(tmp_path):
            code, err = run_main(module, capsys, *args)
        assert code == 2, (args, err)
        one_line(err, message)
    assert (tmp_path / "keep.npz").read_bytes() == b"earlier output" and (tmp_path / "a.npz").read_bytes() == mocap
    assert (tmp_path / "m.json").read_text() == '{"good": 1}'
    assert sorted(os.listdir(tmp_path)) == ["a.npz", "keep.npz", "m.json"]
    code, _ = run_main(data, capsys, "--render-amass", tmp_path / "a.npz", "--out", tmp_path / "keep.npz", "--overwrite")
    assert code == 0 and data.NpzSequences(str(tmp_path / "keep.npz"), T=4, N=32).num_sequences == 1


def _amass_bad(path, **change):
    _amass_file(path, 12, 30)
    arrays = dict(np.load(path))
    arrays.update(change)
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})


@pytest.mark.parametrize("write, message", [
    (lambda p: _amass_bad(p, poses=np.zeros((12, 100))),
     "'poses' has shape (12, 100), expected (F, 72) SMPL, (F, 156) SMPL-H or (F, 165) SMPL-X"),
    (lambda p: _amass_bad(p, poses=np.full((12, 156), np.nan)), "'poses' has NaN or inf at frames 0, 1, 2, 3, 4, ..."),
    (lambda p: _amass_bad(p, trans=np.r_[np.zeros((11, 3)), [[0, np.inf, 0]]]), "'trans' has NaN or inf at frame 11"),
    (lambda p: _amass_bad(p, trans=np.zeros((12, 2))), "'trans' has shape (12, 2), expected (F, 3) with F = 12"),
    (lambda p: _amass_bad(p, trans=None), "missing key 'trans', expected trans (F, 3)"),
    (lambda p: _amass_bad(p, trans=np.full((12, 3), 900.0)), "'trans' reaches 900, expected (F, 3) pelvis positions in metres"),
    (lambda p: _amass_bad(p, mocap_framerate=np.array(np.inf)), "'mocap_framerate' is inf, expected one number in [1, 1000] fps"),
    (lambda p: _amass_bad(p, mocap_framerate=np.array(1e-9)), "'mocap_framerate' is 1e-09, expected one number"),
    (lambda p: _amass_bad(p, mocap_framerate=np.array(np.nan)), "'mocap_framerate' is nan"),
    (lambda p: _amass_bad(p, mocap_framerate=np.array([30.0, 60.0])), "'mocap_framerate' has shape (2,)"),
    (lambda p: _amass_bad(p, poses=np.zeros((1, 72)), trans=np.zeros((1, 3))), "'poses' has 1 frame at 30 fps, expected"),
    (lambda p: p.write_bytes(b""), "empty file, expected an .npz archive"),
    (lambda p: (_amass_file(p, 12, 30), p.write_bytes(p.read_bytes()[:500])), "unreadable .npz (truncated or corrupt?)"),
    (lambda p: np.save(open(p, "wb"), np.zeros((12, 156))), "a single .npy array, expected an .npz archive"),
    (lambda p: p.write_text("poses,trans\n0,0\n"), "not an .npz archive"),
])
def test_render_amass_checks_every_file_before_rendering_and_names_the_file_the_key_and_what_was_expected(
        tmp_path, capsys, monkeypatch, write, message):
    _amass_file(tmp_path / "good.npz", 12, 30)
    write(tmp_path / "bad.npz")
    rendered = []
    monkeypatch.setattr(data, "_render_clip", lambda *a: rendered.append(a))
    code, err = run_main(data, capsys, "--render-amass", tmp_path / "good.npz", tmp_path / "bad.npz", "--out",
                         tmp_path / "out.npz")
    assert code == 2 and not rendered and sorted(os.listdir(tmp_path)) == ["bad.npz", "good.npz"]
    one_line(err, f"{tmp_path / 'bad.npz'}: {message}")


def test_a_baseline_must_be_another_model_on_the_same_skeleton_and_data(tmp_path, capsys):
    ours = _small_ckpt(tmp_path / "ours.pt")
    movin = _small_ckpt(tmp_path / "movin.pt", **MOVIN_SMALL)
    itop = (-1, 0, 1, 1, 1, 3, 4, 5, 6, 0, 0, 9, 10, 11, 12)
    movin15 = _small_ckpt(tmp_path / "movin15.pt", {"dataset": "npz:itop.npz"}, J=15, parents=itop, **MOVIN_SMALL)
    movin_big = _small_ckpt(tmp_path / "movin_default.pt", {"data_size": "default"}, **MOVIN_SMALL)
    for ckpt, base, message in [
            (ours, ours, f"--baseline-ckpt {ours} is a Point2Pose_OT-CFM checkpoint and --ckpt {ours} a Point2Pose_OT-CFM"
                         " one; expected a MOVIN baseline"),
            (movin, movin, "is a MOVIN checkpoint and --ckpt"),
            (ours, movin15, "trained on other data or another skeleton than --ckpt"),
            (ours, movin15, "J 15 (--ckpt: 24), parents (-1, 0, 1, 1, 1, 3"),
            (ours, movin_big, "data_size 'default' (--ckpt: 'tiny')")]:
        code, err = run_main(sample, capsys, "--ckpt", ckpt, "--baseline-ckpt", base, "--tables", "--data-root",
                             tmp_path / "cache")
        assert code == 2 and not (tmp_path / "cache").exists(), err   # refused before any data loads
        one_line(err, message)


def test_a_checkpoint_on_data_of_another_skeleton_is_one_line_naming_both(tmp_path, capsys):
    itop = (-1, 0, 1, 1, 1, 3, 4, 5, 6, 0, 0, 9, 10, 11, 12)
    np.savez(tmp_path / "itop.npz", **_npz_arrays(J=15, parents=itop))
    ours = _small_ckpt(tmp_path / "ours.pt")
    code, err = run_main(sample, capsys, "--ckpt", ours, "--dataset", f"npz:{tmp_path / 'itop.npz'}")
    assert code == 2
    one_line(err, "another skeleton: the checkpoint's has J=24 joints, the data's J=15")


def test_the_summary_names_the_npz_file_it_evaluated_and_long_action_names_keep_their_columns(tmp_path, capsys):
    long = "a_motion_capture_take_named_as_its_file_is"                 # longer than any toy family
    arr = _npz_arrays(frames=(6, 5))
    arr["actions"] = np.array([long] * 6 + ["walk"] * 5)
    np.savez(tmp_path / "real.npz", **arr)
    ckpt = _small_ckpt(tmp_path / "ours.pt")                           # trained on toy, evaluated on the file
    capsys.readouterr()
    sample.main(["--ckpt", str(ckpt), "--dataset", f"npz:{tmp_path / 'real.npz'}", "--steps", "1"])
    out = capsys.readouterr().out.splitlines()
    assert any(ln.startswith(f"Point2Pose_OT-CFM on npz:{tmp_path / 'real.npz'}; history gt") for ln in out)
    cell = r"\s+\d+\.\d /\s*\d+\.\d /\s*\d+\.\d"                          # mpjpe / pa / angle, apart
    assert sum(bool(re.fullmatch(rf"\s+({long}|walk)({cell}){{3}}", ln)) for ln in out) == 2, out


def test_the_main_table_on_npz_data_leaves_out_the_toys_long_split(tmp_path):
    np.savez(tmp_path / "test.npz", **_npz_arrays())
    ours = _small_ckpt(tmp_path / "ours.pt")                           # trained on toy, evaluated on the file
    sample.main(["--table", "main", str(ours), "--dataset", f"npz:{tmp_path / 'test.npz'}", "--steps", "1",
                 "--json", str(tmp_path / "main.json")])
    sections = json.load(open(tmp_path / "main.json"))["tables"]["main"]["sections"]
    assert [s["title"] for s in sections] == [sample.GT, "rollouts from noise"]


def test_a_run_that_is_no_row_of_its_table_is_one_line_naming_it_and_the_field(tmp_path, capsys):
    np.savez(tmp_path / "test.npz", **_npz_arrays())
    ours = _small_ckpt(tmp_path / "ours.pt", {"dataset": f"npz:{tmp_path / 'test.npz'}"})
    other_lr = _small_ckpt(tmp_path / "lr.pt", {"dataset": f"npz:{tmp_path / 'test.npz'}"}, lr=1e-3)
    code, err = run_main(sample, capsys, "--table", "t", ours, other_lr, "--steps", "1", "--json", tmp_path / "t.json")
    assert code == 1 and "Traceback" not in err                     # the error line, then the others' evaluation
    assert [ln for ln in err.splitlines() if ln.startswith("error:")] == [
        f"error: {other_lr}: not a row of t, whose rows differ from Ours ({ours}) in T only: lr=0.001 (Ours: 0.0001)"]
    rep = json.loads((tmp_path / "t.json").read_text())                # the others' table is made all the same
    assert [r["label"] for r in rows(rep, "t")] == ["Point2Pose_OT-CFM (Ours): T=4 -> T=3"]


def test_clouds_without_extent_are_refused_naming_the_file_and_the_frames(tmp_path, capsys):
    arr = _npz_arrays()
    np.savez(tmp_path / "zero.npz", **{**arr, "points": np.zeros_like(arr["points"])})
    one = arr["points"].copy()
    one[arr["cloud_sizes"][:3].sum():arr["cloud_sizes"][:4].sum()] = [0.1, 0.2, 0.3]   # frame 3: one point, copied
    np.savez(tmp_path / "flat.npz", **{**arr, "points": one})
    with pytest.raises(ValueError) as e:
        data.NpzSequences(str(tmp_path / "flat.npz"), T=4, N=16)
    assert str(e.value).startswith(f"{tmp_path / 'flat.npz'}: the cloud of frame 3 has no extent (all its points equal)")
    ckpt = _small_ckpt(tmp_path / "ours.pt")
    code, err = run_main(sample, capsys, "--ckpt", ckpt, "--dataset", f"npz:{tmp_path / 'zero.npz'}", "--json",
                         tmp_path / "m.json")
    assert code == 1 and not (tmp_path / "m.json").exists()
    one_line(err, f"{tmp_path / 'zero.npz'}: the clouds of frames 0, 1, 2, 3, 4, ... (11 of them) have no extent")


def test_a_read_only_cache_folder_is_one_line_before_the_build(tmp_path, capsys, monkeypatch):
    ro = tmp_path / "ro"
    _read_only(ro, monkeypatch)
    monkeypatch.setattr(data, "build", lambda *a, **k: pytest.fail("built into a read-only folder"))
    code, err = run_main(data, capsys, "--build", "--size", "tiny", "--root", ro)
    assert code == 1 and not os.listdir(ro)
    one_line(err, f"cannot write the cache in {ro} (")
    code, err = run_main(sample, capsys, "--ckpt", _small_ckpt(tmp_path / "ours.pt"), "--data-root", ro)
    assert code == 1 and not os.listdir(ro)
    one_line(err, f"cannot write the cache in {ro} (")


def test_a_full_disk_is_one_line_at_the_failing_write_and_leaves_no_temporary_file(tmp_path, capsys, monkeypatch):
    real_takes = data.takes
    monkeypatch.setattr(data, "takes", lambda size, seed: real_takes(size, seed)[8:9])   # one take: a quick build
    _full_disk(monkeypatch, np, "savez")
    with pytest.raises(ValueError) as e:                               # the cache
        data.ToyMVPose3D("val", N=64, size="tiny", root=str(tmp_path / "cache"), workers=1)
    cache = data.cache_path(str(tmp_path / "cache"), "tiny", 0, 1)
    assert str(e.value).startswith(f"could not write {cache} (No space left on device); give a writable cache folder")
    assert not os.listdir(tmp_path / "cache")
    monkeypatch.undo()
    _amass_file(tmp_path / "a.npz", 12, 30)                            # data.py --render-amass --out
    (tmp_path / "out.npz").write_bytes(b"earlier output")
    _full_disk(monkeypatch, np, "savez")
    code, err = run_main(data, capsys, "--render-amass", tmp_path / "a.npz", "--out", tmp_path / "out.npz", "--overwrite")
    assert code == 1 and (tmp_path / "out.npz").read_bytes() == b"earlier output"
    one_line(err, f"could not write {tmp_path / 'out.npz'} (No space left on device)")
    monkeypatch.undo()
    np.savez(tmp_path / "test.npz", **_npz_arrays())                   # sample.py --json
    (tmp_path / "m.json").write_text('{"good": 1}')
    _full_disk(monkeypatch, json, "dump")
    code, err = run_main(sample, capsys, "--ckpt", _small_ckpt(tmp_path / "ours.pt"), "--dataset",
                         f"npz:{tmp_path / 'test.npz'}", "--steps", "1", "--json", tmp_path / "m.json", "--overwrite")
    assert code == 1 and (tmp_path / "m.json").read_text() == '{"good": 1}'
    one_line(err, f"could not write --json {tmp_path / 'm.json'} (No space left on device)")
    assert not [n for n in os.listdir(tmp_path) if ".tmp" in n]


def test_ctrl_c_is_one_line_of_what_was_saved_and_exit_code_130(tmp_path, capsys, monkeypatch):
    _amass_file(tmp_path / "a.npz", 12, 30)
    monkeypatch.setattr(data, "render_take", _raiser(KeyboardInterrupt))
    code, err = run_main(data, capsys, "--render-amass", tmp_path / "a.npz", "--out", tmp_path / "out.npz")
    assert code == 130 and not (tmp_path / "out.npz").exists()
    _interrupted_line(err, "nothing written")
    np.savez(tmp_path / "test.npz", **_npz_arrays())
    (tmp_path / "m.json").write_text('{"good": 1}')
    monkeypatch.setattr(sample, "evaluate", _raiser(KeyboardInterrupt))
    code, err = run_main(sample, capsys, "--ckpt", _small_ckpt(tmp_path / "ours.pt"), "--dataset",
                         f"npz:{tmp_path / 'test.npz'}", "--json", tmp_path / "m.json", "--overwrite")
    assert code == 130 and (tmp_path / "m.json").read_text() == '{"good": 1}'
    _interrupted_line(err, "nothing written")
    assert sorted(os.listdir(tmp_path)) == ["a.npz", "m.json", "ours.pt", "test.npz"]


def _terminal_popen(argv):
    """argv started as from a terminal, in a process group of its own: with SIGINT at its default (a process started
    from a background job inherits SIGINT ignored, and a Ctrl-C test would then test nothing)."""
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _children(pid):
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return f.read().split()
    except OSError:
        return []


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists(f"/proc/{os.getpid()}/task/{os.getpid()}/children"), reason="needs Linux /proc")
def test_ctrl_c_in_the_builds_worker_pool_is_one_line_without_a_traceback(tmp_path):
    """A real Ctrl-C reaches the whole process group (the terminal's): the build's workers ignore it."""
    p = _terminal_popen([sys.executable, os.path.join(HERE, "data.py"), "--build", "--root", tmp_path / "cache"])
    t0 = time.time()
    while len(_children(p.pid)) < 2 and time.time() - t0 < 120:    # the two workers render
        time.sleep(0.05)
    time.sleep(0.5)
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130 and not os.listdir(tmp_path / "cache")
    _interrupted_line(err, "nothing written")


# ---- bad input: train.py

import pathlib  # noqa: E402  (this section's own imports: the section is appended to the file)
import shutil  # noqa: E402


def _train_one_line(err, message):
    """One line, the last, naming the problem; no traceback (one_line, for train.py's errors and its Ctrl-C)."""
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()]
    assert "Traceback" not in err and lines and message in lines[-1], err
    assert sum(ln.startswith(("error:", "interrupted")) for ln in lines) == 1, err


def _files(d):
    """{name: bytes} of the files under d (nothing written wrong: the same before and after)."""
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(pathlib.Path(d).rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory, data_root):
    """A tiny run of 2 epochs (4 steps, the rate halved from step 2) stopped after step 1, to resume."""
    out = tmp_path_factory.mktemp("stopped")
    train.main(train_args(out, data_root, "--epochs", "2", "--stop-after", "1"))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("flags, message", [
    (["--generative", "dm"], "was trained with generative='cfm'; the flags give generative='dm' (a resume continues"),
    (["--heading-frame", "false"], "heading_frame=True; the flags give heading_frame=False"),
    (["--batch-size", "16"], "batch_size=32; the flags give batch_size=16"),
    (["--dataset", "npz:a.npz,b.npz"], "dataset='toy'; the flags give dataset='npz:a.npz,b.npz'"),
    (["--preset", "paper"], "preset='cpu'; the flags give preset='paper'"),
    (["--data-size", "default"], "data_size='tiny'; the flags give data_size='default'"),
    (["--views", "2"], "views=1; the flags give views=2"),
    (["--gpc"], "gpc=False; the flags give gpc=True"),
    (["--seed", "1"], "seed=0; the flags give seed=1"),
    (["--val-windows", "8"], "val_windows=256; the flags give val_windows=8"),
    (["--epochs", "1"], "epochs=2; the flags give epochs=1"),                     # fewer: the halving would move
    (["--I", "8", "--lr", "1e-3"], "was trained with I=4, lr=0.0003; the flags give I=8, lr=0.001"),
    (["--z-dim", "4"], "--z-dim: MOVIN only (--model movin); this run (Point2Pose_cfm) does not read it"),
])
def test_resume_refuses_a_changed_config_naming_each_field_old_and_new(stopped_run, data_root, capsys, flags, message):
    before = _files(stopped_run)
    code, err = run_main(train, capsys, "--resume", "--out", stopped_run, "--data-root", data_root, *flags)
    assert code == 2 and _files(stopped_run) == before
    one_line(err, message)


@pytest.mark.slow
def test_resume_allows_what_does_not_change_the_runs_math(stopped_run, data_root):
    cfg = train.main(["--resume", "--out", str(stopped_run), "--data-root", data_root, "--dry-run", "--threads", "1",
                      "--device", "cpu", "--log-every", "5", "--eval-every", "7", "--stop-after", "3", "--epochs", "3",
                      "--preset", "cpu", "--seed", "0", "--data-size", "tiny", "--generative", "cfm", "--val-windows", "256"])
    assert cfg.epochs == 3 and cfg.batch_size == 32 and cfg.generative == "cfm"


@pytest.mark.slow
def test_more_epochs_resume_as_the_longer_run_before_the_halving_and_are_refused_after_it(tmp_path, data_root, capsys):
    longer, resumed = tmp_path / "longer", tmp_path / "resumed"
    train.main(train_args(longer, data_root, "--epochs", "3"))                    # 6 steps, halved from step 4
    train.main(train_args(resumed, data_root, "--epochs", "2", "--stop-after", "1"))   # halved from step 2
    train.main(["--resume", "--out", str(resumed), "--data-root", data_root, "--epochs", "3", "--log-every", "1",
                "--eval-every", "2"])
    assert losses(resumed) == losses(longer) and len(losses(longer)) == 6          # exactly, step by step
    past = tmp_path / "past"
    train.main(train_args(past, data_root, "--epochs", "2", "--stop-after", "3"))  # at step 3, past the halving
    before = _files(past)
    code, err = run_main(train, capsys, "--resume", "--out", past, "--data-root", data_root, "--epochs", "3")
    assert code == 2 and _files(past) == before
    one_line(err, "--epochs 3 would halve the rate at step 4, not 2, but")


@pytest.mark.slow
@pytest.mark.parametrize("change, message", [
    (lambda c: {**c, "step": "1"}, "'step' is '1', expected an integer >= 0"),
    (lambda c: {**c, "step": 1.0}, "'step' is 1.0, expected an integer >= 0"),
    (lambda c: {**c, "step": -3}, "'step' is -3"),
    (lambda c: {**c, "metrics": [1]}, "'metrics' is not a dict with a number 'best_val_mpjpe'"),
    (lambda c: {k: v for k, v in c.items() if k != "rng"}, "'rng' lacks the byte tensors 'torch', 'generator'"),
    (lambda c: {**c, "run": "toy"}, "'run' is not a dict of preset (str), seed (int)"),
    (lambda c: {**c, "run": {**c["run"], "seed": "0"}}, "'run' is not a dict of"),
    (lambda c: {**c, "optimizer": None}, "'optimizer' is not an optimizer's state dict"),
    (lambda c: {**c, "optimizer": {"state": {}, "param_groups": []}}, "optimizer or RNG state does not fit the run"),
    (lambda c: {**c, "rng": {**c["rng"], "torch": c["rng"]["torch"][:10]}}, "optimizer or RNG state does not fit"),
    (lambda c: {**c, "step": 999}, "is at step 999, past the run's 4 steps"),
])
def test_a_last_pt_with_a_malformed_run_state_is_one_line(stopped_run, data_root, tmp_path, capsys, change, message):
    out = tmp_path / "run"
    out.mkdir()
    torch.save(change(torch.load(stopped_run / "last.pt", weights_only=True)), out / "last.pt")
    before = _files(out)
    code, err = run_main(train, capsys, "--resume", "--out", out, "--data-root", data_root)
    assert code == 1 and _files(out) == before
    one_line(err, message)


@pytest.mark.parametrize("flags, message", [
    (["--model", "movin", "--generative", "dm"], "--generative: Point2Pose only (--model point2pose); this run (MOVIN) "
                                                 "does not read it"),
    (["--model", "movin", "--I", "8", "--joint-denoiser"], "--I, --joint-denoiser: Point2Pose only"),
    (["--model", "movin", "--history-self-p", "0.5", "--heading-frame"], "--heading-frame: Point2Pose only"),
    (["--model", "movin", "--d-denoiser", "64", "--k1", "32"], "--k1, --d-denoiser: Point2Pose only"),
    (["--z-dim", "8"], "--z-dim: MOVIN only (--model movin); this run (Point2Pose_cfm) does not read it"),
    (["--beta", "0.1", "--experts", "2"], "--beta, --experts: MOVIN only"),
    (["--generative", "dm", "--sigma", "0.5"], "--sigma: OT-CFM only (--generative cfm); this run (Point2Pose_dm) "
                                              "does not read it"),
    (["--schedule", "linear", "--eta", "0.5"], "--schedule, --eta: DM only (--generative dm); this run (Point2Pose_cfm)"),
])
def test_flags_that_do_not_apply_to_the_run_are_refused_with_the_reason(tmp_path, capsys, flags, message):
    code, err = run_main(train, capsys, "--out", tmp_path / "out", "--data-root", tmp_path / "cache", *flags)
    assert code == 2 and not list(tmp_path.iterdir())
    one_line(err, message)


def test_a_presets_values_and_the_fields_of_the_run_are_not_refused(tmp_path):
    cfg = train.main(["--dry-run", "--out", str(tmp_path / "o"), "--model", "movin", "--z-dim", "8", "--beta", "0.1",
                      "--experts", "2", "--G", "16", "--d-model", "64", "--sa-nsample", "8", "--lr", "1e-3"])
    assert cfg.model == "movin" and cfg.heading_frame is False          # the cpu preset's Point2Pose fields: not given
    cfg = train.main(["--dry-run", "--out", str(tmp_path / "o"), "--generative", "dm", "--schedule", "linear",
                      "--eta", "0.5"])
    assert cfg.heading_frame is True and cfg.schedule == "linear"


@pytest.mark.slow
def test_a_batch_larger_than_the_training_set_is_refused(tmp_path, data_root, capsys):
    code, err = run_main(train, capsys, *train_args(tmp_path / "out", data_root, "--batch-size", "1000"))
    assert code == 2 and not _files(tmp_path / "out")
    one_line(err, "--batch-size 1000 is larger than the training set: 72 windows of --dataset toy --data-size tiny; "
                  "give --batch-size 72 or less")


@pytest.mark.parametrize("val", ["{a}", "{tmp}/./a.npz", "{tmp}/link.npz", "{tmp}/hard.npz"])
def test_train_and_val_must_be_two_files(tmp_path, capsys, val):
    np.savez(tmp_path / "a.npz", **_npz_arrays())
    os.symlink(tmp_path / "a.npz", tmp_path / "link.npz")
    os.link(tmp_path / "a.npz", tmp_path / "hard.npz")
    spec = f"npz:{tmp_path / 'a.npz'},{val.format(a=tmp_path / 'a.npz', tmp=tmp_path)}"
    code, err = run_main(train, capsys, "--out", tmp_path / "out", "--dataset", spec, *TINY)
    assert code == 2 and not (tmp_path / "out").exists()
    one_line(err, "training and validation are one file; best.pt would be chosen on the training data")


def _torchrun_exit_codes(out):
    """The exit code of each failed process in torchrun's report."""
    return [int(ln.split(":")[1].split("(")[0]) for ln in out.splitlines() if ln.strip().startswith("exitcode")]


@pytest.mark.slow
@pytest.mark.parametrize("case, code, message", [
    ("run in --out", 1, "already holds a run"),                                 # before the process group
    ("batch", 2, "--batch-size 1000 is larger than the training set"),          # every process, after the data
    ("split", 2, "--batch-size 33 is the global batch; it must be divisible by the 2 processes"),   # before the group
    ("npz", 1, "'rotations'[0, 0] is not a rotation"),                          # rank 0 reads first, the others wait
])
def test_torchrun_failures_are_one_line_from_rank_0_and_one_exit_code(trained, data_root, tmp_path, case, code, message):
    out = trained if case == "run in --out" else tmp_path / "out"
    args = {"run in --out": [], "batch": ["--batch-size", "1000"], "split": ["--batch-size", "33"]}.get(case)
    if args is None:
        np.savez(tmp_path / "bad.npz", **_broken_npz(_npz_arrays(), "rotations", np.full((11, 24, 3, 3), 5.0)))
        np.savez(tmp_path / "val.npz", **_npz_arrays())
        args = ["--dataset", f"npz:{tmp_path / 'bad.npz'},{tmp_path / 'val.npz'}", "--batch-size", "4"]
    before = _files(trained)
    rc, log_ = torchrun(2, *train_args(out, data_root, *args))
    errors = [ln for ln in log_.splitlines() if ln.startswith("error:")]
    assert rc != 0 and len(errors) == 1 and message in errors[0], log_
    assert _torchrun_exit_codes(log_) == [code, code], log_                     # no SIGTERM (-15) from torchrun
    assert 'train.py", line' not in log_ and "[rank" not in log_, log_          # no process's own traceback
    assert _files(trained) == before and (case == "run in --out" or not out.exists())


def test_a_read_only_or_full_out_or_data_root_is_one_line_before_the_data_loads(tmp_path, capsys, monkeypatch,
                                                                                  data_root):
    real_probe = data.probe_dir
    for flag, where, line in (("--out", tmp_path / "ro_out", "--out {} is not a writable directory"),
                              ("--data-root", tmp_path / "ro_cache", "cannot write the cache in {}")):
        def read_only(d):  # as root, chmod 0o555 does not stop a write: the probe meets EROFS instead
            if os.path.realpath(d) == os.path.realpath(where):
                raise OSError(30, "Read-only file system")
            return real_probe(d)
        monkeypatch.setattr(data, "probe_dir", read_only)
        if flag == "--out":  # an existing folder (a new one is probed in its nearest existing parent)
            os.makedirs(where)
        args = {"--out": tmp_path / "out", "--data-root": tmp_path / "cache", flag: where}
        code, err = run_main(train, capsys, *itertools.chain(*args.items()), "--data-size", "tiny", *TINY)
        assert code == 1 and not (tmp_path / "cache").exists() and not _files(tmp_path)
        one_line(err, line.format(where) + " (Read-only file system)")
    monkeypatch.setattr(data, "probe_dir", real_probe)
    monkeypatch.setattr(shutil, "disk_usage", lambda d: types.SimpleNamespace(total=10 ** 9, used=10 ** 9, free=1000))
    code, err = run_main(train, capsys, "--out", tmp_path / "out", "--data-root", tmp_path / "cache", *TINY)
    assert code == 1 and not (tmp_path / "cache").exists() and not _files(tmp_path)
    one_line(err, f"--out {tmp_path / 'out'} has 0.00 MB free; the run's checkpoints need about")
    monkeypatch.undo()
    train.main(train_args(tmp_path / "rw", data_root, "--stop-after", "1"))   # the cache now holds all a run needs
    where = data_root                                 # read_only's folder now: read-only, with nothing to write
    monkeypatch.setattr(data, "probe_dir", read_only)
    train.main(train_args(tmp_path / "ro_ok", data_root, "--stop-after", "1"))   # it trains


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores the permissions of a read-only folder")
def test_a_chmod_read_only_data_root_is_one_line(tmp_path, capsys):
    (tmp_path / "cache").mkdir(mode=0o555)
    code, err = run_main(train, capsys, "--out", tmp_path / "out", "--data-root", tmp_path / "cache", *TINY)
    assert code == 1 and not os.listdir(tmp_path / "cache")
    one_line(err, "cannot write the cache in")


@pytest.mark.slow
def test_a_full_disk_while_the_resumed_log_is_rewritten_keeps_the_old_log(tmp_path, data_root, capsys, monkeypatch):
    train.main(train_args(tmp_path, data_root, "--epochs", "2", "--stop-after", "3"))
    before = _files(tmp_path)

    def full(path, mode="r", *a, **k):  # train.py's open: a write of the log's temporary copy meets a full disk
        if ".tmp" in str(path) and "w" in mode:
            raise OSError(28, "No space left on device")
        return open(path, mode, *a, **k)
    monkeypatch.setattr(train, "open", full, raising=False)
    code, err = run_main(train, capsys, "--resume", "--out", tmp_path, "--data-root", data_root)
    assert code == 1 and _files(tmp_path) == before                              # no .tmp left, the old log kept
    one_line(err, f"could not write {tmp_path / 'log.jsonl'} (No space left on device)")


@pytest.mark.slow
@pytest.mark.parametrize("where", ["data", "setup"])
def test_ctrl_c_before_the_first_step_is_one_line_and_writes_nothing(tmp_path, data_root, capsys, monkeypatch, where):
    def interrupt(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(*{"data": (data, "make_dataset"), "setup": (train, "setup")}[where], interrupt)
    code, err = run_main(train, capsys, *train_args(tmp_path / "out", data_root))
    assert code == 130 and not _files(tmp_path)
    _train_one_line(err, "interrupted before the first step: nothing saved")


@pytest.mark.slow
@pytest.mark.parametrize("presses", [1, 2])
def test_ctrl_c_during_a_step_is_one_line_exit_130_and_resumes_exactly(tmp_path, data_root, capsys, monkeypatch, presses):
    full, split = tmp_path / "full", tmp_path / "split"
    train.main(train_args(full, data_root, "--epochs", "2"))
    real_loss, calls = point2pose.Point2Pose.loss, []

    def loss(self, *a, **k):
        calls.append(1)
        for _ in range(presses if len(calls) == 3 else 0):   # during step 3: once (saved after it) or twice (quit)
            os.kill(os.getpid(), signal.SIGINT)
        return real_loss(self, *a, **k)
    monkeypatch.setattr(point2pose.Point2Pose, "loss", loss)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        code, err = run_main(train, capsys, *train_args(split, data_root, "--epochs", "2"))
    finally:
        signal.signal(signal.SIGINT, before)
    step = 3 if presses == 1 else 2                                   # twice: step 3 never ends; last.pt is step 2's
    assert code == 130 and torch.load(split / "last.pt", weights_only=True)["step"] == step
    _train_one_line(err, f"interrupted at step {step}: saved {split / 'last.pt'} (continue with --resume --out {split})")
    monkeypatch.setattr(point2pose.Point2Pose, "loss", real_loss)
    train.main(["--resume", "--out", str(split), "--data-root", data_root, "--log-every", "1", "--eval-every", "2"])
    assert losses(split) == losses(full)                              # exactly, step by step


@pytest.mark.slow
def test_a_real_ctrl_c_twice_ends_train_py_with_one_line_and_no_traceback(tmp_path, data_root):
    p = _terminal_popen([sys.executable, os.path.join(HERE, "train.py"), "--threads", "1",
                         *train_args(tmp_path / "out", data_root, "--epochs", "500", "--eval-every", "1000")])
    for line in p.stdout:                                             # the terminal's Ctrl-C: the process group
        if line.startswith("baselines"):
            break
    time.sleep(1)
    os.killpg(p.pid, signal.SIGINT)
    time.sleep(0.05)
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    _train_one_line(err, "interrupted at step ")


# ---- bad input: the streaming tracker

def test_the_tracker_refuses_what_it_cannot_do_right_in_one_line():
    model = Point2Pose(Point2PoseConfig(**{**SMALL, "N": 64, "I": 2})).eval()
    for kw, message in ((dict(frames=0), r"frames must be an integer in \[2, T=4\], got 0"),
                        (dict(n_points=0), r"n_points must be an integer in \[max\(G, M\), N\] = \[16, 64\] \(more "
                                           r"would pad every cloud with copies\), got 0"),
                        (dict(n_points=640), r"n_points must be an integer in \[max\(G, M\), N\] .* got 640"),
                        (dict(method="dm"), r"method must be the model's own, 'cfm', got 'dm'"),
                        (dict(steps=3), r"steps must be an integer in \[1, I=2\], got 3"),
                        (dict(batch=0), r"batch must be an integer >= 1, got 0")):
        with pytest.raises(ValueError, match="^" + message + "$"):
            point2pose.Point2PoseTracker(model, **kw)
    movin = point2pose.Movin(Point2PoseConfig(N=64, **MOVIN_SMALL))
    with pytest.raises(ValueError, match="^MOVIN samples in one pass: steps must be None, got 2$"):
        point2pose.Point2PoseTracker(movin, steps=2)
    tracker = point2pose.Point2PoseTracker(model, generator=torch.Generator().manual_seed(0))
    body = torch.randn(300, 3, generator=torch.Generator().manual_seed(1)) * 0.3 + 2   # metres: a body's size
    for cloud, unit in ((body * 1000, "millimetres?"), (torch.full((300, 3), 2.0), "no body in it")):
        with pytest.raises(ValueError, match=r"^a cloud spans .* the tracker takes clouds in metres holding a body \("
                                             + unit.replace("?", r"\?") + r"\)$"):
            tracker.step(cloud)
    with pytest.raises(ValueError, match=r"^got 0 clouds for streams \[\] of a tracker of batch 1$"):
        tracker.step([], streams=[])
    with pytest.raises(ValueError, match=r"^points must be one cloud \(n, 3\) or B clouds \(B, n, 3\), got shape "
                                         r"\(300, 3, 1\)$"):
        tracker.step(body[..., None])
    assert tracker.step(body)[0].shape == (24, 9)                          # the refusals changed nothing


def test_the_tracker_takes_a_numpy_cloud_as_the_tensor_it_holds():
    model = Point2Pose(Point2PoseConfig(**{**SMALL, "N": 64, "I": 2})).eval()
    body = torch.randn(6, 300, 3, generator=torch.Generator().manual_seed(1)) * 0.3 + 2
    poses = []
    for form in (lambda c: c, lambda c: c.double().numpy(), lambda c: [c.numpy()]):
        tracker = point2pose.Point2PoseTracker(model, generator=torch.Generator().manual_seed(0))
        poses.append(torch.stack([tracker.step(form(c))[0].reshape(24, 9) for c in body]))
    assert torch.allclose(poses[0], poses[1], atol=1e-5) and torch.equal(poses[0], poses[2])
