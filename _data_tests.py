"""Tests of data.py: each test is named for the claim it checks. Tiny configurations only (< 1 min on 2 cores)."""

import os
import time

import numpy as np
import pytest
import torch

import data
import point2pose


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def tiny_train(tiny_root):
    return data.ToyMVPose3D("train", T=4, N=64, size="tiny", root=tiny_root, workers=1)


def _rendered_frames(actions=("boxing", "jump_rotate_180", "running_circle"), frame=8, scale=0.5):
    """Frames rendered by each of the four sensors: (sensor, depth, clean depth, body mask, ends, radii)."""
    sub, sensors = data.make_subject(11), data.make_sensors(scale)
    out = []
    for a in actions:
        _, _, P, G = data.make_motion(a, sub, 2, frame + 1)
        ends = data.capsule_ends(P, G, sub["scale"])[frame]
        rng = np.random.default_rng(0)
        for s in sensors:
            out.append((s,) + data.render_depth(s, ends, sub["radii"], rng) + (ends, sub["radii"]))
    return out


# --- skeleton and motions ---------------------------------------------------------------------------------

def test_parents_are_smpl_and_lr_pairs_mirror_names():
    assert data.PARENTS == tuple(point2pose.SMPL_PARENTS) == (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13,
                                                              14, 16, 17, 18, 19, 20, 21)
    assert len(data.JOINT_NAMES) == 24 and len(data.LR_PAIRS) == 9
    for l, r in data.LR_PAIRS:
        assert data.JOINT_NAMES[l].replace("left", "right") == data.JOINT_NAMES[r]
        assert data.PARENTS[l] == data.PARENTS[r] or data.LR_PAIRS.count((data.PARENTS[l], data.PARENTS[r])) == 1


def test_identity_pose_gives_the_rest_skeleton():
    off = data.make_subject(4)["offsets"]
    root = np.array([[0.3, -0.2, 0.9]])
    P = data.forward_kinematics(np.eye(3)[None, None].repeat(24, 1), root, off)[0]
    want = np.zeros((24, 3))
    for j, p in enumerate(data.PARENTS):
        want[j] = root[0] if p < 0 else want[p] + off[j]
    np.testing.assert_allclose(P, want, atol=1e-12)


@pytest.mark.parametrize("action", ["kick", "jump_rotate_180", "running_circle", "sit_to_stand"])
def test_forward_kinematics_keeps_bone_lengths_over_a_whole_motion(action):
    sub = data.make_subject(7)
    _, _, P, _ = data.make_motion(action, sub, 1, 60)
    for j, p in enumerate(data.PARENTS[1:], 1):
        length = np.linalg.norm(P[:, j] - P[:, p], axis=-1)
        np.testing.assert_allclose(length, np.linalg.norm(sub["offsets"][j]), rtol=1e-9)


def test_subjects_have_the_papers_heights_and_disjoint_split():
    hs = [data.make_subject(s)["height"] for s in range(1, 13)]
    assert min(hs) == 1.58 and max(hs) == 1.81
    for s in (1, 6, 12):                                           # exact standing height from the capsules
        sub = data.make_subject(s)
        lo, hi = data._standing(sub["offsets"], sub["radii"], sub["scale"])
        assert abs((hi - lo)[0] - sub["height"]) < 1e-9
    assert not set(data.TRAIN_SUBJECTS) & set(data.TEST_SUBJECTS)


def test_motions_are_smooth_stay_in_joint_limits_and_on_the_floor():
    sub = data.make_subject(2)
    for a in data.ACTIONS:
        R, root, P, G = data.make_motion(a, sub, 0, 60)
        speed = np.linalg.norm(np.diff(P, axis=0), axis=-1).max() * data.FPS_HZ
        assert speed < 12.0, (a, speed)                            # m/s: no joint teleports between frames
        lo, _ = data._standing(sub["offsets"], sub["radii"], sub["scale"], R)
        assert (lo + root[:, 2] > -1e-9).all()                     # never below the floor
        assert np.abs(root[:, :2]).max() < 1.6                     # inside the 4 x 4 m studio
        for j in (4, 5):                                            # knees: flexion only, at most 2.5 rad
            flex = np.arctan2(-R[:, j, 1, 2], R[:, j, 2, 2])        # R = Rx Ry Rz: rx = atan2(-R12, R22)
            assert flex.min() >= -1e-9 and flex.max() <= 2.5 + 1e-9, (a, flex.min(), flex.max())
        for j, sign in ((18, -1), (19, 1)):                         # elbows: flexion only, at most 2.6 rad
            flex = sign * np.arctan2(-R[:, j, 0, 1], R[:, j, 0, 0])  # rz = atan2(-R01, R00)
            assert flex.min() >= -0.05 - 1e-9 and flex.max() <= 2.6 + 1e-9, (a, flex.min(), flex.max())


