"""
Train Point2Pose (WACV 2026) on the toy MVPose3D data, or on real data converted to npz.

    python train.py                             # OT-CFM, the cpu preset (about 10 minutes on 2 cores)
    python train.py --generative dm --out runs/dm
    python train.py --preset paper              # Point2PoseConfig() as the paper writes it: lr 1e-4, 20 epochs
    python train.py --dry-run [flags]           # print the resolved config and exit
    python train.py --resume --out runs/dm      # continue runs/dm/last.pt exactly where it stopped
    python train.py --bench                     # step time, samples/s, GFLOP/s against the matmul peak
    python train.py --model movin --out runs/movin   # the baseline MOVIN (tab:cmp_baselines), lr 1e-4, no schedule
    torchrun --nproc_per_node K train.py --batch-size 32  # DDP: K processes (GPUs) share each global batch of 32

The optimisation is the paper's (subsec:exp_imple, sec:supp_exp_detail): AdamW, weight decay 1e-4,
batch 32, T = 4, N = 256, I = 20, and "30 epochs, halving the learning rate after 20 epochs", i.e.
the rate is halved after two thirds of the steps; --preset paper trains MVPose3D's 20 epochs (MOVIN 60).
The cpu preset (PRESETS, in this file) trains 7 epochs at 3e-4 and adds the history augmentations (own-error
histories among them, chosen by val rollouts from noise) and the heading frame; each flag overrides the preset.
The history augmentations are this file's training recipe (augment_history, own_error_history: not in
the paper); the heading frame and its training jitter are the model's (point2pose.to_heading_frame).
--model movin trains the baseline MOVIN (point2pose.Movin) with MOVIN_PRESETS instead: the paper's lr 1e-4
and no schedule (sec:supp_exp_detail), 60 epochs with --preset paper; with --preset cpu 21, three times
Point2Pose's 7 as the paper's 60 are its 20, and the cpu preset's history recipe.
Validation (and best.pt) uses the "val" split, whose subjects are neither trained on nor tested.
Every field of Point2PoseConfig is a flag (its range and choices from the field's metadata); the resolved
config is printed at start and stored in the checkpoint, which is a plain dict read back with
torch.load(..., weights_only=True). Progress is one line redrawn on a terminal, a plain line at most every
10 s in a file (data.Progress); log.jsonl gets a loss record every --log-every steps.
Bad input is one line and an exit code: 2 for a flag refused (a flag that the run does not read, a resume whose
flags change its run, a batch larger than the data), 1 for a run that failed (a file, a disk), 130 for Ctrl-C,
which saves last.pt after the step in flight (a second Ctrl-C quits at once); under torchrun rank 0 alone prints.
"""

import argparse
import contextlib
import dataclasses
import datetime
import json
import math
import operator
import os
import shutil
import signal
import sys
import time
import types


def _interrupted_while_loading(signum, frame):
    print("interrupted before the first step: nothing saved", file=sys.stderr, flush=True)
    raise SystemExit(130)


if __name__ == "__main__" and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
    signal.signal(signal.SIGINT, _interrupted_while_loading)  # a Ctrl-C while torch loads: one line (main resets it)

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

import data
from data import NONNEGATIVE, POSITIVE, ArgumentParser, fmt_time, median, number, resolve_device, time_call
from point2pose import (FORMAT, CheckpointError, Point2PoseConfig, build_model, config_to_dict, load_checkpoint,
                        model_name, mpjpe, pose_errors, rot_z, rotate_pose, save_checkpoint, value_range)


# =============================================================================
# The training recipe: not in the paper
# =============================================================================
# Point2PoseConfig() is the paper's model as literally as the text allows. PRESETS["cpu"], train.py's default,
# adds what makes a run of under 15 minutes on a 2-core CPU learn the toy world and track it from noise; the README's
# "Where the paper is ambiguous" gives each addition's measured effect.
PRESETS = {
    "paper": dict(epochs=20),           # MVPose3D's budget (sec:supp_exp_detail), the toy being its miniature
    "cpu": dict(lr=3e-4,                # 9 epochs at 1e-4 learn too little; higher rates drift more in rollouts
                epochs=7,               # 1,897 steps: under 15 minutes on 2 cores
                rotation_residual=False,  # at the noisy levels R_noisy is mostly noise to cancel (Denoiser)
                history_noise_p=0.1,    # so a rollout can start from noise (tab:cmp_lack_prior)
                history_jitter=0.01,    # the small offsets a rollout's own predictions carry
                history_turn_p=0.4,     # so a rollout that loses its heading reads it back from the cloud
                history_self_p=0.5,     # histories that carry the model's own errors (chosen on val rollouts)
                train_i_closed=False,   # train on the levels the sampler visits
                heading_frame=True, heading_jitter=0.3),   # one frame per window, its heading removed
}

# MOVIN's presets replace PRESETS when model == "movin" (train.py --model movin): the paper trains it at lr 1e-4
# with no schedule (sec:supp_exp_detail: 60 epochs on MVPose3D, whose budgets "paper" takes); "cpu" gives it
# three times the cpu preset's epochs (the paper's 3 : 1) and its history recipe, the part of that preset that
# applies to a model reading X_(t-1) (it has no heading frame, rotation residual or levels).
MOVIN_PRESETS = {
    "paper": dict(model="movin", epochs=60),
    "cpu": dict(model="movin", epochs=3 * PRESETS["cpu"]["epochs"],
                **{k: v for k, v in PRESETS["cpu"].items() if k.startswith("history_")}),
}


# The config fields that one kind of run reads and the others do not. A flag given for a field that its run does not
# read is refused (`check_applicable`; a preset's value is not a flag). point2pose.Movin reads the window (T, N), the
# skeleton (J, parents), its PointNet++ (G, sa_radius, sa_nsample), d_model, n_head, the optimisation fields and its
# own three; Point2Pose reads every field but those three, and each generative process its own sampler's fields.
MOVIN_ONLY = {"z_dim", "beta", "experts"}
MOVIN_READS = MOVIN_ONLY | {"model", "T", "N", "J", "parents", "G", "sa_radius", "sa_nsample", "d_model", "n_head",
                            "lr", "weight_decay", "batch_size", "epochs", "history_noise_p", "history_jitter",
                            "history_turn_p", "history_self_p"}
ONLY_FOR = {  # kind of run: (the fields only it reads, the flag that makes a run of that kind)
    "Point2Pose": ({f.name for f in dataclasses.fields(Point2PoseConfig)} - MOVIN_READS, "--model point2pose"),
    "MOVIN": (MOVIN_ONLY, "--model movin"),
    "OT-CFM": ({"sigma"}, "--generative cfm"),
    "DM": ({"schedule", "eta"}, "--generative dm"),
}

# What a run is besides its config, stored in the checkpoint as "run" (with the defaults of the flags that set it).
# A resume continues it as it was: these, like the config's fields, cannot change (`resumed_config`).
RUN_DEFAULTS = dict(preset="cpu", seed=0, dataset="toy", data_size="default", views=1, gpc=False, val_windows=256)


