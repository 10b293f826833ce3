"""
Train Point2Pose (WACV 2026) on the toy MVPose3D data, or on real data converted to npz.

    python train.py                             # OT-CFM, the cpu preset (about 15 minutes on 2 cores)
    python train.py --generative dm --out runs/dm
    python train.py --preset paper              # Point2PoseConfig() as the paper writes it: lr 1e-4, 30 epochs
    python train.py --dry-run [flags]           # print the resolved config and exit
    python train.py --resume --out runs/dm      # continue runs/dm/last.pt exactly where it stopped
    python train.py --bench                     # step time, samples/s, GFLOP/s against the matmul peak
    python train.py --model movin --out runs/movin   # the baseline MOVIN (tab:cmp_baselines), lr 1e-4, no schedule
    torchrun --nproc_per_node K train.py --batch-size 32  # DDP: K processes (GPUs) share each global batch of 32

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
import contextlib
import dataclasses
import datetime
import functools
import json
import math
import os
import signal
import time
import types

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

import data
from point2pose import (FIELD_CHOICES, FIELD_RANGES, MOVIN_PRESETS, NONNEGATIVE, POSITIVE, PRESETS, Point2PoseConfig,
                        Range, angular_error, build_model, median, mpjpe, time_call, to_device)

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
def make_dataset(spec, split, T, N, size="default", views=1, root="data_cache", gpc=False):
    """--dataset toy -> ToyMVPose3D(split): "train", "val" (chooses best.pt), "test" or "novel_sensor".
    npz:TRAIN.npz,VAL.npz -> NpzSequences: training reads the first file and validates on the second;
    evaluation (split "test") reads the last file named, so sample.py takes npz:TEST.npz. gpc: sec:supp_gpc
    on every cloud before FPS."""
    if spec == "toy":
        return data.ToyMVPose3D(split, T=T, N=N, views=views, size=size, root=root, gpc=gpc)
    if spec.startswith("npz:"):
        paths = spec[4:].split(",")
        if split in ("train", "val") and len(paths) != 2:
            raise SystemExit(f"error: training on npz data needs --dataset npz:TRAIN.npz,VAL.npz, got {spec!r}")
        if split == "novel_sensor":
            raise SystemExit("error: the novel_sensor split exists only for the toy data")
        return data.NpzSequences({"train": paths[0], "val": paths[-1]}.get(split, paths[-1]), T=T, N=N, gpc=gpc)
    raise SystemExit(f"error: --dataset must be toy or npz:TRAIN.npz,VAL.npz, got {spec!r}")


def get_batch(ds, idx, device):
    """Stack dataset items idx into (B, T, N, 3) points, (B, T-1, J, 9) history, (B, J, 9) target, on device
    (to CUDA without waiting for the GPU: `to_device`)."""
    items = [ds[int(i)] for i in idx]
    return {k: to_device(torch.stack([torch.as_tensor(it[k]) for it in items]).float(), device)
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
        loss = model.loss(points, history, target, generator=g, check_finite=False)  # as train.py steps
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    with FlopCounterMode(display=False) as counter:  # forward + backward of one step
        model.loss(points, history, target, generator=g).backward()
    flops = counter.get_total_flops()
    if str(device).startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    times = time_call(one_step, device, min_time=0, min_runs=steps, warmup=2)
    dt = median(times)
    mem = torch.cuda.max_memory_allocated() / 1e9 if str(device).startswith("cuda") else None
    peak = matmul_peak(device, peak_size)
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
        elif rec["step"] <= step and not rec.get("done"):  # a resumed run writes its own "done" when it ends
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


def explicit_fields(args):
    """The Point2PoseConfig fields given as flags (unset flags are absent from the parsed args)."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(Point2PoseConfig) if hasattr(args, f.name)}


def resolve_config(args):
    """The config a new run of these flags trains: the preset (MOVIN_PRESETS with --model movin), then the
    flags given. ValueError for fields that do not fit together."""
    explicit = explicit_fields(args)
    presets = MOVIN_PRESETS if explicit.get("model") == "movin" else PRESETS
    return Point2PoseConfig(**{**presets[args.preset], **explicit})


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
    p.add_argument("--gpc", action="store_true", default=None,
                   help="filter every cloud with GPC (sec:supp_gpc, data.gpc) before FPS, as the paper does for the "
                        "noisy LiDARHuman26M; recorded in the checkpoint, so sample.py applies it too")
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


