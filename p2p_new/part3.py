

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
            return self.denoiser_X(x_noisy, f_px, e)
        j_pred = self.denoiser_J(x_noisy[..., :3], f_px, e)
        r_pred = self.denoiser_R(x_noisy[..., 3:], torch.cat([j_pred, f_px], -1), e)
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

    @torch.no_grad()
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
                x = self.denoising_chain(self.denoiser_X, [f_px] * steps, noise, levels, method)[-1]
            else:
                j_preds = self.denoising_chain(self.denoiser_J, [f_px] * steps, noise[..., :3], levels, method)
                r_ctx = [torch.cat([j, f_px], -1) for j in j_preds]      # [J_pred_i; F_px] per level
                r_preds = self.denoising_chain(self.denoiser_R, r_ctx, noise[..., 3:], levels, method)
                x = torch.cat([j_preds[-1], r_preds[-1]], -1)
        if not torch.isfinite(x).all():
            raise ValueError(f"non-finite prediction: the input points reach {inputs.abs().max().item():.3g} m; "
                             "the model expects metres, clouds centred per frame of about 1 m")
        return x if Rz is None else rotate_pose(x, Rz.transpose(1, 2))

    def denoising_chain(self, denoiser, contexts, noise, levels, method):
        """One loop of alg:algorithm_inference: from x = noise[0], at each level i_k the prediction
        pred_k = denoiser(x, contexts[k], e_{i_k}), then the step to level i_{k+1}:
        DM:     ddim_step (eq:dm_inference_perturb_coord, _rotation) with noise[k+1];
        OT-CFM: "literal"  x = Perturb_OT-CFM(pred_k, i_{k+1}) (eq:cfm_inference_perturb) with fresh
                           eps = noise[2k+1] and Z_0 = noise[2k+2], the OT plan of one window being that pair;
                "literal_batch_ot" the same with Z_0 OT-paired with the batch's pred_k (`ot_pair`);
                "euler"    x + (t' - t) (pred_k - x) / (1 - t), the ODE step with the noise kept.
        The output is the last prediction (DM: abar_0 = 1 makes the last step return it). -> [pred_k]."""
        cfg, x, preds = self.cfg, noise[0], []
        for k, i in enumerate(levels[:-1]):
            e = embeddings(torch.full((len(x),), float(i), device=x.device), cfg.J)   # (B, J, 6)
            preds.append(denoiser(x, contexts[k], e))
            pred, nxt = preds[-1], levels[k + 1]
            if method == "dm":
                x = ddim_step(x, pred, self.abar[i], self.abar[nxt], cfg.eta, noise[k + 1])
            elif cfg.cfm_sampler == "euler":
                x = x + (nxt - i) / (cfg.I - i) * (pred - x)
            elif k < len(levels) - 2:                                     # the last level returns pred
                eps, z0 = noise[2 * k + 1], noise[2 * k + 2]
                if cfg.cfm_sampler == "literal_batch_ot":
                    z0 = z0[ot_pair(z0.flatten(1), pred.flatten(1))]
                x = cfm_perturb(z0, pred, nxt / cfg.I, cfg.sigma, eps)
        return preds


def window_noise(B, n, J, generator, device):
    """n draws of N(0, I) (J, 9) for each of B windows, (n, B, J, 9). Window b's draws are one call after
    windows 0..b-1's, so they depend on the generator and on b only, not on B (in one (B, J, 9) call a row's
    values can change with B)."""
    return torch.stack([torch.randn(n, J, 9, generator=generator, device=device) for _ in range(B)], 1)
