"""The roadmap's primitive library: one joint-command timeline per primitive kind, built once by
iterating PlanContact (Greedy Search toward a few phase targets, with regrasps), checked in MuJoCo,
and stored as a content-addressed file. This module plans the primitives and reads and writes the
file; building and checking a library in MuJoCo is factory.sim.primitives (planning never runs
the simulator).

The cube is uniform, so every canonical slot is the same resting state and so is every 45 degree
slot: a primitive is built from the identity (or from Rz(45 degrees)) and its object poses are
stored relative to that start, p(t) - p0 and R(t) R0^-1 (world frame); it serves every slot of its
kind by relabelling. Five primitives: yaw+ and yaw- from a canonical and from a 45 degree slot, and
the pitch from a canonical slot.

The pitch is built in phases, because no single push turns the cube over an edge (measured, docs/
roadmap.md): slide the cube toward the wrist, tip it toward the fingers about its finger-side
bottom edge past its balance point, let go (the settling model topples it onto its next face),
and push it back to the palm's centre.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from factory import se3
from factory.contact import ContactModel
from factory.contact.scene import Box
from factory.errors import BadConfig, FactoryError, require_positive
from factory.planning.greedy import GreedyConfig, greedy_search
from factory.planning.plan import TRANSIT, Plan, Segment
from factory.planning.plan_contact import PlanContactConfig
from factory.planning.roadmap_graph import GraphConfig, primitive_rotation
from factory.tasks.base import Task

# 2: a candidate is checked as the query makes it again from a perturbed start, then executed in
# MuJoCo (factory.sim.primitives.validate, with RoadmapConfig's defaults: a change to those bumps it).
LIBRARY_FORMAT = 2
HOME_ENV = "FACTORY_HOME"
DIR_ENV = "FACTORY_ROADMAP_DIR"
# The primitives and the slot they start from: "canonical" (the identity) or "turned" (Rz(45)).
PRIMITIVES = (
    ("pitch", "canonical"),
    ("yaw+", "canonical"),
    ("yaw-", "canonical"),
    ("yaw+", "turned"),
    ("yaw-", "turned"),
)


class LibraryMismatch(FactoryError, ValueError):
    """A library file whose build settings or content do not match what was asked for."""


class LibraryBuildFailed(FactoryError, RuntimeError):
    """No candidate of a primitive reached its end in the planning model."""


def _primitive_contact() -> PlanContactConfig:
    # No squeeze penalty and no bounds margin: a tip moves the cube's centre 3 cm toward the
    # fingers and holds it past its balance point (docs/roadmap.md, "A flip").
    return PlanContactConfig(keep_margin=False, bounds_margin=0.0, squeeze_weight=1.0)


@dataclass(frozen=True)
class LibraryConfig:
    """How the primitives are built: every field is part of the library's identity."""

    graph: GraphConfig = field(default_factory=lambda: GraphConfig(pitch_angle=-np.pi / 2))
    seed: int = 0
    candidates: int = 8  # builds per primitive (different seeds); the best in MuJoCo is kept
    wrist_candidates: int = 16  # builds of a wrist-side pitch: its tip reaches the cube's top face only just
    validation_starts: int = 6  # perturbed starts per candidate (the screen) ...
    confirm_starts: int = 20  # ... and for the kept one: the figure the library records
    # m (x and y each), rad (yaw) of those starts: the query's own tolerance (RoadmapConfig.recenter),
    # the furthest from its nominal start that a primitive is made from.
    perturbation: tuple[float, float] = (0.006, 0.08)
    pitch_shift: float = 0.0  # m toward the wrist before the tip (0: none)
    pitch_tilt: float = float(np.deg2rad(65.0))  # past the 45 degree balance point
    phase: GreedyConfig = field(
        default_factory=lambda: GreedyConfig(
            max_grasps=120, goal_fraction=0.25, max_segments=8, contact=_primitive_contact()
        )
    )
    tip_fingers: tuple[str, ...] = ("index", "middle", "ring")  # the tip drags the top face with three fingers
    resting_overlap: float = 0.0015  # m; grasps of a cube lying on the knuckles (HandGraspConfig)
    # How close (fraction of the success thresholds) a primitive's last phase ends to its target:
    # a yaw 0.1 rad short at 0.5 leaves a 180 degree turn of four yaws 0.4 rad short.
    yaw_end_fraction: float = 0.25
    pitch_end_fraction: float = 0.5  # the push back to the centre: 1.5 cm
    # m toward the wrist (+x) of the extra pitch primitives' starts ("wrist0", "wrist1", ...):
    # nothing else on this hand moves a cube from the wrist side toward the fingers, and the pitch
    # built at the centre does not tip a cube 1 cm or more toward the wrist (docs/roadmap.md).
    wrist_offsets: tuple[float, ...] = (0.014, 0.021)

    def __post_init__(self):
        require_positive(
            self,
            "candidates",
            "wrist_candidates",
            "validation_starts",
            "confirm_starts",
            "pitch_tilt",
            "yaw_end_fraction",
            "pitch_end_fraction",
        )
        if any(not 0 < x <= 0.04 for x in self.wrist_offsets) or list(self.wrist_offsets) != sorted(self.wrist_offsets):
            raise BadConfig(f"LibraryConfig.wrist_offsets must be increasing, in (0, 0.04] m, got {self.wrist_offsets}")
        if not np.pi / 4 < self.pitch_tilt < np.pi / 2:
            raise BadConfig(f"LibraryConfig.pitch_tilt must lie between 45 and 90 degrees, got {self.pitch_tilt}")

    def key(self, task: Task) -> str:
        """Hash of the build settings and the task's scene: the library's name."""
        # The primitives are checked in MuJoCo and planned in the contact model: both settings count.
        scene = {"name": task.scene.name, "sim": asdict(task.scene.sim), "contact": asdict(task.scene.contact)}
        doc = {"format": LIBRARY_FORMAT, "scene": jsonable(scene), "settings": jsonable(asdict(self))}
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]


