"""``keyservo arm add NAME --mjcf FILE``: a rig file for an arm nobody here has seen, no hand-placed numbers.

What it does, in order (each step's rule is in its module):

1. the chain's joints and ranges from the model, grippers held still (:mod:`keyservo.arm.chain`);
2. the viewing direction from the joint axes; the active joints: the joints of that axis group with
   ``--planar`` (the paper's 2D case: parallel axes, so the arm moves in the image plane), else every chain
   joint (3D), or ``--active``; the reported joints off that group are ``out_of_plane`` (datagen's Phase II);
3. the home pose and a first goal box, free of contacts (:mod:`keyservo.arm.goalbox`);
4. the camera, framed over that box (:mod:`keyservo.arm.camera`);
5. keypoint candidates on the link surfaces facing the camera, their visibility over the box, and K of them
   (:mod:`keyservo.arm.keypoints`); in 3D, while the chosen keypoints' image Jacobian has a median condition
   number over ``KAPPA_MAX``, one joint is held at home (reported, not active) and the keypoints are chosen
   again: the last joint that no keypoint sees, else the out-of-plane joint (an in-plane one when none is
   left) whose removal lowers the condition number most;
6. the goal box again, now with every keypoint visible, then the camera framed over it, and the visibility
   fractions measured with that camera (a keypoint under ``VIS_MIN`` is replaced);
7. the plates (:mod:`keyservo.arm.plates`), the rig file (:func:`common.profiles.dump_rig`), read back with
   :func:`common.profiles.get_profile` and checked in the scene the services build from it
   (:func:`check_rig`), and a picture of the home pose with the keypoints' names.

The rig folder is ``--out DIR``, by default ``$XDG_DATA_HOME/keyservo/rigs/NAME`` (``~/.local/share`` when
unset). It holds ``NAME.toml``, which names the MJCF by its path relative to the folder, and ``NAME_home.png``.
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from common.profiles import _NAME, PKG, ArmSpec, CameraSpec, MarkerSpec, Profile, dump_rig, get_profile
from common.settings import ArgumentParser, SettingsError, settings_errors

from . import camera as cam_rules
from . import goalbox, keypoints, plates
from .chain import ArmError, Chain, joint_axes, load_model, read_chain
from .paths import rigs_dir

DECIMATE_MIN_FACES = 2000        # visual meshes with at least this many triangles are thinned for rendering
DETECTOR_CELL_PX = 4 * 480 / 256  # the learned detector's heatmap cell on a 480-px frame (stride 4 at 256 px)
SAMPLES = 48                     # poses drawn to choose keypoints and fit the box
CHECK_SAMPLES = 200              # poses drawn to measure the final fractions
QDOT_MAX = 0.5
COVER_MIN = 0.5                  # a candidate's plate must lie on its own link over at least half its footprint
SEP_PLATES = 1.5                 # keypoints at least one and a half plate sides apart in every sampled pose
KEY_LIGHT_DIR = (-0.35, 0.6, -0.7)   # the scene's key light (sim.scene.build_spec) shines this way


@dataclass(frozen=True)
class ArmAddSettings:
    name: str
    mjcf: str
    out: str = ""                       # the rig folder; "" = the user's data folder
    joints: tuple[str, ...] = ()        # --joints: the chain (reported joints), root first
    active: tuple[str, ...] = ()        # --active: the joints the servo drives
    planar: bool = False
    keypoints: int = 0                  # K; 0 = the conditioning rule
    seed: int = 0
    force: bool = False                 # overwrite an existing rig file

    def __post_init__(self) -> None:
        if not _NAME.fullmatch(self.name):
            raise SettingsError(f"NAME {self.name!r} names folders: use letters, digits, '.', '_' and '-' only")
        if not (isinstance(self.keypoints, int) and 0 <= self.keypoints <= 50):
            raise SettingsError(f"--keypoints {self.keypoints} must be 0 (the rule) or 1..50")


@dataclass
class Report:
    lines: list[str] = field(default_factory=list)

    def say(self, text: str) -> None:
        self.lines.append(text)
        print(text, flush=True)


def mjcf_entry(ref: str, folder: Path) -> str:
    """The rig file's ``mjcf``: relative to the rig's folder when the model lies inside it (the two move
    together), else absolute (a relative path out of the folder breaks when either moves); ``pkg:`` as given."""
    if ref.startswith(PKG):
        return ref
    rel = os.path.relpath(ref, folder.absolute())
    return ref if rel.startswith(os.pardir) else rel


def _mjcf_ref(mjcf: str) -> str:
    if mjcf.startswith(PKG):
        return mjcf
    path = os.path.abspath(os.path.expanduser(mjcf))
    if not os.path.isfile(path):
        raise ArmError(f"--mjcf {path}: no such file; give the arm's MJCF file")
    return path


def _visual_meshes(model, ref: str) -> list[str]:
    """Mesh files of the arm's visual-only geoms with at least DECIMATE_MIN_FACES triangles that the scene
    can thin (binary STL or OBJ)."""
    from sim.scene import is_binary_stl, read_mjcf

    spec = read_mjcf(ref, f"--mjcf {ref}")
    root = Path(spec.modelfiledir, spec.meshdir)
    faces = {model.mesh(i).name: int(model.mesh_facenum[i]) for i in range(model.nmesh)}
    out = []
    for g in spec.geoms:
        if g.contype or g.conaffinity or not g.meshname:
            continue
        mesh = spec.mesh(g.meshname)
        if mesh is None or not mesh.file or faces.get(g.meshname, 0) < DECIMATE_MIN_FACES:
            continue
        path = root / mesh.file
        if (path.suffix.lower() == ".obj" or is_binary_stl(path)) and mesh.file not in out:
            out.append(mesh.file)
    return out


def _profile(name: str, ref: str, chain: Chain, active: tuple[str, ...], home: np.ndarray,
             lo: np.ndarray, hi: np.ndarray, camera: CameraSpec, markers: tuple[MarkerSpec, ...],
             out_of_plane: tuple[str, ...], decimate: tuple[str, ...]) -> Profile:
    return Profile(name=name, arm=ArmSpec(ref, chain.base, (), decimate), joints=chain.joints, active=active,
                   markers=markers, control=tuple(range(len(markers))),
                   home=tuple(round(float(v), 4) for v in home),
                   goal_low=tuple(round(float(v), 4) for v in lo), goal_high=tuple(round(float(v), 4) for v in hi),
                   qdot_max=QDOT_MAX, camera=camera, out_of_plane=out_of_plane)


def _camera_spec(pos: np.ndarray, direction: np.ndarray) -> CameraSpec:
    right, up = cam_rules.view_axes(direction)
    r = [round(float(v), 6) + 0.0 for v in (*right, *up)]          # + 0.0: no -0.0 in the file
    return CameraSpec(tuple(round(float(v), 4) + 0.0 for v in pos), tuple(r), cam_rules.FOVY, cam_rules.IMAGE,
                      cam_rules.IMAGE)


class _Bench:
    """The arm in an analysis scene (the scene the services build, from a provisional rig file)."""

    def __init__(self, profile: Profile, folder: str) -> None:
        from sim.model import ARM_VISUAL_GROUP, joint_addresses
        from sim.scene import Scene, SceneSettings

        path = os.path.join(folder, "provisional.toml")
        Path(path).write_text(dump_rig(profile))
        self.scene = Scene(SceneSettings(profile=path, markers=False))
        m = self.scene.model
        self.joint_addresses = joint_addresses
        self.geoms = np.array([g for g in range(m.ngeom) if m.geom_group[g] == ARM_VISUAL_GROUP
                               and m.geom_rgba[g][3] > 0 and m.geom_type[g] != 0])

    def dofs(self, names: tuple[str, ...]) -> np.ndarray:
        return self.joint_addresses(self.scene.model, names)[1]

    def body(self, name: str) -> int:
        import mujoco
        return mujoco.mj_name2id(self.scene.model, mujoco.mjtObj.mjOBJ_BODY, name)

    def moved_by(self, joints: tuple[str, ...]) -> set[int]:
        """Bodies that one of ``joints`` moves."""
        import mujoco
        m = self.scene.model
        roots = {int(m.jnt_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)]) for j in joints}
        out = set()
        for b in range(m.nbody):
            a = b
            while a > 0:
                if a in roots:
                    out.add(b)
                    break
                a = int(m.body_parentid[a])
        return out

    def points(self, poses: np.ndarray) -> np.ndarray:
        s = self.scene
        saved = s.q
        out = []
        for q in poses:
            s.set_q(q)
            out.append(cam_rules.arm_points(s.model, s.data, self.geoms))
        s.set_q(saved)
        return np.concatenate(out)

    def aim(self, pos: np.ndarray, direction: np.ndarray) -> None:
        cam_rules.set_camera(self.scene.model, self.scene.data, self.scene.camera_id, pos, direction)


def arm_add(s: ArmAddSettings) -> Path:
    """Make the rig (the steps in the module docstring); returns the rig file's path."""
    t0 = time.monotonic()
    say = Report().say
    ref = _mjcf_ref(s.mjcf)
    folder = Path(s.out).expanduser().resolve() if s.out else rigs_dir() / s.name
    rig_path = folder / f"{s.name}.toml"
    if rig_path.exists() and not s.force:
        raise SettingsError(f"{rig_path} exists; give another NAME or --out, or --force to overwrite it")
    full = load_model(ref)
    chain = read_chain(full, ref, tuple(s.joints))
    for j in s.active:
        if j not in chain.joints:
            raise ArmError(f"--active {j!r} is not a joint of the chain ({', '.join(chain.joints)}); "
                           "name chain joints, or widen the chain with --joints")
    say(f"arm add {s.name}: {ref}")
    say(f"  chain: {' -> '.join(chain.joints)} (base {chain.base}, end effector {chain.tip})"
        + (f"; held still: {', '.join(chain.held)}" if chain.held else ""))
    for j, (lo, hi), lim in zip(chain.joints, chain.ranges, chain.limited):
        if not lim:
            say(f"  {j}: not limited in the model; working range [{lo:.2f}, {hi:.2f}]")
    decimate = tuple(_visual_meshes(full, ref))
    ranges = np.array(chain.ranges)
    q_ref = chain.q_ref
    rng = np.random.default_rng([s.seed, 25])
    dummy = (MarkerSpec(0, chain.tip, (0.0, 0.0, 0.0), name="tip"),)
    first_active = tuple(s.active) or chain.joints
    start_lo = np.maximum(q_ref - 0.01, ranges[:, 0])[[chain.joints.index(j) for j in first_active]]
    start_hi = start_lo + 0.005
    with tempfile.TemporaryDirectory(prefix="keyservo-arm-") as tmp:
        provisional = _profile(s.name, ref, chain, first_active, q_ref, start_lo, start_hi,
                               _camera_spec(np.array([0.0, -3.0, 0.5]), np.array([0.0, 1.0, 0.0])), dummy, (),
                               decimate)
        bench = _Bench(provisional, tmp)
        scene = bench.scene
        scene.set_q(q_ref)
        pts = cam_rules.arm_points(scene.model, scene.data, bench.geoms)
        anchors_axes = joint_axes(scene.model, scene.data, chain.joints)
        axes, anchors = anchors_axes
        length = float(np.linalg.norm(pts - anchors[0], axis=1).max())
        import mujoco
        hinge = [i for i, j in enumerate(chain.joints)
                 if scene.model.jnt_type[mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_JOINT, j)]
                 == int(mujoco.mjtJoint.mjJNT_HINGE)]
        groups = cam_rules.axis_groups(axes[hinge], anchors[hinge], length)
        group = [hinge[i] for i in groups[0]]
        lines = cam_rules.distinct_lines(axes, anchors, group, length)
        view = axes[group[0]] / np.linalg.norm(axes[group[0]])
        slides = [i for i in range(len(chain.joints)) if i not in hinge and abs(float(axes[i] @ view)) < 0.1]
        plane = sorted(group + slides)
        plane_names = tuple(chain.joints[i] for i in plane)
        if s.planar and lines < 2:
            raise ArmError(f"--planar: no two of the chain's joints turn about parallel, distinct axes "
                           f"({', '.join(chain.joints)}); leave out --planar for the 3D case")
        active = tuple(s.active) or (plane_names if s.planar else chain.joints)
        out_of_plane = tuple(j for j in chain.joints if j not in plane_names)
        say(f"  axes: {', '.join(plane_names)} turn about parallel axes ({lines} distinct lines) along "
            f"{np.round(view, 3).tolist()}: the camera looks along them, so they move the arm in the image plane")
        # ---- home (camera-independent), then the side the camera sits on
        bodies = sorted(b for b in bench.moved_by(plane_names) if b > 0)
        floor_z = min(0.05 * length, float(anchors[0][2]) - 1e-3)
        home, ratio = goalbox.choose_home(scene, q_ref, ranges, plane, bench.dofs(plane_names), bodies, view, floor_z,
                                          anchors[plane], bench.body(chain.tip), rng)
        if ratio < 0:
            raise ArmError(f"{ref}: no pose of the chain in {goalbox.HOME_SAMPLES} draws is free of contacts "
                           "(self or floor); check the model's collision geometry")
        say(f"  home: {_fmt(chain.joints, home)} (the best-conditioned open pose of the in-plane joints, "
            f"singular-value ratio {ratio:.2f})")
        idx = [chain.joints.index(j) for j in active]
        moving = bench.moved_by(active)
        tip_weld = scene.model.body_weldid[bench.body(chain.tip)]
        ee = {b for b in range(scene.model.nbody) if scene.model.body_weldid[b] == tip_weld}

        def box_free(q: np.ndarray) -> bool:
            return goalbox.free(scene, q)

        lo0, hi0 = goalbox.start_box(home, ranges, idx)
        lo0, hi0, _ = goalbox.fit_box(box_free, home, idx, lo0, hi0, rng)
        key_light = np.asarray(KEY_LIGHT_DIR) / np.linalg.norm(KEY_LIGHT_DIR)
        direction = view if float(view @ key_light) >= 0 else -view
        poses = goalbox.draw(rng, home, idx, lo0, hi0, 16)
        cam_pos = cam_rules.frame(bench.points(np.concatenate([home[None], poses])), direction)
        bench.aim(cam_pos, direction)
        scene.set_q(home)
        # ---- keypoints, 3D conditioning, goal box, camera, fractions
        excluded: set[int] = set()
        cands: list[keypoints.Candidate] = []
        size = 0.0
        for attempt in range(8):
            scene.set_q(home)
            if not cands:
                depth = cam_rules.project(cam_rules.arm_points(scene.model, scene.data, bench.geoms), cam_pos,
                                          *cam_rules.view_axes(direction))[1]
                size = plates.plate_size(depth, scene.focal_px)
                cands = [c for c in keypoints.surface_candidates(scene, moving)
                         if plates.place(scene, c, size).coverage >= COVER_MIN]
                excluded = set()
                if not cands:
                    raise ArmError(f"{ref}: the camera sees no link surface facing it that a plate fits on; "
                                   "check --active and the model's visual geometry")
            sep = max(2 * DETECTOR_CELL_PX, SEP_PLATES * plates.PLATE_PX)
            dof = bench.dofs(active)
            views = keypoints.observe(scene, cands, goalbox.draw(rng, home, idx, lo0, hi0, SAMPLES), dof, size)
            lever, depth_of = _levers(scene, cands, active)
            chosen, cond = keypoints.select(views, cands, lever, depth_of, sep, len(active), s.keypoints,
                                            frozenset(excluded))
            if not chosen:
                raise ArmError(f"{ref}: no keypoint candidate is visible in {keypoints.VIS_MIN:.0%} of the goal "
                               "box's poses; narrow --active or check the model")
            if not s.active and not s.planar and cond > keypoints.KAPPA_MAX and len(active) > 2:
                pool = [a for a in active if a in out_of_plane] or list(active)   # out-of-plane joints first
                trial = {a: keypoints.kappa(np.delete(views.jac, k, axis=3), chosen)[1]
                         for k, a in enumerate(active) if a in pool}
                weak = min(trial, key=trial.get)
                if trial[weak] > 1e6:    # rank-deficient whichever goes: the last joint that no keypoint sees
                    cols = np.median(np.linalg.norm(views.jac[:, chosen], axis=(1, 2)), axis=0)
                    blind = [k for k in range(len(active)) if cols[k] <= 1e-3 * cols.max()]
                    weak = active[blind[-1] if blind else int(np.argmin(cols))]
                    trial[weak] = keypoints.kappa(np.delete(views.jac, active.index(weak), axis=3), chosen)[1]
                say(f"  {weak}: held at home; with it the keypoints' image Jacobian has a median condition number of "
                    f"{min(cond, 1e9):.3g} over the goal box (over {keypoints.KAPPA_MAX:g}), without it "
                    f"{min(trial[weak], 1e9):.3g}")
                active = tuple(a for a in active if a != weak)
                idx = [chain.joints.index(a) for a in active]
                moving = bench.moved_by(active)
                lo0, hi0 = goalbox.start_box(home, ranges, idx)
                lo0, hi0, _ = goalbox.fit_box(box_free, home, idx, lo0, hi0, rng)
                cands = []
                continue
            chosen_c = [cands[i] for i in chosen]

            def box_ok(q: np.ndarray, chosen_c=chosen_c, dof=dof, size=size) -> bool:
                if not goalbox.free(scene, q):
                    return False
                return bool(keypoints.look(scene, chosen_c, dof, size)[0].all())

            scene.set_q(home)
            seen = keypoints.look(scene, chosen_c, dof, size)[0]
            if not seen.all():
                excluded.update(i for i, v in zip(chosen, seen) if not v)
                continue
            lo, hi = goalbox.start_box(home, ranges, idx)
            lo, hi, rate = goalbox.fit_box(box_ok, home, idx, lo, hi, rng)
            poses = goalbox.draw(rng, home, idx, lo, hi, 24)
            cam_pos = cam_rules.frame(bench.points(np.concatenate([home[None], poses])), direction)
            bench.aim(cam_pos, direction)
            lo, hi, rate = goalbox.fit_box(box_ok, home, idx, lo, hi, rng)
            final = keypoints.observe(scene, chosen_c, goalbox.draw(rng, home, idx, lo, hi, CHECK_SAMPLES), dof,
                                      size)
            frac = final.fraction()
            low = [chosen[k] for k in range(len(chosen)) if frac[k] < keypoints.VIS_MIN]
            near = _too_near(final.uv, 2 * DETECTOR_CELL_PX)
            if near is not None:
                low.append(chosen[near])
            if low and attempt < 7:
                excluded.update(low)
                lo0, hi0 = lo, hi
                continue
            break
        say(f"  active: {', '.join(active)}" + (f"; out of plane: {', '.join(out_of_plane)}" if out_of_plane else ""))
        say("  goal box: " + ", ".join(f"{j} [{a:.2f}, {b:.2f}]" for j, a, b in zip(active, lo, hi))
            + f" ({rate:.0%} of its poses free with every keypoint visible)")
        say(f"  camera: at {np.round(cam_pos, 3).tolist()} looking along {np.round(direction, 3).tolist()}, "
            f"fovy {cam_rules.FOVY:g} deg, {cam_rules.IMAGE}x{cam_rules.IMAGE}: framed so that the arm over the goal "
            f"box spans {cam_rules.FILL:.0%} of the frame")
        order = sorted(range(len(chosen)), key=lambda k: (_depth(scene.model, chosen_c[k].body),
                                                          float(np.linalg.norm(chosen_c[k].local))))
        ee_last = [k for k in order if chosen_c[k].body in ee]
        if ee_last:
            order = [k for k in order if k != ee_last[-1]] + [ee_last[-1]]
        scene.set_q(home)
        markers = []
        counts: dict[str, int] = {}
        names = []
        for k in order:
            c = chosen_c[k]
            body = scene.model.body(c.body).name
            counts[body] = counts.get(body, 0) + 1
            names.append((body, counts[body]))
        totals = {b: n for b, n in counts.items()}
        for i, (k, (body, n)) in enumerate(zip(order, names)):
            label = body if totals[body] == 1 else f"{body}_{n}"
            markers.append(plates.marker(i, plates.place(scene, chosen_c[k], size), size, label))
        kappa_final = keypoints.kappa(final.jac, order)[1]
        say(f"  keypoints: K = {len(markers)} (median condition number of the image Jacobian over the goal box "
            f"{kappa_final:.1f}; the rule stops at {keypoints.KAPPA_MAX:g}), plates {size * 1000:.0f} mm "
            f"({plates.PLATE_PX:.0f} px at home)")
        for k, mk in zip(order, markers):
            say(f"    {mk.id} {mk.name}: on {mk.body}, visible in {frac[k]:.1%} of {CHECK_SAMPLES} goal-box poses")
        seps = _pair_sep(final.uv[:, order])
        say(f"  closest two keypoints in any sampled pose: {seps:.0f} px (at least {2 * DETECTOR_CELL_PX:.0f} px, "
            "two detector cells, is required)")
        profile = _profile(s.name, ref, chain, active, home, lo, hi, _camera_spec(cam_pos, direction),
                           tuple(markers), out_of_plane, decimate)
    folder.mkdir(parents=True, exist_ok=True)
    rel = mjcf_entry(ref, folder)
    header = (f"{s.name}: made by keyservo arm add from {os.path.basename(ref)}"
              f" ({'planar' if s.planar else '3D'}); see docs/your-own-arm.md for the rules behind each number.")
    text = "# " + header + "\n" + dump_rig(replace(profile, arm=replace(profile.arm, mjcf=rel)))
    rig_path.write_text(text)
    rig = get_profile(str(rig_path))
    check = check_rig(rig, seeds=(1, 2, 3, 4, 5))
    for line in check["lines"]:
        say("  " + line)
    picture = folder / f"{s.name}_home.png"
    _home_picture(rig, picture)
    say(f"rig file: {rig_path}")
    say(f"home picture: {picture}")
    say(f"({time.monotonic() - t0:.0f} s)  next: keyservo up --profile {rig_path} --detector aruco --seed 1")
    return rig_path


