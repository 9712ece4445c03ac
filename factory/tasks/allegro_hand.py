"""The AllegroHand scene: the Allegro right hand from example-robot-data, palm up, and a 6 cm cube
resting on its palm under gravity, for both simulators.

The hand's kinematics, limits, masses and inertias come from the URDF. Its collision geometry is
the public sphere model of this hand (13 mm spheres on the proximal and middle links of each
finger and on the thumb's last two links, the URDF's 12 mm tip spheres) and the palm's URDF box.
The contact model meets the palm box with the cube's eight corners, so the cube's face rests on
four contacts, not one.
"""

from __future__ import annotations

import math
import sysconfig
from pathlib import Path

import numpy as np

from factory import se3
from factory.contact.scene import Box, BoxGeom, ContactParams, ObjectSpec, Pose, Scene, SimParams, Sphere
from factory.contact.urdf import Primitive, load_robot
from factory.errors import FactoryError
from factory.tasks.base import Camera, FingerHand, FreeObjectTask

URDF = "allegro_hand_description/urdf/allegro_right_hand.urdf"
CUBE = 0.06  # m, side
CUBE_MASS = 0.5  # kg, as the public cube model of this task
KP = 100.0  # N m / rad, every finger joint (the public sphere model's gain)
# The palm's normal is the URDF's +x and the fingers point along its +z: turning the hand by
# -90 degrees about y puts the palm up (+x -> world +z) with the fingers along world -x.
BASE = Pose((0.0, 0.0, 0.1), (0.0, -math.pi / 2, 0.0))


# Joint groups of the four fingers, in the URDF's order; each group's first joint turns the finger
# sideways (abduction), the thumb's first joint swings it under the palm.
FINGERS = {
    "index": ("joint_0.0", "joint_1.0", "joint_2.0", "joint_3.0"),
    "middle": ("joint_4.0", "joint_5.0", "joint_6.0", "joint_7.0"),
    "ring": ("joint_8.0", "joint_9.0", "joint_10.0", "joint_11.0"),
    "thumb": ("joint_12.0", "joint_13.0", "joint_14.0", "joint_15.0"),
}


class MissingModel(FactoryError, FileNotFoundError):
    """The example-robot-data package (which ships the Allegro URDF) is not installed."""


def urdf_path() -> Path:
    """The Allegro right-hand URDF inside the installed example-robot-data package."""
    for key in ("purelib", "platlib"):
        p = Path(sysconfig.get_paths()[key]) / "cmeel.prefix" / "share" / "example-robot-data" / "robots" / URDF
        if p.is_file():
            return p
    raise MissingModel("the Allegro hand URDF is not installed: pip install example-robot-data")


# The public sphere model of this hand: (height along the link's z, radius) of each sphere on a
# link; the distal links carry only the URDF's tip sphere (12 mm), and the thumb has none on its
# two base links.
_FINGER_SPHERES = {"proximal": ((0.008, 0.013), (0.034, 0.013)), "middle": ((0.012, 0.013), (0.038, 0.013))}
SPHERES = {
    **{f"link_{k + 1}.0": _FINGER_SPHERES["proximal"] for k in (0, 4, 8)},
    **{f"link_{k + 2}.0": _FINGER_SPHERES["middle"] for k in (0, 4, 8)},
    "link_14.0": ((0.0257, 0.013),),
    "link_15.0": ((0.016, 0.013),),
}


def hand_spheres(link: str, prim: Primitive | None) -> tuple[Sphere, ...]:
    """Collision spheres of one hand link: the public sphere model's, and the URDF's tip spheres."""
    if link in SPHERES:
        return tuple(Sphere((0.0, 0.0, z), r) for z, r in SPHERES[link])
    if link.endswith("_tip") and prim is not None and prim.kind == "sphere":
        return (Sphere(prim.pose.xyz, prim.size[0]),)
    return ()


def hand_boxes(link: str, prim: Primitive | None) -> tuple[BoxGeom, ...]:
    """The palm's collision box (the URDF's); the fingers have spheres only."""
    if link != "palm_link" or prim is None or prim.kind != "box":
        return ()
    return (BoxGeom(prim.pose.xyz, (prim.size[0], prim.size[1], prim.size[2])),)


def _palm_face(scene: Scene) -> np.ndarray:
    """World position of the centre of the palm's surface (its box's +x face)."""
    hand = scene.robots[0]
    palm = hand.link("palm_link")
    box = palm.boxes[0]
    T = hand.base.matrix() @ palm.pose.matrix()
    return (T @ np.array([box.center[0] + box.size[0] / 2, box.center[1], box.center[2], 1.0]))[:3]


def palm_top(scene: Scene) -> float:
    """World height of the palm's surface."""
    return float(_palm_face(scene)[2])


