"""Point2Pose (WACV 2026, arXiv 2512.10321): a generative model of 3D human pose from point clouds and pose history.

Read beside the paper; every paper object is cited by its LaTeX label. The file follows the paper's order, then "Not
in the paper": the heading frame, the baseline MOVIN, checkpoints and the streaming tracker. Dimension letters, as
the paper uses them: B batch, T frames, N points per frame, G patches, M points per patch, J joints, I sampling
iterations, C channels. A pose X (J, 9) is [root-relative joint coordinates J (J, 3); 6D joint rotations R (J, 6)].
Time conventions (fixed once, as the paper writes them):
  DM     i = I is pure noise, i = 0 is the pose (abar_0 := 1, so the last DDIM step returns x0_pred);
  OT-CFM i = 0 is noise, i = I is the pose (t = i / I).
"""
import dataclasses
import io
import math
import numbers
import os
import pickle
import zipfile
from dataclasses import dataclass, field, fields

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# SMPL's kinematic tree: index 0 is the pelvis (root); LIPD and LiDARHuman26M use it.
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)


def _f(default, help, lo=None, hi=None, open_lo=False, choices=None):
    """A config field: its help text (paper symbol and meaning) and its allowed values, which __post_init__ checks
    and train.py's flags parse with. lo, hi: inclusive bounds (lo exclusive with open_lo); choices: the strings."""
    return field(default=default, metadata={"help": help, "lo": lo, "hi": hi, "open_lo": open_lo, "choices": choices})


@dataclass
class Point2PoseConfig:
    # inputs (subsec:method_preliminaries, subsec:exp_imple)
    T: int = _f(4, "T: frames per window: T point clouds, T-1 history poses", lo=2)
    N: int = _f(256, "N: points per frame after FPS", lo=1)
    J: int = _f(24, "J: joints", lo=1)
    parents: tuple = _f(SMPL_PARENTS, "skeleton for the ST-GCN graph (a file's own for other skeletons)")
    # spatio-temporal point cloud encoder (subsec:method_pc_enc)
    G: int = _f(32, "G: patch centres by FPS (Point-BERT)", lo=1)
    M: int = _f(16, "M: points per patch: the centre and its M-1 nearest neighbours", lo=1)
    k1: int = _f(64, "k_1: F_local width (mini-PointNet)", lo=1)
    k2: int = _f(64, "k_2: F_global width (PointNet++ SSG)", lo=1)
    sa_radius: float = _f(0.2, "PointNet++ ball-query radius (metres)", lo=0, open_lo=True)
    sa_nsample: int = _f(16, "PointNet++ points per ball", lo=1)
    d_model: int = _f(128, "width of the temporal / spatial MHSA", lo=1)
    n_head: int = _f(4, "heads in every attention", lo=1)
    k_p: int = _f(128, "k_p: F_p^st width", lo=1)
    # joint-wise pose-point feature encoder (subsec:method_imu_enc)
    gcn_width: int = _f(64, "ST-GCN channels", lo=1)
    gcn_blocks: int = _f(2, "ST-GCN blocks", lo=1)
    k_x: int = _f(64, "k_x: F_x width", lo=1)
    # factorized generative pose regressor (subsec:method_imu_reg)
    d_denoiser: int = _f(128, "width of the cross-attention denoisers", lo=1)
    denoiser_blocks: int = _f(1, "cross-attention blocks per denoiser (the paper writes one Attn)", lo=1)
    generative: str = _f("cfm", "'dm' (Point2Pose_DM) or 'cfm' (Point2Pose_OT-CFM)", choices=("dm", "cfm"))
    I: int = _f(20, "I: sampling iterations", lo=1)
    schedule: str = _f("cosine", "DM noise schedule: 'cosine' (abar_I ~ 0) or 'linear' (1e-4..0.02)",
                       choices=("cosine", "linear"))
    eta: float = _f(1.0, "eta: DDIM eta; 1.0 is sigma_t as eq:dm_inference_perturb_coord writes it", lo=0, hi=1)
    sigma: float = _f(0.01, "sigma: OT-CFM fixed noise sigma (Noise perturbation mechanism)", lo=0)
    rotation_residual: bool = _f(True, "eq:rotation_attn's R_noisy + f (the CPU preset turns it off)")
    train_i_closed: bool = _f(True, "training i uniform on [0, I] as written; False: the levels sampling visits")
    # not in the paper: the heading frame (to_heading_frame)
    heading_frame: bool = _f(False, "not in the paper: clouds and poses turned into the last pose's heading")
    heading_jitter: float = _f(0.0, "not in the paper: training std (rad) of a random turn of that frame", lo=0)
    # not in the paper: the training recipe's history augmentation (train.py applies it)
    history_noise_p: float = _f(0.0, "not in the paper: training histories replaced by N(0, I) (--init noise)", lo=0, hi=1)
    history_jitter: float = _f(0.0, "not in the paper: max std of a per-window offset on training histories", lo=0)
    history_turn_p: float = _f(0.0, "not in the paper: training histories (not cloud or target) turned about z", lo=0, hi=1)
    history_self_p: float = _f(0.0, "not in the paper: training histories offset by the model's own error", lo=0, hi=1)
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
    model: str = _f("point2pose", "'point2pose' or 'movin'; build_model reads it", choices=("point2pose", "movin"))
    z_dim: int = _f(32, "MOVIN: size of the CVAE latent z", lo=1)
    beta: float = _f(0.01, "MOVIN: weight of KL(q(z | X_t, c) || p(z | c)) in the loss", lo=0)
    experts: int = _f(4, "MOVIN: experts of the mixture-of-experts pose generator", lo=1)
    # optimisation (subsec:exp_imple, sec:supp_exp_detail)
    lr: float = _f(1e-4, "AdamW rate, halved after 2/3 of the epochs (sec:supp_exp_detail)", lo=0, open_lo=True)
    weight_decay: float = _f(1e-4, "AdamW weight decay", lo=0)
    batch_size: int = _f(32, "training windows per step (sec:supp_exp_detail)", lo=1)
    epochs: int = _f(30, "'30 epochs, halving the learning rate after 20 epochs'", lo=1)

    def __post_init__(self):
        """One ValueError naming the first bad field (its metadata's range or choices), then how fields fit together."""
        error = next(filter(None, (field_error(f, getattr(self, f.name)) for f in fields(self))), None)
        if error:
            raise ValueError(error)
        self.parents = tuple(int(p) for p in self.parents)
        if len(self.parents) != self.J:
            raise ValueError(f"parents has {len(self.parents)} entries but J={self.J}")
        if self.parents[0] != -1 or any(not 0 <= self.parents[j] < j for j in range(1, self.J)):
            raise ValueError(f"parents must be -1 for joint 0 and parents[j] < j (a tree rooted at 0), got {list(self.parents)}")
        if self.G > self.N or self.M > self.N:
            raise ValueError(f"G={self.G} patch centres of M={self.M} points need N >= {max(self.G, self.M)} points, got N={self.N}")
        if self.no_global and self.no_local:
            raise ValueError("no_global and no_local together leave no point cloud feature")
        for name in ("d_model", "d_denoiser"):
            if getattr(self, name) % self.n_head:
                raise ValueError(f"{name}={getattr(self, name)} is not divisible by n_head={self.n_head}")


def value_range(f):
    """A field's allowed numbers in words, e.g. '>= 1' or 'in [0, 1]' (None for a field without a range)."""
    m = f.metadata
    if m.get("lo") is None:
        return None
    if m["hi"] is None:
        return f"{'>' if m['open_lo'] else '>='} {m['lo']:g}"
    return f"in {'(' if m['open_lo'] else '['}{m['lo']:g}, {m['hi']:g}]"


