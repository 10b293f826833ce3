"""
Evaluate Point2Pose checkpoints on the test split (toy subjects 43-46, never used for training or for choosing
the checkpoint): MPJPE (mm), PA-MPJPE (after Procrustes alignment, not in the paper) and angular error (deg),
overall and per action family, beside two trivial baselines on the same frames (repeat the last history frame;
constant-velocity extrapolation 2 x_{t-1} - x_{t-2}), so the reader sees what the cloud adds. On the toy data it
then prints the two generalisation protocols (seen vs unseen action families, fixed sensor 0 vs novel sensor
poses) and tracking, the live-capture case: rollouts from noise on the test split and on the long split's 10 s
chained takes, with their drift (last 3 s against first 3 s), error per second and per motion.

    python sample.py --ckpt out/best.pt                                  # GT history (tab:cmp_baselines)
    python sample.py --ckpt out/best.pt --history ar --infer-frames 3    # own predictions (tab:cmp_baselines_ar)
    python sample.py --ckpt out/best.pt --history ar --init noise        # no initial pose (tab:cmp_lack_prior)
    python sample.py --ckpt out/best.pt --split val --history ar --init noise   # the same on val, to choose settings
    python sample.py --ckpt out/best.pt --points 32                      # novel sensor (tab:cmp_novel_sensor)
    python sample.py --ckpt out/best.pt --noise 0.01                     # noisy clouds (tab:cmp_noisy)
    python sample.py --ckpt out/best.pt --tables                         # all one-checkpoint tables
    python sample.py --ckpt out/best.pt --tables --baseline-ckpt runs/movin/best.pt   # with MOVIN's rows
    python sample.py --ckpt out/best.pt --plot pred.png --gif seq.gif --json metrics.json
    python sample.py --ckpt out/best.pt --baseline-ckpt runs/movin/best.pt --gif seq.gif --plot-drift drift.png
    python sample.py --table ablation runs/abl_*/ --plot-tables assets/  # tab:ablation from finished runs
    python sample.py --table cmp_baselines runs/cfm_s0 runs/cfm_s1 runs/dm_s0 runs/dm_s1 runs/movin_s0
    python sample.py --bench --threads 1 [--ckpt out/best.pt]            # streaming fps (DM and OT-CFM, or the checkpoint's)

--history ar runs every test sequence autoregressively from its first T-1 ground-truth poses (or from
N(0, I) noise with --init noise) through Point2PoseTracker; the baselines run from the same initial frames,
and the drift line compares each sequence's mean error over its last 30 predicted frames with its first 30.

--table K RUN... evaluates finished runs (each RUN a `python train.py --out RUN` folder holding best.pt, or a
checkpoint file) into table K (TABLES). Runs whose configs differ only in their seed are the seeds of one row,
printed as mean (range) over them; rows are labelled by the config fields that differ from the reference row,
Ours: the row with no ablation switched on whose config is nearest to the cpu preset (or to its run's preset),
and every other row is a tie with it (the seed ranges overlap), better or worse. A run that cannot be read,
or whose data or skeleton differs from the others', or that is no row of K (its config differs from Ours in a
field that K's rows do not compare, ROW_FIELDS), is one `error: RUN: ...` line and left out (exit 1).
Checkpoints are read with torch.load(weights_only=True) and carry their config and run (data) options.

Outputs are written atomically (a temporary file, then a rename): a crash, a full disk or Ctrl-C (one line of what
was saved, exit code 130) never leaves a torn file. An existing output is kept unless --overwrite is given, and an
output that is also an input (a checkpoint, a run, the test data) is refused.
"""

import argparse
import collections
import dataclasses
import json
import math
import os
import sys

import torch

import data
from point2pose import (CheckpointError, Point2PoseConfig, Point2PoseTracker, build_model, config_to_dict,
                        load_checkpoint, mpjpe, pose_errors, sample_cloud)

NAMES = {"dm": "Point2Pose_DM", "cfm": "Point2Pose_OT-CFM", "movin": "MOVIN"}   # the paper's names
# Mirrors train.PRESETS["cpu"], train.py's default (sample.py does not import train.py): the model of --bench
# without --ckpt, and the config the reference row of a --table is nearest to.
CPU_PRESET = dict(lr=3e-4, epochs=7, rotation_residual=False, history_noise_p=0.1, history_jitter=0.01,
                  history_turn_p=0.4, history_self_p=0.5, train_i_closed=False, heading_frame=True,
                  heading_jitter=0.3)
# The ablations' row names (field, value): (e) also drops the heading frame, which reads its angle from the
# history (to_heading_frame); "Ours w/o heading frame" (not in the paper) isolates that part.
ABLATIONS = {("no_global", True): "(a) w/o global feature", ("no_local", True): "(b) w/o local feature",
             ("no_temporal_attn", True): "(c) w/o temporal attention",
             ("no_spatial_attn", True): "(d) w/o spatial attention",
             ("no_pose_point", True): "(e) w/o pose-point feature encoder",
             ("joint_denoiser", True): "(f) w/o factorized denoiser", ("heading_frame", False): "Ours w/o heading frame",
             ("pc_last_frame_only", True): "only T=1 for PC encoder",
             ("regression", True): "regression (no generative process)"}
SWITCHES = ("no_global", "no_local", "no_temporal_attn", "no_spatial_attn", "no_pose_point", "joint_denoiser",
            "pc_last_frame_only", "regression")  # on in an ablation row, off in Ours
SPARSE_T1 = {256: 3, 128: 2, 64: 3}  # tab:cmp_sparse's inference window T1 for each N (T = 4 -> T1); others: 3


def process(cfg):
    """The NAMES key of a config: its generative process, or "movin" for the MOVIN baseline."""
    return "movin" if cfg.model == "movin" else cfg.generative


def die(msg):
    """A bad flag or checkpoint: one line, exit code 2."""
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def fail(msg):
    """Data or an output that cannot be used: one line, exit code 1."""
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(1)


_DATASETS = {}  # the test sets loaded so far, shared by the checkpoints of a table


def test_set(args, run, T, N, split="test"):
    """A split of a checkpoint's data ("test", or the toy's "novel_sensor"), unless --dataset / --data-size /
    --gpc say otherwise; a malformed npz or sequences shorter than T is one line."""
    key = (args.dataset or run.get("dataset", "toy"), split, T, N, args.data_size or run.get("data_size", "default"),
           run.get("views", 1), args.data_root, run.get("gpc", False) if args.gpc is None else args.gpc)
    if key not in _DATASETS:
        spec, split, T, N, size, views, root, gpc = key
        paths = {os.path.realpath(p) for p in spec[4:].split(",")} if spec.startswith("npz:") else set()
        for flag, out in outputs(args):  # the data a checkpoint names, too
            if os.path.realpath(out) in paths:
                die(f"{flag} {out} is also an input (the test data, --dataset {spec}); choose another name")
        try:
            _DATASETS[key] = data.make_dataset(spec, split, T, N, size=size, views=views, root=root, gpc=gpc)
        except ValueError as e:
            fail(str(e))
    return _DATASETS[key]


def outputs(args):
    """(flag, path) of every file the flags write: --json, --plot, --gif, --plot-drift, and --plot-tables's
    DIR/table_K.png for each table K asked."""
    out = [(f, p) for f, p in (("--json", args.json), ("--plot", args.plot), ("--gif", args.gif),
                               ("--plot-drift", args.plot_drift)) if p]
    if args.plot_tables:
        kinds = ONE_CHECKPOINT if args.tables else args.table
        out += [("--plot-tables", os.path.join(args.plot_tables, f"table_{k}.png")) for k in kinds]
    return out


def inputs(args):
    """(flag, path) of the files the flags name to read: the checkpoints, the runs and --dataset's npz files."""
    ins = [(f, p) for f, p in (("--ckpt", args.ckpt), ("--baseline-ckpt", args.baseline_ckpt)) if p]
    for run in args.runs:
        ins += [("RUN", run)] + ([("RUN", os.path.join(run, "best.pt"))] if os.path.isdir(run) else [])
    if args.dataset and args.dataset.startswith("npz:"):
        ins += [("--dataset", p) for p in args.dataset[4:].split(",")]
    return ins


def check_outputs(args):
    """Every output can be written and may be: not a folder, not an input, not an existing file without
    --overwrite, not named twice, in a writable folder. Checked before the evaluation runs, not after."""
    out = outputs(args)
    problem = data.same_outputs(out) or next(filter(None, (data.output_problem(p, f, inputs(args), args.overwrite)
                                                           for f, p in out)), None)
    if problem:
        die(problem)


# -----------------------------------------------------------------------------
# test sequences and the evaluation protocols