def jsonable(x):
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


@dataclass(frozen=True)
class Primitive:
    """A primitive's planned segments, object poses relative to its start (p - p0, R R0^-1)."""

    kind: str
    start: str  # "canonical" or "turned"
    segments: tuple[Segment, ...]
    validated: float  # fraction of the MuJoCo check's starts (confirm_starts) that ended at the planned end

    def anchored(self, q_obj: np.ndarray) -> tuple[Segment, ...]:
        """The segments with their object poses moved onto a start pose `q_obj` (world frame)."""
        p0, r0 = np.asarray(q_obj[:3], float), Rotation.from_quat(q_obj[3:7])
        out = []
        for s in self.segments:
            q = s.q.copy()
            q[:, :3] = s.q[:, :3] + p0
            q[:, 3:7] = (Rotation.from_quat(s.q[:, 3:7]) * r0).as_quat()
            q[:, 3:7] = _sign_continuous(q[:, 3:7], q_obj[3:7])
            out.append(Segment(s.kind, q, s.u.copy()))
        return tuple(out)


def _sign_continuous(quats: np.ndarray, ref) -> np.ndarray:
    out = np.array(quats)
    prev = np.asarray(ref, float)
    for i in range(len(out)):
        if out[i] @ prev < 0:
            out[i] = -out[i]
        prev = out[i]
    return out


@dataclass(frozen=True)
class Library:
    key: str
    sha256: str  # of its content (_content_hash)
    settings: dict
    primitives: dict[tuple[str, str], Primitive]

    def get(self, kind: str, start: str) -> Primitive:
        return self.primitives[(kind, start)]


def relative(segments, q_obj0: np.ndarray) -> tuple[Segment, ...]:
    """Segments with object poses relative to q_obj0 (the inverse of Primitive.anchored)."""
    p0, r0inv = np.asarray(q_obj0[:3], float), Rotation.from_quat(q_obj0[3:7]).inv()
    out = []
    for s in segments:
        q = s.q.copy()
        q[:, :3] = s.q[:, :3] - p0
        q[:, 3:7] = (Rotation.from_quat(s.q[:, 3:7]) * r0inv).as_quat()
        out.append(Segment(s.kind, q, s.u.copy()))
    return tuple(out)


def library_primitives(cfg: LibraryConfig) -> tuple[tuple[str, str], ...]:
    """Every (kind, start) a library built with `cfg` holds: PRIMITIVES and a pitch from each
    wrist-side start."""
    return PRIMITIVES + tuple(("pitch", f"wrist{i}") for i in range(len(cfg.wrist_offsets)))


def start_offset(cfg: LibraryConfig, start: str) -> float:
    """m toward the wrist of a primitive's start (0 but for the "wrist<i>" starts)."""
    return float(cfg.wrist_offsets[int(start[5:])]) if start.startswith("wrist") else 0.0


def start_pose(task: Task, start: str, cfg: LibraryConfig | None = None) -> np.ndarray:
    """The nominal resting pose a primitive starts from: the task's resting pose, turned 45 degrees
    about the vertical for a "turned" slot, moved toward the wrist for a "wrist<i>" one."""
    init = getattr(task, "init_pose", None)  # a FreeObjectTask's resting pose
    assert init is not None, f"task {task.name} has no resting pose"
    rest = np.array(init, dtype=float)
    if start == "turned":
        return se3.yaw_goal(rest, np.pi / 4)
    if start.startswith("wrist"):
        assert cfg is not None, "a wrist-side start's offset is a library setting"
        rest[0] += start_offset(cfg, start)
    return rest


