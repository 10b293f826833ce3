"""Point2Pose (WACV 2026): a generative model of 3D human pose from point clouds and pose history.

Read beside the paper (arXiv 2512.10321, https://arxiv.org/abs/2512.10321); every paper object is cited by its LaTeX label.
Dimension letters, as the paper uses them:
  B batch, T frames, N points per frame, G patches, M points per patch, J joints, I sampling iterations,
  C channels. A pose X (J, 9) is [root-relative joint coordinates J (J, 3); 6D joint rotations R (J, 6)].
Time conventions (fixed once, as the paper writes them):
  DM     i = I is pure noise, i = 0 is the pose (abar_0 := 1, so the last DDIM step returns x0_pred);
  OT-CFM i = 0 is noise, i = I is the pose (t = i / I).
The paper's baseline MOVIN (Jang et al. 2023) is the last model, class Movin; build_model(cfg) picks either.
"""
import argparse
import dataclasses
import math
import numbers
import os
import pickle
import time
from dataclasses import dataclass, field, fields

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# SMPL's kinematic tree: index 0 is the pelvis (root); LIPD and LiDARHuman26M use it.
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)


def _f(default, help):
    """A config field whose help text (its paper symbol and meaning) reaches train.py --help."""
    return field(default=default, metadata={"help": help})


@dataclass
class Point2PoseConfig:
    # inputs (subsec:method_preliminaries, subsec:exp_imple)
    T: int = _f(4, "T: frames per window: T point clouds, T-1 history poses")
    N: int = _f(256, "N: points per frame after FPS")
    J: int = _f(24, "J: joints")
    parents: tuple = _f(SMPL_PARENTS, "skeleton for the ST-GCN graph (a file's own for other skeletons)")
    # spatio-temporal point cloud encoder (subsec:method_pc_enc)
    G: int = _f(32, "G: patch centres by FPS (Point-BERT)")
    M: int = _f(16, "M: points per patch: the centre and its M-1 nearest neighbours")
    k1: int = _f(64, "k_1: F_local width (mini-PointNet)")
    k2: int = _f(64, "k_2: F_global width (PointNet++ SSG)")
    sa_radius: float = _f(0.2, "PointNet++ ball-query radius (metres)")
    sa_nsample: int = _f(16, "PointNet++ points per ball")
    d_model: int = _f(128, "width of the temporal / spatial MHSA")
    n_head: int = _f(4, "heads in every attention")
    k_p: int = _f(128, "k_p: F_p^st width")
    joint_cloud: bool = _f(False, "not in the paper: each joint's query (a learned vector plus F_x) cross-attends "
                                  "to the T x G cloud tokens; the result is added to Duplicate(F_p^st, J)")
    # joint-wise pose-point feature encoder (subsec:method_imu_enc)
    gcn_width: int = _f(64, "ST-GCN channels")
    gcn_blocks: int = _f(2, "ST-GCN blocks")
    k_x: int = _f(64, "k_x: F_x width")
    # factorized generative pose regressor (subsec:method_imu_reg)
    d_denoiser: int = _f(128, "width of the cross-attention denoisers")
    denoiser_blocks: int = _f(1, "cross-attention blocks per denoiser (the paper writes one Attn)")
    generative: str = _f("cfm", "'dm' (Point2Pose_DM) or 'cfm' (Point2Pose_OT-CFM)")
    I: int = _f(20, "I: sampling iterations")
    schedule: str = _f("cosine", "DM noise schedule: 'cosine' (abar_I ~ 0) or 'linear' (1e-4..0.02)")
    eta: float = _f(1.0, "eta: DDIM eta; 1.0 is sigma_t as eq:dm_inference_perturb_coord writes it")
    sigma: float = _f(0.01, "sigma: OT-CFM fixed noise sigma (Noise perturbation mechanism)")
    cfm_sampler: str = _f("literal", "OT-CFM sampler. 'literal': eq:cfm_inference_perturb, fresh noise per window; "
                                     "'literal_batch_ot': OT-paired over the batch; 'euler': the ODE (see sample)")
    rotation_residual: bool = _f(True, "eq:rotation_attn's R_noisy + f (the CPU preset turns it off)")
    history_residual: str = _f("none", "not in the paper: X_pred = gate * anchor + f, anchor 'velocity' or 'last'")
    history_noise_p: float = _f(0.0, "not in the paper: training histories replaced by N(0, I) (--init noise)")
    history_jitter: float = _f(0.0, "not in the paper: max std of a per-window offset on training histories")
    history_turn_p: float = _f(0.0, "not in the paper: training histories (not cloud or target) turned about z")
    history_self_p: float = _f(0.0, "not in the paper: training histories offset by the model's own error")
    history_rollout_k: int = _f(0, "not in the paper: with k > 0, history_self_p's histories are instead the "
                                   "model's own rollout over the k windows before")
    train_i_closed: bool = _f(True, "training i uniform on [0, I] as written; False: the levels sampling visits")
    heading_frame: bool = _f(False, "not in the paper: clouds and poses turned into the last pose's heading")
    heading_jitter: float = _f(0.0, "not in the paper: training std (rad) of a random turn of that frame")
    # ablations of tab:ablation and tab:supp_ablation
    no_global: bool = _f(False, "(a) w/o global feature: F_p = F_local")
    no_local: bool = _f(False, "(b) w/o local feature: F_p = Duplicate(F_global, G)")
    no_temporal_attn: bool = _f(False, "(c) average pooling over T instead of temporal MHSA")
    no_spatial_attn: bool = _f(False, "(d) average pooling over G instead of spatial MHSA")
    no_pose_point: bool = _f(False, "(e) w/o pose-point feature encoder: F_px = Duplicate(F_p^st, J); no heading "
                                    "frame either (to_heading_frame)")
    joint_denoiser: bool = _f(False, "(f) one denoiser for [J; R] instead of the factorized pair")
    pc_last_frame_only: bool = _f(False, "tab:supp_ablation: the point cloud encoder sees only the last frame")
    regression: bool = _f(False, "non-generative baseline: same encoders, X regressed in one pass")
    # MOVIN (Jang et al. 2023), the baseline of tab:cmp_baselines and tab:cmp_baselines_ar (class Movin)
    model: str = _f("point2pose", "'point2pose' or 'movin'; build_model reads it")
    z_dim: int = _f(32, "MOVIN: size of the CVAE latent z")
    beta: float = _f(0.01, "MOVIN: weight of KL(q(z | X_t, c) || p(z | c)) in the loss")
    experts: int = _f(4, "MOVIN: experts of the mixture-of-experts pose generator")
    # optimisation (subsec:exp_imple, sec:supp_exp_detail)
    lr: float = _f(1e-4, "AdamW rate, halved after 2/3 of the epochs (sec:supp_exp_detail)")
    weight_decay: float = _f(1e-4, "AdamW weight decay")
    batch_size: int = _f(32, "training windows per step (sec:supp_exp_detail)")
    epochs: int = _f(30, "'30 epochs, halving the learning rate after 20 epochs'")

    def __post_init__(self):
        """One ValueError naming the first bad field: FIELD_RANGES, FIELD_CHOICES, then how fields fit together."""
        for f in fields(self):
            error = field_error(f.name, getattr(self, f.name))
            if error:
                raise ValueError(error)
        self.parents = tuple(int(p) for p in self.parents)
        if len(self.parents) != self.J:
            raise ValueError(f"parents has {len(self.parents)} entries but J={self.J}")
        if self.parents[0] != -1 or any(not 0 <= self.parents[j] < j for j in range(1, self.J)):
            raise ValueError(f"parents must be -1 for joint 0 and parents[j] < j (a tree rooted at 0), got {list(self.parents)}")
        if self.G > self.N or self.M > self.N:
            raise ValueError(f"G={self.G} patch centres of M={self.M} points need N >= {max(self.G, self.M)} points, got N={self.N}")
        if self.history_rollout_k and not self.history_self_p:
            raise ValueError("history_rollout_k > 0 rolls out a fraction history_self_p of the windows: set history_self_p > 0")
        if self.no_global and self.no_local:
            raise ValueError("no_global and no_local together leave no point cloud feature")
        for name in ("d_model", "d_denoiser"):
            if getattr(self, name) % self.n_head:
                raise ValueError(f"{name}={getattr(self, name)} is not divisible by n_head={self.n_head}")


class Range:
    """A finite number in [lo, hi] (None: no bound), or in (lo, hi] with open_lo."""

    def __init__(self, lo=None, hi=None, open_lo=False):
        self.lo, self.hi, self.open_lo = lo, hi, open_lo

    def __contains__(self, x):
        above = self.lo is None or x > self.lo or (x == self.lo and not self.open_lo)
        return math.isfinite(x) and above and (self.hi is None or x <= self.hi)

    def __str__(self):
        if self.hi is None:
            return f"> {self.lo:g}" if self.open_lo else f">= {self.lo:g}"
        return f"in {'(' if self.open_lo else '['}{self.lo:g}, {self.hi:g}]"

    def error(self, name, x, integer=False):
        """None if x is in range (and an int when integer), else one line naming `name`."""
        kind = "an integer" if integer else "a finite number"
        is_number = isinstance(x, numbers.Integral if integer else numbers.Real) and not isinstance(x, bool)
        if not is_number or x not in self:
            return f"{name} must be {kind} {self}, got {x!r}"
        return None


POSITIVE, NONNEGATIVE, PROBABILITY = Range(1), Range(0), Range(0, 1)
# The allowed values of Point2PoseConfig's fields: __post_init__ checks them and train.py's flags parse with them.
FIELD_RANGES = {
    "T": Range(2), "N": POSITIVE, "J": POSITIVE, "G": POSITIVE, "M": POSITIVE, "k1": POSITIVE, "k2": POSITIVE,
    "sa_radius": Range(0, open_lo=True), "sa_nsample": POSITIVE, "d_model": POSITIVE, "n_head": POSITIVE,
    "k_p": POSITIVE, "gcn_width": POSITIVE, "gcn_blocks": POSITIVE, "k_x": POSITIVE, "d_denoiser": POSITIVE,
    "denoiser_blocks": POSITIVE, "I": POSITIVE, "eta": PROBABILITY, "sigma": NONNEGATIVE,
    "history_noise_p": PROBABILITY, "history_jitter": NONNEGATIVE, "history_turn_p": PROBABILITY,
    "history_self_p": PROBABILITY, "history_rollout_k": NONNEGATIVE, "heading_jitter": NONNEGATIVE, "lr": Range(0, open_lo=True),
    "weight_decay": NONNEGATIVE, "batch_size": POSITIVE, "epochs": POSITIVE, "z_dim": POSITIVE, "beta": NONNEGATIVE,
    "experts": POSITIVE,
}
FIELD_CHOICES = {"generative": ("dm", "cfm"), "schedule": ("cosine", "linear"), "cfm_sampler": ("literal", "literal_batch_ot", "euler"),
                 "history_residual": ("velocity", "last", "none"), "model": ("point2pose", "movin")}


def field_error(name, value):
    """One line if `value` is outside field `name`'s FIELD_RANGES / FIELD_CHOICES entry, else None."""
    if name in FIELD_CHOICES and value not in FIELD_CHOICES[name]:
        *rest, last = map(repr, FIELD_CHOICES[name])
        return f"{name} must be {', '.join(rest)} or {last}, got {value!r}"
    if name in FIELD_RANGES:
        integer = isinstance(Point2PoseConfig.__dataclass_fields__[name].default, int)
        return FIELD_RANGES[name].error(name, value, integer)
    return None


# Point2PoseConfig() is the paper's model as literally as the text allows. PRESETS["cpu"], train.py's default,
# adds what makes a 15-minute run on a 2-core CPU learn the toy world and roll out stably; the README's
# "Where the paper is ambiguous" gives each addition's measured effect.
PRESETS = {
    "paper": {},
    "cpu": dict(lr=3e-4,                # 9 epochs at 1e-4 learn too little; higher rates drift more in rollouts
                epochs=9,               # about 15 minutes on the toy set
                rotation_residual=False,  # at the noisy levels R_noisy is mostly noise to cancel (Denoiser)
                history_noise_p=0.1,    # so a rollout can start from noise (tab:cmp_lack_prior)
                history_jitter=0.01,    # the small offsets a rollout's own predictions carry
                history_turn_p=0.2,     # so a rollout that loses its heading reads it back from the cloud
                train_i_closed=False,   # train on the levels the sampler visits
                heading_frame=True, heading_jitter=0.3),   # one frame per window, its heading removed
}

# MOVIN's presets replace PRESETS when model == "movin" (train.py --model movin): the paper trains it at lr 1e-4
# with no schedule (sec:supp_exp_detail, 120 epochs on LiDARHuman26M and LIPD); "cpu" gives it the epochs that
# cost about the wall time of Point2Pose's cpu preset, none of the Point2Pose additions (it has no such parts).
MOVIN_PRESETS = {
    "paper": dict(model="movin", epochs=120),
    "cpu": dict(model="movin", epochs=15),
}



# ----------------------------------------------------------------------------------------------------
# Geometry: FPS, kNN, ball query, patches, 6D rotations

def _check_cloud(points, name="points"):
    if not torch.is_tensor(points) or points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"{name} must be a (B, N, 3) tensor, got {tuple(getattr(points, 'shape', ()))}")
    if not torch.isfinite(points).all():
        raise ValueError(f"{name} contains NaN or inf values")


def farthest_point_sample(points, n):
    """Farthest point sampling (FPS, Eldar et al. 1997), as Point-BERT uses it in subsec:method_pc_enc.

    Input: points (B, N, 3), n <= N. Return: LongTensor (B, n) of indices. Starts at index 0; each next
    index is the point farthest from those already chosen, the first such index on ties.
    """
    _check_cloud(points)
    if n > points.shape[1]:
        raise ValueError(f"farthest_point_sample: asked for n={n} points from a cloud of N={points.shape[1]}")
    return _fps(points, n)


def _fps(points, n):
    """farthest_point_sample without the input checks, for the model's own clouds (checked once by
    `check_inputs`): the finiteness scan reads a value back to the host, a wait for the GPU on CUDA. On CUDA
    the loop is n device ops with nothing read back."""
    B, N, _ = points.shape
    if points.device.type == "cpu" and B <= 8:                            # few clouds: per-op overhead dominates
        return torch.from_numpy(_fps_numpy(points.detach().permute(2, 0, 1).numpy(), n))
    pt = points.detach().permute(2, 0, 1).contiguous()                    # (3, B, N): cheap reductions
    idx = torch.empty(B, n, dtype=torch.long, device=points.device)
    dist = torch.full((B, N), float("inf"), dtype=points.dtype, device=points.device)
    far = torch.zeros(B, 1, dtype=torch.long, device=points.device)
    diff, d = torch.empty_like(pt), torch.empty_like(dist)               # reused: the loop is op-bound
    for k in range(n):
        idx[:, k:k + 1] = far
        torch.sub(pt, pt.gather(2, far[None].expand(3, B, 1)), out=diff)  # (3, B, N) minus the last centre
        torch.sum(diff.square_(), 0, out=d)
        torch.minimum(dist, d, out=dist)
        far = _argmax_rows(dist)                                          # first maximal index on ties
    return idx


