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
import json
import math
import operator
import os
import signal
import time
import types

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

import data
from point2pose import (FORMAT, POSITIVE, NONNEGATIVE, RUN_FILES, ArgumentParser, CheckpointError,
                        add_machine_flags, build_model, config_parser, config_to_dict, explicit_fields, fmt_time,
                        load_checkpoint, median, model_name, mpjpe, number, pose_errors, probe_dir, resolve_config,
                        resolve_device, save_checkpoint, time_call, to_device)


# -----------------------------------------------------------------------------
# data: in memory, batched by indexing with a seeded permutation (no DataLoader workers)


def get_batch(ds, idx, device, k=0):
    """Stack dataset items idx into (B, T, N, 3) points, (B, T-1, J, 9) history, (B, J, 9) target, on device
    (to CUDA without waiting for the GPU: `to_device`). k > 0 (history_rollout_k) adds "prev", what
    `Point2Pose.rollout_history` rolls out: the points (B, k, T, N, 3) of the k windows before each one, the
    history of the first of them and whether the sequence has them (B,) (where not, the window's own, unused)."""
    idx = [int(i) for i in idx]
    items = [ds[i] for i in idx]
    batch = {key: to_device(torch.stack([torch.as_tensor(it[key]) for it in items]).float(), device)
             for key in ("points", "history", "target")}
    if k:
        valid = [ds.earlier_windows(i) >= k for i in idx]
        before = [[ds[w] for w in range(i - k, i)] if v else [it] * k for i, v, it in zip(idx, valid, items)]  # (B, k)
        points = torch.stack([torch.stack([torch.as_tensor(it["points"]) for it in its]) for its in before])
        history = torch.stack([torch.as_tensor(its[0]["history"]) for its in before])
        batch["prev"] = (to_device(points.float(), device), to_device(history.float(), device),
                         to_device(torch.tensor(valid), device))
    return batch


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
    if profile_rows:
        out.update(profile_steps(one_step, 3, profile_rows, device))
    return out


# -----------------------------------------------------------------------------
# the run's directory: checked before the data loads, never replaced by accident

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


def build_parser():
    """config_parser's flags (preset, data, config fields), the machine's, and the run's own."""
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter, parents=[config_parser()])
    add_machine_flags(p)
    p.add_argument("--dry-run", action="store_true", help="print the resolved config and exit without loading data")
    p.add_argument("--out", default="out", help="directory for last.pt, best.pt and log.jsonl (default: out)")
    p.add_argument("--seed", type=number(NONNEGATIVE), default=None,
                   help="seeds the weights, the data order and the noise (default: 0)")
    p.add_argument("--resume", action="store_true",
                   help="continue OUT/last.pt exactly (its config, data and RNG states); flags given override its config")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run in OUT (without it, an OUT holding last.pt, best.pt or log.jsonl is refused)")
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
    p.add_argument("--profile", type=number(POSITIVE), default=0, metavar="ROWS",
                   help="with --bench: profile 3 steps (torch.profiler) and print the ROWS ops with the most self time")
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
        s.train_ds = data.make_dataset(s.run["dataset"], "train", s.cfg.T, s.cfg.N, **kw)
        val_ds = data.make_dataset(s.run["dataset"], "val", s.cfg.T, s.cfg.N, **kw)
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
        e = validate(s.model, s.val, seed=s.run["seed"] + 1)
        val_mpjpe, val_ang = e["mpjpe"], e["angular"]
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
    k = s.cfg.history_rollout_k if s.cfg.model == "point2pose" else 0
    batch = get_batch(s.train_ds, perm[pos * s.B:(pos + 1) * s.B], s.device, k)
    s.lr = s.cfg.lr * (0.5 if s.step >= s.decay_step else 1.0)
    for group in s.optimizer.param_groups:
        group["lr"] = s.lr
    inputs = batch["points"], batch["history"], batch["target"]
    extra = {"prev": batch["prev"]} if "prev" in batch else {}
    if s.ddp is None:  # the data was checked for NaN / inf when it loaded
        loss = s.model.loss(*inputs, generator=s.gen, check_finite=False, **extra)
    else:
        loss = s.ddp(*inputs, generator=s.gen, rows=s.rows, check_finite=False, **extra)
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
    if args.profile and not args.bench:
        parser.error("--profile profiles --bench's steps; give --bench too")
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
    print("config:\n" + "\n".join(f"  {k} = {v}" for k, v in dataclasses.asdict(cfg).items()))
    print("run: " + ", ".join(f"{k}={v}" for k, v in run.items()) + f", device={device}, out={args.out}")
    if args.dry_run:
        return cfg
    if args.bench:
        return bench(cfg, device, args.bench_steps, args.peak_size, args.profile)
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