def augment_history(cfg, history, generator=None):
    """Training-time history corruption (not in the paper), the errors of an autoregressive run, of the world-frame
    history (B, T-1, J, 9); returns a new tensor:
    - with probability history_turn_p the whole history turns about z by an angle ~ U(-pi, pi), while the
      clouds and the target do not: a rollout whose heading went wrong, which the model must read back
      from the cloud (without it, `--init noise` rollouts can lock onto the body seen from behind);
    - a constant offset of std u * history_jitter (u ~ U(0, 1)), one per window, every frame alike;
    - with probability history_noise_p, N(0, I) instead, as `sample.py --init noise` starts
      (tab:cmp_lack_prior). README ambiguity 14.
    The draws are the whole batch's, from `generator` (under torchrun every process draws alike)."""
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
def own_error_history(model, points, history, target, generator=None):
    """With probability history_self_p per window (not in the paper), the history (B, T-1, J, 9) is offset, every
    frame alike, by u times the model's own error on the window, u ~ U(0, 2): X_hist + u (X_pred - X_gt), X_pred
    a 4-level `sample` (of the weights as they are) of the chosen windows. In a rollout the history carries the
    model's own earlier errors, which persist from frame to frame; jitter and noise are not shaped like them.
    sample works in the world frame (it turns into the heading frame and back), so the error is the world
    frame's. model: the unwrapped module (not the DDP wrapper); sample leaves its train mode as it is. The draws
    are the whole batch's and every process samples every chosen window, so under torchrun the processes draw
    alike and give the one-process histories. MOVIN samples in one pass (z ~ p(z | c)); regression and ablation
    (e) models, and p = 0, draw nothing and return history itself."""
    cfg, movin = model.cfg, model.cfg.model == "movin"
    p = cfg.history_self_p
    if p == 0 or (not movin and (cfg.no_pose_point or cfg.regression)):
        return history
    B, dev = history.shape[0], history.device
    u = 2 * torch.rand(B, generator=generator, device=dev)
    sel = torch.rand(B, generator=generator, device=dev) < p
    if not sel.any():
        return history
    x_pred = model.sample(points[sel], history[sel], generator=generator, steps=None if movin else min(4, cfg.I))
    history = history.clone()
    history[sel] += u[sel].view(-1, 1, 1, 1) * (x_pred - target[sel])[:, None]
    return history


def training_history(model, points, history, target, generator):
    """The history a training step feeds the loss: `augment_history`, then `own_error_history`, on the whole batch
    (MOVIN's too: it reads X_(t-1))."""
    history = augment_history(model.cfg, history, generator)
    return own_error_history(model, points, history, target, generator)


# -----------------------------------------------------------------------------
# flags: the config's (one per Point2PoseConfig field, from its metadata), the data's and the machine's

RUN_FILES = ("last.pt", "best.pt", "log.jsonl")  # what makes a directory a run's (--resume / --overwrite)


def _int_tuple(s):
    """argparse type= of --parents: comma-separated integers."""
    try:
        return tuple(int(v) for v in s.split(",") if v.strip() != "")
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}") from None


def _field_default(f):
    """A dataclass field's default value (its factory's result for a mutable one)."""
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def add_config_flags(parser):
    """One flag per field of Point2PoseConfig, generated from the dataclass and its metadata (help, range,
    choices; no hand-kept list). Unset flags are absent from the parsed args (`explicit_fields`)."""
    group = parser.add_argument_group("model and optimisation (Point2PoseConfig fields)")
    for f in dataclasses.fields(Point2PoseConfig):
        default, m = _field_default(f), f.metadata
        allowed = value_range(f)
        kw = dict(dest=f.name, default=argparse.SUPPRESS,
                  help=f"{m.get('help', f.name)} (default: {default}{'; ' + allowed if allowed else ''})")
        if isinstance(default, bool):  # --no-global sets True, --no-global=false sets False
            kw.update(nargs="?", const=True, type=data.boolean, metavar="BOOL")
        elif isinstance(default, tuple):
            kw.update(type=_int_tuple, metavar="I,J,...")
            kw["help"] += "; write --parents=-1,0,... since the list starts with '-'"
        elif m.get("lo") is not None:
            kw["type"] = number(m["lo"], m["hi"], integer=isinstance(default, int), open_lo=m["open_lo"])
        else:
            kw["type"] = type(default)
        if m.get("choices"):
            kw["choices"] = m["choices"]
        group.add_argument("--" + f.name.replace("_", "-"), **kw)


def add_machine_flags(p):
    """--device and --threads, the same in every command line."""
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="default: auto (cuda if available)")
    p.add_argument("--threads", type=NONNEGATIVE, default=0,
                   help="torch CPU threads (default 0: torch's default; 1 helps on a shared CPU)")


def add_data_flags(p):
    """--dataset, --data-size, --data-root, --views and --gpc (sample.py has its own data flags: it reads the
    toy's from the checkpoint and overrides --gpc with its own BOOL flag)."""
    p.add_argument("--dataset", type=data.dataset_spec, default=None,
                   help="toy or npz:TRAIN.npz,VAL.npz (data.NPZ_LAYOUT; default: toy)")
    p.add_argument("--data-size", default=None, choices=("tiny", "default", "full"),
                   help="toy data size (default: default)")
    p.add_argument("--data-root", default="data_cache", help="cache folder of the toy data (default: data_cache)")
    p.add_argument("--views", type=number(1, 4), default=None,
                   help="toy sensors fused per frame, 1 to 4 (default: 1, as in the paper)")
    p.add_argument("--gpc", action="store_true", default=None,
                   help="filter every cloud with GPC (sec:supp_gpc, data.gpc) before FPS, as the paper does for the "
                        "noisy LiDARHuman26M; recorded in the checkpoint, so sample.py applies it too")


def config_parser():
    """The flags that decide what a run trains: --preset, the data flags and one flag per Point2PoseConfig field.
    train.py's parser extends it; sample.py --table resolves each row's config and run directory with it."""
    p = ArgumentParser(add_help=False)
    p.add_argument("--preset", default=None, choices=sorted(PRESETS),
                   help="cpu (default): the paper plus the additions listed in train.PRESETS, sized for a "
                        "15-minute CPU run; paper: Point2PoseConfig() as the paper writes it. Flags override it")
    add_data_flags(p)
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
    return Point2PoseConfig(**{**presets[args.preset or RUN_DEFAULTS["preset"]], **explicit})


def build_parser():
    """config_parser's flags (preset, data, config fields), the machine's, and the run's own."""
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, parents=[config_parser()])
    add_machine_flags(p)
    p.add_argument("--dry-run", action="store_true", help="print the resolved config and exit without loading data")
    p.add_argument("--out", default="out", help="directory for last.pt, best.pt and log.jsonl (default: out)")
    p.add_argument("--seed", type=NONNEGATIVE, default=None,
                   help="seeds the weights, the data order and the noise (default: 0)")
    p.add_argument("--resume", action="store_true",
                   help="continue OUT/last.pt exactly (its config, data and RNG states); a flag may repeat its config, "
                        "not change it, except --epochs upward before the rate's halving (and the machine, logging, "
                        "eval and stop flags)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run in OUT (without it, an OUT holding last.pt, best.pt or log.jsonl is refused)")
    p.add_argument("--eval-every", type=POSITIVE, default=200,
                   help="steps between validation lines and checkpoints (default: 200)")
    p.add_argument("--val-windows", type=POSITIVE, default=None,
                   help="windows of the val split in each validation, which choose best.pt (default: 256)")
    p.add_argument("--log-every", type=POSITIVE, default=20,
                   help="steps between loss records in log.jsonl (default: 20; the progress line is timed, not counted)")
    p.add_argument("--stop-after", type=POSITIVE, default=None,
                   help="save last.pt and stop after this step, as Ctrl-C would (the schedule is unchanged, for --resume)")
    p.add_argument("--bench", action="store_true", help="time training steps at the configured (paper's) setting and exit")
    p.add_argument("--bench-steps", type=POSITIVE, default=10, help="timed steps of --bench (default: 10)")
    p.add_argument("--peak-size", type=POSITIVE, default=2048,
                   help="n of the n^3 matmul that measures --bench's peak (default: 2048)")
    p.add_argument("--profile", type=POSITIVE, default=0, metavar="ROWS",
                   help="with --bench: profile 3 steps (torch.profiler) and print the ROWS ops with the most self time")
    return p