def _fps_numpy(pt, n):
    """farthest_point_sample's loop on the CPU for a few clouds, in numpy: the same arithmetic with less per-op
    overhead than torch (the loop is n small ops; for many clouds torch is as fast). pt (3, B, N) -> (B, n).
    One cloud takes its centre by a slice, and the ufuncs are called directly (np.sum's wrapper and a fancy
    index cost more than the arithmetic at these sizes)."""
    pt = np.ascontiguousarray(pt)
    _, B, N = pt.shape
    rows = np.arange(B)
    idx = np.empty((B, n), np.int64)
    dist = np.full((B, N), np.inf, pt.dtype)
    far = np.zeros(B, np.int64)
    diff, d = np.empty_like(pt), np.empty_like(dist)
    for k in range(n):
        idx[:, k] = far
        centre = pt[:, :, far[0], None] if B == 1 else pt[:, rows, far][:, :, None]   # (3, B, 1)
        np.subtract(pt, centre, out=diff)                                 # (3, B, N) minus the last centre
        np.square(diff, out=diff)
        np.add.reduce(diff, 0, out=d)
        np.minimum(dist, d, out=dist)
        far = dist.argmax(1)                                              # first maximal index on ties
    return idx


def _argmax_rows(x):
    """argmax over the last dim of a (B, N) tensor, (B, 1); first index on ties. On the CPU numpy's
    argmax has less overhead than torch's at these sizes, and FPS calls it n times."""
    if x.device.type == "cpu":
        return torch.from_numpy(x.numpy().argmax(1)[:, None])
    return x.argmax(-1, keepdim=True)


def square_distance(a, b):
    """Exact pairwise squared distances, summed coordinate by coordinate: no (B, G, N, C) difference tensor, and
    a third of the memory traffic. a (B, G, C), b (B, N, C) -> (B, G, N)."""
    a, b = a.transpose(1, 2).contiguous(), b.transpose(1, 2).contiguous()   # (B, C, G), (B, C, N): unit strides
    d = (a[:, 0, :, None] - b[:, 0, None, :]).square_()
    for c in range(1, a.shape[1]):
        d += (a[:, c, :, None] - b[:, c, None, :]).square_()
    return d


def knn(query, points, k, dist=None):
    """k nearest neighbours (Point-BERT patches, subsec:method_pc_enc).

    Input: query (B, G, 3), points (B, N, 3), k <= N; dist: their `square_distance` if already computed.
    Return: LongTensor (B, G, k), nearest first (among equidistant points, e.g. duplicates, which one comes
    first is not specified).
    """
    _check_cloud(query, "query")
    _check_cloud(points)
    if k > points.shape[1]:
        raise ValueError(f"knn: k={k} is larger than the cloud (N={points.shape[1]})")
    return _knn(query, points, k, dist)


def _knn(query, points, k, dist=None):
    """knn without the input checks (see `_fps`)."""
    d = square_distance(query, points) if dist is None else dist
    if d.device.type == "cpu":
        return torch.from_numpy(_smallest_k(d.detach().numpy(), k))
    return d.topk(k, dim=-1, largest=False, sorted=True)[1]


def _smallest_k(d, k):
    """Indices (..., k) of the k smallest entries of each row of d (..., N), smallest first (index order among
    equal values). On the CPU, instead of torch.topk, one value partition per row gives the k-th smallest,
    a mask its k positions (one boolean index for all rows) and a sort of k orders them (sample.py --bench-ops
    times it). Rows with ties at the k-th value (more than k at or below it) are argsorted."""
    N = d.shape[-1]
    rows = d.reshape(-1, N)
    below = rows <= np.partition(rows, k - 1, axis=-1)[:, k - 1:k]       # (R, N), at least k per row
    tied = below.sum(1) != k
    below[tied] = False                                                   # filled in below
    out = np.empty((len(rows), k), np.int64)
    cols = np.broadcast_to(np.arange(N, dtype=np.int16 if N < 2 ** 15 else np.int64), rows.shape)
    good = ~tied
    out[good] = cols[below].reshape(-1, k)
    out[tied] = np.argsort(rows[tied], axis=1, kind="stable")[:, :k]
    order = np.take_along_axis(rows, out, 1).argsort(1, kind="stable")   # nearest first
    return np.take_along_axis(out, order, 1).reshape(*d.shape[:-1], k)


def ball_query(centres, points, radius, nsample, dist=None):
    """PointNet++ ball query (Qi et al. 2017b): the first `nsample` points (in index order) within `radius`
    of each centre, padded by repeating the first one found. centres (B, G, 3), points (B, N, 3) ->
    LongTensor (B, G, nsample). Centres must be points of the cloud, so each ball holds at least one point.
    dist: their `square_distance` if already computed.
    """
    N = points.shape[1]
    inside = (square_distance(centres, points) if dist is None else dist) <= radius * radius   # (B, G, N)
    ar = torch.arange(N, device=points.device).expand_as(inside)
    first = torch.where(inside, ar, N)                                     # index if inside, else N
    idx = first.topk(min(nsample, N), dim=-1, largest=False, sorted=True)[0]  # (B, G, min(nsample, N))
    if idx.shape[-1] < nsample:
        idx = torch.cat([idx, idx.new_full((*idx.shape[:2], nsample - idx.shape[-1]), N)], -1)
    return torch.where(idx == N, idx[..., :1], idx)


def gather_points(points, idx):
    """points (B, N, C), idx (B, ...) -> (B, ..., C)."""
    B, C = points.shape[0], points.shape[-1]
    flat = idx.reshape(B, -1)
    return torch.gather(points, 1, flat[..., None].expand(-1, -1, C)).view(*idx.shape, C)


def group_patches(points, G, M):
    """Point-BERT patches (subsec:method_pc_enc): G centres by FPS and, for each, the centre and its M-1
    nearest neighbours, expressed relative to the centre.

    Input: points (B, N, 3). Return: patches (B, G, M, 3), centres (B, G, 3), centre indices (B, G).
    """
    centre_idx = farthest_point_sample(points, G)                          # (B, G)
    centres = gather_points(points, centre_idx)                            # (B, G, 3)
    patches = gather_points(points, knn(centres, points, M))               # (B, G, M, 3)
    return patches - centres[:, :, None, :], centres, centre_idx


def rotation_6d_to_matrix(x):
    """6D -> rotation matrix (Zhou et al. 2019, used in subsec:method_preliminaries): the 6D vector holds
    the first two columns of R; Gram-Schmidt makes them orthonormal, the cross product gives the third.
    (..., 6) -> (..., 3, 3), always orthonormal with det +1."""
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rotation_6d(R):
    """Rotation matrix -> 6D: its first two columns, [R[:, 0]; R[:, 1]]. (..., 3, 3) -> (..., 6)."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def rot_z(a):
    """R_z(a) (B, 3, 3), a turn by a (B,) radians about the vertical axis."""
    c, s, z, o = a.cos(), a.sin(), torch.zeros_like(a), torch.ones_like(a)
    return torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], 1)


def heading_rotation(root_6d, turn=None):
    """R_z(-psi) (B, 3, 3), psi the heading (yaw about z) of the root's lateral axis, the first column of its
    rotation: the pelvis' left-right axis stays nearly horizontal when the body bends. root_6d (B, 6); turn
    (B,) radians added to psi, or None."""
    psi = torch.atan2(root_6d[:, 1], root_6d[:, 0])
    return rot_z(-(psi if turn is None else psi + turn))


def rotate_pose(X, Rz):
    """Turn poses X (B, ..., J, 9) by Rz (B, 3, 3): the coordinates and the root's rotation (its 6D columns)
    turn, the other local rotations are relative to their parents and do not."""
    Rt = Rz.transpose(1, 2).reshape(Rz.shape[0], *[1] * (X.dim() - 3), 3, 3)   # row vectors: x @ Rz^T
    X = X.clone()
    X[..., :3] = X[..., :3] @ Rt
    X[..., 0, 3:] = (X[..., 0, 3:].unflatten(-1, (2, 3)) @ Rt).flatten(-2)
    return X


# ----------------------------------------------------------------------------------------------------
# Building blocks

def mlp(*widths, last_act=False):
    """Linear layers with ReLU between them (and after the last one if last_act)."""
    layers = []
    for k, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(nn.Linear(a, b))
        if k < len(widths) - 2 or last_act:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def maxpool(x, dim):
    """Max over one dim. max(dim) back-propagates to one index per output; amax's backward spreads over
    ties and costs ~10x more on CPU, which made it most of a training step. Without a gradient amax gives
    the same values in a small fraction of max(dim)'s time (it finds no indices)."""
    if x.requires_grad and torch.is_grad_enabled():
        return x.max(dim)[0]
    return x.amax(dim)


def attend(x, k, w, n_head):
    """AttnBlock's forward on its `AttnBlock.params` w (matrices (in, out)): x (B, L, d), k = V (B, heads, S,
    d/heads) -> (B, L, d). The one implementation of the block. Plain functions on gathered tensors because at
    B = 1 a module call and its attribute look-ups cost a good part of a (24, 128) x (128, 128) matmul; the
    sampler passes the matrices made contiguous once (`Point2Pose.sampler_plan`), a faster layout for MKL's
    small matmuls than the transposed view of the weight."""
    ln_q_w, ln_q_b, q_w, q_b, p_w, p_b, ln_2_w, ln_2_b, m1_w, m1_b, m2_w, m2_b = w
    B, L, d = x.shape
    x = x.reshape(B * L, d)
    q = torch.addmm(q_b, F.layer_norm(x, (d,), ln_q_w, ln_q_b), q_w).view(B, L, n_head, -1).transpose(1, 2)
    a = F.scaled_dot_product_attention(q, k, k)                            # Softmax(QK^T / sqrt(d_k)) V, V=K
    x = x + torch.addmm(p_b, a.transpose(1, 2).reshape(B * L, d), p_w)
    h = F.relu(torch.addmm(m1_b, F.layer_norm(x, (d,), ln_2_w, ln_2_b), m1_w))
    return (x + torch.addmm(m2_b, h, m2_w)).view(B, L, d)


def fold_keys(k, w):
    """The key side of `attend` folded into its query and output matmuls, for queries that share the keys k
    (..., heads, S, d_k) of one context (the sampler's levels): with w's f^Q = (W^Q, b^Q), proj = (W^P, b^P),
        M = W^Q_h k_h^T / sqrt(d_k) (..., d, heads*S),  c = b^Q_h k_h^T / sqrt(d_k) (..., 1, heads*S),
        V = k_h W^P_h (..., heads*S, d),  so that  Attn(h) W^P = Softmax_h(h M + c) V  for h = LN(x):
    the same function, the product taken in the other order. M^T and V are one matmul per head; both are
    made contiguous, the layout of the fast small matmul. -> (M, c, V)."""
    q_w, q_b, p_w = w[2], w[3], w[4]
    *lead, heads, S, d_k = k.shape
    d = q_w.shape[0]
    W = torch.cat([q_w.view(d, heads, d_k).permute(1, 2, 0) * d_k ** -0.5, p_w.view(heads, d_k, d)], -1)   # (heads, d_k, 2d)
    MV = torch.bmm(k.movedim(-3, 0).reshape(heads, -1, d_k), W)            # (heads, N*S, 2d)
    MV = MV.view(heads, *lead, S, 2 * d).movedim(0, -3).flatten(-3, -2)    # (..., heads*S, 2d)
    c = (k @ (q_b.view(heads, d_k, 1) * d_k ** -0.5)).flatten(-3).unsqueeze(-2)   # (..., 1, heads*S)
    return MV[..., :d].transpose(-1, -2).contiguous(), c, MV[..., d:].contiguous()


def attend_folded(x, f, w, n_head):
    """`attend` of x (B, L, d) on its keys folded by `fold_keys` (f = (M, c, V), each with batch dim B)."""
    ln_q_w, ln_q_b, _, _, _, p_b, ln_2_w, ln_2_b, m1_w, m1_b, m2_w, m2_b = w
    M, c, V = f
    B, L, d = x.shape
    s = torch.baddbmm(c, F.layer_norm(x, (d,), ln_q_w, ln_q_b), M)         # (B, L, heads*S) scores
    x = (torch.baddbmm(x, torch.softmax(s.view(B, L, n_head, -1), -1).view(B, L, -1), V) + p_b).view(B * L, d)
    h = F.relu(torch.addmm(m1_b, F.layer_norm(x, (d,), ln_2_w, ln_2_b), m1_w))
    return (x + torch.addmm(m2_b, h, m2_w)).view(B, L, d)


class AttnBlock(nn.Module):
    """eq:attention as a pre-norm transformer block: Attn(f^Q(x), f^K(c), f^K(c)) + x, then an MLP + x.

    The paper uses the same projection f^K for keys and values (eq:spatio_temporal_attn, eq:coordinate_attn),
    so V = K here. c = x gives MHSA; c = F_px gives the denoisers' MHCA.
    """

    def __init__(self, d, n_head, d_ctx=None):
        super().__init__()
        self.n_head = n_head
        self.ln_q, self.ln_c, self.ln_2 = nn.LayerNorm(d), nn.LayerNorm(d_ctx or d), nn.LayerNorm(d)
        self.f_q, self.f_k = nn.Linear(d, d), nn.Linear(d_ctx or d, d)
        self.proj = nn.Linear(d, d)
        self.mlp = mlp(d, 2 * d, d)

    def keys(self, ctx):
        """K = V = f^K(LN(ctx)): ctx (..., S, d_ctx) -> (..., heads, S, d/heads)."""
        return self.f_k(self.ln_c(ctx)).unflatten(-1, (self.n_head, -1)).transpose(-3, -2)

    def params(self):
        """The tensors `attend` reads, in its order, matrices as (in, out) views (LayerNorms at the default eps)."""
        return (self.ln_q.weight, self.ln_q.bias, self.f_q.weight.t(), self.f_q.bias, self.proj.weight.t(), self.proj.bias,
                self.ln_2.weight, self.ln_2.bias, self.mlp[0].weight.t(), self.mlp[0].bias, self.mlp[2].weight.t(),
                self.mlp[2].bias)

    def forward(self, x, ctx=None, k=None):                               # x (B, L, d), ctx (B, S, d_ctx)
        """k: `keys(ctx)` computed once for a ctx that many calls share (then ctx is not read)."""
        k = self.keys(self.ln_q(x) if ctx is None else ctx) if k is None else k
        return attend(x, k, self.params(), self.n_head)