def _tipped(rest: np.ndarray, half: float, palm_top: float, theta: float, x_center: float) -> np.ndarray:
    """The cube turned by theta toward the fingers (-x) about its finger-side bottom edge."""
    h = half * np.sqrt(2.0)
    edge = x_center - half
    pos = [edge + h * np.cos(np.pi / 4 + theta), rest[1], palm_top + h * np.sin(np.pi / 4 + theta)]
    return np.concatenate([pos, (Rotation.from_euler("y", -theta) * Rotation.from_quat(rest[3:7])).as_quat()])


def phase_targets(task: Task, kind: str, start: str, cfg: LibraryConfig) -> list[tuple[str, np.ndarray]]:
    """The object poses a primitive's phases push toward, each with its finger set ("all": the
    task's own sets). The end is at the palm's centre, also from a wrist-side start (the pitch is
    what brings a cube from the wrist side back toward the fingers)."""
    centre = start_pose(task, "turned" if start == "turned" else "canonical")
    p0 = start_pose(task, start, cfg)
    end = se3.with_rotation(centre[:3], primitive_rotation(cfg.graph, kind) * Rotation.from_quat(p0[3:7]))
    if kind != "pitch":
        return [("all", end)]
    shape = task.scene.obj.shape
    assert isinstance(shape, Box), "the pitch tips a box over its edge"
    half = float(shape.size[2]) / 2
    top = float(p0[2]) - half
    shifted = p0 + np.array([cfg.pitch_shift, 0, 0, 0, 0, 0, 0])
    tip = ("tip", _tipped(p0, half, top, cfg.pitch_tilt, float(shifted[0])))
    return ([("all", shifted)] if cfg.pitch_shift else []) + [tip, ("all", end)]


def build_candidate(cm: ContactModel, task: Task, kind: str, start: str, cfg: LibraryConfig, seed: int) -> Plan | None:
    """One build of a primitive from its open-hand nominal start (None if a phase does not reach
    its target)."""
    from factory.tasks.allegro_hand import open_pose  # the hand's open pose (the task's park pose)

    rng = np.random.default_rng([cfg.seed, seed])
    open_ = np.asarray(task.park if task.park is not None else open_pose(task.scene), float)
    q0 = np.concatenate([start_pose(task, start, cfg), open_])
    lb = np.asarray(task.pose_lb, float).copy()
    lb[0] = min(lb[0], float(q0[0]) - 0.09)  # the cube tips onto the knuckles, past the palm's edge
    base = replace(task, pose_lb=lb)
    hand = task.regrasp
    if hand is not None:
        hand = replace(hand, grasp={**hand.grasp, "resting_overlap": cfg.resting_overlap})
        base = replace(base, regrasp=hand)
    q, segs = q0, list[Segment]()
    phases = phase_targets(task, kind, start, cfg)
    recentred = True
    for i, (fingers, target) in enumerate(phases):
        t = replace(base, goal=target)
        if fingers == "tip" and hand is not None:
            t = replace(t, regrasp=replace(hand, finger_sets=(cfg.tip_fingers,)))
        last = i == len(phases) - 1  # the primitive's end: within half the success thresholds
        if last and kind == "pitch":
            # Let go after the tip: the cube topples onto its next face (on the knuckles).
            q, ok = release(cm, base, q, segs)
            if not ok or se3.pose_errors(q[:7], target)[1] > task.success_orientation / 2:
                return None
        end_fraction = cfg.pitch_end_fraction if kind == "pitch" else cfg.yaw_end_fraction
        plan = greedy_search(cm, t, q, rng, replace(cfg.phase, goal_fraction=end_fraction) if last else cfg.phase)
        if not plan.reached_goal:
            if last and kind == "pitch":
                recentred = False  # no push found back to the palm's centre: the pitch ends where it landed
                break
            return None
        segs += list(plan.segments)
        q = plan.final_q
    return Plan("roadmap-primitive", q0, tuple(segs), True, 0, {"kind": kind, "start": start, "recentred": recentred})


