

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
        if d.pop(k, off) != off:
            raise ValueError(f"checkpoint trained with {k}={d.get(k)!r}, which this code no longer has")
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