# ----------------------------------------------------------------------------------------------------
# Spatio-temporal point cloud encoder (subsec:method_pc_enc)

class PointEncoder(nn.Module):
    """P (B, T, N, 3) -> F_p^st (B, k_p).

    F_local: mini-PointNet on each Point-BERT patch. F_global: PointNet++ single-scale grouping (one set
    abstraction with a ball query around the patch centres, then a global set abstraction). eq:pc_feature
    concatenates them, eq:spatio_temporal_attn applies temporal MHSA over the T frames of each patch, then
    spatial MHSA over the G patches of each frame (ViViT's factorized encoder). Positional encodings: a
    learned per-frame vector (aligned so the last frame is always the current one, which lets T1 < T run)
    and an MLP of the patch centre. The paper leaves the pooling of the T x G tokens into the single vector
    F_p^st open; we max-pool over all tokens (PointNet's symmetric function) and project to k_p.
    """

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.local1 = mlp(3, 32, 64, last_act=True)                       # mini-PointNet, per point
        self.local2 = mlp(128, 64, last_act=True)                         # [point; patch max]; forward splits its weight
        self.local3 = nn.Linear(64, cfg.k1)                               # after the max: per patch
        self.sa1 = mlp(6, 32, 64)                                         # PointNet++ SA: [xyz - centre; xyz]
        self.sa2 = mlp(64 + 3, 128, cfg.k2)                               # global SA over the SA1 centres
        k3 = (0 if cfg.no_local else cfg.k1) + (0 if cfg.no_global else cfg.k2)
        self.proj = nn.Linear(k3, cfg.d_model)
        self.pos_t = nn.Parameter(torch.zeros(cfg.T, cfg.d_model))
        self.pos_s = mlp(3, cfg.d_model, cfg.d_model)
        self.temporal = AttnBlock(cfg.d_model, cfg.n_head)
        self.spatial = AttnBlock(cfg.d_model, cfg.n_head)
        self.head = nn.Sequential(nn.LayerNorm(cfg.d_model), nn.Linear(cfg.d_model, cfg.k_p))
        if cfg.joint_cloud:
            self.joint_attn = AttnBlock(cfg.d_model, cfg.n_head)
            self.joint_head = nn.Sequential(nn.LayerNorm(cfg.d_model), nn.Linear(cfg.d_model, cfg.k_p))
            nn.init.zeros_(self.joint_head[1].weight)                     # starts as the paper's Duplicate(F_p^st, J)
            nn.init.zeros_(self.joint_head[1].bias)

    def group(self, points):
        """The per-frame neighbourhoods: Point-BERT patch indices (FPS centres and their M nearest points) and
        the PointNet++ balls around the centres. points (B, N, 3) -> dict of LongTensors centre (B, G),
        patch (B, G, M), ball (B, G, sa_nsample) (no ball with no_global). They depend on distances only,
        so a turn about z (the heading frame) does not change them: they are found before the turn."""
        G, M = min(self.cfg.G, points.shape[1]), self.cfg.M
        centre = _fps(points, G)                                          # (B, G); inputs checked by the model
        centres = gather_points(points, centre)                           # (B, G, 3)
        dist = square_distance(centres, points)                           # (B, G, N): kNN and balls share it
        groups = {"centre": centre, "patch": _knn(centres, points, M, dist)}   # (B, G, M)
        if not self.cfg.no_global:
            groups["ball"] = ball_query(centres, points, self.cfg.sa_radius, self.cfg.sa_nsample, dist)
        return groups

    def frame_tokens(self, points, groups):
        """eq:pc_feature per frame: [F_local; Duplicate(F_global, G)], projected to d_model, plus the centre's
        positional encoding. points (B, N, 3) (turned into the heading frame, if any), groups from `group` of
        the same clouds -> tokens (B, G, d_model). Nothing here looks at other frames."""
        cfg = self.cfg
        centres = gather_points(points, groups["centre"])                 # (B, G, 3)
        feats = []
        if not cfg.no_local:
            patches = (gather_points(points, groups["patch"]) - centres[:, :, None]) / cfg.sa_radius  # (B, G, M, 3)
            h = self.local1(patches)                                      # (B, G, M, 64)
            # local2 of [h; max_M h], its weight split so that the (B, G, M, 128) concatenation is never
            # built: the same numbers in less time
            W, c = self.local2[0].weight, h.shape[-1]
            h = F.linear(h, W[:, :c]) + F.linear(maxpool(h, 2), W[:, c:], self.local2[0].bias)[:, :, None]
            # ReLU is monotone, so ReLU after the max gives the same numbers (and gradients) on M times
            # fewer values; so does SA1's last ReLU below
            feats.append(self.local3(F.relu(maxpool(h, 2))))              # F_local (B, G, k1)
        if not cfg.no_global:
            ball = gather_points(points, groups["ball"])                  # (B, G, nsample, 3)
            h = torch.cat([(ball - centres[:, :, None]) / cfg.sa_radius, ball], -1)   # (B, G, nsample, 6)
            h = torch.cat([F.relu(maxpool(self.sa1(h), 2)), centres], -1)     # (B, G, 67)
            f_global = maxpool(self.sa2(h), 1)                                # F_global (B, k2)
            feats.append(f_global[:, None].expand(-1, centres.shape[1], -1))  # Duplicate(F_global, G)
        return self.proj(torch.cat(feats, -1)) + self.pos_s(centres)      # F_p (B, G, k3) -> (B, G, d)

    def window(self, x, queries=None):
        """eq:spatio_temporal_attn on the tokens of T consecutive frames (B, T, G, d) -> F_p^st (B, k_p).
        queries (B, J, d) (joint_cloud, not in the paper): each joint's query cross-attends to the T x G tokens
        -> F_p (B, J, k_p) = Duplicate(F_p^st, J) + a per-joint part, zero at initialisation."""
        cfg = self.cfg
        B, T, G, _ = x.shape
        x = x + self.pos_t[cfg.T - T:, None]
        if cfg.no_temporal_attn:                                          # ablation (c)
            x = x.mean(1, keepdim=True)                                   # (B, 1, G, d)
        else:
            x = self.temporal(x.transpose(1, 2).reshape(B * G, T, -1))    # attention over T, per patch
            x = x.view(B, G, T, -1).transpose(1, 2)                       # F_p^t (B, T, G, d)
        T_ = x.shape[1]
        if cfg.no_spatial_attn:                                           # ablation (d)
            x = x.mean(2, keepdim=True)
        else:
            x = self.spatial(x.reshape(B * T_, G, -1)).view(B, T_, G, -1)  # attention over G, per frame
        x = x.flatten(1, 2)                                               # (B, T_ G_, d)
        f_p_st = self.head(maxpool(x, 1))                                 # F_p^st (B, k_p)
        if queries is None:
            return f_p_st
        return f_p_st[:, None] + self.joint_head(self.joint_attn(queries, x))   # (B, J, k_p)

    def forward(self, points, groups=None, queries=None):
        """points (B, T, N, 3), groups from `group` with each value (B, T, ...) (None: found here) -> F_p^st (B, k_p)
        (with queries: `window`'s (B, J, k_p))."""
        B, T, N, _ = points.shape
        flat = points.reshape(B * T, N, 3)
        groups = self.group(flat) if groups is None else {k: v.flatten(0, 1) for k, v in groups.items()}
        tokens = self.frame_tokens(flat, groups)                          # (BT, G, d)
        return self.window(tokens.view(B, T, *tokens.shape[1:]), queries)


# ----------------------------------------------------------------------------------------------------
# Joint-wise pose-point feature encoder (subsec:method_imu_enc)

def spatial_partition(parents):
    """ST-GCN's spatial partition strategy (Yan et al. 2018) on a kinematic tree: for each joint, subset 0
    is the joint itself (root), 1 its neighbour nearer the body centre (centripetal: the parent), 2 its
    neighbours farther from it (centrifugal: the children). The centre is the root joint, distances are
    hops. Each subset is normalised as D^-1/2 A_k D^-1/2 with D the degree of the whole graph with self
    loops. Returns (3, J, J) with A[k, i, j] the weight of joint j in joint i's subset k.
    """
    J = len(parents)
    A = np.zeros((3, J, J))
    A[0] = np.eye(J)
    for j, p in enumerate(parents):
        if p >= 0:
            A[1, j, p] = 1.0                                              # parent: closer to the root
            A[2, p, j] = 1.0                                              # child: farther from the root
    d = A.sum((0, 2)) ** -0.5
    return torch.tensor(d[None, :, None] * A * d[None, None, :], dtype=torch.float32)


class STGCNBlock(nn.Module):
    """One ST-GCN unit, channels last: spatial graph conv sum_k (A_k * M_k) X W_k with a learned edge
    importance M, then a temporal conv (kernel 3 over frames), a residual and GELU."""

    def __init__(self, A, c_in, c_out):
        super().__init__()
        self.register_buffer("A", A)
        self.importance = nn.Parameter(torch.ones_like(A))
        self.w = nn.Linear(c_in, 3 * c_out)
        self.tcn = nn.Linear(3 * c_out, c_out)
        self.res = nn.Identity() if c_in == c_out else nn.Linear(c_in, c_out)

    def forward(self, x):                                                 # x (B, T, J, C_in)
        B, T, J, _ = x.shape
        h = self.w(x).view(B * T, J * 3, -1)                              # X W_k: (BT, J*3, C), row 3j + k
        A = (self.A * self.importance).permute(1, 2, 0).reshape(J, J * 3)  # A_k[i, j] at (i, 3j + k)
        h = (A @ h).view(B, T, J, -1)                                     # sum_k (A_k * M_k) X W_k: (B, T, J, C)
        h = F.relu(h)                  # no LayerNorm: on 9 input channels it would erase the pose's scale
        p = F.pad(h, (0, 0, 0, 0, 1, 1))                                  # zero frames at both ends
        h = self.tcn(torch.cat([p[:, :-2], p[:, 1:-1], p[:, 2:]], -1))    # temporal conv, kernel 3
        return F.relu(h + self.res(x))


class PoseHistoryEncoder(nn.Module):
    """eq:imu_feature: F_x = f^MLP(AvgPool(f^ST-GCN(X))). X (B, T-1, J, 9) -> F_x (B, J, k_x)."""

    def __init__(self, cfg):
        super().__init__()
        A = spatial_partition(cfg.parents)
        w = cfg.gcn_width
        self.blocks = nn.ModuleList(STGCNBlock(A, 9 if b == 0 else w, w) for b in range(cfg.gcn_blocks))
        self.mlp = mlp(w, w, cfg.k_x)

    def forward(self, history):
        x = history
        for block in self.blocks:
            x = block(x)
        return self.mlp(x.mean(1))                                        # AvgPool over time


# ----------------------------------------------------------------------------------------------------
# Factorized generative pose regressor (subsec:method_imu_reg)

def embeddings(i, J):
    """eq:embedding, exactly as written: e_i = Duplicate([i; sin i; cos i], J), e_J = [j; sin j; cos j].
    i (B,) -> (B, J, 6) = [e_i; e_J]."""
    i = i.float()
    j = torch.arange(J, dtype=torch.float32, device=i.device)
    e_i = torch.stack([i, i.sin(), i.cos()], -1)[:, None].expand(-1, J, -1)   # (B, J, 3)
    e_J = torch.stack([j, j.sin(), j.cos()], -1).expand(i.shape[0], -1, -1)   # (B, J, 3)
    return torch.cat([e_i, e_J], -1)


class Denoiser(nn.Module):
    """eq:coordinate_attn / eq:rotation_attn: f^W(Attn(Q, K, V)) with Q = f^Q([x_noisy; e_i; e_J]) and
    K = V = f^K(context). The rotation denoiser adds the noisy input back (its residual); the context is
    F_px for coordinates and [J_pred; F_px] for rotations. The paper omits the transformer's positional
    encodings from its notation (subsec:method_pc_enc); here a learned per-joint vector is added to both
    the queries and the keys, so that joint j's query finds joint j's feature without having to learn it
    from e_J alone.

    eq:rotation_attn adds R_noisy to the rotation denoiser's output ("empirically induced ... for better
    performance"); `residual` is rotation_residual, on as written and off in the cpu preset, since at the
    noisy levels R_noisy is mostly noise that the output would have to cancel (README ambiguity 12)."""

    def __init__(self, cfg, d_x, d_ctx, residual):
        super().__init__()
        d = cfg.d_denoiser
        self.residual, self.n_head = residual, cfg.n_head
        self.f_q = mlp(d_x + 6, d, d)
        self.f_k = mlp(d_ctx, d, d)
        self.pos = nn.Parameter(torch.randn(cfg.J, d))
        self.blocks = nn.ModuleList(AttnBlock(d, cfg.n_head) for _ in range(cfg.denoiser_blocks))
        self.f_w = nn.Sequential(nn.LayerNorm(d), mlp(d, d, d_x))

    def forward(self, x_noisy, ctx, e):                                 # (B, J, d_x), (B, J, d_ctx), (B, J, 6)
        h = self.f_q(torch.cat([x_noisy, e], -1)) + self.pos
        for block, k in zip(self.blocks, self.keys(ctx)):
            h = block(h, k=k)
        out = self.f_w(h)
        return x_noisy + out if self.residual else out

    def params(self):
        """The tensors `run` reads (see `attend`), matrices as (in, out) views: the x_noisy part of f^Q's first
        layer, f^Q's second layer with the positional vectors added to its bias, each block's
        `AttnBlock.params`, then f^W."""
        q1, q2, ln, w1, w2 = self.f_q[0], self.f_q[2], self.f_w[0], self.f_w[1][0], self.f_w[1][2]
        return (q1.weight[:, :w2.out_features].t(), q2.weight.t(), q2.bias + self.pos, [b.params() for b in self.blocks],
                ln.weight, ln.bias, w1.weight.t(), w1.bias, w2.weight.t(), w2.bias)

    def run(self, x_noisy, query_e, keys, w):
        """forward from query_e = `query_e(e)`, w = `params()` and keys = `keys(ctx)` or `fold(keys(ctx), w)`, which
        the sampler computes once for all its levels: the same function with f^Q's first matmul split (and the
        keys, if folded, taken into the attention's matmuls: `fold_keys`). -> (B, J, d_x)."""
        q1_w, q2_w, q2_b, blocks, ln_w, ln_b, w1_w, w1_b, w2_w, w2_b = w
        B, J, d_x = x_noisy.shape
        h = torch.matmul(F.relu(torch.matmul(x_noisy, q1_w) + query_e), q2_w) + q2_b   # (B, J, d)
        for wb, k in zip(blocks, keys):
            h = attend_folded(h, k, wb, self.n_head) if isinstance(k, tuple) else attend(h, k, wb, self.n_head)
        h = F.layer_norm(h.view(B * J, -1), h.shape[-1:], ln_w, ln_b)
        out = torch.addmm(w2_b, F.relu(torch.addmm(w1_b, h, w1_w)), w2_w).view(B, J, d_x)
        return x_noisy + out if self.residual else out

    def fold(self, keys, w):
        """`fold_keys` of each block's keys (`keys`) on its params (w: `params()`)."""
        return [fold_keys(k, wb) for k, wb in zip(keys, w[3])]

    def keys(self, ctx, first=None):
        """Every block's K = V of ctx (B, J, d_ctx); first: the first layer of f^K already applied (pre-ReLU)."""
        h = self.f_k(ctx) if first is None else self.f_k[2](F.relu(first))
        return [block.keys(h + self.pos) for block in self.blocks]

    def query_e(self, e):
        """The [e_i; e_J] part of f^Q's first layer, bias included: e (..., J, 6) -> (..., J, d)."""
        q1 = self.f_q[0]
        return F.linear(e, q1.weight[:, -e.shape[-1]:], q1.bias)


