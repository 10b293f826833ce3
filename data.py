"""
Data for Point2Pose: ToyMVPose3D, a miniature of the paper's MVPose3D made on the fly (sec:dataset,
sec:supp_dataset), the paper's depth-to-point-cloud pipeline (alg:subject_extraction_concise_hs), GPC
(sec:supp_gpc), an .npz loader for real data, a renderer of SMPL motion capture (AMASS layout), skeleton plots.

ToyMVPose3D simulates the acquisition with a randomised world, so that a model learns the body rather than the
generator: bodies on the SMPL skeleton (capsules on the bones; heights 150-195 cm, girth and proportions drawn
per subject), the 18 action families of tab:actions plus free motion, each take with its own tempo, amplitude,
side, posture, arms, turns and path, seen by iToF sensors rendering depth maps by ray casting (each training
take draws its own sensor pose, noise and resolution), then segmented exactly as the paper's Algorithm.
Splits: train, val and test have disjoint subjects; six families (UNSEEN_ACTIONS) appear only in test; the
novel_sensor split shows test takes from sensor poses that no training take used.

World frame: the studio's, z up, floor at z = 0, origin at the studio's centre. In the rest pose a subject faces
-y with its left along +x (SMPL's axes turned z-up). Units: metres, radians. Letters: F frames of a sequence,
T frames of a window, N points, J joints, H x W depth-map pixels.

    python data.py --build [--size tiny|default|full]      build the cache (data_cache/)
    python data.py --show PATH                             a PNG: depth maps, segmented clouds, skeletons
    python data.py --render-amass IN.npz ... --out OUT.npz  motion capture in, clouds out (--dataset npz:OUT.npz)

Every output (caches, --out, --show, sample.py's plots) is written atomically: a temporary file, renamed when whole,
removed on failure; an existing --out or --show is kept unless --overwrite is given. Ctrl-C is one line of what was
saved, exit code 130.
"""

import argparse
import contextlib
import functools
import math
import multiprocessing as mp
import os
import signal
import sys
import textwrap
import time
import zipfile
import zlib

import numpy as np
import torch

from point2pose import SMPL_PARENTS, farthest_point_sample

# -----------------------------------------------------------------------------
# the skeleton (SMPL's 24 joints)

JOINT_NAMES = ("pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
               "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
               "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
               "left_hand", "right_hand")
PARENTS = tuple(SMPL_PARENTS)
J = len(JOINT_NAMES)
LR_PAIRS = tuple((i, JOINT_NAMES.index("right" + n[4:])) for i, n in enumerate(JOINT_NAMES) if n.startswith("left"))
_RIGHT = dict(LR_PAIRS)                                            # left joint -> right joint

# rest offsets of each joint from its parent, in the parent's frame, for a 170 cm adult (our choice, close to
# SMPL's mean shape); the identity pose is a T-pose
REST_OFFSETS = np.array([
    [0, 0, 0], [0.06, 0, -0.09], [-0.06, 0, -0.09], [0, 0.01, 0.11], [0, 0, -0.39], [0, 0, -0.39],
    [0, 0, 0.13], [0, 0.02, -0.40], [0, 0.02, -0.40], [0, 0, 0.06], [0, -0.13, -0.05], [0, -0.13, -0.05],
    [0, 0.01, 0.21], [0.07, 0, 0.12], [-0.07, 0, 0.12], [0, -0.02, 0.09], [0.12, 0, 0.02], [-0.12, 0, 0.02],
    [0.26, 0, 0], [-0.26, 0, 0], [0.25, 0, 0], [-0.25, 0, 0], [0.08, 0, 0], [-0.08, 0, 0]], dtype=np.float64)

# the body as capsules: (joint a, offset in a's frame, joint b, offset in b's frame, radius at thickness 1)
CAPSULES = [(1, (0, 0, 0), 2, (0, 0, 0), 0.085),                          # hips
            (0, (0.05, 0, 0.03), 9, (0.07, 0, 0.06), 0.10), (0, (-0.05, 0, 0.03), 9, (-0.07, 0, 0.06), 0.10),
            (9, (0, 0, 0.10), 16, (0, 0, 0), 0.06), (9, (0, 0, 0.10), 17, (0, 0, 0), 0.06),  # shoulders
            (12, (0, 0, 0), 15, (0, 0, 0), 0.05), (15, (0, -0.02, 0.08), 15, (0, -0.02, 0.08), 0.10)]  # neck, head
for a, b, r in [(16, 18, 0.045), (18, 20, 0.037), (20, 22, 0.035), (1, 4, 0.075), (4, 7, 0.05), (7, 10, 0.042)]:
    CAPSULES += [(a, (0, 0, 0), b, (0, 0, 0), r), (_RIGHT[a], (0, 0, 0), _RIGHT[b], (0, 0, 0), r)]


def euler_to_matrix(a):
    """a (..., 3) angles (rx, ry, rz) -> R = Rx(rx) Ry(ry) Rz(rz), (..., 3, 3)."""
    cx, cy, cz, sx, sy, sz = *np.cos(np.moveaxis(a, -1, 0)), *np.sin(np.moveaxis(a, -1, 0))
    R = np.stack([cy * cz, -cy * sz, sy,
                  sx * sy * cz + cx * sz, -sx * sy * sz + cx * cz, -sx * cy,
                  -cx * sy * cz + sx * sz, cx * sy * sz + sx * cz, cx * cy], -1)
    return R.reshape(a.shape[:-1] + (3, 3))


def forward_kinematics(local_R, root_trans, offsets, parents=PARENTS, return_global=False):
    """World joints from local rotations (the root's is its global orientation) and a root translation.
    Input: local_R (F, J, 3, 3), root_trans (F, 3), offsets (J, 3) rest offsets in the parent's frame.
    Return: joints (F, J, 3) [and the global rotations (F, J, 3, 3)]. Parents must precede children."""
    local_R, offsets = np.asarray(local_R, np.float64), np.asarray(offsets, np.float64)
    G = np.empty_like(local_R)                                     # (F, J, 3, 3)
    P = np.empty(local_R.shape[:2] + (3,))                         # (F, J, 3)
    for j, p in enumerate(parents):
        G[:, j] = local_R[:, j] if p < 0 else G[:, p] @ local_R[:, j]
        P[:, j] = root_trans if p < 0 else P[:, p] + G[:, p] @ offsets[j]
    return (P, G) if return_global else P


def rotation_6d(R):
    """The 6D of Zhou et al. 2019 as point2pose.matrix_to_rotation_6d defines it: [R[:, 0]; R[:, 1]]."""
    return np.concatenate([R[..., :, 0], R[..., :, 1]], -1)


# -----------------------------------------------------------------------------
# subjects: bodies drawn per subject (heights 150-195 cm, girth +-30%, limb-length ratios +-8%); three
# subject-disjoint splits, each subject drawn from its own random stream

SUBJECTS = {"train": tuple(range(1, 41)), "val": (41, 42), "test": (43, 44, 45, 46)}
_HEIGHTS = {41: 1.58, 42: 1.87, 43: 1.52, 44: 1.66, 45: 1.79, 46: 1.93}   # val/test span the range on purpose
TRAIN_SUBJECTS, VAL_SUBJECTS, TEST_SUBJECTS = SUBJECTS["train"], SUBJECTS["val"], SUBJECTS["test"]


def _standing(offsets, radii, scale, local_R=None):
    """(lowest point, highest point) of the body with the root at the origin, per frame."""
    local_R = np.broadcast_to(np.eye(3), (1, J, 3, 3)) if local_R is None else local_R
    P, G = forward_kinematics(local_R, np.zeros((len(local_R), 3)), offsets, return_global=True)
    z = capsule_ends(P, G, scale)[..., 2]                          # (F, C, 2)
    return (z - radii[:, None]).min((1, 2)), (z + radii[:, None]).max((1, 2))


def make_subject(sid):
    """Skeleton and body of subject sid: leg, thigh/shin, arm, torso and shoulder/hip-width ratios each within
    +-8%, girth (every capsule's radius) within +-30% with torso and limbs +-10% apart, and an exact standing
    height (150-195 cm; fixed for the val/test subjects). Returns a dict with offsets (J, 3) and radii (C,)."""
    rng = np.random.default_rng(1000 + sid)
    height = _HEIGHTS.get(sid, rng.uniform(1.50, 1.95))
    off = REST_OFFSETS.copy()
    leg, shin, arm, torso, width = rng.uniform(0.92, 1.08, 5)
    off[[4, 5, 7, 8]] *= leg
    off[[7, 8]] *= shin
    off[16:] *= arm
    off[[3, 6, 9, 12]] *= torso
    off[[1, 2, 13, 14, 16, 17], 0] *= width
    limb = np.arange(len(CAPSULES)) >= 7                           # arms and legs; 0-6 are torso, neck, head
    radii = np.array([c[4] for c in CAPSULES]) * rng.uniform(0.7, 1.3) * np.where(limb, *rng.uniform(0.9, 1.1, 2))
    lo, hi = _standing(off, radii, 1.0)
    s = height / (hi - lo)[0]                                      # scale to the exact height
    return dict(sid=sid, height=height, offsets=off * s, radii=radii * s, scale=s)


def capsule_ends(P, G, scale):
    """Capsule end points (F, C, 2, 3) from joints P (F, J, 3) and global rotations G (F, J, 3, 3)."""
    def end(j, o):                                                  # a point fixed in joint j's frame
        return P[:, j] + G[:, j] @ (np.array(o, float) * scale)
    return np.stack([np.stack([end(a, oa), end(b, ob)], 1) for a, oa, b, ob, _ in CAPSULES], 1)


# -----------------------------------------------------------------------------
# motions: the 18 action families of tab:actions and free motion, as local joint-rotation trajectories plus
# a root path, each take drawn with its own tempo, amplitude, phase, side, posture, stance, arms and path

ACTIONS = ("t_pose", "a_pose", "attention", "walking_in_place", "throwing", "upper_body_t_pose_rotate", "kick",
           "boxing", "sit_to_stand", "jump_rotate_180", "leg_gymnastics", "side_gymnastics", "back_gymnastics",
           "jumping_gymnastics", "double_arm_leg_gymnastics", "running_straight", "running_circle",
           "boxing_while_running")
# the unseen-action protocol: training and validation never see these six; each has a relative that is seen
UNSEEN_ACTIONS = ("attention", "throwing", "sit_to_stand", "side_gymnastics", "running_circle",
                  "boxing_while_running")
FPS_HZ = 30

# joint limits (rx, ry, rz) for the left side, mirrored for the right; root, collar, shoulder, wrist free,
# everything else within +-0.7 rad
_LIMITS = np.tile(np.array([[-0.7, 0.7]]), (J, 3, 1))
_LIMITS[[0, 13, 16, 20]] = [-math.pi, math.pi]
_LIMITS[1] = [[-2.0, 0.8], [-1.0, 0.4], [-0.6, 0.6]]               # hip: flexion is -rx, abduction is -ry
_LIMITS[4] = [[0.0, 2.5], [-0.1, 0.1], [-0.1, 0.1]]                # knee
_LIMITS[18] = [[-0.3, 0.3], [-0.3, 0.3], [-2.6, 0.05]]             # elbow: flexion is -rz
# the comfortable range free motion moves in (a subset of the limits), left side
_FREE = np.zeros((J, 3, 2))
_FREE[[0]] = [[-0.3, 0.3], [-0.3, 0.3], [0, 0]]                     # pelvis tilt (its heading is the path's)
_FREE[1] = [[-1.3, 0.4], [-0.6, 0.2], [-0.4, 0.4]]
_FREE[[3, 6, 9]] = [[-0.1, 0.35], [-0.25, 0.25], [-0.3, 0.3]]      # per joint: bends and twists of the spine
_FREE[4] = [[0.0, 1.5], [0, 0], [0, 0]]
_FREE[7] = [[-0.4, 0.4], [-0.15, 0.15], [-0.2, 0.2]]
_FREE[10] = [[-0.3, 0.3], [0, 0], [0, 0]]
_FREE[[12, 15]] = [[-0.3, 0.3], [-0.2, 0.2], [-0.5, 0.5]]
_FREE[13] = [[-0.1, 0.1], [-0.2, 0.1], [-0.15, 0.15]]
_FREE[16] = [[-1.3, 1.3], [-1.5, 1.5], [-1.3, 0.6]]                # shoulder: ry 1.5 down, -1.5 overhead
_FREE[18] = [[-0.2, 0.2], [-0.2, 0.2], [-2.3, 0.0]]
_FREE[[20, 22]] = [[-0.4, 0.4], [-0.4, 0.4], [-0.4, 0.4]]
for _l, _r in LR_PAIRS:
    _LIMITS[_r] = np.sort(_LIMITS[_l] * [[1, 1], [-1, -1], [-1, -1]], -1)
    _FREE[_r] = np.sort(_FREE[_l] * [[1, 1], [-1, -1], [-1, -1]], -1)
_ARMS = [13, 14, 16, 17, 18, 19, 20, 21, 22, 23]
_LEGS = [1, 2, 4, 5, 7, 8, 10, 11]
# families whose arms may move on their own in a take (the others are defined by what the arms do)
_FREE_ARMS = ("walking_in_place", "kick", "sit_to_stand", "jump_rotate_180", "leg_gymnastics", "running_straight",
              "running_circle", "kneel", "jogging", "walk_back_side")


def _smoothstep(s):
    """0 below 0, 1 above 1, and 3 s^2 - 2 s^3 between: a ramp with no jump in its slope."""
    s = np.clip(s, 0, 1)
    return s * s * (3 - 2 * s)


def _bump(u, a, b):
    """A smooth bump on phase u in [0, 1): 0 outside [a, b], 1 at its middle."""
    return np.sin(np.pi * np.clip((u - a) / (b - a), 0, 1)) ** 2


def _free_angles(u):
    """Signals u (F, J, 3) within [-1, 1] mapped onto free motion's ranges _FREE: -1 the low end, 1 the high."""
    return _FREE[..., 0] + (_FREE[..., 1] - _FREE[..., 0]) * (0.5 + 0.5 * u)


def smooth_noise(rng, t, n, f_lo=0.2, f_hi=2.0, k=3):
    """n band-limited signals (F, n) on times t (F,) seconds, within [-1, 1]: each a sum of k sinusoids with
    log-uniform frequencies in [f_lo, f_hi] Hz, random phases and 1/f amplitudes that sum to 1."""
    f = np.exp(rng.uniform(np.log(f_lo), np.log(f_hi), (n, k)))
    a = 1 / f
    a /= a.sum(1, keepdims=True)
    return (a * np.sin(2 * np.pi * f * t[:, None, None] + rng.uniform(0, 2 * np.pi, (n, k)))).sum(-1)


class Take:
    """One take being written: A (F, J, 3) Euler angles (rx flexion/extension, ry ab/adduction, rz twist, written
    for the left side and mirrored by `side`), the root path xy (F, 2) in the body's initial frame, yaw (F,),
    lift (F,) above floor contact. t (F,) is the action's clock (seconds times tempo), amp its amplitude."""
    L, R = 0, 1

    def __init__(self, t, amp, rng):
        self.t, self.amp, self.rng, F = t, amp, rng, len(t)
        self.A, self.xy, self.yaw, self.lift = np.zeros((F, J, 3)), np.zeros((F, 2)), np.zeros(F), np.zeros(F)

    def add(self, j, rx=0.0, ry=0.0, rz=0.0):                       # each a scalar or (F,)
        self.A[:, j] += np.stack(np.broadcast_arrays(rx, ry, rz, self.t)[:3], -1)

    def side(self, s, name, rx=0.0, ry=0.0, rz=0.0):                # joint `name` on side s, mirrored for the right
        m = 1 if s == Take.L else -1
        self.add(JOINT_NAMES.index(("left_", "right_")[s] + name), rx, m * ry, m * rz)

    def both(self, name, **k):
        self.side(Take.L, name, **k), self.side(Take.R, name, **k)

    def spine(self, rx=0.0, ry=0.0, rz=0.0):                        # spread over spine1..3
        for j in (3, 6, 9):
            self.add(j, rx / 3, ry / 3, rz / 3)

    def gait(self, w, a, lean=0.15, arms=True):
        """Running legs (and arms) at angular frequency w; adds the bounce to lift."""
        t, s = self.t, np.sin(w * self.t)
        for k, sg in ((Take.L, 1), (Take.R, -1)):
            self.side(k, "hip", rx=-0.1 - 0.6 * a * sg * s)
            self.side(k, "knee", rx=0.35 + 0.9 * a * np.clip(np.sin(w * t + sg * np.pi / 2), 0, 1) ** 1.5)
            if arms:
                self.side(k, "shoulder", rx=0.5 * a * sg * s, ry=1.3), self.side(k, "elbow", rz=-1.4)
        self.spine(rx=lean * 3)
        self.lift += 0.04 * np.sin(2 * w * t) ** 2

    def walk(self, w, a):
        """Walking legs and arm swing at angular frequency w."""
        s = np.sin(w * self.t)
        for k, sg in ((Take.L, 1), (Take.R, -1)):
            self.side(k, "hip", rx=-0.6 * a * np.clip(sg * s, 0, 1))
            self.side(k, "knee", rx=1.1 * a * np.clip(sg * s, 0, 1))
            self.side(k, "shoulder", rx=0.35 * a * sg * s, ry=1.35), self.side(k, "elbow", rz=-0.3)


