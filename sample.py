"""
Evaluate a Point2Pose checkpoint on the test split (toy subjects 43-46, never used for training or for
choosing the checkpoint): MPJPE (mm) and angular error (deg), overall and per action family, beside two
trivial baselines on the same frames (repeat the last history frame; constant-velocity extrapolation
2 x_{t-1} - x_{t-2}), so the reader sees what the cloud adds. On the toy data it then prints the two
generalisation protocols: seen vs unseen action families, and fixed sensor 0 vs novel sensor poses.

    python sample.py --ckpt out/best.pt                                  # GT history (tab:cmp_baselines)
    python sample.py --ckpt out/best.pt --history ar --infer-frames 3    # own predictions (tab:cmp_baselines_ar)
    python sample.py --ckpt out/best.pt --history ar --init noise        # no initial pose (tab:cmp_lack_prior)
    python sample.py --ckpt out/best.pt --points 32                      # novel sensor (tab:cmp_novel_sensor)
    python sample.py --ckpt out/best.pt --noise 0.01                     # noisy clouds (tab:cmp_noisy)
    python sample.py --ckpt out/best.pt --tables                         # all one-checkpoint tables
    python sample.py --ckpt out/best.pt --tables --baseline-ckpt runs/movin/best.pt   # with MOVIN's rows
    python sample.py --table ablation --train --seeds 0 1 --jobs 2       # tab:ablation: trains, resumes, evaluates
    python sample.py --table all --plot-tables assets/                   # every table from the runs so far, as bars
    python sample.py --table ablation --tables-from runs/abl_*/best.pt   # tab:ablation from given checkpoints
    python sample.py --ckpt out/best.pt --plot pred.png --gif seq.gif --json metrics.json
    python sample.py --ckpt out/best.pt --baseline-ckpt runs/movin/best.pt --gif seq.gif --plot-drift drift.png
    python sample.py --bench [--ckpt out/best.pt]                        # streaming fps, DM and OT-CFM

--history ar runs every test sequence autoregressively from its first T-1 ground-truth poses (or from
N(0, I) noise with --init noise); the baselines run from the same initial frames, and the drift line
compares each sequence's mean error over its last 30 predicted frames with its first 30.
--table K runs a multi-checkpoint table (TABLES: ablation, supp_ablation, t, sparse, additions) from one run
per row and seed in --runs-dir, made by `python train.py` subprocesses with --train; the numbers of each run
and protocol are cached beside its checkpoint, so the same command continues where it stopped.
The checkpoint is read with torch.load(weights_only=True); --ckpt is required except with --bench
(an untrained default model, timing only) and --table.
"""

import argparse
import dataclasses
import hashlib
import json
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import time

import torch

import data
from point2pose import (NONNEGATIVE, POSITIVE, PRESETS, RUN_FILES, ArgumentParser, CheckpointError, Point2Pose,
                        Point2PoseConfig, Point2PoseTracker, Range, _bool, add_data_flags, add_machine_flags,
                        config_parser, config_to_dict, fmt_time, load_checkpoint, median, mpjpe, number, pose_errors,
                        probe_dir, resolve_config, resolve_device, time_call)

NAMES = {"dm": "Point2Pose_DM", "cfm": "Point2Pose_OT-CFM", "movin": "MOVIN"}


def process(cfg):
    """The NAMES key of a checkpoint's config: its generative process, or "movin" for the MOVIN baseline."""
    return "movin" if cfg.model == "movin" else cfg.generative

# tab:ablation's rows: a checkpoint's label names the fields that differ from their default (Ours). (e) also
# drops the heading frame, which reads its angle from the history (Point2Pose.to_heading_frame); "w/o heading
# frame" (not in the paper) isolates that part: (e) against it is the encoder alone, it against Ours the frame.
ABLATIONS = (("no_global", "(a) w/o global feature"), ("no_local", "(b) w/o local feature"),
             ("no_temporal_attn", "(c) w/o temporal attention"), ("no_spatial_attn", "(d) w/o spatial attention"),
             ("no_pose_point", "(e) w/o pose-point feature encoder"), ("heading_frame", "Ours w/o heading frame"),
             ("joint_denoiser", "(f) w/o factorized denoiser"),
             ("pc_last_frame_only", "only T=1 for PC encoder"), ("regression", "regression (no generative process)"))
ABLATION_KINDS = ("sparse", "t", "ablation", "supp_ablation")  # the tables --tables-from can print
SPARSE_T1 = {256: 3, 128: 2, 64: 3}  # tab:cmp_sparse's inference window T1 for each N (T = 4 -> T1); others: 3


def die(msg):
    """A bad flag or checkpoint: one line, exit code 2."""
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(2)


def fail(msg):
    """Data or an output that cannot be used: one line, exit code 1."""
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(1)


def test_set(args, run, T, N, split="test"):
    """A split of the checkpoint's data ("test", or the toy's "novel_sensor"), unless --dataset / --data-size say
    otherwise; a malformed npz or sequences shorter than T is one line."""
    try:
        return data.make_dataset(args.dataset or run.get("dataset", "toy"), split, T, N,
                            size=args.data_size or run.get("data_size", "default"), views=run.get("views", 1),
                            root=args.data_root, gpc=run.get("gpc", False) if args.gpc is None else args.gpc)
    except ValueError as e:
        fail(str(e))


def check_output(path, flag):
    """An output file's folder must exist and be writable, and the path must not be a folder: checked before
    the evaluation runs, not after."""
    if os.path.isdir(path):
        die(f"{flag} {path} is a directory, expected a file name")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        die(f"{flag} {path}: the folder {folder} does not exist")
    try:
        probe_dir(folder)
    except OSError as e:
        die(f"{flag} {path}: cannot write in {folder} ({e.strerror or e})")


class Progress:
    """A carriage-return progress line with rate and ETA, at most once a second."""

    def __init__(self, label, total):
        self.label, self.total, self.t0 = label, total, time.time()
        self.last = self.t0  # the first line after a second: quick runs print nothing

    def __call__(self, done, unit="frames"):
        now = time.time()
        if now - self.last < 1.0 and (done < self.total or self.last == self.t0):
            return
        self.last, el = now, now - self.t0
        rate = done / max(el, 1e-9)
        eta = (self.total - done) / max(rate, 1e-9)
        print(f"\r  {self.label}: {done}/{self.total} {unit}, {rate:.0f} {unit}/s, ETA {eta:.0f}s   ",
              end="" if done < self.total else "\n", file=sys.stderr, flush=True)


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
                     "action": s["action"], "name": s.get("name", str(k)),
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
        progress(min(a + chunk, len(windows)))
    return torch.cat(preds)


def roll_out(model, valid, T1, g, chunk, progress, method=None, steps=None):
    """Own predictions as history: one Point2PoseTracker stream per sequence, `chunk` streams per tracker, all
    advanced frame by frame; each prediction is written into s["hist"], the next window's history. (E, J, 9)."""
    T = model.cfg.T
    trackers, done = [], 0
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
            done += len(k)
        progress(done)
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
    progress = Progress(label, len(res["t"]))
    model.eval()
    if history == "gt":
        res["pred"] = predict_windows(model, valid, T1, g, chunk, device, progress, method=method, steps=steps)
    else:
        res["pred"] = roll_out(model, valid, T1, g, chunk, progress, method=method, steps=steps)
    for s in valid:
        del s["hist"]
    return res