def field_error(f, x):
    """One line if x is not an allowed value of config field f (its metadata's range or choices), else None."""
    m = f.metadata
    if isinstance(f.default, bool) and not isinstance(x, bool):
        return f"{f.name} must be True or False, got {x!r}"
    if m.get("choices") and x not in m["choices"]:
        return f"{f.name} must be one of {', '.join(map(repr, m['choices']))}, got {x!r}"
    if m.get("lo") is None:
        return None
    integer = isinstance(f.default, int)
    ok = isinstance(x, numbers.Integral if integer else numbers.Real) and not isinstance(x, bool) and math.isfinite(x)
    ok = ok and (x > m["lo"] or (x == m["lo"] and not m["open_lo"])) and (m["hi"] is None or x <= m["hi"])
    return None if ok else f"{f.name} must be {'an integer' if integer else 'a finite number'} {value_range(f)}, got {x!r}"


# ----------------------------------------------------------------------------------------------------
# Geometry: FPS, kNN, ball query, patches, 6D rotations

def _check_cloud(points, name="points"):
    if not torch.is_tensor(points) or points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"{name} must be a (B, N, 3) tensor, got {tuple(getattr(points, 'shape', ()))}")
    if not torch.isfinite(points).all():
        raise ValueError(f"{name} contains NaN or inf values")


def farthest_point_sample(points, n):
    """Farthest point sampling (FPS, Eldar et al. 1997), as Point-BERT uses it in subsec:method_pc_enc.
    points (B, N, 3), n <= N -> LongTensor (B, n): index 0, then each time the point farthest from those chosen."""
    _check_cloud(points)
    B, N, _ = points.shape
    if n > N:
        raise ValueError(f"farthest_point_sample: asked for n={n} points from a cloud of N={N}")
    # on the CPU the loop runs in numpy, whose small ops cost a fraction of torch's (the loop is n of them)
    p = points.detach().permute(2, 0, 1).contiguous()                     # (3, B, N): cheap sums over xyz
    xp, p = (np, p.numpy()) if p.device.type == "cpu" else (torch, p)
    rows = np.arange(B) if xp is np else torch.arange(B, device=p.device)
    dist, idx = p[0] * 0 + float("inf"), [rows * 0]                       # (B, N); index 0 first
    for _ in range(1, n):
        dist = xp.minimum(dist, ((p - p[:, rows, idx[-1]][:, :, None]) ** 2).sum(0))   # (B, N) to the nearest centre
        idx.append(dist.argmax(-1))                                       # first maximal index on ties
    return torch.as_tensor(xp.stack(idx, 1), device=points.device)


def square_distance(a, b):
    """Pairwise squared distances, exact (no |a|^2 + |b|^2 - 2ab cancellation), summed coordinate by coordinate
    (no (B, G, N, 3) difference): a (B, G, 3), b (B, N, 3) -> (B, G, N)."""
    return sum((a[:, :, None, c] - b[:, None, :, c]) ** 2 for c in range(a.shape[-1]))


def knn(query, points, k):
    """k nearest neighbours (Point-BERT patches, subsec:method_pc_enc).
    query (B, G, 3), points (B, N, 3), k <= N -> LongTensor (B, G, k), nearest first (ties in unspecified order)."""
    _check_cloud(query, "query")
    _check_cloud(points)
    if k > points.shape[1]:
        raise ValueError(f"knn: k={k} is larger than the cloud (N={points.shape[1]})")
    return square_distance(query, points).topk(k, dim=-1, largest=False, sorted=True)[1]


def ball_query(centres, points, radius, nsample):
    """PointNet++ ball query (Qi et al. 2017b): the first `nsample` points (in index order) within `radius`
    of each centre (B, G, 3), itself a point of points (B, N, 3), padded with the first found -> (B, G, nsample)."""
    N = points.shape[1]
    inside = square_distance(centres, points) <= radius * radius           # (B, G, N)
    first = torch.where(inside, torch.arange(N, device=points.device), N)  # index if inside, else N
    idx = first.topk(min(nsample, N), dim=-1, largest=False, sorted=True)[0]  # (B, G, min(nsample, N))
    if idx.shape[-1] < nsample:
        idx = torch.cat([idx, idx.new_full((*idx.shape[:2], nsample - idx.shape[-1]), N)], -1)
    return torch.where(idx == N, idx[..., :1], idx)


def gather_points(points, idx):
    """points (B, N, C), idx (B, ...) -> (B, ..., C)."""
    C = points.shape[-1]
    return torch.gather(points, 1, idx.reshape(len(points), -1, 1).expand(-1, -1, C)).view(*idx.shape, C)


def group_patches(points, G, M):
    """Point-BERT patches (subsec:method_pc_enc): G centres by FPS and, for each, the centre and its M-1
    nearest neighbours, minus the centre: (B, N, 3) -> patches (B, G, M, 3), centres (B, G, 3), indices (B, G)."""
    centre_idx = farthest_point_sample(points, G)                          # (B, G)
    centres = gather_points(points, centre_idx)                            # (B, G, 3)
    return gather_points(points, knn(centres, points, M)) - centres[:, :, None, :], centres, centre_idx


