"""IiwaBimanual: two planar iiwa arms rotate a 0.6 m cylinder by 180 degrees (the paper's bimanual task).

Arm geometry follows the planar iiwa7 sphere model of the public quasi-dynamic simulator: links in
the horizontal plane z = 0.3405 m, joints 1, 4 and 6 actuated (axes +z, -z, +z), the others held,
14 collision spheres per arm. The object is the paper's cylinder (0.6 m diameter, 0.3 m tall,
1 kg), not the reference model's smaller one; see docs/contact_model.md, "The IiwaBimanual scene", for the base placement.
"""

from __future__ import annotations

import numpy as np

from factory.contact.scene import (
    ContactParams,
    Cylinder,
    Inertial,
    Joint,
    Link,
    ObjectSpec,
    Pose,
    Robot,
    Scene,
    SimParams,
    Sphere,
    Table,
)
from factory.tasks.base import Task

PLANE_HEIGHT = 0.3405  # height of the arms' plane; the cylinder's mid-height sits here
BASE_Y = 0.406  # arm bases at y = +-BASE_Y, x = 0 (as in the reference planar model)
HALF_PI = 1.5708
MU = 0.5


def _iiwa_planar_arm(name: str, base_y: float) -> Robot:
    """One planar iiwa7 arm with the 14-sphere collision model."""
    s = lambda x, y, z, r: Sphere((x, y, z), r, MU)  # noqa: E731
    links = (
        Link("link_0", Pose(), Inertial(3.863, (-0.013, 0, 0.07), (0.0141, 0.0171, 0.0178))),
        Link(
            "link_1",
            Pose((0, 0, 0.1575)),
            Inertial(2.7025, (0, -0.0347, 0.113), (0.0171, 0.0163, 0.006)),
            (s(0, -0.05, 0.175, 0.067),),
        ),
        Link(
            "link_2",
            Pose((0, 0, PLANE_HEIGHT), (0, -HALF_PI, -HALF_PI)),
            Inertial(2.7258, (0, 0.0668, 0.0344), (0.017, 0.0162, 0.0061)),
            (s(0, 0.18, 0, 0.067), s(0, 0.01, 0.05, 0.065)),
        ),
        Link(
            "link_3",
            Pose((0.184, 0, PLANE_HEIGHT), (HALF_PI, 0, HALF_PI)),
            Inertial(3.175, (0, 0.0296, 0.1265), (0.025, 0.0238, 0.0076)),
            (s(0, 0.05, 0.21, 0.063), s(0, 0, 0.035, 0.067)),
        ),
        Link(
            "link_4",
            Pose((0.3995, 0, PLANE_HEIGHT), (-3.1416, 0, HALF_PI)),
            Inertial(2.73, (0, 0.067, 0.034), (0.017, 0.0162, 0.0061)),
            (s(0, 0.01, 0.052, 0.063), s(0, 0.177, 0, 0.067)),
        ),
        Link(
            "link_5",
            Pose((0.5835, 0, PLANE_HEIGHT), (-HALF_PI, 0, -HALF_PI)),
            Inertial(1.69, (0.0001, 0.021, 0.076), (0.01, 0.0087, 0.00449)),
            (s(0, 0, 0.03, 0.067), s(0, 0.035, 0.22, 0.06), s(0, 0.058, 0.18, 0.04), s(0, 0.04, 0.12, 0.045)),
        ),
        Link(
            "link_6",
            Pose((0.799, 0, PLANE_HEIGHT), (0, 0, -HALF_PI)),
            Inertial(1.8, (0, 0.0026, 0.0005), (0.0051, 0.0049, 0.0035)),
            (s(0, -0.03, 0.007, 0.06), s(0, 0.05, 0, 0.055)),
        ),
        Link(
            "link_7",
            Pose((0.8795, 0, PLANE_HEIGHT), (HALF_PI, 0, HALF_PI)),
            Inertial(0.4, (0, 0, 0.0294), (0.0004, 0.0004, 0.0005)),
            (s(0, 0, 0.06, 0.031),),
        ),
    )
    joints = (
        Joint("joint_1", "link_0", "link_1", "revolute", (0, 0, 1), -2.96706, 2.96706, kp=800.0),
        Joint("joint_2", "link_1", "link_2", "fixed"),
        Joint("joint_3", "link_2", "link_3", "fixed"),
        Joint("joint_4", "link_3", "link_4", "revolute", (0, 0, -1), -2.0944, 2.0944, kp=600.0),
        Joint("joint_5", "link_4", "link_5", "fixed"),
        Joint("joint_6", "link_5", "link_6", "revolute", (0, 0, 1), -2.0944, 2.0944, kp=200.0),
        Joint("joint_7", "link_6", "link_7", "fixed"),
    )
    return Robot(name, Pose((0.0, base_y, 0.0)), links, joints)