def summarize(res, seqs, history):
    """Overall and per-action numbers for the model and both baselines; for ar, the drift of each sequence."""
    gt, seq = res["gt"], res["seq"]
    out = {"frames": len(gt), "sequences": len(seq.unique()),
           "overall": {m: pose_errors(res[m], gt) for m in ("pred", "repeat_last", "const_vel")}, "per_action": {}}
    actions = [seqs[i]["action"] for i in seq.tolist()]
    for a in sorted(set(actions)):
        mask = torch.tensor([x == a for x in actions])
        out["per_action"][a] = {m: pose_errors(res[m][mask], gt[mask]) for m in ("pred", "repeat_last", "const_vel")}
    if history == "ar":  # the mean over the first 30 and the last 30 predicted frames of each sequence
        first, last = [], []
        e = frame_errors(res["pred"], gt)
        for i in seq.unique().tolist():
            m = seq == i  # frames of a sequence are stored in time order
            first.append(float(e[m][:30].mean()))
            last.append(float(e[m][-30:].mean()))
        ratios = [b / max(a, 1e-9) for a, b in zip(first, last)]
        out["drift"] = {"first30_mpjpe": sum(first) / len(first), "last30_mpjpe": sum(last) / len(last),
                        "ratio": sum(last) / max(sum(first), 1e-9), "worst_sequence_ratio": max(ratios),
                        "shortest_sequence_frames": min(int((seq == i).sum()) for i in seq.unique().tolist())}
    return out


def print_summary(s, name, desc):
    print(f"{name} on {desc}: {s['sequences']} sequences, {s['frames']} frames")
    rows = (("pred", name), ("repeat_last", "repeat last frame"), ("const_vel", "constant velocity"))
    print(f"  {'method':<28}{'MPJPE (mm)':>12}{'Ang. Err (deg)':>16}")
    for key, label in rows:
        print(f"  {label:<28}{s['overall'][key]['mpjpe']:>12.2f}{s['overall'][key]['angular']:>16.2f}")
    print(f"  per action (MPJPE mm / Ang. Err deg):  {'model':>15}{'repeat last':>17}{'const. vel.':>17}")
    for a, v in s["per_action"].items():
        cells = "".join(f"{v[k]['mpjpe']:>10.1f} /{v[k]['angular']:>5.1f}" for k, _ in rows)
        print(f"    {a:<36}{cells}")
    if "drift" in s:
        d = s["drift"]
        print(f"  drift: mean MPJPE over the first 30 predicted frames {d['first30_mpjpe']:.1f} mm, over the last 30 "
              f"{d['last30_mpjpe']:.1f} mm, ratio {d['ratio']:.2f} (worst sequence {d['worst_sequence_ratio']:.2f})"
              + (f"; the two spans overlap: the shortest sequence has {d['shortest_sequence_frames']} predicted frames"
                 if d["shortest_sequence_frames"] < 60 else ""))


# -----------------------------------------------------------------------------
# the paper's tables on the toy data


def print_table(title, columns, rows):
    """rows: list of (label, [values]); None values print as '-'."""
    width = max([len(r[0]) for r in rows] + [24]) + 2
    print(f"\n{title}\n  {'Method':<{width}}" + "".join(f"{c:>14}" for c in columns))
    for label, vals in rows:
        print(f"  {label:<{width}}" + "".join(f"{'-':>14}" if v is None else f"{v:>14.2f}" for v in vals))


class Evaluator:
    """Runs (and caches) one protocol at a time for one checkpoint: history, init, T1, N, noise."""

    def __init__(self, model, cfg, run, args, device):
        self.model, self.cfg, self.run, self.args, self.device = model, cfg, run, args, device
        self.datasets, self.cache = {}, {}
        self.method = process(cfg) if cfg.model == "movin" else args.method or cfg.generative
        self.steps = None if cfg.model == "movin" else args.steps   # MOVIN samples in one pass

    def dataset(self, N, split="test"):
        if (N, split) not in self.datasets:
            self.datasets[N, split] = test_set(self.args, self.run, self.cfg.T, N, split)
        return self.datasets[N, split]

    def __call__(self, history="gt", init="gt", T1=None, N=None, noise=0.0, split="test"):
        T1, N = T1 or self.cfg.T, N or self.cfg.N
        key = (history, init, T1, N, noise, split)
        if key not in self.cache:
            seqs = load_sequences(self.dataset(N, split), noise, self.args.seed, self.args.max_seqs)
            label = f"{split}: {history} history, init {init}, T={self.cfg.T}->{T1}, N={N}, noise {noise:g}"
            try:
                res = evaluate(self.model, seqs, history, init, T1, self.steps, self.method, self.args.seed,
                               device=self.device, label=label)
            except ValueError as e:  # the model's one line for inputs it cannot take (a non-finite prediction)
                fail(str(e))
            self.cache[key] = (summarize(res, seqs, history), res, seqs)
        return self.cache[key]

    def row(self, **kw):
        o = self(**kw)[0]["overall"]["pred"]
        return [o["mpjpe"], o["angular"]]


def subset_metrics(res, seqs, keep):
    """Model and baseline numbers over the evaluated frames of the sequences for which keep(seq) is true."""
    mask = torch.tensor([bool(keep(seqs[i])) for i in res["seq"].tolist()])
    if not mask.any():
        return None
    return {"frames": int(mask.sum()), "sequences": len(res["seq"][mask].unique()),
            **{m: pose_errors(res[m][mask], res["gt"][mask]) for m in ("pred", "repeat_last", "const_vel")}}


def generalisation(ev, history="gt", T1=None):
    """The two generalisation protocols of the toy world, on one history mode:
    seen vs unseen action families (data.UNSEEN_ACTIONS: never in training or validation), on the test split;
    fixed sensor 0 vs novel sensors (data.NOVEL_AZIMUTH, tripod height: no training take used such a pose), on
    the same takes (the novel_sensor split holds each test subject's first take of every family).
    The gap is the ratio of the two MPJPEs. Returns a dict, or None for data without these splits."""
    if (ev.args.dataset or ev.run.get("dataset", "toy")) != "toy":
        return None
    _, res, seqs = ev(history, T1=T1)
    _, res_n, seqs_n = ev(history, T1=T1, split="novel_sensor")
    novel_names = {s["name"] for s in seqs_n}
    out = {"seen": subset_metrics(res, seqs, lambda s: s["action"] not in data.UNSEEN_ACTIONS),
           "unseen": subset_metrics(res, seqs, lambda s: s["action"] in data.UNSEEN_ACTIONS),
           "fixed_sensor": subset_metrics(res, seqs, lambda s: s["name"] in novel_names),
           "novel_sensor": subset_metrics(res_n, seqs_n, lambda s: True)}
    for a, b in (("unseen", "seen"), ("novel_sensor", "fixed_sensor")):
        if out[a] and out[b]:
            out[f"gap_{a}"] = out[a]["pred"]["mpjpe"] / out[b]["pred"]["mpjpe"]
    return out


def print_generalisation(g, name, history):
    print(f"\ngeneralisation ({name}, {history} history; gap = MPJPE ratio)")
    print(f"  {'frames':<46}{'MPJPE (mm)':>12}{'Ang. Err':>10}{'repeat last':>13}{'gap':>7}")
    rows = (("seen", "seen families (train and val have them)"), ("unseen", "unseen families " + ", ".join(
        a.split("_")[0] for a in data.UNSEEN_ACTIONS)), ("fixed_sensor", "fixed sensor 0, the same takes"),
            ("novel_sensor", "novel sensors (azimuth band, tripod height)"))
    for key, label in rows:
        v = g[key]
        if v is None:
            continue
        gap = g.get(f"gap_{key}")
        print(f"  {label[:45]:<46}{v['pred']['mpjpe']:>12.2f}{v['pred']['angular']:>10.2f}"
              f"{v['repeat_last']['mpjpe']:>13.2f}" + (f"{gap:>7.2f}" if gap else ""))