def _canonical(action, rep, sub, F=90):
    """Joints with the root's heading removed (its tilt kept) and the root at the origin."""
    R, _, _, _ = data.make_motion(action, sub, rep, F)
    f = R[:, 0] @ np.array([0, -1.0, 0])                            # facing direction
    yaw = np.arctan2(f[:, 0], -f[:, 1])
    R = R.copy()
    R[:, 0] = data.euler_to_matrix(np.stack([0 * yaw, 0 * yaw, -yaw], -1)) @ R[:, 0]
    return data.forward_kinematics(R, np.zeros((F, 3)), sub["offsets"])


def _pose_distance(A, B):
    """Symmetric chamfer distance between two pose sets (F, J, 3), with MPJPE as the pose metric (m)."""
    d = np.linalg.norm(A[:, None] - B[None], axis=-1).mean(-1)     # (Fa, Fb)
    return 0.5 * (d.min(1).mean() + d.min(0).mean())


def test_the_18_actions_are_distinct():
    """Threshold: two actions must be farther apart than the same action repeated (another repetition: other
    speed, amplitude, phase and pose details), and at least 4 cm mean per joint, i.e. ten times the sensor
    noise. The chamfer distance makes the measure independent of timing."""
    assert len(data.ACTIONS) == len(set(data.ACTIONS)) == 18
    sub = data.make_subject(1)
    X = [_canonical(a, 0, sub, F=75) for a in data.ACTIONS]
    within = max(_pose_distance(x, _canonical(a, 1, sub, F=75)) for a, x in zip(data.ACTIONS, X))
    between = min(_pose_distance(X[i], X[j]) for i in range(18) for j in range(i + 1, 18))
    assert between > max(within, 0.04), (between, within)


# --- rendering and segmentation ----------------------------------------------------------------------------

def test_depth_rendering_is_closest_surface_with_self_occlusion():
    s = data.make_sensors(0.25)[0]
    C = s["T_ext"][:3, 3]
    ends = np.array([[[0, 0, 1.0], [0, 0, 1.0]], [[0, 0, 1.5], [0, 0, 1.5]]])  # two spheres
    toward = C - ends[1, 0]
    ends[1] = ends[0] + 0.5 * toward / np.linalg.norm(toward)      # the second sits in front of the first
    depth, clean, mask = data.render_depth(s, ends, np.array([0.2, 0.1]), np.random.default_rng(0), noise=0,
                                           stray=0, edge=0)
    assert mask.any() and (clean <= s["ref_depth"]).all()
    v, u = np.unravel_index(np.argmin(np.where(mask, clean, np.inf)), clean.shape)
    pz = (ends[1, 0] - C) @ s["T_ext"][:3, :3]                     # near sphere's centre in the sensor frame
    assert abs(clean[v, u] - (pz[2] - 0.1)) < 0.02                 # the nearer sphere hides the farther one


def test_segment_human_recall_at_least_90_and_precision_at_least_98_percent():
    kept, visible, on_body, total = 0, 0, 0, 0
    for s, depth, clean, mask, ends, radii in _rendered_frames():
        P, pix = data.segment_human(depth, s["ref_depth"], s["K"], s["T_ext"], return_pixels=True)
        kept += mask.reshape(-1)[pix].sum()
        visible += mask.sum()
        on_body += (np.abs(data.capsule_sdf(P, ends, radii)) < 0.02).sum()
        total += len(P)
    recall, precision = kept / visible, on_body / total
    assert recall >= 0.90, recall
    assert precision >= 0.98, precision