W0 = 2 * np.pi                                                      # one cycle per second at tempo 1


def _static(arm):
    def motion(m):
        m.both("shoulder", ry=arm + 0.05 * np.sin(0.5 * W0 * m.t))
        m.spine(rx=0.03 * np.sin(0.3 * W0 * m.t))                   # breathing and sway
        m.both("hip", ry=0.02 if arm > 1.4 else -0.06)
    return motion


def walking_in_place(m):
    m.walk(0.9 * W0, m.amp)


def throwing(m):
    u = (0.45 * m.t) % 1.0
    wind, rel = _bump(u, 0.05, 0.55), _bump(u, 0.45, 0.85)
    m.side(m.R, "shoulder", rx=0.9 * wind - 1.0 * rel, ry=1.4 - 1.8 * m.amp * wind - 0.6 * rel)
    m.side(m.R, "elbow", rz=-1.6 * wind - 0.2), m.side(m.L, "shoulder", rx=-0.6 * wind, ry=1.2 - 0.5 * wind)
    m.spine(rz=-0.5 * wind + 0.5 * rel, rx=0.3 * rel)
    m.side(m.L, "hip", rx=-0.4 * rel), m.side(m.L, "knee", rx=0.5 * rel)


def upper_body_t_pose_rotate(m):
    m.spine(rz=0.8 * m.amp * np.sin(0.4 * W0 * m.t))
    m.A[:, 15, 2] += 0.2 * np.sin(0.4 * W0 * m.t)


def kick(m):
    u = (0.5 * m.t) % 1.0
    chamber, ext = _bump(u, 0.05, 0.6), _bump(u, 0.2, 0.6)
    m.side(m.R, "hip", rx=-1.4 * m.amp * chamber), m.side(m.R, "knee", rx=1.6 * chamber - 1.3 * ext)
    m.both("shoulder", ry=1.0, rz=-0.6), m.both("elbow", rz=-1.6)
    m.spine(rx=-0.2 * chamber)


def boxing(m, running=False):
    if running:
        m.gait(1.3 * W0, 0.6, lean=0.1, arms=False)
        m.xy[:, 1] = -0.8 * (m.t - m.t.mean())                      # a slow jog forward (-y)
    else:
        m.both("knee", rx=0.35), m.side(m.L, "hip", rx=-0.3), m.side(m.R, "hip", rx=0.05)
    for k, ph in ((m.L, 0.0), (m.R, np.pi)):                        # guard, then alternating punches
        p = np.clip(np.sin(0.8 * W0 * m.t + ph), 0, 1) ** 2 * m.amp
        m.side(k, "shoulder", ry=1.1 - 0.9 * p, rz=-0.9 - 0.5 * p), m.side(k, "elbow", rz=-2.1 + 1.9 * p)
    m.spine(rz=0.3 * np.sin(0.8 * W0 * m.t))


def sit_to_stand(m):
    c = (0.5 - 0.5 * np.cos(0.25 * W0 * m.t)) * m.amp               # 1 = seated
    m.both("hip", rx=-1.5 * c), m.both("knee", rx=1.6 * c), m.both("ankle", rx=-0.1 * c)
    m.spine(rx=0.45 * c), m.both("shoulder", rx=-0.8 * c, ry=1.4)


def jump_rotate_180(m):
    P = 1.8
    u = (m.t % P) / P
    fl = np.clip((u - 0.35) / 0.25, 0, 1)
    crouch = _bump(u, 0.05, 0.38) + _bump(u, 0.57, 0.9)
    m.both("hip", rx=-0.9 * crouch), m.both("knee", rx=1.5 * crouch), m.spine(rx=0.3 * crouch)
    m.both("shoulder", rx=0.6 * crouch - 1.0 * _bump(u, 0.3, 0.65), ry=1.3)
    m.lift += 0.25 * m.amp * np.sin(np.pi * fl) * (fl > 0) * (fl < 1)
    m.yaw += np.pi * (np.floor(m.t / P) + _smoothstep(fl))


def leg_gymnastics(m):
    for k, ph in ((m.L, 0.0), (m.R, np.pi)):
        b = np.clip(np.sin(0.5 * W0 * m.t + ph), 0, 1) ** 2 * m.amp
        m.side(k, "hip", rx=-1.0 * b, ry=-0.15 * b)
    m.both("shoulder", ry=0.1)
    m.xy[:, 0] = 0.1 * np.sin(0.5 * W0 * m.t)


def side_gymnastics(m):
    s = np.sin(0.5 * W0 * m.t) * m.amp
    m.spine(ry=0.6 * s)
    m.side(m.R, "shoulder", ry=1.4 - 2.6 * np.clip(s, 0, 1)), m.side(m.L, "shoulder", ry=1.4 - 2.6 * np.clip(-s, 0, 1))
    m.both("hip", ry=-0.15 * np.abs(s))
    m.xy[:, 0] = 0.25 * s


def back_gymnastics(m):
    s = np.sin(0.4 * W0 * m.t) * m.amp
    m.spine(rx=1.2 * np.clip(s, 0, 1) - 0.5 * np.clip(-s, 0, 1))
    m.both("shoulder", rx=-1.0 * np.clip(s, 0, 1), ry=1.4 - 2.4 * np.clip(-s, 0, 1))
    m.both("hip", rx=-0.4 * np.clip(s, 0, 1), ry=-0.08)
    m.xy[:, 1] = 0.1 * s


def jumping_gymnastics(m):
    c = 0.5 - 0.5 * np.cos(0.9 * W0 * m.t)
    m.both("shoulder", ry=1.45 - 2.7 * c * m.amp), m.both("hip", ry=-0.35 * c), m.both("knee", rx=0.2 * (1 - c))
    m.lift += 0.12 * m.amp * np.sin(0.9 * W0 * m.t) ** 2


def double_arm_leg_gymnastics(m):
    c = (0.5 - 0.5 * np.cos(0.5 * W0 * m.t)) * m.amp
    m.both("hip", rx=-1.2 * c), m.both("knee", rx=2.0 * c), m.both("ankle", rx=-0.3 * c)
    m.spine(rx=0.35 * c), m.both("shoulder", rx=-1.5 * c, ry=1.45), m.both("elbow", rz=-0.1)
    m.xy[:, 1] = -0.15 * np.sin(0.25 * W0 * m.t)


def running_straight(m):
    m.gait(1.4 * W0, m.amp)
    m.xy[:, 1] = -1.6 * m.amp * (m.t - m.t.mean())                  # along the facing direction (-y)


def running_circle(m):
    m.gait(1.4 * W0, m.amp)
    r = m.rng.uniform(0.6, 1.0)
    a = 1.5 * m.amp * (m.t - m.t[0]) * 0.8 / r + m.rng.uniform(0, 2 * np.pi)
    m.xy[:] = r * np.stack([np.cos(a), np.sin(a)], -1)
    m.yaw += a + np.pi
    m.A[:, 0, 1] += -0.3                                            # lean into the turn


def free_motion(m):
    """Smooth random motion inside the comfortable joint ranges (_FREE): every joint axis follows its own
    band-limited signal (0.2-2 Hz) mixed with one shared by its limb group (coordination), about a posture the
    take holds (torso and arms anywhere in their ranges, the spine bending as one); some takes add a crouch, sit
    or kneel (pelvis down to about 0.4 m), a forward bend, or a walk along a random path."""
    rng, t = m.rng, m.t
    groups = np.zeros((J, 3), int)                                  # 0 torso/head, 1 left arm, 2 right arm, 3 legs
    groups[[13, 16, 18, 20, 22]], groups[[14, 17, 19, 21, 23]], groups[_LEGS] = 1, 2, 3
    shared = smooth_noise(rng, t, 4)[:, groups] * rng.choice([-1, 1], (J, 3))   # (F, J, 3)
    u = 0.5 * smooth_noise(rng, t, J * 3).reshape(-1, J, 3) + 0.5 * shared     # within [-1, 1]
    # a posture held through the take, about which the torso and arms move: without it they stay near the
    # middle of their ranges (an arm overhead while the other hangs, or a side bend, almost never occur);
    # the spine's three joints share one posture
    c = rng.uniform(-0.8, 0.8, (J, 3))
    c[[6, 9]], c[_LEGS] = c[3], 0
    m.A += _free_angles(c + (1 - np.abs(c)) * u)
    slow = 0.5 + 0.5 * smooth_noise(rng, t, 3, 0.1, 0.4)             # (F, 3) within [0, 1]
    level = rng.uniform(0.5, 1.0) * (0.9 + 0.2 * (slow[:, 0] - 0.5))    # a depth that drifts, within [0, 1]
    kind = rng.choice(["stand", "crouch", "kneel", "bend", "walk"], p=[0.25, 0.2, 0.15, 0.15, 0.25])
    if kind == "crouch":                                            # squat or sit on the heels: pelvis at 0.4 m
        m.A[:, _LEGS] *= (1 - level)[:, None, None]
        m.both("hip", rx=-1.8 * level), m.both("knee", rx=2.4 * level), m.both("ankle", rx=-0.6 * level)
        m.spine(rx=0.5 * level)
    elif kind == "kneel":                                           # one knee down, the other foot forward
        s = rng.integers(2)
        m.A[:, _LEGS] *= (1 - level)[:, None, None]
        m.side(s, "knee", rx=1.6 * level), m.side(s, "ankle", rx=0.4 * level)
        m.side(1 - s, "hip", rx=-1.3 * level), m.side(1 - s, "knee", rx=1.4 * level)
    elif kind == "bend":
        m.spine(rx=1.1 * level), m.both("hip", rx=-0.5 * level)
    elif kind == "walk":                                            # along a smooth random path, facing forward
        m.A[:, _LEGS] *= 0.3
        m.walk(rng.uniform(0.7, 1.1) * W0, rng.uniform(0.5, 1.0))
        v = rng.uniform(0.3, 1.0)                                   # m/s along the heading
        head = np.cumsum(rng.uniform(-1.2, 1.2) * (slow[:, 1] - 0.5)) / FPS_HZ + 0.6 * (slow[:, 2] - 0.5)
        m.yaw += head
        step = v / FPS_HZ * np.stack([np.sin(head), -np.cos(head)], -1)   # facing -y turned by the heading
        m.xy += np.cumsum(step, 0) - step.sum(0) / 2
    if kind != "walk":
        m.yaw += rng.uniform(0, 1.5) * smooth_noise(rng, t, 1, 0.1, 0.5)[:, 0]    # turns on the spot


# -----------------------------------------------------------------------------
# motions real people make that tab:actions lacks (not in the paper): fast spins and spin kicks, kneeling,
# reaching to the floor, deep squats and lunges, jogging on curved paths with reversals, walking backwards or
# sideways, hops and jumps with arm swings, and dance mixing them. Seen families: training takes use them.

def _spin_turns(m, rate=1.05):
    """Bursts of one or two turns on the spot; returns the bump (F,) that is 1 mid-turn. The turn's peak rate is
    `rate` turns per unit of the action's clock, so at the fastest tempo (1.4x) at most about 1.5 turns a second."""
    n, d = m.rng.choice([1, 2]), m.rng.choice([-1, 1])
    w = 1.5 * n / rate                                              # a smoothstep's peak slope is 1.5 / width
    P = w + m.rng.uniform(0.4, 1.2)                                 # then a pause
    u = m.t % P
    m.yaw += d * 2 * np.pi * n * (np.floor(m.t / P) + _smoothstep(u / w))
    return _bump(u, 0, w)


def spin(m):
    """Turns on the spot, arms pulled in while turning; in some takes the free leg kicks out mid-turn (a spin kick)."""
    on = _spin_turns(m, rate=0.85 if m.rng.random() < 0.4 else 1.05)
    m.both("shoulder", rx=-0.5 * on, ry=1.35 - 0.3 * on), m.both("elbow", rz=-0.2 - 1.6 * on)
    m.both("knee", rx=0.15 + 0.15 * on), m.spine(rx=0.1 * on)
    if m.rng.random() < 0.5:                                        # the spin kick
        k = _bump(on, 0.3, 1.01) * (on > 0.3)
        m.side(m.R, "hip", rx=-1.4 * m.amp * k, ry=-0.3 * k), m.side(m.R, "knee", rx=0.5 * k)
        m.both("shoulder", ry=-0.5 * k), m.spine(rx=-0.3 * k)


def kneel(m):
    """Down onto one knee or both, a hold, and up again; the torso upright or leaning forward, hands on the thigh
    or reaching forward."""
    c = _smoothstep(1.6 * np.sin(np.pi * ((0.22 * m.t) % 1.0)))     # 0 standing, 1 kneeling (held)
    lean = m.rng.uniform(-0.1, 0.7)
    if m.rng.random() < 0.4:                                        # both knees down, sitting back a little
        m.both("knee", rx=1.95 * c), m.both("ankle", rx=0.6 * c), m.both("hip", rx=-0.25 * c)
    else:                                                           # the front foot flat ahead, the back toe down
        s = m.rng.integers(2)
        m.side(s, "knee", rx=1.95 * c), m.side(s, "ankle", rx=0.6 * c)
        m.side(1 - s, "hip", rx=-1.5 * c), m.side(1 - s, "knee", rx=0.95 * c)
    m.spine(rx=lean * c), m.both("shoulder", rx=-m.rng.uniform(0, 1.2) * c, ry=1.3), m.both("elbow", rz=-0.5 * c)


def reach_floor(m):
    """Bending at the hips and the spine until one hand or both reach toward the floor, knees a little bent, the
    torso far from upright, then back up."""
    c = _smoothstep(1.5 * np.sin(np.pi * ((0.3 * m.t) % 1.0))) * (0.8 + 0.2 * min(m.amp, 1.0))
    m.add(0, rx=1.1 * c)                                            # the pelvis tips forward, the thighs stay
    m.both("hip", rx=-1.45 * c), m.both("knee", rx=0.75 * c), m.both("ankle", rx=-0.35 * c)
    m.spine(rx=1.1 * c, rz=m.rng.uniform(-0.4, 0.4) * c)
    one = m.rng.random() < 0.5
    m.side(m.R, "shoulder", rx=-1.7 * c, ry=1.45), m.side(m.L, "shoulder", rx=(-0.6 if one else -1.7) * c, ry=1.45)


def squat_lunge(m):
    """Deep squats with the arms forward, or lunges stepping forward with alternating legs."""
    u = (0.3 * m.t) % 2.0
    c = _smoothstep(1.4 * np.sin(np.pi * (u % 1.0))) * (0.85 + 0.15 * min(m.amp, 1.0))
    if m.rng.random() < 0.5:                                        # deep squat: pelvis down to the knees
        m.both("hip", rx=-1.7 * c, ry=-0.15 * c), m.both("knee", rx=2.2 * c), m.both("ankle", rx=-0.55 * c)
        m.spine(rx=0.55 * c), m.both("shoulder", rx=-1.3 * c, ry=1.4)
    else:                                                           # lunge: front knee over the foot, back knee low
        front = (u >= 1).astype(float)                              # which leg leads, alternating
        for s, f in ((m.L, 1 - front), (m.R, front)):
            m.side(s, "hip", rx=(-1.4 * f + 0.45 * (1 - f)) * c), m.side(s, "knee", rx=(1.5 * f + 1.3 * (1 - f)) * c)
            m.side(s, "ankle", rx=(-0.3 * f + 0.5 * (1 - f)) * c)
        m.spine(rx=0.1 * c), m.both("shoulder", ry=1.2)
        m.xy[:, 1] = -0.35 * c                                      # the body moves forward with the lunge


def _path(m, v, turn):
    """A root path at speed v (F,) m/s along a heading that turns at `turn` (F,) rad/s; the body faces it."""
    dt = np.gradient(m.t) if len(m.t) > 1 else np.ones(1)           # seconds of the action's clock per frame
    head = np.cumsum(turn * dt)
    m.yaw += head
    m.xy += np.cumsum(v[:, None] * dt[:, None] * np.stack([np.sin(head), -np.cos(head)], -1), 0)


def jogging(m):
    """Running or jogging along a curved path with reversals (half-turns, quicker than a circle's)."""
    m.gait(1.3 * W0, 0.8 * m.amp, lean=0.12)
    P = m.rng.uniform(2.0, 3.5)
    rev = np.gradient(np.pi * (np.floor(m.t / P) + _smoothstep((m.t % P) / 0.8)), m.t) if len(m.t) > 1 else 0
    curve = m.rng.uniform(-0.8, 0.8) + 0.6 * smooth_noise(m.rng, m.t, 1, 0.1, 0.4)[:, 0]
    v = m.rng.uniform(1.2, 2.6) * m.amp * (1 - 0.7 * _bump(m.t % P, 0, 0.8))   # slower through a reversal
    _path(m, v, curve + m.rng.choice([-1, 1]) * rev)