def one_checkpoint_tables(ev, baseline=None):
    """tab:cmp_baselines, tab:cmp_baselines_ar, tab:cmp_lack_prior, tab:cmp_noisy, tab:cmp_novel_sensor.
    baseline: an Evaluator of a second checkpoint (--baseline-ckpt, the MOVIN baseline), whose row goes where the
    paper has one: tab:cmp_baselines and tab:cmp_baselines_ar (at its own T: the paper shortens the window for
    Point2Pose only)."""
    T2, name = ev.cfg.T, NAMES[ev.method]
    T1, T0 = max(2, T2 - 1), max(2, T2 - 2)  # T=4 -> T=3 and T=4 -> T=2
    cols, tables = ["MPJPE", "Ang. Err"], {}
    s = ev("gt")[0]["overall"]
    tables["cmp_baselines"] = [("repeat last frame", [s["repeat_last"]["mpjpe"], s["repeat_last"]["angular"]]),
                               ("constant velocity", [s["const_vel"]["mpjpe"], s["const_vel"]["angular"]]),
                               (name, ev.row(history="gt"))]
    if baseline is not None:
        tables["cmp_baselines"].insert(2, (NAMES[baseline.method], baseline.row(history="gt")))
    s = ev("ar", T1=T1)[0]["overall"]
    tables["cmp_baselines_ar"] = [("repeat last frame", [s["repeat_last"]["mpjpe"], s["repeat_last"]["angular"]]),
                                  ("constant velocity", [s["const_vel"]["mpjpe"], s["const_vel"]["angular"]]),
                                  (f"{name} (T={T2} -> T={T1})", ev.row(history="ar", T1=T1)),
                                  (f"{name} (T={T2} -> T={T0})", ev.row(history="ar", T1=T0))]
    if baseline is not None:
        tables["cmp_baselines_ar"].insert(2, (NAMES[baseline.method], baseline.row(history="ar")))
    tables["cmp_lack_prior"] = [(f"{name} (Start from GT, T={T2} -> T={T1})", ev.row(history="ar", T1=T1)),
                                (f"{name} (Start from noise, T={T2} -> T={T1})", ev.row(history="ar", init="noise", T1=T1))]
    tables["cmp_noisy"] = [(f"  T={T2} -> T={t1}, sigma = {sg:.2f}", ev.row(history="ar", T1=t1, noise=sg))
                           for t1, sg in ((T1, 0.0), (T0, 0.01), (T0, 0.04))]
    tables["cmp_novel_sensor"] = [(f"  T={T2} -> T={T1}, N={ev.cfg.N}" + (f" -> N={n}" if n != ev.cfg.N else ""),
                                   ev.row(history="ar", T1=T1, N=n)) for n in [ev.cfg.N] + [n for n in (128, 64, 32) if n < ev.cfg.N]]
    titles = {"cmp_baselines": "tab:cmp_baselines (GT poses as previous frames), toy MVPose3D",
              "cmp_baselines_ar": "tab:cmp_baselines_ar (own predictions as previous frames), toy MVPose3D",
              "cmp_lack_prior": "tab:cmp_lack_prior (initial pose from GT or from N(0, I)), toy MVPose3D; "
                                + (f"trained with {ev.cfg.history_noise_p:.0%} of its histories replaced by N(0, I), "
                                   "the start-from-noise input" if ev.cfg.history_noise_p else
                                   "trained without noise histories (history_noise_p = 0), as the paper"),
              "cmp_noisy": f"tab:cmp_noisy (Gaussian noise on every cloud), {name}, toy MVPose3D",
              "cmp_novel_sensor": f"tab:cmp_novel_sensor (trained with N={ev.cfg.N}, tested with fewer), {name}, toy MVPose3D"}
    for k, rows in tables.items():
        print_table(titles[k], cols, rows)
    return {k: [{"label": lab, "mpjpe": v[0], "angular": v[1]} for lab, v in rows] for k, rows in tables.items()}


TITLES = {"ablation": "tab:ablation (GT poses as previous frames)", "supp_ablation": "tab:supp_ablation (own predictions)",
          "sparse": "tab:cmp_sparse ({name}, trained and tested with N points, own predictions, the paper's T1 per N)",
          "t": "tab:cmp_t ({name}, trained with window T, own predictions)",
          "additions": "the cpu preset's additions to the paper's model, switched on one at a time ({name})"}


def table_T1(kind, cfg, args):
    """The inference window of a table's own-prediction rows: --infer-frames, else the paper's min(T, 3) ("T=4 ->
    T=3"), except tab:cmp_sparse's, which take the paper's T1 for their N (SPARSE_T1: "T=4 -> T=2" at N = 128),
    and the additions table's, which uses the whole window as `sample.py --history ar` does (ambiguity 11)."""
    paper = SPARSE_T1.get(cfg.N, 3) if kind == "sparse" else cfg.T if kind == "additions" else 3
    return min(cfg.T, args.infer_frames or paper)


def multi_checkpoint_table(kind, paths, args, device):
    """tab:cmp_sparse, tab:cmp_t, tab:ablation, tab:supp_ablation: one row per checkpoint given (--tables-from);
    own-prediction rows run at table_T1."""
    rows, name = [], None
    for path in paths:
        model, cfg, ckpt = _load(path, device)
        check_method(args, cfg, path)
        ev = Evaluator(model, cfg, ckpt.get("run", {}), args, device)
        name = NAMES[ev.method]
        T1 = table_T1(kind, cfg, args)
        if kind == "ablation":  # the "Ours" row of tab:ablation is tab:cmp_baselines' GT-history number
            base = Point2PoseConfig(**PRESETS[ckpt.get("run", {}).get("preset", "cpu")])   # "Ours" of its preset
            on = [lab for flag, lab in ABLATIONS if getattr(cfg, flag) != getattr(base, flag)]
            rows.append((" + ".join(on) or f"{name} (Ours)", ev.row(history="gt")))
        elif kind == "supp_ablation":
            last = " only T=1 for PC encoder," if cfg.pc_last_frame_only else ""
            rows.append((f"{name} ({last} T={cfg.T} -> T={T1})".replace("( ", "("), ev.row(history="ar", T1=T1)))
        elif kind == "sparse":
            rows.append((f"  T={cfg.T} -> T={T1}, N={cfg.N}", ev.row(history="ar", T1=T1)))
        else:  # "t"
            rows.append((f"  T={cfg.T} -> T={T1}", ev.row(history="ar", T1=T1)))
        print(f"  {path}: {rows[-1][0].strip()} -> MPJPE {rows[-1][1][0]:.2f} mm", file=sys.stderr)
    print_table(TITLES[kind].format(name=name) + ", toy MVPose3D", ["MPJPE", "Ang. Err"], rows)
    return [{"label": lab.strip(), "checkpoint": p, "mpjpe": v[0], "angular": v[1]} for (lab, v), p in zip(rows, paths)]


# -----------------------------------------------------------------------------
# --table K [--train]: a whole multi-checkpoint table, a run directory per row and seed, resumable

_PAPER9 = ["--preset", "paper", "--epochs", "9"]  # the paper's model at the cpu preset's budget
ADDITIONS = (["--lr", "3e-4"], ["--rotation-residual", "false"], ["--train-i-closed", "false"],
             ["--heading-frame", "true", "--heading-jitter", "0.3"], ["--history-turn-p", "0.2"],
             ["--history-jitter", "0.01"], ["--history-noise-p", "0.1"])  # all of them: the cpu preset
_AB = dict(ABLATIONS)
# Each table: its protocols ("gt": GT history, T1 = T; "ar": own predictions, T1 = table_T1) and its rows,
# (label, train.py flags) on train.py's cpu preset, so [] is Ours. A label's {name}, {T}, {T1} and {N} are the
# row's process, window, inference window and points.
TABLES = {
    "ablation": (("gt",), [("{name} (Ours)", [])] + [(_AB[f], ["--" + f.replace("_", "-")]) for f in (
        "no_global", "no_local", "no_temporal_attn", "no_spatial_attn", "no_pose_point", "joint_denoiser")]
        + [(_AB["heading_frame"], ["--heading-frame", "false"])]),
    "supp_ablation": (("ar",), [("{name} (T={T} -> T={T1})", []),
                                ("{name} (only T=1 for PC encoder, T={T} -> T={T1})", ["--pc-last-frame-only"])]),
    "t": (("ar",), [("T={T} -> T={T1}", ["--T", "2"]), ("T={T} -> T={T1}", ["--T", "3"]),
                    ("T={T} -> T={T1} (Ours)", []), ("T={T} -> T={T1}", ["--T", "8"]),
                    ("T={T} -> T={T1}", ["--T", "16"])]),
    "sparse": (("ar",), [("T={T} -> T={T1}, N={N} (Ours)", []), ("T={T} -> T={T1}, N={N}", ["--N", "128"]),
                         ("T={T} -> T={T1}, N={N}", ["--N", "64"])]),
    "additions": (("gt", "ar"), [("the paper's model, 9 epochs", _PAPER9)] + [
        ("+ " + " ".join(a) + (" = the cpu preset (Ours)" if k == len(ADDITIONS) - 1 else ""),
         _PAPER9 + sum(ADDITIONS[:k + 1], [])) for k, a in enumerate(ADDITIONS)]),
}
PROTOCOLS = {"gt": "GT poses as previous frames", "ar": "own predictions as previous frames"}
SET_BY_TABLE = ("--out", "--seed", "--resume", "--overwrite", "--dry-run", "--bench", "--stop-after", "--data-root",
                "--threads", "--device")