# ----------------------------------------------------------------------------------------------------
# Generative processes: DM (eq:diffusion_perturb, eq:dm_inference_perturb_*) and OT-CFM

def ddpm_schedule(I, kind="cosine"):
    """abar_i for i = 0..I (eq:diffusion_perturb). The paper calls {beta_i} "decreasing", but with I = 20
    the usual linear 1e-4..0.02 schedule leaves abar_I ~ 0.8, nowhere near noise; so the default is the
    cosine schedule of Nichol & Dhariwal (betas clipped at 0.999), whose abar_I ~ 0 (<= 0.01 is required
    for sampling to start from N(0, I)). "linear" keeps the standard one for comparison. Index 0 is the
    clean pose: abar_0 = 1, so the last step of the sampler returns x0_pred. Computed in float64.
    Returns a float64 tensor (I+1,)."""
    if kind == "cosine":
        s = 0.008
        f = torch.cos((torch.arange(I + 1, dtype=torch.float64) / I + s) / (1 + s) * math.pi / 2) ** 2
        betas = (1 - f[1:] / f[:-1]).clamp(max=0.999)
    else:
        betas = torch.linspace(1e-4, 0.02, I, dtype=torch.float64)
    return torch.cat([torch.ones(1, dtype=torch.float64), torch.cumprod(1 - betas, 0)])


def dm_perturb(x0, abar_i, eps):
    """eq:diffusion_perturb: x_i = sqrt(abar_i) x0 + sqrt(1 - abar_i) eps. abar_i broadcasts against x0."""
    return abar_i.sqrt() * x0 + (1 - abar_i).sqrt() * eps


def ddim_step(x_i, x0_pred, abar_i, abar_prev, eta, noise):
    """eq:dm_inference_perturb_coord / _rotation (DDIM, Song et al. 2021), for any tensor shape:
        eps_i  = (x_i - sqrt(abar_i) x0_pred) / sqrt(1 - abar_i)
        sigma  = eta * sqrt((1 - abar_prev)(abar_prev - abar_i) / (abar_prev (1 - abar_i)))
        x_prev = sqrt(abar_prev) x0_pred + sqrt(1 - abar_prev - sigma^2) eps_i + sigma * noise
    eta = 1 is the sigma_t the paper writes; eta = 0 is deterministic DDIM. abar_* are floats or tensors.
    The sampler takes the same scalars (`ddim_coefficients`) once for all its steps (`Point2Pose._stepper`)."""
    abar_i, abar_prev = torch.as_tensor(abar_i, dtype=x_i.dtype), torch.as_tensor(abar_prev, dtype=x_i.dtype)
    sqrt_abar_i, sqrt_1m_abar_i, sqrt_abar_prev, c_eps, sigma = ddim_coefficients(abar_i, abar_prev, eta)
    eps_i = (x_i - sqrt_abar_i * x0_pred) / sqrt_1m_abar_i
    return sqrt_abar_prev * x0_pred + c_eps * eps_i + sigma * noise


def ddim_coefficients(abar_i, abar_prev, eta):
    """ddim_step's scalars (sqrt(abar_i), sqrt(1 - abar_i), sqrt(abar_prev), sqrt(1 - abar_prev - sigma^2),
    sigma) from tensors abar_i, abar_prev of any one shape (the sampler's: all its steps at once)."""
    sigma = eta * ((1 - abar_prev) * (abar_prev - abar_i) / (abar_prev * (1 - abar_i))).clamp(min=0).sqrt()
    return abar_i.sqrt(), (1 - abar_i).sqrt(), abar_prev.sqrt(), (1 - abar_prev - sigma ** 2).clamp(min=0).sqrt(), sigma


def _lap(C):
    """Exact min-cost assignment of a square cost matrix C (n, n), Jonker & Volgenant's LAPJV (1987): column
    reduction, two passes of augmenting row reduction, then shortest augmenting paths (Dijkstra on reduced
    costs) for the rows still free. Column prices v only fall in the row reduction and every assigned row sits
    on a minimum of C[i] - v, so the duals stay feasible and complementary, and the augmentation keeps them so:
    the result is optimal, not approximate. Returns row_of_col (n,): the row matched to each column.
    On random costs the row reduction places nearly every row; its steps are one row of C each."""
    n = C.shape[0]
    v = C.min(0)                                                          # column reduction
    col = [-1] * n                                                        # col[i]: column of row i
    row = [-1] * n                                                        # row[j]: row on column j
    for j, i in enumerate(C.argmin(0).tolist()):
        if col[i] < 0:
            col[i], row[j] = j, i
    free = [i for i in range(n) if col[i] < 0]
    for _ in range(2):
        free = _row_reduction(C, v, free, col, row, budget=4 * n)
    for f in free:
        _augment(C, v, f, col, row)
    return np.array(row)


def _row_reduction(C, v, free, col, row, budget):
    """LAPJV's augmenting row reduction (an auction step): each free row takes its cheapest column j1 of C - v,
    and v[j1] drops by the gap to the second cheapest, so the row holds both; the row it displaces goes next
    (at once if v fell, else in the list returned, the rows still free). Rows with nearly equal costs outbid
    each other by that gap, which can be ~1e-16 (a price war without end in floats), so after `budget` steps
    the rows still free are returned as they are: every step keeps the duals feasible, and the shortest paths
    of `_augment` place the rest exactly."""
    k, left = 0, []
    while k < len(free):
        if budget == 0:
            return left + free[k:]
        budget -= 1
        i = free[k]
        k += 1
        r = C[i] - v
        j1 = int(r.argmin())
        u1 = r[j1]
        r[j1] = np.inf
        j2 = int(r.argmin())
        u2 = r[j2]
        i0 = row[j1]
        if u1 < u2:
            v[j1] -= u2 - u1
        elif i0 >= 0:                                                     # a tie: the second column, if free
            j1, i0 = j2, row[j2]
        col[i], row[j1] = j1, i
        if i0 >= 0:
            col[i0] = -1
            if u1 < u2:
                k -= 1
                free[k] = i0
            else:
                left.append(i0)
    return left


def _augment(C, v, f, col, row):
    """A shortest augmenting path from the free row f (Dijkstra on the reduced costs C_ij - u_i - v_j >= 0,
    u_i implied by i's tight column), then the price update that keeps the scanned columns tight, then the
    flip of the path."""
    d = C[f] - v                                                          # (n,) path cost to each column
    pred = np.full(len(d), f)
    open_ = d.copy()                                                      # d, the scanned columns at inf
    scanned, dist = [], []
    while True:
        j = int(open_.argmin())
        mu = open_[j]
        open_[j], d[j] = np.inf, -np.inf                                  # -inf: never relaxed again
        scanned.append(j)
        dist.append(mu)
        i = row[j]
        if i < 0:
            break
        r = C[i] - v
        r += mu - r[j]                                                    # via the tight edge (i, j)
        better = r < d
        open_[better] = d[better] = r[better]
        pred[better] = i
    v[scanned[:-1]] += np.array(dist[:-1]) - mu
    while True:                                                           # flip the path back to f
        i = pred[j]
        row[j] = i
        j, col[i] = col[i], j
        if i == f:
            return


def ot_pair(x0, x1):
    """The 2-Wasserstein minibatch OT plan pi of the OT-CFM perturbation (Tong et al. 2023): with uniform
    weights and equal batch sizes the exact plan is a permutation. x0 (B, D), x1 (B, D) -> LongTensor p
    (B,) such that pairing x0[p[k]] with x1[k] minimises sum_k ||x0[p[k]] - x1[k]||^2, exactly.
    The cost is -2 x0 x1^T: ||x0_a||^2 and ||x1_k||^2 add the same to every permutation's total."""
    if x0.dim() != 2 or x0.shape != x1.shape:
        raise ValueError(f"ot_pair needs two (B, D) tensors of one shape, got {tuple(x0.shape)}, {tuple(x1.shape)}")
    return ot_plans([(x0, x1)])[0]


def ot_plans(pairs):
    """`ot_pair` of each (x0, x1) of a list of pairs of one B -> LongTensor (len(pairs), B). The assignment runs
    on the host: the (B, B) costs of all pairs come back in one copy (on CUDA one wait for the GPU, not one
    per pair) and the plans go back in one. Non-finite costs have no plan: the identity, and the caller's
    finiteness check reports them."""
    C = torch.stack([-2 * x0.detach().double() @ x1.detach().double().T for x0, x1 in pairs]).cpu().numpy()  # (K, B, B)
    plans = [_lap(c) if np.isfinite(c).all() else np.arange(len(c)) for c in C]
    return to_device(torch.from_numpy(np.stack(plans)), pairs[0][0].device)


def to_device(x, device):
    """A host tensor x on device. To CUDA it goes through pinned memory with non_blocking, so the copy is
    queued behind the GPU's work instead of waiting for it (a plain .to(cuda) from pageable memory waits)."""
    if torch.device(device).type == "cuda":
        return x.pin_memory().to(device, non_blocking=True)
    return x.to(device)


def cfm_perturb(z0, z1, t, sigma, eps):
    """OT-CFM perturbation (the unlabelled equation under "Noise perturbation mechanism"):
    x_i = (i/I) Z_I + (1 - i/I) Z_0 + sigma eps, with t = i/I, Z_0 the (OT-paired) noise, Z_I the pose."""
    return t * z1 + (1 - t) * z0 + sigma * eps


def smooth_l1(pred, target, tau=0.01):
    """eq:smooth_l1 (subsec:method_train_inference): 50 d^2 if d < tau else d - 0.005, d = |pred - target|,
    elementwise. With tau = 0.01 this is torch's smooth_l1_loss with beta = 0.01 (0.5 d^2 / beta)."""
    d = (pred - target).abs()
    return torch.where(d < tau, 0.5 * d * d / tau, d - 0.5 * tau)


def pose_loss(pred, target):
    """eq:loss_fn: L = (1/J) SmoothL1(X_pred, X_gt), summed over each pose's J x 9 values, divided by J,
    averaged over the batch. pred, target (B, J, 9) -> scalar."""
    return smooth_l1(pred, target).sum((-2, -1)).mean() / pred.shape[-2]


# ----------------------------------------------------------------------------------------------------
# Metrics (subsec:exp_quan)

def mpjpe(pred_joints, gt_joints):
    """Mean per-joint position error of root-relative coordinates, in millimetres (inputs in metres)."""
    return float((pred_joints - gt_joints).norm(dim=-1).mean() * 1000)


def geodesic_angle(pred_6d, gt_6d):
    """Per-joint geodesic angle (radians) between the rotations of two 6D tensors (..., 6) -> (...)."""
    R = rotation_6d_to_matrix(pred_6d).transpose(-1, -2) @ rotation_6d_to_matrix(gt_6d)
    cos = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return cos.clamp(-1, 1).acos()


def angular_error(pred_6d, gt_6d):
    """Mean geodesic angle between predicted and ground-truth joint rotations, in degrees."""
    return float(geodesic_angle(pred_6d, gt_6d).mean() * 180 / math.pi)


def pose_errors(pred, gt):
    """Both numbers of the paper's tables for poses (..., J, 9): {"mpjpe": mm, "angular": degrees}."""
    return {"mpjpe": mpjpe(pred[..., :3], gt[..., :3]), "angular": angular_error(pred[..., 3:], gt[..., 3:])}


# ----------------------------------------------------------------------------------------------------
# The model