def configure(parser, args):
    """The run's config: OUT/last.pt's with --resume (a flag may repeat it, not change it: `resumed_config`), else the
    preset's with the flags over it; either way the flags given must apply to it (`check_applicable`). Returns cfg,
    run (RUN_DEFAULTS' keys), ckpt (or None), model (or None) and the flags given for config fields."""
    explicit, ckpt, model = explicit_fields(args), None, None
    given = {k: getattr(args, k) for k in RUN_DEFAULTS if getattr(args, k) is not None}
    if args.resume:
        model, cfg, ckpt = resume_checkpoint(args.out)
        check_applicable(parser, cfg, explicit)
        run = dict(ckpt.get("run") or {})
        cfg = resumed_config(parser, os.path.join(args.out, "last.pt"), cfg, run, explicit, given)
        run = {**RUN_DEFAULTS, **run}
    else:
        try:
            cfg = resolve_config(args)
        except ValueError as e:  # fields that do not fit together, e.g. --N 16 under the G = 32 patches
            parser.error(str(e))
        check_applicable(parser, cfg, explicit)
        run = {**RUN_DEFAULTS, **given}
    check_dataset(parser, run["dataset"])
    return cfg, run, ckpt, model, explicit


def check_applicable(parser, cfg, explicit):
    """Refuse the flags given for fields that cfg's run does not read (ONLY_FOR): they would change nothing."""
    kinds = {"MOVIN"} if cfg.model == "movin" else {"Point2Pose", {"cfm": "OT-CFM", "dm": "DM"}[cfg.generative]}
    bad, seen = [], set()
    for kind, (names, flag) in ONLY_FOR.items():
        flags = [n for n in explicit if n in names and n not in seen and kind not in kinds]
        seen.update(flags)
        if flags:
            bad.append(f"{', '.join('--' + n.replace('_', '-') for n in flags)}: {kind} only ({flag}); this run "
                       f"({model_name(cfg)}) does not read {'it' if len(flags) == 1 else 'them'}")
    if bad:
        parser.error("; ".join(bad))


def resume_checkpoint(out):
    """OUT/last.pt -> (model, cfg, ckpt), with one line for a file that is not a checkpoint or whose run state is not
    one that train.py writes (`run_state_error`: setup would fail on it with a traceback, or resume it wrong)."""
    path = os.path.join(out, "last.pt")
    try:
        model, cfg, ckpt = load_checkpoint(path)
    except CheckpointError as e:
        raise SystemExit(f"error: --resume: {e}")
    why = run_state_error(ckpt)
    if why:
        raise SystemExit(f"error: --resume: {path}: {why}; not the state of a run that train.py wrote")
    return model, cfg, ckpt


def run_state_error(ckpt):
    """What in a checkpoint's run state (step, metrics, optimizer, rng, run) is not as `checkpoint` writes it, or None."""
    step, metrics, opt, rng, run = (ckpt.get(k) for k in ("step", "metrics", "optimizer", "rng", "run"))
    run = {} if run is None else run  # older checkpoints have no "run": the defaults
    checks = (
        (type(step) is int and step >= 0, f"'step' is {step!r}, expected an integer >= 0"),
        (isinstance(metrics, dict) and type(metrics.get("best_val_mpjpe")) in (int, float),
         "'metrics' is not a dict with a number 'best_val_mpjpe'"),
        (isinstance(opt, dict) and isinstance(opt.get("state"), dict) and isinstance(opt.get("param_groups"), list),
         "'optimizer' is not an optimizer's state dict"),
        (isinstance(rng, dict) and all(torch.is_tensor(rng.get(k)) and rng[k].dtype == torch.uint8
                                       for k in ("torch", "generator")), "'rng' lacks the byte tensors 'torch', 'generator'"),
        (isinstance(run, dict) and all(isinstance(run.get(k, v), type(v)) for k, v in RUN_DEFAULTS.items()),
         f"'run' is not a dict of {', '.join(f'{k} ({type(v).__name__})' for k, v in RUN_DEFAULTS.items())}"))
    return next((why for ok, why in checks if not ok), None)


def resumed_config(parser, path, cfg, run, explicit, given):
    """A resume continues the run in last.pt as it was: a flag that changes its config or its run (RUN_DEFAULTS'
    keys) is refused, naming each field with its old and new value. Only --epochs may grow (setup's
    `check_longer` then checks the schedule). Returns the config; fills the run's keys that an older file lacks."""
    old, new = {**dataclasses.asdict(cfg), **run}, {**explicit, **given}
    changed = [k for k, v in new.items() if k in old and not same_setting(k, old[k], v)]
    if changed:
        parser.error(f"--resume: {path} was trained with {', '.join(f'{k}={old[k]!r}' for k in changed)}; the flags "
                     f"give {', '.join(f'{k}={new[k]!r}' for k in changed)} (a resume continues its run as it was, "
                     "only --epochs may grow; for another run give --overwrite or another --out)")
    run.update(given)
    return dataclasses.replace(cfg, epochs=explicit.get("epochs", cfg.epochs))


def same_setting(key, old, new):
    """Whether a flag's value `new` continues a run trained with `old`: equal, or the same files (an npz --dataset by
    another path), or for epochs as many or more."""
    if key == "epochs":
        return new >= old
    if key == "dataset":
        return data_files(old) == data_files(new)
    return old == new


def data_files(spec):
    """--dataset as what it reads: npz:A,B as the files' real paths, toy as itself."""
    return tuple(map(os.path.realpath, spec[4:].split(","))) if spec.startswith("npz:") else spec


def check_dataset(parser, spec):
    """npz:TRAIN.npz,VAL.npz must name two files: on the training file itself, best.pt would be chosen by what the
    model has learnt. One file by two paths, or a hard link, is one file (os.path.samefile)."""
    if not spec.startswith("npz:"):
        return
    paths = data_files(spec)
    if len(paths) != 2:
        parser.error(f"training on npz data needs --dataset npz:TRAIN.npz,VAL.npz, got {spec!r}")
    if os.path.samefile(*paths) if all(map(os.path.isfile, paths)) else paths[0] == paths[1]:
        parser.error(f"--dataset {spec}: training and validation are one file; best.pt would be chosen on the "
                     "training data: give another VAL.npz")


# -----------------------------------------------------------------------------
# data: in memory, batched by indexing with a seeded permutation (no DataLoader workers)


def to_device(x, device):
    """A host tensor x on device. To CUDA it goes through pinned memory with non_blocking, so the copy is
    queued behind the GPU's work instead of waiting for it (a plain .to(cuda) from pageable memory waits)."""
    if torch.device(device).type == "cuda":
        return x.pin_memory().to(device, non_blocking=True)
    return x.to(device)