TRAIN_PY = os.path.join(os.path.dirname(os.path.abspath(__file__)), "train.py")


def _slug_value(v):
    if isinstance(v, tuple):  # parents
        return ",".join(map(str, v))
    return str(v).lower() if isinstance(v, bool) else f"{v:g}" if isinstance(v, float) else str(v)


def config_slug(cfg, run):
    """A run directory's name, from the resolved config (so rows that resolve alike share one run): the fields
    that differ from the cpu preset, or 'preset-paper' and those that differ from the paper's model where that
    is shorter, each as NAME-VALUE (NAME alone for a switch turned on), then the data options that differ from
    train.py's defaults, joined by '_'; 'ours' when nothing differs. E.g. T-2, no-global, history-noise-p-0,
    preset-paper_epochs-9."""
    def diff(base):
        return [f.name.replace("_", "-") + ("" if v is True else "-" + _slug_value(v)) for f in dataclasses.fields(cfg)
                if (v := getattr(cfg, f.name)) != getattr(base, f.name)]
    cpu, paper = diff(Point2PoseConfig(**PRESETS["cpu"])), diff(Point2PoseConfig())
    parts = cpu if len(cpu) <= len(paper) + 1 else ["preset-paper"] + paper
    parts += [k.replace("_", "-") + ("" if v is True else f"-{v}") for k, v in run.items() if v != RUN_DEFAULTS[k]]
    return "_".join(re.sub(r"[^A-Za-z0-9.,+=-]", "+", p) for p in parts) or "ours"  # one path component


RUN_DEFAULTS = {"dataset": "toy", "data_size": "default", "views": 1, "gpc": False}  # train.py's data options


def resolve_row(flags):
    """(config, data options) of a new `train.py FLAGS` run, as its --dry-run resolves them (config_parser is
    the part of train.py's parser that decides them), and the flags left for train.py alone (--eval-every)."""
    given = [f for f in flags if f.split("=")[0] in SET_BY_TABLE]
    if given:
        die(f"--train-flags: {given[0]} is set by the table (its run directory, seed and resources)")
    a, rest = config_parser().parse_known_args(flags)
    try:
        cfg = resolve_config(a)
    except ValueError as e:
        die(f"train.py {' '.join(flags)}: {e}")
    return cfg, {k: getattr(a, k) or v for k, v in RUN_DEFAULTS.items()}, rest


def check_train_flags(flags):
    """Flags that only train.py knows are checked by its own --dry-run, so that a typo is one line now and not a
    failed run later."""
    p = subprocess.run([sys.executable, TRAIN_PY, "--dry-run", *flags], capture_output=True, text=True)
    if p.returncode:
        die(f"--train-flags: train.py says {(p.stderr.strip().splitlines() or ['exit ' + str(p.returncode)])[-1]}")


def table_rows(kind, args):
    """The rows of table `kind` as dicts (label, flags, cfg, slug), and the slug of Ours."""
    extra = shlex.split(args.train_flags or "")
    cfg, run, rest = resolve_row(extra)
    if rest:
        check_train_flags(extra)
    rows = []
    for label, flags in TABLES[kind][1]:
        row_cfg, row_run, _ = resolve_row(flags + extra)
        rows.append({"label": label, "flags": flags + extra, "cfg": row_cfg, "slug": config_slug(row_cfg, row_run)})
    return rows, config_slug(cfg, run)


def _log_done(path):
    """Whether train.py's log.jsonl ends with its "done" record."""
    with open(path) as f:
        lines = [ln for ln in f.read().splitlines() if ln.strip()]
    try:
        return bool(lines) and json.loads(lines[-1]).get("done") is True
    except (ValueError, AttributeError):  # a torn last line: the run stopped while writing
        return False


def run_state(d):
    """'done': best.pt, with a log.jsonl whose last record says so, or with none (a checkpoint put there by hand);
    'partial': last.pt of a run that has not finished (train.py --resume continues it); else 'missing'."""
    has = {n: os.path.exists(os.path.join(d, n)) for n in RUN_FILES}
    done = not has["log.jsonl"] or _log_done(os.path.join(d, "log.jsonl"))
    if has["best.pt"] and done:
        return "done"
    return "partial" if has["last.pt"] and not done else "missing"


def train_argv(row, d, seed, state, args):
    """train.py's arguments that make run directory d (state 'missing') or finish it ('partial')."""
    common = ["--out", d] + (["--data-root", args.data_root] if args.data_root != "data_cache" else [])
    threads = args.threads or (1 if args.jobs > 1 else 0)  # two runs side by side share the cores
    common += (["--threads", str(threads)] if threads else []) + (["--device", args.device] if args.device != "auto" else [])
    if state == "partial":
        return ["--resume"] + common
    stale = any(os.path.exists(os.path.join(d, n)) for n in RUN_FILES)  # a run that died before its first checkpoint
    return row["flags"] + ["--seed", str(seed)] + common + (["--overwrite"] if stale else [])


def _launch(argv, log_path):
    """Start `python train.py ARGV`, its output appended to log_path, in its own process group: a Ctrl-C reaches this
    process only, which passes one SIGINT on (a second one makes train.py quit without saving)."""
    with open(log_path, "a") as f:
        return subprocess.Popen([sys.executable, TRAIN_PY, *argv], stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True)


def train_runs(todo, jobs):
    """Run each (run directory, train.py argv) of todo, `jobs` at a time; returns the directories that failed."""
    pending, running, failed = list(todo), [], []
    try:
        while pending or running:
            while pending and len(running) < jobs:
                d, argv = pending.pop(0)
                os.makedirs(d, exist_ok=True)
                print(f"train: python train.py {shlex.join(argv)}  (output: {d}/train.out)", flush=True)
                running.append((d, _launch(argv, os.path.join(d, "train.out")), time.time()))
            ended = [r for r in running if r[1].poll() is not None]
            if not ended:
                time.sleep(1.0)
            for d, p, t0 in ended:
                running.remove((d, p, t0))
                print(f"train: {d} " + (f"done in {fmt_time(time.time() - t0)}" if p.returncode == 0 else
                                        f"failed (exit {p.returncode}), see {d}/train.out"), flush=True)
                if p.returncode:
                    failed.append(d)
    except KeyboardInterrupt:
        for _, p, _ in running:
            p.send_signal(signal.SIGINT)
        for _, p, _ in running:
            p.wait()
        print("\ninterrupted: the running trainings saved last.pt; the same command resumes them", file=sys.stderr)
        raise SystemExit(130)
    return failed