def load_sequences(ds, noise=0.0, seed=0, max_seqs=None):
    """Whole held-out sequences: points (F, N, 3) centred per frame (+ N(0, noise^2) per coordinate), pose (F, J, 9)."""
    if max_seqs is not None and max_seqs < 1:
        raise ValueError(f"max_seqs must be None (all) or >= 1, got {max_seqs}")
    ks = list(range(ds.num_sequences))
    if max_seqs is not None and max_seqs < len(ks):  # evenly spread, so every action keeps a few sequences
        ks = sorted({round(v) for v in torch.linspace(0, len(ks) - 1, max_seqs).tolist()})
    if not (math.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be a finite std >= 0 (metres), got {noise}")
    g = torch.Generator().manual_seed(seed)
    seqs = []
    for k in ks:
        s = ds.sequence(k)
        points = torch.as_tensor(s["points"]).float()  # (F, N, 3)
        if noise > 0:
            points = points + noise * torch.randn(points.shape, generator=g)
        seqs.append({"k": k, "points": points, "pose": torch.as_tensor(s["pose"]).float(),
                     "action": s["action"], "name": s.get("name", str(k)), "motion": s.get("motion"),
                     **{key: torch.as_tensor(s[key]).float() for key in ("center", "root") if key in s}})
    return seqs


def start_sequences(seqs, T, history, init, seed):
    """Give each sequence of at least T frames its history s["hist"] (ground truth, or N(0, I) for the first T-1
    frames with init noise in rollouts) and return the ground truth and both baselines of its frames t >= T-1.
    With gt history the baselines read the true previous frames; in rollouts they extrapolate from the same
    initial frames (iterating 2 x_{t-1} - x_{t-2} from x_{T-3}, x_{T-2} is the straight line below)."""
    g_init = torch.Generator().manual_seed(seed + 1)
    out = {k: [] for k in ("gt", "repeat_last", "const_vel", "seq", "t")}
    for si, s in enumerate(seqs):
        pose = s["pose"]
        F = len(pose)
        if F < T:
            continue
        s["hist"] = pose.clone()
        if init == "noise" and history == "ar":
            s["hist"][:T - 1] = torch.randn((T - 1, *pose.shape[1:]), generator=g_init)
        t = torch.arange(T - 1, F)
        if history == "gt":
            out["repeat_last"].append(pose[t - 1])
            out["const_vel"].append(2 * pose[t - 1] - pose[(t - 2).clamp(min=0)])  # T = 2: no velocity at t = 1
        else:
            x0, x1 = s["hist"][max(T - 3, 0)], s["hist"][T - 2]  # T = 2: one initial frame, zero velocity
            out["repeat_last"].append(x1.expand(len(t), *x1.shape))
            out["const_vel"].append(x1 + (t - (T - 2)).float().view(-1, 1, 1) * (x1 - x0))
        out["gt"].append(pose[t])
        out["seq"].append(torch.full((len(t),), si))
        out["t"].append(t)
    return {k: torch.cat(v) for k, v in out.items()}


def predict_windows(model, valid, T1, g, chunk, device, progress, **kw):
    """GT history: every window of every sequence, `chunk` windows per model.sample call; (E, J, 9)."""
    T = model.cfg.T
    windows = [(s, t) for s in valid for t in range(T - 1, len(s["pose"]))]
    preds = []
    for a in range(0, len(windows), chunk):
        w = windows[a:a + chunk]
        P = torch.stack([s["points"][t - T1 + 1:t + 1] for s, t in w]).to(device)  # (B, T1, N, 3)
        X = torch.stack([s["hist"][t - T1 + 1:t] for s, t in w]).to(device)        # (B, T1-1, J, 9)
        preds.append(model.sample(P, X, generator=g, **kw).cpu())
        progress.update(len(w))
    return torch.cat(preds)


def roll_out(model, valid, T1, g, chunk, progress, method=None, steps=None):
    """Own predictions as history: one Point2PoseTracker stream per sequence, `chunk` streams per tracker, all
    advanced frame by frame; each prediction is written into s["hist"], the next window's history. (E, J, 9)."""
    T = model.cfg.T
    trackers = []
    for a in range(0, len(valid), chunk):
        batch = valid[a:a + chunk]
        tr = Point2PoseTracker(model, method=method, steps=steps, generator=g, batch=len(batch), frames=T1,
                               n_points=batch[0]["points"].shape[1])
        tr.reset(torch.stack([s["hist"][T - T1:T - 1] for s in batch]))
        for t in range(T - T1, T - 1):  # the initial frames fill the window
            tr.step([s["points"][t] for s in batch])
        trackers.append((tr, batch))
    for t in range(T - 1, max(len(s["pose"]) for s in valid)):
        for tr, batch in trackers:
            k = [b for b, s in enumerate(batch) if len(s["pose"]) > t]
            if k:
                x, _ = tr.step([batch[b]["points"][t] for b in k], streams=k)
                for b, xs in zip(k, x.cpu()):
                    batch[b]["hist"][t] = xs
            progress.update(len(k))
    return torch.cat([s["hist"][T - 1:] for s in valid])


@torch.no_grad()
def evaluate(model, seqs, history="gt", init="gt", T1=None, steps=None, method=None, seed=0, chunk=256,
             device="cpu", label="eval"):
    """Predict every frame t >= T-1 of every sequence; the first T-1 frames are the initial history.

    history "gt": window t sees points[t-T1+1..t] and ground-truth poses[t-T1+1..t-1] (tab:cmp_baselines).
    history "ar": the poses are the model's own earlier predictions, all sequences advanced together
    frame by frame (tab:cmp_baselines_ar). T1 <= T is the inference window ("T=4 -> T=3"); the same
    frames are evaluated for every T1. Returns a dict of (E, J, 9) pred / gt / baselines and (E,) seq, t.
    """
    T = model.cfg.T
    T1 = T1 or T
    g = torch.Generator(device).manual_seed(seed)
    res = start_sequences(seqs, T, history, init, seed)
    valid = [s for s in seqs if "hist" in s]
    progress = data.Progress(len(res["t"]), label)
    model.eval()
    if history == "gt":
        res["pred"] = predict_windows(model, valid, T1, g, chunk, device, progress, method=method, steps=steps)
    else:
        res["pred"] = roll_out(model, valid, T1, g, chunk, progress, method=method, steps=steps)
    progress.close()
    for s in valid:
        del s["hist"]
    return res


def frame_errors(pred, gt):
    """(E,) MPJPE of each evaluated frame in mm: pred, gt (E, J, >= 3) root-relative joints first."""
    return 1000 * (pred[..., :3] - gt[..., :3]).norm(dim=-1).mean(-1)


def pa_mpjpe(pred, gt):
    """MPJPE after Procrustes alignment (PA-MPJPE; not in the paper), in mm: each predicted frame (E, J, 3) is first
    moved onto its ground truth by the rotation, scale and translation that fit it best (the closed form of Umeyama
    1991), so that what is left is the error of the pose, not of its placement, heading or size."""
    p, g = pred.double(), gt.double()
    p, g = p - p.mean(-2, keepdim=True), g - g.mean(-2, keepdim=True)
    U, S, Vh = torch.linalg.svd(p.transpose(-1, -2) @ g)         # (E, 3, 3): p^T g = U S V^T
    d = torch.ones_like(S)
    d[:, -1] = torch.sign(torch.linalg.det(Vh.transpose(-1, -2) @ U.transpose(-1, -2)))   # no reflection
    R = Vh.transpose(-1, -2) @ (d[:, :, None] * U.transpose(-1, -2))   # g ~ s R p
    s = (S * d).sum(-1) / p.pow(2).sum((-2, -1)).clamp(min=1e-12)
    aligned = s[:, None, None] * p @ R.transpose(-1, -2)
    return float(1000 * (aligned - g).norm(dim=-1).mean())


def errors(pred, gt):
    """The paper's two numbers for poses (E, J, 9) (point2pose.pose_errors) and PA-MPJPE beside them."""
    return {**pose_errors(pred, gt), "pa_mpjpe": pa_mpjpe(pred[..., :3], gt[..., :3])}


def drift(res, span=30):
    """Rollouts: the mean MPJPE over the first and the last `span` predicted frames of each sequence."""
    seq, first, last = res["seq"], [], []
    e = frame_errors(res["pred"], res["gt"])
    for i in seq.unique().tolist():
        m = seq == i  # frames of a sequence are stored in time order
        first.append(float(e[m][:span].mean()))
        last.append(float(e[m][-span:].mean()))
    ratios = [b / max(a, 1e-9) for a, b in zip(first, last)]
    return {"span_frames": span, "first_mpjpe": sum(first) / len(first), "last_mpjpe": sum(last) / len(last),
            "ratio": sum(last) / max(sum(first), 1e-9), "worst_sequence_ratio": max(ratios),
            "shortest_sequence_frames": min(int((seq == i).sum()) for i in seq.unique().tolist())}


def summarize(res, seqs, history, span=30):
    """Overall and per-action (family) numbers for the model and both baselines, per motion where a sequence chains
    several (data.make_chain: each frame's own motion); for ar, the drift of each sequence over `span` frames."""
    gt, seq = res["gt"], res["seq"]
    out = {"frames": len(gt), "sequences": len(seq.unique()),
           "overall": {m: errors(res[m], gt) for m in ("pred", "repeat_last", "const_vel")}}
    actions = [seqs[i]["action"] for i in seq.tolist()]
    motions = [str(seqs[i]["motion"][t]) if "motion" in seqs[i] else a
               for i, t, a in zip(seq.tolist(), res["t"].tolist(), actions)]
    for key, labels in (("per_action", actions), ("per_motion", motions)):
        if key == "per_motion" and motions == actions:
            continue
        out[key] = {}
        for a in sorted(set(labels)):
            mask = torch.tensor([x == a for x in labels])
            out[key][a] = {m: errors(res[m][mask], gt[mask]) for m in ("pred", "repeat_last", "const_vel")}
    if history == "ar":
        out["drift"] = drift(res, span)
    return out


def print_summary(s, name, desc):
    print(f"{name} on {desc}: {s['sequences']} sequences, {s['frames']} frames")
    rows = (("pred", name), ("repeat_last", "repeat last frame"), ("const_vel", "constant velocity"))
    print(f"  {'method':<28}{'MPJPE (mm)':>12}{'PA-MPJPE (mm)':>15}{'Ang. Err (deg)':>16}")
    for key, label in rows:
        v = s["overall"][key]
        print(f"  {label:<28}{v['mpjpe']:>12.2f}{v['pa_mpjpe']:>15.2f}{v['angular']:>16.2f}")
    for key, what in (("per_action", "family"), ("per_motion", "motion")):
        if key not in s:
            continue
        w = max([33] + [len(a) + 1 for a in s[key]])                 # an npz file's action names may be long
        print(f"  per {what} (MPJPE / PA-MPJPE mm / Ang. Err deg):  {'model':>{w - 25}}{'repeat last':>23}"
              f"{'const. vel.':>23}")
        for a, v in s[key].items():
            cells = "".join(f" {v[k]['mpjpe']:>8.1f} /{v[k]['pa_mpjpe']:>5.1f} /{v[k]['angular']:>5.1f}" for k, _ in rows)
            print(f"    {a:<{w}}{cells}")
    if "drift" in s:
        d, n = s["drift"], s["drift"]["span_frames"]
        print(f"  drift: mean MPJPE over the first {n} predicted frames {d['first_mpjpe']:.1f} mm, over the last {n} "
              f"{d['last_mpjpe']:.1f} mm, ratio {d['ratio']:.2f} (worst sequence {d['worst_sequence_ratio']:.2f})"
              + (f"; the two spans overlap: the shortest sequence has {d['shortest_sequence_frames']} predicted frames"
                 if d["shortest_sequence_frames"] < 2 * n else ""))


Protocol = collections.namedtuple("Protocol", "history init T1 N noise split", defaults=("gt", None, None, 0.0, "test"))


class Evaluator:
    """One checkpoint and its runs of the protocols (history, init, T1, N, noise, split), each run once: the
    summary, predictions and sequences are kept (keep=False: the summary only, for the tables of many runs)."""

    def __init__(self, path, model, cfg, ckpt, args, device, keep=True, tag=""):
        self.path, self.model, self.cfg, self.ckpt, self.args, self.device = path, model, cfg, ckpt, args, device
        self.run, self.keep, self.tag, self.cache = ckpt.get("run", {}), keep, tag, {}
        self.spec = args.dataset or self.run.get("dataset", "toy")      # the data evaluated: --dataset or the run's
        self.toy = self.spec == "toy"                                      # the toy world and its splits
        self.method = process(cfg) if cfg.model == "movin" else args.method or cfg.generative
        self.steps = None if cfg.model == "movin" else args.steps   # MOVIN samples in one pass

    def dataset(self, N, split="test"):
        ds, cfg = test_set(self.args, self.run, self.cfg.T, N, split), self.cfg
        if (ds.J, tuple(ds.parents)) != (cfg.J, tuple(cfg.parents)):
            die(f"{self.path}: another skeleton: the checkpoint's has J={cfg.J} joints, the data's J={ds.J} "
                f"(parents {list(ds.parents)}); evaluate it on data of its own skeleton")
        return ds

    def __call__(self, history="gt", init="gt", T1=None, N=None, noise=0.0, split="test", tag=None):
        """(summary, res, seqs) of one protocol; T1 and N default to the checkpoint's T and N; tag starts the
        progress line (default: the evaluator's)."""
        p = Protocol(history, init, T1 or self.cfg.T, N or self.cfg.N, noise, split)
        if p not in self.cache:
            seqs = load_sequences(self.dataset(p.N, split), noise, self.args.seed, self.args.max_seqs)
            label = f"{self.tag if tag is None else tag}{split}: {history} history, init {init}, T={self.cfg.T}->{p.T1}, N={p.N}, noise {noise:g}"
            try:
                res = evaluate(self.model, seqs, history, init, p.T1, self.steps, self.method, self.args.seed,
                               device=self.device, label=label)
            except ValueError as e:  # the model's one line for inputs it cannot take (a non-finite prediction)
                fail(f"{self.path}: {e}")
            out = (summarize(res, seqs, history, LONG_SPAN if split == "long" else 30), res, seqs)
            self.cache[p] = out if self.keep else (out[0], None, None)
            return out
        return self.cache[p]

    def overall(self, p, key="pred"):
        """{"mpjpe", "angular"} of the model (or a trivial baseline, key) under Protocol p."""
        return self(**p._asdict())[0]["overall"][key]


# -----------------------------------------------------------------------------
# the generalisation protocols of the toy world


def subset_metrics(res, seqs, keep):
    """Model and baseline numbers over the evaluated frames of the sequences for which keep(seq) is true."""
    mask = torch.tensor([bool(keep(seqs[i])) for i in res["seq"].tolist()])
    if not mask.any():
        return None
    return {"frames": int(mask.sum()), "sequences": len(res["seq"][mask].unique()),
            **{m: errors(res[m][mask], res["gt"][mask]) for m in ("pred", "repeat_last", "const_vel")}}


def generalisation(ev, history="gt", T1=None):
    """The two generalisation protocols of the toy world, on one history mode:
    seen vs unseen action families (data.UNSEEN_ACTIONS: never in training or validation), on the test split;
    fixed sensor 0 vs novel sensors (data.NOVEL_AZIMUTH, tripod height: no training take used such a pose), on
    the same takes (the novel_sensor split holds subject 43's test takes).
    The gap is the ratio of the two MPJPEs. Returns a dict, or None for data without these splits."""
    if not ev.toy:
        return None
    _, res, seqs = ev(history, T1=T1)
    _, res_n, seqs_n = ev(history, T1=T1, split="novel_sensor")
    novel_names = {s["name"] for s in seqs_n}
    out = {**seen_and_unseen(res, seqs), "fixed_sensor": subset_metrics(res, seqs, lambda s: s["name"] in novel_names),
           "novel_sensor": subset_metrics(res_n, seqs_n, lambda s: True)}
    if out["novel_sensor"] and out["fixed_sensor"]:
        out["gap_novel_sensor"] = out["novel_sensor"]["pred"]["mpjpe"] / out["fixed_sensor"]["pred"]["mpjpe"]
    return out


def seen_and_unseen(res, seqs):
    """The evaluated frames of the seen and of the unseen families (data.UNSEEN_ACTIONS), and where both have
    frames their gap, the ratio of their MPJPEs ("gap_unseen")."""
    out = {"seen": subset_metrics(res, seqs, lambda s: s["action"] not in data.UNSEEN_ACTIONS),
           "unseen": subset_metrics(res, seqs, lambda s: s["action"] in data.UNSEEN_ACTIONS)}
    if out["seen"] and out["unseen"]:
        out["gap_unseen"] = out["unseen"]["pred"]["mpjpe"] / out["seen"]["pred"]["mpjpe"]
    return out


LONG_SPAN = 3 * data.FPS_HZ  # the long split's drift compares its last 3 s with its first 3 s


def tracking(ev, T1=None):
    """The live-capture case (not in the paper): rollouts from noise (own predictions as history, the first T-1
    poses N(0, I)) on the test split, seen against unseen families, and on the long split's 10 s chained takes:
    their error against the test split's, the drift (last 3 s against first 3 s), the error in each second and per
    motion. Returns a dict, or None for data without the long split."""
    if not ev.toy:
        return None
    s_test, res, seqs = ev("ar", "noise", T1)
    s_long, res_l, _ = ev("ar", "noise", T1, split="long")
    fam = seen_and_unseen(res, seqs)
    e, sec = frame_errors(res_l["pred"], res_l["gt"]), res_l["t"] // data.FPS_HZ
    test, long = s_test["overall"]["pred"], s_long["overall"]["pred"]
    return {"test": test, **fam, "gap_unseen": fam.get("gap_unseen"),
            "long": s_long, "long_vs_test": long["mpjpe"] / test["mpjpe"],
            "per_second_mpjpe": [float(e[sec == k].mean()) for k in sec.unique().tolist()]}


def print_tracking(tr, name):
    print(f"\ntracking ({name}, rollouts from noise: own predictions as history, the first T-1 poses N(0, I))")
    print(f"  {'frames':<46}{'MPJPE (mm)':>12}{'PA-MPJPE':>10}{'Ang. Err':>10}{'ratio':>8}")
    d = tr["long"]["drift"]
    rows = (("test split", tr["test"], None), ("  seen families", tr["seen"] and tr["seen"]["pred"], None),
            ("  unseen families (gap: unseen / seen)", tr["unseen"] and tr["unseen"]["pred"], tr["gap_unseen"]),
            (f"long split, {tr['long']['sequences']} chained takes (/ test)", tr["long"]["overall"]["pred"],
             tr["long_vs_test"]),
            ("  its first 3 s", {"mpjpe": d["first_mpjpe"]}, None),
            ("  its last 3 s (/ first 3 s)", {"mpjpe": d["last_mpjpe"]}, d["ratio"]))
    for label, v, ratio in rows:
        if v is not None:
            print(f"  {label:<46}{v['mpjpe']:>12.2f}" + "".join(f"{v[k]:>10.2f}" if k in v else " " * 10
                                                             for k in ("pa_mpjpe", "angular"))
                  + (f"{ratio:>8.2f}" if ratio else ""))
    print("  long split, MPJPE in each second (mm): " + " ".join(f"{v:.0f}" for v in tr["per_second_mpjpe"]))
    print("  long split per motion (MPJPE / PA-MPJPE mm / Ang. Err deg):")
    for a, v in tr["long"]["per_motion"].items():
        print(f"    {a:<33}{v['pred']['mpjpe']:>8.1f} /{v['pred']['pa_mpjpe']:>6.1f} /{v['pred']['angular']:>5.1f}")


def print_generalisation(g, name, history):
    print(f"\ngeneralisation ({name}, {history} history; gap = MPJPE ratio)")
    print(f"  {'frames':<46}{'MPJPE (mm)':>12}{'PA-MPJPE':>10}{'Ang. Err':>10}{'repeat last':>13}{'gap':>7}")
    rows = (("seen", "seen families (train and val have them)"), ("unseen", "unseen families " + ", ".join(
        a.split("_")[0] for a in data.UNSEEN_ACTIONS)), ("fixed_sensor", "fixed sensor 0, the same takes"),
            ("novel_sensor", "novel sensors (azimuth band, tripod height)"))
    for key, label in rows:
        v = g[key]
        if v is None:
            continue
        gap = g.get(f"gap_{key}")
        print(f"  {label[:45]:<46}{v['pred']['mpjpe']:>12.2f}{v['pred']['pa_mpjpe']:>10.2f}{v['pred']['angular']:>10.2f}"
              f"{v['repeat_last']['mpjpe']:>13.2f}" + (f"{gap:>7.2f}" if gap else ""))


# -----------------------------------------------------------------------------
# the paper's tables: each a list of sections (one protocol kind each), each section a function
# cfg, args -> [(label, Protocol)], the rows of one checkpoint's config


def _arrow(cfg, T1):
    return f"T={cfg.T} -> T={T1}"


def _short(cfg):
    """The one-checkpoint tables' windows "T=4 -> T=3" and "T=4 -> T=2"."""
    return max(2, cfg.T - 1), max(2, cfg.T - 2)


def _gt_rows(cfg, args):
    return [("", Protocol("gt", "gt", cfg.T, cfg.N))]


def _baselines_ar_rows(cfg, args):  # MOVIN at its own T: the paper shortens the window for Point2Pose only
    T1s = [cfg.T] if cfg.model == "movin" else list(dict.fromkeys(_short(cfg)))
    return [("" if cfg.model == "movin" else _arrow(cfg, t), Protocol("ar", "gt", t, cfg.N)) for t in T1s]


def _lack_prior_rows(cfg, args):
    t = _short(cfg)[0]
    return [(f"Start from {w}, {_arrow(cfg, t)}", Protocol("ar", init, t, cfg.N)) for w, init in (("GT", "gt"), ("noise", "noise"))]


def _noisy_rows(cfg, args):
    t1, t0 = _short(cfg)
    return [(f"{_arrow(cfg, t)}, sigma = {s:.2f}", Protocol("ar", "gt", t, cfg.N, s)) for t, s in ((t1, 0.0), (t0, 0.01), (t0, 0.04))]


def _novel_sensor_rows(cfg, args):
    t = _short(cfg)[0]
    Ns = [cfg.N] + [n for n in (128, 64, 32) if max(cfg.G, cfg.M) <= n < cfg.N]
    return [(f"{_arrow(cfg, t)}, N={cfg.N}" + (f" -> N={n}" if n != cfg.N else ""), Protocol("ar", "gt", t, n)) for n in Ns]


def _noise_rows(split):
    """Live capture: rollouts from N(0, I) at the model's own T, on split."""
    return lambda cfg, args: [("", Protocol("ar", "noise", cfg.T, cfg.N, 0.0, split))]


def _ar_rows(paper_T1, with_N=False):
    """Own predictions at the paper's window paper_T1(cfg) (--infer-frames overrides it), at most T."""
    def rows(cfg, args):
        t = min(cfg.T, args.infer_frames or paper_T1(cfg))
        return [(_arrow(cfg, t) + (f", N={cfg.N}" if with_N else ""), Protocol("ar", "gt", t, cfg.N))]
    return rows


# movin: takes MOVIN rows; trivial: baselines; recipes: a row is a model + its preset, free in every field
Table = collections.namedtuple("Table", "title sections movin trivial recipes", defaults=(False,))
GT, AR = "GT poses as previous frames", "own predictions as previous frames"
TABLES = {
    "cmp_baselines": Table(f"tab:cmp_baselines ({GT})", [("", _gt_rows)], True, True),
    "cmp_baselines_ar": Table(f"tab:cmp_baselines_ar ({AR})", [("", _baselines_ar_rows)], True, True),
    "cmp_lack_prior": Table("tab:cmp_lack_prior (initial pose from GT or from N(0, I))", [("", _lack_prior_rows)], False, False),
    "cmp_noisy": Table("tab:cmp_noisy (Gaussian noise on every cloud), {name}", [("", _noisy_rows)], False, False),
    "cmp_novel_sensor": Table("tab:cmp_novel_sensor (trained with N, tested with fewer), {name}",
                              [("", _novel_sensor_rows)], False, False),
    "ablation": Table(f"tab:ablation ({GT})", [("", _gt_rows)], False, False),
    "supp_ablation": Table(f"tab:supp_ablation ({AR})", [("", _ar_rows(lambda cfg: 3))], False, False),
    "t": Table("tab:cmp_t ({name}, trained with window T, own predictions)", [("", _ar_rows(lambda cfg: 3))], False, False),
    "sparse": Table("tab:cmp_sparse ({name}, trained and tested with N points, own predictions, the paper's T1 per N)",
                    [("", _ar_rows(lambda cfg: SPARSE_T1.get(cfg.N, 3), with_N=True))], False, False),
    "main": Table("both presets and MOVIN, each as its preset trains it", [(GT, _gt_rows), ("rollouts from noise",
                  _noise_rows("test")), ("the long split's 10 s takes, rollouts from noise", _noise_rows("long"))],
                  True, False, True),
    "additions": Table("the cpu preset's additions to the paper's model ({name})",
                       [(GT, _gt_rows), (AR, _ar_rows(lambda cfg: cfg.T))], False, False),
}
ONE_CHECKPOINT = ("cmp_baselines", "cmp_baselines_ar", "cmp_lack_prior", "cmp_noisy", "cmp_novel_sensor")  # --tables
# The config fields in which the rows of a table may differ from Ours, the seed aside (MOVIN rows differ from the
# first MOVIN row in none); a run that differs in another field is no row of that table: its comparison would mix
# two changes. The tables not named: the seeds of one config.
PROCESS_FIELDS = ("generative", "schedule", "eta", "sigma")
ROW_FIELDS = {"cmp_baselines": PROCESS_FIELDS, "cmp_baselines_ar": PROCESS_FIELDS, "t": ("T",), "sparse": ("N", "G", "M"),
              "ablation": SWITCHES + ("heading_frame",), "supp_ablation": SWITCHES + ("heading_frame",),
              "additions": tuple(CPU_PRESET) + ("history_self_p",)}


def load_runs(paths, args, device):
    """Evaluators of the RUNs (RUN/best.pt, or a checkpoint file), in the order given; a run that cannot be read,
    or whose data or skeleton differs from most runs', is one `error: RUN: ...` line and left out.
    -> (evaluators, the number left out)."""
    evs, bad, seen = [], 0, set()
    for p in paths:
        path = os.path.join(p, "best.pt") if os.path.isdir(p) else p
        if os.path.realpath(path) in seen:  # a run named twice (RUN and RUN/best.pt) is one run
            continue
        seen.add(os.path.realpath(path))
        try:
            model, cfg, ckpt = load_checkpoint(path, device)
        except CheckpointError as e:
            msg, bad = str(e), bad + 1
            print(f"error: {p}: {msg[len(path) + 2:] if msg.startswith(path + ': ') else msg}", file=sys.stderr)
            continue
        check_method(args, cfg, path, table=True)
        evs.append(Evaluator(p, model, cfg, ckpt, args, device, keep=False))
    keys = [data_key(ev) for ev in evs]
    common = collections.Counter(keys).most_common(1)[0][0] if keys else None
    for ev, key in zip(list(evs), keys):
        if key != common:
            diff = ", ".join(f"{n} {a!r} (others: {b!r})" for n, a, b in zip(DATA_KEYS, key, common) if a != b)
            print(f"error: {ev.path}: trained on other data than the other runs: {diff}", file=sys.stderr)
            evs.remove(ev)
            bad += 1
    return evs, bad


DATA_KEYS = ("dataset", "data_size", "views", "gpc", "J", "parents")


def data_key(ev):
    """What must be the same for every run of a table: the data it is evaluated on and its skeleton."""
    a, r = ev.args, ev.run
    return (a.dataset or r.get("dataset", "toy"), a.data_size or r.get("data_size", "default"), r.get("views", 1),
            r.get("gpc", False) if a.gpc is None else a.gpc, ev.cfg.J, tuple(ev.cfg.parents))


def group_runs(evs):
    """The rows: lists of the runs of one config (runs that differ only in their seed), in first-seen order."""
    groups = {}
    for ev in evs:
        groups.setdefault(json.dumps(config_to_dict(ev.cfg), sort_keys=True), []).append(ev)
    return list(groups.values())


def _distance(cfg, preset):
    base = Point2PoseConfig(**preset)
    return sum(getattr(cfg, f.name) != getattr(base, f.name) for f in dataclasses.fields(cfg))


def reference(groups):
    """The index of Ours: no ablation switched on (and not MOVIN), a run of the cpu preset before one of the paper's,
    then the fewest fields that differ from the cpu preset or from its run's preset ("paper": Point2PoseConfig());
    the first such row on a tie."""
    def key(k):
        cfg, preset = groups[k][0].cfg, groups[k][0].run.get("preset")
        presets = [CPU_PRESET] + ([{}] if preset == "paper" else [])
        return (cfg.model == "movin", sum(bool(getattr(cfg, f)) for f in SWITCHES), preset == "paper",
                min(_distance(cfg, p) for p in presets))
    return min(range(len(groups)), key=key)


def _describe(field, value):
    text = "custom" if isinstance(value, tuple) else f"{value:g}" if isinstance(value, float) else value
    tag = field if value is True else f"{field}={text}"
    return f"{ABLATIONS[field, value]} ({tag})" if (field, value) in ABLATIONS else tag


def group_labels(groups, ref):
    """A label per row: "NAME (Ours)" for the reference; else the paper's name where the process differs, then
    the fields that differ from Ours (a MOVIN row: from the first MOVIN row)."""
    ours, labels = groups[ref][0].cfg, []
    first = {}
    for g in groups:
        first.setdefault(g[0].cfg.model, g[0].cfg)
    for k, g in enumerate(groups):
        cfg = g[0].cfg
        if k == ref:
            labels.append(f"{NAMES[process(cfg)]} (Ours)")
            continue
        base = ours if cfg.model == ours.model else first[cfg.model]
        parts = [_describe(f.name, getattr(cfg, f.name)) for f in dataclasses.fields(cfg)
                 if f.name not in ("model", "generative") and getattr(cfg, f.name) != getattr(base, f.name)]
        head = [NAMES[process(cfg)]] if process(cfg) != process(ours) or not parts else []
        labels.append(", ".join(head + parts))
    return labels


def table_cells(kind, groups, args):
    """(section, row index, variant index, protocol label, Protocol) of every model cell of table `kind`; on npz
    data, none on the toy's other splits (the main table's long split)."""
    for section, rows in TABLES[kind].sections:
        for gi, g in enumerate(groups):
            for vi, (label, p) in enumerate(rows(g[0].cfg, args)):
                if g[0].toy or p.split == "test":
                    yield section, gi, vi, label, p


def seed_stats(values):
    """Mean, range and count of one row's numbers over its seeds; None for no seeds."""
    return {"mean": sum(values) / len(values), "lo": min(values), "hi": max(values), "n": len(values)} if values else None


def versus(row, ours):
    """'tie' where the two seed ranges overlap, else 'better' (a lower MPJPE) or 'worse'; '' without numbers."""
    if row is None or ours is None:
        return ""
    if row["lo"] <= ours["hi"] and ours["lo"] <= row["hi"]:
        return "tie"
    return "better" if row["mean"] < ours["mean"] else "worse"


def seed_row(label, evs, p, key="pred"):
    """One table row: the numbers of every run (seed) of a config under Protocol p, and their mean and range."""
    runs = [{"run": ev.path, "seed": ev.run.get("seed", 0), **ev.overall(p, key)} for ev in evs]
    return {"label": label, "protocol": p._asdict(), "runs": runs,
            **{m: seed_stats([r[m] for r in runs]) for m in ("mpjpe", "pa_mpjpe", "angular")}}


def make_table(kind, groups, ref, args):
    """Table `kind` from the evaluations done: {"title", "sections": [{"title", "rows"}]}, each row with its seeds'
    numbers, mean and range, and its verdict against the Ours row of the same variant ("vs_ours")."""
    labels, sections = group_labels(groups, ref), {}
    if TABLES[kind].recipes:
        labels = [f"{NAMES[process(g[0].cfg)]}, {g[0].run.get('preset', 'cpu')} preset" + (" (Ours)" if k == ref else "")
                  for k, g in enumerate(groups)]
    for section, gi, vi, label, p in table_cells(kind, groups, args):
        s = sections.setdefault(section, {"title": section, "trivial": [], "rows": [], "ours": {}})
        row = seed_row(labels[gi] + (f": {label}" if label else ""), groups[gi], p)
        s["rows"].append((gi, vi, row))
        if gi == ref:
            s["ours"][vi] = row["mpjpe"]
            if TABLES[kind].trivial and vi == 0:
                s["trivial"] = [seed_row(name, groups[gi], p, key) for key, name in
                                (("repeat_last", "repeat last frame"), ("const_vel", "constant velocity"))]
    out = []
    for s in sections.values():
        for r in s["trivial"]:
            r["vs_ours"] = versus(r["mpjpe"], s["ours"].get(0))
        for gi, vi, r in s["rows"]:
            r["vs_ours"] = "Ours" if gi == ref else versus(r["mpjpe"], s["ours"].get(vi))
        out.append({"title": s["title"], "rows": s["trivial"] + [r for _, _, r in s["rows"]]})
    return {"title": table_title(kind, groups[ref][0]), "sections": out}


def table_title(kind, ours):
    """The table's title, with the reference's name and data."""
    where = "toy MVPose3D" if ours.toy else ours.spec
    title = TABLES[kind].title.format(name=NAMES[ours.method]) + f", {where}"
    if kind == "cmp_lack_prior":
        p = ours.cfg.history_noise_p
        title += (f"; Ours trained with {p:.0%} of its histories replaced by N(0, I), the start-from-noise input" if p
                  else "; Ours trained without noise histories (history_noise_p = 0), as the paper")
    return title


def print_seed_table(title, rows):
    width = max([len(r["label"]) for r in rows] + [24]) + 2
    seeds = sorted({r2["seed"] for r in rows for r2 in r["runs"]})
    several = any(r["mpjpe"]["n"] > 1 for r in rows)

    def cell(s):
        return f"{s['mean']:.2f}" + (f" ({s['lo']:.2f}-{s['hi']:.2f})" if s["lo"] != s["hi"] else "")

    print(f"\n{title}" + (f"; mean (range) over seeds {' '.join(map(str, seeds))}" if several else ""))
    print(f"  {'Method':<{width}}{'MPJPE (mm)':>24}{'PA-MPJPE (mm)':>24}{'Ang. Err (deg)':>24}{'seeds':>7}  vs Ours")
    for r in rows:
        print(f"  {r['label']:<{width}}{cell(r['mpjpe']):>24}{cell(r['pa_mpjpe']):>24}{cell(r['angular']):>24}"
              f"{r['mpjpe']['n']:>7}  {r['vs_ours']}")


def misfit(kind, groups, ref, k):
    """The fields ('name=value (Ours: value)') in which row k's config differs from the row it is read against (Ours;
    a MOVIN row beside Point2Pose: the first MOVIN row) outside ROW_FIELDS[kind]; [] for a row of table kind."""
    if TABLES[kind].recipes:
        return []
    ours, cfg = groups[ref][0].cfg, groups[k][0].cfg
    base = ours if cfg.model == ours.model else next(g[0].cfg for g in groups if g[0].cfg.model == cfg.model)
    free, name = (ROW_FIELDS.get(kind, ()), "Ours") if cfg.model == ours.model else ((), "the first MOVIN row")
    return [f"{f.name}={getattr(cfg, f.name)!r} ({name}: {getattr(base, f.name)!r})" for f in dataclasses.fields(cfg)
            if f.name not in free and getattr(cfg, f.name) != getattr(base, f.name)]


def drop_misfits(kind, groups, ref, strict):
    """The rows of table kind without those that are none of its rows (`misfit`), and Ours' index among them; each run
    left out is one `error: RUN: ...` line (strict: the one table asked), else one note for the table.
    -> (rows, Ours' index, the number of runs refused)."""
    bad = {k: fields for k in range(len(groups)) if (fields := misfit(kind, groups, ref, k))}
    rows = f"whose rows differ from Ours ({groups[ref][0].path}) in " + (
        f"{', '.join(ROW_FIELDS[kind])} only" if kind in ROW_FIELDS else "nothing but the seed")
    for k, fields in bad.items():
        for ev in groups[k] if strict else ():
            print(f"error: {ev.path}: not a row of {kind}, {rows}: {', '.join(fields)}", file=sys.stderr)
    if bad and not strict:
        print(f"note: {kind} leaves out {' '.join(ev.path for k in bad for ev in groups[k])}, not rows of {kind}, "
              f"{rows}", file=sys.stderr)
    keep = [k for k in range(len(groups)) if k not in bad]
    return [groups[k] for k in keep], keep.index(ref), sum(len(groups[k]) for k in bad) if strict else 0


def table_layout(kinds, evs, ref_ev=None):
    """{kind: (rows as lists of runs, index of Ours)} for the tables that have rows, and the number of runs refused;
    MOVIN runs join only the tables with a MOVIN row, and a run joins only the tables it is a row of (`misfit`).
    ref_ev: the run of Ours (default: `reference`)."""
    layout, refused = {}, 0
    for kind in kinds:
        members = [ev for ev in evs if TABLES[kind].movin or ev.cfg.model != "movin"]
        if len(kinds) == 1 and len(members) < len(evs):
            print(f"note: MOVIN runs are not rows of {kind}: {' '.join(ev.path for ev in evs if ev not in members)}",
                  file=sys.stderr)
        if members:
            groups = group_runs(members)
            ref = next(k for k, g in enumerate(groups) if ref_ev in g) if ref_ev in members else reference(groups)
            groups, ref, n = drop_misfits(kind, groups, ref, strict=len(kinds) == 1)
            layout[kind], refused = (groups, ref), refused + n
    return layout, refused


def tables(kinds, evs, args, ref_ev=None):
    """Evaluate every run under every protocol that the tables `kinds` need (each once), then print and return
    the tables {kind: table} and the number of runs refused as rows (`table_layout`)."""
    layout, refused = table_layout(kinds, evs, ref_ev)
    if not layout:
        fail(f"no run can be a row of {', '.join(kinds)} (MOVIN runs join cmp_baselines and cmp_baselines_ar only)")
    todo = list(dict.fromkeys((ev, p) for kind, (groups, _) in layout.items()
                              for _, gi, _, _, p in table_cells(kind, groups, args) for ev in groups[gi]))
    for i, (ev, p) in enumerate(todo, 1):
        ev(**p._asdict(), tag=f"[{i}/{len(todo)}] {ev.path}: ")
    out = {}
    for kind, (groups, ref) in layout.items():
        out[kind] = make_table(kind, groups, ref, args)
        for s in out[kind]["sections"]:
            print_seed_table(out[kind]["title"] + (f", {s['title']}" if s["title"] else ""), s["rows"])
    return out, refused


def plot_tables(folder, report):
    """--plot-tables: FOLDER/table_K.png for each table, a panel of bars per section, the seed range as error bars."""
    for k, t in report.items():
        panels = {s["title"] or k: [(r["label"], r["mpjpe"]["mean"], r["mpjpe"]["lo"], r["mpjpe"]["hi"],
                                     r["vs_ours"] == "Ours") for r in s["rows"]] for s in t["sections"]}
        path = os.path.join(folder, f"table_{k}.png")
        try:
            data.save_table_bars(path, t["title"], panels)
        except data.WriteError as e:
            fail(str(e))
        print(f"saved {path}")


# -----------------------------------------------------------------------------
# --bench: streaming autoregressive inference from the raw cloud, and batched throughput


def bench_stream(model, method, raw, pose, warm, device):
    """Seconds of each Point2PoseTracker.step of one stream (B = 1) after T-1+warm untimed frames."""
    T = model.cfg.T
    g = torch.Generator(device).manual_seed(0)
    tracker = Point2PoseTracker(model, method=method, generator=g)
    tracker.reset(pose[:T - 1])  # the initial history: ground truth
    for f in range(T - 1 + warm):
        tracker.step(raw[f])
    frames = iter(raw[T - 1 + warm:])
    return data.time_call(lambda: tracker.step(next(frames)), device, min_time=0, min_runs=len(raw) - T + 1 - warm,
                          warmup=0)


@torch.inference_mode()
def bench(model, ds, frames, device, batch=64):
    """One stream (B = 1) through Point2PoseTracker: per frame the raw world-frame cloud in (sample_cloud to N,
    centring), the encoders and I denoiser calls, the pose out; frames per second end to end, and apart the
    milliseconds of sample_cloud on the same clouds. Then B windows at once through model.sample. Times are
    `data.bench_clock`'s: CPU time on the CPU."""
    cfg, T, N = model.cfg, model.cfg.T, model.cfg.N
    model.eval()
    pose = torch.as_tensor(ds.sequence(0)["pose"]).float().to(device)
    F = min(len(pose), T - 1 + frames)
    warm = 2 if F - T + 1 > 2 else 0  # predicted frames not timed
    n = F - T + 1 - warm
    raw = [torch.as_tensor(ds.raw_cloud(0, f)).float().to(device) for f in range(F)]  # (n_f, 3) world frame
    g = torch.Generator(device).manual_seed(0)
    fps_ms = 1e3 * data.median(data.time_call(lambda: [sample_cloud(c, N, g) for c in raw[T - 1 + warm:]], device,
                                              min_time=0.2)) / n
    print(f"bench: B=1, T={T}, N={N}, I={cfg.I}, {n} timed frames of test sequence 0 (raw clouds of "
          f"{min(map(len, raw))}-{max(map(len, raw))} points, after {warm} warm-up), device {device}, "
          f"{torch.get_num_threads()} threads")
    out = {}
    for method in ("movin",) if cfg.model == "movin" else (cfg.generative,):
        t_all = sum(bench_stream(model, method, raw, pose, warm, device))
        P = torch.randn(batch, T, N, 3, generator=g, device=device) * 0.3
        X = pose[:T - 1].expand(batch, -1, -1, -1).contiguous()
        tb = data.median(data.time_call(lambda: model.sample(P, X, method=method, generator=g), device, min_time=0,
                                        min_runs=1))
        o = out[method] = {"stream_fps": n / t_all, "ms_per_frame": 1e3 * t_all / n, "sample_cloud_ms_per_frame": fps_ms,
                           "batched_frames_per_s": batch / tb, "batch": batch}
        print(f"  {NAMES[method]:<18} stream: {o['stream_fps']:.1f} frames/s ({o['ms_per_frame']:.1f} ms/frame, of which "
              f"sample_cloud {fps_ms:.1f} ms) | batched B={batch}: {o['batched_frames_per_s']:.1f} frames/s")
    return out


# -----------------------------------------------------------------------------
# plots


def _offset(s, gt, ts):
    """(F', 1, 3) shift from root-relative joints to the centred cloud: root - centroid when the sequence
    gives its world root ("root"), else (drawing only) the one that puts the GT joints' mean on the centroid."""
    if "root" in s and "center" in s:
        return (s["root"][ts] - s["center"][ts])[:, None]
    return -gt.mean(-2, keepdim=True)


def drift_curve(res, key):
    """--plot-drift: for each frame index t, key's MPJPE at t (mm) over the test sequences: (t, mean, q25, q75)."""
    e, t = frame_errors(res[key], res["gt"]), res["t"]
    ts = t.unique()  # sorted; a longer sequence adds frames the shorter ones lack
    q = torch.stack([torch.quantile(e[t == k], torch.tensor([0.25, 0.75])) for k in ts])  # (F, 2)
    return ts.numpy(), torch.stack([e[t == k].mean() for k in ts]).numpy(), q[:, 0].numpy(), q[:, 1].numpy()


def draw_grid(path, res, seqs, parents, n=8):
    """--plot: a grid of n frames spread over the sequences, prediction against ground truth over the cloud."""
    frames = []
    for i in sorted({round(v) for v in torch.linspace(0, len(res["gt"]) - 1, n).tolist()}):
        s, t = seqs[int(res["seq"][i])], int(res["t"][i])
        err = mpjpe(res["pred"][i, :, :3], res["gt"][i, :, :3])
        off = _offset(s, res["gt"][i:i + 1, :, :3], [t])[0]
        frames.append({"points": s["points"][t].numpy(), "pred": (res["pred"][i, :, :3] + off).numpy(),
                       "gt": (res["gt"][i, :, :3] + off).numpy(), "title": f"{s['action']} t={t}: {err:.0f} mm"})
    data.save_prediction_png(path, frames, parents)
    print(f"saved {path}")


def draw_gif(path, res, seqs, parents, name, baseline=None):
    """--gif: the first evaluated sequence, beside the baseline's predictions (baseline = (name, res, seqs) of
    --baseline-ckpt) on the frames both predict."""
    s = seqs[int(res["seq"][0])]
    runs = ([baseline] if baseline else []) + [(name, res, seqs)]
    rows = []
    for _, r, sq in runs:  # the rows of sequence s in each model's results (each has its own copy of the set)
        k = next((i for i, x in enumerate(sq) if x["name"] == s["name"]), -1)
        rows.append(torch.nonzero(r["seq"] == k).flatten())
    t = sorted(set.intersection(*(set(r["t"][m].tolist()) for (_, r, _), m in zip(runs, rows))))
    if not t:
        fail(f"--gif: the baseline predicts no frame of {s['name']} that the model predicts")
    rows = [m[torch.isin(r["t"][m], torch.tensor(t))] for (_, r, _), m in zip(runs, rows)]  # time order
    gt = res["gt"][rows[-1]][..., :3]
    off = _offset(s, gt, t)
    preds = {(nm if baseline else ""): (r["pred"][m][..., :3] + off).numpy() for (nm, r, _), m in zip(runs, rows)}
    data.save_side_by_side_gif(path, [s["points"][k].numpy() for k in t], preds, (gt + off).numpy(), parents)
    print(f"saved {path} ({len(t)} frames of {s['name']}" + (f"; {' | '.join(preds)})" if baseline else ")"))


def plot_drift(ev, baseline, args):
    """--plot-drift: the rollout error of the model, of --baseline-ckpt (at its own T) and of the two trivial
    baselines (not from noise) against frame index; the curves for --json."""
    T1 = args.infer_frames or ev.cfg.T
    _, res, _ = ev("ar", args.init, T1, args.points, args.noise, args.split)
    curves = {f"{NAMES[ev.method]} (T={ev.cfg.T} -> T={T1})": drift_curve(res, "pred")}
    if baseline is not None:
        curves[f"{NAMES[baseline.method]} (T={baseline.cfg.T})"] = drift_curve(
            baseline("ar", args.init, None, None, args.noise, args.split)[1], "pred")
    if args.init != "noise":  # from noise the trivial baselines would extrapolate the noise
        curves.update({"repeat last frame": drift_curve(res, "repeat_last"), "constant velocity": drift_curve(res, "const_vel")})
    try:
        data.save_drift_png(args.plot_drift, curves, f"rollouts on the {args.split} split (own predictions as history, init "
                            f"{args.init}):\nmean and interquartile range over the sequences")
    except data.WriteError as e:
        fail(str(e))
    print(f"saved {args.plot_drift}")
    return {k: dict(zip(("t", "mean", "q25", "q75"), (c.tolist() for c in v))) for k, v in curves.items()}


# -----------------------------------------------------------------------------
# the command line


def _protocol_flags(p):
    p.add_argument("--history", default="gt", choices=("gt", "ar"),
                   help="previous frames: ground truth (tab:cmp_baselines) or own predictions (tab:cmp_baselines_ar)")
    p.add_argument("--init", default="gt", choices=("gt", "noise"), help="ar: first T-1 poses from GT or N(0, I) (tab:cmp_lack_prior)")
    p.add_argument("--points", type=data.POSITIVE, default=None,
                   help="points per test frame, from max(G, M) to the checkpoint's N: fewer is a sparser sensor "
                        "(tab:cmp_novel_sensor); more is refused, the frames would be padded (default: N)")
    p.add_argument("--noise", type=data.number(0, integer=False), default=0.0, help="std of Gaussian noise on every point, metres (tab:cmp_noisy)")
    p.add_argument("--infer-frames", type=data.number(2), default=None,
                   help="inference window T1 <= T ('T=4 -> T=3'; default: T; with --table, the rollout rows' T1)")
    p.add_argument("--steps", type=data.POSITIVE, default=None, help="sampling iterations <= I (default: I)")
    p.add_argument("--method", default=None, choices=("dm", "cfm"),
                   help="sampler: must be the checkpoint's generative process (default: the checkpoint's)")
    p.add_argument("--seed", type=data.NONNEGATIVE, default=0, help="seeds the sampling noise, --init noise and --noise (default: 0)")
    p.add_argument("--max-seqs", type=data.POSITIVE, default=None, help="evaluate this many test sequences, evenly spread (default: all)")
    p.add_argument("--split", default="test", choices=data.SPLITS[1:],
                   help="the split the protocol runs on (default: test; val to choose settings; the toy's "
                        "novel_sensor and long)")
    p.add_argument("--no-generalisation", action="store_true",
                   help="skip the protocols printed after the main table: seen/unseen families, fixed/novel "
                        "sensors, and tracking (rollouts from noise on test and long)")


def _data_flags(p):
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="default: auto (cuda if available)")
    p.add_argument("--threads", type=data.NONNEGATIVE, default=0,
                   help="torch CPU threads (default 0: torch's default; 1 helps on a shared CPU)")
    p.add_argument("--dataset", type=data.dataset_spec, default=None,
                   help="toy or npz:[TRAIN.npz,]TEST.npz (default: the checkpoint's)")
    p.add_argument("--data-size", default=None, choices=("tiny", "default", "full"), help="toy data size (default: the checkpoint's)")
    p.add_argument("--data-root", default="data_cache", help="cache folder of the toy data (default: data_cache)")
    p.add_argument("--gpc", type=data.boolean, nargs="?", const=True, default=None, metavar="BOOL",
                   help="filter the test clouds with GPC (sec:supp_gpc) before FPS (default: as the checkpoint trained)")