def get_batch(ds, idx, device):
    """Stack dataset items idx into {"points": (B, T, N, 3), "history": (B, T-1, J, 9), "target": (B, J, 9)},
    float32 on device (to CUDA without waiting for the GPU: `to_device`)."""
    items = [ds[int(i)] for i in idx]
    return {key: to_device(torch.stack([torch.as_tensor(it[key]) for it in items]).float(), device)
            for key in ("points", "history", "target")}


# -----------------------------------------------------------------------------
# validation on the "val" split (its own subjects), ground-truth history


@torch.no_grad()
def validate(model, val, seed, chunk=64):
    """pose_errors (MPJPE in mm, angular error in degrees) of model.sample on the fixed validation windows."""
    model.eval()
    g = torch.Generator(val["points"].device).manual_seed(seed)
    preds = [model.sample(val["points"][s:s + chunk], val["history"][s:s + chunk], generator=g)
             for s in range(0, len(val["points"]), chunk)]
    model.train()
    pred, gt = torch.cat(preds), val["target"]  # (V, J, 9)
    return pose_errors(pred, gt)


def baselines(val):
    """Repeat-last-frame and constant-velocity (2 x_{t-1} - x_{t-2}) on the same windows."""
    h, gt = val["history"], val["target"]
    out = {"repeat_last_mpjpe": mpjpe(h[:, -1, :, :3], gt[..., :3])}
    if h.shape[1] >= 2:
        out["const_vel_mpjpe"] = mpjpe((2 * h[:, -1] - h[:, -2])[..., :3], gt[..., :3])
    return out


# -----------------------------------------------------------------------------
# --bench: training steps at the paper's setting, FLOPs and the machine's matmul peak


def random_batch(cfg, B, device, g):
    points = 0.3 * torch.randn(B, cfg.T, cfg.N, 3, generator=g, device=device)  # (B, T, N, 3)
    eye6 = torch.tensor([1.0, 0, 0, 0, 1, 0], device=device)
    pose = torch.cat([0.3 * torch.randn(B, cfg.T, cfg.J, 3, generator=g, device=device),
                      eye6 + 0.1 * torch.randn(B, cfg.T, cfg.J, 6, generator=g, device=device)], -1)  # (B, T, J, 9)
    return points, pose[:, :-1], pose[:, -1]


def matmul_peak(device, n=2048, reps=5):
    """GFLOP/s of an n x n x n float32 matmul, the best of reps (2 n^3 FLOPs each), on `bench_clock`."""
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    return 2 * n ** 3 / min(time_call(lambda: a @ b, device, min_time=0, min_runs=reps)) / 1e9


MATMUL_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::matmul", "aten::linear",
              "aten::convolution")  # the ops the matmul peak speaks for


def profile_steps(one_step, steps, rows, device):
    """--profile: torch.profiler over `steps` training steps; prints the `rows` ops with the most self time (on
    the GPU for CUDA, where the CPU side only launches kernels) and the share of it spent in matrix products,
    the only ops the matmul peak can be reached by."""
    from torch.profiler import ProfilerActivity, profile
    cuda = torch.device(device).type == "cuda"
    with profile(activities=[ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])) as prof:
        for _ in range(steps):
            one_step()
    ops = list(prof.key_averages())
    # torch < 2.4 names the GPU self time self_cuda_time_total; later versions deprecate it for self_device_*
    gpu = "self_device_time_total" if ops and hasattr(ops[0], "self_device_time_total") else "self_cuda_time_total"
    self_us = operator.attrgetter(gpu if cuda else "self_cpu_time_total")
    ops = [e for e in ops if self_us(e) > 0]
    total = sum(map(self_us, ops))
    ops.sort(key=lambda e: -self_us(e))
    print(f"profile: {steps} steps, {total / 1e3 / steps:.1f} ms of op self time per step; the {rows} largest:")
    print(f"  {'op':<40}{'self ms/step':>14}{'share':>8}{'calls/step':>12}")
    for e in ops[:rows]:
        print(f"  {e.key[:39]:<40}{self_us(e) / 1e3 / steps:>14.2f}"
              f"{self_us(e) / total:>8.1%}{e.count / steps:>12.0f}")
    mm = sum(self_us(e) for e in ops if e.key in MATMUL_OPS)
    print(f"profile: matrix products {mm / total:.1%} of the op time, everything else {1 - mm / total:.1%}")
    return {"profile_top": [(e.key, self_us(e) / 1e3 / steps) for e in ops[:rows]],
            "profile_matmul_share": mm / total}


def bench(cfg, device, steps, peak_size=2048, profile_rows=0):
    """--bench: the median time of training steps as train_step takes them (the history recipe, the loss, AdamW)
    on random batches, their FLOPs (FlopCounterMode) and the float32 matmul peak. Returns the numbers."""
    from torch.utils.flop_counter import FlopCounterMode
    B = cfg.batch_size
    print(f"bench: {model_name(cfg)}, B={B} T={cfg.T} N={cfg.N} J={cfg.J} I={cfg.I}, device {device}, "
          f"{torch.get_num_threads()} threads, {'CPU' if torch.device(device).type == 'cpu' else 'wall'} time")
    g = torch.Generator(device).manual_seed(0)
    torch.manual_seed(0)
    model = build_model(cfg).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    points, history, target = random_batch(cfg, B, device, g)

    def step_loss():
        return model.loss(points, training_history(model, points, history, target, g), target, generator=g,
                          check_finite=False)  # as train_step steps

    def one_step():
        loss = step_loss()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    with FlopCounterMode(display=False) as counter:  # forward + backward of one step
        step_loss().backward()
    flops = counter.get_total_flops()
    if str(device).startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    dt = median(time_call(one_step, device, min_time=0, min_runs=steps, warmup=2))
    mem = torch.cuda.max_memory_allocated() / 1e9 if str(device).startswith("cuda") else None
    out = bench_report(B, dt, flops, matmul_peak(device, peak_size), peak_size, steps, mem)
    if profile_rows:
        out.update(profile_steps(one_step, 3, profile_rows, device))
    return out


def bench_report(B, dt, flops, peak, peak_size, steps, mem):
    """--bench's lines and numbers: ms/step, samples/s, GFLOP/s against the peak, peak GPU memory (or None)."""
    achieved = flops / dt / 1e9
    print(f"bench: {dt * 1e3:.1f} ms/step (median of {steps}), {B / dt:.1f} samples/s, "
          f"{flops / 1e9:.3f} GFLOP/step (forward+backward, FlopCounterMode), {achieved:.2f} GFLOP/s achieved "
          f"vs {peak:.1f} GFLOP/s float32 matmul peak ({peak_size}^3) = {achieved / peak:.1%} of peak")
    out = {"ms_per_step": dt * 1e3, "samples_per_s": B / dt, "gflop_per_step": flops / 1e9,
           "gflops": achieved, "peak_gflops": peak}
    if mem is not None:  # beside the paper's yardstick (sec:supp_computation)
        out["peak_gpu_gb"] = mem
        print(f"bench: peak GPU memory of the timed steps {mem:.2f} GB (torch.cuda.max_memory_allocated)")
    return out


# -----------------------------------------------------------------------------
# the run's directory: checked before the data loads, never replaced by accident