def resting_cube_pose(scene: Scene) -> np.ndarray:
    """The cube's pose resting on the palm centre, axis-aligned: [x, y, z, qx, qy, qz, qw]."""
    c = _palm_face(scene)
    return np.array([c[0], c[1], c[2] + CUBE / 2, 0.0, 0.0, 0.0, 1.0])


def open_pose(scene: Scene) -> np.ndarray:
    """The open hand: every joint at zero, or at its nearest limit (the thumb's base)."""
    lower, upper = scene.joint_limits()
    return np.clip(np.zeros(scene.n_robot), lower, upper)


def make_scene() -> Scene:
    joints = [f"joint_{i}.0" for i in range(16)]
    hand = load_robot(
        urdf_path(), "allegro", BASE, hand_spheres, {j: KP for j in joints}, friction=0.8, boxes=hand_boxes
    )
    half = CUBE / 2
    # The corners, the edge midpoints and the face centres (the 3 x 3 x 3 grid on the surface):
    # with corners only, a cube that overhangs the palm's edge loses its support there and tips
    # off it in the model (a face lying across the edge is held by the points on that face).
    corners = tuple(
        (sx * half, sy * half, sz * half)
        for sx in (-1, 0, 1)
        for sy in (-1, 0, 1)
        for sz in (-1, 0, 1)
        if (sx, sy, sz) != (0, 0, 0)
    )
    cube = ObjectSpec(
        "cube", Box((CUBE, CUBE, CUBE)), CUBE_MASS, (CUBE_MASS * CUBE**2 / 6,) * 3, 0.8, "free", contact_points=corners
    )
    return Scene(
        name="allegro_hand",
        robots=(hand,),
        obj=cube,
        table=None,
        # kappa: at 100 (the IiwaBimanual value) the barrier impulses of the four corners under the
        # cube balance its weight only 16 cm above the palm, far past the tolerance, so it falls;
        # at 1000 it floats 3 mm (docs/contact_model.md, "The AllegroHand scene").
        # mass_scale: at the IiwaBimanual value (5) the cube's regularised mass is so small that a
        # finger closing on it flings it 4 cm in one step; at 0.01 a curling finger moves it 4 mm
        # (MuJoCo: 2 mm; docs/contact_model.md, "The AllegroHand scene").
        contact=ContactParams(
            h=0.05, kappa=1000.0, detection_tolerance=0.01, n_d=4, mass_scale=0.01, gravity=(0.0, 0.0, -9.8)
        ),
        self_collision=False,
        # No torque cap in MuJoCo, though the real hand's is about 1 N m (the URDF says 15): the
        # planner's finger springs have none, and with a 0.7 N m cap the roadmap's yaw
        # primitives end where planned from 0-33 % of MuJoCo starts instead of 100 %
        # (docs/roadmap.md, "Torque limits").
        sim=SimParams(timestep=0.002, impratio=10.0),
    )


# The paper's success thresholds for every AllegroHand task.
SUCCESS_POSITION = 0.03  # m
SUCCESS_ORIENTATION = 0.4  # rad


def finger_hand(scene: Scene) -> FingerHand:
    # Thumb opposite index and middle is the grasp the sampler makes most reliably (80 %, against
    # 61 % with all four; docs/contact_model.md); the four-finger set adds the ring finger's push.
    # 60 closed poses per finger, not 12: once the cube has moved 1 cm off the palm's centre,
    # 12 tries found a three-finger grasp 2 times in 20 and 60 tries 10 (14 ms a sample).
    return FingerHand(
        groups=FINGERS,
        finger_sets=(("index", "middle", "thumb"), ("index", "middle", "ring", "thumb")),
        open=tuple(float(x) for x in open_pose(scene)),
        grasp={"tries": 60},
    )


# Contact-RRT on the hand (measured in docs/planning_and_execution.md, "AllegroHand-Yaw"):
# - several PlanContact steps per extension (a fresh grasp needs a few squeezing steps before
#   the cube turns: one step per node grew 0.3 rad of yaw in 1000 nodes, eight 1.6 rad in 3000);
# - an extension from every new grasp at once (`extend_after_grasp`): with the fingers a gap
#   from the cube its B is small and the reachability metric seldom picks it otherwise;
# - a larger trust region than on the arms (0.15 rad; the reference uses 0.2 with h = 0.1);
# - regrasps from the node nearest a sampled subgoal (the tree's frontier, as the reference
#   code does), not from a uniformly drawn node;
# - the task's weights (position 20x, as Greedy Search: `weights` None), and forward steps kept
#   within 1 cm of the palm's centre (`keep_margin`).
RRT_SETTINGS = {
    "max_nodes": 4000,
    "extend_steps": 8,
    "extend_after_grasp": True,
    "grasp_parent": "nearest",
    "refine_unreached": True,
    "contact": {
        "weights": None,
        "squeeze_weight": 0.0,
        "selection": "first",
        "trust_region": 0.15,
        "keep_margin": True,
    },
}