def test_segment_human_removes_injected_outlier_clusters():
    s, depth, clean, mask, ends, radii = _rendered_frames(("attention",))[0]
    depth = depth.copy()
    vs, us = np.nonzero(mask)
    depth[5:10, 5:10] = 2.0                                        # a blob far from the body in the image
    v0, u0 = vs.min(), int(np.median(us))                          # a blob touching the head, 0.6 m nearer
    depth[v0 - 4:v0 + 1, u0 - 2:u0 + 3] = clean[v0, u0] - 0.6
    P = data.segment_human(depth, s["ref_depth"], s["K"], s["T_ext"])
    assert len(P) > 0.8 * mask.sum()
    assert np.abs(data.capsule_sdf(P, ends, radii)).max() < 0.05   # nothing of either blob survives


def test_dbscan_two_blobs_and_noise():
    rng = np.random.default_rng(0)
    a, b = rng.normal(0, 0.02, (40, 3)), rng.normal(0, 0.02, (30, 3)) + [1, 0, 0]
    noise = np.array([[0.5, 0.5, 0.5], [-1, 1, 0], [2, -1, 1]])
    lab = data.dbscan(np.concatenate([a, b, noise]), eps=0.1, min_samples=5)
    assert (lab[:40] == 0).all() and (lab[40:70] == 1).all() and (lab[70:] == -1).all()


def test_dbscan_chain_and_min_samples_counts_the_point_itself():
    chain = np.c_[np.arange(10) * 0.09, np.zeros(10), np.zeros(10)]
    assert (data.dbscan(chain, eps=0.1, min_samples=3) == 0).all()   # ends are border points of one cluster
    assert (data.dbscan(chain, eps=0.1, min_samples=4) == -1).all()  # no point has 4 within eps
    pair = np.array([[0, 0, 0], [0.05, 0, 0.0]])
    assert (data.dbscan(pair, eps=0.1, min_samples=2) == 0).all()
    assert (data.dbscan(chain * 2, eps=0.1, min_samples=1) == np.arange(10)).all()  # singletons, in order


def test_statistical_outlier_removal_matches_its_definition():
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.normal(0, 0.1, (200, 3)), rng.uniform(-1, 1, (10, 3))])
    k, std_ratio = 8, 1.0
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    mean_k = np.sort(d, axis=1)[:, 1:k + 1].mean(1)                # itself excluded (its distance 0 is first)
    want = mean_k <= mean_k.mean() + std_ratio * mean_k.std(ddof=1)
    np.testing.assert_array_equal(data.statistical_outlier_removal(x, k, std_ratio), want)
    assert want[:200].mean() > 0.9 and want[200:].sum() <= 2       # (an outlier may land inside the blob)


def test_gpc_removes_a_planted_stray_cluster_and_keeps_the_body():
    s, depth, clean, mask, ends, radii = _rendered_frames(("walking_in_place",))[0]
    body = data.segment_human(depth, s["ref_depth"], s["K"], s["T_ext"])
    rng = np.random.default_rng(0)
    stray = rng.normal(0, 0.05, (40, 3)) + body.mean(0) + [1.2, 0.0, 0.3]
    noise = rng.uniform([-2, -2, 0], [2, 2, 2.5], (15, 3))
    keep = data.gpc(np.concatenate([body, stray, noise]))
    assert keep[:len(body)].mean() > 0.97
    assert not keep[len(body):len(body) + 40].any() and keep[len(body) + 40:].mean() < 0.2


# --- the dataset ---------------------------------------------------------------------------------------------

def test_dataset_items_have_the_documented_shapes(tiny_train):
    ds = tiny_train
    item = ds[0]
    assert item["points"].shape == (4, 64, 3) and item["points"].dtype == torch.float32
    assert item["center"].shape == (4, 3) and item["history"].shape == (3, 24, 9) and item["target"].shape == (24, 9)
    torch.testing.assert_close(item["points"].mean(1), torch.zeros(4, 3), atol=1e-5, rtol=0)
    assert isinstance(item["sequence"], int) and item["action"] in ds.actions and item["frame"] == 3
    assert ds.parents == data.PARENTS and ds.J == 24 and len(ds.actions) == 18
    nxt = ds[1]                                                    # consecutive windows of one sequence
    assert nxt["sequence"] == item["sequence"] and nxt["frame"] == 4
    torch.testing.assert_close(nxt["history"][:2], item["history"][1:])
    torch.testing.assert_close(nxt["history"][2], item["target"])
    seq = ds.sequence(0)
    F = seq["pose"].shape[0]
    assert seq["points"].shape == (F, 64, 3) and seq["center"].shape == (F, 3) and seq["pose"].shape == (F, 24, 9)
    torch.testing.assert_close(seq["pose"][3], item["target"])
    raw = ds.raw_cloud(0, 3)
    assert raw.ndim == 2 and raw.shape[1] == 3 and len(raw) >= 64
    torch.testing.assert_close(item["points"][-1] + item["center"][-1], seq["points"][3] + seq["center"][3])
    assert len(ds) == sum(ds.sequence(k)["pose"].shape[0] - 3 for k in range(ds.num_sequences))