def _output_flags(p):
    p.add_argument("--tables", action="store_true", help="with --ckpt: the one-checkpoint tables, tab:cmp_baselines(_ar), "
                   "cmp_lack_prior, cmp_noisy, cmp_novel_sensor")
    p.add_argument("--baseline-ckpt", metavar="CKPT", help="a MOVIN checkpoint (train.py --model movin): with --tables "
                   "its row joins tab:cmp_baselines and tab:cmp_baselines_ar; with --gif it is drawn beside the model; "
                   "with --plot-drift its curve joins the plot (at its own T)")
    p.add_argument("--table", type=table_kinds, default=None, metavar="K",
                   help=f"evaluate the RUNs into table K ({', '.join(TABLES)}; several joined by commas, or all: each "
                        "run's protocol evaluated once for all of them), one row per config, the runs "
                        "of a config (different seeds) as mean and range, each row against Ours (tie / better / worse)")
    p.add_argument("runs", nargs="*", metavar="RUN", help="--table's runs: train.py --out folders (RUN/best.pt) or checkpoints")
    p.add_argument("--plot-tables", metavar="DIR", help="with --table or --tables: DIR/table_<K>.png per table, bars of "
                   "MPJPE, the seed range as error bars, Ours highlighted")
    p.add_argument("--plot", metavar="PNG", help="grid of frames: prediction against ground truth over the cloud")
    p.add_argument("--gif", metavar="GIF", help="one test sequence as an animation (beside --baseline-ckpt's, if given)")
    p.add_argument("--plot-drift", metavar="PNG", help="rollout (--history ar) MPJPE against frame index, mean and "
                   "interquartile band over the test sequences: the model, --baseline-ckpt, repeat last, constant velocity")
    p.add_argument("--json", metavar="PATH", help="all numbers, machine-readable")
    p.add_argument("--overwrite", action="store_true", help="replace existing --json, --plot, --gif, --plot-drift or "
                   "--plot-tables files (without it, an existing output is kept and the command refused)")
    p.add_argument("--bench", action="store_true", help="streaming inference fps (B=1) and batched throughput, DM and OT-CFM "
                   "(an untrained cpu-preset model without --ckpt)")
    p.add_argument("--bench-frames", type=data.POSITIVE, default=30, help="streamed frames in --bench (default: 30)")