def walk_back_side(m):
    """Walking backwards, or side-stepping, along the path it faces across."""
    w, a = 0.8 * W0, m.amp
    s = np.sin(w * m.t)
    if m.rng.random() < 0.5:                                        # backwards: the swing leg reaches behind
        for k, sg in ((m.L, 1), (m.R, -1)):
            swing = np.clip(sg * s, 0, 1)
            m.side(k, "hip", rx=0.35 * a * swing - 0.15), m.side(k, "knee", rx=0.8 * a * swing + 0.1)
            m.side(k, "shoulder", rx=-0.25 * a * sg * s, ry=1.35)
        m.spine(rx=0.1)
        m.xy[:, 1] = 0.5 * a * (m.t - m.t[0])                       # +y: behind the facing direction
    else:                                                           # side steps: abduct, then close
        m.side(m.L, "hip", ry=-0.35 * a * np.clip(s, 0, 1)), m.side(m.R, "hip", ry=-0.35 * a * np.clip(-s, 0, 1))
        m.both("knee", rx=0.15 + 0.2 * np.abs(s)), m.both("shoulder", ry=1.3 - 0.3 * np.abs(s))
        m.xy[:, 0] = m.rng.choice([-1, 1]) * 0.45 * a * (m.t - m.t[0])
    m.both("elbow", rz=-0.3)


def hop_jump(m):
    """Jumps on both feet or hops on one, in place or forward, arms swinging back in the crouch and up at take-off."""
    P = m.rng.uniform(0.8, 1.3)
    u = (m.t % P) / P
    crouch, fly = _bump(u, 0.0, 0.45), np.clip((u - 0.4) / 0.45, 0, 1)
    one = m.rng.random() < 0.35
    legs = (m.L,) if one else (m.L, m.R)
    for k in legs:
        m.side(k, "hip", rx=-0.8 * crouch), m.side(k, "knee", rx=1.3 * crouch), m.side(k, "ankle", rx=-0.3 * crouch)
    if one:                                                         # the other leg held up behind
        m.side(m.R, "hip", rx=-0.3), m.side(m.R, "knee", rx=1.4)
    swing = 0.9 * crouch - 1.6 * _bump(u, 0.35, 0.85)
    m.both("shoulder", rx=swing * m.amp, ry=1.3), m.spine(rx=0.35 * crouch)
    m.lift += (0.12 if one else 0.28) * m.amp * np.sin(np.pi * fly) * (fly > 0) * (fly < 1)
    if m.rng.random() < 0.5:
        m.xy[:, 1] = -0.5 * (m.t - m.t[0])                          # hopping forward


def dance(m):
    """A mix: a bounce, hip sway and side steps, arms waving through their whole range, and now and then a spin
    or a lunge, each take its own draw of them."""
    t, rng = m.t, m.rng
    b = 2 * W0 * rng.uniform(0.8, 1.2)
    m.both("knee", rx=0.2 + 0.25 * (0.5 + 0.5 * np.sin(b * t))), m.both("hip", rx=-0.15 * (0.5 + 0.5 * np.sin(b * t)))
    m.add(0, ry=0.15 * np.sin(b / 2 * t)), m.spine(ry=-0.3 * np.sin(b / 2 * t), rz=0.4 * smooth_noise(rng, t, 1)[:, 0])
    m.xy[:, 0] = 0.25 * np.sin(b / 4 * t)
    u = smooth_noise(rng, t, J * 3, 0.3, 1.5).reshape(-1, J, 3)
    m.A[:, _ARMS] += _free_angles(u)[:, _ARMS]
    if rng.random() < 0.5:
        on = _spin_turns(m, 1.0)
        m.A[:, _ARMS] *= (1 - 0.6 * on)[:, None, None]
    elif rng.random() < 0.5:
        c = _bump(t % 3.0, 1.5, 3.0)
        m.side(m.L, "hip", rx=-1.2 * c), m.side(m.L, "knee", rx=1.3 * c), m.side(m.R, "hip", rx=0.4 * c)
        m.side(m.R, "knee", rx=1.0 * c)


EXTRA_MOTIONS = {"spin": spin, "kneel": kneel, "reach_floor": reach_floor, "squat_lunge": squat_lunge,
                 "jogging": jogging, "walk_back_side": walk_back_side, "hop_jump": hop_jump, "dance": dance}
EXTRA_FAMILIES = tuple(EXTRA_MOTIONS)
FAMILIES = ACTIONS + ("free_motion",) + EXTRA_FAMILIES
SEEN_FAMILIES = tuple(a for a in FAMILIES if a not in UNSEEN_ACTIONS)
FLIGHT = ("jump_rotate_180", "jumping_gymnastics", "running_straight", "running_circle", "boxing_while_running",
          "jogging", "hop_jump")                                    # the families whose body leaves the floor


MOTIONS = {"t_pose": _static(0.0), "a_pose": _static(0.75), "attention": _static(1.45),
           "walking_in_place": walking_in_place, "throwing": throwing,
           "upper_body_t_pose_rotate": upper_body_t_pose_rotate, "kick": kick, "boxing": boxing,
           "sit_to_stand": sit_to_stand, "jump_rotate_180": jump_rotate_180, "leg_gymnastics": leg_gymnastics,
           "side_gymnastics": side_gymnastics, "back_gymnastics": back_gymnastics,
           "jumping_gymnastics": jumping_gymnastics, "double_arm_leg_gymnastics": double_arm_leg_gymnastics,
           "running_straight": running_straight, "running_circle": running_circle,
           "boxing_while_running": lambda m: boxing(m, running=True), "free_motion": free_motion, **EXTRA_MOTIONS}


def _vary(m, action, rng, sec):
    """A take's own posture (lean, bent knees), stance width, free arms, look-around, turns and steps."""
    m.spine(rx=rng.normal(0, 0.1), ry=rng.normal(0, 0.05))
    knee = rng.uniform(0, 0.3) * (action not in ("free_motion", "kneel"))   # a kneel sets its own knees
    m.both("knee", rx=knee), m.both("hip", rx=-0.5 * knee, ry=-rng.uniform(-0.05, 0.25)), m.both("ankle", rx=-0.5 * knee)
    if action in _FREE_ARMS and rng.random() < 0.4:                 # arms independent of the legs
        u = smooth_noise(rng, sec, J * 3).reshape(-1, J, 3)
        m.A[:, _ARMS] = _free_angles(u)[:, _ARMS]
    m.add(12, rz=0.3 * smooth_noise(rng, sec, 1, 0.1, 0.6)[:, 0])   # looking around
    if action != "free_motion":
        if rng.random() < 0.4:                                      # a slow turn of the whole body
            m.yaw += rng.uniform(-0.8, 0.8) * (sec - sec.mean())
        m.yaw += 0.25 * smooth_noise(rng, sec, 1, 0.1, 0.5)[:, 0]
        m.xy += rng.uniform(0, 0.4) * smooth_noise(rng, sec, 2, 0.1, 0.5)   # steps about the studio


def motion_take(action, subject, take, n_frames, seed=0, vary=True, fps=FPS_HZ):
    """Take `take` of an action family by a subject, before it is placed in the studio: the Take (its angles A not
    yet clipped to _LIMITS) and the random stream that `place` goes on drawing from. With vary, the take draws its
    tempo (0.7-1.4x), amplitude (0.6-1.25x), phase, side (mirrored half the time), posture, stance width, arms (free
    in some families), turns and steps; vary=False gives the family's plain form (tempo and amplitude 1, in place)."""
    rng = np.random.default_rng([seed, subject["sid"], FAMILIES.index(action), take])
    tempo, amp, phase = (rng.uniform(0.7, 1.4), rng.uniform(0.6, 1.25), rng.uniform(0, 10)) if vary else (1, 1, 0)
    sec = np.arange(n_frames) / fps
    m = Take(phase + sec * tempo, amp, rng)
    MOTIONS[action](m)
    if vary:
        _vary(m, action, rng, sec)
        fr = rng.uniform(0.1, 0.5, (J, 3))                          # per-joint detail: an offset and a slow drift
        dA = rng.normal(0, 0.025, (J, 3)) + 0.03 * np.sin(2 * np.pi * fr * sec[:, None, None] + rng.uniform(0, 6, (J, 3)))
        dA[:, 0] *= 0.5
        m.A += dA
        if rng.random() < 0.5:                                      # the mirror image: left and right swapped
            m.A = m.A[:, [_MIRROR[j] for j in range(J)]] * [1, -1, -1]
            m.xy[:, 0], m.yaw = -m.xy[:, 0], -m.yaw
    return m, rng


def place(m, subject, rng, radius=1.0, vary=True):
    """A Take in the studio: angles clipped to the joint limits, a heading (any direction with vary, else -y), the
    path centred and shrunk, where it is long, to keep within `radius` metres of the studio's centre, and the root
    lifted so that the lowest body point touches the floor (plus the take's lift).
    Return: local_R (F, J, 3, 3), root_trans (F, 3), joints (F, J, 3) world, global_R (F, J, 3, 3)."""
    A = np.clip(m.A, _LIMITS[..., 0], _LIMITS[..., 1])              # (F, J, 3)
    heading = rng.uniform(0, 2 * np.pi) if vary else 0.0
    local_R = euler_to_matrix(A)
    local_R[:, 0] = euler_to_matrix(np.stack([0 * m.yaw, 0 * m.yaw, m.yaw + heading], -1)) @ local_R[:, 0]
    c, s = np.cos(heading), np.sin(heading)
    xy = np.stack([c * m.xy[:, 0] - s * m.xy[:, 1], s * m.xy[:, 0] + c * m.xy[:, 1]], -1)
    xy -= xy.mean(0)
    reach = np.linalg.norm(xy, axis=-1).max()
    a = rng.uniform(0, 2 * np.pi)
    start = 0.5 * radius * np.sqrt(rng.random()) * np.array([np.cos(a), np.sin(a)]) if vary else np.zeros(2)
    xy = xy * min(1.0, 0.5 * radius / max(reach, 1e-9)) + start     # long paths are shortened to stay in view
    lo, _ = _standing(subject["offsets"], subject["radii"], subject["scale"], local_R)
    root = np.c_[xy, m.lift - lo]                                   # the lowest point touches the floor
    P, G = forward_kinematics(local_R, root, subject["offsets"], return_global=True)
    return local_R, root, P, G


def make_motion(action, subject, take, n_frames, seed=0, vary=True, radius=1.0, fps=FPS_HZ):
    """Take `take` of an action family by a subject (motion_take), placed in the studio (place).
    Return: local_R (F, J, 3, 3), root_trans (F, 3), joints (F, J, 3) world, global_R (F, J, 3, 3)."""
    m, rng = motion_take(action, subject, take, n_frames, seed, vary, fps)
    return place(m, subject, rng, radius, vary)


def make_chain(subject, take, n_frames, families=None, seed=0, radius=1.0, fps=FPS_HZ):
    """A long take that chains motions of `families` (default SEEN_FAMILIES), each 1.5-3.5 s, into one of n_frames:
    over 0.5-0.8 s the next motion's angles, yaw, lift and root velocity are blended in (a smoothstep), so the
    joints and the root move on without a jump; each motion's path is turned so that it heads back toward the
    studio's centre. Return place's four arrays and the family of each frame (F,) (the incoming one from the
    middle of each blend)."""
    families = SEEN_FAMILIES if families is None else families
    rng = np.random.default_rng([seed, subject["sid"], 7919, take])
    A, yaw, vel, lift = np.zeros((n_frames, J, 3)), np.zeros(n_frames), np.zeros((n_frames, 2)), np.zeros(n_frames)
    label, end, k, a = np.zeros(n_frames, int), 0, 0, None
    while end < n_frames:                                           # motion k: frames start .. end, the first
        other = [f for f in families if f != a] or families         # `blend` of them over the last of motion k-1
        a = other[rng.integers(len(other))]                         # (another motion than the last)
        blend = min(int(rng.uniform(0.5, 0.8) * fps), end)
        start = end - blend
        n = min(int(rng.uniform(1.5, 3.5) * fps) + blend, n_frames - start)
        m, _ = motion_take(a, subject, 10 ** 6 + 1000 * take + k, n, seed, fps=fps)   # no plain take's stream
        d, pos = m.xy[-1] - m.xy[0], vel[:start].sum(0)
        if (move := np.linalg.norm(d)) > 1e-6:                      # at most 1 m a motion, headed toward the centre
            m.xy *= min(1.0, 1.0 / move)
            goal = rng.normal(0, 0.3, 2) - pos
            turn = np.arctan2(goal[1], goal[0]) - np.arctan2(d[1], d[0])
        else:                                                       # on the spot: face about the same way
            turn = yaw[start] - m.yaw[0] + rng.uniform(-1.5, 1.5)
        c, s = np.cos(turn), np.sin(turn)
        v = np.gradient(m.xy @ np.array([[c, s], [-s, c]]), axis=0) if n > 1 else np.zeros((1, 2))
        y = m.yaw + turn
        y += 2 * np.pi * np.round((yaw[start] - y[0]) / (2 * np.pi))   # within half a turn of the yaw so far
        w = _smoothstep((np.arange(n) + 1) / (blend + 1))           # 0 -> 1 over the blend, then 1
        sl = slice(start, start + n)
        A[sl] = (1 - w[:, None, None]) * A[sl] + w[:, None, None] * m.A
        yaw[sl], lift[sl] = (1 - w) * yaw[sl] + w * y, (1 - w) * lift[sl] + w * m.lift
        vel[sl] = (1 - w[:, None]) * vel[sl] + w[:, None] * v
        label[start + blend // 2:] = FAMILIES.index(a)
        end, k = start + n, k + 1
    m = Take(np.arange(n_frames) / fps, 1.0, rng)
    m.A, m.yaw, m.lift, m.xy = A, yaw, lift, np.cumsum(vel, 0)
    return (*place(m, subject, rng, radius), label)


_MIRROR = {j: j for j in range(J)}
for _l, _r in LR_PAIRS:
    _MIRROR[_l], _MIRROR[_r] = _r, _l


# -----------------------------------------------------------------------------
# the studio and its iToF sensors (sec:dataset: 320 x 240 after binning). Four fixed sensors at the corners of
# the capture area (sensor 0 is the paper's single view); training takes draw their own sensor instead.

ROOM = np.array([[-5.0, 5.0], [-5.0, 5.0], [0.0, 3.2]])            # x, y, z extent of the studio (m)
# sensor poses the training takes never use (the novel-sensor protocol): world azimuths, seen from the
# subject, inside this band, mounted 1.2-1.8 m high (a tripod), below every training sensor
NOVEL_AZIMUTH = (np.radians(150), np.radians(210))


def make_sensor(C, target, scale=0.5):
    """An iToF sensor at C (3,) looking at target (3,), image rows along the world's down direction. Intrinsics K
    are those of a 320 x 240 sensor (fx = fy = 250 px, a 65 x 51 degree field of view) scaled by `scale`; T_ext
    (4, 4) maps sensor coordinates (OpenCV: x right, y down, z forward) to the world. Return a dict with K, T_ext,
    H, W, rays (H*W, 3) (the world directions of the pixels' centres, with unit depth along the optical axis) and
    ref_depth (H, W), the depth map D_ref of the empty studio."""
    W, H = int(round(320 * scale)), int(round(240 * scale))
    K = np.array([[250 * scale, 0, W / 2], [0, 250 * scale, H / 2], [0, 0, 1]])
    v, u = np.mgrid[0:H, 0:W]
    d = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)  # (H, W, 3)
    C = np.asarray(C, float)
    z = np.asarray(target, float) - C
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.stack([x, np.cross(z, x), z], 1), C
    rays = d.reshape(-1, 3) @ T[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):           # the first floor/wall/ceiling hit, analytically
        t = np.where(rays > 0, (ROOM[:, 1] - C) / rays, (ROOM[:, 0] - C) / rays)
    ref = np.where(np.isfinite(t) & (t > 0), t, np.inf).min(1).reshape(H, W)
    return dict(K=K, T_ext=T, H=H, W=W, rays=rays, ref_depth=ref)


def make_sensors(scale=0.5):
    """The four fixed sensors, 2.5 m high at the corners of a 3.8 x 3.8 m capture area, aimed at its centre."""
    return [make_sensor((cx, cy, 2.5), (0, 0, 0.85), scale) for cx, cy in ((1.9, 1.9), (-1.9, 1.9), (-1.9, -1.9),
                                                                          (1.9, -1.9))]


def in_view(sensor, points, margin=2):
    """Whether every point (n, 3) projects inside the sensor's image (at least `margin` px from its border)."""
    p = (points - sensor["T_ext"][:3, 3]) @ sensor["T_ext"][:3, :3]
    z = p[:, 2]
    u, v = sensor["K"][0, 0] * p[:, 0] / z + sensor["K"][0, 2], sensor["K"][1, 1] * p[:, 1] / z + sensor["K"][1, 2]
    return bool((z > 0.2).all() and (u >= margin).all() and (u <= sensor["W"] - margin).all()
                and (v >= margin).all() and (v <= sensor["H"] - margin).all())


