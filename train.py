"""
Train Point2Pose (WACV 2026) on the toy MVPose3D data, or on real data converted to npz.

    python train.py                             # OT-CFM, the cpu preset (about 15 minutes on 2 cores)
    python train.py --generative dm --out runs/dm
    python train.py --preset paper              # Point2PoseConfig() as the paper writes it: lr 1e-4, 30 epochs
    python train.py --dry-run [flags]           # print the resolved config and exit
    python train.py --resume --out runs/dm      # continue runs/dm/last.pt exactly where it stopped
    python train.py --bench                     # step time, samples/s, GFLOP/s against the matmul peak
    python train.py --model movin --out runs/movin   # the baseline MOVIN (tab:cmp_baselines), lr 1e-4, no schedule

The optimisation is the paper's (subsec:exp_imple, sec:supp_exp_detail): AdamW, weight decay 1e-4,
batch 32, T = 4, N = 256, I = 20, and "30 epochs, halving the learning rate after 20 epochs", i.e.
the rate is halved after two thirds of the steps. The cpu preset (point2pose.PRESETS) trains 9 epochs
at 3e-4 and adds the history augmentations and the heading frame; each flag overrides the preset.
--model movin trains the baseline MOVIN (point2pose.Movin) with point2pose.MOVIN_PRESETS instead: the
paper's lr 1e-4 and no schedule (sec:supp_exp_detail), 120 epochs with --preset paper; with --preset cpu
the epochs are chosen so that its run costs about the wall time of Point2Pose's default run (a MOVIN
step is cheaper: one pass, no denoiser iterations), 15 epochs.
Validation (and best.pt) uses the "val" split, whose subjects are neither trained on nor tested.
Every field of Point2PoseConfig is a flag; the resolved config is printed at start and stored in
the checkpoint, which is a plain dict read back with torch.load(..., weights_only=True).
"""

import argparse
import dataclasses
import functools
import json
import math
import os
import signal
import sys
import time

import torch

import data
from point2pose import (FIELD_CHOICES, FIELD_RANGES, MOVIN_PRESETS, NONNEGATIVE, POSITIVE, PRESETS, Point2PoseConfig,
                        Range, angular_error, build_model, median, mpjpe, time_call)

FORMAT = "point2pose-v1"  # the checkpoint's "format" entry; sample.py refuses files without it

# -----------------------------------------------------------------------------
# config <-> flags <-> plain dict


def _field_default(f):
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def _bool(s):
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {s!r}")


def _int_tuple(s):
    return tuple(int(v) for v in s.split(",") if v.strip() != "")


def number(allowed, integer=True):
    """argparse type= that parses an int (or a float) and refuses values outside `allowed` (a point2pose.Range),
    so a bad value is one error line before any data loads or any file is written."""
    def parse(s):
        try:
            x = int(s) if integer else float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if integer else 'a number'}, got {s!r}")
        if x not in allowed:
            raise argparse.ArgumentTypeError(f"must be {'an integer' if integer else 'a finite number'} {allowed}, got {s}")
        return x
    parse.__name__ = "int" if integer else "float"
    return parse


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose errors are one line, 'error: ...' and exit code 2 (--help shows the usage)."""

    def error(self, message):
        self.exit(2, f"error: {message}\n")


def add_config_flags(parser):
    """One flag per field of Point2PoseConfig, generated from the dataclass (no hand-kept list)."""
    group = parser.add_argument_group("model and optimisation (Point2PoseConfig fields)")
    for f in dataclasses.fields(Point2PoseConfig):
        default = _field_default(f)
        text = f.metadata.get("help", f.name.replace("_", " "))
        kw = dict(dest=f.name, default=argparse.SUPPRESS, help=f"{text} (default: {default})")
        if isinstance(default, bool):  # --no-global sets True, --no-global=false sets False
            kw.update(nargs="?", const=True, type=_bool, metavar="BOOL")
        elif isinstance(default, tuple):
            kw.update(type=_int_tuple, metavar="I,J,...")
            kw["help"] += "; write --parents=-1,0,... since the list starts with '-'"
        elif f.name in FIELD_RANGES:
            kw["type"] = number(FIELD_RANGES[f.name], integer=isinstance(default, int))
        elif default is None:
            kw["type"] = float if "float" in str(f.type) else int if "int" in str(f.type) else str
        else:
            kw["type"] = type(default)
        if f.name in FIELD_CHOICES:
            kw["choices"] = FIELD_CHOICES[f.name]
        group.add_argument("--" + f.name.replace("_", "-"), **kw)


def config_to_dict(cfg):
    """dataclasses.asdict with tuples as lists: plain data for the checkpoint and the json."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}