def cached_eval(d, row_cfg, history, T1, args, device):
    """The summary of d/best.pt under one protocol: read from d/eval_<history>-T<T1>_<hash of the options>.json
    when that was written for this file (mtime and size) and these options, else evaluated and written there."""
    path = os.path.join(d, "best.pt")
    opts = {"history": history, "T1": T1, "steps": args.steps, "seed": args.seed, "max_seqs": args.max_seqs,
            "dataset": args.dataset, "data_size": args.data_size}
    digest = hashlib.sha1(json.dumps(opts, sort_keys=True).encode()).hexdigest()[:8]
    cache = os.path.join(d, f"eval_{history}-T{T1}_{digest}.json")
    st = os.stat(path)
    key = {**opts, "checkpoint_mtime_ns": st.st_mtime_ns, "checkpoint_bytes": st.st_size}
    try:
        with open(cache) as f:
            c = json.load(f)
        if c.get("key") == key:
            return c["summary"]
    except (OSError, ValueError):  # none yet, or torn: evaluate
        pass
    model, cfg, ckpt = _load(path, device)
    check_method(args, cfg, path)
    other = [k for k, v in config_to_dict(cfg).items() if config_to_dict(row_cfg)[k] != v]
    if other:
        print(f"warning: {path} was trained with another config than its row ({', '.join(other)} differ)", file=sys.stderr)
    summary = Evaluator(model, cfg, ckpt.get("run", {}), args, device)(history, T1=min(T1, cfg.T))[0]
    print(f"  {path}: {history} history, T={cfg.T} -> T={min(T1, cfg.T)}: MPJPE "
          f"{summary['overall']['pred']['mpjpe']:.2f} mm", file=sys.stderr)
    try:
        with open(cache + ".tmp", "w") as f:
            json.dump({"key": key, "summary": summary}, f)
        os.replace(cache + ".tmp", cache)  # a reader never sees half a file
    except OSError as e:
        fail(f"could not write {cache} ({e.strerror or e})")
    return summary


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


def table_plan(kinds, args):
    """Every (table, row, seed) of the tables asked for, with its run directory and state."""
    plan = []
    for kind in kinds:
        rows, ours = table_rows(kind, args)
        for row in rows:
            for seed in args.seeds:
                d = os.path.join(args.runs_dir, f"{row['slug']}_s{seed}")
                plan.append({"kind": kind, "row": row, "seed": seed, "dir": d, "state": run_state(d), "ours": ours})
    return plan


def run_table(kind, plan, args, device):
    """One table from the finished runs of the plan: per protocol and row the mean and range over seeds of
    MPJPE and angular error, the seeds counted, and the comparison with Ours; printed, and returned for --json."""
    protocols, out = TABLES[kind][0], {}
    entries = [p for p in plan if p["kind"] == kind]
    rows = list({id(p["row"]): p["row"] for p in entries}.values())
    ours_slug = entries[0]["ours"]
    name = NAMES[rows[0]["cfg"].generative]
    for history in protocols:
        table = []
        for row in rows:
            cfg = row["cfg"]
            T1 = cfg.T if history == "gt" else table_T1(kind, cfg, args)
            per_seed = {p["seed"]: cached_eval(p["dir"], cfg, history, T1, args, device)["overall"]["pred"]
                        for p in entries if p["row"] is row and p["state"] == "done"}
            table.append({"label": row["label"].format(name=name, T=cfg.T, T1=T1, N=cfg.N), "slug": row["slug"],
                          "flags": row["flags"], "T1": T1, "seeds": sorted(per_seed), "per_seed": per_seed,
                          **{m: seed_stats([v[m] for v in per_seed.values()]) for m in ("mpjpe", "angular")}})
        ours = next((r["mpjpe"] for r in table if r["slug"] == ours_slug), None)
        for r in table:
            r["vs_ours"] = "Ours" if r["slug"] == ours_slug else versus(r["mpjpe"], ours)
        title = TITLES[kind].format(name=name) + (f", {PROTOCOLS[history]}" if len(protocols) > 1 else "")
        print_seed_table(f"{title}, toy MVPose3D; mean (range) over seeds {' '.join(map(str, args.seeds))}", table)
        out[history] = table
    return {"title": TITLES[kind].format(name=name), "protocols": out}


def print_seed_table(title, rows):
    width = max([len(r["label"]) for r in rows] + [24]) + 2

    def cell(s):
        return "-" if s is None else f"{s['mean']:.2f} ({s['lo']:.2f}-{s['hi']:.2f})"

    print(f"\n{title}\n  {'Method':<{width}}{'MPJPE (mm)':>24}{'Ang. Err (deg)':>24}{'seeds':>7}  vs Ours")
    for r in rows:
        print(f"  {r['label']:<{width}}{cell(r['mpjpe']):>24}{cell(r['angular']):>24}{len(r['seeds']):>7}  {r['vs_ours']}")


def pending_runs(plan, args):
    """{run directory: (state, train.py argv)} of the runs not finished, Ours first; a run that several rows
    resolve to is made with the shortest of their flags."""
    todo = {}
    for p in sorted(plan, key=lambda p: (p["row"]["slug"] != p["ours"], len(p["row"]["flags"]))):
        if p["state"] != "done" and p["dir"] not in todo:
            todo[p["dir"]] = (p["state"], train_argv(p["row"], p["dir"], p["seed"], p["state"], args))
    return todo


def tables(args, device):
    """--table K...: train the runs not finished (--train), then print each table from the finished ones; the
    others are listed with the command that makes each. Returns the report and the runs that failed."""
    kinds = list(TABLES) if "all" in args.table else list(dict.fromkeys(args.table))
    plan, failed = table_plan(kinds, args), []
    todo = pending_runs(plan, args)
    if args.train and todo:
        print(f"{len(todo)} trainings to run in {args.runs_dir}, {args.jobs} at a time")
        failed = train_runs([(d, argv) for d, (_, argv) in todo.items()], args.jobs)
        for p in plan:
            p["state"] = run_state(p["dir"])
        todo = pending_runs(plan, args)
    report = {f"table_{k}": {**run_table(k, plan, args, device), "runs_dir": args.runs_dir, "seeds": args.seeds}
              for k in kinds}
    if todo:
        print(f"\n{len(todo)} runs not finished; --train makes them, or run:")
        for state, argv in todo.values():
            print(f"  {state:<8} python train.py {shlex.join(argv)}")
    report["tables_missing"] = [{"dir": d, "state": st, "command": "python train.py " + shlex.join(argv)}
                                for d, (st, argv) in todo.items()]
    if args.plot_tables:
        plot_tables(args.plot_tables, report, kinds)
    return report, failed


def plot_tables(folder, report, kinds):
    """--plot-tables: FOLDER/table_K.png for each table with finished runs, a panel per protocol."""
    for k in kinds:
        t = report[f"table_{k}"]
        panels = {PROTOCOLS[h]: [(r["label"], r["mpjpe"]["mean"], r["mpjpe"]["lo"], r["mpjpe"]["hi"],
                                  r["vs_ours"] == "Ours") for r in rows if r["mpjpe"]]
                  for h, rows in t["protocols"].items()}
        panels = {h: rows for h, rows in panels.items() if rows}
        if not panels:
            print(f"table {k}: no finished runs, no plot")
            continue
        path = os.path.join(folder, f"table_{k}.png")
        try:
            data.save_table_bars(path, t["title"] + ", toy MVPose3D", panels)
        except OSError as e:
            fail(f"could not write {path}: {e.strerror or e}")
        print(f"saved {path}")

# --bench-ops: the geometry and OT hot paths against the libraries that do the same


def _peer(name):
    """The optional peer module `name` (scipy, open3d, sklearn, fpsample), or None: --bench-ops only."""
    try:
        return __import__(name)
    except ImportError:                                            # absent, or a shared library it needs is
        return None