def draw_sensor(rng, body, novel=False):
    """A random sensor for one take whose body surface points over all frames are `body` (n, 3): any ceiling
    corner or wall 2.0-3.0 m high and 2-5 m from the subject (outside NOVEL_AZIMUTH), or with novel=True a
    tripod 1.2-1.8 m high inside NOVEL_AZIMUTH; resolution 0.35-0.8 of 320 x 240; aimed at the body's
    centre, and moved back 15% at a time until the whole body is in view. Also draws the take's depth noise.
    Return (sensor, render_depth keyword arguments)."""
    lo, hi = NOVEL_AZIMUTH
    az = rng.uniform(lo, hi) if novel else rng.uniform(hi, lo + 2 * np.pi)
    h = rng.uniform(1.2, 1.8) if novel else rng.uniform(2.0, 3.0)
    dist = rng.uniform(2.0, 5.0)
    scale = min(rng.uniform(0.35, 0.55) * dist / 2.5, 0.8)          # a farther sensor has more pixels, so the
                                                                    # clouds are about as dense at every distance
    centre = body.mean(0)
    aim = centre + rng.normal(0, 0.05, 3)
    for _ in range(20):
        C = np.r_[np.clip(centre[:2] + dist * np.array([np.cos(az), np.sin(az)]), ROOM[:2, 0] + 0.1,
                          ROOM[:2, 1] - 0.1), h]
        sensor = make_sensor(C, aim, scale)
        if in_view(sensor, body):
            break
        dist *= 1.15
    noise = dict(noise=rng.uniform(0.002, 0.010), stray=rng.uniform(0.0005, 0.002), edge=rng.uniform(0.1, 0.3))
    return sensor, noise


def ray_capsules(C, rays, ends, radii):
    """Depth of the first hit of rays C + t d (rays (R, 3) with unit depth, one origin C) on capsules ends (K, 2, 3),
    radii (K,), inf on a miss: cylinder, else the nearer end's sphere, in closed form. Dot products with the
    common origin are matrix products; the closed form then runs only on the (ray, capsule) pairs whose line
    passes within a capsule's bounding sphere (a few of the R x K)."""
    n = np.linalg.norm(rays, axis=1)
    rd = rays / n[:, None]                                          # (R, 3) unit directions
    pa, pb = ends[:, 0], ends[:, 1]                                 # (K, 3)
    ba, oa, ob = pb - pa, C - pa, C - pb
    baba, baoa, oaoa, obob = (ba * ba).sum(1), (ba * oa).sum(1), (oa * oa).sum(1), (ob * ob).sum(1)
    bard, rdoa, rdob = rd @ ba.T, rd @ oa.T, rd @ ob.T              # (R, K)
    om = (oa + ob) / 2                                              # C - the capsule's centre
    reach = np.sqrt(baba) / 2 + radii + 1e-6                        # the bounding sphere's radius, and a margin
    r, k = np.nonzero((om * om).sum(1) - ((rdoa + rdob) / 2) ** 2 <= reach ** 2)   # the pairs that may hit
    baba, baoa, oaoa, obob, r2 = baba[k], baoa[k], oaoa[k], obob[k], radii[k] ** 2
    bard, rdoa, rdob = bard[r, k], rdoa[r, k], rdob[r, k]
    a = baba - bard ** 2
    b = baba * rdoa - baoa * bard
    c = baba * oaoa - baoa ** 2 - r2 * baba
    h = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(h)) / a                                   # the cylinder
        y = baoa + t * bard
        body = (h >= 0) & (a > 1e-12) & (y > 0) & (y < baba)
        cap_a = (y <= 0) | (a <= 1e-12) | ~np.isfinite(y)
        bc = np.where(cap_a, rdoa, rdob)                            # the end caps
        hc = bc ** 2 - np.where(cap_a, oaoa, obob) + r2
        t = np.where(body, t, np.where(hc >= 0, -bc - np.sqrt(hc), np.inf))
    depth = np.full(len(rd), np.inf)
    np.minimum.at(depth, r, np.where(t > 0, t, np.inf))
    return depth / n


def render_depth(sensor, ends, radii, rng, noise=0.004, stray=0.001, edge=0.2):
    """A noisy iToF depth map of the body (capsules ends (K, 2, 3)) in the studio, with self-occlusion; rays are
    cast only inside the body's projected bounding box. Noise: Gaussian (`noise` m), stray pixels (a fraction
    `stray` of random depths), mixed pixels on a fraction `edge` of the silhouette's edge (depth between the
    body's and the wall's). Return depth (H, W), clean depth (H, W), body mask (H, W)."""
    H, W, K, T, ref = sensor["H"], sensor["W"], sensor["K"], sensor["T_ext"], sensor["ref_depth"]
    C = T[:3, 3]
    clean, mask = ref.copy(), np.zeros((H, W), bool)
    pc = (ends.reshape(-1, 3) - C) @ T[:3, :3]                      # capsule ends in the sensor frame
    z = np.maximum(pc[:, 2], 0.1)
    pad = np.repeat(radii, 2) * K[0, 0] / z + 2
    u, v = K[0, 0] * pc[:, 0] / z + K[0, 2], K[1, 1] * pc[:, 1] / z + K[1, 2]
    u0, u1 = int(max(0, (u - pad).min())), int(min(W, (u + pad).max() + 1))
    v0, v1 = int(max(0, (v - pad).min())), int(min(H, (v + pad).max() + 1))
    if u1 > u0 and v1 > v0:
        idx = (np.arange(v0, v1)[:, None] * W + np.arange(u0, u1)[None]).reshape(-1)
        t = ray_capsules(C, sensor["rays"][idx], ends, radii)
        hit = t < ref.flat[idx]
        clean.flat[idx[hit]] = t[hit]
        mask.flat[idx[hit]] = True
    depth = clean + rng.normal(0, noise, (H, W))
    m = np.pad(mask, 1)
    mixed = np.flatnonzero(mask & ~(m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]))  # the inner edge
    mixed = mixed[rng.random(len(mixed)) < edge]
    w = rng.random(len(mixed))
    depth.flat[mixed] = w * clean.flat[mixed] + (1 - w) * ref.flat[mixed]
    s = rng.choice(H * W, rng.binomial(H * W, stray), replace=False)
    depth.flat[s] = rng.uniform(0.3, 6.0, len(s))
    return depth, clean, mask


def capsule_sdf(points, ends, radii):
    """Distance from points (M, 3) to the body's surface, negative inside: min_k |p - segment_k| - r_k."""
    pa, ba = ends[None, :, 0], (ends[:, 1] - ends[:, 0])[None]
    pv = points[:, None] - pa
    h = np.clip((pv * ba).sum(-1) / np.maximum((ba * ba).sum(-1), 1e-12), 0, 1)
    return (np.linalg.norm(pv - h[..., None] * ba, axis=-1) - radii[None]).min(1)


# -----------------------------------------------------------------------------
# alg:subject_extraction_concise_hs (sec:supp_dataset): depth -> segmented human point cloud

def connected_components(n, i, j):
    """Labels (n,) of the connected components of the graph with edges i[k] - j[k]: each node gets the smallest
    node index of its component (min-label propagation with pointer jumping; same result as DFS/BFS)."""
    lab = np.arange(n)
    while True:
        new = lab.copy()
        np.minimum.at(new, i, lab[j])
        np.minimum.at(new, j, lab[i])
        while (new[new] != new).any():                              # pointer jumping
            new = new[new]
        if (new == lab).all():
            return lab
        lab = new


def pairwise_distances(points):
    """(N, N) Euclidean distances (dbscan and SOR share one matrix inside segment_human)."""
    x = torch.as_tensor(np.asarray(points, np.float64))
    return torch.cdist(x, x).numpy()


def dbscan(points, eps, min_samples, dist=None):
    """DBSCAN (Ester et al. 1996) as sklearn defines it: a core point has at least min_samples points within
    eps, itself included; clusters are the connected components of core points, extended by the border points
    within eps of a core point (a border point shared by two clusters joins its nearest core point's);
    everything else is noise (-1). Clusters are numbered in order of their lowest core-point index, as sklearn
    does. points (N, 3) -> labels (N,) int. O(N^2) memory; `dist` (N, N) may be given."""
    N = len(points)
    labels = np.full(N, -1)
    if N == 0:
        return labels
    d = pairwise_distances(points) if dist is None else dist
    i, j = np.divmod(np.flatnonzero(d <= eps), N)                   # neighbour pairs, (i, i) included
    core = np.bincount(i, minlength=N) >= min_samples
    cc = core[i] & core[j]
    comp = connected_components(N, i[cc], j[cc])                    # a cluster's label: its lowest core index
    labels[core] = comp[core]
    b = ~core[i] & core[j]                                          # border point i next to core point j
    if b.any():
        bi, bj = i[b], j[b]
        order = np.lexsort((d[bi, bj], bi))                         # nearest core neighbour first for each bi
        first = np.r_[True, bi[order][1:] != bi[order][:-1]]
        labels[bi[order][first]] = comp[bj[order][first]]
    found = labels >= 0
    labels[found] = np.unique(labels[found], return_inverse=True)[1]  # renumbered 0, 1, ... in that order
    return labels


def statistical_outlier_removal(points, k=16, std_ratio=2.0, dist=None):
    """Statistical Outlier Removal (Rusu et al. 2010) as PCL defines it: d_i = mean distance of point i to its k
    nearest neighbours (itself excluded); keep where d_i <= mean(d) + std_ratio * std(d) (sample std, n - 1).
    points (N, 3) -> keep mask (N,) bool. `dist` (N, N') may be given (columns beyond the N points at inf)."""
    N = len(points)
    if N <= k:
        return np.ones(N, bool)
    if dist is not None:
        d = np.sort(np.partition(dist, k, axis=1)[:, :k + 1], 1)  # the k + 1 smallest hold itself, at distance 0
        d = d.astype(np.float64).sum(1) / k
    else:
        d = knn_mean_distance(np.asarray(points, np.float64), k)
    return d <= d.mean() + std_ratio * d.std(ddof=1)


def knn_mean_distance(x, k, block=2):
    """Mean distance of each point of x (N, 3) to its k nearest others (itself excluded), exact, without the
    N x N matrix. Blocks of side block * h, h first the median k-th neighbour distance of 64 sampled points:
    each block's points are compared with the points of the block grown by h (`_grid_pass`), which finds
    every neighbour of a point p nearer than m_p, p's distance to the grown block's faces (>= h). The points
    whose k-th distance found exceeds m_p (outliers, sparse parts) go again with h doubled; the last few, or
    when h reaches the cloud's extent, are compared with all. -> (N,)."""
    N = len(x)
    rel = x - x.min(0)                                                  # (N, 3), >= 0
    extent = float(rel.max())
    h = max(float(np.median(_k_smallest(x[np.linspace(0, N - 1, min(N, 64)).astype(int)], x, k).max(1))),
            extent / 256) or 1.0
    out, todo = np.empty(N), np.arange(N)
    while len(todo) > 64 and h < extent:
        todo = _grid_pass(rel, todo, k, h, block, out)
        h *= 2
    if len(todo):
        out[todo] = _k_smallest(x[todo], x, k).sum(1)
    return out / k


def _grid_pass(rel, todo, k, h, block, out):
    """One pass of `knn_mean_distance` over the points todo: out[p] = the sum of p's k + 1 smallest distances
    (itself, at 0, among them) where they are certain, the rest returned (their indices)."""
    blk = np.floor(rel[todo] / (block * h)).astype(np.int64)            # (n, 3) block of each point
    dims = blk.max(0) + 1
    key = (blk[:, 0] * dims[1] + blk[:, 1]) * dims[2] + blk[:, 2]
    order = np.argsort(key, kind="stable")
    starts = np.flatnonzero(np.r_[True, key[order][1:] != key[order][:-1]])
    by_x = np.argsort(rel[:, 0])                                        # candidates: an x slab, then y and z
    xs, ys, zs = rel[by_x].T.copy()
    left = []
    for a, b in zip(starts, np.r_[starts[1:], len(todo)]):
        lo = blk[order[a]] * block * h - h                              # the grown block [lo, hi)
        hi = lo + (block + 2) * h
        s, e = np.searchsorted(xs, (lo[0], hi[0]))
        y, z = ys[s:e], zs[s:e]
        near = by_x[s:e][(y >= lo[1]) & (y < hi[1]) & (z >= lo[2]) & (z < hi[2])]
        own = todo[order[a:b]]
        if len(near) <= k:                                              # fewer than k others
            left.append(own)
            continue
        d = _k_smallest(rel[own], rel[near], k)                         # (n, k + 1)
        margin = np.minimum(rel[own] - lo, hi - rel[own]).min(1)        # (n,) distance to the faces
        sure = d[:, -1] < margin * (1 - 1e-9)                           # (rounding: a little inside)
        out[own[sure]] = d[sure].sum(1)
        left.append(own[~sure])
    return np.concatenate(left)


def _k_smallest(q, x, k):
    """The k + 1 smallest distances (unordered) of each point of q (Q, 3) to x (N, 3), N > k: itself, at 0,
    is one of them when q is in x. From exact coordinate differences. -> (Q, k + 1)."""
    d2 = np.square(q[:, None, 0] - x[None, :, 0])                      # (Q, N)
    for c in (1, 2):
        d2 += np.square(q[:, None, c] - x[None, :, c])
    return np.sqrt(np.partition(d2, k, axis=1)[:, :k + 1])


def _pixel_components(mask):
    """8-connected components of a boolean image: (pixel indices (M,), labels (M,))."""
    H, W = mask.shape
    idx = np.flatnonzero(mask)
    lut = np.full(H * W + 1, -1)                                    # pixel -> its index in idx, -1 off the mask
    lut[idx] = np.arange(len(idx))
    v, u = np.divmod(idx, W)
    I, Jn = [], []
    for dv, du in ((0, 1), (1, -1), (1, 0), (1, 1)):               # each undirected 8-neighbour pair once
        vv, uu = v + dv, u + du
        ok = (vv < H) & (uu >= 0) & (uu < W)
        nb = np.where(ok, lut[np.where(ok, vv * W + uu, H * W)], -1)
        I.append(np.flatnonzero(nb >= 0)), Jn.append(nb[nb >= 0])
    return idx, connected_components(len(idx), np.concatenate(I), np.concatenate(Jn))


def back_project(D, idx, K, T_ext):
    """The world points (M, 3) of the flat pixel indices idx (M,) of depth map D (H, W): the intrinsics K (depth
    along the optical axis), then the extrinsics T_ext (x, y, z, 1)^T."""
    v, u = np.divmod(idx, D.shape[1])
    z = D.flat[idx]
    P = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0] * z, (v + 0.5 - K[1, 2]) / K[1, 1] * z, z], -1)
    return P @ T_ext[:3, :3].T + T_ext[:3, 3]


def segment_human(depth, ref_depth, K, T_ext, tau=0.05, eps=0.1, min_samples=5, join=0.2, sor_k=12, sor_std=3.0,
                  return_pixels=False):
    """alg:subject_extraction_concise_hs: depth map D (H, W) -> the human's world-frame points (M, 3).
    1. background elimination: D(u, v) <- 0 where |D - D_ref| < tau (also invalid pixels, D <= 0);
    2. the largest 8-connected component (the paper's DFS);
    3. back-projection with the intrinsics K (depth along the optical axis), 4. the extrinsics T_ext (4, 4);
    5. DBSCAN(eps, min_samples), keeping its largest cluster and every cluster within `join` metres of it (the
       paper only says DBSCAN removes outliers; a forearm in front of the torso is a cluster of its own, a stray
       blob half a metre off is not kept); 6. SOR(sor_k, sor_std).
    With return_pixels, also the flat pixel indices (M,) of the returned points."""
    D = np.where(np.abs(depth - ref_depth) < tau, 0.0, depth)
    D[~np.isfinite(D)] = 0
    idx, lab = _pixel_components(D > 0)
    if len(idx) == 0:
        return (np.zeros((0, 3)), idx) if return_pixels else np.zeros((0, 3))
    idx = idx[lab == np.bincount(lab).argmax()]
    P = back_project(D, idx, K, T_ext)
    dist = torch.cdist(*[torch.as_tensor(P, dtype=torch.float32)] * 2).numpy()  # float32: faster, exact enough
    lab = dbscan(P, eps, min_samples, dist)
    if (lab >= 0).any():                                            # the largest cluster and those within `join`
        big = lab == np.bincount(lab[lab >= 0]).argmax()
        other = np.flatnonzero(~big & (lab >= 0))
        near = other[dist[other][:, big].min(1) <= join] if len(other) else other
        keep = big | np.isin(lab, np.unique(lab[near]))
        if not keep.all():
            dist[:, ~keep] = np.inf                                 # only kept points remain neighbours
            P, idx, dist = P[keep], idx[keep], dist[keep]           # dist (M, M_before): SOR needs rows only
    keep = statistical_outlier_removal(P, sor_k, sor_std, dist)
    return (P[keep], idx[keep]) if return_pixels else P[keep]