def check_out(out, resume, overwrite):
    """--out must be a writable directory, and one that holds a run (RUN_FILES) needs --resume or --overwrite. A new
    --out is made when the run first writes (`open_log`), so a refused run leaves none: its nearest existing folder is
    probed instead, and returned (the disk to measure)."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise SystemExit(f"error: --out {out} is a file, not a directory")
    held = [n for n in RUN_FILES if os.path.exists(os.path.join(out, n))]
    if held and not (resume or overwrite):
        raise SystemExit(f"error: --out {out} already holds a run ({', '.join(held)}); "
                         "continue it with --resume or replace it with --overwrite")
    where = out
    while not os.path.exists(where):
        where = os.path.dirname(os.path.abspath(where))
    try:
        data.probe_dir(where)
    except OSError as e:
        raise SystemExit(f"error: --out {out} is not a writable directory ({e.strerror or e})")
    return where


def check_space(out, where, cfg, model):
    """Refuse, before the data loads, an --out whose disk cannot hold the run's checkpoints: a new run writes last.pt
    and best.pt, each through a temporary copy (a resume replaces them: one copy at a time), each about the weights
    and AdamW's two moments: 3 times the weights' bytes. A disk that fills later fails at that write (`checkpoint`)."""
    weights = sum(t.numel() * t.element_size() for t in (model or build_model(cfg)).state_dict().values())
    need = (1 if os.path.exists(os.path.join(out, "last.pt")) else 3) * 3 * weights  # setup seeds its own model
    free = shutil.disk_usage(where).free
    if free < need:
        raise SystemExit(f"error: --out {out} has {free / 1e6:.2f} MB free; the run's checkpoints need about "
                         f"{need / 1e6:.2f} MB (last.pt, best.pt and the temporary file of each write)")


def read_log(path, step):
    """log.jsonl's lines up to `step`, for --resume. A torn last line (a crash while it was written) is dropped
    with a note; a bad line before it is an error."""
    if not os.path.exists(path):
        return []
    with open(path) as f:
        lines = f.readlines()
    kept = []
    for k, line in enumerate(lines):
        try:
            rec = json.loads(line)
            ok = isinstance(rec, dict) and isinstance(rec.get("step"), int)
        except json.JSONDecodeError:
            ok = False
        if not ok and k == len(lines) - 1:
            print(f"{path}: dropped its torn last line {line.strip()[:60]!r}")
        elif not ok:
            raise SystemExit(f"error: --resume: {path} line {k + 1} is not a log record: {line.strip()[:60]!r}")
        elif rec["step"] <= step and not rec.get("done"):  # a resumed run writes its own "done" when it ends
            kept.append(line if line.endswith("\n") else line + "\n")
    return kept


def skeleton_from_data(cfg, datasets, fixed):
    """The config's J and parents from the data: a file's own skeleton (ITOP's 15 joints) replaces the SMPL
    default, unless `fixed` (--J / --parents given, or a resumed checkpoint's): then they must agree."""
    J, parents = datasets[0].J, datasets[0].parents
    if any((ds.J, ds.parents) != (J, parents) for ds in datasets):
        raise SystemExit(f"error: the training and validation data have different skeletons: J={J} and "
                         f"J={datasets[1].J} joints (or other parents)")
    if (cfg.J, cfg.parents) == (J, parents):
        return cfg
    if fixed:
        raise SystemExit(f"error: the data's skeleton has J={J} joints, parents {list(parents)}; the config "
                         f"({fixed}) has J={cfg.J}, parents {list(cfg.parents)}")
    print(f"data: its skeleton has J={J} joints (parents {list(parents)}); the config takes it")
    return dataclasses.replace(cfg, J=J, parents=parents)


# -----------------------------------------------------------------------------
# training


def init_distributed(device, batch_size):
    """(rank, world, device) from torchrun's environment. WORLD_SIZE > 1 starts torch.distributed: gloo on the
    CPU, nccl on CUDA with LOCAL_RANK's GPU per process; batch_size is the global batch and must split evenly.
    The first collective is `agree`'s: it ends every process where one failed the checks before it (`leave`).
    Without torchrun (WORLD_SIZE unset or 1) nothing starts: (0, 1, device)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1, device
    if batch_size % world:
        refuse(f"--batch-size {batch_size} is the global batch; it must be divisible by the {world} processes of "
               "torchrun")
    if device == "cuda":
        device = f"cuda:{int(os.environ['LOCAL_RANK'])}"
        torch.cuda.set_device(device)
    # the others may wait at a barrier while rank 0 builds the toy set or validates: minutes, not nccl's default 10
    dist.init_process_group("nccl" if device.startswith("cuda") else "gloo", timeout=datetime.timedelta(minutes=60))
    code = agree(0, device)
    if code:
        leave(SystemExit(code), agreed=True)
    return dist.get_rank(), world, device


def exit_code(e):
    """The exit status that SystemExit e gives: its int code, 1 for a message, 0 for None."""
    return e.code if isinstance(e.code, int) else int(e.code is not None)


def agree(code, device="cpu"):
    """Under torchrun: the largest exit code of all processes (all_reduce; 0: none failed). Every process calls it at
    the same points: once the checks before the process group are done (init_distributed, or `leave` for one that
    failed them) and at the end of each block that rank 0 runs alone (`together`)."""
    t = torch.tensor([code], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return int(t.item())


def leave(e, agreed=False):
    """End this torchrun process for SystemExit e, every process with the same code: e's line (main shows rank 0's
    output alone), then, unless the code was `agree`d already, `agree` on it with the others (first starting the
    process group, for a failure before it); then exit at once (os._exit), before torchrun, which stops the other
    processes as soon as one ends, can cut one short with SIGTERM. Every process fails at the same point."""
    code = exit_code(e)
    if isinstance(e.code, str):
        print(e.code, file=sys.stderr)
    with contextlib.suppress(RuntimeError):  # the others left already (a Ctrl-C reaches every process)
        if not agreed and not dist.is_initialized():
            dist.init_process_group("gloo", timeout=datetime.timedelta(minutes=5))
        if not agreed:
            code = agree(code, "cuda" if dist.get_backend() == "nccl" else "cpu")
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


@contextlib.contextmanager
def together(s):
    """A block that rank 0 runs alone (a file written, the data built first) and the others wait for: under torchrun
    its end is a barrier at which every process learns whether one failed in it (a SystemExit), and then all
    `leave` with its code. Without torchrun the block runs as it is."""
    failure = SystemExit(0)
    try:
        yield
    except SystemExit as e:
        if s.world == 1:
            raise
        failure = e
    if s.world > 1:
        code = agree(exit_code(failure), s.device)
        if code:
            leave(failure if exit_code(failure) else SystemExit(code), agreed=True)


def read_datasets(s):
    """The training set and the val split. A malformed npz or sequences shorter than T (ValueError), or a cache that
    cannot be written (a full --data-root: data.atomic_output leaves no temporary file): one line."""
    kw = dict(size=s.run["data_size"], views=s.run["views"], root=s.args.data_root, gpc=s.run["gpc"])
    try:
        return [data.make_dataset(s.run["dataset"], split, s.cfg.T, s.cfg.N, **kw) for split in ("train", "val")]
    except ValueError as e:
        raise SystemExit(f"error: {e}")
    except OSError as e:
        raise SystemExit(f"error: {e.filename or s.args.data_root}: {e.strerror or e} (while reading or caching the "
                         f"data of --dataset {s.run['dataset']}; no cache was left half-written)")


def load_data(s, explicit, ckpt):
    """The training windows and a fixed set of windows of the validation split (its own subjects; never the test
    split, which only sample.py reads); the toy world is the same for every --seed. Under torchrun rank 0 reads
    (and on first use builds) the data first, the others after it. Sets the config's skeleton from the data."""
    t0 = time.time()
    s.run["val_split"] = "val"
    for first in (True, False):
        with together(s):
            if (s.rank == 0) == first:
                s.train_ds, val_ds = read_datasets(s)
    fixed = "the checkpoint's" if ckpt is not None else ", ".join(f"--{k}" for k in ("J", "parents") if k in explicit)
    s.cfg = skeleton_from_data(s.cfg, (s.train_ds, val_ds), fixed)
    check_batch(s)
    val_idx = torch.linspace(0, len(val_ds) - 1, min(s.run["val_windows"], len(val_ds))).round().long().unique()
    s.val, s.n_val = get_batch(val_ds, val_idx, s.device), len(val_idx)
    s.ref = baselines(s.val)
    print(f"data: {len(s.train_ds)} training windows, {len(val_ds)} validation windows ({s.n_val} used), "
          f"{time.time() - t0:.1f}s")


def check_batch(s):
    """A batch must fit in the training set (a larger one would run smaller batches than it says); a resumed run's
    training set must be the one it was trained on (its windows' count, stored in the run: else the resume is not
    the run it continues)."""
    n, B = len(s.train_ds), s.cfg.batch_size
    if B > n:
        size = f" --data-size {s.run['data_size']}" if s.run["dataset"] == "toy" else ""
        refuse(f"--batch-size {B} is larger than the training set: {n} windows of --dataset {s.run['dataset']}"
               f"{size}; give --batch-size {n} or less")
    if s.run.setdefault("train_windows", n) != n:
        raise SystemExit(f"error: --resume: {s.last_path} was trained on {s.run['train_windows']} training windows; "
                         f"--dataset {s.run['dataset']} now has {n}: the data changed, the run cannot continue")


def refuse(message):
    """A flag refused once the checkpoint or the data it names is read: one line on stderr and exit code 2, as
    argparse's own errors."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


def schedule(cfg, steps_per_epoch):
    """(total steps, the step from which the rate is halved): "halving the learning rate after 20 [of 30] epochs",
    i.e. after two thirds of the steps; MOVIN never ("We do not utilize learning rate scheduling when training MOVIN")."""
    total = max(1, int(round(cfg.epochs * steps_per_epoch)))
    return total, total if cfg.model == "movin" else int(total * 2 / 3)


def setup(s, ckpt, model):
    """The schedule, the model (DDP-wrapped under torchrun), AdamW and the two random streams: torch's global one
    (weights, dropout) and the generator `gen` of the history recipe's and the loss's draws. Both are stored, so
    a resumed run is exact; every process draws the same `gen` stream, the whole batch's (Point2Pose.loss's rows)."""
    cfg, s.B = s.cfg, s.cfg.batch_size
    s.steps_per_epoch = max(1, len(s.train_ds) // s.B)  # the last partial batch of an epoch is dropped
    s.total_steps, s.decay_step = schedule(cfg, s.steps_per_epoch)
    if ckpt is None:
        torch.manual_seed(s.run["seed"])
        model = build_model(cfg)
    s.model = model.to(s.device)
    s.optimizer = torch.optim.AdamW(s.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    s.gen = torch.Generator(s.device).manual_seed(s.run["seed"])
    s.step, s.metrics = 0, {"best_val_mpjpe": math.inf}
    if ckpt is not None:
        restore(s, ckpt)
        check_longer(s, ckpt)
        print(f"resumed {s.last_path} at step {s.step}")
    s.ddp, s.rows = None, None
    if s.world > 1:  # each process runs the model on its B / K rows; DDP averages the gradients
        b = s.B // s.world
        s.rows = slice(s.rank * b, (s.rank + 1) * b)
        s.ddp = DistributedDataParallel(s.model, device_ids=[s.device] if s.device.startswith("cuda") else None,
                                        static_graph=True)  # static: the ablations leave parts unused
        print(f"torchrun: {s.world} processes ({dist.get_backend()}), each runs {b} rows of every batch of {s.B}")
    n_params = sum(p.numel() for p in s.model.parameters())
    lr_schedule = f"halved at step {s.decay_step}" if s.decay_step < s.total_steps else "constant"
    print(f"model: {model_name(cfg)}, {n_params / 1e6:.2f}M parameters; {s.total_steps} steps "
          f"({cfg.epochs} epochs of {s.steps_per_epoch}), lr {cfg.lr:g} {lr_schedule}")
    print(f"baselines on the validation windows: repeat last frame {s.ref['repeat_last_mpjpe']:.1f} mm"
          + (f", constant velocity {s.ref['const_vel_mpjpe']:.1f} mm" if "const_vel_mpjpe" in s.ref else ""))


def restore(s, ckpt):
    """The step, metrics, AdamW's state and the two random streams from last.pt; one line where they do not fit this
    run's model (a hand-edited file, or one whose entries were swapped), instead of a traceback at the first step."""
    try:
        s.optimizer.load_state_dict(ckpt["optimizer"])
        for p, state in s.optimizer.state.items():
            if any(not torch.is_tensor(state.get(k)) or state[k].shape != p.shape for k in ("exp_avg", "exp_avg_sq")):
                raise ValueError("its AdamW moments do not have the weights' shapes")
        s.gen.set_state(ckpt["rng"]["generator"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        if s.device.startswith("cuda") and "cuda" in ckpt["rng"]:
            torch.cuda.set_rng_state(ckpt["rng"]["cuda"])
    except (ValueError, RuntimeError, TypeError, KeyError) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
        raise SystemExit(f"error: --resume: {s.last_path}: its optimizer or RNG state does not fit the run ({first})")
    s.step, s.metrics = ckpt["step"], dict(ckpt["metrics"])
    s.saved = s.step


def check_longer(s, ckpt):
    """--epochs may grow on a resume while the run has not passed the step at which its rate was halved: the resumed
    run is then, step for step, the longer run. Past it, the halving would move behind steps already trained at
    half the rate: refused. A step beyond the run's end (a file from other data) is refused too."""
    old_total, old_decay = schedule(dataclasses.replace(s.cfg, epochs=ckpt["config"]["epochs"]), s.steps_per_epoch)
    if s.step > s.total_steps:
        raise SystemExit(f"error: --resume: {s.last_path} is at step {s.step}, past the run's {s.total_steps} steps")
    if s.step > old_decay and s.decay_step != old_decay:
        refuse(f"--resume: --epochs {s.cfg.epochs} would halve the rate at step {s.decay_step}, not {old_decay}, but "
               f"{s.last_path} is at step {s.step}, past the halving; train longer as a new run (--overwrite or "
               "another --out)")


def open_log(s, resumed):
    """log.jsonl: one line per loss record / validation; on resume, what came after the checkpoint is dropped. The
    kept lines are written atomically, so a full disk keeps the old file; then the log is appended to. A new run
    in an old run's folder (--overwrite) writes log.jsonl.new and leaves the old run as it is until its own first
    checkpoint (`checkpoint` then removes the old files, so best.pt is never an older run's). Rank 0 only."""
    old = read_log(s.log_path, s.step) if resumed else []
    s.old_run = [] if resumed else [p for p in (s.last_path, s.best_path, s.log_path) if os.path.exists(p)]
    s.log_path += ".new" if s.old_run else ""
    try:
        os.makedirs(s.args.out, exist_ok=True)
        with data.atomic_output(s.log_path) as tmp, open(tmp, "w") as f:
            f.writelines(old)
        s.log_file = open(s.log_path, "ab", buffering=0)
    except OSError as e:
        raise SystemExit(f"error: could not write {s.log_path} ({e.strerror or e}); the files in {s.args.out} are "
                         "as they were")


def log(s, rec):
    """One log.jsonl record, whole or not at all: a write that fails (a full disk) is cut back to the records before."""
    if s.log_file is None:
        return
    line, end = (json.dumps(rec) + "\n").encode(), s.log_file.seek(0, os.SEEK_END)
    try:
        done = 0
        while done < len(line):  # an unbuffered write may take part of the line
            done += s.log_file.write(line[done:])
    except OSError as e:
        with contextlib.suppress(OSError):
            s.log_file.truncate(end)
        raise SystemExit(f"error: could not write {s.log_path} ({e.strerror or e}); its earlier records are whole, "
                         f"{kept(s)}")


def say(s, line):
    """A full line of its own: through the open progress line (which it does not break), else printed."""
    if getattr(s, "progress", None) is not None:
        s.progress.write(line)
    else:
        print(line, flush=True)


def checkpoint(s, path):
    """The run's state as a plain dict, written atomically; rank 0 only (the others hold the same state)."""
    if s.rank > 0:
        return
    try:
        save_checkpoint(path, {
            "format": FORMAT, "config": config_to_dict(s.cfg), "model": s.model.state_dict(),
            "optimizer": s.optimizer.state_dict(), "step": s.step, "epoch": s.step // s.steps_per_epoch,
            "metrics": s.metrics, "run": s.run,
            "rng": {"torch": torch.get_rng_state(), "generator": s.gen.get_state(),
                    **({"cuda": torch.cuda.get_rng_state()} if s.device.startswith("cuda") else {})}})
    except CheckpointError as e:
        raise SystemExit(f"error: {e}")
    if path == s.last_path:
        s.saved = s.step
    if s.old_run:  # the new run's first checkpoint (--overwrite): the old run's other files go
        final = s.log_path.removesuffix(".new")
        for p in set(s.old_run) - {path, final}:
            os.remove(p)
        os.replace(s.log_path, final)
        s.log_path, s.old_run = final, []


def evaluate(s):
    """Validation at s.step, then last.pt (and best.pt when it is the best so far). Under torchrun rank 0 does
    both while the others wait (`together`)."""
    with together(s):
        if s.rank == 0:
            evaluate_here(s)


def evaluate_here(s):
    """`evaluate` in the process that validates and writes: the val line, its log record, the checkpoints."""
    t_val, ref = time.time(), s.ref
    e = validate(s.model, s.val, seed=s.run["seed"] + 1)
    val_mpjpe, val_ang = e["mpjpe"], e["angular"]
    s.metrics.update(val_mpjpe=val_mpjpe, val_angular=val_ang, val_step=s.step, **ref)
    better = val_mpjpe < s.metrics["best_val_mpjpe"]
    if better:
        s.metrics["best_val_mpjpe"], s.metrics["best_step"] = val_mpjpe, s.step
    say(s, f"val step {s.step}: MPJPE {val_mpjpe:.1f} mm, angular error {val_ang:.2f} deg "
           f"(repeat last {ref['repeat_last_mpjpe']:.1f} mm; gt history, {s.n_val} val windows, "
           f"{time.time() - t_val:.1f}s){' *best' if better else ''}")
    log(s, {"step": s.step, "val_mpjpe": val_mpjpe, "val_angular": val_ang})
    checkpoint(s, s.last_path)
    if better:
        checkpoint(s, s.best_path)


def kept(s):
    """What --out holds for a run that stops on a failure, in words."""
    if s.old_run:  # --overwrite before this run's first checkpoint
        return f"the old run in {s.args.out} is kept as it was (this run wrote no checkpoint)"
    return f"the last good checkpoint is {s.last_path}" if os.path.exists(s.last_path) else "no checkpoint was written yet"


def non_finite(s, what):
    """Stop the run before anything more is written: one error line naming what is kept."""
    raise SystemExit(f"error: non-finite {what} at step {s.step}; stopping, {kept(s)}")


def read_loss(s, loss, interrupted):
    """The step's loss as a float, under torchrun the global batch's mean (all_reduce), and whether to stop:
    a Ctrl-C, in any process. A non-finite loss stops the run before anything more is written."""
    if s.world == 1:
        value, stop = loss.item(), bool(interrupted)
    else:
        x = torch.stack([loss.detach(), loss.detach().new_full((), float(bool(interrupted)))])
        dist.all_reduce(x)  # sums: of the K row means, and of the K flags
        value, stop = x[0].item() / s.world, x[1].item() > 0
    if not math.isfinite(value):
        non_finite(s, f"loss ({value})")
    return value, stop


def train_step(s, perm):
    """One AdamW step on the batch at s.step of the epoch's order perm: the history recipe (`training_history`,
    on the whole batch, with the unwrapped model), then the loss; returns the loss (a tensor, not read)."""
    pos = s.step % s.steps_per_epoch
    batch = get_batch(s.train_ds, perm[pos * s.B:(pos + 1) * s.B], s.device)
    s.lr = s.cfg.lr * (0.5 if s.step >= s.decay_step else 1.0)
    for group in s.optimizer.param_groups:
        group["lr"] = s.lr
    points, target = batch["points"], batch["target"]
    try:
        history = training_history(s.model, points, batch["history"], target, s.gen)
    except ValueError:  # a non-finite sample of own_error_history: the weights have diverged
        s.step += 1
        non_finite(s, "prediction of the model (history_self_p)")
    if s.ddp is None:  # the data was checked for NaN / inf when it loaded
        loss = s.model.loss(points, history, target, generator=s.gen, check_finite=False)
    else:
        loss = s.ddp(points, history, target, generator=s.gen, rows=s.rows, check_finite=False)
    s.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    s.optimizer.step()
    s.step += 1
    return loss


def sigint_handler(s, interrupted):
    """Ctrl-C: finish the step in flight, then save last.pt and exit (`after_step`); a second Ctrl-C quits at
    once (under torchrun, which passes Ctrl-C on to each process, repeats are ignored: torchrun kills its
    processes 30 s later)."""
    def on_sigint(signum, frame):
        if interrupted and s.world == 1:
            raise KeyboardInterrupt
        if not interrupted:
            say(s, "interrupt: saving last.pt after this step (Ctrl-C again to quit without saving)")
        interrupted.append(True)
    return on_sigint


def step_info(s):
    """The progress line's own part: epoch, the last loss read, the rate and samples/s of this process's run."""
    loss = s.metrics.get("loss")
    rate = (s.step - s.start_step) * s.B / max(time.time() - s.t_start, 1e-9)
    return (f"epoch {s.step / s.steps_per_epoch:.2f}/{s.cfg.epochs}, loss "
            f"{'?' if loss is None else f'{loss:.6f}'}, lr {s.lr:.2g}, {rate:.1f} samples/s")


def after_step(s, loss, interrupted):
    """The progress line, a log.jsonl record every --log-every steps, `evaluate` every --eval-every; True (after
    saving last.pt) when the run stops here: --stop-after or a Ctrl-C."""
    step, stop, args = s.step, False, s.args
    end = step == s.total_steps
    logs, evals = step % args.log_every == 0 or end, step % args.eval_every == 0 or end
    # reading a CUDA loss waits for the GPU: there it is read only where it is logged or saved (and a Ctrl-C is
    # acted on there); on the CPU it is read every step, as the non-finite check wants
    if s.device == "cpu" or logs or evals or step == args.stop_after:
        s.metrics["loss"], stop = read_loss(s, loss, interrupted)
    s.progress.update(1, info=step_info(s))
    if logs:
        with together(s):
            log(s, {"step": step, "epoch": step / s.steps_per_epoch, "loss": s.metrics["loss"], "lr": s.lr})
    if evals:
        evaluate(s)
    if stop or step == args.stop_after:
        with together(s):
            checkpoint(s, s.last_path)
        s.interrupted = stop
        return True
    return False


def train_loop(s):
    """Steps from s.step to total_steps under a data.Progress line (to stdout, so that only rank 0 shows it),
    each `train_step` then `after_step`; Ctrl-C is `sigint_handler`'s. A resumed run takes the same batches
    (the epoch's order is seeded by seed and epoch). Returns the metrics."""
    interrupted, perm = [], None
    previous_handler = signal.signal(signal.SIGINT, sigint_handler(s, interrupted))
    s.start_step, s.t_start, s.lr = s.step, time.time(), s.cfg.lr
    desc = "train" if s.step == 0 else f"train from step {s.step}"
    s.progress = data.Progress(s.total_steps - s.step, desc, unit="steps", stream=sys.stdout)
    stopped = False
    s.model.train()
    try:
        while s.step < s.total_steps and not stopped:
            epoch, pos = divmod(s.step, s.steps_per_epoch)
            if perm is None or pos == 0:  # the epoch's order depends on (seed, epoch) only
                g_epoch = torch.Generator().manual_seed(s.run["seed"] * 1_000_003 + epoch)
                perm = torch.randperm(len(s.train_ds), generator=g_epoch)
            stopped = after_step(s, train_step(s, perm), interrupted)
    finally:
        signal.signal(signal.SIGINT, previous_handler)
        s.progress.close(info=step_info(s))
        s.progress = None
    if stopped and s.interrupted:
        interrupted_exit(s)
    if stopped:
        print(f"stopped at step {s.step}/{s.total_steps}; saved {s.last_path} (continue with --resume --out {s.args.out})")
    else:
        print(f"done: {s.step} steps in {fmt_time(time.time() - s.t_start)}; best val MPJPE "
              f"{s.metrics['best_val_mpjpe']:.1f} mm at step {s.metrics.get('best_step')}; {s.best_path}")
        with together(s):
            log(s, {"step": s.step, "done": True})  # the run finished (read_log drops it on a resume)
    return s.metrics


def interrupted_exit(s):
    """Ctrl-C's one line (on stderr) and exit code 130: where the run was and what OUT/last.pt holds now. A first
    Ctrl-C in training saves last.pt after the step in flight; a second one, or one before the first step (the data
    build, the setup), leaves the last saved last.pt as it is; --resume continues from it exactly."""
    if __name__ == "__main__":  # the run ends here: a repeated Ctrl-C while Python exits is ignored
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    started = s.start_step is not None and s.step != s.start_step
    more = f" (continue with --resume --out {s.args.out})"
    if s.saved is None and s.log_file is not None and s.rank == 0 and not s.args.resume:
        s.log_file.close()  # a new run with no checkpoint yet leaves no log.jsonl: OUT can be given again as it is
        s.log_file = None
        os.remove(s.log_path)
    if s.saved is None:
        line = f"interrupted {f'at step {s.step}' if started else 'before the first step'}: nothing saved"
    elif not started:
        line = f"interrupted before the first step: {s.last_path} is kept, at step {s.saved}{more}"
    elif s.saved == s.step:
        line = f"interrupted at step {s.step}: saved {s.last_path}{more}"
    else:
        line = f"interrupted at step {s.step}, before it was saved: {s.last_path} holds step {s.saved}{more}"
    print(line, file=sys.stderr, flush=True)
    raise SystemExit(130)


def main(argv=None):
    """python train.py [flags] (`cli`). Under torchrun (WORLD_SIZE > 1) rank 0 alone prints, and a failure ends every
    process with the same exit code and without a traceback (`leave`)."""
    if signal.getsignal(signal.SIGINT) is _interrupted_while_loading:  # from here on Ctrl-C is KeyboardInterrupt
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if int(os.environ.get("WORLD_SIZE", "1")) == 1:
        return cli(argv)
    quiet = open(os.devnull, "w") if int(os.environ.get("RANK", "0")) > 0 else None
    with contextlib.redirect_stdout(quiet or sys.stdout), contextlib.redirect_stderr(quiet or sys.stderr):
        try:
            return cli(argv)
        except SystemExit as e:
            if exit_code(e):
                leave(e)
            raise


def cli(argv):
    """The flags, their checks that need nothing read, then run_training. Exit codes: 2 for a flag refused, 1 for a
    run that failed, 130 for Ctrl-C; each with one line."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.resume and args.overwrite:
        parser.error("--resume continues the run in --out and --overwrite replaces it; give one of them")
    if args.profile and not args.bench:
        parser.error("--profile profiles --bench's steps; give --bench too")
    if args.bench and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        parser.error("--bench times one process; run it without torchrun")
    if args.threads:
        torch.set_num_threads(args.threads)
    return run_training(parser, args)


def run_training(parser, args):
    """cli after the flags: `start`, then --dry-run's or --bench's result or the training loop. A Ctrl-C anywhere
    is one line and exit code 130 (`interrupted_exit`)."""
    s = types.SimpleNamespace(args=args, rank=0, world=1, saved=None, step=None, start_step=None, progress=None,
                              log_file=None, old_run=[], **{f"{n}_path": os.path.join(args.out, f"{n}.{e}")
                                                for n, e in (("last", "pt"), ("best", "pt"), ("log", "jsonl"))})
    try:
        ready = start(s, parser)
        result = train_loop(s) if ready is True else ready
    except KeyboardInterrupt:
        interrupted_exit(s)
    finally:
        if s.log_file is not None:
            with contextlib.suppress(OSError):  # a write that failed was reported already
                s.log_file.close()
        if s.old_run:  # failed before its first checkpoint: the old run stays as it was, without this run's log
            with contextlib.suppress(OSError):
                os.remove(s.log_path)
    if dist.is_initialized():  # after a failure the group stays up: `leave` agrees on the exit code through it
        dist.barrier()  # every process done with its collectives: destroying the group under a peer's aborts it
        dist.destroy_process_group()
    return result


def start(s, parser):
    """The config (printed), then --dry-run's config or --bench's numbers, or: the checks that read nothing big
    (--out, --data-root), the process group under torchrun, the data, the model and log.jsonl; True then."""
    args, device = s.args, resolve_device(s.args.device)
    s.cfg, s.run, ckpt, model, explicit = configure(parser, args)
    s.saved = ckpt["step"] if ckpt is not None else None
    print("config:\n" + "\n".join(f"  {k} = {v}" for k, v in dataclasses.asdict(s.cfg).items()))
    print("run: " + ", ".join(f"{k}={v}" for k, v in s.run.items()) + f", device={device}, out={args.out}")
    if args.dry_run:
        return s.cfg
    if args.bench:
        return bench(s.cfg, device, args.bench_steps, args.peak_size, args.profile)
    check_space(args.out, check_out(args.out, args.resume, args.overwrite), s.cfg, model)
    s.rank, s.world, s.device = init_distributed(device, s.cfg.batch_size)
    load_data(s, explicit, ckpt)
    setup(s, ckpt, model)
    with together(s):
        if s.rank == 0:
            open_log(s, resumed=ckpt is not None)
    return True


if __name__ == "__main__":
    main()