def _fmt(names: tuple[str, ...], q: np.ndarray) -> str:
    return ", ".join(f"{n} {v:.2f}" for n, v in zip(names, q))


def _levers(scene, cands: list, active: tuple[str, ...]) -> tuple[np.ndarray, list[int]]:
    """Each candidate's distance (home) from the axis of the last active joint that moves it, and the chain depth
    of its link (bodies welded together are one link)."""
    import mujoco

    m, d = scene.model, scene.data
    act = {int(m.jnt_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)]):
           mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in active}
    lever, depth = [], []
    for c in cands:
        b = c.body
        while b > 0 and b not in act:
            b = int(m.body_parentid[b])
        p = d.xpos[c.body] + d.xmat[c.body].reshape(3, 3) @ c.local
        if b in act:
            u, a = d.xaxis[act[b]], d.xanchor[act[b]]
            r = p - a
            lever.append(float(np.linalg.norm(r - u * float(r @ u))))
        else:
            lever.append(0.0)
        depth.append(_depth(m, int(m.body_weldid[c.body])))
    return np.array(lever), depth


def _too_near(uv: np.ndarray, px: float) -> int | None:
    """The later keypoint of a pair that comes closer than ``px`` in some pose, or None."""
    k = uv.shape[1]
    for a in range(k):
        for b in range(a + 1, k):
            if float(np.linalg.norm(uv[:, a] - uv[:, b], axis=1).min()) < px:
                return b
    return None