def _op_cases(rng):
    """(operation, case, ours, peer name, peer or None): each a zero-argument callable on fixed inputs."""
    import numpy as np
    from point2pose import farthest_point_sample, knn, ot_pair
    scipy, o3d, sklearn, fpsample = (_peer(n) for n in ("scipy", "open3d", "sklearn", "fpsample"))
    if scipy is not None:
        from scipy.optimize import linear_sum_assignment
        from scipy.spatial import cKDTree
        from scipy.spatial.distance import cdist
    if sklearn is not None:
        from sklearn.cluster import DBSCAN
    cases = []
    for B in (32, 256):                                            # the flattened pose: J x 9 = 216
        a, b = rng.standard_normal((B, 216)), rng.standard_normal((B, 216))
        ta, tb = torch.from_numpy(a).float(), torch.from_numpy(b).float()
        cases.append(("ot_pair", f"B={B} D=216", lambda ta=ta, tb=tb: ot_pair(ta, tb), "scipy cdist + linear_sum_assignment",
                      scipy and (lambda a=a, b=b: linear_sum_assignment(cdist(a, b, "sqeuclidean")))))
    body = np.concatenate([rng.normal(0, [0.2, 0.15, 0.5], (4900, 3)), rng.uniform(-1.5, 1.5, (100, 3))])
    if o3d is not None:
        sor_peer, sor_name = (lambda: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(body))
                              .remove_statistical_outlier(20, 2.0)), "open3d remove_statistical_outlier"
    else:
        sor_name = "scipy cKDTree + the same statistic (open3d not installed)"
        sor_peer = scipy and (lambda: _sor_ckdtree(cKDTree, body, 20, 2.0))
    cases.append(("statistical_outlier_removal", "N=5000 k=20", lambda: data.statistical_outlier_removal(body, 20, 2.0),
                  sor_name, sor_peer))
    clouds = torch.from_numpy(rng.normal(0, 0.3, (128, 256, 3))).float()
    centres = clouds[:, :32].contiguous()
    c_np, q_np = clouds.numpy(), centres.numpy()
    cases.append(("patch knn", "B=128 G=32 N=256 k=16", lambda: knn(centres, clouds, 16), "scipy cKDTree per cloud",
                  scipy and (lambda: [cKDTree(c).query(q, 16) for c, q in zip(c_np, q_np)])))
    for B, N, n in ((128, 256, 32), (1, 10000, 256)):
        p = torch.from_numpy(rng.normal(0, 0.3, (B, N, 3))).float()
        cases.append(("farthest_point_sample", f"B={B} N={N} -> {n}", lambda p=p, n=n: farthest_point_sample(p, n),
                      "fpsample fps_sampling per cloud",
                      fpsample and (lambda p=p.numpy(), n=n: [fpsample.fps_sampling(c, n, start_idx=0) for c in p])))
    blobs = np.concatenate([rng.normal(c, 0.05, (500, 3)) for c in rng.uniform(-1, 1, (4, 3))]
                           + [rng.uniform(-1.5, 1.5, (100, 3))])
    cases.append(("dbscan", "N=2100 eps=0.1 min=5", lambda: data.dbscan(blobs, 0.1, 5), "sklearn DBSCAN",
                  sklearn and (lambda: DBSCAN(eps=0.1, min_samples=5).fit_predict(blobs))))
    return cases


def _sor_ckdtree(cKDTree, x, k, std_ratio):
    """SOR's statistic with scipy's kd-tree: the peer of --bench-ops when open3d is missing."""
    d = cKDTree(x).query(x, k + 1)[0][:, 1:].mean(1)
    return d <= d.mean() + std_ratio * d.std(ddof=1)


def bench_ops(min_time=0.3):
    """Median ms of each hot path and of its library peer where that imports (a missing one: "not installed"),
    on the CPU; ratio = ours / peer. Returns {operation: {case: {...}}}."""
    import numpy as np
    print(f"bench-ops: torch {torch.__version__}, {torch.get_num_threads()} threads, CPU; median ms")
    print(f"  {'operation':<28} {'case':<24} {'ours ms':>9} {'peer ms':>9} {'ratio':>7}  peer")
    out = {}
    for op, case, ours, name, peer in _op_cases(np.random.default_rng(0)):
        t = median(time_call(ours, min_time=min_time)) * 1e3
        tp = None if not peer else median(time_call(peer, min_time=min_time)) * 1e3
        row = f"{tp:9.2f} {t / tp:7.2f}  {name}" if tp else f"{'-':>9} {'-':>7}  {name.split(' ')[0]}: not installed (or not importable)"
        print(f"  {op:<28} {case:<24} {t:9.2f} {row}", flush=True)
        out.setdefault(op, {})[case] = {"ours_ms": t, "peer_ms": tp, "ratio": None if tp is None else t / tp, "peer": name}
    return out


# -----------------------------------------------------------------------------
# --bench: streaming autoregressive inference from the raw cloud, and batched throughput


@torch.inference_mode()
def bench(model, ds, frames, device, batch=64):
    """One stream (B = 1) through Point2PoseTracker: per frame the raw world-frame cloud in (FPS to N, centring),
    the encoder and I denoiser calls, the pose out; frames per second end to end and milliseconds per stage.
    Then B windows at once through model.sample. Times are `bench_clock`'s: CPU time on the CPU."""
    cfg, T, N = model.cfg, model.cfg.T, model.cfg.N
    model.eval()
    seq = ds.sequence(0)
    pose = torch.as_tensor(seq["pose"]).float().to(device)
    F = min(len(pose), T - 1 + frames)
    warm = 2 if F - T + 1 > 2 else 0  # predicted frames not timed
    n = F - T + 1 - warm
    raw = [torch.as_tensor(ds.raw_cloud(0, f)).float().to(device) for f in range(F)]  # (n_f, 3) world frame
    out = {}
    print(f"bench: B=1, T={T}, N={N}, I={cfg.I}, {n} timed frames of test sequence 0 (raw clouds of "
          f"{min(map(len, raw))}-{max(map(len, raw))} points, after {warm} warm-up), device {device}, "
          f"{torch.get_num_threads()} threads")
    for method in ("movin",) if cfg.model == "movin" else ("dm", "cfm"):
        g = torch.Generator(device).manual_seed(0)
        tracker = Point2PoseTracker(model, method=method, generator=g, timed=True)
        tracker.reset(pose[:T - 1])  # the initial history: ground truth
        for f in range(T - 1 + warm):
            tracker.step(raw[f])
        tracker.timings = dict.fromkeys(tracker.timings, 0.0)
        frames_left = iter(raw[T - 1 + warm:F])
        t_all = sum(time_call(lambda: tracker.step(next(frames_left)), device, min_time=0, min_runs=n, warmup=0))
        P = torch.randn(batch, T, N, 3, generator=g, device=device) * 0.3
        X = pose[:T - 1].expand(batch, -1, -1, -1).contiguous()
        tb = median(time_call(lambda: model.sample(P, X, method=method, generator=g), device, min_time=0, min_runs=1))
        ms = {k: 1e3 * v / n for k, v in tracker.timings.items()}
        out[method] = {"stream_fps": n / t_all, "ms_per_frame": 1e3 * t_all / n, "fps_ms_per_frame": ms["fps"],
                       "encoder_ms_per_frame": ms["encoder"], "denoiser_ms_per_frame": ms["denoiser"],
                       "batched_frames_per_s": batch / tb, "batch": batch}
        o = out[method]
        print(f"  {NAMES[method]:<18} stream: {o['stream_fps']:.1f} frames/s ({o['ms_per_frame']:.1f} ms/frame: FPS "
              f"{ms['fps']:.1f}, encoder {ms['encoder']:.1f}, denoiser x {cfg.I} {ms['denoiser']:.1f} ms) | "
              f"batched B={batch}: {o['batched_frames_per_s']:.1f} frames/s")
    return out


# -----------------------------------------------------------------------------
# plots


def _offset(s, gt, ts):
    """(F', 1, 3) shift from root-relative joints to the centred cloud: root - centroid when the sequence
    gives its world root ("root"), else (drawing only) the one that puts the GT joints' mean on the centroid."""
    if "root" in s and "center" in s:
        return (s["root"][ts] - s["center"][ts])[:, None]
    return -gt.mean(-2, keepdim=True)


def frame_errors(pred, gt):
    """(E,) MPJPE of each evaluated frame in mm: pred, gt (E, J, >= 3) root-relative joints first."""
    return 1000 * (pred[..., :3] - gt[..., :3]).norm(dim=-1).mean(-1)