def table_kinds(s):
    """--table's argument: K, K1,K2,... or all -> the list of TABLES keys."""
    kinds = list(TABLES) if s == "all" else s.split(",")
    bad = [k for k in kinds if k not in TABLES]
    if bad:
        raise argparse.ArgumentTypeError(f"no table {', '.join(map(repr, bad))}; choose from {', '.join(TABLES)} or all")
    return kinds


def build_parser():
    p = data.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", help="checkpoint from train.py (required except with --bench or --table)")
    _protocol_flags(p)
    _data_flags(p)
    _output_flags(p)
    return p


def check_flags(args):
    """Flags that cannot work together, or outputs that cannot be written: one line before anything loads."""
    if args.plot_tables and not (args.table or args.tables):
        die("--plot-tables draws the tables of --table K RUN... or --ckpt PATH --tables")
    if args.plot_tables:
        if os.path.exists(args.plot_tables) and not os.path.isdir(args.plot_tables):
            die(f"--plot-tables {args.plot_tables} is a file, expected a folder")
        try:
            data.probe_dir(args.plot_tables)
        except OSError as e:
            die(f"--plot-tables {args.plot_tables}: cannot write there ({e.strerror or e})")
    if bool(args.table) != bool(args.runs):
        die("--table K takes the runs to evaluate: --table K RUN [RUN ...]" if args.table else
            f"{args.runs[0]}: a RUN is evaluated by --table K (or give --ckpt PATH)")
    one = [f for f, on in (("--ckpt", args.ckpt), ("--history", args.history != "gt"), ("--init", args.init != "gt"),
                           ("--points", args.points), ("--noise", args.noise), ("--tables", args.tables),
                           ("--baseline-ckpt", args.baseline_ckpt), ("--plot", args.plot), ("--gif", args.gif),
                           ("--plot-drift", args.plot_drift), ("--bench", args.bench)) if on]
    if args.table and one:
        die("--table K RUN... takes its checkpoints as RUNs; leave --ckpt out" if one[0] == "--ckpt" else
            f"{one[0]} applies to --ckpt PATH, not to --table K RUN... (each row of a table has its protocol)")
    if args.init == "noise" and args.history != "ar":
        die("--init noise needs --history ar (with ground-truth history there is no initial pose to replace)")
    if args.baseline_ckpt and not (args.tables or args.gif or args.plot_drift):
        die("--baseline-ckpt adds rows to the --tables, a panel to the --gif or a curve to --plot-drift; give one")
    if not (args.ckpt or args.bench or args.table):
        die("--ckpt PATH is required (or --bench, or --table K RUN...)")
    check_outputs(args)