def _depth(model, body: int) -> int:
    n = 0
    while body > 0:
        body = int(model.body_parentid[body])
        n += 1
    return n


def _pair_sep(uv: np.ndarray) -> float:
    k = uv.shape[1]
    if k < 2:
        return math.inf
    d = np.linalg.norm(uv[:, :, None] - uv[:, None, :], axis=3)
    d[:, np.arange(k), np.arange(k)] = np.inf
    return float(d.min())


def check_rig(profile: Profile, samples: int = CHECK_SAMPLES, seeds: tuple[int, ...] = (1, 2, 3)) -> dict[str, Any]:
    """The rig in the scene the services build from it: per keypoint, the share of goal-box poses in which it is
    inside the goal margin, facing the camera and unoccluded (:func:`sim.scene.sample_goal`'s tests), the share
    of free poses, whether ``sample_goal`` finds a goal for each seed, and the marker baseline at home (ArUco ids
    found, worst distance to the truth). :class:`ArmError` when the camera sees none of the arm or a keypoint is
    never visible."""
    from sim.scene import Scene, SceneError, SceneSettings, sample_goal

    lines = []
    rng = np.random.default_rng(0)
    with Scene(SceneSettings(profile=profile.ref)) as scene:
        w, h = scene.settings.width, scene.settings.height
        home = np.asarray(profile.home, float)
        scene.set_q(home)
        img = scene.render(markers=False)
        if int((img.max(axis=2) > 0).sum()) == 0:
            raise ArmError(f"{profile.where}: the camera sees none of the arm at home; "
                           "point camera.pos and camera.xyaxes at it")
        idx = list(profile.active_index)
        vis = []
        free = 0
        for _ in range(samples):
            q = home.copy()
            q[idx] = rng.uniform(profile.goal_low, profile.goal_high)
            scene.set_q(q)
            uv = scene.truth()
            m = 40.0
            inside = (uv[:, 0] >= m) & (uv[:, 0] <= w - 1 - m) & (uv[:, 1] >= m) & (uv[:, 1] <= h - 1 - m)
            vis.append(inside & (scene.marker_facing() >= 0.6) & ~scene.marker_occluded())
            free += not scene.in_collision()
        frac = np.mean(vis, axis=0)
        never = [n for n, f in zip(profile.marker_names, frac) if f == 0]
        if never:
            raise ArmError(f"{profile.where}: keypoint {never[0]} is never visible over the goal box "
                           f"({samples} poses); move it to a surface that faces the camera, or narrow the box")
        lines.append("check in the services' scene: keypoints visible (inside the goal margin, facing, unoccluded) "
                     "in " + ", ".join(f"{n} {f:.0%}" for n, f in zip(profile.marker_names, frac))
                     + f" of {samples} goal-box poses; {free / samples:.0%} of them free of contacts")
        found = []
        for seed in seeds:
            try:
                sample_goal(scene, np.random.default_rng(seed))
                found.append(seed)
            except SceneError:
                pass
        lines.append(f"random goals found for seeds {found} of {list(seeds)}")
        scene.set_q(home)
        aruco = _aruco_at_home(scene)
        lines.append(aruco)
    return {"lines": lines, "fractions": frac.tolist()}