def configure(parser, args):
    """The run's config: OUT/last.pt's with --resume (flags given override it; the weights must still fit), else
    the preset's with the flags over it. Returns cfg, run (preset, seed, data), ckpt (or None), model (or None)
    and the flags given for config fields."""
    explicit = explicit_fields(args)
    ckpt, model = None, None
    if args.resume:
        try:
            model, cfg, ckpt = load_checkpoint(os.path.join(args.out, "last.pt"))
        except CheckpointError as e:
            raise SystemExit(f"error: --resume: {e}")
        if explicit:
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
            cfg = resolve_config(args)
        except ValueError as e:  # fields that do not fit together, e.g. --N 16 under the G = 32 patches
            parser.error(str(e))
        run = {"preset": args.preset}
    for k, default in (("seed", 0), ("dataset", "toy"), ("data_size", "default"), ("views", 1), ("gpc", False)):
        if getattr(args, k) is not None:
            run[k] = getattr(args, k)
        run.setdefault(k, default)
    return cfg, run, ckpt, model, explicit


def init_distributed(device, batch_size):
    """(rank, world, device) from torchrun's environment. WORLD_SIZE > 1 starts torch.distributed: gloo on the
    CPU, nccl on CUDA with LOCAL_RANK's GPU per process; batch_size is the global batch and must split evenly.
    Without torchrun (WORLD_SIZE unset or 1) nothing starts: (0, 1, device)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1, device
    if batch_size % world:
        raise SystemExit(f"error: --batch-size {batch_size} is the global batch; it must be divisible by the "
                         f"{world} processes of torchrun")
    if device == "cuda":
        device = f"cuda:{int(os.environ['LOCAL_RANK'])}"
        torch.cuda.set_device(device)
    # the others may wait at a barrier while rank 0 builds the toy set or validates: minutes, not nccl's default 10
    dist.init_process_group("nccl" if device.startswith("cuda") else "gloo", timeout=datetime.timedelta(minutes=60))
    return dist.get_rank(), world, device


def barrier(s):
    if s.world > 1:
        dist.barrier()


def load_data(s, explicit, ckpt):
    """The training windows and a fixed set of windows of the validation split (its own subjects; never the test
    split, which only sample.py reads); the toy world is the same for every --seed. Under torchrun rank 0 reads
    (and on first use builds) the data first, the others after it. Returns the config with the data's skeleton."""
    t0, kw = time.time(), dict(size=s.run["data_size"], views=s.run["views"], root=s.args.data_root, gpc=s.run["gpc"])
    s.run["val_split"] = "val"
    if s.rank > 0:
        barrier(s)
    try:  # a malformed npz, or sequences shorter than T: one line, nothing written
        s.train_ds = make_dataset(s.run["dataset"], "train", s.cfg.T, s.cfg.N, **kw)
        val_ds = make_dataset(s.run["dataset"], "val", s.cfg.T, s.cfg.N, **kw)
    except ValueError as e:
        raise SystemExit(f"error: {e}")
    if s.rank == 0:
        barrier(s)
    fixed = "the checkpoint's" if ckpt is not None else ", ".join(f"--{k}" for k in ("J", "parents") if k in explicit)
    s.cfg = skeleton_from_data(s.cfg, (s.train_ds, val_ds), fixed)
    val_idx = torch.linspace(0, len(val_ds) - 1, min(s.args.val_windows, len(val_ds))).round().long().unique()
    s.val, s.n_val = get_batch(val_ds, val_idx, s.device), len(val_idx)
    s.ref = baselines(s.val)
    print(f"data: {len(s.train_ds)} training windows, {len(val_ds)} validation windows ({s.n_val} used), "
          f"{time.time() - t0:.1f}s")