# -----------------------------------------------------------------------------
# GPC, graph-based point cloud clustering (sec:supp_gpc), an optional filter for noisy LiDAR-like clouds

def gpc(points, radius=0.1, lam=3.0, n_c=10, k=8, margin=0.1):
    """sec:supp_gpc. points (N, 3) -> keep mask (N,) bool.
    1. project onto the xy-plane and cluster by BFS over the graph of points within `radius` (in xy; found here
       as connected components, the same clusters; O(N^2) memory);
    2. per cluster C_i keep x with |z(x) - mu(C_i)| < lam * sigma(C_i); drop the cluster if fewer than n_c remain;
    3. the largest cluster C_i*; M1, M2 = min, max of |z| over C_i* -/+ margin (the paper only says the bounds
       are derived from C_i*'s depths);
    4. reachable clusters: those with a point x_k among the k nearest neighbours (3D, among the surviving points)
       of some x_j in C_i*, with M1 < |z(x_k)| < M2; 5. output C_i* and the reachable clusters.
    z is the coordinate projected away (height in our world frame, as in LiDARHuman26M's sensor frame)."""
    points = np.asarray(points, np.float64)
    N = len(points)
    if N == 0:
        return np.zeros(0, bool)
    xy = torch.as_tensor(points[:, :2], dtype=torch.float32)
    i, j = np.divmod(np.flatnonzero((torch.cdist(xy, xy) <= radius).numpy()), N)
    lab = connected_components(N, i, j)                             # the xy clusters C_i, (N,)
    z = points[:, 2]
    size = np.bincount(lab, minlength=N)
    mu = np.bincount(lab, z, N)[lab] / size[lab]                    # mu(C_i) and sigma(C_i) per point
    sd = np.sqrt(np.bincount(lab, (z - mu) ** 2, N)[lab] / size[lab])
    m = (np.abs(z - mu) < lam * sd) | (sd == 0)
    alive = m & (np.bincount(lab[m], minlength=N)[lab] >= n_c)      # the depth-filtered clusters, n_c or more
    if not alive.any():
        return alive
    star = alive & (lab == np.bincount(lab[alive], minlength=N).argmax())   # C_i*
    M1, M2 = np.abs(z[star]).min() - margin, np.abs(z[star]).max() + margin
    ai = np.flatnonzero(alive)
    p = torch.as_tensor(points, dtype=torch.float32)
    d = torch.cdist(p[star], p[ai])                                 # (|C_i*|, |alive|)
    nn = ai[d.topk(min(k + 1, len(ai)), 1, largest=False).indices.numpy().reshape(-1)]  # kNN, itself included
    nn = nn[(np.abs(z[nn]) > M1) & (np.abs(z[nn]) < M2)]
    return alive & np.isin(lab, np.unique(lab[nn]))


def gpc_masks(clouds):
    """gpc on every cloud of a list (train.py / sample.py --gpc) -> one keep mask (sum of sizes,) bool. A cloud
    that GPC would empty keeps all its points, and their number is reported."""
    keep, emptied, progress = [], 0, Progress(len(clouds), "GPC", unit="clouds")
    for c in clouds:
        k = gpc(c)
        emptied += not k.any()
        keep.append(k if k.any() else np.ones(len(c), bool))
        progress.update()
    keep = np.concatenate(keep) if keep else np.zeros(0, bool)
    progress.close(f"kept {keep.mean() if len(keep) else 1:.1%} of the points"
                   + (f"; {emptied} clouds it would empty are kept whole" if emptied else ""))
    return keep