class Point2Pose(nn.Module):
    """Point2Pose (sec:method): encode(P, X) -> F_px, denoise(X_noisy, F_px, i) -> X_pred, loss, sample."""

    @staticmethod
    def from_checkpoint(path, device="cpu"):
        """The model of a train.py checkpoint, built from its own config (model.cfg): a Point2Pose, or a Movin for
        a --model movin file. CheckpointError (one line) for a missing, truncated, foreign or mismatched file."""
        return load_checkpoint(path, device)[0]

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.point_encoder = PointEncoder(cfg)
        self.history_encoder = None if cfg.no_pose_point else PoseHistoryEncoder(cfg)
        k_px = cfg.k_p + (0 if cfg.no_pose_point else cfg.k_x)
        if cfg.joint_cloud:
            self.joint_query = nn.Parameter(torch.randn(cfg.J, cfg.d_model))
            self.joint_query_x = None if cfg.no_pose_point else nn.Linear(cfg.k_x, cfg.d_model)
        if cfg.joint_denoiser:                                            # ablation (f)
            self.denoiser_X = Denoiser(cfg, 9, k_px, residual=False)
        else:
            self.denoiser_J = Denoiser(cfg, 3, k_px, residual=False)      # eq:coordinate_attn
            self.denoiser_R = Denoiser(cfg, 6, 3 + k_px, residual=cfg.rotation_residual)  # eq:rotation_attn
        if cfg.history_residual != "none" and not cfg.no_pose_point:      # only where `anchor` gives a skip
            self.gate = nn.Linear(k_px, 1)                                # history_residual's gate logit / 5
            nn.init.constant_(self.gate.bias, 1.2)                        # starts open: sigmoid(6) = 0.9975
        self.register_buffer("abar", ddpm_schedule(cfg.I, cfg.schedule).float())

    def check_inputs(self, points, history, target=None, check_finite=True):
        """One ValueError line for bad input, before anything deep in torch can fail on it. Returns (points,
        history, target) in the model's dtype: float64 and float16 tensors are cast to it (float32 unless the
        model was converted); integer and bool tensors are refused, as are non-tensors (a numpy array too).
        check_finite=False skips the NaN / inf scan, which reads a value back to the host (on CUDA a wait for
        the GPU), for a caller whose data was checked when it loaded (train.py's training step)."""
        cfg, dtype = self.cfg, next(self.parameters()).dtype
        for name, x in (("points", points), ("history", history), ("target", target)):
            if x is None:
                continue
            if not torch.is_tensor(x):
                raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__module__}.{type(x).__name__}")
            if not x.is_floating_point():
                raise ValueError(f"{name} must be a floating-point tensor (metres), got {x.dtype}")
        if points.dim() != 4 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, T, N, 3), got {tuple(points.shape)}")
        B, T, N, _ = points.shape
        if B == 0:
            raise ValueError("points has B=0 windows; give at least one")
        if not 2 <= T <= cfg.T:
            raise ValueError(f"points has T={T} frames; this model takes 2 <= T <= {cfg.T} (its training T)")
        if N < cfg.M:
            raise ValueError(f"points has N={N} points per frame, fewer than the patch size M={cfg.M}")
        if N < cfg.G:
            raise ValueError(f"points has N={N} points per frame, fewer than the G={cfg.G} patch centres")
        shape = (B, T - 1, cfg.J, 9)
        if tuple(history.shape) != shape:
            raise ValueError(f"history must be (B, T-1, J, 9) = {shape}, got {tuple(history.shape)}")
        if target is not None and tuple(target.shape) != (B, cfg.J, 9):
            raise ValueError(f"target must be (B, J, 9) = {(B, cfg.J, 9)}, got {tuple(target.shape)}")
        out = []
        for name, x in (("points", points), ("history", history), ("target", target)):
            if x is not None and check_finite and not torch.isfinite(x).all():
                raise ValueError(f"{name} contains NaN or inf values")
            if x is not None and check_finite and x.dtype != dtype and not torch.isfinite(x.to(dtype)).all():
                raise ValueError(f"{name} reaches {x.abs().max().item():.3g}, beyond the range of the model's {dtype}")
            out.append(None if x is None else x.to(dtype))
        return out

    def encode(self, points, history, groups=None, tokens=None):
        """eq:pc_imu_feature: F_px = [F_x; Duplicate(F_p^st, J)]. (B, T, N, 3), (B, T-1, J, 9) -> (B, J, k_px).
        Ablation (e) drops F_x: F_px = Duplicate(F_p^st, J). joint_cloud (not in the paper, README ambiguity
        20) adds a per-joint part to Duplicate(F_p^st, J) (`PointEncoder.window`). groups: `group_frames` of the
        clouds before the heading turn (None: found here); tokens (B, T, G, d): the frames'
        `PointEncoder.frame_tokens`, given instead of points by a tracker that keeps them (points is then
        ignored)."""
        if self.cfg.pc_last_frame_only:                                   # tab:supp_ablation
            points = None if points is None else points[:, -1:]
            groups = None if groups is None else {k: v[:, -1:] for k, v in groups.items()}
            tokens = None if tokens is None else tokens[:, -1:]
        pe = self.point_encoder
        f_x = None if self.history_encoder is None else self.history_encoder(history)   # (B, J, k_x)
        q = None
        if self.cfg.joint_cloud:                                          # joint j's query: its vector + F_x
            q = self.joint_query.expand(history.shape[0], -1, -1)         # (B, J, d)
            if f_x is not None:
                q = q + self.joint_query_x(f_x)
        f_p = pe.window(tokens, q) if tokens is not None else pe(points, groups, q)
        if q is None:
            f_p = f_p[:, None].expand(-1, self.cfg.J, -1)                 # Duplicate(F_p^st, J): (B, J, k_p)
        return f_p if f_x is None else torch.cat([f_x, f_p], -1)

    def group_frames(self, points):
        """`PointEncoder.group` of every frame of points (B, T, N, 3): a dict of (B, T, ...) index tensors."""
        B, T, N, _ = points.shape
        return {k: v.unflatten(0, (B, T)) for k, v in self.point_encoder.group(points.reshape(B * T, N, 3)).items()}

    def denoise(self, x_noisy, f_px, i, anchor=None):
        """eq:denoising_coord_rotation, eq:denoising_overview: J_pred = f_J(J_noisy, F_px, e_i, e_J), then
        R_pred = f_R(R_noisy, J_pred, F_px, e_i, e_J); X_pred = [J_pred; R_pred].
        x_noisy (B, J, 9), f_px (B, J, k_px), i a number or (B,), anchor (B, J, 9) or None -> (B, J, 9).

        With an anchor (history_residual "velocity" or "last"; not in the paper, off by default) the
        denoisers predict the change from it: X_pred = g * anchor + f, with a per-joint gate g (`gate_weight`),
        the same kind of skip as eq:rotation_attn's residual, taken from the history; it extrapolates well
        from true histories and integrates its own errors in rollouts (README ambiguity 15)."""
        B, dev = x_noisy.shape[0], x_noisy.device    # a number is filled on the device: no copy from the host
        i = i.to(dev).expand(B) if torch.is_tensor(i) else torch.full((B,), i, device=dev)
        e = embeddings(i, self.cfg.J)                                     # (B, J, 6)
        skip = torch.zeros_like(x_noisy) if anchor is None else self.gate_weight(f_px) * anchor  # (B, J, 9)
        if self.cfg.joint_denoiser:
            return skip + self.denoiser_X(x_noisy, f_px, e)
        j_pred = skip[..., :3] + self.denoiser_J(x_noisy[..., :3], f_px, e)
        r_pred = skip[..., 3:] + self.denoiser_R(x_noisy[..., 3:], torch.cat([j_pred, f_px], -1), e)
        return torch.cat([j_pred, r_pred], -1)

    def _prepare(self, f_px, anchor):
        """What `denoise` computes from F_px and the anchor alone, once for all of a window's levels: the gated
        skip, the keys of the coordinate denoiser (or the joint one) and the F_px part of the rotation
        denoiser's context layer (B, J, d). -> a dict for `_sample`."""
        prep = {"skip": None if anchor is None else self.gate_weight(f_px) * anchor}
        if self.cfg.joint_denoiser:
            return {**prep, "X": self.denoiser_X.keys(f_px)}
        k1 = self.denoiser_R.f_k[0]
        return {**prep, "J": self.denoiser_J.keys(f_px), "R": F.linear(f_px, k1.weight[:, 3:], k1.bias)}

    def gate_weight(self, f_px):
        """history_residual's gate g = sigmoid(5 Linear(F_px)) (B, J, 1); the factor 5 lets the gate open fully,
        or close on a noise history, within a few hundred steps."""
        return torch.sigmoid(5 * self.gate(f_px))

    def anchor(self, history):
        """The skip of history_residual (B, J, 9), or None: "last" is the last history pose X_(T-1);
        "velocity" extrapolates it at constant velocity, 2 X_(T-1) - X_(T-2) (X_(T-1) when the history
        has one frame); with "last" the velocity has to come from the ST-GCN features."""
        mode = self.cfg.history_residual
        if mode == "none" or self.cfg.no_pose_point:
            return None
        if mode == "last" or history.shape[1] < 2:
            return history[:, -1]
        return 2 * history[:, -1] - history[:, -2]

    def augment_history(self, history, generator=None):
        """Training-time history corruption (not in the paper), the errors of an autoregressive run:
        - with probability history_turn_p the whole history turns about z by an angle ~ U(-pi, pi), while the
          clouds and the target do not: a rollout whose heading went wrong, which the model must read back
          from the cloud (without it, `--init noise` rollouts can lock onto the body seen from behind);
        - a constant offset of std u * history_jitter (u ~ U(0, 1));
        - with probability history_noise_p, N(0, I) instead, as `sample.py --init noise` starts
          (tab:cmp_lack_prior). README ambiguity 14."""
        cfg = self.cfg
        B, dev = history.shape[0], history.device
        if cfg.history_turn_p > 0:
            turn = (2 * torch.rand(B, generator=generator, device=dev) - 1) * math.pi
            turn = turn * (torch.rand(B, generator=generator, device=dev) < cfg.history_turn_p)
            history = rotate_pose(history, rot_z(turn))
        u = torch.rand(B, 1, 1, 1, generator=generator, device=dev)
        offset = torch.randn(B, 1, *history.shape[2:], generator=generator, device=dev)
        history = history + cfg.history_jitter * u * offset
        noise = torch.randn(history.shape, generator=generator, device=dev)
        replace = torch.rand(B, 1, 1, 1, generator=generator, device=dev) < cfg.history_noise_p
        return torch.where(replace, noise, history)

    @torch.no_grad()
    def own_error_history(self, points, history, target, groups, rows, generator=None):
        """With probability history_self_p per window (not in the paper), the history (B, T-1, J, 9) is offset,
        every frame alike, by u times the model's own error on the window, u ~ U(0, 2): X_hist + u (X_pred -
        X_gt), X_pred from a 4-level sample of the weights as they are. In a rollout the history carries the
        model's own earlier errors, which persist from frame to frame; jitter and noise are not shaped like them.
        Costs a forward pass of the encoders on the chosen windows. The draws are the whole batch's; the
        errors are computed for the rows of this call (points, groups: those rows; history, target: all)."""
        p = self.cfg.history_self_p
        if p == 0 or self.cfg.history_rollout_k or self.cfg.no_pose_point or self.cfg.regression:
            return history
        B, dev = history.shape[0], history.device
        u = 2 * torch.rand(B, generator=generator, device=dev)
        sel = self._chosen_windows(B, rows, generator, dev)
        if not sel.any():
            return history
        r = sel[rows]                                                       # the chosen rows among points'
        f_px = self.encode(points[rows][r], history[sel], {k: v[r] for k, v in groups.items()})
        plan = self.sampler_plan(self.cfg.generative, min(4, self.cfg.I))
        x_pred = self._sample(f_px, self.anchor(history[sel]), generator, plan)   # (b, J, 9)
        history = history.clone()
        history[sel] += u[sel].view(-1, 1, 1, 1) * (x_pred - target[sel])[:, None]
        return history

    def _chosen_windows(self, B, rows, generator, dev):
        """(B,) bool: the windows of this call's rows that history_self_p picks. Each window of the whole batch
        draws, so data-parallel processes draw alike and each keeps its own rows."""
        chosen = torch.rand(B, generator=generator, device=dev) < self.cfg.history_self_p
        sel = torch.zeros(B, dtype=torch.bool, device=dev)
        sel[rows] = chosen[rows]
        return sel

    @torch.no_grad()
    def rollout_history(self, history, prev, rows, generator=None):
        """With history_rollout_k = k > 0 (not in the paper), a fraction history_self_p of the training windows
        get the history a rollout would give them: from the ground-truth history of the window k frames earlier,
        the model (its weights as they are, 4-level samples, `sample`) predicts the next k frames in turn, each
        prediction becoming the last history frame of the next window. The last min(k, T-1) history frames are
        then the model's own, with the error that builds up over k steps, while the clouds stay true.
        history (B, T-1, J, 9); prev from `train.get_batch`: points (B, k, T, N, 3) of the k windows before,
        the history (B, T-1, J, 9) of the first of them, and valid (B,) (a window with k windows before it in
        its sequence); None leaves the history as it is. Only this call's rows are rolled out; the sampling
        noise comes from a generator seeded once from generator, so the batch's other draws do not depend on rows."""
        cfg = self.cfg
        if not cfg.history_rollout_k or prev is None or cfg.no_pose_point or cfg.regression:
            return history
        prev_points, prev_history, valid = prev
        B, dev = history.shape[0], history.device
        seed = int(torch.randint(2 ** 62, (1,), generator=generator, device=dev))
        sel = self._chosen_windows(B, rows, generator, dev) & valid
        if not sel.any():
            return history
        g = torch.Generator(device=dev).manual_seed(seed)
        h = prev_history[sel]                                               # (b, T-1, J, 9)
        for j in range(prev_points.shape[1]):
            x = self.sample(prev_points[sel, j], h, generator=g, steps=min(4, cfg.I))   # (b, J, 9)
            h = torch.cat([h[:, 1:], x[:, None]], 1)
        history = history.clone()
        history[sel] = h
        return history

    def to_heading_frame(self, points, history, generator=None, train=False):
        """heading_frame (not in the paper): turn the clouds (B, T, N, 3) and the history (B, T-1, J, 9) about z
        by R_z(-psi), psi the heading of the last history pose's root (`heading_rotation`), so that the model
        always sees the body facing one way; predictions are turned back. Returns points, history, R_z (or
        None when off). Why: a subject's heading is uniform over 360 degrees in the world frame, which a small
        model learns slowly (README ambiguity 13). In a rollout the heading comes from the model's own last
        prediction, so training (train=True) turns the frame by a random N(0, heading_jitter^2) angle, clouds
        and poses together. Ablation (e) turns the frame off as well, since the angle is read from the history
        that (e) must not see; heading_frame=False alone ("Ours w/o heading frame") separates the two."""
        if not self.cfg.heading_frame or self.cfg.no_pose_point:          # ablation (e) sees no history at all
            return points, history, None
        turn = None
        if train:                                                         # training: the frame is off by a bit
            turn = self.cfg.heading_jitter * torch.randn(len(points), generator=generator, device=points.device)
        Rz = heading_rotation(history[:, -1, 0, 3:], turn)                 # (B, 3, 3)
        return points @ Rz.transpose(1, 2)[:, None], rotate_pose(history, Rz), Rz

    def _groups(self):
        """The factorized perturbation treats J and R apart (subsubsec:method_noise_perturbation)."""
        return [slice(0, 9)] if self.cfg.joint_denoiser else [slice(0, 3), slice(3, 9)]

    def _ot_noise(self, x1, generator=None, eps=None):
        """Noise OT-paired with x1 (B, J, 9) over the batch, separately for J and R: the Z_0 of pi(eps, X).
        eps (B, J, 9) is the noise to reorder, drawn from generator when None."""
        if eps is None:
            eps = torch.randn(x1.shape, generator=generator, device=x1.device)
        z0, groups = torch.empty_like(x1), self._groups()
        plans = ot_plans([(eps[..., g].flatten(1), x1[..., g].flatten(1)) for g in groups])   # (factors, B)
        for g, p in zip(groups, plans):
            z0[..., g] = eps[p][..., g]
        return z0

    def perturb(self, x_gt, i, generator=None):
        """Perturb_DM (eq:diffusion_perturb) or Perturb_OT-CFM of x_gt (B, J, 9) at levels i (B,)."""
        eps = torch.randn(x_gt.shape, generator=generator, device=x_gt.device)
        if self.cfg.generative == "dm":
            return dm_perturb(x_gt, self.abar[i].view(-1, 1, 1), eps)
        t = (i.float() / self.cfg.I).view(-1, 1, 1)
        return cfm_perturb(self._ot_noise(x_gt, generator), x_gt, t, self.cfg.sigma, eps)

    def loss(self, points, history, target, generator=None, rows=None, check_finite=True, prev=None):
        """alg:algorithm_train: F_px, then i ~ Uniform, X_i = Perturb(X_gt, i), X_pred_i = denoise, eq:loss_fn.

        The paper draws i uniformly from [0, I]. By default we draw the levels the sampler visits: DM
        i in {1..I} (i = 0 is the clean pose, abar_0 = 1), OT-CFM i in {0..I-1} (i = I is the pose itself);
        train_i_closed=True draws from all of {0..I}. Returns a scalar.

        rows (a slice, None: all): the rows of the batch whose loss this call computes, their mean. The random
        draws and the OT plan of the perturbation are the whole batch's (they are cheap; the encoders and the
        denoisers, which are not, see only `rows`), so K data-parallel processes that each take 1/K of a batch
        give the one-process loss of that batch row for row (train.py under torchrun). check_finite: see
        `check_inputs`. prev: the windows before, for `rollout_history`."""
        cfg = self.cfg
        points, history, target = self.check_inputs(points, history, target, check_finite)
        rows = slice(None) if rows is None else rows
        history = self.rollout_history(history, prev, rows, generator)
        history = self.augment_history(history, generator)
        groups = self.group_frames(points[rows])                          # distances only: before the turn
        points, history, Rz = self.to_heading_frame(points, history, generator, train=True)
        target = target if Rz is None else rotate_pose(target, Rz)
        history = self.own_error_history(points, history, target, groups, rows, generator)
        f_px, anchor = self.encode(points[rows], history[rows], groups), self.anchor(history[rows])
        B = target.shape[0]
        if cfg.regression:
            return pose_loss(self.denoise(torch.zeros_like(target[rows]), f_px, 0, anchor), target[rows])
        lo, hi = (0, cfg.I + 1) if cfg.train_i_closed else ((1, cfg.I + 1) if cfg.generative == "dm" else (0, cfg.I))
        i = torch.randint(lo, hi, (B,), generator=generator, device=target.device)
        x_noisy = self.perturb(target, i, generator)                      # (B, J, 9): the OT plan is the batch's
        return pose_loss(self.denoise(x_noisy[rows], f_px, i[rows], anchor), target[rows])

    def forward(self, *args, **kwargs):
        """`loss`, whatever its arguments (MOVIN's as well): DistributedDataParallel runs a module's forward, so
        under torchrun train.py calls the loss as this."""
        return self.loss(*args, **kwargs)

    @torch.no_grad()
    def sample(self, points, history, method=None, generator=None, steps=None):
        """alg:algorithm_inference (DM) / eq:cfm_inference_perturb (OT-CFM): X_pred (B, J, 9) from noise.

        DM: X_I ~ N(0, I); for i = I..1 (or a DDIM subsequence of `steps` levels) X_pred_i = denoise(X_i),
        X_{i-1} = ddim_step(...); returns X_pred at the last step. The algorithm runs the J chain to the end
        and then the R chain, as `_sample` does (the R chain's contexts then pass f^K for all levels at once).
        OT-CFM: X_0 ~ N(0, I); for i = 0..I-1, X_pred_i = denoise(X_i) and
        "literal":          X_{i+1} = Perturb_OT-CFM(X_pred_i, i+1), fresh noise, each window on its own;
        "literal_batch_ot": the same with the fresh noise OT-paired with the whole batch's X_pred_i;
        "euler":            X_{i+1} = X_i + (1/I)(X_pred_i - X_i) / (1 - i/I), the ODE step with the noise kept.
        Returns X_pred of the last level, i = I - I/steps (one denoiser call per level).

        Perturb_OT-CFM draws (Z_0, Z_I) from the OT plan pi(eps, X) over a minibatch. In training that is the
        minibatch of ground-truth poses (`perturb`). At inference the model predicts one window at a time, and
        the plan of a batch of one pair is that pair: "literal" gives each window its own noise, the same
        sampler as streaming with B = 1. "literal_batch_ot" makes the evaluation batch the OT minibatch: a
        window's prediction then depends on the other windows in its batch (metrics change with the chunk
        size), and every level solves a B x B assignment (`ot_pair`). The noise is drawn window by window
        (`_window_noise`): window b's depends on the generator and on b, not on the other windows or on B.
        steps is an integer in [1, I] (None: I); inputs are checked and cast by `check_inputs`; a non-finite
        prediction (inputs far outside the scale of metres) is a ValueError, not NaN poses."""
        cfg = self.cfg
        method = method or cfg.generative
        steps = cfg.I if steps is None else steps
        if method not in ("dm", "cfm"):
            raise ValueError(f"method must be 'dm' or 'cfm', got {method!r}")
        if isinstance(steps, bool) or not isinstance(steps, int) or not 1 <= steps <= cfg.I:
            raise ValueError(f"steps must be an integer in [1, I={cfg.I}], got {steps!r}")
        inputs, history, _ = self.check_inputs(points, history)
        groups = self.group_frames(inputs)                                # distances only: before the turn
        points, history, Rz = self.to_heading_frame(inputs, history)
        plan = self.sampler_plan(method, steps)
        x = self._sample(self.encode(points, history, groups), self.anchor(history), generator, plan)
        return self._finish(x, Rz, inputs)

    def _finish(self, x, Rz, inputs):
        """The prediction turned back out of the heading frame; a ValueError if it is not finite, naming the
        inputs' scale (read back to the host only then)."""
        if not torch.isfinite(x).all():
            raise ValueError(f"non-finite prediction: the input points reach {inputs.abs().max().item():.3g} m; "
                             "the model expects metres, clouds centred per frame of about 1 m")
        return x if Rz is None else rotate_pose(x, Rz.transpose(1, 2))

    def _window_noise(self, B, n, generator, device):
        """n draws of N(0, I) (J, 9) for each of B windows, (n, B, J, 9). Window b's n draws are one call,
        after windows 0..b-1's, so they depend on the generator and on b only: the other windows, and B,
        change nothing in them (in one (B, J, 9) call a row's values can change with B)."""
        return torch.stack([torch.randn(n, self.cfg.J, 9, generator=generator, device=device) for _ in range(B)], 1)

    @torch.no_grad()
    def sampler_plan(self, method, steps):
        """What the sampler takes from the weights and the levels alone, for `_sample`: the levels, the step's
        scalars (DM: `ddim_coefficients` per step; OT-CFM: t = i/I per level), and per denoiser its
        `Denoiser.params` with every tensor contiguous (matrices (in, out), the faster layout for MKL's small
        matmuls: see `attend`) and its [e_i; e_J] term of every level (L, J, d). A tracker makes one plan (the
        weights as they are then); `sample` makes one per call."""
        cfg = self.cfg
        if method == "dm":
            levels = torch.linspace(cfg.I, 0, steps + 1).round().long().tolist()
            c = ddim_coefficients(self.abar[levels[:-1]], self.abar[levels[1:]], cfg.eta)
            coef = list(zip(*(v.tolist() for v in c)))                      # per step, 5 numbers
        else:
            levels = [k * cfg.I / steps for k in range(steps)] + [cfg.I]
            coef = [i / cfg.I for i in levels]
        e = embeddings(to_device(torch.tensor(levels[:-1], dtype=torch.float32), self.abar.device), cfg.J)   # (L, J, 6)

        def copy(w):
            return [copy(v) for v in w] if isinstance(w, (list, tuple)) else w.detach().contiguous()
        plan = {"method": method, "levels": levels, "coef": coef}
        for name in ("X",) if cfg.joint_denoiser else ("J", "R"):
            den = getattr(self, "denoiser_" + name)
            plan[name] = copy(den.params()), den.query_e(e)
        return plan

    def _sample(self, f_px, anchor, generator, plan):
        """The sampler of `sample` from F_px (B, J, k_px) and the anchor (B, J, 9) or None -> X_pred (B, J, 9),
        on a `sampler_plan`. The J chain runs to its end first; then the R chain's contexts [J_pred_i; F_px] of
        all levels pass f^K (`_rotation_keys`), and the R chain runs. The keys of one context shared by all
        levels (J's, or X's) are folded (`fold_keys`); the R keys, one set per level, are not: folding costs
        more than it saves when each set serves a single query."""
        cfg, steps = self.cfg, len(plan["levels"]) - 1
        B, dev = f_px.shape[0], f_px.device
        if cfg.regression:
            return self.denoise(torch.zeros(B, cfg.J, 9, device=dev), f_px, 0, anchor)
        # X_I or X_0, then DM: one noise per step; literal OT-CFM: eps and Z_0 at each level but the last
        n = 1 + steps if plan["method"] == "dm" else 1 if cfg.cfm_sampler == "euler" else 2 * steps - 1
        noise = self._window_noise(B, n, generator, dev)                  # (n, B, J, 9)
        prep = self._prepare(f_px, anchor)
        if cfg.joint_denoiser:
            (w, e), f = plan["X"], self.denoiser_X.fold(prep["X"], plan["X"][0])
            return self._chain(self.denoiser_X, w, e, lambda k: f, self._stepper(plan, noise), noise, prep["skip"])[1]
        s = prep["skip"]
        s_j, s_r = (None, None) if s is None else (s[..., :3], s[..., 3:])
        (w, e), f = plan["J"], self.denoiser_J.fold(prep["J"], plan["J"][0])
        j_pred, x_j = self._chain(self.denoiser_J, w, e, lambda k: f, self._stepper(plan, noise[..., :3]), noise[..., :3], s_j)
        (w, e), keys = plan["R"], self._rotation_keys(j_pred, prep["R"])
        _, x_r = self._chain(self.denoiser_R, w, e, keys, self._stepper(plan, noise[..., 3:]), noise[..., 3:], s_r)
        return torch.cat([x_j, x_r], -1)

    def _rotation_keys(self, j_pred, ctx_f_px):
        """keys(k): the R denoiser's keys (`Denoiser.keys`) at level k from its context [J_pred_k; F_px], with
        j_pred (L, B, J, 3) and ctx_f_px the F_px part of f^K's first layer (B, J, d). Levels pass f^K together,
        as many as keep a batch near 2^20 values (at B = 1 all of them, where the per-op overhead is the cost;
        at large B one at a time), each batch when its first level is asked for (k in order)."""
        den, n, done = self.denoiser_R, max(1, 2 ** 20 // ctx_f_px.numel()), {}

        def keys(k):
            if k not in done:
                done.clear()
                first = F.linear(j_pred[k:k + n], den.f_k[0].weight[:, :3]) + ctx_f_px   # (n, B, J, d)
                batch = den.keys(None, first)                               # per block (n, B, heads, J, d/heads)
                done.update({k + i: [kb[i] for kb in batch] for i in range(len(first))})
            return done[k]
        return keys

    def _chain(self, den, w, query_e, keys, update, noise, skip):
        """One denoiser's chain from its first noise: at each level k, den.run on its params w, query_e[k] and
        keys(k), plus the skip (or None), then `update` (`_stepper`) to the next level. noise (n, B, J, c) ->
        predictions (L, B, J, c), output."""
        x, preds = noise[0], []
        for k in range(len(query_e)):
            p = den.run(x, query_e[k], keys(k), w)
            preds.append(p if skip is None else skip + p)
            x = update(x, preds[-1], k)
        return torch.stack(preds), x

    def _stepper(self, plan, noise):
        """update(x_k, X_pred_k, k) -> x_{k+1} for one chain with draws noise (n, B, J, c), in few ops: the noise
        terms are formed for all levels at once. DM: ddim_step, as x_pred * sqrt(abar_prev) + sigma noise +
        (x_k - sqrt(abar_k) x_pred) * c_eps / sqrt(1 - abar_k). OT-CFM "literal": Perturb_OT-CFM(X_pred_k, k+1)
        = t X_pred + ((1 - t) Z_0 + sigma eps) with the chain's next eps and Z_0; "literal_batch_ot": that Z_0
        OT-paired with the batch's X_pred_k (`ot_pair`, per chain as `_ot_noise` pairs J and R apart);
        "euler": the ODE step. OT-CFM's last level returns X_pred."""
        cfg, coef, last = self.cfg, plan["coef"], len(plan["levels"]) - 2
        if plan["method"] == "dm":
            sn = noise[1:] * noise.new_tensor([c[4] for c in coef]).view(-1, 1, 1, 1)   # sigma * noise per step
            return lambda x, p, k: torch.add(sn[k], p, alpha=coef[k][2]).add_(
                torch.sub(x, p, alpha=coef[k][0]), alpha=coef[k][3] / coef[k][1])
        t = coef
        if cfg.cfm_sampler == "literal":
            rest = (1 - noise.new_tensor(t[1:-1]).view(-1, 1, 1, 1)) * noise[2::2] + cfg.sigma * noise[1::2]
            return lambda x, p, k: p if k == last else torch.add(rest[k], p, alpha=t[k + 1])
        if cfg.cfm_sampler == "euler":
            return lambda x, p, k: p if k == last else x.add(p - x, alpha=(t[k + 1] - t[k]) / (1 - t[k]))

        def update(x, p, k):
            if k == last:
                return p
            eps, z0 = noise[2 * k + 1], noise[2 * k + 2]
            z0 = z0[ot_plans([(z0.flatten(1), p.flatten(1))])[0]]            # pi(eps, X_pred_k) over the batch
            return cfm_perturb(z0, p, t[k + 1], cfg.sigma, eps)
        return update


# ----------------------------------------------------------------------------------------------------
# MOVIN (Jang et al. 2023, arXiv 2309.09314), the baseline of tab:cmp_baselines and tab:cmp_baselines_ar

def gaussian_kl(mu_q, logvar_q, mu_p, logvar_p):
    """KL(N(mu_q, diag e^logvar_q) || N(mu_p, diag e^logvar_p)), summed over the latent, averaged over the batch:
    (1/2) sum [logvar_p - logvar_q + (e^logvar_q + (mu_q - mu_p)^2) / e^logvar_p - 1]. (B, z) each -> scalar."""
    kl = logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p).square()) / logvar_p.exp() - 1
    return 0.5 * kl.sum(-1).mean()