def _aruco_at_home(scene) -> str:
    import cv2

    from sim.scene import ARUCO_DICT

    img = scene.render(markers=True)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(ARUCO_DICT), cv2.aruco.DetectorParameters())
    corners, ids, _ = det.detectMarkers(img)
    truth = scene.truth()
    k = len(truth)
    got = {}
    for c, i in zip(corners, ids.ravel() if ids is not None and len(ids) else []):
        if 0 <= int(i) < k:
            got[int(i)] = c.reshape(4, 2).mean(axis=0)
    err = max((float(np.linalg.norm(got[i] - truth[i])) for i in got), default=math.nan)
    return f"marker baseline at home: ArUco finds {len(got)} of {k} plates (worst {err:.1f} px from the truth)"


def _home_picture(profile: Profile, path: Path) -> None:
    """The home pose with its plates, each keypoint circled and named."""
    import cv2

    from sim.scene import Scene, SceneSettings

    with Scene(SceneSettings(profile=profile.ref)) as scene:
        scene.set_q(profile.home)
        img = scene.render(markers=True)
        for (u, v), name, i in zip(scene.truth(), profile.marker_names, range(len(profile.markers))):
            p = (int(round(u)), int(round(v)))
            cv2.circle(img, p, 5, (0, 0, 255), 2, cv2.LINE_AA)
            label = f"{i} {name}"
            org = (min(p[0] + 8, img.shape[1] - 8 * len(label)), max(p[1] - 8, 12))
            cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 255, 255), 1, cv2.LINE_AA)
        cv2.imwrite(str(path), img)


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="keyservo arm add", description="write a rig file for an arm from its MJCF")
    parser.add_argument("name", metavar="NAME", help="the rig's name (its folder and file name)")
    parser.add_argument("--mjcf", required=True, metavar="FILE", help="the arm's MJCF file (or pkg:PACKAGE/PATH)")
    parser.add_argument("--out", default="", metavar="DIR",
                        help=f"the rig folder (default {rigs_dir()}/NAME)")
    parser.add_argument("--joints", nargs="+", default=(), metavar="J", help="the chain's joints, root first")
    parser.add_argument("--active", nargs="+", default=(), metavar="J", help="the joints the servo drives")
    parser.add_argument("--planar", action="store_true",
                        help="the paper's 2D case: drive only the joints with parallel axes, seen along them")
    parser.add_argument("--keypoints", type=int, default=0, metavar="K", help="K (default: the conditioning rule)")
    parser.add_argument("--seed", type=int, default=0, help="the draws of poses")
    parser.add_argument("--force", action="store_true", help="overwrite an existing rig file")
    args = parser.parse_args(argv)
    with settings_errors(parser.prog):
        settings = ArmAddSettings(args.name, args.mjcf, args.out, tuple(args.joints), tuple(args.active),
                                  args.planar, args.keypoints, args.seed, args.force)
        try:
            arm_add(settings)
        except SettingsError:       # the profile, scene and option checks: already one line
            raise
        except ValueError as exc:     # MuJoCo's own errors on a model it cannot use
            raise ArmError(f"--mjcf {args.mjcf}: {' '.join(str(exc).split())}") from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