def config_from_dict(d):
    """Rebuild a Point2PoseConfig from a checkpoint's dict; ValueError names the first bad field. A checkpoint
    written before MOVIN existed is a Point2Pose one: `model` and MOVIN's own fields are the only ones that may
    be absent (they change nothing in a Point2Pose model)."""
    fields = {f.name: f for f in dataclasses.fields(Point2PoseConfig)}
    if d.get("model", "point2pose") == "point2pose":
        d = {"model": "point2pose", **{k: _field_default(fields[k]) for k in ("z_dim", "beta", "experts")}, **d}
    for k in d:
        if k not in fields:
            raise ValueError(f"checkpoint from another config: unknown field {k!r}")
    for k in fields:
        if k not in d:
            raise ValueError(f"checkpoint from another config: field {k!r} is missing")
    kw = {}
    for k, v in d.items():
        default = _field_default(fields[k])
        kw[k] = tuple(v) if isinstance(default, tuple) and isinstance(v, (list, tuple)) else v
    return Point2PoseConfig(**kw)


def model_name(cfg):
    """The name of cfg's model in logs: Point2Pose_cfm, Point2Pose_dm or MOVIN."""
    return "MOVIN" if cfg.model == "movin" else f"Point2Pose_{cfg.generative}"


def format_config(cfg):
    return "\n".join(f"  {k} = {v}" for k, v in dataclasses.asdict(cfg).items())


# -----------------------------------------------------------------------------
# checkpoints: a plain dict, written atomically, read with weights_only=True


class CheckpointError(Exception):
    """A checkpoint that cannot be used or written; str(e) is one line for the user."""


