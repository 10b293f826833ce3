"""Tests of train.py and sample.py on a tiny configuration (a few steps, the "tiny" toy data): the end-to-end
run through both CLIs, exact resume, Ctrl-C, NaN, the benches, and checkpoints that must be refused."""
import dataclasses
import json
import os
import pickle
import signal

import pytest
import torch

import point2pose
import sample
import train

# two threads on a CPU shared with other jobs can be 50x slower than one (OpenMP spin-waits); the CLIs' --threads
torch.set_num_threads(1)
TINY = ["--N", "64", "--G", "8", "--M", "8", "--k1", "16", "--k2", "16", "--d-model", "32", "--k-p", "32",
        "--gcn-width", "16", "--k-x", "16", "--d-denoiser", "32", "--I", "4", "--sa-nsample", "8"]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("data_cache"))


def train_args(out, data_root, *extra):
    return ["--out", str(out), "--data-size", "tiny", "--data-root", data_root, "--device", "cpu",
            "--log-every", "1", "--eval-every", "2", *TINY, *extra]


@pytest.fixture(scope="module")
def trained(tmp_path_factory, data_root):
    out = tmp_path_factory.mktemp("run")
    train.main(train_args(out, data_root, "--epochs", "2"))
    return out


def losses(out):
    with open(os.path.join(out, "log.jsonl")) as f:
        return [(r["step"], r["loss"]) for r in map(json.loads, f) if "loss" in r]


def test_help_lists_every_config_field(capsys):
    with pytest.raises(SystemExit) as e:
        train.main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for f in dataclasses.fields(point2pose.Point2PoseConfig):
        assert "--" + f.name.replace("_", "-") in text
    with pytest.raises(SystemExit):
        sample.main(["--help"])
    assert "--history" in capsys.readouterr().out


def test_config_flags_parse_by_type():
    args = train.build_parser().parse_args(["--T", "3", "--sigma", "0.1", "--no-global", "--generative", "dm",
                                            "--parents=" + ",".join(["-1"] + ["0"] * 23)])
    assert (args.T, args.sigma, args.no_global, args.generative) == (3, 0.1, True, "dm")
    assert args.parents == (-1,) + (0,) * 23
    assert train.build_parser().parse_args(["--no-global=false"]).no_global is False
    assert not hasattr(args, "lr")  # unset flags keep the dataclass default (or the checkpoint's on --resume)
    with pytest.raises(SystemExit):
        train.build_parser().parse_args(["--generative", "gan"])


def test_end_to_end(trained, data_root, tmp_path, capsys):
    for name in ("last.pt", "best.pt"):
        ckpt = torch.load(trained / name, weights_only=True)
        assert ckpt["format"] == train.FORMAT and ckpt["step"] == 4 and ckpt["epoch"] == 2
        assert {"config", "model", "optimizer", "metrics", "rng", "run"} <= set(ckpt)
        assert isinstance(ckpt["config"]["parents"], list) and ckpt["config"]["N"] == 64
        assert train.config_from_dict(ckpt["config"]).parents == point2pose.SMPL_PARENTS
        assert all(isinstance(v, (int, float)) for v in ckpt["metrics"].values())
    assert not list(trained.glob("*.tmp"))
    png, js, gif = tmp_path / "pred.png", tmp_path / "m.json", tmp_path / "seq.gif"
    capsys.readouterr()
    sample.main(["--ckpt", str(trained / "best.pt"), "--data-root", data_root, "--plot", str(png), "--gif", str(gif),
                 "--json", str(js), "--device", "cpu"])
    out = capsys.readouterr().out
    assert "Point2Pose_OT-CFM" in out and "repeat last frame" in out and "constant velocity" in out
    assert "MPJPE (mm)" in out and "walking_in_place" in out
    assert png.stat().st_size > 10_000 and gif.stat().st_size > 1_000
    report = json.loads(js.read_text())
    ov = report["eval"]["overall"]
    assert report["eval"]["frames"] == 4 * (12 - 3)  # tiny: 4 held-out sequences of 12 frames
    for k in ("pred", "repeat_last", "const_vel"):
        assert 0 < ov[k]["mpjpe"] < 5000 and 0 <= ov[k]["angular"] <= 180
    # the printed number is the json's
    assert f"{ov['pred']['mpjpe']:.2f}" in out


def test_autoregressive_and_options(trained, data_root, capsys):
    rep = sample.main(["--ckpt", str(trained / "best.pt"), "--data-root", data_root, "--history", "ar", "--init", "noise",
                       "--infer-frames", "3", "--points", "32", "--noise", "0.01", "--steps", "2", "--method", "dm"])
    out = capsys.readouterr().out
    assert "drift:" in out and "T=4->3" in out and "N=32" in out and "Point2Pose_DM" in out
    d = rep["eval"]["drift"]
    assert d["first30_mpjpe"] > 0 and d["ratio"] > 0
    # ar baselines start from the same initial frames: repeat-last stays at frame T-2
    res = sample.evaluate(sample._load(str(trained / "best.pt"), "cpu")[0],
                          sample.load_sequences(train.make_dataset("toy", "test", 4, 64, size="tiny", root=data_root)),
                          history="ar", steps=1)
    assert torch.equal(res["repeat_last"][0], res["repeat_last"][8])
    assert torch.allclose(res["const_vel"][2] - res["const_vel"][1], res["const_vel"][1] - res["const_vel"][0], atol=1e-5)