def rotation_6d_to_matrix(x):
    """6D -> rotation matrix (Zhou et al. 2019, used in subsec:method_preliminaries): the 6D vector holds
    the first two columns of R, made orthonormal (Gram-Schmidt), the third their cross: (..., 6) -> (..., 3, 3)."""
    a2, b1 = x[..., 3:], F.normalize(x[..., :3], dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    return torch.stack([b1, b2, torch.cross(b1, b2, dim=-1)], dim=-1)


def matrix_to_rotation_6d(R):
    """Rotation matrix -> 6D: its first two columns, [R[:, 0]; R[:, 1]]. (..., 3, 3) -> (..., 6)."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


# ----------------------------------------------------------------------------------------------------
# Building blocks

def mlp(*widths, last_act=False):
    """Linear layers with ReLU between them (and after the last one if last_act)."""
    layers = []
    for k, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        layers += [nn.Linear(a, b)] + ([nn.ReLU(inplace=True)] if k < len(widths) - 2 or last_act else [])
    return nn.Sequential(*layers)


def maxpool(x, dim):
    """Max over one dim (PointNet's symmetric function): max(dim)'s gradient goes to one index (amax's spreads over
    ties, slower); without a gradient amax gives the same values faster."""
    return x.max(dim)[0] if x.requires_grad else x.amax(dim)


class AttnBlock(nn.Module):
    """eq:attention as a pre-norm transformer block: Attn(f^Q(x), f^K(c), f^K(c)) + x, then an MLP + x.
    The paper's f^K gives keys and values (eq:spatio_temporal_attn, eq:coordinate_attn): V = K; c: LN(x) or context."""

    def __init__(self, d, n_head, d_ctx=None):
        super().__init__()
        self.n_head = n_head
        self.ln_q, self.ln_c, self.ln_2 = nn.LayerNorm(d), nn.LayerNorm(d_ctx or d), nn.LayerNorm(d)
        self.f_q, self.f_k, self.proj = nn.Linear(d, d), nn.Linear(d_ctx or d, d), nn.Linear(d, d)
        self.mlp = mlp(d, 2 * d, d)

    def keys(self, c):
        """K = V = f^K(LN(c)) in heads: c (..., S, d_ctx) -> (..., heads, S, d/heads)."""
        return self.f_k(self.ln_c(c)).unflatten(-1, (self.n_head, -1)).transpose(-3, -2)

    def forward(self, x, k=None):                                         # x (B, L, d)
        """k: `keys` of the context (MHCA), computed once for all the queries that share it; None: MHSA."""
        B, L, d = x.shape
        h = self.ln_q(x)
        q = self.f_q(h).view(B, L, self.n_head, -1).transpose(1, 2)        # (B, heads, L, d/heads)
        k = self.keys(h) if k is None else k                               # (B, heads, S, d/heads)
        a = F.scaled_dot_product_attention(q, k, k)                        # K = V: Softmax(QK^T / sqrt(d_k)) V
        x = x + self.proj(a.transpose(1, 2).reshape(B, L, d))
        return x + self.mlp(self.ln_2(x))


# ----------------------------------------------------------------------------------------------------
# Spatio-temporal point cloud encoder (subsec:method_pc_enc)

class PointEncoder(nn.Module):
    """P (B, T, N, 3) -> F_p^st (B, k_p).
    eq:pc_feature: [F_local (mini-PointNet per Point-BERT patch); F_global (PointNet++ SSG)]; eq:spatio_temporal_attn:
    temporal MHSA over T per patch, then spatial over G per frame, with learned per-frame positions (the last last, so
    T1 < T runs) and an MLP of the centre. The paper leaves pooling the T x G tokens into F_p^st open: we max-pool."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.local1 = mlp(3, 32, 64, last_act=True)                       # mini-PointNet, per point
        self.local2 = mlp(128, 64)                                        # per point, [h; max over the patch]
        self.local3 = nn.Linear(64, cfg.k1)                               # after the max: per patch
        self.sa1, self.sa2 = mlp(6, 32, 64), mlp(64 + 3, 128, cfg.k2)     # SA of [xyz - centre; xyz]; global SA
        self.proj = nn.Linear((0 if cfg.no_local else cfg.k1) + (0 if cfg.no_global else cfg.k2), cfg.d_model)   # k3
        self.pos_t, self.pos_s = nn.Parameter(torch.zeros(cfg.T, cfg.d_model)), mlp(3, cfg.d_model, cfg.d_model)
        self.temporal, self.spatial = AttnBlock(cfg.d_model, cfg.n_head), AttnBlock(cfg.d_model, cfg.n_head)
        self.head = nn.Sequential(nn.LayerNorm(cfg.d_model), nn.Linear(cfg.d_model, cfg.k_p))

    def features(self, points):
        """eq:pc_feature per frame: F_p = [F_local; Duplicate(F_global, G)] (B, G, k3), and the patch centres
        (B, G, 3). points (B, N, 3); coordinates are divided by sa_radius, so the MLPs see numbers near 1."""
        cfg, r, feats = self.cfg, self.cfg.sa_radius, []
        patches, centres, _ = group_patches(points, min(cfg.G, points.shape[1]), cfg.M)   # (B, G, M, 3), (B, G, 3)
        if not cfg.no_local:
            h = self.local1(patches / r)                                  # (B, G, M, 64)
            # local2([h; max_M h]) as W_h h + W_m m, never building the (B, G, M, 128) concatenation. ReLU is monotone,
            # so ReLU after the max gives the same numbers and gradients on M times fewer values (here and in SA1)
            W, b, c = self.local2[0].weight, self.local2[0].bias, h.shape[-1]
            h = F.linear(h, W[:, :c]) + F.linear(maxpool(h, 2), W[:, c:], b)[:, :, None]   # (B, G, M, 64)
            feats.append(self.local3(F.relu(maxpool(h, 2))))              # F_local (B, G, k1)
        if not cfg.no_global:
            ball = gather_points(points, ball_query(centres, points, r, cfg.sa_nsample))   # (B, G, nsample, 3)
            h = self.sa1(torch.cat([(ball - centres[:, :, None]) / r, ball], -1))          # (B, G, nsample, 64)
            f_global = maxpool(self.sa2(torch.cat([F.relu(maxpool(h, 2)), centres], -1)), 1)   # F_global (B, k2)
            feats.append(f_global[:, None].expand(-1, centres.shape[1], -1))   # Duplicate(F_global, G)
        return torch.cat(feats, -1), centres

    def forward(self, points):
        """eq:spatio_temporal_attn: F_p^t = f^t(F_p) over T per patch, F_p^st = f^s(F_p^t) over G per frame."""
        cfg, (B, T, N, _) = self.cfg, points.shape
        f_p, centres = self.features(points.reshape(B * T, N, 3))          # (BT, G, k3), (BT, G, 3)
        G = f_p.shape[1]
        x = (self.proj(f_p) + self.pos_s(centres)).view(B, T, G, -1) + self.pos_t[cfg.T - T:, None]   # (B, T, G, d)
        if cfg.no_temporal_attn:                                          # ablation (c)
            x = x.mean(1, keepdim=True)                                   # (B, 1, G, d)
        else:                                                             # attention over T, per patch: F_p^t
            x = self.temporal(x.transpose(1, 2).reshape(B * G, T, -1)).view(B, G, T, -1).transpose(1, 2)
        # ablation (d), or attention over G, per frame
        x = x.mean(2, keepdim=True) if cfg.no_spatial_attn else self.spatial(x.flatten(0, 1)).view(x.shape)
        return self.head(maxpool(x.flatten(1, 2), 1))                     # F_p^st (B, k_p)


# ----------------------------------------------------------------------------------------------------
# Joint-wise pose-point feature encoder (subsec:method_imu_enc)

def spatial_partition(parents):
    """ST-GCN's spatial partition strategy (Yan et al. 2018) on a kinematic tree: for each joint, subset 0
    is the joint itself, 1 its parent (centripetal), 2 its children (centrifugal), each as D^-1/2 A_k D^-1/2 (D: degree
    with self loops). -> (3, J, J), A[k, i, j] the weight of joint j in joint i's subset k."""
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
    """One ST-GCN unit, channels last: sum_k (A_k * M_k) X W_k (M: learned edge importance), kernel-3 temporal conv."""

    def __init__(self, A, c_in, c_out):
        super().__init__()
        self.register_buffer("A", A)
        self.importance = nn.Parameter(torch.ones_like(A))
        self.w, self.tcn = nn.Linear(c_in, 3 * c_out), nn.Linear(3 * c_out, c_out)
        self.res = nn.Identity() if c_in == c_out else nn.Linear(c_in, c_out)

    def forward(self, x):                                                 # x (B, T, J, C_in)
        h = F.relu(torch.einsum("kij,btjkc->btic", self.A * self.importance, self.w(x).unflatten(-1, (3, -1))))
        p = F.pad(h, (0, 0, 0, 0, 1, 1))                                  # zero frames at both ends
        return F.relu(self.tcn(torch.cat([p[:, :-2], p[:, 1:-1], p[:, 2:]], -1)) + self.res(x))   # temporal conv, k 3


class PoseHistoryEncoder(nn.Module):
    """eq:imu_feature: F_x = f^MLP(AvgPool(f^ST-GCN(X))). X (B, T-1, J, 9) -> F_x (B, J, k_x)."""

    def __init__(self, cfg):
        super().__init__()
        A, w = spatial_partition(cfg.parents), cfg.gcn_width
        self.blocks = nn.ModuleList(STGCNBlock(A, 9 if b == 0 else w, w) for b in range(cfg.gcn_blocks))
        self.mlp = mlp(w, w, cfg.k_x)

    def forward(self, history):
        for block in self.blocks:
            history = block(history)
        return self.mlp(history.mean(1))                                  # AvgPool over time


# ----------------------------------------------------------------------------------------------------
# Factorized generative pose regressor (subsec:method_imu_reg)

def embeddings(i, J):
    """eq:embedding, exactly as written: e_i = Duplicate([i; sin i; cos i], J), e_J = [j; sin j; cos j].
    i (B,) -> (B, J, 6) = [e_i; e_J]."""
    i, j = i.float(), torch.arange(J, dtype=torch.float32, device=i.device)
    e_i = torch.stack([i, i.sin(), i.cos()], -1)[:, None].expand(-1, J, -1)   # (B, J, 3)
    e_J = torch.stack([j, j.sin(), j.cos()], -1).expand(i.shape[0], -1, -1)   # (B, J, 3)
    return torch.cat([e_i, e_J], -1)


class Denoiser(nn.Module):
    """eq:coordinate_attn / eq:rotation_attn: f^W(Attn(Q, K, V)) with Q = f^Q([x_noisy; e_i; e_J]) and
    K = V = f^K(context), the context F_px for J and [J_pred; F_px] for R. The paper omits positional encodings from
    its notation (subsec:method_pc_enc); we add a learned per-joint vector to queries and keys, so joint j's query
    finds joint j's feature. eq:rotation_attn adds R_noisy to the output ("empirically induced"): `residual`, on as
    written, off in the cpu preset since at noisy levels R_noisy is mostly noise that the output must cancel."""

    def __init__(self, cfg, d_x, d_ctx, residual):
        super().__init__()
        d, self.residual = cfg.d_denoiser, residual
        self.f_q, self.f_k = mlp(d_x + 6, d, d), mlp(d_ctx, d, d)
        self.pos = nn.Parameter(torch.randn(cfg.J, d))
        self.blocks = nn.ModuleList(AttnBlock(d, cfg.n_head) for _ in range(cfg.denoiser_blocks))
        self.f_w = nn.Sequential(nn.LayerNorm(d), mlp(d, d, d_x))

    def keys(self, ctx):
        """K = V = f^K(context) + the per-joint positions, per block (eq:coordinate_attn_qkv, eq:rotation_attn_qkv):
        ctx (..., J, d_ctx) -> [(..., heads, J, d/heads)]; a function of the context, so a chain computes them once."""
        c = self.f_k(ctx) + self.pos
        return [block.keys(c) for block in self.blocks]

    def forward(self, x_noisy, k, e):                                   # (B, J, d_x), (B, J, d), (B, J, 6)
        """x_noisy, k = keys(context), e = [e_i; e_J] -> the prediction (B, J, d_x)."""
        h = self.f_q(torch.cat([x_noisy, e], -1)) + self.pos             # Q's input (B, J, d)
        for block, k_b in zip(self.blocks, k):
            h = block(h, k_b)
        return x_noisy + self.f_w(h) if self.residual else self.f_w(h)


# ----------------------------------------------------------------------------------------------------
# Generative processes: DM (eq:diffusion_perturb, eq:dm_inference_perturb_*) and OT-CFM

def ddpm_schedule(I, kind="cosine"):
    """abar_i for i = 0..I (eq:diffusion_perturb). The paper calls {beta_i} "decreasing", but with I = 20
    the usual linear 1e-4..0.02 schedule ("linear") leaves abar_I ~ 0.8, nowhere near noise; so the default is Nichol
    & Dhariwal's cosine schedule (betas clipped at 0.999), abar_I ~ 0. abar_0 = 1 (the pose). -> float64 (I+1,)."""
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
    eta = 1 is the sigma_t the paper writes; eta = 0 is deterministic DDIM. abar_* are floats or 0-d tensors."""
    abar_i, abar_prev = float(abar_i), float(abar_prev)
    eps_i = (x_i - math.sqrt(abar_i) * x0_pred) / math.sqrt(1 - abar_i)
    sigma = eta * math.sqrt(max(0.0, (1 - abar_prev) * (abar_prev - abar_i) / (abar_prev * (1 - abar_i))))
    return math.sqrt(abar_prev) * x0_pred + math.sqrt(max(0.0, 1 - abar_prev - sigma ** 2)) * eps_i + sigma * noise


def cfm_perturb(z0, z1, t, sigma, eps):
    """OT-CFM perturbation (the unlabelled equation under "Noise perturbation mechanism"):
    x_i = (i/I) Z_I + (1 - i/I) Z_0 + sigma eps, with t = i/I, Z_0 the (OT-paired) noise, Z_I the pose."""
    return t * z1 + (1 - t) * z0 + sigma * eps


def ot_pair(x0, x1):
    """The 2-Wasserstein minibatch OT plan pi of the OT-CFM perturbation (Tong et al. 2023): with uniform
    weights and equal batch sizes the exact plan is a permutation. x0, x1 (B, D) -> LongTensor p (B,): pairing
    x0[p[k]] with x1[k] minimises sum_k ||x0[p[k]] - x1[k]||^2 exactly. Cost C[a, k] = -2 x0_a . x1_k (the norms add
    the same to every permutation); Hungarian method as shortest augmenting paths (Kuhn 1955; Jonker & Volgenant
    1987), one Dijkstra search per column on the reduced costs C - u - v: O(B^3), each search within B scans."""
    if x0.dim() != 2 or x0.shape != x1.shape:
        raise ValueError(f"ot_pair needs two (B, D) tensors of one shape, got {tuple(x0.shape)}, {tuple(x1.shape)}")
    C = (-2 * x0.detach().double() @ x1.detach().double().T).cpu().numpy().T   # (k, a): column k's row costs
    n = len(C)
    if not np.isfinite(C).all():                                          # no plan: the caller reports the values
        return torch.arange(n, device=x0.device)
    u, v, match = np.zeros(n), np.zeros(n + 1), np.full(n + 1, -1)   # potentials of k's, a's; match[a]: row a's k
    for k in range(n):
        match[n], a0 = k, n                                               # start the path at a virtual row
        dist, prev, done = np.full(n + 1, np.inf), np.full(n + 1, n), np.zeros(n + 1, bool)
        while match[a0] >= 0:                                             # until the path reaches a free row
            done[a0], k0 = True, match[a0]
            reduced = C[k0] - u[k0] - v[:n]                               # (n,) from the k on row a0
            better = ~done[:n] & (reduced < dist[:n])
            dist[:n][better], prev[:n][better] = reduced[better], a0
            a0 = int(np.argmin(np.where(done[:n], np.inf, dist[:n])))
            delta = dist[a0]
            u[match[done]] += delta                                       # keep the scanned pairs tight
            v[done] -= delta
            dist[:n][~done[:n]] -= delta
        while a0 != n:                                                    # flip the path back to the start
            match[a0], a0 = match[prev[a0]], prev[a0]
    plan = np.empty(n, dtype=np.int64)
    plan[match[:n]] = np.arange(n)                                        # plan[k]: the row a of column k
    return torch.from_numpy(plan).to(x0.device)


def smooth_l1(pred, target, tau=0.01):
    """eq:smooth_l1 (subsec:method_train_inference): 50 d^2 if d < tau else d - 0.005, d = |pred - target|,
    elementwise. With tau = 0.01 this is torch's smooth_l1_loss with beta = 0.01 (0.5 d^2 / beta)."""
    d = (pred - target).abs()
    return torch.where(d < tau, 0.5 * d * d / tau, d - 0.5 * tau)


def pose_loss(pred, target):
    """eq:loss_fn: L = (1/J) SmoothL1(X_pred, X_gt), summed over each pose's J x 9 values, batch-averaged -> scalar."""
    return smooth_l1(pred, target).sum((-2, -1)).mean() / pred.shape[-2]


# ----------------------------------------------------------------------------------------------------
# Metrics (subsec:exp_quan)

def mpjpe(pred_joints, gt_joints):
    """Mean per-joint position error of root-relative coordinates, in millimetres (inputs in metres)."""
    return float((pred_joints - gt_joints).norm(dim=-1).mean() * 1000)


def angular_error(pred_6d, gt_6d):
    """Mean geodesic angle between predicted and ground-truth joint rotations (..., 6), in degrees."""
    R = rotation_6d_to_matrix(pred_6d).transpose(-1, -2) @ rotation_6d_to_matrix(gt_6d)
    return float(((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1).acos().mean() * 180 / math.pi)


def pose_errors(pred, gt):
    """Both numbers of the paper's tables for poses (..., J, 9): {"mpjpe": mm, "angular": degrees}."""
    return {"mpjpe": mpjpe(pred[..., :3], gt[..., :3]), "angular": angular_error(pred[..., 3:], gt[..., 3:])}


# ----------------------------------------------------------------------------------------------------
# The model

def finite(x, what, points):
    """x, or a ValueError for a non-finite loss or prediction of finite inputs: their scale is the usual cause."""
    if not torch.isfinite(x).all():
        raise ValueError(f"non-finite {what}: the input points reach {torch.as_tensor(points).abs().max():.3g} m; "
                         "the model expects metres, clouds centred per frame of about 1 m")
    return x


class Point2Pose(nn.Module):
    """Point2Pose (sec:method): encode(P, X) -> F_px, denoise(X_noisy, F_px, i) -> X_pred, perturb, loss, sample."""

    @staticmethod
    def from_checkpoint(path, device="cpu"):
        """The model (Point2Pose or Movin) of a train.py checkpoint, built from its own config; see load_checkpoint."""
        return load_checkpoint(path, device)[0]

    def __init__(self, cfg):
        super().__init__()
        self.cfg, self.point_encoder = cfg, PointEncoder(cfg)
        self.history_encoder = None if cfg.no_pose_point else PoseHistoryEncoder(cfg)
        k_px = cfg.k_p + (0 if cfg.no_pose_point else cfg.k_x)
        if cfg.joint_denoiser:                                            # ablation (f)
            self.denoiser_X = Denoiser(cfg, 9, k_px, residual=False)
        else:
            self.denoiser_J = Denoiser(cfg, 3, k_px, residual=False)      # eq:coordinate_attn
            self.denoiser_R = Denoiser(cfg, 6, 3 + k_px, residual=cfg.rotation_residual)  # eq:rotation_attn
        self.register_buffer("abar", ddpm_schedule(cfg.I, cfg.schedule).float())

    def check_inputs(self, points, history, target=None, check_finite=True):
        """One ValueError line for bad input, before anything deep in torch can fail on it. Returns (points,
        history, target) cast to the model's dtype (integer, bool, non-tensor refused); check_finite: NaN / inf scan."""
        cfg, dtype = self.cfg, next(self.parameters()).dtype
        named = [(n, x) for n, x in (("points", points), ("history", history), ("target", target)) if x is not None]
        for name, x in named:
            if not torch.is_tensor(x) or not x.is_floating_point():
                raise ValueError(f"{name} must be a floating-point torch.Tensor (metres), got "
                                 f"{x.dtype if torch.is_tensor(x) else type(x).__module__ + '.' + type(x).__name__}")
        B, T, N = points.shape[:3] if points.dim() == 4 and points.shape[-1] == 3 else (0, 0, 0)
        if B == 0 or not 2 <= T <= cfg.T or N < max(cfg.M, cfg.G):
            raise ValueError(f"points must be (B, T, N, 3) with B >= 1, 2 <= T <= {cfg.T} (the training T) and "
                             f"N >= max(M, G) = {max(cfg.M, cfg.G)}, got {tuple(points.shape)}")
        for name, x, shape, dims in (("history", history, (B, T - 1, cfg.J, 9), "B, T-1, J, 9"),
                                     ("target", target, (B, cfg.J, 9), "B, J, 9")):
            if x is not None and tuple(x.shape) != shape:
                raise ValueError(f"{name} must be {shape} ({dims}), got {tuple(x.shape)}")
        for name, x in named:
            if check_finite and not torch.isfinite(x.to(dtype)).all():
                what = "NaN or inf values" if not torch.isfinite(x).all() else f"values beyond the range of {dtype}"
                raise ValueError(f"{name} contains {what}")
        return [None if x is None else x.to(dtype) for x in (points, history, target)]

    def encode(self, points, history):
        """eq:pc_imu_feature: F_px = [F_x; Duplicate(F_p^st, J)]. (B, T, N, 3), (B, T-1, J, 9) -> (B, J, k_px).
        Ablation (e) drops F_x: F_px = Duplicate(F_p^st, J)."""
        points = points[:, -1:] if self.cfg.pc_last_frame_only else points   # tab:supp_ablation
        f_p = self.point_encoder(points)[:, None].expand(-1, self.cfg.J, -1)   # Duplicate(F_p^st, J) (B, J, k_p)
        return f_p if self.history_encoder is None else torch.cat([self.history_encoder(history), f_p], -1)

    def denoise(self, x_noisy, f_px, i):
        """eq:denoising_coord_rotation, eq:denoising_overview: J_pred = f_J(J_noisy, F_px, e_i, e_J), then
        R_pred = f_R(R_noisy, J_pred, F_px, e_i, e_J). x_noisy (B, J, 9), f_px (B, J, k_px), i (B,) or one -> X_pred."""
        e = embeddings(torch.as_tensor(i, device=x_noisy.device).expand(len(x_noisy)), self.cfg.J)   # (B, J, 6)
        if self.cfg.joint_denoiser:                                       # ablation (f)
            return self.denoiser_X(x_noisy, self.denoiser_X.keys(f_px), e)
        j_pred = self.denoiser_J(x_noisy[..., :3], self.denoiser_J.keys(f_px), e)
        r_pred = self.denoiser_R(x_noisy[..., 3:], self.denoiser_R.keys(torch.cat([j_pred, f_px], -1)), e)
        return torch.cat([j_pred, r_pred], -1)

    def perturb(self, x_gt, i, generator=None):
        """Perturb_DM (eq:diffusion_perturb) or Perturb_OT-CFM of x_gt (B, J, 9) at levels i (B,). For OT-CFM
        the noise Z_0 is OT-paired with the batch's poses, J and R apart (subsubsec:method_noise_perturbation's
        factorized perturbation; one plan for X with ablation (f)): (Z_0, Z_I) ~ pi(eps, X^gt)."""
        eps = torch.randn(x_gt.shape, generator=generator, device=x_gt.device)
        if self.cfg.generative == "dm":
            return dm_perturb(x_gt, self.abar[i].view(-1, 1, 1), eps)
        z0 = torch.randn(x_gt.shape, generator=generator, device=x_gt.device)
        for g in [slice(0, 9)] if self.cfg.joint_denoiser else [slice(0, 3), slice(3, 9)]:
            z0[..., g] = z0[ot_pair(z0[..., g].flatten(1), x_gt[..., g].flatten(1))][..., g]
        return cfm_perturb(z0, x_gt, (i.float() / self.cfg.I).view(-1, 1, 1), self.cfg.sigma, eps)

    def loss(self, points, history, target, generator=None, rows=None, check_finite=True):
        """alg:algorithm_train: F_px, then i ~ Uniform, X_i = Perturb(X_gt, i), X_pred_i = denoise, eq:loss_fn.
        The paper draws i uniformly from [0, I] (train_i_closed); otherwise the sampler's levels: DM {1..I}, OT-CFM
        {0..I-1}. rows (a slice): the rows whose loss is computed, with the whole batch's draws and OT plan (DDP);
        check_finite: NaN / inf inputs and a non-finite loss refused (ValueError)."""
        cfg, rows = self.cfg, (slice(None) if rows is None else rows)
        points, history, target = self.check_inputs(points, history, target, check_finite)
        B = len(target)
        turn = cfg.heading_jitter * torch.randn(B, generator=generator, device=target.device)   # the frame's error
        P, history, Rz = to_heading_frame(cfg, points, history, turn)
        target = target if Rz is None else rotate_pose(target, Rz)
        f_px = self.encode(P[rows], history[rows])                       # (b, J, k_px)
        if cfg.regression:
            loss = pose_loss(self.denoise(torch.zeros_like(target[rows]), f_px, 0), target[rows])
        else:
            lo, hi = (0, cfg.I + 1) if cfg.train_i_closed else ((1, cfg.I + 1) if cfg.generative == "dm" else (0, cfg.I))
            i = torch.randint(lo, hi, (B,), generator=generator, device=target.device)
            loss = pose_loss(self.denoise(self.perturb(target, i, generator)[rows], f_px, i[rows]), target[rows])
        return finite(loss, "loss", points) if check_finite else loss

    forward = loss  # DistributedDataParallel runs a module's forward: under torchrun train.py calls the loss so

    @torch.inference_mode()
    def sample(self, points, history, method=None, generator=None, steps=None):
        """alg:algorithm_inference (DM) and eq:cfm_inference_perturb (OT-CFM): X_pred (B, J, 9) from noise.
        F_px once; the J chain to its end, then the R chain, whose level i reads J_pred_i (eq:rotation_attn); ablation
        (f): one chain. steps in [1, I] (None: I): DM takes a DDIM subsequence of the levels, OT-CFM t = k / steps;
        noise per window (`window_noise`); non-finite output: ValueError."""
        cfg, method, steps = self.cfg, method or self.cfg.generative, self.cfg.I if steps is None else steps
        if method not in ("dm", "cfm"):
            raise ValueError(f"method must be 'dm' or 'cfm', got {method!r}")
        if not _int_in(steps, 1, cfg.I):
            raise ValueError(f"steps must be an integer in [1, I={cfg.I}], got {steps!r}")
        inputs, history, _ = self.check_inputs(points, history)
        points, history, Rz = to_heading_frame(cfg, inputs, history)
        f_px = self.encode(points, history)                               # (B, J, k_px)
        if cfg.regression:
            x = self.denoise(torch.zeros(len(f_px), cfg.J, 9, device=f_px.device), f_px, 0)
        else:
            # X_I (DM) or X_0 (OT-CFM), then per step: DM one noise; OT-CFM (eps, Z_0) but at the end
            n = 1 + steps if method == "dm" else 2 * steps - 1
            noise = window_noise(len(f_px), n, cfg.J, generator, f_px.device)   # (n, B, J, 9)
            levels = (torch.linspace(cfg.I, 0, steps + 1).round().long().tolist() if method == "dm"
                      else [k * cfg.I / steps for k in range(steps)] + [cfg.I])
            if cfg.joint_denoiser:
                x = self.denoising_chain(self.denoiser_X, [self.denoiser_X.keys(f_px)] * steps, noise, levels, method)[-1]
            else:                                                         # J's context F_px is every level's
                j_preds = self.denoising_chain(self.denoiser_J, [self.denoiser_J.keys(f_px)] * steps, noise[..., :3],
                                               levels, method)
                r_keys = self.denoiser_R.keys(torch.cat([j_preds, f_px.expand(steps, -1, -1, -1)], -1))   # all levels
                r_keys = [[k_b[k] for k_b in r_keys] for k in range(steps)]   # [J_pred_k; F_px]'s for level k
                r_preds = self.denoising_chain(self.denoiser_R, r_keys, noise[..., 3:], levels, method)
                x = torch.cat([j_preds[-1], r_preds[-1]], -1)
        x = finite(x, "prediction", inputs)
        return x if Rz is None else rotate_pose(x, Rz.transpose(1, 2))

    def denoising_chain(self, denoiser, keys, noise, levels, method):
        """One loop of alg:algorithm_inference: from x = noise[0], at each level i_k the prediction
        pred_k = denoiser(x, keys[k], e_{i_k}) (keys[k]: `Denoiser.keys` of level k's context), then the step to i_{k+1}.
        DM: ddim_step (eq:dm_inference_perturb_coord, _rotation) with noise[k+1]. OT-CFM: x = Perturb_OT-CFM(pred_k,
        i_{k+1}) (eq:cfm_inference_perturb), fresh eps = noise[2k+1], Z_0 = noise[2k+2] (one window's OT plan is that
        pair). -> the predictions (S, B, J, d_x)."""
        cfg, x, preds, abar = self.cfg, noise[0], [], self.abar.tolist()
        e = embeddings(torch.tensor(levels[:-1], dtype=torch.float32, device=x.device), cfg.J)   # (S, J, 6)
        for k, i in enumerate(levels[:-1]):
            preds.append(denoiser(x, keys[k], e[k].expand(len(x), -1, -1)))
            pred, nxt = preds[-1], levels[k + 1]
            if method == "dm":
                x = ddim_step(x, pred, abar[i], abar[nxt], cfg.eta, noise[k + 1])
            elif k < len(levels) - 2:                                     # the last level returns pred
                x = cfm_perturb(noise[2 * k + 2], pred, nxt / cfg.I, cfg.sigma, noise[2 * k + 1])   # Z_0, eps
        return torch.stack(preds)


def window_noise(B, n, J, generator, device):
    """n draws of N(0, I) (J, 9) per window -> (n, B, J, 9); window b's follow 0..b-1's, so depend on b, not on B."""
    return torch.stack([torch.randn(n, J, 9, generator=generator, device=device) for _ in range(B)], 1)


# ====================================================================================================
# Not in the paper
# ====================================================================================================
# The heading frame: the model sees the body facing one way

def rot_z(a):
    """R_z(a) (B, 3, 3), a turn by a (B,) radians about the vertical axis."""
    c, s, z, o = a.cos(), a.sin(), torch.zeros_like(a), torch.ones_like(a)
    return torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], 1)


def heading_rotation(root_6d, turn=None):
    """R_z(-psi) (B, 3, 3), psi the heading (yaw about z) of the root's lateral axis, the first column of its
    rotation (the pelvis' left-right axis stays nearly horizontal when the body bends). root_6d (B, 6); turn (B,)."""
    psi = torch.atan2(root_6d[:, 1], root_6d[:, 0])
    return rot_z(-(psi if turn is None else psi + turn))


def rotate_pose(X, Rz):
    """Turn poses X (B, ..., J, 9) by Rz (B, 3, 3): the coordinates and the root's 6D rotation; the others are local."""
    Rt = Rz.transpose(1, 2).reshape(Rz.shape[0], *[1] * (X.dim() - 3), 3, 3)   # row vectors: x @ Rz^T
    X = X.clone()
    X[..., :3] = X[..., :3] @ Rt
    X[..., 0, 3:] = (X[..., 0, 3:].unflatten(-1, (2, 3)) @ Rt).flatten(-2)
    return X


def to_heading_frame(cfg, points, history, turn=None):
    """heading_frame: turn the clouds (B, T, N, 3) and the history (B, T-1, J, 9) about z by R_z(-psi), psi the
    last history root's heading, so the model always sees the body facing one way (a world-frame heading is uniform
    over 360 degrees, slow for a small model to learn) -> points, history, R_z (None when off; off in ablation (e)).
    Training adds a turn (B,) ~ N(0, heading_jitter^2): a rollout's heading comes from the model's own prediction."""
    if not cfg.heading_frame or cfg.no_pose_point:
        return points, history, None
    Rz = heading_rotation(history[:, -1, 0, 3:], turn)                  # (B, 3, 3)
    return points @ Rz.transpose(1, 2)[:, None], rotate_pose(history, Rz), Rz


# ----------------------------------------------------------------------------------------------------
# MOVIN (Jang et al. 2023, arXiv 2309.09314), the baseline of tab:cmp_baselines and tab:cmp_baselines_ar

def gaussian_kl(mu_q, logvar_q, mu_p, logvar_p):
    """KL(N(mu_q, diag e^logvar_q) || N(mu_p, diag e^logvar_p)), summed over z, batch mean: (B, z) each -> scalar."""
    kl = logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p).square()) / logvar_p.exp() - 1
    return 0.5 * kl.sum(-1).mean()