class Movin(nn.Module):
    """MOVIN: an autoregressive conditional VAE of the current pose X_t given the point clouds and the previous pose.

    Feature encoder: a PointNet++ single-scale encoder per frame (FPS to G centres, a ball query of sa_radius,
    a set abstraction, then a global one) gives one token per cloud; an MLP of the previous pose X_(t-1) gives
    one more; a transformer block over the T + 1 tokens (learned positions, the last cloud always at the last
    cloud position, so T1 < T runs) aggregates them over time. The condition c (B, 2 d) is [the current
    cloud's token; the previous pose's token] after it.
    CVAE: posterior q(z | X_t, c) and learned prior p(z | c), diagonal Gaussians; a mixture-of-experts pose
    generator (expert weights blended by a gate of [z; c], as in MANN / Motion VAE) maps [z; c] to X_t.
    Training: z ~ q by reparameterisation, L = MSE(X_pred, X_gt) + beta KL(q || p) (`loss`). Test: z ~ p(z | c).
    Inputs and outputs are Point2Pose's (sec:supp_exp_detail: coordinates and 6D rotations, no velocities or
    contacts); width d = d_model, G and sa_radius / sa_nsample are shared with Point2Pose's fields.
    """

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        d, dz, J = cfg.d_model, cfg.z_dim, cfg.J
        # feature encoder
        self.sa1 = mlp(6, 64, 128)                                        # per point of a ball: [xyz - centre; xyz]
        self.sa2 = mlp(128 + 3, 256, d)                                   # global SA over the G centres
        self.pose_enc = mlp(J * 9, 256, d)                                # X_(t-1) (J, 9) -> one token
        self.pos_t = nn.Parameter(torch.zeros(cfg.T + 1, d))              # positions: T clouds, then the pose
        self.temporal = AttnBlock(d, cfg.n_head)
        # CVAE: posterior, prior, mixture-of-experts generator
        self.target_enc = mlp(J * 9, 256, d)                              # X_t -> the posterior's input
        self.posterior = mlp(3 * d, 256, 2 * dz)                          # q(z | X_t, c): [mu; logvar]
        self.prior = mlp(2 * d, 256, 2 * dz)                              # p(z | c): [mu; logvar]
        self.gate = mlp(dz + 2 * d, 64, cfg.experts)
        widths = (dz + 2 * d, 256, 256, J * 9)
        self.W = nn.ParameterList(nn.Parameter(torch.empty(cfg.experts, a, b)) for a, b in zip(widths[:-1], widths[1:]))
        self.b = nn.ParameterList(nn.Parameter(torch.zeros(cfg.experts, b)) for b in widths[1:])
        for W in self.W:                                                  # nn.Linear's init, per expert
            nn.init.uniform_(W, -W.shape[1] ** -0.5, W.shape[1] ** -0.5)

    check_inputs = Point2Pose.check_inputs

    def encode(self, points, history):
        """The condition c (B, 2 d) from P (B, T, N, 3) and the previous pose X_(t-1) = history[:, -1]."""
        cfg = self.cfg
        B, T, N, _ = points.shape
        flat = points.reshape(B * T, N, 3)
        centres = gather_points(flat, _fps(flat, min(cfg.G, N)))                        # (BT, G, 3)
        ball = gather_points(flat, ball_query(centres, flat, cfg.sa_radius, cfg.sa_nsample))  # (BT, G, ns, 3)
        h = torch.cat([(ball - centres[:, :, None]) / cfg.sa_radius, ball], -1)          # (BT, G, ns, 6)
        h = torch.cat([F.relu(maxpool(self.sa1(h), 2)), centres], -1)  # (BT, G, 131); ReLU after the max, as Point2Pose
        f_p = maxpool(self.sa2(h), 1).view(B, T, -1)                                    # (B, T, d)
        f_x = self.pose_enc(history[:, -1].flatten(1))[:, None]                         # (B, 1, d)
        pos = torch.cat([self.pos_t[cfg.T - T:cfg.T], self.pos_t[cfg.T:]])              # (T + 1, d)
        tokens = self.temporal(torch.cat([f_p, f_x], 1) + pos)                          # (B, T + 1, d)
        return torch.cat([tokens[:, -2], tokens[:, -1]], -1)                            # c (B, 2 d)

    def generate(self, z, c):
        """Pose generator: X = MoE([z; c]), each layer y = sum_e g_e (x W_e + b_e), g = softmax(gate([z; c])).
        z (B, z_dim), c (B, 2 d) -> X_pred (B, J, 9)."""
        x = torch.cat([z, c], -1)
        g = F.softmax(self.gate(x), -1)                                                 # (B, E)
        for k, (W, b) in enumerate(zip(self.W, self.b)):
            x = torch.einsum("bi,eio,be->bo", x, W, g) + g @ b
            x = F.elu(x) if k < len(self.W) - 1 else x
        return x.view(-1, self.cfg.J, 9)

    def gaussian(self, net, x):
        """(mu, logvar) of a diagonal Gaussian head, logvar clamped to [-10, 4] for a finite KL."""
        mu, logvar = net(x).chunk(2, -1)
        return mu, logvar.clamp(-10, 4)

    def terms(self, points, history, target, generator=None, rows=None, check_finite=True):
        """(reconstruction, KL): MSE(X_pred, X_gt) summed over a pose's J x 9 values / J, averaged over the batch,
        with z = mu_q + sigma_q eps ~ q(z | X_t, c); and KL(q(z | X_t, c) || p(z | c)). rows, check_finite:
        as in Point2Pose.loss (eps is drawn for the whole batch, the model runs on `rows`)."""
        points, history, target = self.check_inputs(points, history, target, check_finite)
        rows = slice(None) if rows is None else rows
        B = target.shape[0]
        points, history, target = points[rows], history[rows], target[rows]
        c = self.encode(points, history)
        mu_q, logvar_q = self.gaussian(self.posterior, torch.cat([self.target_enc(target.flatten(1)), c], -1))
        mu_p, logvar_p = self.gaussian(self.prior, c)
        eps = torch.randn((B, self.cfg.z_dim), generator=generator, device=mu_q.device)[rows]
        x_pred = self.generate(mu_q + (0.5 * logvar_q).exp() * eps, c)
        rec = (x_pred - target).square().sum((-2, -1)).mean() / self.cfg.J
        return rec, gaussian_kl(mu_q, logvar_q, mu_p, logvar_p)

    def loss(self, points, history, target, generator=None, rows=None, check_finite=True):
        """L = reconstruction + beta KL (the negative ELBO with a weighted KL). Returns a scalar."""
        rec, kl = self.terms(points, history, target, generator, rows, check_finite)
        return rec + self.cfg.beta * kl

    forward = Point2Pose.forward

    @torch.no_grad()
    def sample(self, points, history, method=None, generator=None, steps=None):
        """X_pred (B, J, 9) = generate(z, c) with z ~ p(z | c), one draw per window: window b's noise depends on
        the generator and on b only. MOVIN has no sampler and no iterations: method must be None or "movin",
        steps None; inputs are checked and cast by `check_inputs`."""
        if method not in (None, "movin"):
            raise ValueError(f"MOVIN has no sampling method; method must be None or 'movin', got {method!r}")
        if steps is not None:
            raise ValueError(f"MOVIN samples in one pass; steps must be None, got {steps!r}")
        points, history, _ = self.check_inputs(points, history)
        c = self.encode(points, history)
        mu_p, logvar_p = self.gaussian(self.prior, c)
        eps = torch.stack([torch.randn(self.cfg.z_dim, generator=generator, device=c.device) for _ in range(len(c))])
        x = self.generate(mu_p + (0.5 * logvar_p).exp() * eps, c)
        if not torch.isfinite(x).all():
            raise ValueError(f"non-finite prediction: the input points reach {points.abs().max().item():.3g} m; "
                             "the model expects metres, clouds centred per frame of about 1 m")
        return x