def release(cm: ContactModel, task: Task, q: np.ndarray, segments: list[Segment]) -> tuple[np.ndarray, bool]:
    """Open the hand where it is (appending the transit to `segments`) and let the cube settle
    (FingerRegrasp.settle); the new configuration, and False if the opening would drag a finger
    through the cube or the cube comes to rest nowhere."""
    from factory.planning.greedy import transit_segment
    from factory.planning.regrasp import finger_regrasp

    n_o = cm.pm.n_obj_q
    rg = finger_regrasp(task)  # the roadmap plans a hand task
    open_ = np.asarray(rg.open, float)
    opening = None
    if not np.allclose(q[n_o:], open_):
        # Straight open, or the distal joints first (FingerRegrasp.transit's two ways out).
        lifted, swung = q[n_o:].copy(), q[n_o:].copy()
        for f in rg.fingers(cm, tuple(rg.groups)):
            lifted[list(f.joints[-2:])] = open_[list(f.joints[-2:])]
            swung[list(f.joints[:-2])] = open_[list(f.joints[:-2])]
        # Letting go needs no margin from the cube, only never to pass through it: straight open,
        # the distal joints first, or the base joints first.
        ways = [[q[n_o:], open_], [q[n_o:], lifted, open_], [q[n_o:], swung, open_]]
        one_by_one = [q[n_o:].copy()]  # or one finger at a time, the thumb first
        for f in reversed(rg.fingers(cm, tuple(rg.groups))):
            nxt = one_by_one[-1].copy()
            nxt[list(f.joints)] = open_[list(f.joints)]
            one_by_one.append(nxt)
        ways.append(one_by_one)
        opening = next((w for w in ways if rg.clear_of(cm, q[:n_o], w)), None)
        if opening is None:
            return q, False
    path = rg.settle_path(cm, q[:n_o])
    if path is None:
        return q, False
    if opening is not None:
        segments.append(transit_segment(q, opening, n_o))
    if len(path) > 1:  # the cube falls with the hand open: planned states of the settling model
        segments.append(
            Segment(TRANSIT, np.array([np.concatenate([p, open_]) for p in path]), np.tile(open_, (len(path) - 1, 1)))
        )
    return np.concatenate([path[-1], open_]), True


def encode(key: str, settings: dict, prims: dict) -> Library:
    return Library(key, _content_hash(_arrays(key, settings, prims)), settings, prims)


def _content_hash(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over the arrays' names, shapes and bytes (a zip's own bytes hold timestamps)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def library_bytes(key: str, settings: dict, prims: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **_arrays(key, settings, prims))  # type: ignore[arg-type]
    return buf.getvalue()


def _arrays(key: str, settings: dict, prims: dict) -> dict[str, np.ndarray]:
    arrays, index = {}, []
    for (kind, start), p in sorted(prims.items()):
        segs = []
        for j, s in enumerate(p.segments):
            name = f"{kind}|{start}|{j}"
            arrays[name + "|q"], arrays[name + "|u"] = s.q, s.u
            segs.append(s.kind)
        index.append({"kind": kind, "start": start, "segments": segs, "validated": p.validated})
    meta = {"format": LIBRARY_FORMAT, "key": key, "settings": settings, "primitives": index}
    arrays["meta"] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8)
    return arrays


def decode(data: bytes) -> Library:
    with np.load(io.BytesIO(data)) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(bytes(arrays["meta"]).decode())
    prims = {}
    for p in meta["primitives"]:
        name = f"{p['kind']}|{p['start']}"
        segs = tuple(Segment(k, arrays[f"{name}|{j}|q"], arrays[f"{name}|{j}|u"]) for j, k in enumerate(p["segments"]))
        prims[(p["kind"], p["start"])] = Primitive(p["kind"], p["start"], segs, float(p["validated"]))
    return Library(meta["key"], _content_hash(arrays), meta["settings"], prims)


def library_dir() -> Path:
    """Where libraries live: $FACTORY_ROADMAP_DIR, else roadmap/ in a local $FACTORY_HOME (the
    store's default home, factory-data, when unset or a bucket URL)."""
    if os.environ.get(DIR_ENV):
        return Path(os.environ[DIR_ENV])
    home = os.environ.get(HOME_ENV) or "factory-data"
    return Path("factory-data" if "://" in home else home) / "roadmap"


def library_path(key: str, root: Path | None = None) -> Path:
    return (root or library_dir()) / f"{key}.npz"


_LOADED: dict[tuple[str, str | None], Library] = {}


def load_library(task: Task, cfg: LibraryConfig, sha256: str | None = None, root: Path | None = None) -> Library | None:
    """The library built with `cfg` for `task`, read-only from its file (None if there is none);
    LibraryMismatch if the file's settings differ from `cfg` or its bytes from `sha256`."""
    key = cfg.key(task)
    path = library_path(key, root)
    cached = _LOADED.get((str(path), sha256))
    if cached is not None:
        return cached
    if not path.is_file():
        if sha256 is not None:
            raise LibraryMismatch(f"roadmap library {key} (sha256 {sha256[:12]}) is not in {path.parent}")
        return None
    lib = decode(path.read_bytes())
    if lib.settings != jsonable(asdict(cfg)) or lib.key != key:
        raise LibraryMismatch(
            f"roadmap library {path} was built with other settings; rebuild it: factory roadmap build"
        )
    if sha256 is not None and lib.sha256 != sha256:
        raise LibraryMismatch(f"roadmap library {path} has sha256 {lib.sha256[:12]}, the job needs {sha256[:12]}")
    _LOADED[(str(path), sha256)] = lib
    return lib
