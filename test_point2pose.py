"""The paper's claims, one test each. Run: python -m pytest -q test_point2pose.py"""
import itertools
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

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
    model = Point2Pose(Point2PoseConfig(sigma=0.0, **SMALL))
    g = torch.Generator().manual_seed(11)
    x1 = torch.randn(6, 24, 9, generator=g)
    z0 = model._ot_noise(x1, torch.Generator().manual_seed(12))
    eps = torch.randn(6, 24, 9, generator=torch.Generator().manual_seed(12))
    for sl in (slice(0, 3), slice(3, 9)):                       # J and R are paired apart (factorized)
        a, b = eps[..., sl].flatten(1), x1[..., sl].flatten(1)
        best = min(plan_cost(a, b, list(q)) for q in itertools.permutations(range(6)))
        assert plan_cost(z0[..., sl].flatten(1), b, torch.arange(6)) == pytest.approx(best, rel=1e-6)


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


def test_rotation_denoiser_residual_flag_adds_the_noisy_rotations():
    model = Point2Pose(Point2PoseConfig(rotation_residual=True, **SMALL))
    for p in model.denoiser_R.f_w.parameters():
        torch.nn.init.zeros_(p)
    P, H, X = batch(2, 4, 64)
    out = model.denoise(X, model.encode(P, H), 3)
    assert torch.equal(out[..., 3:], X[..., 3:])


def test_embeddings_are_as_written():
    from point2pose import embeddings
    e = embeddings(torch.tensor([7]), 24)
    assert torch.allclose(e[0, 5, :3], torch.tensor([7.0, math.sin(7), math.cos(7)]))
    assert torch.allclose(e[0, 5, 3:], torch.tensor([5.0, math.sin(5), math.cos(5)]))


@pytest.mark.parametrize("bad, message", [
    (lambda P, H: (P[0], H), r"\(B, T, N, 3\)"),
    (lambda P, H: (torch.cat([P, P[:, :1]], 1), torch.cat([H, H[:, :1]], 1)), "T=5"),
    (lambda P, H: (P, H[:, :, :20]), "history"),
    (lambda P, H: (P, H[:, :1]), "history"),
    (lambda P, H: (P.index_fill(2, torch.tensor([3]), float("nan")), H), "NaN"),
    (lambda P, H: (P, H.index_fill(2, torch.tensor([1]), float("inf"))), "inf"),
    (lambda P, H: (P[:, :, :4], H), "fewer than the patch size"),
])
def test_bad_inputs_raise_clear_errors(bad, message):
    model = Point2Pose(Point2PoseConfig(**SMALL))
    P, H, X = batch(2, 4, 64)
    P, H = bad(P, H)
    with pytest.raises(ValueError, match=message):
        model.loss(P, H, X)


def test_config_rejects_unknown_generative_process():
    with pytest.raises(ValueError, match="generative"):
        Point2PoseConfig(generative="gan")


def test_same_seed_same_samples_different_seed_different_samples():
    model = Point2Pose(Point2PoseConfig(**SMALL)).eval()
    P, H, _ = batch(2, 4, 64)
    for method in ("dm", "cfm"):
        a = model.sample(P, H, method=method, generator=torch.Generator().manual_seed(1))
        b = model.sample(P, H, method=method, generator=torch.Generator().manual_seed(1))
        c = model.sample(P, H, method=method, generator=torch.Generator().manual_seed(2))
        assert torch.equal(a, b) and not torch.allclose(a, c)


def overfit(generative, steps=300):
    """One fixed batch of 8 whose current pose follows from its history (constant velocity), default
    widths; AdamW at 2e-3, dropped 10x for the last third of the steps (the paper halves its rate)."""
    torch.manual_seed(0)
    model = Point2Pose(Point2PoseConfig(generative=generative))
    g = torch.Generator().manual_seed(3)
    P = torch.randn(8, 4, 64, 3, generator=g) * 0.3
    J = torch.randn(8, 24, 3, generator=g) * 0.3
    R = matrix_to_rotation_6d(rotation_6d_to_matrix(torch.tensor([1.0, 0, 0, 0, 1, 0]) + 0.3 * torch.randn(8, 24, 6, generator=g)))
    X = torch.cat([J, R], -1)                                                  # (8, 24, 9)
    H = X[:, None] - torch.arange(3, 0, -1.0).view(1, 3, 1, 1) * 0.02 * torch.randn(8, 1, 24, 9, generator=g)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=0.0)
    losses = []
    for step in range(steps):
        if step == 2 * steps // 3:
            opt.param_groups[0]["lr"] = 2e-4
        loss = model.loss(P, H, X, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    model.eval()
    pred = model.sample(P, H, generator=torch.Generator().manual_seed(0))
    return np.mean(losses[:10]), np.mean(losses[-10:]), mpjpe(pred[..., :3], X[..., :3])


@pytest.mark.parametrize("generative", ["dm", "cfm"])
def test_overfitting_one_batch_loss_falls_5x_and_sample_recovers_joints(generative):
    first, last, err = overfit(generative)
    assert last < first / 5, (first, last)
    assert err < 20.0, err