def gpc_check(n_frames=120, noise=0.01, stray=0.01, edge=0.5, seed=0):
    """sec:supp_gpc's claim on noisy toy clouds (data.py --gpc-check): test subjects' frames seen by sensor 0 with
    LiDAR-like noise (`noise` m, a fraction `stray` of stray pixels, mixed pixels on a fraction `edge` of the
    silhouette), kept by background elimination alone. For the raw cloud, GPC of it and the toy's own segmentation
    (segment_human), the chamfer distance to the visible body surface (the back-projected noise-free depth): the
    mean of points -> surface (|capsule_sdf|) and surface -> nearest point, and the share of points off the body by
    more than 5 cm. Prints a table and returns {cloud: (chamfer mm, outlier share, points)}."""
    rng, sensor = np.random.default_rng(seed), make_sensors(0.5)[0]
    K, T_ext, ref = sensor["K"], sensor["T_ext"], sensor["ref_depth"]
    stats = {"raw": [], "GPC(raw)": [], "segment_human": []}
    jobs = [(sid, a) for sid in TEST_SUBJECTS for a in FAMILIES]
    progress = Progress(n_frames, "GPC check")
    for k in range(n_frames):
        sid, a = jobs[k % len(jobs)]
        sub = make_subject(sid)
        _, _, P, G = make_motion(a, sub, k // len(jobs), 12, seed)
        ends = capsule_ends(P, G, sub["scale"])[-1]
        depth, clean, mask = render_depth(sensor, ends, sub["radii"], rng, noise=noise, stray=stray, edge=edge)
        surface = torch.as_tensor(back_project(clean, np.flatnonzero(mask), K, T_ext), dtype=torch.float32)
        D = np.where(np.abs(depth - ref) < 0.05, 0.0, depth)
        raw = back_project(D, np.flatnonzero(D > 0), K, T_ext)
        seg = segment_human(depth, ref, K, T_ext)
        for name, cloud in (("raw", raw), ("GPC(raw)", raw[gpc(raw)]), ("segment_human", seg)):
            off = np.abs(capsule_sdf(cloud, ends, sub["radii"]))
            back = torch.cdist(surface, torch.as_tensor(cloud, dtype=torch.float32)).min(1).values.mean().item()
            stats[name].append((500 * (off.mean() + back), (off > 0.05).mean(), len(cloud)))
        progress.update()
    progress.close()
    out = {name: tuple(np.mean(v, 0)) for name, v in stats.items()}
    print(f"sec:supp_gpc on {n_frames} noisy frames of test subjects {TEST_SUBJECTS} by sensor 0 (noise {noise * 1000:g} "
          f"mm, stray pixels {stray:.1%}, mixed edge pixels {edge:.0%}):")
    print(f"{'cloud':<15} {'chamfer to the body (mm)':>25} {'points off the body > 5 cm':>27} {'points':>7}")
    for name, (ch, off, n) in out.items():
        print(f"{name:<15} {ch:>25.1f} {off:>27.1%} {n:>7.0f}")
    return out


# -----------------------------------------------------------------------------
# ToyMVPose3D: build, cache, load

VERSION = 7
SPLITS = ("train", "val", "test", "novel_sensor", "long")
CHAIN = "mixed"                                                     # the family of a chained take (make_chain)
SEQ_FAMILIES = FAMILIES + (CHAIN,)
# train: many short takes, each its own subject, family (SEEN_FAMILIES, free motion a third of them) and random
# sensor, and chained takes of the seen families; val: the seen families and one chained take per subject,
# sensor 0; test: every family, sensor 0; novel_sensor: the test split's takes of subject 43 seen by novel
# sensors; long: chained 10 s takes of the test subjects, sensor 0, the first of each subject from the seen
# families, the second from every family (the unseen ones too).
# default: 440 short training takes x 16 frames and 10 chained ones x 300 (8,690 windows at T = 4), 44 val,
# 108 test, 27 novel-sensor and 8 long sequences, 23,024 frames. full: MVPose3D's scale (215k frames) at 320 x 240
SIZES = {
    "tiny": dict(train=(1, 2), train_takes=8, frames=12, val=(41,), test=(43,), test_takes=1, test_frames=12,
                 val_frames=12, families=("walking_in_place", "kick", "sit_to_stand", "free_motion", "spin"),
                 scale=0.4, train_chains=0, val_chains=0, long_takes=1, chain_frames=110),
    "default": dict(train=TRAIN_SUBJECTS, train_takes=440, frames=16, val=VAL_SUBJECTS, test=TEST_SUBJECTS,
                    test_takes=1, test_frames=64, val_frames=32, families=FAMILIES, scale=0.5, train_chains=10,
                    val_chains=1, long_takes=2, chain_frames=300),
    "full": dict(train=TRAIN_SUBJECTS, train_takes=9600, frames=20, val=VAL_SUBJECTS, test=TEST_SUBJECTS,
                 test_takes=4, test_frames=300, val_frames=300, families=FAMILIES, scale=1.0, train_chains=200,
                 val_chains=2, long_takes=4, chain_frames=600),
}


def chain_families(size, split, take):
    """The families a chained take of `split` draws its motions from: the seen ones, and for the long split's
    odd takes every family of the set (the unseen ones too)."""
    fams = SIZES[size]["families"]
    return tuple(a for a in fams if split == "long" and take % 2 == 1 or a in SEEN_FAMILIES)


def takes(size="default", seed=0):
    """The takes of a set: a list of (split, subject, family, take, frames); family CHAIN is a chained take."""
    cfg = SIZES[size]
    seen = [a for a in cfg["families"] if a in SEEN_FAMILIES and a != "free_motion"]
    rng = np.random.default_rng([seed, 7])
    out = []
    for k in range(cfg["train_takes"]):                             # a third free motion, the rest the seen families
        a = "free_motion" if ("free_motion" in cfg["families"] and k % 3 == 2) else seen[rng.integers(len(seen))]
        out.append(("train", cfg["train"][k % len(cfg["train"])], a, k, cfg["frames"]))
    out += [("train", cfg["train"][(7 * k) % len(cfg["train"])], CHAIN, k, cfg["chain_frames"])
            for k in range(cfg["train_chains"])]
    out += [("val", s, a, 0, cfg["val_frames"]) for s in cfg["val"] for a in cfg["families"] if a in SEEN_FAMILIES]
    out += [("val", s, CHAIN, r, cfg["chain_frames"]) for s in cfg["val"] for r in range(cfg["val_chains"])]
    out += [("test", s, a, r, cfg["test_frames"]) for s in cfg["test"] for a in cfg["families"]
            for r in range(cfg["test_takes"])]
    out += [("novel_sensor", s, a, 0, cfg["test_frames"]) for s in cfg["test"][:1] for a in cfg["families"]]
    out += [("long", s, CHAIN, r, cfg["chain_frames"]) for s in cfg["test"] for r in range(cfg["long_takes"])]
    return out


def pose_vector(joints, local_R):
    """Pose X per frame (subsec:method_preliminaries): [root-relative joints (J, 3); 6D local rotations (J, 6)].
    joints (F, J, 3), local_R (F, J, 3, 3) -> (F, J, 9) float32."""
    return np.concatenate([joints - joints[:, :1], rotation_6d(local_R)], -1).astype(np.float32)


def body_points(ends, radii):
    """Points that bound the capsules ends (..., C, 2, 3): every end moved by its radius along each axis, (n, 3)."""
    shift = np.concatenate([np.zeros((1, 3)), np.eye(3), -np.eye(3)])        # (7, 3)
    return (ends[..., None, :] + radii[:, None, None, None] * shift).reshape(-1, 3)


def take_sensors(rng, body, views, kind, scale=0.5):
    """The (sensor, render_depth noise) pairs of one take whose body surface points are `body` (n, 3): kind
    "fixed" the fixed sensors 0..views-1 at `scale` (default noise), "train" or "novel" `views` draw_sensor draws."""
    if kind == "fixed":
        return [(s, {}) for s in make_sensors(scale)[:views]]
    return [draw_sensor(rng, body, novel=kind == "novel") for _ in range(views)]


def render_take(ends, radii, sensors, rng):
    """Per frame, the segmented clouds of each (sensor, noise) in `sensors`: a list over frames of lists of (n, 3)."""
    clouds = [[] for _ in range(len(ends))]
    for s, noise in sensors:
        for f in range(len(ends)):
            depth, _, _ = render_depth(s, ends[f], radii, rng, **noise)
            clouds[f].append(segment_human(depth, s["ref_depth"], s["K"], s["T_ext"]).astype(np.float32))
    return clouds


def _build_job(args):
    """One take: its motion (a chained one for family CHAIN; the held-out splits' radius is smaller, so sensor 0
    sees it all), then its sensors (train: `views` random ones; val/test/long: the fixed sensors 0..views-1;
    novel_sensor: `views` novel ones) and per frame a depth map and its segmented cloud. Return the take, local_R,
    joints, the clouds, the sensors' positions (views, 3) and the family of each frame (F,)."""
    size, seed, views, (split, sid, a, take, F) = args
    torch.set_num_threads(1)                                        # one core per worker
    subject = make_subject(sid)
    radius = 2.0 if split == "train" else 1.0
    if a == CHAIN:
        local_R, _, P, G, motion = make_chain(subject, take, F, chain_families(size, split, take), seed, radius)
    else:
        local_R, _, P, G = make_motion(a, subject, take, F, seed, radius=radius)
        motion = np.full(F, FAMILIES.index(a))
    ends = capsule_ends(P, G, subject["scale"])                    # (F, C, 2, 3)
    rng = np.random.default_rng([seed, sid, SEQ_FAMILIES.index(a), take, SPLITS.index(split)])
    kind = {"train": "train", "novel_sensor": "novel"}.get(split, "fixed")
    sensors = take_sensors(rng, body_points(ends, subject["radii"]), views, kind, SIZES[size]["scale"])
    clouds = render_take(ends, subject["radii"], sensors, rng)
    return (split, sid, a, take), local_R, P, clouds, np.array([s["T_ext"][:3, 3] for s, _ in sensors]), motion


def savez_atomic(path, **arrays):
    """np.savez through atomic_output: a crash leaves no torn cache, and two runs building the same cache at once
    do not write into one temporary file. Written through a file object, so that np.savez adds no ".npz"."""
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


class WriteError(ValueError):
    """An output or a cache that cannot be written (a full disk, a read-only folder): a ValueError of one line, as
    the CLIs report them."""


@contextlib.contextmanager
def reported_write(path, hint=""):
    """An OSError while writing `path` becomes one WriteError line that names it (atomic_output left no temporary)."""
    try:
        yield
    except OSError as e:
        raise WriteError(f"could not write {path} ({e.strerror or e}){hint}") from None


CACHE_HINT = "; give a writable cache folder with room (--data-root; data.py --root)"


def write_cache(path, **arrays):
    """savez_atomic; a failed write (a full disk) is one WriteError line and leaves no temporary file."""
    with reported_write(path, CACHE_HINT):
        savez_atomic(path, **arrays)


def check_cache_folder(root):
    """Before a long build or FPS whose result goes to the cache folder root: one WriteError line where root cannot
    be created or written (read-only), instead of a failure at the end."""
    try:
        probe_dir(root)
    except OSError as e:
        why = "a file, not a folder" if os.path.isfile(root) else e.strerror or e
        raise WriteError(f"cannot write the cache in {root} ({why}){CACHE_HINT}") from None


def read_npz(path, keys=None):
    """The arrays of an .npz as a dict (only `keys`, those present, if given); ValueError with one line for a missing,
    empty, unreadable, truncated or non-.npz file."""
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such file")
    if os.path.getsize(path) == 0:
        raise ValueError(f"{path}: empty file, expected an .npz archive")
    try:
        with open(path, "rb") as f:
            magic = f.read(6)
    except OSError as e:
        raise ValueError(f"{path}: cannot read it ({e.strerror or e})") from None
    if magic == b"\x93NUMPY":
        raise ValueError(f"{path}: a single .npy array, expected an .npz archive of named arrays")
    if not magic.startswith(b"PK"):
        raise ValueError(f"{path}: not an .npz archive (a zip of named arrays), starts with {magic!r}")
    try:
        with np.load(path, allow_pickle=False) as f:              # read each array once
            return {k: f[k] for k in f.files if keys is None or k in keys}
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise ValueError(f"{path}: unreadable .npz (truncated or corrupt?): {first}") from None


def load_cache(path):
    """The arrays of a cache file, or None when it is missing or damaged: a damaged file is reported in one line
    on stderr and deleted, so that the caller builds it again."""
    if not os.path.exists(path):
        return None
    try:
        return read_npz(path)
    except ValueError as e:
        print(f"{e}; deleting the damaged cache and building it again", file=sys.stderr)
        try:
            os.remove(path)
        except OSError as err:
            raise WriteError(f"cannot delete the damaged cache {path} ({err.strerror or err}){CACHE_HINT}") from None
        return None


def build(size="default", seed=0, views=1, path=None, workers=2):
    """Build the set of `size` with `views` sensors per take and save it as one .npz (points as int16 mm)."""
    jobs = [(size, seed, views, tk) for tk in takes(size, seed)]
    t0, seqs = time.time(), []
    progress = Progress(sum(tk[4] for *_, tk in jobs), f"building ToyMVPose3D[{size}, {views} view(s)]")
    with worker_pool(workers) as pool:
        for out in (map if pool is None else pool.imap)(_build_job, jobs):
            seqs.append(out)
            progress.update(len(out[2]))
    progress.close()
    tk, local_R, P, clouds, sensor_xyz, motion = zip(*seqs)
    split, sid, act, take = zip(*tk)
    clouds = [c for seq in clouds for frame in seq for c in frame]  # (frame, view) order
    sizes = np.array([len(c) for c in clouds], np.int64).reshape(-1, views)  # (frames, views)
    write_cache(path, points=np.round(np.concatenate(clouds) * 1000).astype(np.int16),  # (P, 3) mm
                 cloud_sizes=sizes, joints=np.concatenate(P).astype(np.float32),
                 pose=np.concatenate([pose_vector(p, R) for p, R in zip(P, local_R)]),
                 seq_lengths=np.array([len(p) for p in P]), seq_split=np.array([SPLITS.index(s) for s in split]),
                 seq_subject=np.array(sid), seq_action=np.array([SEQ_FAMILIES.index(a) for a in act]),
                 frame_motion=np.concatenate(motion),
                 seq_take=np.array(take), seq_sensor=np.array(sensor_xyz, np.float32),
                 build_seconds=np.array(time.time() - t0))
    print(f"built {len(seqs)} sequences, {len(sizes)} frames, {sizes.mean():.0f} points per frame and view "
          f"in {fmt_time(time.time() - t0)} -> {path}", file=sys.stderr)
    return path


def _worker_init():
    """A pool worker ignores Ctrl-C (the main process alone reports it, in one line, no traceback from every worker)
    and unwinds on terminate's SIGTERM, so that atomic_output removes the temporary file of a write in flight."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(1))


@contextlib.contextmanager
def worker_pool(workers):
    """A fork Pool of `workers` `_worker_init` processes, None for one worker (the caller then maps in this
    process). Leaving normally, the workers end on the pool's sentinel (close, join): terminate's SIGTERM can
    leave a worker blocked on the task queue, and join then waits for it forever. On an error or Ctrl-C, terminated."""
    if workers <= 1:
        yield None
        return
    with mp.get_context("fork").Pool(workers, initializer=_worker_init) as pool:
        yield pool
        pool.close()
        pool.join()


def _subsample(clouds, N, seed):
    """FPS each cloud (a list of (n, 3)) down to N points (point2pose.farthest_point_sample, from index 0); a cloud
    with fewer than N points keeps them all and is padded by resampling them with replacement.
    Return (F, N, 3) float32 and the number of padded frames."""
    rng = np.random.default_rng(seed)
    out = np.zeros((len(clouds), N, 3), np.float32)
    n = np.array([len(c) for c in clouds])
    if (n == 0).any():
        raise ValueError(f"frame {int(np.argmin(n))} has an empty point cloud")
    for i in np.flatnonzero(n < N):
        out[i] = np.concatenate([clouds[i], clouds[i][rng.integers(0, n[i], N - n[i])]])
    big = np.flatnonzero(n >= N)
    big = big[np.argsort(n[big], kind="stable")]                    # similar sizes batched together
    threads = torch.get_num_threads()
    progress = Progress(len(big), f"FPS to N = {N}") if len(big) > 2048 else None   # small sets: silent
    torch.set_num_threads(1)                                        # FPS's many small ops: threads only contend
    for s in range(0, len(big), 512):
        ids = big[s:s + 512]
        batch = np.zeros((len(ids), n[ids].max(), 3), np.float32)
        for b, i in enumerate(ids):
            batch[b, :n[i]], batch[b, n[i]:] = clouds[i], clouds[i][0]  # pad with copies of the first point
        x = torch.from_numpy(batch)
        idx = farthest_point_sample(x, N)                           # (B, N); the copies are never chosen
        out[ids] = torch.gather(x, 1, idx[..., None].expand(-1, -1, 3)).numpy()
        if progress is not None:
            progress.update(len(ids))
    torch.set_num_threads(threads)
    if progress is not None:
        progress.close()
    return out, int((n < N).sum())


class WindowDataset(torch.utils.data.Dataset):
    """Windows of T consecutive frames over sequences of per-frame clouds and poses (shared by ToyMVPose3D and
    NpzSequences). Item k: points (T, N, 3) each frame centred on its centroid, center (T, 3), history
    (T-1, J, 9) the poses of the first T-1 frames, target (J, 9) the last frame's, and sequence, action, subject,
    frame (the last frame's index in its sequence). Consecutive indices in one sequence are consecutive windows."""

    def _setup(self, clouds, pose, seq_lengths, actions, subjects, names, parents, T, N, seed, fps_cache=None,
               gpc=False, motions=None):
        self.T, self.N, self.parents, self.J = T, N, tuple(int(p) for p in parents), len(parents)
        if min(seq_lengths) < T:
            raise ValueError(f"{type(self).__name__}: a sequence has {min(seq_lengths)} frames, fewer than T = {T}")
        z = load_cache(fps_cache) if fps_cache else None            # FPS results for this N, saved earlier
        if fps_cache and z is None:
            check_cache_folder(os.path.dirname(fps_cache) or ".")  # before GPC and FPS, not after
        if gpc:                                                     # sec:supp_gpc before FPS; masks cached with it
            keep = z["gpc_keep"] if z is not None and "gpc_keep" in z else gpc_masks(clouds)
            clouds = np.split(np.concatenate(clouds)[keep], np.cumsum(
                [k.sum() for k in np.split(keep, np.cumsum([len(c) for c in clouds])[:-1])])[:-1])
        self._clouds = clouds                                       # list over frames of (n, 3) float32, world frame
        if z is not None:
            pts, self.n_padded = z["points"], int(z["n_padded"])
        else:
            pts, self.n_padded = _subsample(clouds, N, seed)
            if fps_cache:
                write_cache(fps_cache, points=pts, n_padded=self.n_padded, **({"gpc_keep": keep} if gpc else {}))
        center = pts.mean(1)                                        # (F, 3)
        self._points = torch.from_numpy(pts - center[:, None])      # (F, N, 3)
        self._center = torch.from_numpy(center)
        self._pose = torch.from_numpy(np.asarray(pose, np.float32))  # (F, J, 9)
        self._start = np.r_[0, np.cumsum(seq_lengths)].astype(np.int64)
        self._seq_action, self._seq_subject, self._seq_name = list(actions), list(subjects), list(names)
        self._motion = None if motions is None else np.asarray(motions)   # (F,) each frame's motion (str)
        self._win_start = np.r_[0, np.cumsum(np.asarray(seq_lengths) - T + 1)]  # first window of each sequence
        if self.n_padded:
            print(f"{type(self).__name__}: {self.n_padded} of {len(clouds)} frames had fewer than N = {N} points "
                  f"(padded by resampling)", file=sys.stderr)

    @property
    def num_sequences(self):
        return len(self._seq_name)

    def __len__(self):
        return int(self._win_start[-1])

    def __getitem__(self, k):
        if not 0 <= k < len(self):
            raise IndexError(k)
        s = int(np.searchsorted(self._win_start, k, side="right") - 1)
        f = int(k - self._win_start[s] + self.T - 1)                # last frame, in its sequence
        g = int(self._start[s] + f)                                 # last frame, global
        sl = slice(g - self.T + 1, g + 1)
        return dict(points=self._points[sl], center=self._center[sl], history=self._pose[g - self.T + 1:g],
                    target=self._pose[g], sequence=s, action=self._seq_action[s], subject=self._seq_subject[s],
                    frame=f)

    def earlier_windows(self, k):
        """How many windows of window k's sequence come before it (Point2Pose.rollout_history)."""
        return int(k - self._win_start[np.searchsorted(self._win_start, k, side="right") - 1])

    def sequence(self, k):
        """Sequence k whole (for autoregressive evaluation): points (F, N, 3), center (F, 3), pose (F, J, 9),
        root (F, 3) the world position of joint 0 (so predictions can be drawn back in the scene), motion (F,)
        the motion of each frame (the sequence's action where the data has no per-frame one)."""
        sl = slice(int(self._start[k]), int(self._start[k + 1]))
        motion = np.full(sl.stop - sl.start, self._seq_action[k]) if self._motion is None else self._motion[sl]
        return dict(points=self._points[sl], center=self._center[sl], pose=self._pose[sl],
                    root=torch.from_numpy(self._joints[sl, 0].astype(np.float32)), motion=motion,
                    action=self._seq_action[k], subject=self._seq_subject[k], name=self._seq_name[k])

    def raw_cloud(self, k, f):
        """The cached world-frame cloud (n, 3) of frame f of sequence k, before FPS."""
        return self._clouds[int(self._start[k]) + f]


def cache_path(root, size, seed, views):
    """The cache file of a set; its FPS results lie beside it (the same name + _SPLIT_N..._fps.npz)."""
    return os.path.join(root, f"toymvpose3d_{size}_seed{seed}_views{views}_v{VERSION}.npz")


class ToyMVPose3D(WindowDataset):
    """A miniature MVPose3D (sec:dataset), built on first use into `root` and cached. split: "train" (subjects
    1-40, the seen families, random sensors), "val" (41-42, the seen families, sensor 0), "test" (43-46, every
    family, sensor 0), "novel_sensor" (the test subjects' first takes from sensor poses no training take used) or
    "long" (chained 10 s takes of the test subjects, sensor 0; family CHAIN, each frame's motion in sequence());
    the subjects of train, val and test are disjoint. size: "tiny" (seconds, for tests), "default", "full";
    views: sensors per take, fused (1 as in the paper's experiments; each count is its own cache file).
    FPS down to N runs at load time, so N can change without rebuilding; gpc=True filters every cloud with GPC
    (sec:supp_gpc) before FPS, cached beside the plain FPS results."""

    actions = list(SEQ_FAMILIES)

    def __init__(self, split, T=4, N=256, views=1, size="default", seed=0, root="data_cache", workers=2, gpc=False):
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if size not in SIZES:
            raise ValueError(f"size must be one of {tuple(SIZES)}, got {size!r}")
        if not (isinstance(views, int) and 1 <= views <= 4):
            raise ValueError(f"views must be an int in 1..4, got {views!r}")
        path = cache_path(root, size, seed, views)
        z = load_cache(path)                                        # None: missing or damaged
        if z is None:
            check_cache_folder(root)                                # before the build, not after it
            z = load_cache(build(size, seed, views, path, workers))
        keep = np.flatnonzero(z["seq_split"] == SPLITS.index(split))
        fstart = np.r_[0, np.cumsum(z["seq_lengths"])]
        frames = np.concatenate([np.arange(fstart[s], fstart[s + 1]) for s in keep])   # this split's frames
        ends = np.cumsum(z["cloud_sizes"].reshape(-1))
        per = np.split(z["points"].astype(np.float32) / 1000, ends[:-1])   # (frame, view) clouds
        self._joints = z["joints"][frames]
        subj, act = z["seq_subject"], z["seq_action"]
        names = [f"S{subj[s]:02d}_{SEQ_FAMILIES[act[s]]}_{z['seq_take'][s]}" for s in keep]
        self._setup([np.concatenate(per[views * f:views * f + views]) for f in frames], z["pose"][frames],
                    z["seq_lengths"][keep], [SEQ_FAMILIES[act[s]] for s in keep], [int(subj[s]) for s in keep],
                    names, PARENTS, T, N, seed, fps_cache=path[:-4] + f"_{split}_N{N}{'_gpc' * gpc}_fps.npz", gpc=gpc,
                    motions=np.array(FAMILIES)[z["frame_motion"][frames]])
        self.sensors = z["seq_sensor"][keep]                        # (S, views, 3) sensor positions per sequence


# -----------------------------------------------------------------------------
# real data converted to one .npz layout (see the README's "Use your own data")

NPZ_LAYOUT = """\
points        (P, 3) float   all frames' clouds concatenated, world frame (z up), metres
cloud_sizes   (F,) int       points of each frame: frame f is points[sum(cloud_sizes[:f]):][:cloud_sizes[f]]
joints        (F, J, 3) float  world joint positions, metres
rotations     (F, J, 3, 3) float  local joint rotations (the root's: its global orientation), det +1; optional
parents       (J,) int       parent of each joint, -1 for the root (index 0), parents[j] < j
sequence_ids  (F,) int       sequence of each frame; a sequence's frames contiguous and in temporal order
subjects      (F,) int       optional;  actions (F,) str  optional"""


KINDS = {"f": "float", "iu": "int", "US": "str"}                  # numpy dtype kinds of NPZ_LAYOUT's types


def check_rotations(path, R, tol=1e-3):
    """ValueError naming the first of R (F, J, 3, 3) that is not a rotation: R R^T = I and det R = +1 within tol."""
    R = R.astype(np.float64)
    off = np.abs(R @ R.swapaxes(-1, -2) - np.eye(3)).max((-2, -1))  # (F, J)
    det = np.linalg.det(R)                                          # (F, J)
    bad = np.argwhere((off > tol) | (np.abs(det - 1) > tol))
    if len(bad):
        f, j = bad[0]
        raise ValueError(f"{path}: 'rotations'[{f}, {j}] is not a rotation (max |R R^T - I| = {off[f, j]:.3g}, "
                         f"det {det[f, j]:.3g}), expected orthonormal with det +1 within {tol:g}; {len(bad)} such")


class NpzSequences(WindowDataset):
    """Sequences from one .npz (NPZ_LAYOUT), validated with clear errors; the same items as ToyMVPose3D.
    Without `rotations`, the 6D part of the pose is the identity's (and the angular error is meaningless).
    gpc=True filters every cloud with GPC (sec:supp_gpc) before FPS."""

    def __init__(self, path, T=4, N=256, seed=0, gpc=False):
        get = functools.partial(_npz_field, path, read_npz(path), {})
        parents, joints = get("parents", ("J",), "iu"), get("joints", ("F", "J", 3), "f")
        points, sizes = get("points", ("P", 3), "f"), get("cloud_sizes", ("F",), "iu")
        seq, R = get("sequence_ids", ("F",), "iu"), get("rotations", ("F", "J", 3, 3), "f", optional=True)
        subj, act = get("subjects", ("F",), "iu", optional=True), get("actions", ("F",), "US", optional=True)
        starts, lengths = _npz_sequences(path, parents, joints, points, sizes, seq, T)
        check_extent(path, points, sizes)
        if R is not None:
            check_rotations(path, R)
        else:
            print(f"NpzSequences: {path} has no 'rotations'; using identity rotations", file=sys.stderr)
            R = np.broadcast_to(np.eye(3), (len(joints), len(parents), 3, 3))
        self._joints = joints.astype(np.float32)
        self.actions = sorted({str(a) for a in act}) if act is not None else []
        self._setup(np.split(points.astype(np.float32), np.cumsum(sizes)[:-1]), pose_vector(joints, R), lengths,
                    [str(act[s]) if act is not None else "" for s in starts],
                    [int(subj[s]) if subj is not None else -1 for s in starts],
                    [f"seq{int(seq[s])}" for s in starts], parents, T, N, seed, gpc=gpc,
                    motions=None if act is None else act.astype(str))


def _npz_field(path, z, sizes_of, key, shape, kinds, optional=False):
    """z[key] of the file `path` checked against its row of NPZ_LAYOUT: the dtype kind, the shape (a letter takes
    its size from the first key that has it; sizes_of maps a letter to (size, that key) across the calls), finite
    floats. None if optional and absent."""
    want = f"({', '.join(map(str, shape))}{',' if len(shape) == 1 else ''}) {KINDS[kinds]}"
    if key not in z:
        if optional:
            return None
        raise ValueError(f"{path}: missing key {key!r}, expected {key} {want} (data.NPZ_LAYOUT)")
    x = z[key]
    if x.dtype.kind not in kinds:
        raise ValueError(f"{path}: {key!r} has dtype {x.dtype}, expected {want}")
    expected = [sizes_of.get(d, (n,))[0] if isinstance(d, str) else d for n, d in zip(x.shape, shape)]
    if x.ndim != len(shape) or list(x.shape) != expected:
        bound = [f"{d} = {sizes_of[d][0]} from {sizes_of[d][1]!r}" for d in shape if d in sizes_of]
        raise ValueError(f"{path}: {key!r} has shape {x.shape}, expected {want}"
                         + (f" with {', '.join(bound)}" if bound else ""))
    for n, d in zip(x.shape, shape):
        if isinstance(d, str):
            sizes_of.setdefault(d, (n, key))
    if x.dtype.kind == "f" and not np.isfinite(x).all():
        raise ValueError(f"{path}: {key!r} contains NaN or inf")
    return x


def _npz_sequences(path, parents, joints, points, sizes, seq, T):
    """The checks NpzSequences makes across its arrays (frames and joints present, cloud sizes, the skeleton's
    order, contiguous sequences of T frames or more); -> (each sequence's first frame, their lengths)."""
    Jn, F = len(parents), len(joints)
    if Jn == 0 or F == 0:
        raise ValueError(f"{path}: no {'joints' if Jn == 0 else 'frames'} ('joints' has shape {joints.shape}), "
                         f"expected at least one sequence of T = {T} frames")
    if sizes.sum() != len(points) or (sizes < 1).any():
        raise ValueError(f"{path}: 'cloud_sizes' must be >= 1 and sum to len(points) = {len(points)}, "
                         f"got sum {sizes.sum()}, min {sizes.min()}")
    if parents[0] != -1 or any(not 0 <= parents[j] < j for j in range(1, Jn)):
        raise ValueError(f"{path}: 'parents' must be -1 for joint 0 and parents[j] < j, got {parents.tolist()}")
    starts = np.r_[0, np.flatnonzero(np.diff(seq)) + 1]
    if len(np.unique(seq[starts])) != len(starts):
        raise ValueError(f"{path}: 'sequence_ids' must keep each sequence's frames contiguous")
    lengths = np.diff(np.r_[starts, F])
    if lengths.min() < T:
        raise ValueError(f"{path}: sequence {int(seq[starts[lengths.argmin()]])} has {lengths.min()} frames, "
                         f"fewer than T = {T}")
    return starts, lengths


def flat_frames(points, sizes, tol=1e-6):
    """The frames whose cloud has no extent (all its points within tol metres of one another along every axis: one
    point, or copies of one), given points (P, 3) and cloud_sizes (F,) >= 1: nothing a model can read a body from."""
    starts = np.r_[0, np.cumsum(sizes)[:-1]]
    extent = np.maximum.reduceat(points, starts).astype(np.float64) - np.minimum.reduceat(points, starts)
    return np.flatnonzero(extent.max(1) <= tol)


def frame_list(frames, most=5):
    """Frame indices in words: "frame 3", "frames 0, 1, 2 (3 of them)", "frames 0, 1, 2, 3, 4, ... (12 of them)"."""
    if len(frames) == 1:
        return f"frame {frames[0]}"
    more = ", ..." if len(frames) > most else ""
    return f"frames {', '.join(map(str, frames[:most]))}{more} ({len(frames)} of them)"


def check_extent(path, points, sizes):
    """ValueError naming the frames of the file `path` whose cloud has no extent (e.g. clouds all zero)."""
    flat = flat_frames(points, sizes)
    if len(flat):
        raise ValueError(f"{path}: the cloud{'s' * (len(flat) > 1)} of {frame_list(flat.tolist())} "
                         f"{'have' if len(flat) > 1 else 'has'} no extent (all its points equal), expected points on "
                         f"a body; fix or leave out these frames")


@functools.lru_cache(maxsize=8)  # read-only; sample.py --tables and the tests load each set once per process
def make_dataset(spec, split, T, N, size="default", views=1, root="data_cache", gpc=False):
    """--dataset toy -> ToyMVPose3D(split): "train", "val" (chooses best.pt), "test", "novel_sensor" or "long".
    npz:TRAIN.npz,VAL.npz -> NpzSequences: training reads the first file and validates on the second;
    evaluation (split "test") reads the last file named, so sample.py takes npz:TEST.npz. gpc: sec:supp_gpc
    on every cloud before FPS."""
    if spec == "toy":
        return ToyMVPose3D(split, T=T, N=N, views=views, size=size, root=root, gpc=gpc)
    if spec.startswith("npz:"):
        paths = spec[4:].split(",")
        if split in ("train", "val") and len(paths) != 2:
            raise SystemExit(f"error: training on npz data needs --dataset npz:TRAIN.npz,VAL.npz, got {spec!r}")
        if split in ("novel_sensor", "long"):
            raise SystemExit(f"error: the {split} split exists only for the toy data")
        return NpzSequences({"train": paths[0], "val": paths[-1]}.get(split, paths[-1]), T=T, N=N, gpc=gpc)
    raise SystemExit(f"error: --dataset must be toy or npz:TRAIN.npz,VAL.npz, got {spec!r}")


# -----------------------------------------------------------------------------
# motion capture in, clouds out: SMPL pose parameters in the AMASS layout, rendered by the toy's bodies and
# sensors into the npz layout above. Conventions: AMASS's world is z up, as ours; SMPL's body frame is y up and
# faces +z, ours z up and faces -y (left along +x in both), so x_ours = C x_smpl with C = Rx(+90 deg), and a
# rotation becomes C R C^T (the root's global orientation R C^T). The skeleton is ours (make_subject: no SMPL
# model file), so `trans` is taken as the pelvis position; each clip is moved so that its mean position is the
# studio's centre and its lowest body point over the clip touches the floor. Hands: a 72-column file (SMPL) gives
# all 24 joints; a longer one (SMPL-H 156, SMPL-X 165) gives the 22 body joints, and the two hand joints keep
# their rest rotation (finger parameters are ignored); any other width is refused (read_amass_arrays).

C_SMPL = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])