def check_method(args, cfg, path, table=False):
    """--method must be the checkpoint's generative process: DM samples from i = I down to 0, OT-CFM from i = 0
    up to I, so the other chain feeds the denoiser its levels the wrong way round, under the other name.
    MOVIN has no sampler: --method and --steps are refused for it, except in a table (where they do not apply)."""
    if cfg.model == "movin":
        if not table and (args.method or args.steps is not None):
            die(f"--{'method' if args.method else 'steps'} does not apply to {path}, a MOVIN checkpoint (one pass from "
                "its prior, no sampler); leave it out")
        return
    if args.method and args.method != cfg.generative:
        die(f"--method {args.method} does not match {path}, a {NAMES[cfg.generative]} checkpoint "
            f"(generative={cfg.generative!r}); leave --method out or pass --method {cfg.generative}")
    if args.steps is not None and args.steps > cfg.I:
        die(f"--steps must be in [1, I={cfg.I}], got {args.steps}" + (f" ({path})" if table else ""))


def _load(path, device):
    try:
        return load_checkpoint(path, device)
    except CheckpointError as e:
        die(str(e))


def load_model(args, device, report):
    """--ckpt's Evaluator, its flags checked against the checkpoint (T, I, N, the process)."""
    model, cfg, ckpt = _load(args.ckpt, device)
    check_method(args, cfg, args.ckpt)
    print(f"checkpoint {args.ckpt}: {NAMES[process(cfg)]}, step {ckpt['step']}, T={cfg.T} N={cfg.N} I={cfg.I}, "
          f"val MPJPE {ckpt.get('metrics', {}).get('val_mpjpe', math.nan):.1f} mm")
    report.update(checkpoint=args.ckpt, step=ckpt["step"], config=ckpt["config"])
    if args.infer_frames is not None and not 2 <= args.infer_frames <= cfg.T:
        die(f"--infer-frames must be in [2, T={cfg.T}], got {args.infer_frames}")
    if args.points is not None and not max(cfg.G, cfg.M) <= args.points <= cfg.N:
        die(f"--points must be in [{max(cfg.G, cfg.M)}, {cfg.N}] (from the checkpoint's max(G, M) to its training N; "
            f"more would pad the frames), got {args.points}")
    return Evaluator(args.ckpt, model, cfg, ckpt, args, device)