class Movin(nn.Module):
    """MOVIN: an autoregressive conditional VAE of the current pose X_t given the point clouds and the previous pose.
    Encoder: a PointNet++ token per cloud and an MLP token of X_(t-1), a transformer block over the T + 1 tokens;
    c (B, 2 d) = [the current cloud's token; the pose's token]. CVAE: posterior q(z | X_t, c), learned prior p(z | c),
    diagonal Gaussians; a mixture-of-experts generator (as in MANN / Motion VAE) maps [z; c] to X_t. Training: z ~ q,
    L = MSE + beta KL(q || p); test: z ~ p(z | c). d = d_model; inputs, outputs (sec:supp_exp_detail), G: as ours."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg, d, dz, J = cfg, cfg.d_model, cfg.z_dim, cfg.J
        self.sa1 = mlp(6, 64, 128)                                        # per point of a ball: [xyz - centre; xyz]
        self.sa2 = mlp(128 + 3, 256, d)                                   # global SA over the G centres
        self.pose_enc = mlp(J * 9, 256, d)                                # X_(t-1) (J, 9) -> one token
        self.pos_t = nn.Parameter(torch.zeros(cfg.T + 1, d))              # positions: T clouds, then the pose
        self.temporal = AttnBlock(d, cfg.n_head)
        self.target_enc = mlp(J * 9, 256, d)                              # X_t -> the posterior's input
        self.posterior, self.prior = mlp(3 * d, 256, 2 * dz), mlp(2 * d, 256, 2 * dz)   # q(z | X_t, c), p(z | c)
        self.gate = mlp(dz + 2 * d, 64, cfg.experts)
        widths = (dz + 2 * d, 256, 256, J * 9)
        self.W = nn.ParameterList(nn.Parameter(torch.empty(cfg.experts, a, b)) for a, b in zip(widths[:-1], widths[1:]))
        self.b = nn.ParameterList(nn.Parameter(torch.zeros(cfg.experts, b)) for b in widths[1:])
        for W in self.W:                                                  # nn.Linear's init, per expert
            nn.init.uniform_(W, -W.shape[1] ** -0.5, W.shape[1] ** -0.5)

    check_inputs = Point2Pose.check_inputs

    def encode(self, points, history):
        """The condition c (B, 2 d) from P (B, T, N, 3) and the previous pose X_(t-1) = history[:, -1]."""
        cfg, (B, T, N, _) = self.cfg, points.shape
        flat = points.reshape(B * T, N, 3)
        centres = gather_points(flat, farthest_point_sample(flat, min(cfg.G, N)))      # (BT, G, 3)
        ball = gather_points(flat, ball_query(centres, flat, cfg.sa_radius, cfg.sa_nsample))  # (BT, G, ns, 3)
        h = self.sa1(torch.cat([(ball - centres[:, :, None]) / cfg.sa_radius, ball], -1))    # (BT, G, ns, 128)
        h = F.relu(maxpool(h, 2))                        # the SA's last ReLU after its max: as in PointEncoder.features
        f_p = maxpool(self.sa2(torch.cat([h, centres], -1)), 1).view(B, T, -1)             # (B, T, d)
        f_x = self.pose_enc(history[:, -1].flatten(1))[:, None]                         # (B, 1, d)
        tokens = self.temporal(torch.cat([f_p, f_x], 1) + torch.cat([self.pos_t[cfg.T - T:cfg.T], self.pos_t[cfg.T:]]))
        return torch.cat([tokens[:, -2], tokens[:, -1]], -1)                            # c (B, 2 d)

    def generate(self, z, c):
        """X = MoE([z; c]): each layer sum_e g_e (x W_e + b_e), g = softmax(gate([z; c])). z, c -> X_pred (B, J, 9)."""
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
        with z = mu_q + sigma_q eps ~ q(z | X_t, c); and KL(q || p). rows, check_finite: as in Point2Pose.loss."""
        points, history, target = self.check_inputs(points, history, target, check_finite)
        rows = slice(None) if rows is None else rows
        eps = torch.randn((len(target), self.cfg.z_dim), generator=generator, device=target.device)[rows]
        c, target = self.encode(points[rows], history[rows]), target[rows]
        mu_q, logvar_q = self.gaussian(self.posterior, torch.cat([self.target_enc(target.flatten(1)), c], -1))
        mu_p, logvar_p = self.gaussian(self.prior, c)
        x_pred = self.generate(mu_q + (0.5 * logvar_q).exp() * eps, c)
        return (x_pred - target).square().sum((-2, -1)).mean() / self.cfg.J, gaussian_kl(mu_q, logvar_q, mu_p, logvar_p)

    def loss(self, points, history, target, generator=None, rows=None, check_finite=True):
        """L = reconstruction + beta KL (the negative ELBO with a weighted KL). Returns a scalar."""
        rec, kl = self.terms(points, history, target, generator, rows, check_finite)
        loss = rec + self.cfg.beta * kl
        return finite(loss, "loss", points) if check_finite else loss

    forward = loss

    @torch.no_grad()
    def sample(self, points, history, method=None, generator=None, steps=None):
        """X_pred (B, J, 9) = generate(z, c) with z ~ p(z | c), one draw per window (window b's noise depends on the
        generator and on b only). MOVIN has no sampler and no iterations: method None or "movin", steps None."""
        if method not in (None, "movin"):
            raise ValueError(f"MOVIN has no sampling method; method must be None or 'movin', got {method!r}")
        if steps is not None:
            raise ValueError(f"MOVIN samples in one pass; steps must be None, got {steps!r}")
        points, history, _ = self.check_inputs(points, history)
        c = self.encode(points, history)
        mu_p, logvar_p = self.gaussian(self.prior, c)
        eps = torch.stack([torch.randn(self.cfg.z_dim, generator=generator, device=c.device) for _ in range(len(c))])
        return finite(self.generate(mu_p + (0.5 * logvar_p).exp() * eps, c), "prediction", points)