def test_pose_is_root_relative_joints_and_local_6d(tiny_train):
    X = tiny_train.sequence(1)["pose"]                             # (F, J, 9)
    assert torch.all(X[:, 0, :3] == 0)
    R = point2pose.rotation_6d_to_matrix(X[..., 3:])
    torch.testing.assert_close(point2pose.matrix_to_rotation_6d(R), X[..., 3:], atol=1e-5, rtol=0)
    J = tiny_train._joints[tiny_train._start[1]:tiny_train._start[2]]
    P = data.forward_kinematics(R.double().numpy(), J[:, 0], data.make_subject(tiny_train.sequence(1)["subject"])
                                ["offsets"])
    np.testing.assert_allclose(P - P[:, :1], X[..., :3].numpy(), atol=1e-4)  # FK of the 6D gives the joints


def test_split_has_no_subject_in_both_halves(tiny_root, tiny_train):
    test = data.ToyMVPose3D("test", T=4, N=64, size="tiny", root=tiny_root)
    train_s = {tiny_train.sequence(k)["subject"] for k in range(tiny_train.num_sequences)}
    test_s = {test.sequence(k)["subject"] for k in range(test.num_sequences)}
    assert train_s <= set(data.TRAIN_SUBJECTS) and test_s <= set(data.TEST_SUBJECTS) and train_s and test_s