def bench_command(args, device):
    """--bench: --ckpt's model with its own sampler, or untrained models of the cpu preset, one per generative
    process, DM and OT-CFM (timing only)."""
    if args.ckpt:
        ev = load_model(args, device, {})
        models, cfg, run = [ev.model], ev.cfg, ev.run
    else:
        cfg, run, models = Point2PoseConfig(**CPU_PRESET), {}, []
        print("bench without --ckpt: untrained models of train.py's default (cpu preset) config (timing only)")
        for generative in ("dm", "cfm"):
            torch.manual_seed(0)
            models.append(build_model(dataclasses.replace(cfg, generative=generative)).to(device))
    ds = test_set(args, run, cfg.T, cfg.N)
    return {k: v for model in models for k, v in bench(model, ds, args.bench_frames, device).items()}


def main_summary(ev, args, report):
    """The protocol of the flags: the summary table, and the generalisation protocols where they apply."""
    summary, res, seqs = ev(args.history, args.init, args.infer_frames, args.points, args.noise, args.split)
    cfg, T1 = ev.cfg, args.infer_frames or ev.cfg.T
    desc = ((f"toy {args.split} split" if ev.toy else ev.spec) + f"; history {args.history}"
            + (f" (init {args.init})" if args.history == "ar" else "")
            + f", T={cfg.T}->{T1}, N={args.points or cfg.N}, noise {args.noise:g} m, {args.steps or cfg.I} steps, "
              f"sampler {ev.method}")
    print_summary(summary, NAMES[ev.method], desc)
    report["eval"] = {"split": args.split, "history": args.history, "init": args.init, "T": cfg.T, "T1": T1,
                      "N": args.points or cfg.N, "noise": args.noise, "steps": args.steps or cfg.I, "method": ev.method,
                      **summary}
    if args.no_generalisation or args.points or args.noise or args.split != "test":
        return res, seqs
    g = generalisation(ev, args.history, args.infer_frames) if args.init == "gt" else None
    if g is not None:
        print_generalisation(g, NAMES[ev.method], args.history)
        report["generalisation"] = g
    tr = tracking(ev, args.infer_frames)
    if tr is not None:
        print_tracking(tr, NAMES[ev.method])
        report["tracking"] = tr
    return res, seqs