def build_model(cfg):
    """The model cfg.model names: Point2Pose(cfg) or Movin(cfg)."""
    return Movin(cfg) if cfg.model == "movin" else Point2Pose(cfg)


def model_name(cfg):
    """The name of cfg's model in logs and tables: Point2Pose_cfm, Point2Pose_dm or MOVIN."""
    return "MOVIN" if cfg.model == "movin" else f"Point2Pose_{cfg.generative}"


# ----------------------------------------------------------------------------------------------------
# Checkpoints: a plain dict of tensors and containers, written atomically, read with weights_only=True

FORMAT = "point2pose-v1"  # the checkpoint's "format" entry; files without it are refused


class CheckpointError(Exception):
    """A checkpoint that cannot be used or written; str(e) is one line for the user."""


def config_to_dict(cfg):
    """dataclasses.asdict with tuples as lists: plain data for the checkpoint and the json."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}


def config_from_dict(d):
    """Rebuild a Point2PoseConfig from a checkpoint's dict; ValueError names the fields that do not fit."""
    names = {f.name for f in fields(Point2PoseConfig)}
    unknown, missing = sorted(set(d) - names), sorted(names - set(d))
    if unknown or missing:
        raise ValueError(f"checkpoint from another config: unknown fields {unknown}, missing fields {missing}")
    return Point2PoseConfig(**{k: tuple(v) if k == "parents" else v for k, v in d.items()})