def test_dataset_is_deterministic_for_a_seed_and_n_changes_without_rebuilding(tiny_root, tiny_train, tmp_path):
    other = data.ToyMVPose3D("train", T=4, N=64, size="tiny", root=str(tmp_path), workers=2)  # a fresh build
    for k in (0, len(other) // 2, len(other) - 1):
        a, b = tiny_train[k], other[k]
        for key in ("points", "center", "history", "target"):
            torch.testing.assert_close(a[key], b[key], atol=0, rtol=0)
    path = [os.path.join(tiny_root, f) for f in os.listdir(tiny_root) if f.endswith("views0_v%d.npz" % data.VERSION)][0]
    mtime = os.path.getmtime(path)
    t0 = time.time()
    ds = data.ToyMVPose3D("train", T=3, N=32, size="tiny", root=tiny_root)
    assert time.time() - t0 < 5 and os.path.getmtime(path) == mtime
    assert ds[0]["points"].shape == (3, 32, 3)


def test_frames_with_too_few_points_are_padded_and_counted(tiny_train, tiny_root):
    big = data.ToyMVPose3D("train", T=4, N=512, size="tiny", root=tiny_root)
    sizes = [len(big.raw_cloud(k, f)) for k in range(big.num_sequences) for f in range(len(big.sequence(k)["pose"]))]
    assert big.n_padded == sum(n < 512 for n in sizes) > 0
    assert tiny_train.n_padded == sum(n < 64 for n in sizes)


def test_fused_views_have_more_points(tiny_root, tiny_train):
    four = data.ToyMVPose3D("train", T=4, N=64, views=4, size="tiny", root=tiny_root)
    assert len(four.raw_cloud(0, 0)) > 2 * len(tiny_train.raw_cloud(0, 0))
    torch.testing.assert_close(four.sequence(0)["pose"], tiny_train.sequence(0)["pose"])


# --- the npz loader -----------------------------------------------------------------------------------------

def _npz_arrays(J=24, parents=data.PARENTS, frames=(6, 5), seed=0):
    rng = np.random.default_rng(seed)
    F = sum(frames)
    sizes = rng.integers(40, 90, F)
    R = data.euler_to_matrix(rng.normal(0, 0.3, (F, J, 3)))
    return dict(points=rng.normal(0, 0.3, (sizes.sum(), 3)).astype(np.float32), cloud_sizes=sizes,
                joints=rng.normal(0, 0.5, (F, J, 3)), rotations=R, parents=np.array(parents),
                sequence_ids=np.repeat(np.arange(len(frames)) + 10, frames), subjects=np.full(F, 3),
                actions=np.array(["walk"] * F))


def test_npz_loader_round_trip(tmp_path):
    arr = _npz_arrays()
    path = tmp_path / "real.npz"
    np.savez(path, **arr)
    ds = data.NpzSequences(str(path), T=4, N=32)
    assert ds.num_sequences == 2 and len(ds) == (6 - 3) + (5 - 3) and ds.J == 24 and ds.parents == data.PARENTS
    item = ds[3]                                                   # the first window of the second sequence
    assert item["sequence"] == 1 and item["frame"] == 3 and item["subject"] == 3 and item["action"] == "walk"
    want = np.concatenate([arr["joints"] - arr["joints"][:, :1], data.rotation_6d(arr["rotations"])], -1)
    np.testing.assert_allclose(item["target"].numpy(), want[6 + 3], atol=1e-6)
    np.testing.assert_allclose(ds.raw_cloud(1, 0), arr["points"][arr["cloud_sizes"][:6].sum():][:arr["cloud_sizes"][6]])
    assert item["points"].shape == (4, 32, 3)


def test_npz_loader_takes_the_skeleton_from_the_file_itop_15_joints(tmp_path):
    # ITOP's 15 joints reordered torso first: torso, neck, head, r/l shoulder, r/l elbow, r/l hand, r/l hip,
    # r/l knee, r/l foot
    itop = (-1, 0, 1, 1, 1, 3, 4, 5, 6, 0, 0, 9, 10, 11, 12)
    arr = _npz_arrays(J=15, parents=itop)
    del arr["rotations"]                                           # ITOP has joint positions only
    np.savez(tmp_path / "itop.npz", **arr)
    ds = data.NpzSequences(str(tmp_path / "itop.npz"), T=4, N=16)
    assert ds.J == 15 and ds.parents == itop and ds[0]["target"].shape == (15, 9)
    torch.testing.assert_close(ds.sequence(0)["root"], torch.as_tensor(arr["joints"][:6, 0], dtype=torch.float32))


@pytest.mark.parametrize("break_it, message", [
    (lambda a: a.pop("joints"), "missing key 'joints'"),
    (lambda a: a.update(joints=a["joints"][..., :2]), "'joints' has shape"),
    (lambda a: a["points"].__setitem__((3, 1), np.nan), "'points' contains NaN"),
    (lambda a: a.update(sequence_ids=np.r_[np.zeros(9, int), [1, 1]]), "sequence 1 has 2 frames, fewer than T = 4"),
    (lambda a: a.update(cloud_sizes=a["cloud_sizes"] + 1), "'cloud_sizes' must be >= 1 and sum"),
    (lambda a: a.update(parents=np.r_[-1, 2, np.zeros(22, int)]), "'parents' must be -1"),
    (lambda a: a.update(sequence_ids=np.r_[np.zeros(4, int), np.ones(4, int), np.zeros(3, int)]), "contiguous"),
])
def test_npz_loader_raises_a_clear_error_for_each_malformed_file(tmp_path, break_it, message):
    arr = _npz_arrays()
    break_it(arr)
    np.savez(tmp_path / "bad.npz", **arr)
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        data.NpzSequences(str(tmp_path / "bad.npz"), T=4, N=16)


# --- plots --------------------------------------------------------------------------------------------------

def test_plots_write_png_and_gif(tmp_path, tiny_train):
    seq = tiny_train.sequence(0)
    X = seq["pose"][..., :3].numpy()
    frames = [dict(points=seq["points"][f].numpy(), pred=X[f] + 0.02, gt=X[f], title=f"frame {f}") for f in (0, 5)]
    data.save_prediction_png(str(tmp_path / "p.png"), frames, data.PARENTS)
    data.save_sequence_gif(str(tmp_path / "s.gif"), [p.numpy() for p in seq["points"][:3]], X[:3], X[:3],
                           data.PARENTS, fps=5)
    assert open(tmp_path / "p.png", "rb").read(4) == b"\x89PNG"
    assert open(tmp_path / "s.gif", "rb").read(3) == b"GIF"