def _quat_from_axis_angle(v):
    """(..., 3) axis-angle -> (..., 4) unit quaternions (w, x, y, z)."""
    th = np.linalg.norm(v, axis=-1, keepdims=True)
    axis = np.where(th > 1e-12, v / np.maximum(th, 1e-12), [1.0, 0, 0])
    return np.concatenate([np.cos(th / 2), np.sin(th / 2) * axis], -1)


def _quat_to_matrix(q):
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                     2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                     2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1).reshape(q.shape[:-1] + (3, 3))


AMASS_WIDTHS = {72: "SMPL", 156: "SMPL-H", 165: "SMPL-X"}          # columns of `poses`: 3 per joint
AMASS_LAYOUT = {"poses": "(F, 72) SMPL, (F, 156) SMPL-H or (F, 165) SMPL-X axis-angles",
                "trans": "(F, 3) pelvis positions in metres", "mocap_framerate": "one number in [1, 1000] fps"}
RATE_ALIAS = "mocap_frame_rate"                                     # the rate's name in AMASS's SMPL-X files


def read_amass_arrays(path):
    """poses (F, W), trans (F, 3) and the framerate of an AMASS-layout file, checked before anything renders:
    ValueError with one line that names the file, the key and what was expected."""
    z = read_npz(path, keys=(*AMASS_LAYOUT, RATE_ALIAS))
    if RATE_ALIAS in z:
        z.setdefault("mocap_framerate", z.pop(RATE_ALIAS))
    for key, want in AMASS_LAYOUT.items():
        if key not in z:
            raise ValueError(f"{path}: missing key {key!r}, expected {key} {want} (AMASS layout)")
        if z[key].dtype.kind not in "fiu":
            raise ValueError(f"{path}: {key!r} has dtype {z[key].dtype}, expected {want}")
    poses, trans, rate = z["poses"].astype(np.float64), z["trans"].astype(np.float64), z["mocap_framerate"]
    if poses.ndim != 2 or poses.shape[1] not in AMASS_WIDTHS:
        raise ValueError(f"{path}: 'poses' has shape {poses.shape}, expected {AMASS_LAYOUT['poses']}")
    if trans.shape != (len(poses), 3):
        raise ValueError(f"{path}: 'trans' has shape {trans.shape}, expected (F, 3) with F = {len(poses)} from 'poses'")
    if rate.size != 1 or not 1 <= float(rate.flat[0]) <= 1000:     # NaN fails the comparison too
        got = f"has shape {rate.shape}" if rate.size != 1 else f"is {float(rate.flat[0]):g}"
        raise ValueError(f"{path}: 'mocap_framerate' {got}, expected {AMASS_LAYOUT['mocap_framerate']}")
    rate = float(rate.flat[0])
    if (len(poses) - 1) / rate < 1 / FPS_HZ - 1e-9:
        raise ValueError(f"{path}: 'poses' has {len(poses)} frame{'s' * (len(poses) != 1)} at {rate:g} fps, expected a "
                         f"clip of at least two frames at {FPS_HZ} fps ({1 / FPS_HZ:.3f} s)")
    for key, x in (("poses", poses), ("trans", trans)):
        bad = np.flatnonzero(~np.isfinite(x).all(1))
        if len(bad):
            raise ValueError(f"{path}: {key!r} has NaN or inf at {frame_list(bad.tolist())}, expected finite "
                             f"{AMASS_LAYOUT[key]}")
    if np.abs(trans).max() > 100:
        raise ValueError(f"{path}: 'trans' reaches {np.abs(trans).max():g}, expected {AMASS_LAYOUT['trans']} "
                         f"(millimetres?)")
    return poses, trans, rate


def read_amass(path, fps=FPS_HZ):
    """An AMASS-layout file -> (local_R (F, J, 3, 3) in our frame, root (F, 3)) at `fps`, resampled by
    normalised quaternion interpolation between the two nearest captured frames (and linear for `trans`)."""
    poses, trans, rate = read_amass_arrays(path)
    aa = np.zeros((len(poses), J, 3))
    n = J if poses.shape[1] == 72 else 22                           # SMPL-H / SMPL-X: body joints only
    aa[:, :n] = poses[:, :3 * n].reshape(-1, n, 3)
    q = _quat_from_axis_angle(aa)                                   # (F, J, 4)
    t = np.arange(int(np.floor((len(poses) - 1) / rate * fps + 1e-9)) + 1) * rate / fps   # output times, in frames
    i = np.minimum(np.floor(t).astype(int), len(poses) - 2)
    w = (t - i)[:, None, None]
    q0, q1 = q[i], q[i + 1]
    q1 = np.where((q0 * q1).sum(-1, keepdims=True) < 0, -q1, q1)    # the shorter way round
    Q = _quat_to_matrix((1 - w) * q0 + w * q1)                      # (F, J, 3, 3) SMPL's
    R = C_SMPL @ Q @ C_SMPL.T
    R[:, 0] = Q[:, 0] @ C_SMPL.T                                    # the root's maps our body frame to the world
    root = (1 - w[:, 0]) * trans[i] + w[:, 0] * trans[i + 1]
    return R, root


def _render_clip(path, local_R, root, rng, views, fixed_sensor, progress):
    """One file of render_amass: a training body drawn by rng, the clip moved to the studio's centre and onto the
    floor, seen by its sensors. -> (a cloud (n, 3) per frame, joints (F, J, 3), the subject's id). ValueError
    for a clip with frames that no sensor sees (their clouds would be empty)."""
    root[:, :2] -= root[:, :2].mean(0)
    subject = make_subject(int(rng.choice(TRAIN_SUBJECTS)))
    P, G = forward_kinematics(local_R, root, subject["offsets"], return_global=True)
    lo, _ = _standing(subject["offsets"], subject["radii"], subject["scale"], local_R)
    shift = -(root[:, 2] + lo).min()                                # the clip's lowest point touches the floor
    root[:, 2] += shift
    P[..., 2] += shift
    ends = capsule_ends(P, G, subject["scale"])
    body = body_points(ends, subject["radii"])
    sensors = take_sensors(rng, body, views, "fixed" if fixed_sensor else "train")
    if not all(in_view(s, body) for s, _ in sensors):
        progress.write(f"warning: {path}: the body leaves a sensor's view in part of the clip")
    clouds = [np.concatenate(per) for per in render_take(ends, subject["radii"], sensors, rng)]
    unseen = [f for f, c in enumerate(clouds) if len(c) == 0 or len(flat_frames(c, [len(c)]))]
    if unseen:
        raise ValueError(f"{path}: no sensor sees the body in {frame_list(unseen)} of the clip at {FPS_HZ} fps; "
                         f"trim the clip" + (" or leave out --fixed-sensor" if fixed_sensor else ""))
    return clouds, P, subject["sid"]


def render_amass(paths, out, views=1, seed=0, fixed_sensor=False):
    """--render-amass: each file one sequence, performed by a training body (drawn per file) and seen by `views`
    random training sensors (or the fixed sensors 0..views-1), written in NPZ_LAYOUT to `out`. Every file is read
    and checked before the first renders; nothing is written unless all render."""
    clips = [read_amass(path) for path in paths]
    rng = np.random.default_rng(seed)
    cols = {k: [] for k in ("points", "sizes", "joints", "rotations", "seq", "subjects", "actions")}
    t0, done, progress = time.time(), 0, Progress(len(paths), "rendering", unit="files")
    for k, (path, (local_R, root)) in enumerate(zip(paths, clips)):
        clouds, P, sid = _render_clip(path, local_R, root, rng, views, fixed_sensor, progress)
        cols["points"] += clouds
        cols["sizes"] += [len(c) for c in clouds]
        F = len(P)
        cols["joints"].append(P), cols["rotations"].append(local_R), cols["seq"].append(np.full(F, k))
        cols["subjects"].append(np.full(F, sid))
        cols["actions"].append(np.full(F, os.path.splitext(os.path.basename(path))[0]))
        done += F
        progress.update(info=f"{done} frames, {done / (time.time() - t0):.0f} frames/s")
    progress.close(f"{done} frames, {done / (time.time() - t0):.0f} frames/s")
    with reported_write(out):
        savez_atomic(out, points=np.concatenate(cols["points"]).astype(np.float32), cloud_sizes=np.array(cols["sizes"]),
                     joints=np.concatenate(cols["joints"]).astype(np.float32),
                     rotations=np.concatenate(cols["rotations"]).astype(np.float32), parents=np.array(PARENTS),
                     sequence_ids=np.concatenate(cols["seq"]), subjects=np.concatenate(cols["subjects"]),
                     actions=np.concatenate(cols["actions"]))
    print(f"wrote {out}: {len(paths)} sequences, {done} frames at {FPS_HZ} fps", file=sys.stderr)
    return out


# -----------------------------------------------------------------------------
# plots

def savefig_atomic(fig, path, dpi):
    """fig.savefig through atomic_output, in the format of path's extension (PNG without one); a failed write is
    one WriteError line."""
    with reported_write(path), atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=os.path.splitext(path)[1][1:].lower() or "png")


def plot_skeleton(ax, joints, parents, color, label=None):
    """Draw a skeleton (J, 3) on a 3D axis: a line per bone, a dot per joint."""
    joints = np.asarray(joints)
    for j, p in enumerate(parents):
        if p >= 0:
            ax.plot(*joints[[p, j]].T, color=color, lw=1.5)
    ax.scatter(*joints.T, color=color, s=6, label=label)


def _draw_frame(ax, points, pred, gt, parents, title=""):
    """The cloud (blue), the ground truth (green) and the prediction (red), on equal axes."""
    points = np.asarray(points)
    ax.scatter(*points.T, s=4, c="tab:blue", alpha=float(np.clip(400 / max(len(points), 1), 0.3, 0.8)), linewidths=0)
    if gt is not None:
        plot_skeleton(ax, gt, parents, "tab:green", "ground truth")
    if pred is not None:
        plot_skeleton(ax, pred, parents, "tab:red", "prediction")
    pts = np.concatenate([np.asarray(x) for x in (points, pred, gt) if x is not None])
    c, r = (pts.max(0) + pts.min(0)) / 2, (pts.max(0) - pts.min(0)).max() / 2 + 0.05
    ax.set_xlim(c[0] - r, c[0] + r), ax.set_ylim(c[1] - r, c[1] + r), ax.set_zlim(c[2] - r, c[2] + r)
    ax.set_box_aspect((1, 1, 1))
    ax.set_title("\n".join(textwrap.wrap(title, 36)), fontsize=8)   # a long npz action name would run into the next
    ax.tick_params(labelsize=5)


def save_prediction_png(path, frames, parents):
    """A grid of 3D subplots, one per frame dict (points (n, 3), pred (J, 3), gt (J, 3), title): prediction (red)
    against ground truth (green) over the cloud (blue), equal axes."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cols = min(4, len(frames))
    rows = (len(frames) + cols - 1) // cols
    fig = plt.figure(figsize=(3.2 * cols, 3.2 * rows))
    for i, fr in enumerate(frames):
        ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
        _draw_frame(ax, fr["points"], fr.get("pred"), fr.get("gt"), parents, fr.get("title", ""))
    fig.axes[0].legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=110)
    plt.close(fig)


def save_sequence_gif(path, points_seq, pred_seq, gt_seq, parents, fps=10):
    """A GIF (Pillow) of a sequence: per frame the cloud, the prediction and (if given) the ground truth."""
    save_side_by_side_gif(path, points_seq, {"": pred_seq}, gt_seq, parents, fps)


def save_side_by_side_gif(path, points_seq, preds, gt_seq, parents, fps=10):
    """A GIF of one sequence with a panel per model: preds maps a name to its (F, J, 3) predictions, drawn over
    the same cloud and (if given) the same ground truth, so the models are compared frame by frame."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter
    fig = plt.figure(figsize=(4 * len(preds), 4))
    axes = [fig.add_subplot(1, len(preds), k + 1, projection="3d") for k in range(len(preds))]

    def draw(f):
        for ax, (name, pred) in zip(axes, preds.items()):
            ax.clear()
            _draw_frame(ax, points_seq[f], pred[f], None if gt_seq is None else gt_seq[f], parents,
                        f"{name}, frame {f}" if name else f"frame {f}")

    with reported_write(path), atomic_output(path) as tmp:         # Pillow goes by the extension, which tmp keeps
        FuncAnimation(fig, draw, frames=len(points_seq)).save(tmp, writer=PillowWriter(fps=fps))
    plt.close(fig)