# Greedy Search on the hand (measured in docs/planning_and_execution.md, "AllegroHand-Yaw"): a
# larger grasp budget than on the arms (300, not 120: most sampled grasps cannot turn the cube
# toward the goal from where it lies), planning until within half the success thresholds (a
# quarter, as on the arms, cost many more segments for the last 0.1 rad), and forward steps that
# keep the cube 3 cm inside its bounds (`keep_margin`), i.e. within 1 cm of the palm's centre,
# where the fingers can still grasp it.
GREEDY_SETTINGS = {"max_grasps": 300, "goal_fraction": 0.5, "contact": {"keep_margin": True}}


def make_task(name: str = "allegro_hand_yaw", goal_sampler: str | None = None) -> FreeObjectTask:
    """An AllegroHand task: the cube starts resting on the palm (within a 1 cm box, +-0.1 rad of
    yaw); `allegro_hand_yaw` turns it by 180 degrees about the vertical in place. The easy and hard
    variants draw each demo's goal with `goal_sampler` (factory.se3)."""
    scene = make_scene()
    rest = resting_cube_pose(scene)
    top = palm_top(scene)
    # The cube's centre may move 4.5 cm from the palm's centre in execution; PlanContact keeps its
    # predictions 3 cm further in (bounds_margin), so plans keep it within 1.5 cm. Further out
    # along x the cube overhangs the palm (9.5 cm long), and the model, which meets the palm with
    # the cube's corners only, lets an overhanging cube tip off the edge once the fingers let go
    # (measured: at 2 cm most regrasps found no resting cube). 1 cm below the palm is off the hand.
    pos_lb = np.array([rest[0] - 0.04, rest[1] - 0.04, top - 0.01])
    if goal_sampler is not None:
        # A pitch (the roadmap's, for goals off the palm's face) tips the cube onto the knuckles,
        # its centre 5 cm toward the fingers, before pushing it back (docs/roadmap.md).
        pos_lb[0] = rest[0] - 0.09
    pos_ub = np.array([rest[0] + 0.04, rest[1] + 0.04, top + 0.12])
    return FreeObjectTask(
        name=name,
        scene=scene,
        goal=se3.yaw_goal(rest, np.pi),
        pose_lb=pos_lb,
        pose_ub=pos_ub,
        init_center=rest[:2].copy(),
        init_size=np.array([0.01, 0.01]),
        init_yaw=0.1,
        success_position=SUCCESS_POSITION,
        success_orientation=SUCCESS_ORIENTATION,
        data_dt=0.05,
        # Roadmap demos of AllegroHand-Yaw last about 70 s (1,400 steps at 0.05 s, median of 10).
        eval_time_limit=120.0,
        # The paper's AllegroHand horizons: h_o = 10 observed states, h_a = 40 actions.
        action_horizon=40,
        obs_horizon=10,
        park=open_pose(scene),
        # Subgoals as the reference RRT's: the cube near its resting place, roll and pitch within
        # 0.1 rad, yaw from just below 0 to just past the goal's 180 degrees.
        subgoal_lb=np.array([rest[0] - 0.01, rest[1] - 0.01, rest[2] - 0.005, -0.1, -0.1, -0.1]),
        subgoal_ub=np.array([rest[0] + 0.01, rest[1] + 0.01, rest[2] + 0.01, 0.1, 0.1, np.pi + 0.1]),
        # Position weighs 20x (1 cm as much as 0.2 rad), not the paper's 5x: with 5x, pushes that
        # turn the cube also walk it to the edge of the region where the fingers reach it, and
        # greedy plans stalled there (measured on seeds 1-8: 5 of 8 within the thresholds at 20x,
        # 3 of 6 at 5x).
        contact_weights=(20.0, 20.0, 20.0, 1.0, 1.0, 1.0),
        regrasp=finger_hand(scene),
        planner_settings={"greedy": GREEDY_SETTINGS, "rrt": RRT_SETTINGS},
        init_pose=rest,
        goal_sampler=goal_sampler,
        entropy_cell_size=0.01,
        upright=False,  # any face of the cube may end up down; leaving the palm is what fails
        support_points=2,  # the cube stays on the palm: a face or at least an edge on it
        # Framed on the hand (docs/rendering.md): from above the wrist on the ring finger's side,
        # the fingers to the upper left, the thumb to the right, the cube in the middle, the hand
        # about 3/4 of the frame's height through a demo; the workspace framing (the pose bounds
        # and the palm, from 0.3 m further off) showed it a fifth of the frame.
        camera=Camera(
            lookat=(float(rest[0]) - 0.02, float(rest[1]) + 0.04, float(rest[2]) - 0.016),
            distance=0.34,
            elevation=-50.0,
            azimuth=160.0,
            framing="fixed",
        ),
    )