def check_baseline(ev, baseline):
    """--baseline-ckpt must be another model than --ckpt, MOVIN beside Point2Pose (each row then has its own
    name), trained on the same data and skeleton (its rows join the tables of --ckpt's test set)."""
    if ev.cfg.model == "movin" or baseline.cfg.model != "movin":
        die(f"--baseline-ckpt {baseline.path} is a {NAMES[process(baseline.cfg)]} checkpoint and --ckpt {ev.path} a "
            f"{NAMES[process(ev.cfg)]} one; expected a MOVIN baseline (train.py --model movin) beside a Point2Pose "
            "--ckpt")
    diff = [f"{n} {a!r} (--ckpt: {b!r})" for n, a, b in zip(DATA_KEYS, data_key(baseline), data_key(ev)) if a != b]
    if diff:
        die(f"--baseline-ckpt {baseline.path}: trained on other data or another skeleton than --ckpt {ev.path}: "
            f"{', '.join(diff)}")


def checkpoint_command(args, device, report):
    """--ckpt: the summary, then --plot / --gif, --plot-drift and --tables, as asked."""
    ev = load_model(args, device, report)
    baseline = None
    if args.baseline_ckpt:
        model_b, cfg_b, ckpt_b = _load(args.baseline_ckpt, device)
        baseline = Evaluator(args.baseline_ckpt, model_b, cfg_b, ckpt_b, args, device, tag=f"{args.baseline_ckpt}: ")
        check_baseline(ev, baseline)
        report["baseline_checkpoint"] = args.baseline_ckpt
    res, seqs = main_summary(ev, args, report)
    try:
        if args.plot:
            draw_grid(args.plot, res, seqs, ev.cfg.parents)
        if args.gif:  # beside the baseline's predictions under the same protocol, at its own T and N
            side = baseline and (NAMES[baseline.method], *baseline(args.history, args.init, None, None, args.noise)[1:])
            draw_gif(args.gif, res, seqs, ev.cfg.parents, NAMES[ev.method], side)
    except data.WriteError as e:
        fail(str(e))
    if args.plot_drift:
        report["drift_curves"] = plot_drift(ev, baseline, args)
    if args.tables:
        report["tables"] = tables(ONE_CHECKPOINT, [ev] + ([baseline] if baseline else []), args, ref_ev=ev)[0]