def save_checkpoint(path, ckpt):
    """torch.save to memory, then path.tmp by plain file I/O (its errors are the system's, not the zip writer's), renamed:
    a crash never leaves a torn checkpoint. A failed write (a full disk) keeps path as it was: CheckpointError."""
    tmp, buffer = path + ".tmp", io.BytesIO()
    try:
        torch.save(ckpt, buffer)
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(tmp, "wb") as f:
            f.write(buffer.getbuffer())
        os.replace(tmp, path)
    except (OSError, KeyboardInterrupt) as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        if isinstance(e, KeyboardInterrupt):
            raise
        kept = f"{os.path.basename(path)} is kept as it was" if os.path.exists(path) else "nothing was written"
        raise CheckpointError(f"could not write {path} ({e.strerror or e}); {kept}") from None


def load_checkpoint(path, device="cpu"):
    """Read a Point2Pose checkpoint and rebuild its model from its own config -> (model, cfg, ckpt).
    CheckpointError (one line) for a missing, truncated, foreign or mismatched file; weights_only: nothing runs."""
    if not os.path.isfile(path):
        raise CheckpointError(f"checkpoint not found: {path}")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; a text, empty or truncated file is not one
        raise CheckpointError(f"{path}: not a checkpoint (no torch.save zip archive: empty, truncated, another file)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:  # a crafted pickle; torch's text would advise weights_only=False: not here
        raise CheckpointError(f"{path}: refused to unpickle: it holds objects other than tensors and plain "
                              "containers; nothing was run") from None
    except Exception as e:  # a damaged archive
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{path}: not a readable torch checkpoint (corrupt?): {first}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a Point2Pose checkpoint (no 'format': '{FORMAT}' entry)")
    if not isinstance(ckpt.get("config"), dict) or not isinstance(ckpt.get("model"), dict) or "step" not in ckpt:
        raise CheckpointError(f"{path}: not a Point2Pose checkpoint (missing or malformed config, model or step)")
    try:
        cfg = config_from_dict(ckpt["config"])
        model = build_model(cfg)
        model.load_state_dict(ckpt["model"])
    except (TypeError, ValueError, RuntimeError) as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()] or [type(e).__name__]
        detail = lines[1] if isinstance(e, RuntimeError) and len(lines) > 1 else lines[0]
        what = "weights do not match the checkpoint's config: " if isinstance(e, RuntimeError) else ""
        raise CheckpointError(f"{path}: {what}{detail[:300]}")
    return model.to(device), cfg, ckpt