def test_tables(trained, data_root, capsys):
    rep = sample.main(["--ckpt", str(trained / "best.pt"), "--data-root", data_root, "--tables", "--steps", "1",
                       "--max-seqs", "1"])
    out = capsys.readouterr().out
    for t in ("tab:cmp_baselines ", "tab:cmp_baselines_ar", "tab:cmp_lack_prior", "tab:cmp_noisy", "tab:cmp_novel_sensor"):
        assert t in out
    assert "T=4 -> T=3" in out and "Start from noise" in out and "N=64 -> N=32" in out
    assert len(rep["tables"]["cmp_novel_sensor"]) == 2
    rep = sample.main(["--tables-from", str(trained / "best.pt"), str(trained / "last.pt"), "--table", "ablation",
                       "--data-root", data_root, "--steps", "1", "--max-seqs", "1"])
    assert "tab:ablation" in capsys.readouterr().out and len(rep["table_ablation"]) == 2


def test_resume_gives_the_same_losses(tmp_path, data_root):
    full, split = tmp_path / "full", tmp_path / "split"
    train.main(train_args(full, data_root, "--epochs", "4"))
    train.main(train_args(split, data_root, "--epochs", "4", "--stop-after", "3"))
    assert torch.load(split / "last.pt", weights_only=True)["step"] == 3
    train.main(["--resume", "--out", str(split), "--data-root", data_root, "--log-every", "1", "--eval-every", "2"])
    assert len(losses(full)) == 8 and losses(split) == losses(full)  # exactly, step by step
    a, b = (torch.load(p / "last.pt", weights_only=True)["model"] for p in (full, split))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_ctrl_c_saves_then_exits(tmp_path, data_root, monkeypatch):
    real_loss, calls = point2pose.Point2Pose.loss, []

    def loss(self, *a, **k):
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C during step 3
        return real_loss(self, *a, **k)

    monkeypatch.setattr(point2pose.Point2Pose, "loss", loss)
    train.main(train_args(tmp_path, data_root, "--epochs", "50", "--eval-every", "100"))
    assert torch.load(tmp_path / "last.pt", weights_only=True)["step"] == 3
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_nan_loss_stops_and_keeps_last_good(tmp_path, data_root, monkeypatch):
    real_loss, calls = point2pose.Point2Pose.loss, []

    def loss(self, *a, **k):
        calls.append(1)
        out = real_loss(self, *a, **k)
        return out * float("nan") if len(calls) == 3 else out

    monkeypatch.setattr(point2pose.Point2Pose, "loss", loss)
    with pytest.raises(SystemExit) as e:
        train.main(train_args(tmp_path, data_root, "--epochs", "5"))
    assert "non-finite loss" in str(e.value.code) and "step 3" in str(e.value.code)
    assert torch.load(tmp_path / "last.pt", weights_only=True)["step"] == 2


def test_benches(trained, data_root, capsys):
    r = train.main(["--bench", "--bench-steps", "1", "--peak-size", "256", "--device", "cpu", *TINY])
    assert r["gflop_per_step"] > 0 and r["peak_gflops"] > 0 and "GFLOP/s" in capsys.readouterr().out
    r = sample.main(["--bench", "--ckpt", str(trained / "best.pt"), "--data-root", data_root, "--bench-frames", "4"])
    assert set(r["bench"]) == {"dm", "cfm"} and r["bench"]["cfm"]["stream_fps"] > 0


# -----------------------------------------------------------------------------
# checkpoints that must be refused with one line, exit code 2


def refused(path, capsys, data_root):
    with pytest.raises(SystemExit) as e:
        sample.main(["--ckpt", str(path), "--data-root", data_root])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and err.startswith("error:") and len(err.splitlines()) == 1, err
    return err


class Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_bad_checkpoints(trained, tmp_path, capsys, data_root):
    good = torch.load(trained / "best.pt", weights_only=True)
    assert "not found" in refused(tmp_path / "missing.pt", capsys, data_root)

    raw = (trained / "best.pt").read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[:len(raw) // 2])
    assert "truncated or corrupt" in refused(tmp_path / "trunc.pt", capsys, data_root)

    torch.save({"state_dict": good["model"]}, tmp_path / "foreign.pt")
    assert "not a Point2Pose checkpoint" in refused(tmp_path / "foreign.pt", capsys, data_root)
    torch.save(good["model"], tmp_path / "bare.pt")
    assert "not a Point2Pose checkpoint" in refused(tmp_path / "bare.pt", capsys, data_root)

    torch.save({**good, "config": {**good["config"], "widht": 3}}, tmp_path / "unknown.pt")
    assert "unknown field 'widht'" in refused(tmp_path / "unknown.pt", capsys, data_root)
    torch.save({**good, "config": {**good["config"], "k1": 32}}, tmp_path / "mismatch.pt")
    assert "do not match" in refused(tmp_path / "mismatch.pt", capsys, data_root)

    marker = tmp_path / "pwned"
    torch.save({"format": train.FORMAT, "config": Evil(marker)}, tmp_path / "evil.pt")
    with open(tmp_path / "evil.pkl", "wb") as f:
        pickle.dump(Evil(marker), f)
    for name in ("evil.pt", "evil.pkl"):
        err = refused(tmp_path / name, capsys, data_root)
        assert "refused" in err or "not a readable" in err
    assert not marker.exists()