def build_model(cfg):
    """The model cfg.model names: Point2Pose(cfg) or Movin(cfg)."""
    return Movin(cfg) if cfg.model == "movin" else Point2Pose(cfg)





# ----------------------------------------------------------------------------------------------------
# Streaming: one frame in, one pose out

def sample_cloud(points, N, generator=None):
    """A raw cloud (n, 3), n >= 1, as the model's N points: FPS to N (from index 0) when n > N, the cloud as it
    is when n = N (FPS would choose all of it), and when n < N all n points followed by N - n of them drawn
    with replacement from generator (data._subsample pads short frames the same way). -> (N, 3)."""
    n = points.shape[0]
    if n > N:
        return points[farthest_point_sample(points[None], N)[0]]
    if n < N:
        extra = torch.randint(0, n, (N - n,), generator=generator, device=generator.device if generator else points.device)
        return torch.cat([points, points[extra.to(points.device)]])
    return points


class Point2PoseTracker:
    """Streaming inference (sample.py --history ar, --bench): one world-frame cloud per frame in, the frame's
    pose out, the model's own predictions as the pose history.

    step(points) with points (n, 3), any n >= 1: sample_cloud to N points, centre it on its centroid, find its
    patch and ball neighbourhoods (PointEncoder.group) once, and keep them for the last T frames. Only
    the window's parts run per frame: the per-frame tokens (PointEncoder.frame_tokens) of the T clouds,
    temporal and spatial attention, the history encoder and the sampler. With heading_frame the tokens of
    a frame change with every window (its clouds are turned by the heading of the window's last history
    pose, and the MLPs read local coordinates, which turn with it), so they are recomputed on the turned
    clouds; the neighbourhoods are distances only and do not change. Without the heading frame the tokens
    themselves are kept. Either way the poses are those of model.sample on the stacked windows with the
    same generator (Point2Pose.sample groups before the turn as well).

    batch = B streams advance together: step(points) then takes a list of B clouds (or a (B, n, 3) tensor)
    and returns (B, J, 9) poses and (B, 3) centres; streams (indices) advances only those. A 2-D points
    is one cloud and gives (J, 9), (3,). The first T-1 frames after reset fill the window: their poses
    are the initial history's (reset(pose), or N(0, I) drawn from generator as sample.py --init noise).
    frames: the window T1 <= T; n_points: the N clouds are sampled to (default: the model's N). The denoisers'
    weights are copied at construction (`Point2Pose.sampler_plan`): a model changed later needs a new tracker.
    timed=True adds each stage's seconds (`bench_clock`) to .timings ("fps", "encoder", "denoiser")."""

    def __init__(self, model, method=None, steps=None, generator=None, batch=1, frames=None, n_points=None, timed=False):
        cfg = model.cfg
        self.model, self.generator, self.B = model, generator, batch
        self.plain = not isinstance(model, Point2Pose)                    # MOVIN: model.sample on each window
        self.method = method or ("movin" if self.plain else cfg.generative)
        self.steps = cfg.I if steps is None else steps
        self.T, self.N = frames or cfg.T, n_points or cfg.N
        if self.method not in (("movin",) if self.plain else ("dm", "cfm")):
            raise ValueError(f"method must be 'dm' or 'cfm' (a MOVIN model: None), got {self.method!r}")
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or not 1 <= self.steps <= cfg.I:
            raise ValueError(f"steps must be an integer in [1, I={cfg.I}], got {self.steps!r}")
        if not 2 <= self.T <= cfg.T:
            raise ValueError(f"frames must be in [2, T={cfg.T}], got {self.T}")
        if self.N < max(cfg.G, cfg.M):
            raise ValueError(f"n_points={self.N} is below the patches' max(G, M) = {max(cfg.G, cfg.M)}")
        if not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch must be an integer >= 1, got {batch!r}")
        # the tokens can be kept only where nothing turns the clouds per window (to_heading_frame)
        self.keep_tokens = not cfg.heading_frame or cfg.no_pose_point
        self.plan = None if self.plain else model.sampler_plan(self.method, self.steps)   # the weights as they are now
        self.timed, self.timings = timed, {"fps": 0.0, "encoder": 0.0, "denoiser": 0.0}
        self.reset()                                                      # draws nothing yet

    def reset(self, pose=None):
        """Start every stream again: pose None (N(0, I) from the generator, stream by stream), (J, 9) repeated,
        (T-1, J, 9), or (B, T-1, J, 9) one initial history per stream."""
        m, B, T, J = self.model, self.B, self.T, self.model.cfg.J
        self.history = None                                               # pose None: drawn at the next step
        self.seen = torch.zeros(B, dtype=torch.long)                      # frames since reset, per stream
        self.clouds = self.groups = self.tokens = None                    # (B, T, ...) once a frame arrives
        if pose is not None:
            pose = torch.as_tensor(pose)
            if pose.dim() == 2:
                pose = pose[None].expand(T - 1, -1, -1)
            if pose.dim() == 3:
                pose = pose[None].expand(B, -1, -1, -1)
            if tuple(pose.shape) != (B, T - 1, J, 9) or not pose.is_floating_point() or not torch.isfinite(pose).all():
                raise ValueError(f"pose must be finite (J, 9), (T-1, J, 9) or (B, T-1, J, 9) = {(B, T - 1, J, 9)}, "
                                 f"got {tuple(pose.shape)} {pose.dtype}")
            p = next(m.parameters())
            self.history = pose.to(p.device, p.dtype).clone()             # (B, T-1, J, 9)

    def _stage(self, name, t0):
        if self.timed:
            dev = next(self.model.parameters()).device
            _sync(dev)
            t = bench_clock(dev)()
            self.timings[name] += t - t0
            return t
        return t0

    def _prepare(self, clouds):
        """Raw clouds (list of (n, 3)) -> centred (b, N, 3) and their centres (b, 3)."""
        p = next(self.model.parameters())
        dev, dtype = p.device, p.dtype
        out = []
        for c in clouds:
            if not torch.is_tensor(c) or not c.is_floating_point() or c.dim() != 2 or c.shape[1] != 3 or len(c) < 1:
                raise ValueError(f"each cloud must be a floating-point (n, 3) tensor with n >= 1, got "
                                 f"{tuple(getattr(c, 'shape', ()))} {getattr(c, 'dtype', type(c).__name__)}")
            if not torch.isfinite(c).all():
                raise ValueError("points contains NaN or inf values")
            out.append(sample_cloud(c.to(dev, dtype), self.N, self.generator))
        P = torch.stack(out)                                              # (b, N, 3)
        centre = P.mean(1)                                                # (b, 3)
        return P - centre[:, None], centre

    def _push(self, buf, new, s):
        """buf (B, T', ...) with the new frames (b, ...) of streams s appended and the oldest dropped; s None: all
        streams (no index ops). buf None: zeros (B, T, ...) first."""
        if buf is None:
            buf = new.new_zeros(self.B, self.T, *new.shape[1:])
        if s is None:
            return torch.cat([buf[:, 1:], new[:, None]], 1)
        buf[s] = torch.cat([buf[s, 1:], new[:, None]], 1)
        return buf

    @torch.no_grad()
    def step(self, points, streams=None):
        """One frame: points (n, 3) -> (pose (J, 9), centre (3,)); or B clouds (a list or (B, n, 3)), or as many
        as `streams` lists, -> ((b, J, 9), (b, 3)). The pose is in the world frame's orientation, root-relative;
        the centre is the shift that took the cloud to the model's frame."""
        m, T = self.model, self.T
        single = torch.is_tensor(points) and points.dim() == 2
        clouds = [points] if single else list(points)
        s = None if streams is None else torch.as_tensor(streams, dtype=torch.long).flatten()
        idx = torch.arange(self.B) if s is None else s
        if len(clouds) != len(idx) or (s is not None and len(s) and (s.min() < 0 or s.max() >= self.B or len(s.unique()) != len(s))):
            raise ValueError(f"got {len(clouds)} clouds for streams {idx.tolist()} of a tracker of batch {self.B}")
        if self.history is None:                                          # N(0, I), stream by stream
            dev = next(m.parameters()).device
            self.history = Point2Pose._window_noise(m, self.B, T - 1, self.generator, dev).transpose(0, 1).contiguous()
        t0 = bench_clock(next(m.parameters()).device)()
        P, centre = self._prepare(clouds)                                 # (b, N, 3), (b, 3)
        t0 = self._stage("fps", t0)
        self.clouds = self._push(self.clouds, P, s)
        if not self.plain:
            groups = m.point_encoder.group(P)                             # per frame, once
            self.groups = {k: self._push(None if self.groups is None else self.groups[k], v, s) for k, v in groups.items()}
        if self.keep_tokens and not self.plain:
            self.tokens = self._push(self.tokens, m.point_encoder.frame_tokens(P, groups), s)
        self.seen[idx] += 1
        warm = self.seen[idx] < T                                         # still filling the window
        if not warm.any():
            out = self._predict(s, t0)
        else:
            out = self.history.new_empty(len(idx), m.cfg.J, 9)
            out[warm] = self.history[idx[warm], self.seen[idx[warm]] - 1]
            r = idx[~warm]
            if len(r):
                out[~warm] = self._predict(r, t0)
        return (out[0], centre[0]) if single else (out, centre)

    def _predict(self, r, t0):
        """The next pose of the ready streams r (b,) (None: all), pushed into their histories. -> (b, J, 9)."""
        m = self.model
        rows = (lambda v: v) if r is None else (lambda v: v[r])
        clouds, history = rows(self.clouds), rows(self.history)           # (b, T, N, 3), (b, T-1, J, 9)
        if self.plain:
            x = m.sample(clouds, history, generator=self.generator)
            self._stage("denoiser", t0)
            self.history = self._push(self.history, x, r)
            return x
        points, hist, Rz = m.to_heading_frame(clouds, history)
        if self.keep_tokens:
            f_px = m.encode(None, hist, tokens=rows(self.tokens))
        else:
            f_px = m.encode(points, hist, {k: rows(v) for k, v in self.groups.items()})
        anchor = m.anchor(hist)
        t0 = self._stage("encoder", t0)
        x = m._finish(m._sample(f_px, anchor, self.generator, self.plan), Rz, clouds)
        self._stage("denoiser", t0)
        self.history = self._push(self.history, x, r)
        return x

