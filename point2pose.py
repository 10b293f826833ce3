"""Point2Pose (WACV 2026, arXiv 2512.10321): a generative model of 3D human pose from point clouds and pose history.

Read beside the paper; every paper object is cited by its LaTeX label. The file follows the paper's order: config,
geometry, the spatio-temporal point cloud encoder, the pose history encoder, the factorized denoisers, DM and OT-CFM,
the losses and metrics, and Point2Pose. After it comes "Not in the paper": the heading frame, the baseline MOVIN,
checkpoints and the streaming tracker.
Dimension letters, as the paper uses them:
  B batch, T frames, N points per frame, G patches, M points per patch, J joints, I sampling iterations,
  C channels. A pose X (J, 9) is [root-relative joint coordinates J (J, 3); 6D joint rotations R (J, 6)].
Time conventions (fixed once, as the paper writes them):
  DM     i = I is pure noise, i = 0 is the pose (abar_0 := 1, so the last DDIM step returns x0_pred);
  OT-CFM i = 0 is noise, i = I is the pose (t = i / I).
"""
import dataclasses
import math
import numbers
import os
import pickle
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
    meta = {"help": help, "lo": lo, "hi": hi, "open_lo": open_lo, "choices": choices}
    return field(default=default, metadata=meta)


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
    cfm_sampler: str = _f("literal", "OT-CFM sampler. 'literal': eq:cfm_inference_perturb, fresh noise per window; "
                                     "'literal_batch_ot': OT-paired over the batch; 'euler': the ODE (see sample)",
                          choices=("literal", "literal_batch_ot", "euler"))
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
        for f in fields(self):
            error = field_error(f, getattr(self, f.name))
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
    if m.get("choices") and x not in m["choices"]:
        return f"{f.name} must be one of {', '.join(map(repr, m['choices']))}, got {x!r}"
    if m.get("lo") is None:
        return None
    integer = isinstance(f.default, int)
    kind = numbers.Integral if integer else numbers.Real
    ok = isinstance(x, kind) and not isinstance(x, bool) and math.isfinite(x)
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

    Input: points (B, N, 3), n <= N. Return: LongTensor (B, n) of indices. Starts at index 0; each next
    index is the point farthest from those already chosen, the first such index on ties.
    """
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
        d = ((p - p[:, rows, idx[-1]][:, :, None]) ** 2).sum(0)           # (B, N) to the last centre
        dist = xp.minimum(dist, d)
        idx.append(dist.argmax(-1))                                       # first maximal index on ties
    return torch.as_tensor(xp.stack(idx, 1), device=points.device)


def square_distance(a, b):
    """Pairwise squared distances, exact (no |a|^2 + |b|^2 - 2ab cancellation): a (B, G, 3), b (B, N, 3) -> (B, G, N)."""
    return (a[:, :, None] - b[:, None]).square().sum(-1)


def knn(query, points, k):
    """k nearest neighbours (Point-BERT patches, subsec:method_pc_enc).

    Input: query (B, G, 3), points (B, N, 3), k <= N. Return: LongTensor (B, G, k), nearest first (among
    equidistant points, e.g. duplicates, which one comes first is not specified).
    """
    _check_cloud(query, "query")
    _check_cloud(points)
    if k > points.shape[1]:
        raise ValueError(f"knn: k={k} is larger than the cloud (N={points.shape[1]})")
    return square_distance(query, points).topk(k, dim=-1, largest=False, sorted=True)[1]


def ball_query(centres, points, radius, nsample):
    """PointNet++ ball query (Qi et al. 2017b): the first `nsample` points (in index order) within `radius`
    of each centre, padded by repeating the first one found. centres (B, G, 3), points (B, N, 3) ->
    LongTensor (B, G, nsample). Centres must be points of the cloud, so each ball holds at least one point.
    """
    N = points.shape[1]
    inside = square_distance(centres, points) <= radius * radius           # (B, G, N)
    first = torch.where(inside, torch.arange(N, device=points.device), N)  # index if inside, else N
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
    """Max over one dim (PointNet's symmetric function). max(dim) back-propagates to one index per output;
    amax's backward spreads over ties and costs about 10x more on the CPU, but without a gradient amax finds
    the same values in a fraction of max(dim)'s time (it finds no indices)."""
    return x.max(dim)[0] if x.requires_grad else x.amax(dim)


class AttnBlock(nn.Module):
    """eq:attention as a pre-norm transformer block: Attn(f^Q(x), f^K(c), f^K(c)) + x, then an MLP + x.

    The paper uses the same projection f^K for keys and values (eq:spatio_temporal_attn, eq:coordinate_attn),
    so V = K here. Without a context (MHSA) c is LN(x); with one (the denoisers' MHCA) c is the context.
    """

    def __init__(self, d, n_head, d_ctx=None):
        super().__init__()
        self.n_head = n_head
        self.ln_q, self.ln_c, self.ln_2 = nn.LayerNorm(d), nn.LayerNorm(d_ctx or d), nn.LayerNorm(d)
        self.f_q, self.f_k = nn.Linear(d, d), nn.Linear(d_ctx or d, d)
        self.proj = nn.Linear(d, d)
        self.mlp = mlp(d, 2 * d, d)

    def forward(self, x, ctx=None):                                       # x (B, L, d), ctx (B, S, d_ctx)
        B, L, d = x.shape
        h = self.ln_q(x)
        q = self.f_q(h).view(B, L, self.n_head, -1).transpose(1, 2)        # (B, heads, L, d/heads)
        k = self.f_k(self.ln_c(h if ctx is None else ctx))                 # K = V (B, S, d)
        k = k.view(B, -1, self.n_head, d // self.n_head).transpose(1, 2)   # (B, heads, S, d/heads)
        a = F.scaled_dot_product_attention(q, k, k)                        # Softmax(QK^T / sqrt(d_k)) V
        x = x + self.proj(a.transpose(1, 2).reshape(B, L, d))
        return x + self.mlp(self.ln_2(x))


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
        self.local2 = mlp(128, 64)                                        # per point, [h; max over the patch]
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

    def features(self, points):
        """eq:pc_feature per frame: F_p = [F_local; Duplicate(F_global, G)] (B, G, k3), and the patch centres
        (B, G, 3). points (B, N, 3); coordinates are divided by sa_radius, so the MLPs see numbers near 1."""
        cfg, r = self.cfg, self.cfg.sa_radius
        patches, centres, _ = group_patches(points, min(cfg.G, points.shape[1]), cfg.M)   # (B, G, M, 3), (B, G, 3)
        feats = []
        if not cfg.no_local:
            h = self.local1(patches / r)                                  # (B, G, M, 64)
            # local2([h; max_M h]) with its weight split, W [h; m] = W_h h + W_m m: the (B, G, M, 128)
            # concatenation is never built. ReLU is monotone, so ReLU after the max gives the same numbers
            # and gradients on M times fewer values (here and in SA1 below)
            W, b, c = self.local2[0].weight, self.local2[0].bias, h.shape[-1]
            h = F.linear(h, W[:, :c]) + F.linear(maxpool(h, 2), W[:, c:], b)[:, :, None]   # (B, G, M, 64)
            feats.append(self.local3(F.relu(maxpool(h, 2))))              # F_local (B, G, k1)
        if not cfg.no_global:
            ball = gather_points(points, ball_query(centres, points, r, cfg.sa_nsample))   # (B, G, nsample, 3)
            h = self.sa1(torch.cat([(ball - centres[:, :, None]) / r, ball], -1))          # (B, G, nsample, 64)
            h = torch.cat([F.relu(maxpool(h, 2)), centres], -1)           # (B, G, 67)
            f_global = maxpool(self.sa2(h), 1)                            # F_global (B, k2)
            feats.append(f_global[:, None].expand(-1, centres.shape[1], -1))   # Duplicate(F_global, G)
        return torch.cat(feats, -1), centres

    def forward(self, points):
        """eq:spatio_temporal_attn: F_p^t = f^t(F_p) over T per patch, F_p^st = f^s(F_p^t) over G per frame."""
        cfg = self.cfg
        B, T, N, _ = points.shape
        f_p, centres = self.features(points.reshape(B * T, N, 3))          # (BT, G, k3), (BT, G, 3)
        G = f_p.shape[1]
        x = self.proj(f_p) + self.pos_s(centres)                           # (BT, G, d)
        x = x.view(B, T, G, -1) + self.pos_t[cfg.T - T:, None]              # (B, T, G, d)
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
        return self.head(maxpool(x.flatten(1, 2), 1))                     # F_p^st (B, k_p)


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
    importance M, then a temporal conv (kernel 3 over frames), a residual and ReLU."""

    def __init__(self, A, c_in, c_out):
        super().__init__()
        self.register_buffer("A", A)
        self.importance = nn.Parameter(torch.ones_like(A))
        self.w = nn.Linear(c_in, 3 * c_out)
        self.tcn = nn.Linear(3 * c_out, c_out)
        self.res = nn.Identity() if c_in == c_out else nn.Linear(c_in, c_out)

    def forward(self, x):                                                 # x (B, T, J, C_in)
        B, T, J, _ = x.shape
        h = self.w(x).view(B, T, J, 3, -1)                                # X W_k (B, T, J, 3, C)
        h = F.relu(torch.einsum("kij,btjkc->btic", self.A * self.importance, h))   # sum_k (A_k * M_k) X W_k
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
    K = V = f^K(context). The context is F_px for coordinates and [J_pred; F_px] for rotations. The paper
    omits the transformer's positional encodings from its notation (subsec:method_pc_enc); here a learned
    per-joint vector is added to both the queries and the keys, so that joint j's query finds joint j's
    feature without having to learn it from e_J alone.

    eq:rotation_attn adds R_noisy to the rotation denoiser's output ("empirically induced ... for better
    performance"); `residual` is rotation_residual, on as written and off in the cpu preset, since at the
    noisy levels R_noisy is mostly noise that the output would have to cancel."""

    def __init__(self, cfg, d_x, d_ctx, residual):
        super().__init__()
        d = cfg.d_denoiser
        self.residual = residual
        self.f_q = mlp(d_x + 6, d, d)
        self.f_k = mlp(d_ctx, d, d)
        self.pos = nn.Parameter(torch.randn(cfg.J, d))
        self.blocks = nn.ModuleList(AttnBlock(d, cfg.n_head) for _ in range(cfg.denoiser_blocks))
        self.f_w = nn.Sequential(nn.LayerNorm(d), mlp(d, d, d_x))

    def keys(self, ctx):
        """K = V's input f^K(context) + the per-joint positions, (..., J, d): it depends on the context alone, so
        a sampling chain computes it once per context (eq:coordinate_attn_qkv, eq:rotation_attn_qkv)."""
        return self.f_k(ctx) + self.pos

    def forward(self, x_noisy, k, e):                                   # (B, J, d_x), (B, J, d), (B, J, 6)
        """x_noisy, k = keys(context), e = [e_i; e_J] -> the prediction (B, J, d_x)."""
        h = self.f_q(torch.cat([x_noisy, e], -1)) + self.pos             # Q's input (B, J, d)
        for block in self.blocks:
            h = block(h, k)
        out = self.f_w(h)
        return x_noisy + out if self.residual else out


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
    weights and equal batch sizes the exact plan is a permutation. x0 (B, D), x1 (B, D) -> LongTensor p (B,)
    such that pairing x0[p[k]] with x1[k] minimises sum_k ||x0[p[k]] - x1[k]||^2, exactly.

    The cost is C[a, k] = -2 x0_a . x1_k (||x0_a||^2 and ||x1_k||^2 add the same to every permutation), and
    the assignment is the Hungarian method as shortest augmenting paths (Kuhn 1955; Jonker & Volgenant 1987):
    columns k enter one at a time, each by a Dijkstra search on the reduced costs C - u - v, whose potentials
    keep every matched pair tight, so the final matching is optimal. O(B^3), each scan one numpy row op;
    every search ends after at most B scans, whatever ties or rounding the costs hold."""
    if x0.dim() != 2 or x0.shape != x1.shape:
        raise ValueError(f"ot_pair needs two (B, D) tensors of one shape, got {tuple(x0.shape)}, {tuple(x1.shape)}")
    C = (-2 * x0.detach().double() @ x1.detach().double().T).cpu().numpy().T   # (k, a): column k's row costs
    n = len(C)
    if not np.isfinite(C).all():                                          # no plan: the caller reports the values
        return torch.arange(n, device=x0.device)
    u, v = np.zeros(n), np.zeros(n + 1)                                   # potentials of the k's and of the a's
    match = np.full(n + 1, -1)                                            # match[a]: the k on row a; n: virtual
    for k in range(n):
        match[n], a0 = k, n                                               # start the path at a virtual row
        dist, prev, done = np.full(n + 1, np.inf), np.full(n + 1, n), np.zeros(n + 1, bool)
        while match[a0] >= 0:                                             # until the path reaches a free row
            done[a0] = True
            k0 = match[a0]
            reduced = C[k0] - u[k0] - v[:n]                               # (n,) from the k on row a0
            better = ~done[:n] & (reduced < dist[:n])
            dist[:n][better], prev[:n][better] = reduced[better], a0
            a1 = int(np.argmin(np.where(done[:n], np.inf, dist[:n])))
            delta = dist[a1]
            u[match[done]] += delta                                       # keep the scanned pairs tight
            v[done] -= delta
            dist[:n][~done[:n]] -= delta
            a0 = a1
        while a0 != n:                                                    # flip the path back to the start
            match[a0] = match[prev[a0]]
            a0 = prev[a0]
    plan = np.empty(n, dtype=np.int64)
    plan[match[:n]] = np.arange(n)                                        # plan[k]: the row a of column k
    return torch.from_numpy(plan).to(x0.device)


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
    """Point2Pose (sec:method): encode(P, X) -> F_px, denoise(X_noisy, F_px, i) -> X_pred, perturb, loss, sample."""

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
        if cfg.joint_denoiser:                                            # ablation (f)
            self.denoiser_X = Denoiser(cfg, 9, k_px, residual=False)
        else:
            self.denoiser_J = Denoiser(cfg, 3, k_px, residual=False)      # eq:coordinate_attn
            self.denoiser_R = Denoiser(cfg, 6, 3 + k_px, residual=cfg.rotation_residual)  # eq:rotation_attn
        self.register_buffer("abar", ddpm_schedule(cfg.I, cfg.schedule).float())

    def check_inputs(self, points, history, target=None, check_finite=True):
        """One ValueError line for bad input, before anything deep in torch can fail on it. Returns (points,
        history, target) in the model's dtype (float64 and float16 are cast; integer, bool and non-tensors
        are refused). check_finite=False skips the NaN / inf scan, for data checked when it loaded."""
        cfg, dtype = self.cfg, next(self.parameters()).dtype
        named = (("points", points), ("history", history), ("target", target))
        for name, x in named:
            if x is not None and not torch.is_tensor(x):
                raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__module__}.{type(x).__name__}")
            if x is not None and not x.is_floating_point():
                raise ValueError(f"{name} must be a floating-point tensor (metres), got {x.dtype}")
        if points.dim() != 4 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, T, N, 3), got {tuple(points.shape)}")
        B, T, N, _ = points.shape
        if B == 0:
            raise ValueError("points has B=0 windows; give at least one")
        if not 2 <= T <= cfg.T:
            raise ValueError(f"points has T={T} frames; this model takes 2 <= T <= {cfg.T} (its training T)")
        if N < max(cfg.M, cfg.G):
            raise ValueError(f"points has N={N} points per frame, fewer than the patch size M={cfg.M} or the "
                             f"G={cfg.G} patch centres")
        if tuple(history.shape) != (B, T - 1, cfg.J, 9):
            raise ValueError(f"history must be (B, T-1, J, 9) = {(B, T - 1, cfg.J, 9)}, got {tuple(history.shape)}")
        if target is not None and tuple(target.shape) != (B, cfg.J, 9):
            raise ValueError(f"target must be (B, J, 9) = {(B, cfg.J, 9)}, got {tuple(target.shape)}")
        out = []
        for name, x in named:
            if x is not None and check_finite and not torch.isfinite(x.to(dtype)).all():
                what = "NaN or inf values" if not torch.isfinite(x).all() else f"values beyond the range of {dtype}"
                raise ValueError(f"{name} contains {what}")
            out.append(None if x is None else x.to(dtype))
        return out

    def encode(self, points, history):
        """eq:pc_imu_feature: F_px = [F_x; Duplicate(F_p^st, J)]. (B, T, N, 3), (B, T-1, J, 9) -> (B, J, k_px).
        Ablation (e) drops F_x: F_px = Duplicate(F_p^st, J)."""
        if self.cfg.pc_last_frame_only:                                   # tab:supp_ablation
            points = points[:, -1:]
        f_p = self.point_encoder(points)[:, None].expand(-1, self.cfg.J, -1)   # Duplicate(F_p^st, J) (B, J, k_p)
        if self.history_encoder is None:
            return f_p
        return torch.cat([self.history_encoder(history), f_p], -1)       # F_x (B, J, k_x) first

    def denoise(self, x_noisy, f_px, i):
        """eq:denoising_coord_rotation, eq:denoising_overview: J_pred = f_J(J_noisy, F_px, e_i, e_J), then
        R_pred = f_R(R_noisy, J_pred, F_px, e_i, e_J); X_pred = [J_pred; R_pred].
        x_noisy (B, J, 9), f_px (B, J, k_px), i a number or (B,) -> (B, J, 9)."""
        e = embeddings(torch.as_tensor(i, device=x_noisy.device).expand(len(x_noisy)), self.cfg.J)   # (B, J, 6)
        if self.cfg.joint_denoiser:                                       # ablation (f)
            return self.denoiser_X(x_noisy, self.denoiser_X.keys(f_px), e)
        j_pred = self.denoiser_J(x_noisy[..., :3], self.denoiser_J.keys(f_px), e)
        r_pred = self.denoiser_R(x_noisy[..., 3:], self.denoiser_R.keys(torch.cat([j_pred, f_px], -1)), e)
        return torch.cat([j_pred, r_pred], -1)

    def factors(self):
        """The factorized perturbation treats J and R apart (subsubsec:method_noise_perturbation)."""
        return [slice(0, 9)] if self.cfg.joint_denoiser else [slice(0, 3), slice(3, 9)]

    def perturb(self, x_gt, i, generator=None):
        """Perturb_DM (eq:diffusion_perturb) or Perturb_OT-CFM of x_gt (B, J, 9) at levels i (B,). For OT-CFM
        the noise Z_0 is OT-paired with the batch's poses, J and R apart: (Z_0, Z_I) ~ pi(eps, X^gt)."""
        eps = torch.randn(x_gt.shape, generator=generator, device=x_gt.device)
        if self.cfg.generative == "dm":
            return dm_perturb(x_gt, self.abar[i].view(-1, 1, 1), eps)
        z0 = torch.randn(x_gt.shape, generator=generator, device=x_gt.device)
        for g in self.factors():
            z0[..., g] = z0[ot_pair(z0[..., g].flatten(1), x_gt[..., g].flatten(1))][..., g]
        return cfm_perturb(z0, x_gt, (i.float() / self.cfg.I).view(-1, 1, 1), self.cfg.sigma, eps)

    def loss(self, points, history, target, generator=None, rows=None, check_finite=True):
        """alg:algorithm_train: F_px, then i ~ Uniform, X_i = Perturb(X_gt, i), X_pred_i = denoise, eq:loss_fn.

        The paper draws i uniformly from [0, I] (train_i_closed). Otherwise we draw the levels the sampler
        visits: DM i in {1..I} (i = 0 is the clean pose, abar_0 = 1), OT-CFM i in {0..I-1} (i = I is the pose).
        rows (a slice, None: all): the rows whose mean loss this call computes. The draws and the OT plan are
        the whole batch's, so K data-parallel processes that each take 1/K of a batch give the one-process
        loss of that batch (train.py under torchrun). Returns a scalar."""
        cfg = self.cfg
        points, history, target = self.check_inputs(points, history, target, check_finite)
        rows = slice(None) if rows is None else rows
        B = len(target)
        turn = cfg.heading_jitter * torch.randn(B, generator=generator, device=target.device)   # the frame's error
        points, history, Rz = to_heading_frame(cfg, points, history, turn)
        target = target if Rz is None else rotate_pose(target, Rz)
        f_px = self.encode(points[rows], history[rows])                  # (b, J, k_px)
        if cfg.regression:
            return pose_loss(self.denoise(torch.zeros_like(target[rows]), f_px, 0), target[rows])
        lo, hi = (0, cfg.I + 1) if cfg.train_i_closed else ((1, cfg.I + 1) if cfg.generative == "dm" else (0, cfg.I))
        i = torch.randint(lo, hi, (B,), generator=generator, device=target.device)
        x_noisy = self.perturb(target, i, generator)                      # (B, J, 9)
        return pose_loss(self.denoise(x_noisy[rows], f_px, i[rows]), target[rows])

    def forward(self, *args, **kwargs):
        """`loss`: DistributedDataParallel runs a module's forward, so under torchrun train.py calls the loss so."""
        return self.loss(*args, **kwargs)

    @torch.inference_mode()
    def sample(self, points, history, method=None, generator=None, steps=None):
        """alg:algorithm_inference (DM) and eq:cfm_inference_perturb (OT-CFM): X_pred (B, J, 9) from noise.

        F_px once; then the J chain to its end, then the R chain, whose denoiser at level i reads the J chain's
        J_pred_i (eq:rotation_attn); ablation (f) has one chain for X. `denoising_chain` is the loop of each.
        steps in [1, I] (None: I): DM takes a DDIM subsequence of the levels, OT-CFM t = k / steps.
        The noise is drawn window by window (`window_noise`), so a window's prediction depends on the
        generator and on its place in the batch only, except with "literal_batch_ot", whose noise is paired
        over the batch. A non-finite prediction (inputs far outside metres) is a ValueError, not NaN poses."""
        cfg = self.cfg
        method, steps = method or cfg.generative, cfg.I if steps is None else steps
        if method not in ("dm", "cfm"):
            raise ValueError(f"method must be 'dm' or 'cfm', got {method!r}")
        if isinstance(steps, bool) or not isinstance(steps, int) or not 1 <= steps <= cfg.I:
            raise ValueError(f"steps must be an integer in [1, I={cfg.I}], got {steps!r}")
        inputs, history, _ = self.check_inputs(points, history)
        points, history, Rz = to_heading_frame(cfg, inputs, history)
        f_px = self.encode(points, history)                               # (B, J, k_px)
        B = len(f_px)
        if cfg.regression:
            x = self.denoise(torch.zeros(B, cfg.J, 9, device=f_px.device), f_px, 0)
        else:
            # X_I (DM) or X_0 (OT-CFM), then per step: DM one noise; literal OT-CFM (eps, Z_0) but at the end
            n = 1 + steps if method == "dm" else 1 if cfg.cfm_sampler == "euler" else 2 * steps - 1
            noise = window_noise(B, n, cfg.J, generator, f_px.device)    # (n, B, J, 9)
            levels = (torch.linspace(cfg.I, 0, steps + 1).round().long().tolist() if method == "dm"
                      else [k * cfg.I / steps for k in range(steps)] + [cfg.I])
            if cfg.joint_denoiser:
                x = self.denoising_chain(self.denoiser_X, self.denoiser_X.keys(f_px), noise, levels, method)[-1]
            else:
                j_preds = self.denoising_chain(self.denoiser_J, self.denoiser_J.keys(f_px), noise[..., :3], levels, method)
                r_keys = self.denoiser_R.keys(torch.cat([j_preds, f_px.expand(steps, -1, -1, -1)], -1))   # (S, B, J, d)
                r_preds = self.denoising_chain(self.denoiser_R, r_keys, noise[..., 3:], levels, method)
                x = torch.cat([j_preds[-1], r_preds[-1]], -1)
        if not torch.isfinite(x).all():
            raise ValueError(f"non-finite prediction: the input points reach {inputs.abs().max().item():.3g} m; "
                             "the model expects metres, clouds centred per frame of about 1 m")
        return x if Rz is None else rotate_pose(x, Rz.transpose(1, 2))

    def denoising_chain(self, denoiser, keys, noise, levels, method):
        """One loop of alg:algorithm_inference: from x = noise[0], at each level i_k the prediction
        pred_k = denoiser(x, keys_k, e_{i_k}), then the step to level i_{k+1}:
        DM:     ddim_step (eq:dm_inference_perturb_coord, _rotation) with noise[k+1];
        OT-CFM: "literal"  x = Perturb_OT-CFM(pred_k, i_{k+1}) (eq:cfm_inference_perturb) with fresh
                           eps = noise[2k+1] and Z_0 = noise[2k+2], the OT plan of one window being that pair;
                "literal_batch_ot" the same with Z_0 OT-paired with the batch's pred_k (`ot_pair`);
                "euler"    x + (t' - t) (pred_k - x) / (1 - t), the ODE step with the noise kept.
        keys: `Denoiser.keys` of the context, (B, J, d) for every level or (S, B, J, d) one per level. The output
        is the last prediction (DM: abar_0 = 1 makes the last step return it). -> (S, B, J, d_x) predictions."""
        cfg, x, preds = self.cfg, noise[0], []
        B, abar = len(x), self.abar.tolist()
        e = embeddings(torch.tensor(levels[:-1], dtype=torch.float32, device=x.device), cfg.J)   # (S, J, 6)
        for k, i in enumerate(levels[:-1]):
            preds.append(denoiser(x, keys if keys.dim() == 3 else keys[k], e[k].expand(B, -1, -1)))
            pred, nxt = preds[-1], levels[k + 1]
            if method == "dm":
                x = ddim_step(x, pred, abar[i], abar[nxt], cfg.eta, noise[k + 1])
            elif cfg.cfm_sampler == "euler":
                x = x + (nxt - i) / (cfg.I - i) * (pred - x)
            elif k < len(levels) - 2:                                     # the last level returns pred
                eps, z0 = noise[2 * k + 1], noise[2 * k + 2]
                if cfg.cfm_sampler == "literal_batch_ot":
                    z0 = z0[ot_pair(z0.flatten(1), pred.flatten(1))]
                x = cfm_perturb(z0, pred, nxt / cfg.I, cfg.sigma, eps)
        return torch.stack(preds)


def window_noise(B, n, J, generator, device):
    """n draws of N(0, I) (J, 9) for each of B windows, (n, B, J, 9). Window b's draws are one call after
    windows 0..b-1's, so they depend on the generator and on b only, not on B (in one (B, J, 9) call a row's
    values can change with B)."""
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


def to_heading_frame(cfg, points, history, turn=None):
    """heading_frame: turn the clouds (B, T, N, 3) and the history (B, T-1, J, 9) about z by R_z(-psi), psi the
    heading of the last history pose's root (`heading_rotation`), so that the model always sees the body
    facing one way; `sample` turns its prediction back. Returns points, history, R_z (None when off). Why: a
    subject's heading is uniform over 360 degrees in the world frame, which a small model learns slowly. In a
    rollout the heading comes from the model's own last prediction, so training passes a random turn
    (B,) (N(0, heading_jitter^2)) of the frame, clouds and poses together. Ablation (e) turns it off as well,
    since the angle is read from the history that (e) must not see."""
    if not cfg.heading_frame or cfg.no_pose_point:
        return points, history, None
    Rz = heading_rotation(history[:, -1, 0, 3:], turn)                  # (B, 3, 3)
    return points @ Rz.transpose(1, 2)[:, None], rotate_pose(history, Rz), Rz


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
        self.sa1 = mlp(6, 64, 128, last_act=True)                         # per point of a ball: [xyz - centre; xyz]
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
    forward = Point2Pose.forward

    def encode(self, points, history):
        """The condition c (B, 2 d) from P (B, T, N, 3) and the previous pose X_(t-1) = history[:, -1]."""
        cfg = self.cfg
        B, T, N, _ = points.shape
        flat = points.reshape(B * T, N, 3)
        centres = gather_points(flat, farthest_point_sample(flat, min(cfg.G, N)))      # (BT, G, 3)
        ball = gather_points(flat, ball_query(centres, flat, cfg.sa_radius, cfg.sa_nsample))  # (BT, G, ns, 3)
        h = self.sa1(torch.cat([(ball - centres[:, :, None]) / cfg.sa_radius, ball], -1))    # (BT, G, ns, 128)
        h = torch.cat([maxpool(h, 2), centres], -1)                                     # (BT, G, 131)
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
        eps = torch.randn((len(target), self.cfg.z_dim), generator=generator, device=target.device)[rows]
        points, history, target = points[rows], history[rows], target[rows]
        c = self.encode(points, history)
        mu_q, logvar_q = self.gaussian(self.posterior, torch.cat([self.target_enc(target.flatten(1)), c], -1))
        mu_p, logvar_p = self.gaussian(self.prior, c)
        x_pred = self.generate(mu_q + (0.5 * logvar_q).exp() * eps, c)
        rec = (x_pred - target).square().sum((-2, -1)).mean() / self.cfg.J
        return rec, gaussian_kl(mu_q, logvar_q, mu_p, logvar_p)

    def loss(self, points, history, target, generator=None, rows=None, check_finite=True):
        """L = reconstruction + beta KL (the negative ELBO with a weighted KL). Returns a scalar."""
        rec, kl = self.terms(points, history, target, generator, rows, check_finite)
        return rec + self.cfg.beta * kl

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
    """Rebuild a Point2PoseConfig from a checkpoint's dict; ValueError names the first bad field. Fields of
    experiments that have left the code are accepted at their 'off' value (how such a file trained)."""
    names = {f.name for f in fields(Point2PoseConfig)}
    d = dict(d)
    for k, off in (("history_residual", "none"), ("joint_cloud", False), ("history_rollout_k", 0)):
        v = d.pop(k, off)
        if v != off:
            raise ValueError(f"checkpoint trained with {k}={v!r}, which this code no longer has")
    unknown, missing = sorted(set(d) - names), sorted(names - set(d))
    if unknown or missing:
        raise ValueError(f"checkpoint from another config: unknown fields {unknown}, missing fields {missing}")
    return Point2PoseConfig(**{k: tuple(v) if k == "parents" else v for k, v in d.items()})


def save_checkpoint(path, ckpt):
    """torch.save to path.tmp, then os.replace: a crash never leaves a torn checkpoint. A failed write (a full
    disk) removes the temporary file, keeps the previous checkpoint and raises CheckpointError."""
    tmp = path + ".tmp"
    try:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        torch.save(ckpt, tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError, KeyboardInterrupt) as e:  # torch's zip writer reports a full disk as RuntimeError
        if os.path.exists(tmp):
            os.remove(tmp)
        if isinstance(e, KeyboardInterrupt):
            raise
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise CheckpointError(f"could not write {path} ({first}); the previous checkpoints are kept") from None


def load_checkpoint(path, device="cpu"):
    """Read a Point2Pose checkpoint and rebuild its model from its own config -> (model, cfg, ckpt).

    CheckpointError (one line) for a missing, truncated, foreign or mismatched file. torch.load(weights_only=True)
    only rebuilds tensors and plain containers, so a file crafted to run code when unpickled is refused before
    anything runs."""
    if not os.path.isfile(path):
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a crafted pickle, a truncated zip, a text file, an empty file...
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        why = ("refused to unpickle (not plain tensors and containers, nothing was run)"
               if isinstance(e, pickle.UnpicklingError) else "not a readable torch checkpoint (truncated or corrupt?)")
        raise CheckpointError(f"{path}: {why}: {first}")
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
    pose out, the model's own predictions as the pose history. The one code path of rollouts.

    step(points) with points (n, 3), any n >= 1: `sample_cloud` to N points, centre it on its centroid, keep
    the last T clouds, and run model.sample on the window with the last T-1 poses as the history. The
    first T-1 frames after reset fill the window: their poses are the initial history's (reset(pose), or
    N(0, I) drawn from generator, as sample.py --init noise starts).
    batch = B streams advance together: step then takes a list of B clouds (or a (B, n, 3) tensor) and returns
    (B, J, 9) poses and (B, 3) centres; `streams` (indices) advances only those. frames: the window T1 <= T;
    n_points: the N the clouds are sampled to (default: the model's N)."""

    def __init__(self, model, method=None, steps=None, generator=None, batch=1, frames=None, n_points=None):
        cfg = model.cfg
        self.model, self.generator, self.B = model, generator, batch
        self.movin = isinstance(model, Movin)
        self.method = method or ("movin" if self.movin else cfg.generative)
        self.steps = steps
        self.T, self.N = frames or cfg.T, n_points or cfg.N
        if self.method not in (("movin",) if self.movin else ("dm", "cfm")):
            raise ValueError(f"method must be 'dm' or 'cfm' (a MOVIN model: None), got {self.method!r}")
        if not self.movin and (isinstance(steps, bool) or steps is not None and not (isinstance(steps, int) and 1 <= steps <= cfg.I)):
            raise ValueError(f"steps must be an integer in [1, I={cfg.I}], got {steps!r}")
        if not 2 <= self.T <= cfg.T:
            raise ValueError(f"frames must be in [2, T={cfg.T}], got {self.T}")
        if self.N < max(cfg.G, cfg.M):
            raise ValueError(f"n_points={self.N} is below the patches' max(G, M) = {max(cfg.G, cfg.M)}")
        if not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch must be an integer >= 1, got {batch!r}")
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
            p = next(self.model.parameters())
            self.history = pose.to(p.device, p.dtype).clone()

    def centred(self, clouds):
        """Raw clouds (a list of (n, 3)) -> the model's N points each, centred (b, N, 3), and the centres (b, 3)."""
        p = next(self.model.parameters())
        out = []
        for c in clouds:
            if not torch.is_tensor(c) or not c.is_floating_point() or c.dim() != 2 or c.shape[1] != 3 or len(c) < 1:
                raise ValueError(f"each cloud must be a floating-point (n, 3) tensor with n >= 1, got "
                                 f"{tuple(getattr(c, 'shape', ()))} {getattr(c, 'dtype', type(c).__name__)}")
            if not torch.isfinite(c).all():
                raise ValueError("points contains NaN or inf values")
            out.append(sample_cloud(c.to(p.device, p.dtype), self.N, self.generator))
        P = torch.stack(out)                                              # (b, N, 3)
        centre = P.mean(1)                                                # (b, 3)
        return P - centre[:, None], centre

    @torch.inference_mode()
    def step(self, points, streams=None):
        """One frame: points (n, 3) -> (pose (J, 9), centre (3,)); or B clouds (a list or (B, n, 3)), or as many
        as `streams` lists, -> ((b, J, 9), (b, 3)). The pose is in the world frame's orientation, root-relative;
        the centre is the shift that took the cloud to the model's frame."""
        m, T = self.model, self.T
        single = torch.is_tensor(points) and points.dim() == 2
        clouds = [points] if single else list(points)
        idx = torch.arange(self.B) if streams is None else torch.as_tensor(streams, dtype=torch.long).flatten()
        if len(clouds) != len(idx) or len(idx.unique()) != len(idx) or (len(idx) and (idx.min() < 0 or idx.max() >= self.B)):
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