def setup(s, ckpt, model):
    """The schedule, the model (DDP-wrapped under torchrun), AdamW and the two random streams: torch's global one
    (weights, dropout) and the generator `gen` of the loss's noise and level draws. Both are stored, so a resumed
    run is exact; every process draws the same `gen` stream, the whole batch's noise (Point2Pose.loss's rows)."""
    cfg, s.B = s.cfg, s.cfg.batch_size
    s.steps_per_epoch = max(1, len(s.train_ds) // s.B)  # the last partial batch of an epoch is dropped
    s.total_steps = max(1, int(round(cfg.epochs * s.steps_per_epoch)))
    s.decay_step = int(s.total_steps * 2 / 3)  # "halving the learning rate after 20 [of 30] epochs"
    if cfg.model == "movin":  # "We do not utilize learning rate scheduling when training MOVIN"
        s.decay_step = s.total_steps
    if ckpt is None:
        torch.manual_seed(s.run["seed"])
        model = build_model(cfg)
    s.model = model.to(s.device)
    s.optimizer = torch.optim.AdamW(s.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    s.gen = torch.Generator(s.device).manual_seed(s.run["seed"])
    s.step, s.metrics = 0, {"best_val_mpjpe": math.inf}
    if ckpt is not None:
        s.optimizer.load_state_dict(ckpt["optimizer"])
        s.gen.set_state(ckpt["rng"]["generator"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        if s.device.startswith("cuda") and "cuda" in ckpt["rng"]:
            torch.cuda.set_rng_state(ckpt["rng"]["cuda"])
        s.step, s.metrics = ckpt["step"], dict(ckpt["metrics"])
        print(f"resumed {s.last_path} at step {s.step}")
    s.ddp, s.rows = None, None
    if s.world > 1:  # each process runs the model on its B / K rows; DDP averages the gradients
        b = s.B // s.world
        s.rows = slice(s.rank * b, (s.rank + 1) * b)
        s.ddp = DistributedDataParallel(s.model, device_ids=[s.device] if s.device.startswith("cuda") else None,
                                        static_graph=True)  # static: the ablations leave parts unused
        print(f"torchrun: {s.world} processes ({dist.get_backend()}), each runs {b} rows of every batch of {s.B}")
    n_params = sum(p.numel() for p in s.model.parameters())
    schedule = f"halved at step {s.decay_step}" if s.decay_step < s.total_steps else "constant"
    print(f"model: {model_name(cfg)}, {n_params / 1e6:.2f}M parameters; {s.total_steps} steps "
          f"({cfg.epochs} epochs of {s.steps_per_epoch}), lr {cfg.lr:g} {schedule}")
    print(f"baselines on the validation windows: repeat last frame {s.ref['repeat_last_mpjpe']:.1f} mm"
          + (f", constant velocity {s.ref['const_vel_mpjpe']:.1f} mm" if "const_vel_mpjpe" in s.ref else ""))


def open_log(s, resumed):
    """log.jsonl: one line per progress / validation line; on resume, what came after the checkpoint is dropped.
    A new run (--overwrite) removes the old run's checkpoints, so best.pt is never an older run's. Rank 0 only."""
    s.log_file = None
    if s.rank > 0:
        return
    old = read_log(s.log_path, s.step) if resumed else []
    for path in (s.last_path, s.best_path) if not resumed else ():
        if os.path.exists(path):
            os.remove(path)
    s.log_file = open(s.log_path, "w")
    s.log_file.writelines(old)


def log(s, rec):
    if s.log_file is None:
        return
    try:
        s.log_file.write(json.dumps(rec) + "\n")
        s.log_file.flush()
    except OSError as e:
        raise SystemExit(f"error: could not write {s.log_path} ({e.strerror or e}); the checkpoints are kept")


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


def evaluate(s):
    """Validation at s.step, then last.pt (and best.pt when it is the best so far). Under torchrun rank 0 does
    both while the others wait at a barrier."""
    if s.rank == 0:
        t_val, ref = time.time(), s.ref
        val_mpjpe, val_ang = validate(s.model, s.val, seed=s.run["seed"] + 1)
        s.metrics.update(val_mpjpe=val_mpjpe, val_angular=val_ang, val_step=s.step, **ref)
        better = val_mpjpe < s.metrics["best_val_mpjpe"]
        if better:
            s.metrics["best_val_mpjpe"], s.metrics["best_step"] = val_mpjpe, s.step
        print(f"val step {s.step}: MPJPE {val_mpjpe:.1f} mm, angular error {val_ang:.2f} deg "
              f"(repeat last {ref['repeat_last_mpjpe']:.1f} mm; gt history, {s.n_val} val windows, "
              f"{time.time() - t_val:.1f}s){' *best' if better else ''}", flush=True)
        log(s, {"step": s.step, "val_mpjpe": val_mpjpe, "val_angular": val_ang})
        checkpoint(s, s.last_path)
        if better:
            checkpoint(s, s.best_path)
    barrier(s)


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
        kept = f"the last good checkpoint is {s.last_path}" if os.path.exists(s.last_path) else "no checkpoint was written yet"
        raise SystemExit(f"error: non-finite loss ({value}) at step {s.step}; stopping, {kept}")
    return value, stop


def train_step(s, perm):
    """One AdamW step on the batch at s.step of the epoch's order perm; returns the loss (a tensor, not read)."""
    pos = s.step % s.steps_per_epoch
    batch = get_batch(s.train_ds, perm[pos * s.B:(pos + 1) * s.B], s.device)
    s.lr = s.cfg.lr * (0.5 if s.step >= s.decay_step else 1.0)
    for group in s.optimizer.param_groups:
        group["lr"] = s.lr
    inputs = batch["points"], batch["history"], batch["target"]
    if s.ddp is None:  # the data was checked for NaN / inf when it loaded
        loss = s.model.loss(*inputs, generator=s.gen, check_finite=False)
    else:
        loss = s.ddp(*inputs, generator=s.gen, rows=s.rows, check_finite=False)
    s.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    s.optimizer.step()
    s.step += 1
    return loss


def train_loop(s):
    """Steps to total_steps, a progress line every --log-every steps, `evaluate` every --eval-every. Ctrl-C
    finishes the step in flight, saves last.pt and exits; a second Ctrl-C quits at once (under torchrun, which
    passes Ctrl-C on to each process, repeats are ignored: torchrun kills its processes 30 s later)."""
    interrupted, args = [], s.args

    def on_sigint(signum, frame):
        if interrupted and s.world == 1:
            raise KeyboardInterrupt
        if not interrupted:
            print("\ninterrupt: saving last.pt after this step (Ctrl-C again to quit without saving)", flush=True)
        interrupted.append(True)

    previous_handler = signal.signal(signal.SIGINT, on_sigint)
    perm, start_step, t_start, t_log, step_log = None, s.step, time.time(), time.time(), s.step
    s.model.train()
    try:
        while s.step < s.total_steps:
            epoch, pos = divmod(s.step, s.steps_per_epoch)
            if perm is None or pos == 0:  # the epoch's order depends on (seed, epoch) only
                g_epoch = torch.Generator().manual_seed(s.run["seed"] * 1_000_003 + epoch)
                perm = torch.randperm(len(s.train_ds), generator=g_epoch)
            loss = train_step(s, perm)
            step, stop, end = s.step, False, s.step == s.total_steps
            logs, evals = step % args.log_every == 0 or end, step % args.eval_every == 0 or end
            # reading a CUDA loss waits for the GPU: there it is read only where it is logged or saved (and a
            # Ctrl-C is acted on there); on the CPU it is read every step, as the non-finite check wants
            if s.device == "cpu" or logs or evals or step == args.stop_after:
                s.metrics["loss"], stop = read_loss(s, loss, interrupted)
            if logs:
                now = time.time()
                rate = (step - step_log) * s.B / max(now - t_log, 1e-9)
                eta = (s.total_steps - step) * (now - t_start) / (step - start_step)
                print(f"step {step}/{s.total_steps} | epoch {step / s.steps_per_epoch:.2f}/{s.cfg.epochs} | loss "
                      f"{s.metrics['loss']:.6f} | lr {s.lr:.2g} | {rate:.1f} samples/s | ETA {fmt_time(eta)}", flush=True)
                log(s, {"step": step, "epoch": step / s.steps_per_epoch, "loss": s.metrics["loss"], "lr": s.lr})
                t_log, step_log = now, step
            if evals:
                evaluate(s)
            if stop or step == args.stop_after:
                checkpoint(s, s.last_path)
                barrier(s)
                print(f"stopped at step {step}/{s.total_steps}; saved {s.last_path} (continue with --resume --out {args.out})")
                break
        else:
            print(f"done: {s.step} steps in {fmt_time(time.time() - t_start)}; best val MPJPE "
                  f"{s.metrics['best_val_mpjpe']:.1f} mm at step {s.metrics.get('best_step')}; {s.best_path}")
            log(s, {"step": s.step, "done": True})  # a finished run: sample.py --table --train does not resume it
    finally:
        signal.signal(signal.SIGINT, previous_handler)
    return s.metrics


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.resume and args.overwrite:
        parser.error("--resume continues the run in --out and --overwrite replaces it; give one of them")
    if args.bench and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        parser.error("--bench times one process; run it without torchrun")
    if args.threads:
        torch.set_num_threads(args.threads)
    if int(os.environ.get("RANK", "0")) > 0:  # under torchrun rank 0 alone prints (errors still reach stderr)
        with open(os.devnull, "w") as quiet, contextlib.redirect_stdout(quiet):
            return run_training(parser, args)
    return run_training(parser, args)


def run_training(parser, args):
    """main after the flags: the config, then --dry-run, --bench, or setup and the training loop."""
    device = resolve_device(args.device)
    cfg, run, ckpt, model, explicit = configure(parser, args)
    print("config:\n" + format_config(cfg))
    print("run: " + ", ".join(f"{k}={v}" for k, v in run.items()) + f", device={device}, out={args.out}")
    if args.dry_run:
        return cfg
    if args.bench:
        return bench(cfg, device, args.bench_steps, args.peak_size)
    rank, world, device = init_distributed(device, cfg.batch_size)
    s = types.SimpleNamespace(args=args, cfg=cfg, run=run, device=device, rank=rank, world=world,
                              **{f"{n}_path": os.path.join(args.out, f"{n}.{e}")
                                 for n, e in (("last", "pt"), ("best", "pt"), ("log", "jsonl"))})
    try:
        if rank == 0:
            check_out(args.out, args.resume, args.overwrite)
        load_data(s, explicit, ckpt)
        setup(s, ckpt, model)
        open_log(s, resumed=ckpt is not None)
        return train_loop(s)
    finally:
        if getattr(s, "log_file", None) is not None:
            try:
                s.log_file.close()
            except OSError:  # the write that failed was reported already
                pass
        if world > 1:
            dist.destroy_process_group()


if __name__ == "__main__":
    main()