# ----------------------------------------------------------------------------------------------------
# Checkpoints: a plain dict of tensors and containers, written atomically, read with weights_only=True

FORMAT = "point2pose-v1"  # the checkpoint's "format" entry; files without it are refused
RUN_FILES = ("last.pt", "best.pt", "log.jsonl")  # what train.py writes in --out


def _field_default(f):
    """A dataclass field's default value (its factory's result for a mutable one)."""
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def config_to_dict(cfg):
    """dataclasses.asdict with tuples as lists: plain data for the checkpoint and the json."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}


def config_from_dict(d):
    """Rebuild a Point2PoseConfig from a checkpoint's dict; ValueError names the first bad field. A checkpoint
    written before MOVIN existed is a Point2Pose one: `model` and MOVIN's own fields may be absent (they change
    nothing in a Point2Pose model), and so may history_self_p, history_rollout_k and joint_cloud, whose defaults (off) are how
    such a file trained."""
    fields = {f.name: f for f in dataclasses.fields(Point2PoseConfig)}
    d = {"history_self_p": 0.0, "history_rollout_k": 0, "joint_cloud": False, **d}
    if d.get("model", "point2pose") == "point2pose":
        d = {"model": "point2pose", **{k: _field_default(fields[k]) for k in ("z_dim", "beta", "experts")}, **d}
    for k in d:
        if k not in fields:
            raise ValueError(f"checkpoint from another config: unknown field {k!r}")
    for k in fields:
        if k not in d:
            raise ValueError(f"checkpoint from another config: field {k!r} is missing")
    kw = {}
    for k, v in d.items():
        default = _field_default(fields[k])
        kw[k] = tuple(v) if isinstance(default, tuple) and isinstance(v, (list, tuple)) else v
    return Point2PoseConfig(**kw)


class CheckpointError(Exception):
    """A checkpoint that cannot be used or written; str(e) is one line for the user."""


def save_checkpoint(path, ckpt):
    """torch.save to path.tmp, then os.replace: a crash never leaves a torn checkpoint. A failed write (a full
    disk) removes the temporary file, keeps the previous checkpoint and raises CheckpointError."""
    tmp = path + ".tmp"
    try:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        torch.save(ckpt, tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as e:  # torch's zip writer reports a full disk as a RuntimeError
        if os.path.exists(tmp):
            os.remove(tmp)
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise CheckpointError(f"could not write {path} ({first}); the previous checkpoints are kept") from None


def load_checkpoint(path, device="cpu"):
    """Read a Point2Pose checkpoint and rebuild its model from its own config.

    Returns (model, cfg, ckpt). Raises CheckpointError with one line for a missing, truncated,
    foreign or mismatched file. torch.load(weights_only=True) only rebuilds tensors and plain
    containers, so a file crafted to run code when unpickled is refused before anything runs.
    """
    if not os.path.isfile(path):
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{path}: refused to unpickle (not plain tensors and containers, nothing was run): {first}")
    except Exception as e:  # a truncated zip, a text file, an empty file...
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{path}: not a readable torch checkpoint (truncated or corrupt?): {first}")
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a Point2Pose checkpoint (no 'format': '{FORMAT}' entry)")
    missing = [k for k in ("config", "model", "step") if k not in ckpt]
    if missing or not isinstance(ckpt["config"], dict) or not isinstance(ckpt["model"], dict):
        raise CheckpointError(f"{path}: not a Point2Pose checkpoint (missing or malformed {missing or ['config/model']})")
    try:
        cfg = config_from_dict(ckpt["config"])
        model = build_model(cfg)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: {e}")
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        detail = lines[1] if len(lines) > 1 else lines[0]
        raise CheckpointError(f"{path}: weights do not match the checkpoint's config: {detail[:300]}")
    return model.to(device), cfg, ckpt


# ----------------------------------------------------------------------------------------------------
# The command lines' shared parts: config <-> flags, the flags every CLI has, small helpers


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose errors are one line, 'error: ...' and exit code 2 (--help shows the usage)."""

    def error(self, message):
        self.exit(2, f"error: {message}\n")


def _bool(s):
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {s!r}")


def _int_tuple(s):
    return tuple(int(v) for v in s.split(",") if v.strip() != "")


def number(allowed, integer=True):
    """argparse type= that parses an int (or a float) and refuses values outside `allowed` (a point2pose.Range),
    so a bad value is one error line before any data loads or any file is written."""
    def parse(s):
        try:
            x = int(s) if integer else float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if integer else 'a number'}, got {s!r}")
        if x not in allowed:
            raise argparse.ArgumentTypeError(f"must be {'an integer' if integer else 'a finite number'} {allowed}, got {s}")
        return x
    parse.__name__ = "int" if integer else "float"
    return parse


def add_config_flags(parser):
    """One flag per field of Point2PoseConfig, generated from the dataclass (no hand-kept list)."""
    group = parser.add_argument_group("model and optimisation (Point2PoseConfig fields)")
    for f in dataclasses.fields(Point2PoseConfig):
        default = _field_default(f)
        text = f.metadata.get("help", f.name.replace("_", " "))
        kw = dict(dest=f.name, default=argparse.SUPPRESS, help=f"{text} (default: {default})")
        if isinstance(default, bool):  # --no-global sets True, --no-global=false sets False
            kw.update(nargs="?", const=True, type=_bool, metavar="BOOL")
        elif isinstance(default, tuple):
            kw.update(type=_int_tuple, metavar="I,J,...")
            kw["help"] += "; write --parents=-1,0,... since the list starts with '-'"
        elif f.name in FIELD_RANGES:
            kw["type"] = number(FIELD_RANGES[f.name], integer=isinstance(default, int))
        elif default is None:
            kw["type"] = float if "float" in str(f.type) else int if "int" in str(f.type) else str
        else:
            kw["type"] = type(default)
        if f.name in FIELD_CHOICES:
            kw["choices"] = FIELD_CHOICES[f.name]
        group.add_argument("--" + f.name.replace("_", "-"), **kw)


def add_machine_flags(p):
    """--device and --threads, the same in every command line."""
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="default: auto (cuda if available)")
    p.add_argument("--threads", type=number(NONNEGATIVE), default=0,
                   help="torch CPU threads (default 0: torch's default; 1 helps on a shared CPU)")


def add_data_flags(p, training):
    """--dataset, --data-size and --data-root; for training also --views and --gpc (sample.py reads those from
    the checkpoint and overrides --gpc with its own BOOL flag)."""
    if training:
        p.add_argument("--dataset", default=None, help="toy or npz:TRAIN.npz,VAL.npz (data.NPZ_LAYOUT; default: toy)")
    else:
        p.add_argument("--dataset", default=None, help="toy or npz:[TRAIN.npz,]TEST.npz (default: the checkpoint's)")
    p.add_argument("--data-size", default=None, choices=("tiny", "default", "full"),
                   help="toy data size (default: " + ("default)" if training else "the checkpoint's)"))
    p.add_argument("--data-root", default="data_cache", help="cache folder of the toy data (default: data_cache)")
    if training:
        p.add_argument("--views", type=number(Range(1, 4)), default=None,
                       help="toy sensors fused per frame, 1 to 4 (default: 1, as in the paper)")
        p.add_argument("--gpc", action="store_true", default=None,
                       help="filter every cloud with GPC (sec:supp_gpc, data.gpc) before FPS, as the paper does for the "
                            "noisy LiDARHuman26M; recorded in the checkpoint, so sample.py applies it too")


def config_parser():
    """The flags that decide what a run trains: --preset, the data flags and one flag per Point2PoseConfig field.
    train.py's parser extends it; sample.py --table resolves each row's config and run directory with it."""
    p = ArgumentParser(add_help=False)
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS),
                   help="cpu (default): the paper plus the additions listed in point2pose.PRESETS, sized for a "
                        "15-minute CPU run; paper: Point2PoseConfig() as the paper writes it. Flags override it")
    add_data_flags(p, training=True)
    add_config_flags(p)
    return p


def explicit_fields(args):
    """The Point2PoseConfig fields given as flags (unset flags are absent from the parsed args)."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(Point2PoseConfig) if hasattr(args, f.name)}


def resolve_config(args):
    """The config a new run of these flags trains: the preset (MOVIN_PRESETS with --model movin), then the
    flags given. ValueError for fields that do not fit together."""
    explicit = explicit_fields(args)
    presets = MOVIN_PRESETS if explicit.get("model") == "movin" else PRESETS
    return Point2PoseConfig(**{**presets[args.preset], **explicit})


def model_name(cfg):
    """The name of cfg's model in logs: Point2Pose_cfm, Point2Pose_dm or MOVIN."""
    return "MOVIN" if cfg.model == "movin" else f"Point2Pose_{cfg.generative}"


def resolve_device(name):
    """--device: auto is cuda where torch sees a GPU, else cpu."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda but torch.cuda.is_available() is False")
    return name


def fmt_time(s):
    """Seconds as 4m05s, or 1h02m past an hour (progress lines and ETAs)."""
    s = int(max(s, 0))
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"



def probe_dir(d):
    """Create directory d if needed, write and remove a probe file; raises OSError where d is not writable."""
    os.makedirs(d, exist_ok=True)
    probe = os.path.join(d, f".probe.{os.getpid()}")
    with open(probe, "w") as f:
        f.write("probe\n")
    os.remove(probe)


# ----------------------------------------------------------------------------------------------------
# Timing: the one clock of train.py --bench, sample.py --bench and sample.py --bench-ops

def _sync(device):
    """Wait for a CUDA device's queued kernels (they run asynchronously), so that a clock reads finished work."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def bench_clock(device):
    """The clock of the benches: on CUDA the wall clock (time.perf_counter); on the CPU the process's CPU time
    (time.process_time), which on a shared machine leaves out the other programs' turns that the wall clock
    counts. It sums over threads, so it equals the wall time of an unshared machine with one thread (--threads 1)."""
    return time.perf_counter if torch.device(device).type == "cuda" else time.process_time


def time_call(fn, device="cpu", min_time=0.5, min_runs=3, warmup=1):
    """Seconds of each call of fn() on `bench_clock(device)`, a list: `warmup` untimed calls, then at least
    min_runs calls and min_time seconds of that clock in all, each call synced (`_sync`). The median is the
    figure to report; the minimum, a peak."""
    clock = bench_clock(device)
    for _ in range(warmup):
        fn()
    _sync(device)
    times, end = [], clock() + min_time
    while len(times) < min_runs or clock() < end:
        t0 = clock()
        fn()
        _sync(device)
        times.append(clock() - t0)
    return times


def median(xs):
    """The median of a list of numbers (the upper one of the middle two for an even count)."""
    return sorted(xs)[len(xs) // 2]