def save_drift_png(path, curves, title):
    """Rollout error against frame index: curves maps a name to (t (F,), mean (F,), q25 (F,), q75 (F,)) in mm;
    each is a line with its interquartile band over the test sequences."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, (t, mean, lo, hi) in curves.items():
        line, = ax.plot(t, mean, label=name, lw=1.5)
        ax.fill_between(t, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_xlabel("frame index")
    ax.set_ylabel("MPJPE (mm)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=110)
    plt.close(fig)


def save_table_bars(path, title, panels):
    """One bar chart of a table: panels maps a protocol's title to rows (label, mean, lo, hi, ours); a bar per
    row with its seed range as the error bar, the Ours row in another colour."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    n = max(len(rows) for rows in panels.values())
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 0.45 * n + 1.5), squeeze=False)
    for ax, (sub, rows) in zip(axes[0], panels.items()):
        y = np.arange(len(rows))[::-1]  # the first row on top, as in the printed table
        mean = np.array([r[1] for r in rows])
        err = np.array([[r[1] - r[2] for r in rows], [r[3] - r[1] for r in rows]])
        ax.barh(y, mean, xerr=err, capsize=3, color=["tab:orange" if r[4] else "tab:blue" for r in rows])
        ax.set_yticks(y, [r[0] for r in rows], fontsize=8)
        ax.set_xlabel("MPJPE (mm), mean and range over seeds")
        ax.set_title(sub, fontsize=9)
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=110)
    plt.close(fig)


def show(path, subject=43, actions=("walking_in_place", "kick", "sit_to_stand", "free_motion"), frame=12):
    """--show: for a few families, sensor 0's depth map and segmented cloud with the skeleton (the test view),
    and the cloud of a random training sensor (its own pose, noise and resolution), so a newcomer sees the data."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    sub, s0, n = make_subject(subject), make_sensors(SIZES["default"]["scale"])[0], len(actions)
    fig = plt.figure(figsize=(12, 3.3 * n))
    for r, action in enumerate(actions):
        _, _, P, G = make_motion(action, sub, r, 16, radius=1.0)
        ends, rng = capsule_ends(P, G, sub["scale"]), np.random.default_rng(r)
        depth = render_depth(s0, ends[frame], sub["radii"], rng)[0]
        cloud = segment_human(depth, s0["ref_depth"], s0["K"], s0["T_ext"])
        s, noise = draw_sensor(rng, body_points(ends, sub["radii"]))
        other = segment_human(render_depth(s, ends[frame], sub["radii"], rng, **noise)[0], s["ref_depth"], s["K"],
                              s["T_ext"])
        ax = fig.add_subplot(n, 3, 3 * r + 1)
        im = ax.imshow(depth, cmap="viridis", vmin=1.0, vmax=5.5)
        ax.set_title(f"{action}: sensor 0 depth (m)", fontsize=9)
        ax.axis("off")
        fig.colorbar(im, ax=ax, fraction=0.035)
        ax = fig.add_subplot(n, 3, 3 * r + 2, projection="3d")
        _draw_frame(ax, cloud, None, P[frame], PARENTS, f"sensor 0: {len(cloud)} points + skeleton")
        ax.view_init(elev=25, azim=45)                              # roughly from sensor 0's side
        C = s["T_ext"][:3, 3]
        _draw_frame(fig.add_subplot(n, 3, 3 * r + 3, projection="3d"), other, None, P[frame], PARENTS,
                    f"a training sensor at ({C[0]:.1f}, {C[1]:.1f}, {C[2]:.1f}) m, {s['W']}x{s['H']}: "
                    f"{len(other)} points")
    fig.suptitle(f"ToyMVPose3D, test subject {subject} ({sub['height'] * 100:.0f} cm): sensor 0's depth map (left), "
                 "its segmented cloud\n(alg:subject_extraction_concise_hs) with the skeleton (middle), the cloud of "
                 "a random training sensor (right)", fontsize=10)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=90)
    plt.close(fig)
    print(f"saved {path}")


def build_parser():
    ap = ArgumentParser(description="ToyMVPose3D: build the cache, look at the data, or render motion "
                        "capture (AMASS layout) into clouds.")
    ap.add_argument("--build", action="store_true", help="build the cache for --size and --views")
    ap.add_argument("--size", default="default", choices=sorted(SIZES), help="tiny (seconds), default, full")
    ap.add_argument("--full", action="store_true", help="same as --size full (MVPose3D's scale; hours)")
    ap.add_argument("--views", type=int, default=1, choices=(1, 2, 3, 4), help="sensors per take, fused (default: 1)")
    ap.add_argument("--root", default="data_cache", help="cache folder")
    ap.add_argument("--seed", type=NONNEGATIVE, default=0,
                    help="seed of the whole set, or of --render-amass's bodies and sensors")
    ap.add_argument("--show", metavar="PATH", help="save a PNG of depth maps, segmented clouds and skeletons")
    ap.add_argument("--render-amass", nargs="+", metavar="IN.npz", help="SMPL pose files (AMASS layout: poses, trans, "
                    "mocap_framerate or mocap_frame_rate), one sequence each, rendered by the toy's bodies and sensors")
    ap.add_argument("--out", metavar="OUT.npz", help="--render-amass: the output, in the layout of NpzSequences")
    ap.add_argument("--fixed-sensor", action="store_true", help="--render-amass: the fixed sensors, not random ones")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out or --show file (without it, "
                    "an existing one is kept and the command refused)")
    ap.add_argument("--gpc-check", type=POSITIVE, metavar="FRAMES", help="measure GPC (sec:supp_gpc) on "
                    "FRAMES noisy frames: the chamfer distance to the body surface before and after")
    return ap


def check_args(ap, args):
    """Flags that do not apply, and outputs that cannot or must not be written (an existing file without
    --overwrite, an input, one named twice): one line, exit code 2, before any work."""
    if args.render_amass and not args.out:
        ap.error("--render-amass needs --out OUT.npz")
    for flag, on in (("--out", args.out), ("--fixed-sensor", args.fixed_sensor)):
        if on and not args.render_amass:
            ap.error(f"{flag} applies to --render-amass IN.npz ...; give it or leave {flag} out")
    inputs = [("--render-amass", path) for path in args.render_amass or ()]
    outputs = [(flag, path) for flag, path in (("--out", args.out), ("--show", args.show)) if path]
    problem = same_outputs(outputs) or next(filter(None, (output_problem(path, flag, inputs, args.overwrite)
                                                          for flag, path in outputs)), None)
    if problem:
        ap.error(problem)


def main(argv=None):
    """The command line; a bad input file is one line and exit code 2, a failed write exit code 1, Ctrl-C a line
    of what was saved and exit code 130."""
    ap = build_parser()
    args = ap.parse_args(argv)
    check_args(ap, args)
    if not (args.build or args.show or args.render_amass or args.gpc_check):
        ap.print_help()
    start = len(WRITTEN)
    try:
        if args.gpc_check:
            gpc_check(args.gpc_check, seed=args.seed)
        if args.render_amass:
            render_amass(args.render_amass, args.out, args.views, args.seed, args.fixed_sensor)
        if args.show:
            show(args.show)
        if args.build:
            build_all(args)
    except KeyboardInterrupt:
        interrupted(cache_summary(args.root, "full" if args.full else args.size, args.seed, args.views)
                    if args.build else written_since(start))
    except ValueError as e:                                         # one line each (read_npz, read_amass, caches)
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1 if isinstance(e, WriteError) else 2)


def build_all(args):
    """--build: every split of the set, so that train.py and sample.py find its cache and FPS results."""
    t0 = time.time()
    jobs = [(split, "full" if args.full else args.size, args.views, args.seed, args.root) for split in SPLITS]
    print(_load_split(jobs[1:2]), file=sys.stderr)                 # val, the smallest, builds the cache
    with worker_pool(2) as pool:                                    # the others' FPS on both cores
        for line in pool.imap(_load_split, [jobs[:1], jobs[2:]]):
            print(line, file=sys.stderr)
    print(f"done in {fmt_time(time.time() - t0)}", file=sys.stderr)


def cache_summary(root, size, seed, views):
    """What the cache folder holds of a set, in words (what a Ctrl-C in --build leaves: whole files only)."""
    prefix = os.path.basename(cache_path(root, size, seed, views))[:-4]
    held = os.listdir(root) if os.path.isdir(root) else []
    names = sorted(n for n in held if n.startswith(prefix) and ".tmp" not in n)
    return f"{root} holds {', '.join(names)} (complete files; --build makes the rest)" if names else "nothing written"


def _load_split(jobs):
    """`--build`: load (and so cache) the splits of jobs, a list of (split, size, views, seed, root); -> their
    summary lines."""
    lines = []
    for split, size, views, seed, root in jobs:
        ds = ToyMVPose3D(split, size=size, views=views, seed=seed, root=root)
        lines.append(f"{split}: {ds.num_sequences} sequences, {len(ds)} windows (T = 4), {ds.n_padded} frames "
                     f"padded to N = 256")
    return "\n".join(lines)


# -----------------------------------------------------------------------------
# Command-line helpers (not in the paper): shared by data.py, train.py and sample.py

class ArgumentParser(argparse.ArgumentParser):
    """argparse whose errors are one line, 'error: ...' and exit code 2 (--help shows the usage)."""

    def error(self, message):
        self.exit(2, f"error: {message}\n")


def number(lo=None, hi=None, integer=True, open_lo=False):
    """argparse type= that parses an int (or a float with integer=False) and refuses non-finite values and values
    outside [lo, hi], or (lo, hi] with open_lo (None: no bound), so a bad value is one error line before any data
    loads or any file is written."""
    kind = "an integer" if integer else "a finite number"
    if lo is None:
        bounds = "" if hi is None else f" <= {hi:g}"
    elif hi is None:
        bounds = f" {'>' if open_lo else '>='} {lo:g}"
    else:
        bounds = f" in {'(' if open_lo else '['}{lo:g}, {hi:g}]"

    def parse(s):
        try:
            x = int(s) if integer else float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if integer else 'a number'}, got {s!r}") from None
        above = lo is None or x > lo or (x == lo and not open_lo)
        if not (math.isfinite(x) and above and (hi is None or x <= hi)):
            raise argparse.ArgumentTypeError(f"must be {kind}{bounds}, got {s}")
        return x
    parse.__name__ = "int" if integer else "float"                 # argparse's "invalid int value" reads well
    return parse


POSITIVE, NONNEGATIVE = number(1), number(0)


def dataset_spec(s):
    """argparse type= of --dataset: toy, or npz: and one or two .npz files (train.py takes TRAIN,VAL)."""
    paths = s[4:].split(",") if s.startswith("npz:") else []
    if s != "toy" and not (1 <= len(paths) <= 2 and all(paths)):
        raise argparse.ArgumentTypeError(f"must be toy or npz:FILE.npz[,FILE.npz], got {s!r}")
    return s


def boolean(s):
    """argparse type= of a BOOL flag: true / false (also 1 / 0, yes / no, on / off)."""
    if s.lower() in ("1", "true", "yes", "on"):
        return True
    if s.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {s!r}")


def fmt_time(s):
    """Seconds as 4m05s, or 1h02m past an hour (progress lines and ETAs)."""
    s = int(max(s, 0))
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Progress:
    """The progress of a long loop: desc, count/total, rate (unit/s), ETA and the caller's info. On a terminal one
    line redrawn in place (a carriage return, at most ten times a second); in a file or a pipe a full line at most
    every `every` seconds, so that logs hold short lines only. close prints the final line: count, total time,
    rate. write prints a line of its own (a warning) without breaking the progress line."""

    def __init__(self, total, desc, unit="frames", stream=None, every=10.0):
        self.total, self.desc, self.unit, self.n, self.t0 = total, desc, unit, 0, time.time()
        self.stream = sys.stderr if stream is None else stream
        self.tty = self.stream.isatty()
        self.every, self.last, self.width = 0.1 if self.tty else every, self.t0, 0

    def _rate(self):
        """(seconds since the start, the rate, the rate as text)."""
        dt = time.time() - self.t0
        r = self.n / dt if dt > 0 else 0.0
        return dt, r, f"{r:.{1 if r < 100 else 0}f} {self.unit}/s"

    def _show(self, middle, info, final=False):
        text = f"{self.desc}: {self.n}/{self.total} {self.unit}{middle}" + (f", {info}" if info else "")
        if self.tty:                                                # over the last line, blanking what it had more
            self.stream.write("\r" + text.ljust(self.width) + ("\n" if final else ""))
            self.width = 0 if final else len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def update(self, n=1, info=""):
        self.n += n
        if time.time() - self.last >= self.every:
            self.last = time.time()
            _, r, rate = self._rate()
            self._show(f", {rate}, ETA {fmt_time((self.total - self.n) / r) if r > 0 else '?'}", info)

    def write(self, line):
        if self.width:                                              # a line drawn in place: blank it first
            self.stream.write("\r" + " " * self.width + "\r")
            self.width, self.last = 0, -math.inf                    # the next update draws it again
        self.stream.write(line + "\n")
        self.stream.flush()

    def close(self, info=""):
        dt, _, rate = self._rate()
        self._show(f" in {fmt_time(dt)}, {rate}", info, final=True)


WRITTEN = []  # the paths atomic_output has written in this process, in order (what a Ctrl-C reports as saved)


@contextlib.contextmanager
def atomic_output(path):
    """A temporary path beside `path`, moved onto it (os.replace) when the block succeeds and removed when it fails
    (KeyboardInterrupt too): a crash never leaves a torn file at path. The name holds the process id, so two runs
    writing one path do not share it, and keeps path's extension, for writers that go by it (Pillow, matplotlib)."""
    base, ext = os.path.splitext(str(path))
    tmp = f"{base}.{os.getpid()}.tmp{ext}"
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise
    WRITTEN.append(str(path))


def output_problem(path, flag, inputs=(), overwrite=False):
    """Why `path` cannot be the output of `flag`, or None: a folder, one of the inputs (flag, path) pairs (compared
    by realpath), an existing file without --overwrite, a folder that is missing or not writable. Checked before
    any long work, so that a bad output is one line and nothing is lost."""
    if os.path.isdir(path):
        return f"{flag} {path} is a directory, expected a file name"
    for in_flag, in_path in inputs:
        if os.path.realpath(in_path) == os.path.realpath(path):
            return f"{flag} {path} is also an input ({in_flag} {in_path}); choose another name"
    if os.path.exists(path) and not overwrite:
        return f"{flag} {path} exists; give --overwrite to replace it"
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        return f"{flag} {path}: the folder {folder} does not exist"
    try:
        probe_dir(folder)
    except OSError as e:
        return f"{flag} {path}: cannot write in {folder} ({e.strerror or e})"
    return None


def same_outputs(outputs):
    """The first two (flag, path) pairs of outputs that name one file ("--plot and --gif name one file x"), or None."""
    seen = {}
    for flag, path in outputs:
        real = os.path.realpath(path)
        if real in seen:
            return f"{seen[real]} and {flag} name one file, {path}; give each its own"
        seen[real] = flag
    return None


def interrupted(saved):
    """Ctrl-C in a CLI: one line, "interrupted: " + what was saved (every output is atomic: nothing is half written),
    and exit code 130, as a shell gives a process stopped by SIGINT."""
    sys.stderr.write(("\n" if sys.stderr.isatty() else "") + f"interrupted: {saved}\n")
    raise SystemExit(130)


def written_since(start, none="nothing written"):
    """What atomic_output wrote since len(WRITTEN) was `start`, in words, for `interrupted`."""
    paths = list(dict.fromkeys(WRITTEN[start:]))
    return f"wrote {', '.join(paths)}; nothing else written" if paths else none


def resolve_device(name):
    """--device: auto is cuda where torch sees a GPU, else cpu; one error line for cuda without a GPU."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda but torch.cuda.is_available() is False")
    return name


def probe_dir(d):
    """Create directory d if needed, write and remove a probe file; raises OSError where d is not writable."""
    os.makedirs(d, exist_ok=True)
    probe = os.path.join(d, f".probe.{os.getpid()}")
    with open(probe, "w") as f:
        f.write("probe\n")
    os.remove(probe)


def bench_clock(device):
    """The clock of the benches: on CUDA the wall clock; on the CPU the process's CPU time, which on a shared
    machine leaves out the other programs' turns (with --threads 1 it is the wall time of an idle machine)."""
    return time.perf_counter if torch.device(device).type == "cuda" else time.process_time


def time_call(fn, device="cpu", min_time=0.5, min_runs=3, warmup=1):
    """Seconds of each call of fn() on `bench_clock(device)`, a list: `warmup` untimed calls, then at least
    min_runs calls and min_time seconds in all, each synced on CUDA. Report the median (`median`)."""
    clock, cuda = bench_clock(device), torch.device(device).type == "cuda"
    for _ in range(warmup):
        fn()
    times, end = [], clock() + min_time
    while len(times) < min_runs or clock() < end:
        if cuda:
            torch.cuda.synchronize(device)
        t0 = clock()
        fn()
        if cuda:
            torch.cuda.synchronize(device)
        times.append(clock() - t0)
    return times


def median(xs):
    """The median of a list of numbers (the upper one of the middle two for an even count)."""
    return sorted(xs)[len(xs) // 2]


if __name__ == "__main__":
    main()