def table_command(args, device, report):
    """--table K RUN...: the tables of the runs that load; returns how many runs were left out."""
    evs, bad = load_runs(args.runs, args, device)
    if not evs:
        raise SystemExit(1)  # each run's error line is printed
    report["tables"], refused = tables(args.table, evs, args)
    return bad + refused


def write_json(args, report):
    if args.json:
        try:
            with data.atomic_output(args.json) as tmp, open(tmp, "w") as f:
                json.dump(report, f, indent=1)
        except OSError as e:
            fail(f"could not write --json {args.json} ({e.strerror or e})")
        print(f"saved {args.json}")


def main(argv=None):
    """The command line -> the report (--json's); Ctrl-C anywhere is one line of what was saved, exit code 130."""
    start = len(data.WRITTEN)
    try:
        return run_command(argv)
    except KeyboardInterrupt:
        data.interrupted(data.written_since(start))


def run_command(argv):
    args = build_parser().parse_args(argv)
    check_flags(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = data.resolve_device(args.device)
    report, left_out = {}, 0
    if args.table:
        left_out = table_command(args, device, report)
    elif args.bench:
        report["bench"] = bench_command(args, device)
    else:
        checkpoint_command(args, device, report)
    if args.plot_tables:
        plot_tables(args.plot_tables, report["tables"])
    write_json(args, report)
    if left_out:
        raise SystemExit(1)  # after the tables of the others; each run left out has its error line
    return report


if __name__ == "__main__":
    main()
