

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
        self.local2 = mlp(128, 64, last_act=True)                         # per point, [h; max over the patch]
        self.local3 = nn.Linear(64, cfg.k1)                               # after the max: per patch
        self.sa1 = mlp(6, 32, 64, last_act=True)                          # PointNet++ SA: [xyz - centre; xyz]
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
            h = self.local2(torch.cat([h, maxpool(h, 2)[:, :, None].expand_as(h)], -1))   # (B, G, M, 64)
            feats.append(self.local3(maxpool(h, 2)))                      # F_local (B, G, k1)
        if not cfg.no_global:
            ball = gather_points(points, ball_query(centres, points, r, cfg.sa_nsample))   # (B, G, nsample, 3)
            h = self.sa1(torch.cat([(ball - centres[:, :, None]) / r, ball], -1))          # (B, G, nsample, 64)
            h = torch.cat([maxpool(h, 2), centres], -1)                   # (B, G, 67)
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

    def forward(self, x_noisy, ctx, e):                                 # (B, J, d_x), (B, J, d_ctx), (B, J, 6)
        h = self.f_q(torch.cat([x_noisy, e], -1)) + self.pos             # Q's input (B, J, d)
        c = self.f_k(ctx) + self.pos                                      # K = V's input (B, J, d)
        for block in self.blocks:
            h = block(h, c)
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
    abar_i, abar_prev = torch.as_tensor(abar_i, dtype=x_i.dtype), torch.as_tensor(abar_prev, dtype=x_i.dtype)
    eps_i = (x_i - abar_i.sqrt() * x0_pred) / (1 - abar_i).sqrt()
    sigma = eta * ((1 - abar_prev) * (abar_prev - abar_i) / (abar_prev * (1 - abar_i))).clamp(min=0).sqrt()
    return abar_prev.sqrt() * x0_pred + (1 - abar_prev - sigma ** 2).clamp(min=0).sqrt() * eps_i + sigma * noise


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
