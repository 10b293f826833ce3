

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

    @torch.no_grad()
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