def drift_curve(res, key):
    """--plot-drift: for each frame index t, key's MPJPE at t (mm) over the test sequences: (t, mean, q25, q75)."""
    e, t = frame_errors(res[key], res["gt"]), res["t"]
    ts = t.unique()  # sorted; a longer sequence adds frames the shorter ones lack
    q = torch.stack([torch.quantile(e[t == k], torch.tensor([0.25, 0.75])) for k in ts])  # (F, 2)
    return ts.numpy(), torch.stack([e[t == k].mean() for k in ts]).numpy(), q[:, 0].numpy(), q[:, 1].numpy()


def draw(res, seqs, args, parents, name, baseline=None):
    """--plot: a grid of frames spread over the sequences; --gif: the first evaluated sequence, beside the
    baseline's predictions (baseline = (name, res, seqs) of --baseline-ckpt) on the frames both predict."""
    if args.plot:
        E, n = len(res["gt"]), 8
        frames = []
        for i in sorted({round(v) for v in torch.linspace(0, E - 1, n).tolist()}):
            s, t = seqs[int(res["seq"][i])], int(res["t"][i])
            err = mpjpe(res["pred"][i, :, :3], res["gt"][i, :, :3])
            off = _offset(s, res["gt"][i:i + 1, :, :3], [t])[0]
            frames.append({"points": s["points"][t].numpy(), "pred": (res["pred"][i, :, :3] + off).numpy(),
                           "gt": (res["gt"][i, :, :3] + off).numpy(), "title": f"{s['action']} t={t}: {err:.0f} mm"})
        data.save_prediction_png(args.plot, frames, parents)
        print(f"saved {args.plot}")
    if args.gif:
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
        data.save_side_by_side_gif(args.gif, [s["points"][k].numpy() for k in t], preds, (gt + off).numpy(), parents)
        print(f"saved {args.gif} ({len(t)} frames of {s['name']}" + (f"; {' | '.join(preds)})" if baseline else ")"))


# -----------------------------------------------------------------------------


def _load(path, device):
    try:
        return load_checkpoint(path, device)
    except CheckpointError as e:
        die(str(e))


def check_method(args, cfg, path):
    """--method must be the checkpoint's generative process: DM samples from i = I down to 0, OT-CFM from i = 0
    up to I, so the other chain feeds the denoiser its levels the wrong way round, under the other name."""
    if cfg.model == "movin" and (args.method or args.steps is not None):
        die(f"--{'method' if args.method else 'steps'} does not apply to {path}, a MOVIN checkpoint (one pass from "
            "its prior, no sampler); leave it out")
    if args.method and args.method != cfg.generative:
        die(f"--method {args.method} does not match {path}, a {NAMES[cfg.generative]} checkpoint "
            f"(generative={cfg.generative!r}); leave --method out or pass --method {cfg.generative}")


def build_parser():
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", help="checkpoint from train.py (required except with --bench or --tables-from)")
    p.add_argument("--history", default="gt", choices=("gt", "ar"),
                   help="previous frames: ground truth (tab:cmp_baselines) or own predictions (tab:cmp_baselines_ar)")
    p.add_argument("--init", default="gt", choices=("gt", "noise"), help="ar: first T-1 poses from GT or N(0, I) (tab:cmp_lack_prior)")
    p.add_argument("--points", type=number(POSITIVE), default=None,
                   help="points per test frame, from max(G, M) to the checkpoint's N: fewer is a sparser sensor "
                        "(tab:cmp_novel_sensor); more is refused, the frames would be padded (default: N)")
    p.add_argument("--noise", type=number(NONNEGATIVE, integer=False), default=0.0, help="std of Gaussian noise on every point, metres (tab:cmp_noisy)")
    p.add_argument("--infer-frames", type=number(Range(2)), default=None, help="inference window T1 <= T ('T=4 -> T=3'; default: T)")
    p.add_argument("--steps", type=number(POSITIVE), default=None, help="sampling iterations <= I (default: I)")
    p.add_argument("--method", default=None, choices=("dm", "cfm"),
                   help="sampler: must be the checkpoint's generative process (default: the checkpoint's)")
    p.add_argument("--seed", type=number(NONNEGATIVE), default=0, help="seeds the sampling noise, --init noise and --noise (default: 0)")
    add_machine_flags(p)
    add_data_flags(p, training=False)
    p.add_argument("--gpc", type=_bool, nargs="?", const=True, default=None, metavar="BOOL",
                   help="filter the test clouds with GPC (sec:supp_gpc) before FPS (default: as the checkpoint trained)")
    p.add_argument("--no-generalisation", action="store_true",
                   help="skip the seen/unseen-family and fixed/novel-sensor protocols printed after the main table")
    p.add_argument("--max-seqs", type=number(POSITIVE), default=None, help="evaluate this many test sequences, evenly spread (default: all)")
    p.add_argument("--tables", action="store_true", help="rerun tab:cmp_baselines(_ar), cmp_lack_prior, cmp_noisy, cmp_novel_sensor")
    p.add_argument("--baseline-ckpt", metavar="CKPT", help="a MOVIN checkpoint (train.py --model movin): with --tables "
                   "its row joins tab:cmp_baselines and tab:cmp_baselines_ar; with --gif it is drawn beside the model; "
                   "with --plot-drift its curve joins the plot (at its own T)")
    g = p.add_argument_group("multi-checkpoint tables (tab:ablation, supp_ablation, cmp_t, cmp_sparse, the cpu preset's additions)")
    g.add_argument("--table", nargs="+", choices=(*TABLES, "all"), default=None,
                   help="the tables to print: from --tables-from's checkpoints (one table), else from the runs in "
                        "--runs-dir, one per row and seed (those not finished are listed with their train.py command)")
    g.add_argument("--tables-from", nargs="+", metavar="CKPT", help="checkpoints for one --table, one row each, no seeds")
    g.add_argument("--train", action="store_true", help="train (or --resume) the runs of the --table rows not finished")
    g.add_argument("--seeds", nargs="+", type=number(NONNEGATIVE), default=[0],
                   help="train.py --seed of each row's runs; the tables give the mean and range over them (default: 0)")
    g.add_argument("--runs-dir", default="runs/tables", metavar="RUNS",
                   help="a run per row and seed in RUNS/<slug>_s<seed>/. The slug comes from the row's resolved config: "
                        "the fields that differ from the cpu preset as NAME-VALUE (NAME for a switch turned on), or "
                        "preset-paper and those that differ from the paper's model where that is shorter, then the data "
                        "options that differ from train.py's, joined by '_'; 'ours' for none (T-2, no-global, "
                        "history-noise-p-0, preset-paper_epochs-9). Rows that resolve alike share a run. A run with "
                        "best.pt and a finished log (or no log) is not retrained; one with last.pt is resumed; each "
                        "protocol's numbers are cached in eval_*.json beside it (default: runs/tables)")
    g.add_argument("--jobs", type=number(POSITIVE), default=1, help="--train: runs side by side (--threads 1 each unless --threads)")
    g.add_argument("--train-flags", metavar="FLAGS", default="",
                   help="train.py flags added to every row, e.g. --train-flags='--epochs 3'; config fields and data options enter "
                        "the slugs, other flags (--eval-every) do not")
    g.add_argument("--plot-tables", metavar="DIR", help="DIR/table_<K>.png per table with finished runs: bars of MPJPE, "
                   "the seed range as error bars, Ours highlighted")
    p.add_argument("--plot", metavar="PNG", help="grid of frames: prediction against ground truth over the cloud")
    p.add_argument("--gif", metavar="GIF", help="one test sequence as an animation (beside --baseline-ckpt's, if given)")
    p.add_argument("--plot-drift", metavar="PNG", help="rollout (--history ar) MPJPE against frame index, mean and "
                   "interquartile band over the test sequences: the model, --baseline-ckpt, repeat last, constant velocity")
    p.add_argument("--json", metavar="PATH", help="all numbers, machine-readable")
    p.add_argument("--bench", action="store_true", help="streaming inference fps (B=1) and batched throughput, DM and OT-CFM")
    p.add_argument("--bench-ops", action="store_true",
                   help="time ot_pair, SOR, patch kNN, FPS and DBSCAN against scipy / open3d / sklearn / fpsample where "
                        "installed (none is a dependency) and exit")
    p.add_argument("--bench-frames", type=number(POSITIVE), default=30, help="streamed frames in --bench (default: 30)")
    return p


