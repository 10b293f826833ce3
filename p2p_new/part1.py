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
    idx = torch.zeros(B, n, dtype=torch.long, device=points.device)
    dist = torch.full((B, N), float("inf"), dtype=points.dtype, device=points.device)
    rows = torch.arange(B, device=points.device)
    for k in range(1, n):
        d = (points - points[rows, idx[:, k - 1]][:, None]).square().sum(-1)   # (B, N) to the last centre
        dist = torch.minimum(dist, d)
        idx[:, k] = dist.argmax(-1)                                        # first maximal index on ties
    return idx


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
    amax's backward spreads over ties and costs about 10x more on the CPU."""
    return x.max(dim)[0]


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