def make_scene() -> Scene:
    """The IiwaBimanual scene: two arms, the paper's cylinder, a low-friction table."""
    radius, height, mass = 0.3, 0.3, 1.0
    cylinder = ObjectSpec(
        name="cylinder",
        shape=Cylinder(radius, height),
        mass=mass,
        inertia_diag=(mass * (3 * radius**2 + height**2) / 12,) * 2 + (0.5 * mass * radius**2,),
        friction=MU,
        motion="planar",
        plane_height=PLANE_HEIGHT,
        damping=10.0,  # N s/m on translation: a 0.1 s time constant for the 1 kg cylinder
        # N m s/rad: a 0.45 s time constant for its yaw inertia, so a cylinder that a push leaves
        # spinning on the frictionless table stops (without it Contact-RRT's released cylinders
        # spun on by up to 1.3 rad during transits; measured on seed 1).
        rotational_damping=0.1,
    )
    return Scene(
        name="iiwa_bimanual",
        robots=(_iiwa_planar_arm("iiwa_left", BASE_Y), _iiwa_planar_arm("iiwa_right", -BASE_Y)),
        obj=cylinder,
        # The planar planning model has no support (as in the reference, which validated its plans
        # with the cylinder on planar joints); the MuJoCo table carries the weight without friction
        # and the object's translational damping stands in for the momentum the planner does not
        # have. Measured with bench/fidelity.py (docs/planning_and_execution.md, "Execution fidelity"): table friction 0.1
        # left the executed yaw at 0.79 of the planned one; this setting, 1.01.
        table=Table(top_height=PLANE_HEIGHT - height / 2, friction=0.0),
        sim=SimParams(impratio=10.0),
        contact=ContactParams(h=0.05, kappa=100.0, detection_tolerance=0.2, n_d=2, mass_scale=5.0),
    )


def make_task() -> Task:
    """The IiwaBimanual task: scene, goal, pose bounds, initial-state box and success thresholds."""
    goal = np.array([0.65, 0.0, np.pi])
    return Task(
        name="iiwa_bimanual",
        scene=make_scene(),
        goal=goal,
        pose_lb=np.array([0.35, -0.35, -np.pi]),
        pose_ub=np.array([0.85, 0.35, np.pi]),
        init_center=np.array([0.65, 0.0]),
        init_size=np.array([0.4, 0.7]),
        init_yaw=0.0,
        success_position=0.10,
        success_orientation=0.2,
        data_dt=0.1,
        # Left arm (base at +y) first, then right; the left mirrors the right.
        grasp_sweeps=np.array(
            [
                [HALF_PI, -HALF_PI],
                [-HALF_PI, HALF_PI],
                [0.0, -HALF_PI],
                [-HALF_PI, HALF_PI],
                [HALF_PI, -HALF_PI],
                [0.0, HALF_PI],
            ]
        ),
        park=np.array([HALF_PI, 0.0, 0.0, -HALF_PI, 0.0, 0.0]),
        # Yaw may overshoot the goal a little on either side, as in the reference RRT's box.
        subgoal_lb=np.array([0.35, -0.35, -0.1]),
        subgoal_ub=np.array([0.85, 0.35, np.pi + 0.1]),
    )