# ----------------------------------------------------------------------------------------------------
# Streaming: one frame in, one pose out

def _int_in(x, lo, hi=None):
    """Whether x is an int (not a bool) in [lo, hi] (hi None: no bound)."""
    return isinstance(x, int) and not isinstance(x, bool) and lo <= x and (hi is None or x <= hi)


def sample_cloud(points, N, generator=None):
    """A raw cloud (n, 3), n >= 1, as the model's N points (N, 3): FPS to N (from index 0) when n > N, as it is when
    n = N, and when n < N all n points then N - n drawn with replacement from generator (as data._subsample pads)."""
    n = points.shape[0]
    if n > N:
        return points[farthest_point_sample(points[None], N)[0]]
    if n < N:
        extra = torch.randint(0, n, (N - n,), generator=generator, device=generator.device if generator else points.device)
        return torch.cat([points, points[extra.to(points.device)]])
    return points


class Point2PoseTracker:
    """Streaming inference, the one code path of rollouts (sample.py --history ar, --bench): one world-frame cloud
    per frame in, its pose out, the model's own predictions as the history; the first T-1 frames after reset fill the
    window with the initial history's poses (reset(pose), or N(0, I)). B streams; frames: T1 <= T; n_points: N."""

    def __init__(self, model, method=None, steps=None, generator=None, batch=1, frames=None, n_points=None):
        cfg, self.model, self.generator, self.B, self.steps = model.cfg, model, generator, batch, steps
        self.movin, own = isinstance(model, Movin), "movin" if isinstance(model, Movin) else cfg.generative
        self.method, self.T = method or own, cfg.T if frames is None else frames
        self.N = cfg.N if n_points is None else n_points
        checks = {f"method must be the model's own, {own!r}, got {self.method!r}": self.method != own,
                  f"MOVIN samples in one pass: steps must be None, got {steps!r}": self.movin and steps is not None,
                  f"steps must be an integer in [1, I={cfg.I}], got {steps!r}":
                      not self.movin and steps is not None and not _int_in(steps, 1, cfg.I),
                  f"frames must be an integer in [2, T={cfg.T}], got {self.T!r}": not _int_in(self.T, 2, cfg.T),
                  f"n_points must be an integer in [max(G, M), N] = [{max(cfg.G, cfg.M)}, {cfg.N}] (more would pad "
                  f"every cloud with copies), got {self.N!r}": not _int_in(self.N, max(cfg.G, cfg.M), cfg.N),
                  f"batch must be an integer >= 1, got {batch!r}": not _int_in(batch, 1)}
        for message in (m for m, bad in checks.items() if bad):
            raise ValueError(message)
        self.reset()

    def reset(self, pose=None):
        """Start every stream again: pose None (N(0, I) from the generator at the next step, stream by stream),
        (J, 9) repeated, (T-1, J, 9), or (B, T-1, J, 9) one initial history per stream."""
        B, T, J = self.B, self.T, self.model.cfg.J
        self.history, self.clouds = None, None                            # (B, T-1, J, 9), (B, T, N, 3)
        self.seen = torch.zeros(B, dtype=torch.long)                      # frames since reset, per stream
        if pose is not None:
            pose = torch.as_tensor(pose)
            pose = pose[None].expand(T - 1, -1, -1) if pose.dim() == 2 else pose
            pose = pose[None].expand(B, -1, -1, -1) if pose.dim() == 3 else pose
            if tuple(pose.shape) != (B, T - 1, J, 9) or not pose.is_floating_point() or not torch.isfinite(pose).all():
                raise ValueError(f"pose must be finite (J, 9), (T-1, J, 9) or (B, T-1, J, 9) = {(B, T - 1, J, 9)}, "
                                 f"got {tuple(pose.shape)} {pose.dtype}")
            self.history = pose.to(next(self.model.parameters())).clone()   # the model's device and dtype

    def centred(self, clouds):
        """Raw clouds (a list of (n, 3)) -> the model's N points each, centred (b, N, 3), and the centres (b, 3)."""
        p, out = next(self.model.parameters()), []
        for c in clouds:
            c = torch.from_numpy(c) if isinstance(c, np.ndarray) else c   # a depth-camera driver's array
            if not torch.is_tensor(c) or not c.is_floating_point() or c.dim() != 2 or c.shape[1] != 3 or len(c) < 1:
                raise ValueError(f"each cloud must be a floating-point (n, 3) tensor or array with n >= 1, got "
                                 f"{tuple(getattr(c, 'shape', ()))} {getattr(c, 'dtype', type(c).__name__)}")
            if not torch.isfinite(c).all():
                raise ValueError("points contains NaN or inf values")
            side = float((c.amax(0) - c.amin(0)).max())                    # the cloud's widest side
            if not 0.01 <= side <= 10:
                raise ValueError(f"a cloud spans {side:.4g} along its widest axis: the tracker takes clouds in metres "
                                 f"holding a body ({'millimetres?' if side > 10 else 'no body in it'})")
            out.append(sample_cloud(c.to(p.device, p.dtype), self.N, self.generator))
        P = torch.stack(out)                                              # (b, N, 3)
        centre = P.mean(1)                                                # (b, 3)
        return P - centre[:, None], centre

    @torch.inference_mode()
    def step(self, points, streams=None):
        """One frame: points (n, 3), a tensor or numpy array, -> (pose (J, 9), centre (3,)); or B clouds (a list or
        (B, n, 3)), or as many as `streams` lists, -> ((b, J, 9), (b, 3)): root-relative poses, the clouds' shifts."""
        m, T = self.model, self.T
        if hasattr(points, "shape") and (len(points.shape) not in (2, 3) or points.shape[-1] != 3):   # tensor, array
            raise ValueError(f"points must be one cloud (n, 3) or B clouds (B, n, 3), got shape {tuple(points.shape)}")
        single = hasattr(points, "shape") and len(points.shape) == 2
        clouds = [points] if single else list(points)
        idx = torch.arange(self.B) if streams is None else torch.as_tensor(streams, dtype=torch.long).flatten()
        if not len(idx) or len(clouds) != len(idx) or len(idx.unique()) != len(idx) or not 0 <= idx.min() <= idx.max() < self.B:
            raise ValueError(f"got {len(clouds)} clouds for streams {idx.tolist()} of a tracker of batch {self.B}")
        if self.history is None:                                          # N(0, I), stream by stream
            self.history = window_noise(self.B, T - 1, m.cfg.J, self.generator, next(m.parameters()).device)
            self.history = self.history.transpose(0, 1).contiguous()      # (B, T-1, J, 9)
        P, centre = self.centred(clouds)                                  # (b, N, 3), (b, 3)
        if self.clouds is None:
            self.clouds = P.new_zeros(self.B, T, *P.shape[1:])
        self.clouds[idx] = torch.cat([self.clouds[idx, 1:], P[:, None]], 1)
        self.seen[idx] += 1
        ready = self.seen[idx] >= T                                       # the window is full
        out = self.history.new_empty(len(idx), m.cfg.J, 9)
        warm = idx[~ready]
        out[~ready] = self.history[warm, self.seen[warm] - 1]
        r = idx[ready]
        if len(r):
            kw = {} if self.movin else dict(method=self.method, steps=self.steps)
            x = m.sample(self.clouds[r], self.history[r], generator=self.generator, **kw)   # (b, J, 9)
            self.history[r] = torch.cat([self.history[r, 1:], x[:, None]], 1)
            out[ready] = x
        return (out[0], centre[0]) if single else (out, centre)