def save_checkpoint(path, ckpt):
    """torch.save to path.tmp, then os.replace: a crash never leaves a torn checkpoint. A failed write (a full
    disk) removes the temporary file, keeps the previous checkpoint and raises CheckpointError."""
    tmp = path + ".tmp"
    try:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        torch.save(ckpt, tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as e:  # torch's zip writer reports a full disk as a RuntimeError
        if os.path.exists(tmp):
            os.remove(tmp)
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise CheckpointError(f"could not write {path} ({first}); the previous checkpoints are kept") from None


def load_checkpoint(path, device="cpu"):
    """Read a Point2Pose checkpoint and rebuild its model from its own config.

    Returns (model, cfg, ckpt). Raises CheckpointError with one line for a missing, truncated,
    foreign or mismatched file. torch.load(weights_only=True) only rebuilds tensors and plain
    containers, so a file crafted to run code when unpickled is refused before anything runs.
    """
    import pickle
    if not os.path.isfile(path):
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{path}: refused to unpickle (not plain tensors and containers, nothing was run): {first}")
    except Exception as e:  # a truncated zip, a text file, an empty file...
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{path}: not a readable torch checkpoint (truncated or corrupt?): {first}")
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a Point2Pose checkpoint (no 'format': '{FORMAT}' entry)")
    missing = [k for k in ("config", "model", "step") if k not in ckpt]
    if missing or not isinstance(ckpt["config"], dict) or not isinstance(ckpt["model"], dict):
        raise CheckpointError(f"{path}: not a Point2Pose checkpoint (missing or malformed {missing or ['config/model']})")
    try:
        cfg = config_from_dict(ckpt["config"])
        model = build_model(cfg)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: {e}")
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        detail = lines[1] if len(lines) > 1 else lines[0]
        raise CheckpointError(f"{path}: weights do not match the checkpoint's config: {detail[:300]}")
    return model.to(device), cfg, ckpt


# -----------------------------------------------------------------------------
# data: in memory, batched by indexing with a seeded permutation (no DataLoader workers)


@functools.lru_cache(maxsize=8)  # read-only; sample.py --tables and the tests load each set once per process
def make_dataset(spec, split, T, N, size="default", views=1, root="data_cache"):
    """--dataset toy -> ToyMVPose3D(split): "train", "val" (chooses best.pt), "test" or "novel_sensor".
    npz:TRAIN.npz,VAL.npz -> NpzSequences: training reads the first file and validates on the second;
    evaluation (split "test") reads the last file named, so sample.py takes npz:TEST.npz."""
    if spec == "toy":
        return data.ToyMVPose3D(split, T=T, N=N, views=views, size=size, root=root)
    if spec.startswith("npz:"):
        paths = spec[4:].split(",")
        if split in ("train", "val") and len(paths) != 2:
            raise SystemExit(f"error: training on npz data needs --dataset npz:TRAIN.npz,VAL.npz, got {spec!r}")
        if split == "novel_sensor":
            raise SystemExit("error: the novel_sensor split exists only for the toy data")
        return data.NpzSequences({"train": paths[0], "val": paths[-1]}.get(split, paths[-1]), T=T, N=N)
    raise SystemExit(f"error: --dataset must be toy or npz:TRAIN.npz,VAL.npz, got {spec!r}")


def get_batch(ds, idx, device):
    """Stack dataset items idx into (B, T, N, 3) points, (B, T-1, J, 9) history, (B, J, 9) target."""
    items = [ds[int(i)] for i in idx]
    return {k: torch.stack([torch.as_tensor(it[k]) for it in items]).float().to(device)
            for k in ("points", "history", "target")}


def resolve_device(name):
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda but torch.cuda.is_available() is False")
    return name


def fmt_time(s):
    s = int(max(s, 0))
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


# -----------------------------------------------------------------------------
# validation on the "val" split (its own subjects), ground-truth history


@torch.no_grad()
def validate(model, val, seed, chunk=64):
    """MPJPE (mm) and angular error (deg) of model.sample on the fixed validation windows."""
    model.eval()
    g = torch.Generator(val["points"].device).manual_seed(seed)
    preds = [model.sample(val["points"][s:s + chunk], val["history"][s:s + chunk], generator=g)
             for s in range(0, len(val["points"]), chunk)]
    model.train()
    pred, gt = torch.cat(preds), val["target"]  # (V, J, 9)
    return mpjpe(pred[..., :3], gt[..., :3]), angular_error(pred[..., 3:], gt[..., 3:])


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


def bench(cfg, device, steps, peak_size=2048):
    from torch.utils.flop_counter import FlopCounterMode
    B = cfg.batch_size
    print(f"bench: {model_name(cfg)}, B={B} T={cfg.T} N={cfg.N} J={cfg.J} I={cfg.I}, device {device}, "
          f"{torch.get_num_threads()} threads, {'CPU' if torch.device(device).type == 'cpu' else 'wall'} time")
    g = torch.Generator(device).manual_seed(0)
    torch.manual_seed(0)
    model = build_model(cfg).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    points, history, target = random_batch(cfg, B, device, g)

    def one_step():
        loss = model.loss(points, history, target, generator=g)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    with FlopCounterMode(display=False) as counter:  # forward + backward of one step
        model.loss(points, history, target, generator=g).backward()
    flops = counter.get_total_flops()
    times = time_call(one_step, device, min_time=0, min_runs=steps, warmup=2)
    dt = median(times)
    peak = matmul_peak(device, peak_size)
    achieved = flops / dt / 1e9
    print(f"bench: {dt * 1e3:.1f} ms/step (median of {steps}), {B / dt:.1f} samples/s, "
          f"{flops / 1e9:.3f} GFLOP/step (forward+backward, FlopCounterMode), {achieved:.2f} GFLOP/s achieved "
          f"vs {peak:.1f} GFLOP/s float32 matmul peak ({peak_size}^3) = {achieved / peak:.1%} of peak")
    return {"ms_per_step": dt * 1e3, "samples_per_s": B / dt, "gflop_per_step": flops / 1e9,
            "gflops": achieved, "peak_gflops": peak}


# -----------------------------------------------------------------------------
# the run's directory: checked before the data loads, never replaced by accident

RUN_FILES = ("last.pt", "best.pt", "log.jsonl")


def probe_dir(d):
    """Create directory d if needed, write and remove a probe file; raises OSError where d is not writable."""
    os.makedirs(d, exist_ok=True)
    probe = os.path.join(d, f".probe.{os.getpid()}")
    with open(probe, "w") as f:
        f.write("probe\n")
    os.remove(probe)


def check_out(out, resume, overwrite):
    """--out must be a writable directory, and one that holds a run (RUN_FILES) needs --resume or --overwrite."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise SystemExit(f"error: --out {out} is a file, not a directory")
    held = [n for n in RUN_FILES if os.path.exists(os.path.join(out, n))]
    if held and not (resume or overwrite):
        raise SystemExit(f"error: --out {out} already holds a run ({', '.join(held)}); "
                         "continue it with --resume or replace it with --overwrite")
    try:
        probe_dir(out)
    except OSError as e:
        raise SystemExit(f"error: --out {out} is not a writable directory ({e.strerror or e})")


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
        elif rec["step"] <= step:
            kept.append(line if line.endswith("\n") else line + "\n")
    return kept


def skeleton_from_data(cfg, datasets, fixed):
    """The config's J and parents from the data: a file's own skeleton (ITOP's 15 joints) replaces the SMPL
    default, unless `fixed` (--J / --parents given, or a resumed checkpoint's): then they must agree."""
    J, parents = datasets[0].J, datasets[0].parents
    if any((ds.J, ds.parents) != (J, parents) for ds in datasets):
        raise SystemExit("error: the training and test data have different skeletons (J, parents)")
    if (cfg.J, cfg.parents) == (J, parents):
        return cfg
    if fixed:
        raise SystemExit(f"error: the data's skeleton has J={J} joints, parents {list(parents)}; the config "
                         f"({fixed}) has J={cfg.J}, parents {list(cfg.parents)}")
    print(f"data: its skeleton has J={J} joints (parents {list(parents)}); the config takes it")
    return dataclasses.replace(cfg, J=J, parents=parents)


# -----------------------------------------------------------------------------
# training


def build_parser():
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS),
                   help="cpu (default): the paper plus the additions listed in point2pose.PRESETS, sized for a "
                        "15-minute CPU run; paper: Point2PoseConfig() as the paper writes it. Flags override it")
    p.add_argument("--dry-run", action="store_true", help="print the resolved config and exit without loading data")
    p.add_argument("--out", default="out", help="directory for last.pt, best.pt and log.jsonl (default: out)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"), help="default: auto (cuda if available)")
    p.add_argument("--threads", type=number(NONNEGATIVE), default=0,
                   help="torch CPU threads (default 0: torch's default; 1 helps on a shared CPU)")
    p.add_argument("--seed", type=number(NONNEGATIVE), default=None,
                   help="seeds the weights, the data order and the noise (default: 0)")
    p.add_argument("--resume", action="store_true",
                   help="continue OUT/last.pt exactly (its config, data and RNG states); flags given override its config")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run in OUT (without it, an OUT holding last.pt, best.pt or log.jsonl is refused)")
    p.add_argument("--dataset", default=None, help="toy or npz:TRAIN.npz,VAL.npz (data.NPZ_LAYOUT; default: toy)")
    p.add_argument("--data-size", default=None, choices=("tiny", "default", "full"), help="toy data size (default: default)")
    p.add_argument("--views", type=number(Range(1, 4)), default=None,
                   help="toy sensors fused per frame, 1 to 4 (default: 1, as in the paper)")
    p.add_argument("--data-root", default="data_cache", help="cache folder of the toy data (default: data_cache)")
    p.add_argument("--eval-every", type=number(POSITIVE), default=200,
                   help="steps between validation lines and checkpoints (default: 200)")
    p.add_argument("--val-windows", type=number(POSITIVE), default=256, help="windows of the val split in each validation (default: 256)")
    p.add_argument("--log-every", type=number(POSITIVE), default=20, help="steps between progress lines (default: 20)")
    p.add_argument("--stop-after", type=number(POSITIVE), default=None,
                   help="save last.pt and stop after this step, as Ctrl-C would (the schedule is unchanged, for --resume)")
    p.add_argument("--bench", action="store_true", help="time training steps at the configured (paper's) setting and exit")
    p.add_argument("--bench-steps", type=number(POSITIVE), default=10, help="timed steps of --bench (default: 10)")
    p.add_argument("--peak-size", type=number(POSITIVE), default=2048,
                   help="n of the n^3 matmul that measures --bench's peak (default: 2048)")
    add_config_flags(p)
    return p


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.resume and args.overwrite:
        parser.error("--resume continues the run in --out and --overwrite replaces it; give one of them")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    explicit = {f.name: getattr(args, f.name) for f in dataclasses.fields(Point2PoseConfig) if hasattr(args, f.name)}
    last_path, best_path, log_path = (os.path.join(args.out, n) for n in ("last.pt", "best.pt", "log.jsonl"))

    ckpt = None
    if args.resume:
        try:
            model, cfg, ckpt = load_checkpoint(last_path)
        except CheckpointError as e:
            raise SystemExit(f"error: --resume: {e}")
        if explicit:  # flags given with --resume override the checkpoint's config; the weights must still fit
            try:
                cfg = dataclasses.replace(cfg, **explicit)
            except ValueError as e:
                parser.error(str(e))
            model = build_model(cfg)
            try:
                model.load_state_dict(ckpt["model"])
            except RuntimeError as e:
                raise SystemExit(f"error: --resume: the flags {sorted(explicit)} change the model's shape: "
                                 f"{str(e).splitlines()[-1].strip()[:200]}")
        run = dict(ckpt.get("run", {}))
    else:
        try:
            presets = MOVIN_PRESETS if explicit.get("model") == "movin" else PRESETS
            cfg = Point2PoseConfig(**{**presets[args.preset], **explicit})
        except ValueError as e:  # fields that do not fit together, e.g. --N 16 under the G = 32 patches
            parser.error(str(e))
        run = {"preset": args.preset}
    for k, default in (("seed", 0), ("dataset", "toy"), ("data_size", "default"), ("views", 1)):
        if getattr(args, k) is not None:
            run[k] = getattr(args, k)
        run.setdefault(k, default)
    print("config:\n" + format_config(cfg))
    print("run: " + ", ".join(f"{k}={v}" for k, v in run.items()) + f", device={device}, out={args.out}")

    if args.dry_run:
        return cfg
    if args.bench:
        return bench(cfg, device, args.bench_steps, args.peak_size)

    # data: the training windows, and a fixed set of windows of the validation split (its own subjects; never the
    # test split, which only sample.py reads). The toy world is the same for every --seed.
    t0 = time.time()
    check_out(args.out, args.resume, args.overwrite)
    kw = dict(size=run["data_size"], views=run["views"], root=args.data_root)
    run["val_split"] = "val"
    try:  # a malformed npz, or sequences shorter than T: one line, nothing written
        train_ds = make_dataset(run["dataset"], "train", cfg.T, cfg.N, **kw)
        val_ds = make_dataset(run["dataset"], "val", cfg.T, cfg.N, **kw)
    except ValueError as e:
        raise SystemExit(f"error: {e}")
    fixed = "the checkpoint's" if ckpt is not None else ", ".join(f"--{k}" for k in ("J", "parents") if k in explicit)
    cfg = skeleton_from_data(cfg, (train_ds, val_ds), fixed)
    n_val = min(args.val_windows, len(val_ds))
    val_idx = torch.linspace(0, len(val_ds) - 1, n_val).round().long().unique()
    val = get_batch(val_ds, val_idx, device)
    ref = baselines(val)
    print(f"data: {len(train_ds)} training windows, {len(val_ds)} validation windows ({len(val_idx)} used), "
          f"{time.time() - t0:.1f}s")

    B = cfg.batch_size
    steps_per_epoch = max(1, len(train_ds) // B)  # the last partial batch of an epoch is dropped
    total_steps = max(1, int(round(cfg.epochs * steps_per_epoch)))
    if getattr(cfg, "max_steps", None):
        total_steps = min(total_steps, cfg.max_steps)
    decay_step = int(total_steps * 2 / 3)  # "halving the learning rate after 20 [of 30] epochs"
    if cfg.model == "movin":  # "We do not utilize learning rate scheduling when training MOVIN"
        decay_step = total_steps

    # model, optimizer, and the two random streams: torch's global one (weights, dropout) and the
    # generator of the loss's noise and i draws; both are stored so a resumed run is exact
    if ckpt is None:
        torch.manual_seed(run["seed"])
        model = build_model(cfg)
    model = model.to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator(device).manual_seed(run["seed"])
    step, metrics = 0, {"best_val_mpjpe": math.inf}
    if ckpt is not None:
        optimizer.load_state_dict(ckpt["optimizer"])
        gen.set_state(ckpt["rng"]["generator"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        if device == "cuda" and "cuda" in ckpt["rng"]:
            torch.cuda.set_rng_state(ckpt["rng"]["cuda"])
        step, metrics = ckpt["step"], dict(ckpt["metrics"])
        print(f"resumed {last_path} at step {step}")
    n_params = sum(p.numel() for p in model.parameters())
    schedule = f"halved at step {decay_step}" if decay_step < total_steps else "constant"
    print(f"model: {model_name(cfg)}, {n_params / 1e6:.2f}M parameters; {total_steps} steps "
          f"({cfg.epochs} epochs of {steps_per_epoch}), lr {cfg.lr:g} {schedule}")
    print(f"baselines on the validation windows: repeat last frame {ref['repeat_last_mpjpe']:.1f} mm"
          + (f", constant velocity {ref['const_vel_mpjpe']:.1f} mm" if "const_vel_mpjpe" in ref else ""))

    # log.jsonl: one line per progress / validation line; on resume, drop what came after the checkpoint.
    # A new run (--overwrite) removes the old run's checkpoints, so best.pt is never an older run's.
    old = read_log(log_path, step) if ckpt is not None else []
    for path in (last_path, best_path) if ckpt is None else ():
        if os.path.exists(path):
            os.remove(path)
    log_file = open(log_path, "w")
    log_file.writelines(old)

    def log(rec):
        try:
            log_file.write(json.dumps(rec) + "\n")
            log_file.flush()
        except OSError as e:
            raise SystemExit(f"error: could not write {log_path} ({e.strerror or e}); the checkpoints are kept")

    def checkpoint(path):
        try:
            save_checkpoint(path, {
                "format": FORMAT, "config": config_to_dict(cfg), "model": model.state_dict(),
                "optimizer": optimizer.state_dict(), "step": step, "epoch": step // steps_per_epoch,
                "metrics": metrics, "run": run,
                "rng": {"torch": torch.get_rng_state(), "generator": gen.get_state(),
                        **({"cuda": torch.cuda.get_rng_state()} if device == "cuda" else {})}})
        except CheckpointError as e:
            raise SystemExit(f"error: {e}")

    # Ctrl-C: finish the step in flight, save last.pt, exit; a second Ctrl-C quits at once
    interrupted = []

    def on_sigint(signum, frame):
        if interrupted:
            raise KeyboardInterrupt
        interrupted.append(True)
        print("\ninterrupt: saving last.pt after this step (Ctrl-C again to quit without saving)", flush=True)

    previous_handler = signal.signal(signal.SIGINT, on_sigint)
    perm, start_step, t_start, t_log, step_log = None, step, time.time(), time.time(), step
    model.train()
    try:
        while step < total_steps:
            epoch, pos = divmod(step, steps_per_epoch)
            if perm is None or pos == 0:  # the epoch's order depends on (seed, epoch) only
                g_epoch = torch.Generator().manual_seed(run["seed"] * 1_000_003 + epoch)
                perm = torch.randperm(len(train_ds), generator=g_epoch)
            batch = get_batch(train_ds, perm[pos * B:(pos + 1) * B], device)
            lr = cfg.lr * (0.5 if step >= decay_step else 1.0)
            for group in optimizer.param_groups:
                group["lr"] = lr

            loss = model.loss(batch["points"], batch["history"], batch["target"], generator=gen)
            if not torch.isfinite(loss):
                kept = f"the last good checkpoint is {last_path}" if os.path.exists(last_path) else "no checkpoint was written yet"
                raise SystemExit(f"error: non-finite loss ({loss.item()}) at step {step + 1}; stopping, {kept}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            metrics["loss"] = loss.item()

            if step % args.log_every == 0 or step == total_steps:
                now = time.time()
                rate = (step - step_log) * B / max(now - t_log, 1e-9)
                eta = (total_steps - step) * (now - t_start) / (step - start_step)
                print(f"step {step}/{total_steps} | epoch {step / steps_per_epoch:.2f}/{cfg.epochs} | loss {metrics['loss']:.6f} "
                      f"| lr {lr:.2g} | {rate:.1f} samples/s | ETA {fmt_time(eta)}", flush=True)
                log({"step": step, "epoch": step / steps_per_epoch, "loss": metrics["loss"], "lr": lr})
                t_log, step_log = now, step

            if step % args.eval_every == 0 or step == total_steps:
                t_val = time.time()
                val_mpjpe, val_ang = validate(model, val, seed=run["seed"] + 1)
                metrics.update(val_mpjpe=val_mpjpe, val_angular=val_ang, val_step=step, **ref)
                better = val_mpjpe < metrics["best_val_mpjpe"]
                if better:
                    metrics["best_val_mpjpe"], metrics["best_step"] = val_mpjpe, step
                print(f"val step {step}: MPJPE {val_mpjpe:.1f} mm, angular error {val_ang:.2f} deg "
                      f"(repeat last {ref['repeat_last_mpjpe']:.1f} mm; gt history, {len(val_idx)} val windows, "
                      f"{time.time() - t_val:.1f}s){' *best' if better else ''}", flush=True)
                log({"step": step, "val_mpjpe": val_mpjpe, "val_angular": val_ang})
                checkpoint(last_path)
                if better:
                    checkpoint(best_path)

            if interrupted or step == args.stop_after:
                checkpoint(last_path)
                print(f"stopped at step {step}/{total_steps}; saved {last_path} (continue with --resume --out {args.out})")
                break
        else:
            print(f"done: {step} steps in {fmt_time(time.time() - t_start)}; best val MPJPE "
                  f"{metrics['best_val_mpjpe']:.1f} mm at step {metrics.get('best_step')}; {best_path}")
    finally:
        signal.signal(signal.SIGINT, previous_handler)
        try:
            log_file.close()
        except OSError:  # the write that failed was reported already
            pass
    return metrics


if __name__ == "__main__":
    main()