def check_flags(args):
    """Flags that cannot work together, or outputs that cannot be written: one line before anything loads."""
    for path, flag in ((args.json, "--json"), (args.plot, "--plot"), (args.gif, "--gif"), (args.plot_drift, "--plot-drift")):
        if path:
            check_output(path, flag)
    if args.plot_tables:
        if os.path.exists(args.plot_tables) and not os.path.isdir(args.plot_tables):
            die(f"--plot-tables {args.plot_tables} is a file, expected a folder")
        try:
            probe_dir(args.plot_tables)
        except OSError as e:
            die(f"--plot-tables {args.plot_tables}: cannot write there ({e.strerror or e})")
    if args.tables_from and (not args.table or len(args.table) > 1 or args.table[0] not in ABLATION_KINDS):
        die(f"--tables-from needs one --table of {', '.join(ABLATION_KINDS)}")
    runner = [f for f, on in (("--train", args.train), ("--plot-tables", args.plot_tables),
                              ("--train-flags", args.train_flags)) if on]
    if runner and (not args.table or args.tables_from):
        die(f"{runner[0]} works on the runs of --table K (without --tables-from)")
    if args.plot_drift and not args.ckpt:
        die("--plot-drift needs --ckpt")
    if args.baseline_ckpt and not (args.tables or args.gif or args.plot_drift):
        die("--baseline-ckpt adds rows to the --tables, a panel to the --gif or a curve to --plot-drift; give one")
    if not (args.ckpt or args.bench or args.bench_ops or args.table):
        die("--ckpt PATH is required (or --bench, --bench-ops, or --table)")
    args.seeds = list(dict.fromkeys(args.seeds))  # a seed given twice is one run


def load_model(args, device, report):
    """--ckpt's model, config and run options; with --bench alone, an untrained model of the cpu preset."""
    if not args.ckpt:
        torch.manual_seed(0)
        cfg = Point2PoseConfig(**PRESETS["cpu"])
        print("bench without --ckpt: an untrained model of train.py's default (cpu preset) config (timing only)")
        return Point2Pose(cfg).to(device), cfg, {}
    model, cfg, ckpt = _load(args.ckpt, device)
    check_method(args, cfg, args.ckpt)
    print(f"checkpoint {args.ckpt}: {NAMES[process(cfg)]}, step {ckpt['step']}, T={cfg.T} N={cfg.N} I={cfg.I}, "
          f"val MPJPE {ckpt.get('metrics', {}).get('val_mpjpe', math.nan):.1f} mm")
    report.update(checkpoint=args.ckpt, step=ckpt["step"], config=ckpt["config"])
    if args.infer_frames is not None and not 2 <= args.infer_frames <= cfg.T:
        die(f"--infer-frames must be in [2, T={cfg.T}], got {args.infer_frames}")
    if args.steps is not None and not 1 <= args.steps <= cfg.I:
        die(f"--steps must be in [1, I={cfg.I}], got {args.steps}")
    if args.init == "noise" and args.history != "ar":
        die("--init noise needs --history ar (with ground-truth history there is no initial pose to replace)")
    if args.points is not None and not max(cfg.G, cfg.M) <= args.points <= cfg.N:
        die(f"--points must be in [{max(cfg.G, cfg.M)}, {cfg.N}] (from the checkpoint's max(G, M) to its training N; "
            f"more would pad the frames), got {args.points}")
    return model, cfg, ckpt.get("run", {})


def plot_drift(ev, baseline, args):
    """--plot-drift: the rollout error of the model, of --baseline-ckpt (at its own T) and of the two trivial
    baselines against frame index; the curves for --json."""
    T1 = args.infer_frames or ev.cfg.T
    _, res, _ = ev("ar", args.init, T1, args.points, args.noise)
    curves = {f"{NAMES[ev.method]} (T={ev.cfg.T} -> T={T1})": drift_curve(res, "pred")}
    if baseline is not None:
        curves[f"{NAMES[baseline.method]} (T={baseline.cfg.T})"] = drift_curve(
            baseline("ar", args.init, None, None, args.noise)[1], "pred")
    curves.update({"repeat last frame": drift_curve(res, "repeat_last"), "constant velocity": drift_curve(res, "const_vel")})
    try:
        data.save_drift_png(args.plot_drift, curves, f"rollouts on the test split (own predictions as history, init "
                            f"{args.init}):\nmean and interquartile range over the sequences")
    except OSError as e:
        fail(f"could not write --plot-drift {args.plot_drift}: {e.strerror or e}")
    print(f"saved {args.plot_drift}")
    return {k: dict(zip(("t", "mean", "q25", "q75"), (c.tolist() for c in v))) for k, v in curves.items()}


def main(argv=None):
    args = build_parser().parse_args(argv)
    check_flags(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    report = {}
    if args.bench_ops:
        report["bench_ops"] = bench_ops()
        return _write_json(args, report)
    if args.tables_from:
        report["table_" + args.table[0]] = multi_checkpoint_table(args.table[0], args.tables_from, args, device)
    elif args.table:
        rep, failed = tables(args, device)
        report.update(rep)
        if failed:
            _write_json(args, report)
            fail(f"{len(failed)} trainings failed ({', '.join(failed)}); each one's train.out says why")
    if not args.ckpt and not args.bench:
        return _write_json(args, report)

    model, cfg, run = load_model(args, device, report)
    ev = Evaluator(model, cfg, run, args, device)
    if args.bench:
        report["bench"] = bench(model, ev.dataset(cfg.N), args.bench_frames, device)
        return _write_json(args, report)
    baseline = None
    if args.baseline_ckpt:
        model_b, cfg_b, ckpt_b = _load(args.baseline_ckpt, device)
        baseline = Evaluator(model_b, cfg_b, ckpt_b.get("run", {}), args, device)
        report["baseline_checkpoint"] = args.baseline_ckpt

    summary, res, seqs = ev(args.history, args.init, args.infer_frames, args.points, args.noise)
    T1 = args.infer_frames or cfg.T
    desc = (f"{run.get('dataset', 'toy')} test split; history {args.history}" + (f" (init {args.init})" if args.history == "ar" else "")
            + f", T={cfg.T}->{T1}, N={args.points or cfg.N}, noise {args.noise:g} m, {args.steps or cfg.I} steps, sampler {ev.method}")
    print_summary(summary, NAMES[ev.method], desc)
    report["eval"] = {"history": args.history, "init": args.init, "T": cfg.T, "T1": T1, "N": args.points or cfg.N,
                      "noise": args.noise, "steps": args.steps or cfg.I, "method": ev.method, **summary}
    if not args.no_generalisation and args.init == "gt" and not args.points and not args.noise:
        g = generalisation(ev, args.history, args.infer_frames)
        if g is not None:
            print_generalisation(g, NAMES[ev.method], args.history)
            report["generalisation"] = g
    if args.plot or args.gif:
        side = None  # the baseline's predictions under the same protocol, at its own T and N
        if baseline is not None and args.gif:
            side = (NAMES[baseline.method], *baseline(args.history, args.init, None, None, args.noise)[1:])
        try:
            draw(res, seqs, args, cfg.parents, NAMES[ev.method], side)
        except OSError as e:
            fail(f"could not write --plot / --gif: {e.strerror or e}")
    if args.plot_drift:
        report["drift_curves"] = plot_drift(ev, baseline, args)
    if args.tables:
        report["tables"] = one_checkpoint_tables(ev, baseline)
    return _write_json(args, report)


def _write_json(args, report):
    if args.json:
        try:
            with open(args.json, "w") as f:
                json.dump(report, f, indent=1)
        except OSError as e:
            fail(f"could not write --json {args.json} ({e.strerror or e})")
        print(f"saved {args.json}")
    return report


if __name__ == "__main__":
    main()
